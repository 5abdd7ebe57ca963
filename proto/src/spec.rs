//! What one step's observation and action look like: the world produces it, the network is built
//! for it, the config checks against it, and trajectories are validated with it.

use crate::traj::{Expect, ObsDtype};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObsSpec {
    /// Elements per observation (in the wire dtype).
    pub obs_len: usize,
    pub obs_dtype: ObsDtype,
    pub num_actions: usize,
    /// Navigation targets the world can be asked for (1 for worlds without targets).
    pub num_targets: usize,
    /// The observation starts with a semantic-depth camera of cols × rows rays (depths, then class
    /// ids, row-major; 0 × 0: no camera).
    pub camera_cols: usize,
    pub camera_rows: usize,
    /// Class ids the camera reports (0..camera_classes).
    pub camera_classes: usize,
    /// After the camera, the id of the previous action (`num_actions` after a reset); the
    /// observation's last element unless `target_in_obs`.
    pub prev_action: bool,
    /// After that, the last element is the episode's target id: the world draws a target every
    /// episode itself (HiNL's multi-target training), and the target a chunk names is not used.
    pub target_in_obs: bool,
}

impl ObsSpec {
    /// Bytes of one observation on the wire.
    pub fn obs_bytes(&self) -> usize {
        self.obs_len * self.obs_dtype.size()
    }

    /// What a trajectory of this world must look like to be accepted.
    pub fn expect(&self) -> Expect {
        Expect { obs_len: Some(self.obs_len), num_actions: Some(self.num_actions), num_targets: Some(self.num_targets), state_len: None, skip_obs_scan: false }
    }
}
