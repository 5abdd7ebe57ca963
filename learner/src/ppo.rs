//! PPO (Schulman et al. 2017) as seed 002 configures it: the clipped surrogate (ε 0.2), GAE
//! (λ 0.95), a value loss, an entropy bonus (0.03), several epochs of minibatches over each batch,
//! advantages normalised per batch. The probability ratio is π/μ against the behaviour policy μ the
//! actors recorded with every step, so lagging asynchronous actors are clipped like stale data.

use crate::a2c::{A2c, RolloutBatch, UpdateStats};
use crate::algorithm::{Algorithm, AlgorithmKind, LossGuard, Penalty};
use crate::checkpoint::{CheckpointMeta, CheckpointTensors};
use crate::error::LearnerError;
use crate::net::Model;
use candle_core::{Tensor, D};
use opr_proto::traj::{FLAG_DONE, FLAG_TRUNCATED};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// `[learner.ppo]`; the learning rate, γ, the value weight and the gradient clip are `learner.a2c`'s.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// ε of the clipped surrogate: the ratio π/μ counts only within [1 − ε, 1 + ε].
    pub clip: f32,
    /// λ of generalised advantage estimation.
    pub gae_lambda: f32,
    /// Passes over each batch.
    pub epochs: usize,
    /// Minibatches per pass (of whole rollouts; at most the batch's rollouts).
    pub minibatches: usize,
    pub entropy_coef: f32,
    /// Advantages to mean 0, standard deviation 1 over the batch.
    pub normalize_advantages: bool,
    /// Adam's learning rate for PPO (0: `learner.a2c.lr`, which A2C and ACER use): PPO takes
    /// several steps per batch, so a rate tuned for A2C's one can be too large for it.
    pub lr: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self { clip: 0.2, gae_lambda: 0.95, epochs: 4, minibatches: 4, entropy_coef: 0.03, normalize_advantages: true, lr: 0.0 }
    }
}

/// GAE advantages, rollout by rollout (agent-major, as in [`RolloutBatch`]; `values` has each
/// rollout's T + 1 rows): δ_t = r_t + γV(s_{t+1}) − V(s_t), A_t = δ_t + γλA_{t+1}. A terminal step
/// has no future (δ_t = r_t − V(s_t)); after a time-out the next row is the next episode's, so, as
/// in [`crate::a2c::n_step_returns`], V(s_t) stands in for V(s_{t+1}). Both cut the sum.
pub fn gae(rewards: &[f32], flags: &[u8], values: &[f32], steps: usize, gamma: f32, lambda: f32) -> Vec<f32> {
    let mut out = vec![0.0; rewards.len()];
    for b in 0..rewards.len() / steps {
        let v = |t: usize| values[b * (steps + 1) + t];
        let mut carry = 0.0;
        for t in (0..steps).rev() {
            let i = b * steps + t;
            let (next, cut) = if flags[i] & FLAG_DONE != 0 {
                (0.0, true)
            } else if flags[i] & FLAG_TRUNCATED != 0 {
                (v(t), true)
            } else {
                (v(t + 1), false)
            };
            let delta = rewards[i] + gamma * next - v(t);
            carry = if cut { delta } else { delta + gamma * lambda * carry };
            out[i] = carry;
        }
    }
    out
}

/// The clipped surrogate of one step: min(ρA, clip(ρ, 1 − ε, 1 + ε)A).
pub fn clipped_surrogate(ratio: f32, advantage: f32, clip: f32) -> f32 {
    (ratio * advantage).min(ratio.clamp(1.0 - clip, 1.0 + clip) * advantage)
}

pub struct Ppo {
    /// The optimiser and the shared hyperparameters (`learner.a2c`).
    a2c: A2c,
    config: PpoConfig,
    /// The run's seed (the minibatch shuffle's, with the step count).
    seed: u64,
}

impl Ppo {
    pub fn new(a2c: A2c, config: PpoConfig, seed: u64) -> Self {
        Self { a2c, config, seed }
    }

