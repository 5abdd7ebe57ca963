//! The world trait every simulator implements. Worlds know nothing of transport or networks.

use opr_proto::traj::ObsDtype;

/// What a world's observations and actions look like.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorldSpec {
    /// Elements per observation (in the wire dtype).
    pub obs_len: usize,
    pub obs_dtype: ObsDtype,
    pub num_actions: usize,
    /// Navigation targets the world can be asked for (1 for worlds without targets).
    pub num_targets: usize,
    /// Steps after which an episode is cut (truncated, not terminal).
    pub max_steps: usize,
    /// The observation starts with a semantic-depth camera of cols × rows rays (depths, then class
    /// ids, row-major; 0 × 0: no camera).
    pub camera_cols: usize,
    pub camera_rows: usize,
    /// Class ids the camera reports (0..camera_classes).
    pub camera_classes: usize,
    /// The observation ends with the id of the previous action (`num_actions` after a reset).
    pub prev_action: bool,
}

impl WorldSpec {
    /// Bytes of one observation on the wire.
    pub fn obs_bytes(&self) -> usize {
        self.obs_len * self.obs_dtype.size()
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    /// The episode ended by the world's rules (failure or success).
    pub terminal: bool,
    /// The episode was cut by the step limit.
    pub truncated: bool,
}

impl StepOutcome {
    pub fn ended(&self) -> bool {
        self.terminal || self.truncated
    }
}

/// Episode facts for metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeInfo {
    pub success: bool,
    /// Metres for navigation worlds, steps for cartpole.
    pub path_length: f32,
    /// Shortest path from the start to success, where the world knows it (for SPL).
    pub shortest_path: Option<f32>,
}

/// A seeded simulator stepped one action at a time. Implementations are deterministic: the same
/// `reset` seed and actions give the same episode.
pub trait World: Send {
    fn spec(&self) -> WorldSpec;
    /// Starts a new episode for `target`.
    fn reset(&mut self, seed: u64, target: u32);
    /// Applies `action` (< `spec().num_actions`; others are treated as action 0).
    fn step(&mut self, action: u8) -> StepOutcome;
    /// Writes the current observation, `spec().obs_bytes()` bytes in the wire dtype.
    fn observe(&self, out: &mut [u8]);
    fn episode_info(&self) -> EpisodeInfo;
    /// Sets the step limit of the following episodes (evaluation runs longer ones); worlds with
    /// a fixed limit ignore it.
    fn set_episode_limit(&mut self, _steps: usize) {}
}

/// Decodes one wire observation to the network's f32 input (u8 → [0, 1]).
pub fn decode_obs(dtype: ObsDtype, bytes: &[u8], out: &mut [f32]) {
    match dtype {
        ObsDtype::F32 => out.copy_from_slice(bytemuck::cast_slice(bytes)),
        ObsDtype::U8 => {
            for (o, &b) in out.iter_mut().zip(bytes) {
                *o = b as f32 / 255.0;
            }
        }
    }
}

/// objnav's parameters from a world name: `objnav`, `objnav:<scene>`, then any of `:random`
/// (objects re-placed every episode) and `:reach=<metres>` (the success distance; 1.5 is HiNL's).
fn objnav_params(name: &str) -> Option<crate::objnav::ObjNavParams> {
    let mut parts = name.split(':');
    if parts.next()? != "objnav" {
        return None;
    }
    let mut p = crate::objnav::ObjNavParams::default();
    if let Some(scene) = parts.next() {
        p.scene = scene.parse().ok()?;
    }
    for part in parts {
        match part.split_once('=') {
            None if part == "random" => p.randomize_objects = true,
            Some(("reach", m)) => p.success_distance = m.parse().ok().filter(|d: &f32| (0.25..=5.0).contains(d))?,
            _ => return None,
        }
    }
    Some(p)
}

/// Builds a world by name (the `world` key of a run config).
pub fn make_world(name: &str) -> Result<Box<dyn World>, String> {
    match name {
        "cartpole" => Ok(Box::new(crate::cartpole::CartPole::new())),
        "pointgoal" => Ok(Box::new(crate::pointgoal::PointGoal::new(crate::pointgoal::PointGoalParams::default()))),
        other => match objnav_params(other) {
            Some(p) => Ok(Box::new(crate::objnav::ObjNav::new(p))),
            None => Err(format!("unknown world {other:?} (available: cartpole, pointgoal, objnav, objnav:<scene>[:random][:reach=<0.25..5 m>])")),
        },
    }
}

/// `n` worlds for the agents of one process. Worlds with a fixed layout share one scene, so each
/// camera view is ray cast once per process rather than once per agent.
pub fn make_worlds(name: &str, n: usize) -> Result<Vec<Box<dyn World>>, String> {
    if let Some(p) = objnav_params(name).filter(|p| !p.randomize_objects) {
        let scene = std::sync::Arc::new(crate::objnav::Scene::build(p, 0));
        return Ok((0..n).map(|_| Box::new(crate::objnav::ObjNav::with_scene(scene.clone())) as Box<dyn World>).collect());
    }
    (0..n).map(|_| make_world(name)).collect()
}

/// Mixes seeds (splitmix64), so per-agent and per-episode seeds are independent.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
