//! Recall: a memory task. The first observation shows a cue (left or right); then `delay` steps
//! show nothing; at the last step a "go" signal asks for the cued action: +1 and success if it
//! is the cue's side, −1 otherwise, and the episode ends. Actions before "go" do nothing.
//!
//! The observation at "go" is the same whichever the cue was, so a policy without memory can do
//! no better than chance (a mean return of 0); one that carries a state can reach 1.

use crate::world::{EpisodeInfo, ObsSpec, StepOutcome, World, WorldSpec};
use opr_proto::traj::ObsDtype;
use rand::{rngs::StdRng, Rng, SeedableRng};

/// Steps between the cue and "go" when the world name gives none.
pub const DEFAULT_DELAY: u32 = 8;
/// The longest delay accepted (an episode is `delay + 1` steps).
pub const MAX_DELAY: u32 = 1000;

#[derive(Clone, Debug)]
pub struct Recall {
    delay: u32,
    /// 0: left, 1: right.
    cue: u8,
    step: u32,
    correct: bool,
}

impl Recall {
    pub fn new(delay: u32) -> Self {
        Self { delay, cue: 0, step: 0, correct: false }
    }

    pub fn spec(delay: u32) -> WorldSpec {
        WorldSpec { obs: ObsSpec { obs_len: 3, obs_dtype: ObsDtype::F32, num_actions: 2, num_targets: 1, camera_cols: 0, camera_rows: 0, camera_classes: 0, prev_action: false, target_in_obs: false }, max_steps: delay as usize + 1 }
    }
}

impl World for Recall {
    fn spec(&self) -> WorldSpec {
        Self::spec(self.delay)
    }

    fn reset(&mut self, seed: u64, _target: u32) {
        self.cue = StdRng::seed_from_u64(seed).random_range(0..2);
        self.step = 0;
        self.correct = false;
    }

    fn step(&mut self, action: u8) -> StepOutcome {
        if self.step < self.delay {
            self.step += 1;
            return StepOutcome { reward: 0.0, terminal: false, truncated: false };
        }
        self.correct = action == self.cue;
        StepOutcome { reward: if self.correct { 1.0 } else { -1.0 }, terminal: true, truncated: false }
    }

    fn observe(&self, out: &mut [u8]) {
        let mut obs = [0.0f32; 3];
        if self.step == 0 {
            obs[self.cue as usize] = 1.0;
        }
        if self.step == self.delay {
            obs[2] = 1.0;
        }
        out.copy_from_slice(bytemuck::cast_slice(&obs));
    }

    fn episode_info(&self) -> EpisodeInfo {
        EpisodeInfo { success: self.correct, path_length: self.step as f32 + 1.0, shortest_path: None, shortest_steps: None, end_distance: None, end_speed: None }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(w: &Recall) -> [f32; 3] {
        let mut b = [0u8; 12];
        w.observe(&mut b);
        bytemuck::cast(b)
    }

    #[test]
    fn the_cue_shows_only_first_and_go_looks_the_same_for_both_cues() {
        let mut seen = [None, None];
        for seed in 0..20 {
            let mut w = Recall::new(3);
            w.reset(seed, 0);
            let cue = w.cue as usize;
            let first = obs(&w);
            assert_eq!(first[cue], 1.0);
            assert_eq!(first[1 - cue] + first[2], 0.0);
            for _ in 0..3 {
                assert!(!w.step(1 - cue as u8).terminal, "actions before go do nothing");
            }
            let go = obs(&w);
            assert_eq!(go, [0.0, 0.0, 1.0], "go carries no trace of the cue");
            let right = seed % 2 == 0;
            let out = w.step(if right { cue as u8 } else { 1 - cue as u8 });
            assert!(out.terminal);
            assert_eq!(out.reward, if right { 1.0 } else { -1.0 });
            assert_eq!(w.episode_info().success, right);
            seen[cue] = Some(seed);
        }
        assert!(seen.iter().all(Option::is_some), "both cues occur: {seen:?}");
    }
}