    /// The loss of the rollouts `which` of `batch`, with their advantages and returns (indexed
    /// like the batch's steps).
    fn minibatch_loss(&self, model: &Model, batch: &RolloutBatch, which: &[usize], adv: &[f32], returns: &[f32]) -> candle_core::Result<(Tensor, UpdateStats)> {
        let (t_n, o, dev) = (batch.steps, batch.obs_len, &model.device);
        let obs: Vec<f32> = which.iter().flat_map(|&b| batch.obs[b * (t_n + 1) * o..(b * (t_n + 1) + t_n) * o].iter().copied()).collect();
        let targets: Vec<u32> = which.iter().flat_map(|&b| std::iter::repeat_n(batch.targets[b], t_n)).collect();
        let steps: Vec<usize> = which.iter().flat_map(|&b| b * t_n..(b + 1) * t_n).collect();
        let pick = |xs: &[f32]| -> Vec<f32> { steps.iter().map(|&i| xs[i]).collect() };
        let n = steps.len();
        let heads = model.net.forward(&model.input(&obs, &targets)?)?;
        let actions = Tensor::from_vec(steps.iter().map(|&i| batch.actions[i]).collect::<Vec<u32>>(), (n, 1), dev)?;
        let log_pi_a = heads.log_pi.gather(&actions, 1)?.squeeze(1)?;
        let q_a = heads.q.gather(&actions, 1)?.squeeze(1)?;
        let log_mu = Tensor::from_vec(pick(&batch.mu_taken).iter().map(|m| m.max(1e-8).ln()).collect::<Vec<f32>>(), n, dev)?;
        let ratio = (log_pi_a - log_mu)?.exp()?;
        let adv_t = Tensor::from_vec(pick(adv), n, dev)?;
        let clipped = ratio.clamp(1.0 - self.config.clip, 1.0 + self.config.clip)?;
        let surrogate = (&ratio * &adv_t)?.minimum(&(clipped * &adv_t)?)?;
        let policy_loss = surrogate.mean_all()?.neg()?;
        let critic = self.a2c.config.critic.estimate(&heads.pi, &heads.q, q_a)?;
        let value_loss = ((Tensor::from_vec(pick(returns), n, dev)? - critic)?.sqr()?.mean_all()? * 0.5)?;
        let entropy = (&heads.pi * &heads.log_pi)?.sum(D::Minus1)?.mean_all()?.neg()?;
        let loss = ((&policy_loss + (&value_loss * self.a2c.config.value_coef as f64)?)? - (&entropy * self.config.entropy_coef as f64)?)?;
        let stats = UpdateStats {
            loss: loss.to_scalar()?,
            policy_loss: policy_loss.to_scalar()?,
            value_loss: value_loss.to_scalar()?,
            entropy: entropy.to_scalar()?,
            entropy_weight: self.config.entropy_coef,
            hbsr: 0.0,
            least_action_prob: 0.0,
            action_floor_weight: 0.0,
            mean_rho: ratio.mean_all()?.to_scalar()?,
            grad_norm: 0.0,
            samples: n,
        };
        Ok((loss, stats))
    }

    /// Advantages and returns of the batch under the weights before its first step.
    fn advantages(&self, model: &Model, batch: &RolloutBatch) -> candle_core::Result<(Vec<f32>, Vec<f32>)> {
        let t_n = batch.steps;
        let rows: Vec<u32> = batch.targets.iter().flat_map(|&t| std::iter::repeat_n(t, t_n + 1)).collect();
        let values: Vec<f32> = model.net.forward(&model.input(&batch.obs, &rows)?)?.value()?.to_vec1()?;
        let (mut adv, returns) = crate::a2c::advantages(batch, &values, self.a2c.config.gamma, self.config.gae_lambda, self.a2c.config.novelty_bonus);
        if self.config.normalize_advantages && adv.len() > 1 {
            let mean = adv.iter().sum::<f32>() / adv.len() as f32;
            let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / adv.len() as f32).sqrt();
            adv.iter_mut().for_each(|a| *a = (*a - mean) / (std + 1e-8));
        }
        Ok((adv, returns))
    }
}

impl Algorithm for Ppo {
    fn kind(&self) -> AlgorithmKind {
        AlgorithmKind::Ppo
    }

    /// `epochs` passes of `minibatches` steps over the batch, rollouts shuffled each pass by a
    /// generator seeded with the run's seed and the optimiser's step count (in every checkpoint:
    /// a resumed run shuffles alike). EWC's penalty joins every step, at that step's weights.
    /// The statistics are the last step's, over the whole batch's sample count.
    fn on_policy(&mut self, model: &Model, batch: &RolloutBatch, penalty: &Penalty, guard: &LossGuard) -> Result<UpdateStats, LearnerError> {
        let (adv, returns) = self.advantages(model, batch)?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(self.seed.rotate_left(32) ^ self.a2c.opt.t ^ 0x9e37_79b9);
        let mut order: Vec<usize> = (0..batch.rollouts).collect();
        let per = batch.rollouts.div_ceil(self.config.minibatches.clamp(1, batch.rollouts.max(1)));
        let mut last = None;
        for _ in 0..self.config.epochs {
            order.shuffle(&mut rng);
            for which in order.chunks(per) {
                let (loss, mut stats) = self.minibatch_loss(model, batch, which, &adv, &returns)?;
                guard("on-policy loss", stats.loss)?;
                stats.grad_norm = self.a2c.step(&loss, penalty()?)?;
                last = Some(stats);
            }
        }
        let mut stats = last.ok_or_else(|| LearnerError::Usage("PPO with 0 epochs".into()))?;
        stats.samples = batch.samples();
        Ok(stats)
    }

    crate::algorithm::optimiser_of_its_a2c!();

    fn save(&self, tensors: &mut HashMap<String, Tensor>, meta: &mut CheckpointMeta) {
        self.a2c.save(tensors, meta);
    }

