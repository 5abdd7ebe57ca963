//! DQN (Mnih et al. 2015) as seed 003 configures it: Q-learning on transitions the replay server
//! keeps FIFO and samples uniformly over steps, actors ε-greedy on Q with a linear schedule
//! (1.0 → 0.1 over the first half of training there), an optional target network refreshed every
//! k gradient steps, optional double DQN (van Hasselt et al. 2016), Huber or squared TD loss, and
//! optional n-step targets: windows of n consecutive transitions of one agent, each step's target
//! its return to the window's end plus the discounted bootstrap there (the backward view of A3C's
//! n-step Q-learning, Mnih et al. 2016).
//! The network is the actor-critic's; DQN trains its Q head and torso (the policy head is unused).

use crate::a2c::{A2c, RolloutBatch, UpdateStats};
use crate::algorithm::{Algorithm, AlgorithmKind, LossGuard, Penalty, TransitionPlan};
use crate::checkpoint::{CheckpointMeta, CheckpointTensors};
use crate::error::LearnerError;
use crate::net::Model;
use candle_core::Tensor;
use opr_proto::params::Behaviour;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use opr_proto::traj::FLAG_DONE;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// The TD error's loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TdLoss {
    /// Quadratic within ±1, linear beyond (DQN's error clipping).
    #[default]
    Huber,
    /// ½ δ².
    Mse,
}

/// `[learner.dqn]`; the learning rate, γ and the gradient clip are `learner.a2c`'s.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DqnConfig {
    /// Transitions per gradient step (sampled uniformly by the replay server).
    pub batch_size: u32,
    /// Transitions replayed per env step received: each learner update of S fresh steps takes
    /// round(replay_ratio · S / batch_size) gradient steps (at least 1).
    pub replay_ratio: f32,
    /// Refresh the target network every this many gradient steps; 0: no target network (the
    /// online network gives the bootstrap).
    pub target_update_every: u64,
    /// Double DQN: the online network picks the next action, the target network values it.
    pub double: bool,
    pub loss: TdLoss,
    /// ε falls linearly from `epsilon_start` to `epsilon_end` over this share of the run's env-step
    /// budget, then stays.
    pub epsilon_start: f32,
    pub epsilon_end: f32,
    pub epsilon_fraction: f32,
    /// Transitions the replay must hold before gradient steps are taken (it fills meanwhile, and
    /// again after a replay server restart: its transitions are kept in memory only).
    pub learning_starts: u64,
    /// n of the n-step targets: transitions are replayed in windows of this many consecutive steps
    /// (at most `actor.t_max`, the stored chunks' length), `batch_size / n_step` windows (rounded
    /// up) per gradient step; 1: one-step Q-learning.
    pub n_step: u32,
    /// A dueling Q head (V(s) + A(s,·) − mean A, Wang et al. 2016; Stable Baselines' DQN default).
    pub dueling: bool,
    /// m of Large Batch Experience Replay (LaBER-mean, Lahire et al. 2022), a prioritised replay
    /// that keeps no priorities: each gradient step asks the replay server for m times its batch
    /// (uniformly, as always), computes every window's TD error with the current networks, draws
    /// the batch from them in proportion to |δ| (a window's mean), and weighs each drawn window by
    /// mean |δ| / its |δ| so the step stays unbiased. What PER (Schaul et al. 2016) gets from a
    /// sum tree of stale priorities, from fresh ones, and with no priority updates sent back to
    /// the replay server. 1: off (the batch as sampled).
    pub large_batch: u32,
}

impl Default for DqnConfig {
    fn default() -> Self {
        Self { batch_size: 64, replay_ratio: 4.0, target_update_every: 250, double: true, loss: TdLoss::Huber, epsilon_start: 1.0, epsilon_end: 0.05, epsilon_fraction: 0.5, learning_starts: 1000, n_step: 1, dueling: false, large_batch: 1 }
    }
}

/// ε after `env_steps` of a run of `budget` steps.
pub fn epsilon(c: &DqnConfig, env_steps: u64, budget: u64) -> f32 {
    let span = (c.epsilon_fraction as f64 * budget as f64).max(1.0);
    let f = (env_steps as f64 / span).min(1.0) as f32;
    c.epsilon_start + f * (c.epsilon_end - c.epsilon_start)
}

