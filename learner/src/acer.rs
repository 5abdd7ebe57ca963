//! Off-policy ACER on stored episodes, with CLEAR's cloning terms (DESIGN.md §3) — the replay half
//! of Optimal Policy Replay. The targets are computed on the CPU from detached values; the losses
//! are candle tensors.
//!
//! Walking an episode backwards, with ρ(a) = π(a|x)/μ(a|x):
//! `Q_ret ← r + γ·Q_ret` is the target of step t, then `Q_ret ← min(1, ρ(a_t))·(Q_ret − Q(x_t,a_t)) + V(x_t)`;
//! Q_ret starts at 0 after a terminal Done and at V(x_T) after a time-out.
//! Policy: `min(c, ρ(a_t))·(Q_ret − V)·∇log π(a_t)` + bias correction
//! `Σ_a [1 − c/ρ(a)]₊ π(a)(Q(x,a) − V(x))·∇log π(a)`; critic `½(Q_ret − Q(x,a))²`;
//! CLEAR `0.01·KL(μ ‖ π) + 0.005·(V − V_stored)²`.

use crate::a2c::{A2c, RolloutBatch, UpdateStats};
use crate::algorithm::{Algorithm, AlgorithmKind, LossGuard, Penalty};
use crate::checkpoint::{CheckpointError, CheckpointMeta, CheckpointTensors};
use crate::error::LearnerError;
use crate::net::{Model, NetConfig, Sequences};
use std::collections::HashMap;
use candle_core::{Result, Tensor, D};
use rand::Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcerConfig {
    pub gamma: f32,
    /// Truncation c of the importance weight (ACER: 10).
    pub truncation: f32,
    pub entropy_coef: f32,
    pub q_coef: f32,
    /// CLEAR's policy cloning weight on KL(μ ‖ π).
    pub kl_coef: f32,
    /// CLEAR's value cloning weight on (V − V_stored)².
    pub value_clone_coef: f32,
    /// ACER's trust region: the policy part of the gradient (with respect to π) is projected so
    /// that it moves KL(π_avg ‖ π) by at most `trust_delta`; π_avg is an average network,
    /// θ_avg ← α·θ_avg + (1 − α)·θ after every update (α = `trust_alpha`).
    pub trust_region: bool,
    pub trust_delta: f32,
    pub trust_alpha: f32,
}

impl Default for AcerConfig {
    fn default() -> Self {
        Self { gamma: 0.99, truncation: 10.0, entropy_coef: 0.01, q_coef: 0.5, kl_coef: 0.01, value_clone_coef: 0.005, trust_region: false, trust_delta: 1.0, trust_alpha: 0.99 }
    }
}

/// Retrace targets Q_ret for every step of one episode (see the module docs). O(T).
/// `bootstrap` is V(x_T), used when the episode was cut by the time limit (`terminal` false).
pub fn retrace_targets(rewards: &[f32], q_taken: &[f32], values: &[f32], rho_taken: &[f32], gamma: f32, terminal: bool, bootstrap: f32) -> Vec<f32> {
    let mut q_ret = if terminal { 0.0 } else { bootstrap };
    let mut out = vec![0.0; rewards.len()];
    for t in (0..rewards.len()).rev() {
        q_ret = rewards[t] + gamma * q_ret;
        out[t] = q_ret;
        q_ret = rho_taken[t].min(1.0) * (q_ret - q_taken[t]) + values[t];
    }
    out
}

/// ACER's trust-region projection of one state's gradient `g` (of the objective, with respect to
/// the policy's probabilities) given `k` = ∇KL(π_avg ‖ π): z = g − max(0, (kᵀg − δ)/‖k‖²)·k.
pub fn project_trust_region(g: &[f32], k: &[f32], delta: f32) -> Vec<f32> {
    let kg: f32 = k.iter().zip(g).map(|(a, b)| a * b).sum();
    let kk: f32 = k.iter().map(|a| a * a).sum::<f32>().max(1e-12);
    let scale = ((kg - delta) / kk).max(0.0);
    g.iter().zip(k).map(|(g, k)| g - scale * k).collect()
}

/// `[1 − c/ρ]₊` for each ρ: the weight of the bias-correction term.
pub fn bias_correction_weights(rho: &[f32], c: f32) -> Vec<f32> {
    rho.iter().map(|&r| if r > 0.0 { (1.0 - c / r).max(0.0) } else { 0.0 }).collect()
}