    fn load(&mut self, tensors: &CheckpointTensors, meta: &CheckpointMeta, model: &Model) -> Result<(), LearnerError> {
        self.a2c.load(tensors, meta, model)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_by_hand() {
        // One rollout of 3 steps, V = [1, 2, 3] and the bootstrap V(s_3) = 10; γ 0.5, λ 0.5.
        let values = [1.0, 2.0, 3.0, 10.0];
        let r = [1.0, 1.0, 1.0];
        // δ = r + γV' − V: 1 + 1 − 1 = 1, 1 + 1.5 − 2 = 0.5, 1 + 5 − 3 = 3.
        let a = gae(&r, &[0, 0, 0], &values, 3, 0.5, 0.5);
        assert_eq!(a, vec![1.0 + 0.25 * (0.5 + 0.25 * 3.0), 0.5 + 0.25 * 3.0, 3.0]);
        // λ = 1 gives the n-step return minus V (the A2C advantage).
        let a1 = gae(&r, &[0, 0, 0], &values, 3, 0.5, 1.0);
        let n = crate::a2c::n_step_returns(&r, &[0, 0, 0], &values, 3, 0.5);
        assert!(a1.iter().zip(&n).zip(&values).all(|((a, r), v)| (a - (r - v)).abs() < 1e-6));
        // A terminal step at t = 1: δ_1 = 1 − 2 = −1 and nothing flows back past it.
        assert_eq!(gae(&r, &[0, FLAG_DONE, 0], &values, 3, 0.5, 0.5), vec![1.0 + 0.25 * -1.0, -1.0, 3.0]);
        // A time-out at t = 1: V(s_1) stands in for V(s_2): δ_1 = 1 + 1 − 2 = 0.
        assert_eq!(gae(&r, &[0, FLAG_TRUNCATED, 0], &values, 3, 0.5, 0.5), vec![1.0, 0.0, 3.0]);
        // Two rollouts are independent.
        let two = gae(&[1.0, 1.0, 1.0, 1.0, 1.0, 1.0], &[0; 6], &[1.0, 2.0, 3.0, 10.0, 1.0, 2.0, 3.0, 10.0], 3, 0.5, 0.5);
        assert_eq!(two[..3], two[3..]);
    }

    #[test]
    fn the_minibatch_loss_is_the_clipped_surrogate_of_each_step() {
        let model = Model::new(crate::net::NetConfig::mlp(3, 2, 1, 8), 1).unwrap();
        // One rollout of 3 steps; μ of the taken actions far from π, so some ratios clip.
        let obs = vec![0.1, -0.2, 0.3, 0.5, 0.0, -0.4, -0.3, 0.2, 0.1, 0.0, 0.0, 0.0];
        let batch = RolloutBatch { steps: 3, obs_len: 3, rollouts: 1, obs: obs.clone(), targets: vec![0], actions: vec![0, 1, 1], rewards: vec![1.0; 3], flags: vec![0; 3], mu_taken: vec![0.9, 0.05, 0.5], policy_versions: vec![0], hosts: vec![0], ..Default::default() };
        let ppo = Ppo::new(A2c::new(&model, Default::default()).unwrap(), PpoConfig { clip: 0.2, ..Default::default() }, 1);
        let (adv, returns) = (vec![1.5, -2.0, 0.7], vec![1.0, 2.0, 3.0]);
        let (_, stats) = ppo.minibatch_loss(&model, &batch, &[0], &adv, &returns).unwrap();
        let pi: Vec<Vec<f32>> = model.net.forward(&model.input(&obs[..9], &[0, 0, 0]).unwrap()).unwrap().pi.to_vec2().unwrap();
        let expected = -(0..3).map(|t| clipped_surrogate(pi[t][batch.actions[t] as usize] / batch.mu_taken[t], adv[t], 0.2)).sum::<f32>() / 3.0;
        assert!((stats.policy_loss - expected).abs() < 1e-5, "{} vs {expected}", stats.policy_loss);
        // π ≈ 0.5 against μ 0.05: that ratio is far above 1 + ε, so clipping bit.
        assert!(pi[1][1] / 0.05 > 1.2);
    }

    #[test]
    fn the_surrogate_is_clipped_on_the_side_that_would_gain() {
        // A > 0: gains above 1 + ε do not count; a ratio below 1 − ε still loses in full.
        assert_eq!(clipped_surrogate(1.5, 2.0, 0.2), 1.2 * 2.0);
        assert_eq!(clipped_surrogate(0.5, 2.0, 0.2), 0.5 * 2.0);
        // A < 0: the other way round.
        assert_eq!(clipped_surrogate(0.5, -2.0, 0.2), 0.8 * -2.0);
        assert_eq!(clipped_surrogate(1.5, -2.0, 0.2), 1.5 * -2.0);
        assert_eq!(clipped_surrogate(1.1, 3.0, 0.2), 1.1 * 3.0);
    }
}