/// The bootstrapped target of one transition: r if s′ ends the episode, else r + γ·Q̂(s′), where
/// Q̂(s′) is max over the target network's values, or (double DQN) the target network's value of
/// the online network's greedy action. `next_online` and `next_target` are Q(s′,·) of each.
pub fn td_target(reward: f32, flags: u8, next_online: &[f32], next_target: &[f32], gamma: f32, double: bool) -> f32 {
    if flags & FLAG_DONE != 0 {
        return reward;
    }
    reward + gamma * bootstrap_value(next_online, next_target, double)
}

/// Q̂(s) of a state bootstrapped from, given Q(s,·) of the online and the target network.
pub fn bootstrap_value(online: &[f32], target: &[f32], double: bool) -> f32 {
    if double {
        target[opr_policy::net::argmax(online)]
    } else {
        target.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }
}

pub struct Dqn {
    /// The optimiser and the shared hyperparameters (`learner.a2c`).
    a2c: A2c,
    config: DqnConfig,
    /// The frozen copy the bootstrap is read from (None: `target_update_every` 0).
    target: Option<Model>,
    /// The run's env-step budget (ε's schedule spans a share of it).
    budget: u64,
    /// The run's seed (LaBER's draws, with the step count: the same after a resume).
    seed: u64,
}

impl Dqn {
    pub fn new(a2c: A2c, config: DqnConfig, model: &Model, budget: u64, seed: u64) -> candle_core::Result<Self> {
        let target = if config.target_update_every > 0 { Some(copy_of(model)?) } else { None };
        Ok(Self { a2c, config, target, budget, seed })
    }

    /// Gradient steps for an update that received `fresh` env steps.
    pub fn steps_for(&self, fresh: usize) -> u32 {
        ((self.config.replay_ratio as f64 * fresh as f64 / self.config.batch_size as f64).round() as u32).max(1)
    }

    /// The TD loss of a batch of windows of transitions (rollouts of T steps, rows s₀ … s_T; for
    /// single transitions s and s′): every step's target is its return to the window's end with
    /// the bootstrap Q̂(s_T) there, cut at a terminal step; a time-out bootstraps from its own row
    /// (its next observation is the next episode's), as A2C's n-step returns do.
    pub fn loss(&self, model: &Model, batch: &RolloutBatch) -> candle_core::Result<(Tensor, UpdateStats)> {
        self.weighted_loss(model, batch, None)
    }

    /// Each step's TD error Q(s, a) − y (the graph kept for the gradient), rollout-major.
    fn td_errors(&self, model: &Model, batch: &RolloutBatch) -> candle_core::Result<Tensor> {
        let (t_n, dev) = (batch.steps, &model.device);
        let rows: Vec<u32> = batch.targets.iter().flat_map(|&t| std::iter::repeat_n(t, t_n + 1)).collect();
        let q_all = model.net.forward(&model.input(&batch.obs, &rows)?)?.q;
        let online: Vec<Vec<f32>> = q_all.detach().to_vec2()?;
        let target = match &self.target {
            // Every row, s₀ included: a time-out at the first step bootstraps from it.
            Some(t) => t.net.forward(&t.input(&batch.obs, &rows)?)?.q.to_vec2()?,
            None => online.clone(),
        };
        let bootstrap: Vec<f32> = online.iter().zip(&target).map(|(o, t)| bootstrap_value(o, t, self.config.double)).collect();
        let y = crate::a2c::n_step_returns(&batch.rewards, &batch.flags, &bootstrap, t_n, self.a2c.config.gamma);
        let step_rows: Vec<u32> = (0..batch.rollouts).flat_map(|b| (0..t_n).map(move |t| (b * (t_n + 1) + t) as u32)).collect();
        let n = step_rows.len();
        let q_s = q_all.index_select(&Tensor::from_vec(step_rows, n, dev)?, 0)?;
        let actions = Tensor::from_slice(&batch.actions, (n, 1), dev)?;
        let q_a = q_s.gather(&actions, 1)?.squeeze(1)?;
        q_a - Tensor::from_vec(y, n, dev)?
    }

