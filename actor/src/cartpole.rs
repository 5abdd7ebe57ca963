//! CartPole-v1 with gymnasium's equations and limits: Euler integration at τ = 0.02 s, force ±10 N,
//! terminal when |x| > 2.4 m or |θ| > 12°, reward 1 per step (the terminal step included), cut at 500
//! steps, start state uniform in ±0.05. An episode that reaches the limit counts as a success.

use crate::world::{EpisodeInfo, ObsSpec, StepOutcome, World, WorldSpec};
use opr_proto::traj::ObsDtype;
use rand::{rngs::StdRng, Rng, SeedableRng};

const GRAVITY: f32 = 9.8;
const MASS_CART: f32 = 1.0;
const MASS_POLE: f32 = 0.1;
const TOTAL_MASS: f32 = MASS_CART + MASS_POLE;
/// Half the pole's length.
const LENGTH: f32 = 0.5;
const POLE_MASS_LENGTH: f32 = MASS_POLE * LENGTH;
const FORCE_MAG: f32 = 10.0;
const TAU: f32 = 0.02;
const THETA_LIMIT: f32 = 12.0 * 2.0 * std::f32::consts::PI / 360.0;
const X_LIMIT: f32 = 2.4;
pub const MAX_STEPS: usize = 500;

#[derive(Clone, Debug)]
pub struct CartPole {
    /// x, ẋ, θ, θ̇
    state: [f32; 4],
    steps: usize,
    terminal: bool,
}

impl CartPole {
    pub fn new() -> Self {
        Self { state: [0.0; 4], steps: 0, terminal: false }
    }
    pub fn state(&self) -> [f32; 4] {
        self.state
    }
}

impl Default for CartPole {
    fn default() -> Self {
        Self::new()
    }
}

impl CartPole {
    pub const SPEC: WorldSpec = WorldSpec { obs: ObsSpec { obs_len: 4, obs_dtype: ObsDtype::F32, num_actions: 2, num_targets: 1, camera_cols: 0, camera_rows: 0, camera_classes: 0, prev_action: false, target_in_obs: false }, max_steps: MAX_STEPS };
}

impl World for CartPole {
    fn spec(&self) -> WorldSpec {
        Self::SPEC
    }

    fn reset(&mut self, seed: u64, _target: u32) {
        let mut rng = StdRng::seed_from_u64(seed);
        for s in &mut self.state {
            *s = rng.random_range(-0.05..0.05);
        }
        self.steps = 0;
        self.terminal = false;
    }

    fn step(&mut self, action: u8) -> StepOutcome {
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if action == 1 { FORCE_MAG } else { -FORCE_MAG };
        let (sin, cos) = theta.sin_cos();
        let temp = (force + POLE_MASS_LENGTH * theta_dot * theta_dot * sin) / TOTAL_MASS;
        let theta_acc = (GRAVITY * sin - cos * temp) / (LENGTH * (4.0 / 3.0 - MASS_POLE * cos * cos / TOTAL_MASS));
        let x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos / TOTAL_MASS;
        self.state = [x + TAU * x_dot, x_dot + TAU * x_acc, theta + TAU * theta_dot, theta_dot + TAU * theta_acc];
        self.steps += 1;
        let [x, _, theta, _] = self.state;
        self.terminal = !(-X_LIMIT..=X_LIMIT).contains(&x) || !(-THETA_LIMIT..=THETA_LIMIT).contains(&theta);
        StepOutcome { reward: 1.0, terminal: self.terminal, truncated: !self.terminal && self.steps >= MAX_STEPS }
    }

    fn observe(&self, out: &mut [u8]) {
        out.copy_from_slice(bytemuck::cast_slice(&self.state));
    }

    fn episode_info(&self) -> EpisodeInfo {
        EpisodeInfo { success: !self.terminal && self.steps >= MAX_STEPS, path_length: self.steps as f32, shortest_path: None, shortest_steps: None, end_distance: None, end_speed: None }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pushing_one_way_falls_within_gym_range() {
        let mut w = CartPole::new();
        w.reset(1, 0);
        let mut n = 0;
        while !w.step(1).terminal {
            n += 1;
        }
        // gymnasium: always pushing right ends in ~8-11 steps
        assert!((7..=12).contains(&n), "{n}");
    }

    #[test]
    fn first_step_matches_hand_computation() {
        let mut w = CartPole::new();
        w.state = [0.0; 4];
        w.step(1);
        let temp = 10.0 / 1.1;
        let theta_acc = -temp / (0.5 * (4.0 / 3.0 - 0.1 / 1.1));
        let x_acc = temp - 0.05 * theta_acc / 1.1;
        let s = w.state();
        assert_eq!(s[0], 0.0);
        assert!((s[1] - 0.02 * x_acc).abs() < 1e-6);
        assert!((s[3] - 0.02 * theta_acc).abs() < 1e-6);
    }
}