/// KL(μ ‖ π) = Σ_a μ(a) (log μ(a) − log π(a)) for one state.
pub fn kl_mu_pi(mu: &[f32], pi: &[f32]) -> f32 {
    mu.iter().zip(pi).filter(|(m, _)| **m > 0.0).map(|(m, p)| m * (m.ln() - p.max(1e-12).ln())).sum()
}

/// k ~ Poisson(r) (Knuth's method; r is small: the replay ratio).
pub fn poisson(rng: &mut impl Rng, r: f64) -> u32 {
    let limit = (-r).exp();
    let (mut k, mut p) = (0u32, 1.0f64);
    loop {
        p *= rng.random::<f64>();
        if p <= limit {
            return k;
        }
        k += 1;
    }
}

/// One stored episode, decoded for the network.
#[derive(Clone, Debug, Default)]
pub struct StoredEpisodeBatch {
    /// T+1 observations (f32, decoded), row-major.
    pub obs: Vec<f32>,
    pub target: u32,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    /// μ(·|x_t), T × N.
    pub mu: Vec<f32>,
    /// Q(x_t,·) as the actor computed it, T × N.
    pub q_stored: Vec<f32>,
    /// Ended by the world's rules (Done), not by the time limit.
    pub terminal: bool,
}

impl StoredEpisodeBatch {
    /// Decodes a validated episode message (1 agent × T steps). O(episode).
    pub fn from_view(v: &opr_proto::traj::TrajView) -> Self {
        let s = v.shape;
        let obs = match s.obs_dtype {
            opr_proto::traj::ObsDtype::F32 => v.obs_f32().to_vec(),
            opr_proto::traj::ObsDtype::U8 => v.obs_bytes().iter().map(|&x| x as f32 / 255.0).collect(),
        };
        Self {
            obs,
            target: v.header.target_id,
            actions: v.actions().iter().map(|&a| a as u32).collect(),
            rewards: v.rewards().to_vec(),
            mu: v.mu().to_vec(),
            q_stored: v.q().to_vec(),
            terminal: v.flags().last().is_some_and(|f| f & opr_proto::traj::FLAG_DONE != 0),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct AcerStats {
    pub loss: f32,
    pub policy_loss: f32,
    pub bias_loss: f32,
    pub q_loss: f32,
    pub kl: f32,
    pub value_clone: f32,
    pub mean_rho: f32,
    pub steps: usize,
}

/// The ACER + CLEAR loss of a batch of episodes (one forward pass over all their observations),
/// averaged over their steps. The caller steps the optimiser.
/// With `average` (the trust region's average network), the policy terms' gradient is projected.
pub fn acer_loss(model: &Model, eps: &[StoredEpisodeBatch], cfg: &AcerConfig, average: Option<&Model>) -> Result<(Tensor, AcerStats)> {
    let n = model.net.config.num_actions;
    let dev = &model.device;
    let obs: Vec<f32> = eps.iter().flat_map(|e| e.obs.iter().copied()).collect();
    let row_targets: Vec<u32> = eps.iter().flat_map(|e| std::iter::repeat_n(e.target, e.actions.len() + 1)).collect();
    let input = model.input(&obs, &row_targets)?;
    // A recurrent network replays each stored episode from its start, from a zero state.
    let forward = |m: &Model| if m.net.is_recurrent() { m.net.forward_sequences(&input, &Sequences::episodes(eps.iter().map(|e| e.actions.len() + 1).collect())) } else { m.net.forward(&input) };
    let heads = forward(model)?;
    let values_all: Vec<f32> = heads.value()?.detach().to_vec1()?;
    let pi_all: Vec<f32> = heads.pi.detach().flatten_all()?.to_vec1()?;
    let q_all: Vec<f32> = heads.q.detach().flatten_all()?.to_vec1()?;

    // Per step (over all episodes): the row it reads, ρ(·), targets and weights.
    let (mut rows, mut actions, mut w, mut g, mut q_ret_all, mut mu, mut q_stored) = (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
    let mut rho_sum = 0.0f32;
    let mut row0 = 0usize;
    for ep in eps {
        let t_n = ep.actions.len();
        let rho: Vec<f32> = (0..t_n * n).map(|i| pi_all[row0 * n + i] / ep.mu[i].max(1e-8)).collect();
        let rho_taken: Vec<f32> = (0..t_n).map(|t| rho[t * n + ep.actions[t] as usize]).collect();
        let q_taken: Vec<f32> = (0..t_n).map(|t| q_all[(row0 + t) * n + ep.actions[t] as usize]).collect();
        let values = &values_all[row0..row0 + t_n + 1];
        let q_ret = retrace_targets(&ep.rewards, &q_taken, &values[..t_n], &rho_taken, cfg.gamma, ep.terminal, values[t_n]);
        let bc = bias_correction_weights(&rho, cfg.truncation);
        for t in 0..t_n {
            rows.push((row0 + t) as u32);
            actions.push(ep.actions[t]);
            w.push(rho_taken[t].min(cfg.truncation) * (q_ret[t] - values[t]));
            for a in 0..n {
                let i = t * n + a;
                g.push(bc[i] * pi_all[(row0 + t) * n + a] * (q_all[(row0 + t) * n + a] - values[t]));
            }
            rho_sum += rho_taken[t];
        }
        q_ret_all.extend(q_ret);
        mu.extend_from_slice(&ep.mu);
        q_stored.extend_from_slice(&ep.q_stored);
        row0 += t_n + 1;
    }
    let steps = rows.len();
    if steps == 0 {
        candle_core::bail!("no steps in the episode batch");
    }
    let rows = Tensor::from_vec(rows, steps, dev)?;
    let log_pi = heads.log_pi.index_select(&rows, 0)?;
    let pi = heads.pi.index_select(&rows, 0)?;
    let q = heads.q.index_select(&rows, 0)?;
    let actions_t = Tensor::from_slice(&actions, (steps, 1), dev)?;
    let log_pi_a = log_pi.gather(&actions_t, 1)?.squeeze(1)?;
    let q_a = q.gather(&actions_t, 1)?.squeeze(1)?;

    let policy_loss = (log_pi_a * Tensor::from_slice(&w, steps, dev)?)?.mean_all()?.neg()?;
    let bias_loss = (&log_pi * Tensor::from_slice(&g, (steps, n), dev)?)?.sum(D::Minus1)?.mean_all()?.neg()?;
    let q_loss = ((Tensor::from_vec(q_ret_all, steps, dev)? - q_a)?.sqr()?.mean_all()? * 0.5)?;
    let entropy = (&pi * &log_pi)?.sum(D::Minus1)?.mean_all()?.neg()?;

    let mu = Tensor::from_vec(mu, (steps, n), dev)?;
    let kl = (&mu * (mu.clamp(1e-12, 1.0)?.log()? - &log_pi)?)?.sum(D::Minus1)?.mean_all()?;
    let v = (&pi * &q)?.sum(D::Minus1)?;
    let v_stored = (&mu * Tensor::from_vec(q_stored, (steps, n), dev)?)?.sum(D::Minus1)?;
    let value_clone = (v - v_stored)?.sqr()?.mean_all()?;

    let policy_part = match average {
        None => ((&policy_loss + &bias_loss)? - (&entropy * cfg.entropy_coef as f64)?)?,
        Some(avg) => {
            // The policy part's gradient with respect to π, per step (times the step count),
            // projected, and applied through a surrogate Σ ∇·π.
            let pi_avg: Vec<f32> = forward(avg)?.pi.index_select(&rows, 0)?.flatten_all()?.to_vec1()?;
            let pi_steps: Vec<f32> = pi.detach().flatten_all()?.to_vec1()?;
            let mut grad = Vec::with_capacity(steps * n);
            for r in 0..steps {
                let p = &pi_steps[r * n..(r + 1) * n];
                let obj: Vec<f32> = (0..n)
                    .map(|a| {
                        let pa = p[a].max(1e-8);
                        let taken = if a as u32 == actions[r] { w[r] / pa } else { 0.0 };
                        taken + g[r * n + a] / pa - cfg.entropy_coef * (pa.ln() + 1.0)
                    })
                    .collect();
                let k: Vec<f32> = (0..n).map(|a| -pi_avg[r * n + a] / p[a].max(1e-8)).collect();
                grad.extend(project_trust_region(&obj, &k, cfg.trust_delta).into_iter().map(|z| -z / steps as f32));
            }
            (&pi * Tensor::from_vec(grad, (steps, n), dev)?)?.sum_all()?
        }
    };
    let loss = (policy_part + (&q_loss * cfg.q_coef as f64)?)?;
    let loss = ((loss + (&kl * cfg.kl_coef as f64)?)? + (&value_clone * cfg.value_clone_coef as f64)?)?;
    let stats = AcerStats {
        loss: loss.to_scalar()?,
        policy_loss: policy_loss.to_scalar()?,
        bias_loss: bias_loss.to_scalar()?,
        q_loss: q_loss.to_scalar()?,
        kl: kl.to_scalar()?,
        value_clone: value_clone.to_scalar()?,
        mean_rho: rho_sum / steps as f32,
        steps,
    };
    Ok((loss, stats))
}

/// OPR's learner: A2C on fresh rollouts and ACER + CLEAR on replayed episodes, one optimiser; with
/// `trust_region`, an average network that follows the weights after every step.
pub struct Acer {
    a2c: A2c,
    config: AcerConfig,
    average: Option<Model>,
}

impl Acer {
    /// The average network (with a trust region) starts at the weights `seed` gives `net`.
    pub fn new(a2c: A2c, config: AcerConfig, net: NetConfig, seed: u64) -> std::result::Result<Self, LearnerError> {
        let average = if config.trust_region { Some(Model::new(net, seed)?) } else { None };
        Ok(Self { a2c, config, average })
    }

    /// θ_avg ← α·θ_avg + (1 − α)·θ.
    fn follow_average(&self, model: &Model) -> Result<()> {
        if let Some(avg) = &self.average {
            let a = self.config.trust_alpha;
            let blended: Vec<f32> = avg.flat_params()?.iter().zip(model.flat_params()?).map(|(x, y)| a * x + (1.0 - a) * y).collect();
            avg.load_flat(&blended)?;
        }
        Ok(())
    }
}

impl Algorithm for Acer {
    fn kind(&self) -> AlgorithmKind {
        AlgorithmKind::Acer
    }

    fn on_policy(&mut self, model: &Model, batch: &RolloutBatch, penalty: &Penalty, guard: &LossGuard) -> std::result::Result<UpdateStats, LearnerError> {
        let stats = self.a2c.on_policy(model, batch, penalty, guard)?;
        self.follow_average(model)?;
        Ok(stats)
    }

    fn off_policy(&mut self, model: &Model, episodes: &[StoredEpisodeBatch], guard: &LossGuard) -> std::result::Result<AcerStats, LearnerError> {
        let (loss, stats) = acer_loss(model, episodes, &self.config, self.average.as_ref())?;
        guard("off-policy loss", stats.loss)?;
        self.a2c.step(&loss, None)?;
        self.follow_average(model)?;
        Ok(stats)
    }

    crate::algorithm::optimiser_of_its_a2c!();

    fn set_critic_only(&mut self, on: bool) {
        self.a2c.critic_only = on;
    }

    fn average(&self) -> Option<&Model> {
        self.average.as_ref()
    }

    fn save(&self, tensors: &mut HashMap<String, Tensor>, meta: &mut CheckpointMeta) {
        self.a2c.save(tensors, meta);
        if let Some(avg) = &self.average {
            tensors.extend(avg.sorted_vars().into_iter().map(|(name, v)| (format!("avg.{name}"), v.as_tensor().clone())));
        }
        meta.average = self.average.is_some();
    }

    fn load(&mut self, tensors: &CheckpointTensors, meta: &CheckpointMeta, model: &Model) -> std::result::Result<(), LearnerError> {
        self.a2c.load(tensors, meta, model)?;
        let Some(avg) = &self.average else { return Ok(()) };
        if !meta.average {
            tracing::warn!("{}: no average network (written without acer.trust_region); it restarts at the weights", tensors.path.display());
            avg.load_flat(&model.flat_params()?)?;
            return Ok(());
        }
        for (name, var) in avg.sorted_vars() {
            let t = tensors.get(&format!("avg.{name}"), var.dims())?;
            var.set(&t).map_err(|err| CheckpointError::Tensors { path: tensors.path.clone(), err })?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::NetConfig;
    use rand::SeedableRng;

    #[test]
    fn retrace_on_a_three_step_episode_by_hand() {
        let (r, q, v, rho) = ([1.0, 0.0, 2.0], [0.5, 0.2, 1.0], [0.4, 0.3, 0.8], [0.5, 2.0, 1.0]);
        let g = 0.9;
        // Terminal: Q_ret starts at 0.
        let t2 = 2.0; // r2 + γ·0
        let carry2 = 1.0 * (t2 - 1.0) + 0.8; // min(1, 1.0)·(Q_ret − Q) + V = 1.8
        let t1 = 0.0 + g * carry2; // 1.62
        let carry1 = 1.0 * (t1 - 0.2) + 0.3; // min(1, 2.0) = 1 → 1.72
        let t0 = 1.0 + g * carry1; // 2.548
        let got = retrace_targets(&r, &q, &v, &rho, g, true, 99.0);
        for (a, b) in got.iter().zip([t0, t1, t2]) {
            assert!((a - b).abs() < 1e-5, "{got:?}");
        }
        // Time-out: Q_ret starts at V(x_T) = 5.
        let got = retrace_targets(&r, &q, &v, &rho, g, false, 5.0);
        assert!((got[2] - (2.0 + 0.9 * 5.0)).abs() < 1e-5);
        // A trace weight below 1 shrinks the correction that flows back: ρ = 0.25 at step 1.
        let got = retrace_targets(&r, &q, &v, &[1.0, 0.25, 1.0], g, true, 0.0);
        let carry1 = 0.25 * (g * 1.8 - 0.2) + 0.3;
        assert!((got[0] - (1.0 + g * carry1)).abs() < 1e-5);
    }

    #[test]
    fn truncation_and_bias_correction_for_given_pi_mu() {
        let pi = [0.6f32, 0.3, 0.1];
        let mu = [0.05f32, 0.15, 0.8];
        let rho: Vec<f32> = pi.iter().zip(&mu).map(|(p, m)| p / m).collect(); // 12, 2, 0.125
        assert_eq!(rho[0].min(10.0), 10.0);
        assert_eq!(rho[1].min(10.0), 2.0);
        let bc = bias_correction_weights(&rho, 10.0);
        assert!((bc[0] - (1.0 - 10.0 / 12.0)).abs() < 1e-6);
        assert_eq!(&bc[1..], &[0.0, 0.0]);
    }

    #[test]
    fn kl_is_mu_relative_to_pi() {
        let (mu, pi) = ([0.9f32, 0.1], [0.5f32, 0.5]);
        let want = 0.9 * (0.9f32 / 0.5).ln() + 0.1 * (0.1f32 / 0.5).ln();
        assert!((kl_mu_pi(&mu, &pi) - want).abs() < 1e-6);
        assert!((kl_mu_pi(&mu, &pi) - kl_mu_pi(&pi, &mu)).abs() > 1e-3, "KL is not symmetric");
        assert!(kl_mu_pi(&pi, &pi).abs() < 1e-7);
    }

    #[test]
    fn poisson_draws_have_mean_r() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for r in [0.5, 2.0, 4.0] {
            let n = 20_000;
            let mean = (0..n).map(|_| poisson(&mut rng, r) as f64).sum::<f64>() / n as f64;
            assert!((mean - r).abs() < 0.05 * r.max(1.0), "r {r}: mean {mean}");
        }
    }

    #[test]
    fn the_trust_region_projection_by_hand() {
        // kᵀg = 2·1 + 0·1 = 2 > δ = 1: z = g − ((2 − 1)/4)·k = (1 − 0.5, 1) = (0.5, 1).
        assert_eq!(project_trust_region(&[1.0, 1.0], &[2.0, 0.0], 1.0), vec![0.5, 1.0]);
        // Inside the region nothing changes.
        assert_eq!(project_trust_region(&[1.0, 1.0], &[0.25, 0.25], 1.0), vec![1.0, 1.0]);
        // After the projection kᵀz = δ exactly.
        let (g, k) = ([3.0f32, -1.0, 0.5], [1.0f32, 2.0, -1.0]);
        let z = project_trust_region(&g, &k, 0.2);
        let kz: f32 = k.iter().zip(&z).map(|(a, b)| a * b).sum();
        assert!((kz - 0.2).abs() < 1e-5, "{kz}");
    }

    #[test]
    fn with_the_trust_region_the_loss_still_trains_and_matches_without_it_at_the_average() {
        // With π_avg = π and a gradient inside the region, the projected surrogate has the same
        // gradient as the plain policy terms: one step from the same weights gives the same weights.
        let cfg = NetConfig::mlp(2, 3, 1, 8);
        let ep = StoredEpisodeBatch {
            obs: vec![0.1, 0.2, 0.3, 0.1, 0.0, 0.4],
            target: 0,
            actions: vec![1, 2],
            rewards: vec![0.0, 1.0],
            mu: vec![0.3, 0.4, 0.3, 0.2, 0.2, 0.6],
            q_stored: vec![0.0; 6],
            terminal: true,
        };
        let step = |tr: bool| {
            let model = Model::new(cfg, 4).unwrap();
            let avg = Model::new(cfg, 4).unwrap();
            let c = AcerConfig { trust_region: tr, trust_delta: 1e6, ..AcerConfig::default() };
            let (loss, _) = acer_loss(&model, std::slice::from_ref(&ep), &c, tr.then_some(&avg)).unwrap();
            let grads = loss.backward().unwrap();
            let mut adam = crate::a2c::Adam::new(&model, 1e-2).unwrap();
            adam.step(&grads).unwrap();
            model.flat_params().unwrap()
        };
        let (a, b) = (step(false), step(true));
        let diff: f32 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(diff < 1e-5, "max weight difference {diff}");
    }

    #[test]
    fn a_batch_of_episodes_averages_over_all_their_steps() {
        for memory in [crate::net::Memory::None, crate::net::Memory::Gru] {
            batch_of_episodes_averages(Model::new(NetConfig { memory, ..NetConfig::mlp(2, 2, 1, 8) }, 3).unwrap());
        }
    }

    /// With a recurrent network too: each episode is unrolled from its own start, from a zero
    /// state, batched with others or alone.
    fn batch_of_episodes_averages(model: Model) {
        let ep = |len: usize, r: f32| StoredEpisodeBatch {
            obs: (0..(len + 1) * 2).map(|i| i as f32 * 0.1).collect(),
            target: 0,
            actions: (0..len).map(|t| (t % 2) as u32).collect(),
            rewards: vec![r; len],
            mu: vec![0.5; len * 2],
            q_stored: vec![0.0; len * 2],
            terminal: true,
        };
        let (a, b) = (ep(3, 1.0), ep(1, -1.0));
        let cfg = AcerConfig::default();
        let (_, sa) = acer_loss(&model, std::slice::from_ref(&a), &cfg, None).unwrap();
        let (_, sb) = acer_loss(&model, std::slice::from_ref(&b), &cfg, None).unwrap();
        let (_, both) = acer_loss(&model, &[a, b], &cfg, None).unwrap();
        assert_eq!(both.steps, 4);
        // Step-weighted means of the per-episode losses (each term is a mean over steps).
        for (x, y, z) in [(sa.q_loss, sb.q_loss, both.q_loss), (sa.kl, sb.kl, both.kl), (sa.policy_loss, sb.policy_loss, both.policy_loss)] {
            assert!(((3.0 * x + y) / 4.0 - z).abs() < 1e-5, "{x} {y} {z}");
        }
    }

    #[test]
    fn the_kl_cloning_term_pulls_pi_towards_mu() {
        let cfg = NetConfig::mlp(3, 3, 1, 16);
        let ep = StoredEpisodeBatch {
            obs: vec![0.1, 0.2, 0.3, 0.3, 0.2, 0.1, 0.0, 0.5, 0.5],
            target: 0,
            actions: vec![0, 0],
            rewards: vec![0.0, 0.0],
            mu: vec![0.9, 0.05, 0.05, 0.9, 0.05, 0.05],
            q_stored: vec![0.0; 6],
            terminal: true,
        };
        let train = |kl_coef: f32| {
            let model = Model::new(cfg, 1).unwrap();
            let mut adam = crate::a2c::Adam::new(&model, 1e-2).unwrap();
            let c = AcerConfig { kl_coef, entropy_coef: 0.0, ..AcerConfig::default() };
            let (_, first) = acer_loss(&model, std::slice::from_ref(&ep), &c, None).unwrap();
            for _ in 0..100 {
                let (loss, stats) = acer_loss(&model, std::slice::from_ref(&ep), &c, None).unwrap();
                assert!(stats.loss.is_finite());
                adam.step(&loss.backward().unwrap()).unwrap();
            }
            (first.kl, acer_loss(&model, std::slice::from_ref(&ep), &c, None).unwrap().1.kl)
        };
        let (first, with) = train(1.0);
        let (_, without) = train(0.0);
        assert!(with < first * 0.2 && with < without, "KL(μ‖π) {first} → {with} with cloning, {without} without");
    }
}