    /// The TD loss with each window (rollout) weighted (`None`: all 1), averaged over the steps.
    fn weighted_loss(&self, model: &Model, batch: &RolloutBatch, window_weights: Option<&[f32]>) -> candle_core::Result<(Tensor, UpdateStats)> {
        let td = self.td_errors(model, batch)?;
        let per_step = match self.config.loss {
            TdLoss::Mse => (td.sqr()? * 0.5)?,
            TdLoss::Huber => {
                let a = td.abs()?;
                let quad = a.clamp(0.0f32, 1.0f32)?;
                ((quad.sqr()? * 0.5)? + (a - &quad)?)?
            }
        };
        let n = td.dims1()?;
        let loss = match window_weights {
            None => per_step.mean_all()?,
            Some(w) => {
                let steps: Vec<f32> = w.iter().flat_map(|&w| std::iter::repeat_n(w, batch.steps)).collect();
                (per_step * Tensor::from_vec(steps, n, td.device())?)?.mean_all()?
            }
        };
        let value = loss.to_scalar::<f32>()?;
        // No policy loss or entropy: the Q head is all DQN trains.
        Ok((loss, UpdateStats { loss: value, policy_loss: 0.0, value_loss: value, entropy: 0.0, entropy_weight: 0.0, mean_rho: 1.0, grad_norm: 0.0, samples: n, hbsr: 0.0, least_action_prob: 0.0, action_floor_weight: 0.0 }))
    }

    /// LaBER's step: the batch drawn from the large one `batch` by |δ|, and its weights; `None`
    /// if a TD error is not finite (the caller's guard stops the run, as it would on the loss).
    fn prioritised(&self, model: &Model, batch: &RolloutBatch) -> candle_core::Result<Option<(RolloutBatch, Vec<f32>)>> {
        let td: Vec<f32> = self.td_errors(model, batch)?.detach().to_vec1()?;
        if td.iter().any(|d| !d.is_finite()) {
            return Ok(None);
        }
        let priorities: Vec<f32> = td.chunks(batch.steps).map(|w| w.iter().map(|d| d.abs()).sum::<f32>() / batch.steps as f32).collect();
        let windows = self.config.batch_size.div_ceil(self.config.n_step) as usize;
        let mut rng = StdRng::seed_from_u64(self.seed.rotate_left(17) ^ self.a2c.opt.t.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let (picked, weights) = draw_by_priority(&priorities, windows, &mut rng);
        Ok(Some((batch.select(&picked), weights)))
    }
}

/// LaBER-mean's draw: `k` indices with replacement, each i with probability pᵢ / Σp, and each
/// drawn one's weight p̄ / pᵢ (p̄ the mean priority), so that a weighted mean over the draws has
/// the expectation of the plain mean over all. Uniform draws of weight 1 when every priority is
/// 0 (or not finite). O(n + k log n).
pub fn draw_by_priority(priorities: &[f32], k: usize, rng: &mut impl Rng) -> (Vec<usize>, Vec<f32>) {
    let n = priorities.len();
    let total: f64 = priorities.iter().map(|&p| p as f64).sum();
    if n == 0 || !(total > 0.0 && total.is_finite()) {
        return ((0..k).map(|_| rng.random_range(0..n.max(1))).collect(), vec![1.0; k]);
    }
    let mut cumulative = Vec::with_capacity(n);
    let mut sum = 0.0f64;
    for &p in priorities {
        sum += p as f64;
        cumulative.push(sum);
    }
    let mean = total / n as f64;
    let picked: Vec<usize> = (0..k)
        .map(|_| {
            let u = rng.random::<f64>() * total;
            cumulative.partition_point(|&c| c <= u).min(n - 1)
        })
        .collect();
    let weights = picked.iter().map(|&i| (mean / priorities[i] as f64) as f32).collect();
    (picked, weights)
}

/// A separate network holding `model`'s current weights.
fn copy_of(model: &Model) -> candle_core::Result<Model> {
    let copy = Model::new(model.net.config, 0)?;
    copy.load_flat(&model.flat_params()?)?;
    Ok(copy)
}

impl Algorithm for Dqn {
    fn kind(&self) -> AlgorithmKind {
        AlgorithmKind::Dqn
    }

    /// DQN does not learn from fresh rollouts as such: they reach it through the replay server.
    fn on_policy(&mut self, _model: &Model, _batch: &RolloutBatch, _penalty: &Penalty, _guard: &LossGuard) -> Result<UpdateStats, LearnerError> {
        Err(LearnerError::Usage("dqn learns from replayed transitions (transition_update)".into()))
    }

    fn transition_plan(&self, fresh_steps: usize, stored: &mut dyn FnMut() -> u64) -> Option<TransitionPlan> {
        let steps = if stored() >= self.config.learning_starts { self.steps_for(fresh_steps) } else { 0 };
        let window = self.config.n_step;
        Some(TransitionPlan { windows: self.config.batch_size.div_ceil(window) * self.config.large_batch.max(1), window, steps })
    }

    fn transition_update(&mut self, model: &Model, batch: &RolloutBatch, penalty: &Penalty, guard: &LossGuard) -> Result<UpdateStats, LearnerError> {
        let penalty = penalty()?;
        let (loss, mut stats) = if self.config.large_batch > 1 {
            let Some((drawn, weights)) = self.prioritised(model, batch)? else {
                guard("TD error", f32::NAN)?;
                return Err(LearnerError::NonFinite("a non-finite TD error in the large batch (learner.dqn.large_batch)".into()));
            };
            self.weighted_loss(model, &drawn, Some(&weights))?
        } else {
            self.loss(model, batch)?
        };
        guard("TD loss", stats.loss)?;
        stats.grad_norm = self.a2c.step(&loss, penalty)?;
        if let Some(t) = &self.target {
            if self.a2c.opt.t % self.config.target_update_every == 0 {
                t.load_flat(&model.flat_params()?)?;
            }
        }
        Ok(stats)
    }

    fn behaviour(&self, env_steps: u64) -> Behaviour {
        Behaviour::EpsilonGreedy(epsilon(&self.config, env_steps, self.budget))
    }

    crate::algorithm::optimiser_of_its_a2c!();

    fn save(&self, tensors: &mut HashMap<String, Tensor>, meta: &mut CheckpointMeta) {
        self.a2c.save(tensors, meta);
        if let Some(t) = &self.target {
            tensors.extend(t.sorted_vars().into_iter().map(|(name, v)| (format!("dqn_target.{name}"), v.as_tensor().clone())));
        }
    }

    fn load(&mut self, tensors: &CheckpointTensors, meta: &CheckpointMeta, model: &Model) -> Result<(), LearnerError> {
        self.a2c.load(tensors, meta, model)?;
        let Some(t) = &self.target else { return Ok(()) };
        for (name, var) in t.sorted_vars() {
            let key = format!("dqn_target.{name}");
            if !tensors.contains(&key) {
                tracing::warn!("{}: no target network (written without learner.dqn.target_update_every); it restarts at the weights", tensors.path.display());
                t.load_flat(&model.flat_params()?)?;
                return Ok(());
            }
            var.set(&tensors.get(&key, var.dims())?).map_err(|err| crate::checkpoint::CheckpointError::Tensors { path: tensors.path.clone(), err })?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bellman_targets_by_hand() {
        let (online, target) = ([1.0, 5.0, 2.0], [4.0, 3.0, 6.0]);
        // A terminal step: the reward alone.
        assert_eq!(td_target(1.5, FLAG_DONE, &online, &target, 0.9, false), 1.5);
        // DQN: r + γ max_a Q_target(s′, a) = 1 + 0.9 · 6.
        assert!((td_target(1.0, 0, &online, &target, 0.9, false) - 6.4).abs() < 1e-6);
        // Double DQN: the online network's greedy action (1) valued by the target network (3).
        assert!((td_target(1.0, 0, &online, &target, 0.9, true) - 3.7).abs() < 1e-6);
        // A time-out bootstraps (its s′ stands in from s, see the replay server's transitions).
        assert!((td_target(1.0, opr_proto::traj::FLAG_TRUNCATED, &online, &target, 0.5, false) - 4.0).abs() < 1e-6);
    }

    #[test]
    fn laber_draws_by_priority_and_its_weights_undo_the_bias() {
        // By hand: priorities 1 and 3 are drawn 1/4 and 3/4 of the time, weighted p̄/p = 2 and 2/3.
        let mut rng = StdRng::seed_from_u64(7);
        let (picked, weights) = draw_by_priority(&[1.0, 3.0], 40_000, &mut rng);
        let share_of_1 = picked.iter().filter(|&&i| i == 1).count() as f64 / 40_000.0;
        assert!((share_of_1 - 0.75).abs() < 0.01, "{share_of_1}");
        for (&i, &w) in picked.iter().zip(&weights) {
            assert!((w - [2.0, 2.0 / 3.0][i]).abs() < 1e-6);
        }
        // A weighted mean over the draws estimates the plain mean over all (here of f(i) = i²):
        // the step LaBER takes is, in expectation, the uniform batch's.
        let priorities: Vec<f32> = (0..50).map(|i| 0.1 + (i % 7) as f32).collect();
        let (picked, weights) = draw_by_priority(&priorities, 200_000, &mut rng);
        let estimate = picked.iter().zip(&weights).map(|(&i, &w)| w as f64 * (i * i) as f64).sum::<f64>() / picked.len() as f64;
        let mean = (0..50).map(|i| (i * i) as f64).sum::<f64>() / 50.0;
        assert!((estimate / mean - 1.0).abs() < 0.02, "{estimate} vs {mean}");
        // Priorities that are all 0 (a converged batch) fall back to uniform draws of weight 1.
        let (picked, weights) = draw_by_priority(&[0.0; 4], 1000, &mut rng);
        assert!(weights.iter().all(|&w| w == 1.0) && (0..4).all(|i| picked.contains(&i)));
    }

    #[test]
    fn a_laber_step_trains_on_the_windows_it_draws_from_the_large_batch() {
        // Two windows, one with a large TD error and one with none: m = 2 asks for both, and the
        // batch of one that is trained on is (almost always) the first.
        let net = crate::net::NetConfig::mlp(2, 2, 1, 4);
        let model = Model::new(net, 3).unwrap();
        let a2c = A2c::new(&model, crate::a2c::A2cConfig { gamma: 0.5, ..Default::default() }).unwrap();
        let config = DqnConfig { batch_size: 1, large_batch: 2, target_update_every: 0, double: false, learning_starts: 0, ..Default::default() };
        let dqn = Dqn::new(a2c, config, &model, 100, 1).unwrap();
        assert_eq!(dqn.transition_plan(64, &mut || 10).unwrap().windows, 2, "m × the batch is asked for");
        let obs = vec![0.3, -0.2, 0.7, 0.1, -0.5, 0.4, 0.9, -0.8];
        let q: Vec<Vec<f32>> = model.net.forward(&model.input(&obs, &[0; 4]).unwrap()).unwrap().q.to_vec2().unwrap();
        // Window 1's reward makes its TD error exactly 0 (terminal: y = r = Q(s, a)).
        let batch = RolloutBatch { steps: 1, obs_len: 2, rollouts: 2, obs, targets: vec![0, 0], actions: vec![0, 1], rewards: vec![100.0, q[2][1]], flags: vec![FLAG_DONE, FLAG_DONE], mu_taken: vec![0.5; 2], policy_versions: vec![0; 2], hosts: vec![0; 2], ..Default::default() };
        let (drawn, weights) = dqn.prioritised(&model, &batch).unwrap().expect("finite TD errors");
        assert_eq!((drawn.rollouts, drawn.rewards.clone(), drawn.obs.len()), (1, vec![100.0], 4));
        // p̄ / p of the window with all the error: (|δ| / 2) / |δ|.
        assert!((weights[0] - 0.5).abs() < 1e-6, "{weights:?}");
        assert_eq!(batch.select(&[1, 1, 0]).actions, vec![1, 1, 0]);
    }

    #[test]
    fn epsilon_falls_linearly_over_its_share_of_the_budget_then_stays() {
        let c = DqnConfig { epsilon_start: 1.0, epsilon_end: 0.1, epsilon_fraction: 0.5, ..Default::default() };
        assert_eq!(epsilon(&c, 0, 1000), 1.0);
        assert!((epsilon(&c, 250, 1000) - 0.55).abs() < 1e-6);
        assert!((epsilon(&c, 500, 1000) - 0.1).abs() < 1e-6);
        assert!((epsilon(&c, 900, 1000) - 0.1).abs() < 1e-6);
    }

    #[test]
    fn no_gradient_steps_until_the_replay_holds_learning_starts_transitions() {
        let net = crate::net::NetConfig::mlp(2, 2, 1, 4);
        let model = Model::new(net, 3).unwrap();
        let a2c = A2c::new(&model, crate::a2c::A2cConfig::default()).unwrap();
        let dqn = Dqn::new(a2c, DqnConfig { batch_size: 64, replay_ratio: 4.0, learning_starts: 1000, ..Default::default() }, &model, 100, 1).unwrap();
        // 640 fresh steps at ratio 4 and batch 64: 40 gradient steps, once the replay is full enough.
        let plan = |windows, window, steps| Some(TransitionPlan { windows, window, steps });
        assert_eq!(dqn.transition_plan(640, &mut || 999), plan(64, 1, 0));
        assert_eq!(dqn.transition_plan(640, &mut || 1000), plan(64, 1, 40));
        // A replay server restarted mid-run holds few transitions again, however long the run.
        assert_eq!(dqn.transition_plan(640, &mut || 12), plan(64, 1, 0));
        // 3-step windows: 22 of them (66 transitions) per gradient step.
        let a2c = A2c::new(&model, crate::a2c::A2cConfig::default()).unwrap();
        let dqn = Dqn::new(a2c, DqnConfig { batch_size: 64, replay_ratio: 4.0, learning_starts: 1000, n_step: 3, ..Default::default() }, &model, 100, 1).unwrap();
        assert_eq!(dqn.transition_plan(640, &mut || 1000), plan(22, 3, 40));
    }

    #[test]
    fn the_td_loss_of_a_transition_by_hand() {
        // One transition, no target network: the loss is the Huber loss of Q(s, a) − (r + γ max Q(s′)).
        let net = crate::net::NetConfig::mlp(2, 2, 1, 4);
        let model = Model::new(net, 3).unwrap();
        let a2c = A2c::new(&model, crate::a2c::A2cConfig { gamma: 0.5, ..Default::default() }).unwrap();
        let dqn = Dqn::new(a2c, DqnConfig { target_update_every: 0, double: false, ..Default::default() }, &model, 100, 1).unwrap();
        let obs = vec![0.3, -0.2, 0.7, 0.1];
        let batch = RolloutBatch { steps: 1, obs_len: 2, rollouts: 1, obs: obs.clone(), targets: vec![0], actions: vec![1], rewards: vec![2.0], flags: vec![0], mu_taken: vec![0.5], policy_versions: vec![0], hosts: vec![0], ..Default::default() };
        let (_, stats) = dqn.loss(&model, &batch).unwrap();
        let q: Vec<Vec<f32>> = model.net.forward(&model.input(&obs, &[0, 0]).unwrap()).unwrap().q.to_vec2().unwrap();
        let y = 2.0 + 0.5 * q[1][0].max(q[1][1]);
        let d = (q[0][1] - y).abs();
        let huber = if d <= 1.0 { 0.5 * d * d } else { d - 0.5 };
        assert!((stats.loss - huber).abs() < 1e-5, "{} vs {huber}", stats.loss);
    }

    #[test]
    fn n_step_targets_of_a_window_by_hand() {
        // One window of 3 steps, no target network, squared loss, γ 0.5: each step's target is its
        // return to the window's end plus the discounted max Q of the row after it.
        let net = crate::net::NetConfig::mlp(2, 2, 1, 4);
        let model = Model::new(net, 5).unwrap();
        let a2c = A2c::new(&model, crate::a2c::A2cConfig { gamma: 0.5, ..Default::default() }).unwrap();
        let dqn = Dqn::new(a2c, DqnConfig { target_update_every: 0, double: false, loss: TdLoss::Mse, n_step: 3, ..Default::default() }, &model, 100, 1).unwrap();
        let obs = vec![0.3, -0.2, 0.7, 0.1, -0.5, 0.4, 0.9, -0.8];
        let q: Vec<Vec<f32>> = model.net.forward(&model.input(&obs, &[0; 4]).unwrap()).unwrap().q.to_vec2().unwrap();
        let max = |r: usize| q[r][0].max(q[r][1]);
        let actions = [1u32, 0, 1];
        let loss_of = |flags: Vec<u8>| {
            let batch = RolloutBatch { steps: 3, obs_len: 2, rollouts: 1, obs: obs.clone(), targets: vec![0], actions: actions.to_vec(), rewards: vec![1.0, 2.0, 3.0], flags, mu_taken: vec![0.5; 3], policy_versions: vec![0], hosts: vec![0], ..Default::default() };
            dqn.loss(&model, &batch).unwrap().1.loss
        };
        let mse = |y: [f32; 3]| (0..3).map(|t| 0.5 * (q[t][actions[t] as usize] - y[t]).powi(2)).sum::<f32>() / 3.0;
        let tail = 3.0 + 0.5 * max(3);
        let cases = [
            (vec![0, 0, 0], [1.0 + 0.5 * (2.0 + 0.5 * tail), 2.0 + 0.5 * tail, tail]),
            // A terminal step at 1 cuts the return there.
            (vec![0, FLAG_DONE, 0], [1.0 + 0.5 * 2.0, 2.0, tail]),
            // A time-out at 0 bootstraps from its own row.
            (vec![opr_proto::traj::FLAG_TRUNCATED, 0, 0], [1.0 + 0.5 * max(0), 2.0 + 0.5 * tail, tail]),
        ];
        for (flags, y) in cases {
            let (got, want) = (loss_of(flags.clone()), mse(y));
            assert!((got - want).abs() < 1e-5, "{flags:?}: {got} vs {want}");
        }
    }
}
