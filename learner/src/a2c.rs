//! On-policy A3C/A2C update on fresh rollouts, with truncated importance weights min(1, π/μ) that
//! correct the policy lag of asynchronous actors.
//!
//! Read top to bottom: decode chunks into a [`RolloutBatch`] → one forward pass → n-step returns →
//! loss → clipped gradient step → [`UpdateStats`].

use crate::algorithm::{Algorithm, AlgorithmKind, LossGuard, Penalty};
use crate::checkpoint::{CheckpointMeta, CheckpointTensors};
use crate::error::LearnerError;
use crate::net::{Input, Model, Sequences};
use std::collections::HashMap;
use candle_core::{Result, Tensor, D};
use opr_proto::traj::{TrajView, FLAG_DONE, FLAG_NEW_PLACE, FLAG_TRUNCATED};
use std::borrow::Cow;
use serde::{Deserialize, Serialize};

/// Hyperparameters of the on-policy update (A3C's defaults; see DESIGN.md §3).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct A2cConfig {
    /// Adam learning rate.
    pub lr: f64,
    /// Discount γ.
    pub gamma: f32,
    /// Entropy bonus β.
    pub entropy_coef: f32,
    /// Entropy floor in nats (0: none). While the batch's mean entropy is below it, an extra
    /// weight λ grows by dual ascent, λ ← clamp(λ + `entropy_floor_rate`·(floor − H), 0, 1) after
    /// each update, and shrinks back to 0 once the entropy is above: a policy that sharpens past
    /// the floor is pushed back before it collapses into a deterministic one that cannot recover
    /// (seen on objnav with β 0.01), while above the floor the update is β's alone. λ weighs
    /// KL(uniform ‖ π), not −H: both are least at the uniform policy, but the entropy's gradient
    /// on the logits, −π(log π + H), vanishes once the softmax saturates, and KL's, π − 1/K, does
    /// not, so a policy that did collapse is pulled back (CartPole at lr 0.016: 5 of 300 runs
    /// stayed at a return of 9 with −H, 0 of 300 with KL; README, "CartPole").
    pub entropy_floor: f32,
    /// The dual step of λ per update and nat below the floor.
    pub entropy_floor_rate: f32,
    /// Floor on each action's mean probability over a batch's steps (0: none). While the least
    /// likely action's mean π̄(a) is below it, a weight λ grows by dual ascent, λ ← clamp(λ +
    /// `action_floor_rate`·(ln floor − ln π̄(a)), 0, 1), shrinking back to 0 once every action is
    /// above; the loss adds λ·(−mean log π(a)) for each action below the floor, a pull on its
    /// logit that does not vanish as π(a) → 0 (the entropy's does). What it is for: objnav's
    /// Done, which a stage can suppress to π ≈ 0 while the critic still values the previous
    /// target and every Done looks worst, after which nothing teaches it again (the never-stop
    /// saddle, README "Table I with memory"). A policy that succeeds takes a Done once an
    /// episode, above a floor under 1 / the episode's steps, so for it λ is 0.
    pub action_floor: f32,
    /// The dual step of the action floor's λ per update and nat of ln π̄(a) below ln floor.
    pub action_floor_rate: f32,
    /// Weight of the critic loss ½(R − Q(s,a))².
    pub value_coef: f32,
    /// Weight of HiNL's History-based State Regularization (seed 004, eq. 8; HiNL: 1 beside a
    /// value weight of 0.5): Σ max(0, ρ(sₜ, sᵢ)) over the pairs of one episode's navigation states
    /// more than `hbsr_gap` steps apart (ρ: Pearson correlation), needs `learner.memory`. 0: off.
    pub hbsr_coef: f32,
    /// ξ: pairs at most this many steps apart are not regularised (HiNL: 1).
    pub hbsr_gap: usize,
    /// Which pairs HbSR sums over (see [`HbsrScope`]).
    pub hbsr_scope: HbsrScope,
    /// Global gradient-norm clip.
    pub max_grad_norm: f32,
    /// What the critic loss regresses on the return (see [`Critic`]).
    pub critic: Critic,
    /// GAE's λ for the advantage (Schulman et al. 2016); 1: the n-step return minus V(s), A3C's.
    pub gae_lambda: f32,
    /// Added to the reward of each on-policy step that reached a place not yet visited in its
    /// episode (the world's [`FLAG_NEW_PLACE`]; objnav's grid cells), for the returns and
    /// advantages only: metrics and stored episodes keep the world's reward. 0: off. Tried on
    /// objnav's stages that learn an early unsuccessful Done, it did not help (README, "Table I
    /// with memory").
    pub novelty_bonus: f32,
}

/// `learner.a2c.hbsr_scope`: which pairs of an episode's states HbSR regularises.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HbsrScope {
    /// The pairs within one chunk (`actor.t_max` steps): the states the update back-propagates through.
    #[default]
    Chunk,
    /// Every pair of the episode so far, as eq. 8 sums over a whole episode: a chunk's states
    /// are also paired with the states of its episode's earlier chunks, which the learner kept
    /// from the updates that trained on them (constants now: their graphs are gone), so the
    /// gradient moves this chunk's states away from the episode's earlier ones.
    Episode,
}

/// `learner.a2c.critic`: which estimate ½(R − ·)² trains. The network has one Q head (ACER needs
/// Q(s,a)); V(s) = Σ_a π(a|s)·Q(s,a).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Critic {
    /// Q(s,a) of the taken action: each action's value learns from its own samples only.
    #[default]
    Q,
    /// V(s) with π held fixed (a state-value critic, as A2C's and PPO's own): every action's Q
    /// moves with weight π(a|s) on every sample.
    V,
}

impl Critic {
    /// The critic's estimate of each step, from the heads' rows of the steps: `pi` and `q` [n, N],
    /// `q_a` [n] (Q of the taken action).
    pub fn estimate(self, pi: &Tensor, q: &Tensor, q_a: Tensor) -> Result<Tensor> {
        match self {
            Self::Q => Ok(q_a),
            Self::V => (pi.detach() * q)?.sum(D::Minus1),
        }
    }
}

impl Default for A2cConfig {
    fn default() -> Self {
        Self { lr: 4e-3, gamma: 0.99, entropy_coef: 0.01, entropy_floor: 0.0, entropy_floor_rate: 0.05, action_floor: 0.0, action_floor_rate: 0.05, value_coef: 0.5, hbsr_coef: 0.0, hbsr_gap: 1, hbsr_scope: HbsrScope::Chunk, max_grad_norm: 0.5, critic: Critic::Q, gae_lambda: 1.0, novelty_bonus: 0.0 }
    }
}

/// A chunk whose steps × observation length differ from those already in the batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("chunk of {steps}×{obs_len} (recurrent state {state_len}) after chunks of {batch_steps}×{batch_obs_len} (state {batch_state_len}): the actors of one run share actor.t_max and the network")]
pub struct ChunkMismatch {
    pub steps: usize,
    pub obs_len: usize,
    pub state_len: usize,
    pub batch_steps: usize,
    pub batch_obs_len: usize,
    pub batch_state_len: usize,
}

/// B agent-rollouts of T steps, decoded once to f32, agent-major (`b·(T+1) + t` for observations,
/// `b·T + t` for steps).
#[derive(Clone, Debug, Default)]
pub struct RolloutBatch {
    pub steps: usize,
    pub obs_len: usize,
    pub rollouts: usize,
    pub obs: Vec<f32>,
    pub targets: Vec<u32>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    pub flags: Vec<u8>,
    /// μ(a_t|s_t) of the action taken.
    pub mu_taken: Vec<f32>,
    pub policy_versions: Vec<u64>,
    /// The host each rollout came from (its index in `cluster.hosts`; 0 on one host).
    pub hosts: Vec<u32>,
    /// A recurrent policy's state floats per agent (0 without memory), and each rollout's state
    /// before its first step (`rollouts × state_len`): where the actor's unroll began.
    pub state_len: usize,
    pub state: Vec<f32>,
    /// Each rollout's agent (run-wide id) and each step's episode id (`rollouts × steps`), for
    /// what follows one agent's episode from chunk to chunk (HbSR over episodes).
    pub agent_ids: Vec<u32>,
    pub episode_ids: Vec<u32>,
}

impl RolloutBatch {
    /// Empties the batch, keeping its allocations.
    pub fn clear(&mut self) {
        self.rollouts = 0;
        for v in [&mut self.obs, &mut self.rewards, &mut self.mu_taken] {
            v.clear();
        }
        self.targets.clear();
        self.actions.clear();
        self.flags.clear();
        self.policy_versions.clear();
        self.hosts.clear();
        self.state.clear();
        self.agent_ids.clear();
        self.episode_ids.clear();
    }

    /// The batch of these rollouts (an index may repeat), in this order. O(their size).
    pub fn select(&self, picked: &[usize]) -> RolloutBatch {
        let (t, o, st) = (self.steps, self.obs_len, self.state_len);
        // Each field's per-rollout piece is `len / rollouts` long (empty fields stay empty).
        fn gather<T: Copy>(v: &[T], rollouts: usize, picked: &[usize]) -> Vec<T> {
            let per = if rollouts == 0 { 0 } else { v.len() / rollouts };
            picked.iter().flat_map(|&i| v[i * per..(i + 1) * per].iter().copied()).collect()
        }
        let r = self.rollouts;
        debug_assert_eq!((self.obs.len(), self.actions.len(), self.state.len()), (r * (t + 1) * o, r * t, r * st));
        RolloutBatch {
            steps: t,
            obs_len: o,
            rollouts: picked.len(),
            obs: gather(&self.obs, r, picked),
            targets: gather(&self.targets, r, picked),
            actions: gather(&self.actions, r, picked),
            rewards: gather(&self.rewards, r, picked),
            flags: gather(&self.flags, r, picked),
            mu_taken: gather(&self.mu_taken, r, picked),
            policy_versions: gather(&self.policy_versions, r, picked),
            hosts: gather(&self.hosts, r, picked),
            state_len: st,
            state: gather(&self.state, r, picked),
            agent_ids: gather(&self.agent_ids, r, picked),
            episode_ids: gather(&self.episode_ids, r, picked),
        }
    }

    /// Appends every agent of a validated chunk. Chunks of another length than the first start a
    /// mismatch error (the actors of one run share t_max). O(chunk).
    pub fn push_chunk(&mut self, v: &TrajView) -> std::result::Result<(), ChunkMismatch> {
        let s = v.shape;
        if self.rollouts == 0 {
            self.steps = s.steps;
            self.obs_len = s.obs_len;
            self.state_len = s.state_len;
        } else if s.steps != self.steps || s.obs_len != self.obs_len || s.state_len != self.state_len {
            return Err(ChunkMismatch { steps: s.steps, obs_len: s.obs_len, state_len: s.state_len, batch_steps: self.steps, batch_obs_len: self.obs_len, batch_state_len: self.state_len });
        }
        self.state.extend_from_slice(v.initial_state());
        let (a_n, t_n, o, n) = (s.agents, s.steps, s.obs_len, s.num_actions);
        let obs_f32 = v.obs_f32();
        let obs_u8 = v.obs_bytes();
        for a in 0..a_n {
            for t in 0..=t_n {
                let row = (t * a_n + a) * o;
                match s.obs_dtype {
                    opr_proto::traj::ObsDtype::F32 => self.obs.extend_from_slice(&obs_f32[row..row + o]),
                    opr_proto::traj::ObsDtype::U8 => self.obs.extend(obs_u8[row..row + o].iter().map(|&x| x as f32 / 255.0)),
                }
            }
            for t in 0..t_n {
                let i = t * a_n + a;
                let act = v.actions()[i];
                self.actions.push(act as u32);
                self.rewards.push(v.rewards()[i]);
                self.flags.push(v.flags()[i]);
                self.mu_taken.push(v.mu()[i * n + act as usize]);
                self.episode_ids.push(v.episode_ids()[i]);
            }
            self.agent_ids.push(v.agent_ids()[a]);
            self.targets.push(v.header.target_id);
            self.policy_versions.push(v.header.policy_version);
            self.hosts.push(v.header.actor_id / opr_proto::status::ACTOR_PROCS_PER_HOST);
        }
        self.rollouts += a_n;
        Ok(())
    }

    pub fn samples(&self) -> usize {
        self.rollouts * self.steps
    }

    /// The rewards returns are computed from: the world's, plus `novelty_bonus` on each step that
    /// reached a new place of its episode.
    pub fn rewards_with_novelty(&self, novelty_bonus: f32) -> Cow<'_, [f32]> {
        if novelty_bonus == 0.0 {
            return Cow::Borrowed(&self.rewards);
        }
        Cow::Owned(self.rewards.iter().zip(&self.flags).map(|(&r, &f)| if f & FLAG_NEW_PLACE != 0 { r + novelty_bonus } else { r }).collect())
    }

    /// The rollouts as sequences for a recurrent forward pass: T+1 rows each (the bootstrap
    /// observation last), from the state the actor carried in, zeroed after each episode's end.
    pub fn sequences(&self) -> Sequences {
        let t_n = self.steps;
        let resets = (0..self.rollouts).flat_map(|b| (0..=t_n).map(move |t| t > 0 && self.flags[b * t_n + t - 1] & (FLAG_DONE | FLAG_TRUNCATED) != 0)).collect();
        Sequences { lens: vec![t_n + 1; self.rollouts], resets, h0: self.state.clone() }
    }

    /// The network's outputs for every row: one pass without memory, the unrolled rollouts with it.
    pub fn forward(&self, model: &Model, x: &Input) -> Result<crate::net::Heads> {
        if model.net.is_recurrent() {
            model.net.forward_sequences(x, &self.sequences())
        } else {
            model.net.forward(x)
        }
    }
}

/// n-step returns walking backwards from the bootstrap value V(s_T): R ← r + γR, restarted at a
/// terminal step (R = r). After a time-out the next state is not in the chunk (the observation there
/// is the next episode's first), so R = r + γ·V(s_t) stands in for r + γ·V(s_{t+1}).
pub fn n_step_returns(rewards: &[f32], flags: &[u8], values: &[f32], steps: usize, gamma: f32) -> Vec<f32> {
    let rollouts = rewards.len() / steps;
    let mut out = vec![0.0; rewards.len()];
    for b in 0..rollouts {
        let mut r = values[b * (steps + 1) + steps];
        for t in (0..steps).rev() {
            let i = b * steps + t;
            r = if flags[i] & FLAG_DONE != 0 {
                rewards[i]
            } else if flags[i] & FLAG_TRUNCATED != 0 {
                rewards[i] + gamma * values[b * (steps + 1) + t]
            } else {
                rewards[i] + gamma * r
            };
            out[i] = r;
        }
    }
    out
}

/// Each step's advantage and the return its critic regresses on, from V(s) of every row of the
/// batch (T + 1 a rollout): GAE's at λ < 1 with the λ-return A + V(s), else the n-step return R
/// and R − V(s) (A2C's and PPO's); rewards with `novelty_bonus` on new places.
pub fn advantages(batch: &RolloutBatch, values: &[f32], gamma: f32, lambda: f32, novelty_bonus: f32) -> (Vec<f32>, Vec<f32>) {
    let t_n = batch.steps;
    let value_of = |i: usize| values[i / t_n * (t_n + 1) + i % t_n];
    let rewards = batch.rewards_with_novelty(novelty_bonus);
    if lambda < 1.0 {
        let adv = crate::ppo::gae(&rewards, &batch.flags, values, t_n, gamma, lambda);
        let returns = adv.iter().enumerate().map(|(i, a)| a + value_of(i)).collect();
        (adv, returns)
    } else {
        let returns = n_step_returns(&rewards, &batch.flags, values, t_n, gamma);
        let adv = returns.iter().enumerate().map(|(i, r)| r - value_of(i)).collect();
        (adv, returns)
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct UpdateStats {
    pub loss: f32,
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    /// The entropy weight of this update: β plus the floor's λ.
    pub entropy_weight: f32,
    /// Mean of the truncated importance weights min(1, π/μ) (1.0 when actors are on-policy).
    pub mean_rho: f32,
    pub grad_norm: f32,
    pub samples: usize,
    /// The HbSR term before its weight (0 when off).
    pub hbsr: f32,
    /// The least mean probability of an action over the batch's steps (`action_floor`'s measure;
    /// 0 from algorithms without A2C's policy loss: DQN, PPO).
    pub least_action_prob: f32,
    /// The action floor's weight λ in this update (0 without a floor).
    pub action_floor_weight: f32,
}

/// The global L2 norm of the gradients of `vars`. O(params), no allocation.
pub fn grad_norm(grads: &candle_core::backprop::GradStore, vars: &[candle_core::Var]) -> Result<f32> {
    let mut sq = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            // In 8 f32 lanes (which vectorise), each chunk's sum then added in f64.
            sq += with_f32(g, |g| g.chunks(1024).map(|c| sum_of_squares(c) as f64).sum::<f64>())?;
        }
    }
    Ok(sq.sqrt() as f32)
}

fn sum_of_squares(xs: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let chunks = xs.chunks_exact(8);
    let rest: f32 = chunks.remainder().iter().map(|x| x * x).sum();
    for c in chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *l += x * x;
        }
    }
    lanes.iter().sum::<f32>() + rest
}

/// The factor that brings gradients of norm `norm` to at most `max_norm` (1: already within).
fn clip_scale(norm: f32, max_norm: f32) -> f32 {
    if norm > max_norm && norm.is_finite() { max_norm / norm } else { 1.0 }
}

/// `f` over a CPU f32 tensor's values, read in place (a copy only for a strided layout).
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    if let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(data)), Some((start, end))) = (&*storage, layout.contiguous_offsets()) {
        return Ok(f(&data[start..end]));
    }
    drop(storage);
    Ok(f(&t.flatten_all()?.to_vec1::<f32>()?))
}

/// Adam (β₁ 0.9, β₂ 0.999, ε 1e-8, no weight decay) with its moments in the open, so a
/// checkpoint can save and restore them (candle's own optimisers keep theirs private). The moments
/// are plain vectors, updated in place: as tensor ops a step was twelve per variable, each
/// writing a new tensor (a third of an objnav ACER update on 16 short episodes).
pub struct Adam {
    pub lr: f64,
    /// Steps taken (for the bias correction).
    pub t: u64,
    /// (name, variable, first moment, second moment), in name order; a moment holds the
    /// variable's values flattened.
    pub state: Vec<(String, candle_core::Var, Vec<f32>, Vec<f32>)>,
}

impl Adam {
    const B1: f64 = 0.9;
    const B2: f64 = 0.999;
    const EPS: f64 = 1e-8;

    pub fn new(model: &Model, lr: f64) -> Result<Self> {
        let state = model.sorted_vars().into_iter().map(|(name, v)| (name, v.clone(), vec![0.0; v.elem_count()], vec![0.0; v.elem_count()])).collect();
        Ok(Self { lr, t: 0, state })
    }

    /// One step on `grads`. O(params).
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<()> {
        self.step_scaled(grads, 1.0)
    }

    /// One step on `grads`, each times `grad_scale` (a clip): one pass per variable over its
    /// weight, gradient and moments.
    pub fn step_scaled(&mut self, grads: &candle_core::backprop::GradStore, grad_scale: f32) -> Result<()> {
        self.t += 1;
        let c1 = 1.0 - Self::B1.powi(self.t as i32);
        let c2 = 1.0 - Self::B2.powi(self.t as i32);
        let k = AdamStep { b1: Self::B1 as f32, b2: Self::B2 as f32, eps: Self::EPS as f32, lr_c1: (self.lr / c1) as f32, inv_sqrt_c2: (1.0 / c2.sqrt()) as f32, grad_scale };
        for (_, var, m, v) in &mut self.state {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            with_f32(g, |grad| var.as_tensor().inplace_op1(&AdamInPlace { step: &k, grad, moments: std::cell::RefCell::new((m, v)) }))??;
        }
        Ok(())
    }
}

/// One Adam step's constants: w − lr·m̂ / (√v̂ + ε) with m̂ = m / c₁ and v̂ = v / c₂.
struct AdamStep {
    b1: f32,
    b2: f32,
    eps: f32,
    /// lr / c₁.
    lr_c1: f32,
    /// 1 / √c₂.
    inv_sqrt_c2: f32,
    grad_scale: f32,
}

impl AdamStep {
    /// The moments `m`, `v` and the weights `w` updated in place.
    #[inline(always)]
    fn apply(&self, w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        // An index loop over slices of one length: it vectorises (a collected iterator chain did not).
        let n = w.len();
        let (g, m, v) = (&g[..n], &mut m[..n], &mut v[..n]);
        for i in 0..n {
            let g = g[i] * self.grad_scale;
            m[i] = m[i] * self.b1 + g * (1.0 - self.b1);
            v[i] = v[i] * self.b2 + g * g * (1.0 - self.b2);
            w[i] -= self.lr_c1 * m[i] / (v[i].sqrt() * self.inv_sqrt_c2 + self.eps);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn apply_avx2(&self, w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        self.apply(w, g, m, v)
    }

    fn apply_fastest(&self, w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) -> Result<()> {
        if g.len() != w.len() || m.len() != w.len() || v.len() != w.len() {
            candle_core::bail!("Adam: {} weights, {} gradient values, moments of {} and {}", w.len(), g.len(), m.len(), v.len());
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return Ok(unsafe { self.apply_avx2(w, g, m, v) });
        }
        self.apply(w, g, m, v);
        Ok(())
    }
}

/// One variable's Adam step, run on its storage in place (candle's `Var::set` would copy a new
/// tensor in, after the step had copied the weights out: two passes over them of five).
struct AdamInPlace<'a> {
    step: &'a AdamStep,
    grad: &'a [f32],
    moments: std::cell::RefCell<(&'a mut [f32], &'a mut [f32])>,
}

impl candle_core::InplaceOp1 for AdamInPlace<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(&self, storage: &mut candle_core::CpuStorage, layout: &candle_core::Layout) -> Result<()> {
        let (candle_core::CpuStorage::F32(data), Some((start, end))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("Adam: a variable that is not contiguous f32");
        };
        let (m, v) = &mut *self.moments.borrow_mut();
        self.step.apply_fastest(&mut data[start..end], self.grad, m, v)
    }
}

/// HiNL's HbSR (seed 004, eq. 8) over the batch's navigation states `torso` (B·(T+1) rows,
/// rollout-major): Σ max(0, ρ(sₜ, sᵢ)) over the pairs of steps t > i + ξ of one episode within one
/// rollout, ρ the Pearson correlation of the two state vectors, divided by the B·T steps (the
/// policy loss is a mean over them; HiNL's A3C sums both over a rollout, the same ratio). Only
/// pairs within one chunk ([`HbsrScope::Chunk`]; [`hbsr_loss_over_episodes`] adds the rest).
/// O(B·T²·H).
pub fn hbsr_loss(torso: &Tensor, batch: &RolloutBatch, gap: usize) -> Result<Tensor> {
    hbsr_within_chunks(&step_units(torso, batch)?, batch, gap)
}

/// The unit-normalised states of the batch's steps, [B, T, H] (each rollout's bootstrap row dropped).
fn step_units(torso: &Tensor, batch: &RolloutBatch) -> Result<Tensor> {
    let (b_n, t_n) = (batch.rollouts, batch.steps);
    unit_states(&torso.reshape((b_n, t_n + 1, torso.dim(1)?))?.narrow(1, 0, t_n)?)
}

/// [`hbsr_loss`] from the steps' unit-normalised states `unit` [B, T, H].
fn hbsr_within_chunks(unit: &Tensor, batch: &RolloutBatch, gap: usize) -> Result<Tensor> {
    let (b_n, t_n, dev) = (batch.rollouts, batch.steps, unit.device());
    let rho = unit.matmul(&unit.t()?)?;
    // Pair (t, i) counts when t − i > ξ and no episode starts in (i, t].
    let seqs = batch.sequences();
    let mut mask = vec![0.0f32; b_n * t_n * t_n];
    for b in 0..b_n {
        let episode: Vec<usize> = (0..t_n).scan(0, |e, t| { *e += seqs.resets[b * (t_n + 1) + t] as usize; Some(*e) }).collect();
        for t in 0..t_n {
            for i in 0..t.saturating_sub(gap) {
                if episode[i] == episode[t] {
                    mask[(b * t_n + t) * t_n + i] = 1.0;
                }
            }
        }
    }
    let mask = Tensor::from_vec(mask, (b_n, t_n, t_n), dev)?;
    (rho.relu()? * mask)?.sum_all()? / (b_n * t_n).max(1) as f64
}

/// The most states kept per agent for HbSR over episodes (objnav's episodes end at 200 steps).
const EPISODE_STATES_MAX: usize = 1024;

/// Each agent's current episode: its id and the unit-normalised (centred, length 1) states of
/// its steps so far, oldest first, `hidden` floats each.
#[derive(Debug, Default)]
pub struct EpisodeStates {
    by_agent: HashMap<u32, (u32, Vec<f32>)>,
}

impl EpisodeStates {
    /// The earlier states of the episode rollout `b` starts in (empty if it starts a new one).
    fn before(&self, batch: &RolloutBatch, b: usize) -> &[f32] {
        match self.by_agent.get(&batch.agent_ids[b]) {
            Some((episode, rows)) if *episode == batch.episode_ids[b * batch.steps] => rows,
            _ => &[],
        }
    }

    /// Records rollout `b`'s steps (`unit`: its T rows): they continue the agent's episode, or the
    /// last episode that starts in the chunk replaces it; an episode ended at the last step is dropped.
    fn record(&mut self, batch: &RolloutBatch, b: usize, unit: &[f32], hidden: usize) {
        let (t_n, agent) = (batch.steps, batch.agent_ids[b]);
        let ids = &batch.episode_ids[b * t_n..(b + 1) * t_n];
        if batch.flags[b * t_n + t_n - 1] & (FLAG_DONE | FLAG_TRUNCATED) != 0 {
            self.by_agent.remove(&agent);
            return;
        }
        let last = ids[t_n - 1];
        let first = ids.iter().position(|&e| e == last).unwrap_or(0);
        let entry = self.by_agent.entry(agent).or_insert((last, Vec::new()));
        if first > 0 || entry.0 != last {
            *entry = (last, Vec::new());
        }
        entry.1.extend_from_slice(&unit[first * hidden..]);
        let excess = entry.1.len().saturating_sub(EPISODE_STATES_MAX * hidden);
        entry.1.drain(..excess);
    }
}

/// HbSR over whole episodes ([`HbsrScope::Episode`]): [`hbsr_loss`]'s pairs within each chunk
/// plus each step's pairs with the earlier steps of its episode from chunks already trained on
/// (`history`, constants), more than ξ = `gap` steps apart; divided by the batch's B·T steps as
/// [`hbsr_loss`] is. Records the batch's states into `history`, in batch order (so an agent's
/// two chunks in one batch pair with each other too). O(B·T·L·H), L the longest history.
pub fn hbsr_loss_over_episodes(torso: &Tensor, batch: &RolloutBatch, gap: usize, history: &mut EpisodeStates) -> Result<Tensor> {
    let unit = step_units(torso, batch)?;
    let within = hbsr_within_chunks(&unit, batch, gap)?;
    let (b_n, t_n, h, dev) = (batch.rollouts, batch.steps, torso.dim(1)?, torso.device());
    if batch.agent_ids.len() != b_n || batch.episode_ids.len() != b_n * t_n || b_n * t_n == 0 {
        return Ok(within);
    }
    let unit_rows: Vec<f32> = unit.detach().flatten_all()?.to_vec1()?;
    // Each rollout's earlier states, padded to the longest; the mask keeps real pairs far enough apart.
    let mut past = Vec::with_capacity(b_n);
    for b in 0..b_n {
        past.push(history.before(batch, b).to_vec());
        history.record(batch, b, &unit_rows[b * t_n * h..(b + 1) * t_n * h], h);
    }
    let l_max = past.iter().map(|p| p.len() / h).max().unwrap_or(0);
    if l_max == 0 {
        return Ok(within);
    }
    let (mut padded, mut mask) = (vec![0.0f32; b_n * l_max * h], vec![0.0f32; b_n * t_n * l_max]);
    for (b, p) in past.iter().enumerate() {
        let l = p.len() / h;
        padded[b * l_max * h..b * l_max * h + p.len()].copy_from_slice(p);
        let episode = batch.episode_ids[b * t_n];
        for t in (0..t_n).take_while(|&t| batch.episode_ids[b * t_n + t] == episode) {
            // Step t is l + t steps into the history's frame; pair i counts when (l + t) − i > ξ.
            for i in 0..(l + t).saturating_sub(gap).min(l) {
                mask[(b * t_n + t) * l_max + i] = 1.0;
            }
        }
    }
    let past = Tensor::from_vec(padded, (b_n, l_max, h), dev)?;
    let mask = Tensor::from_vec(mask, (b_n, t_n, l_max), dev)?;
    let across = (unit.matmul(&past.t()?)?.relu()? * mask)?.sum_all()? / (b_n * t_n) as f64;
    within + across?
}

/// Each state (last dimension) centred on its mean and scaled to length 1, so the dot product
/// of two is their Pearson correlation.
fn unit_states(states: &Tensor) -> Result<Tensor> {
    let centred = states.broadcast_sub(&states.mean_keepdim(D::Minus1)?)?;
    // ε inside the root: a state of zero variance has a finite gradient there.
    centred.broadcast_div(&(centred.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?)
}

/// The mean over rows of KL(uniform ‖ π) = −ln K − (1/K)·Σₐ log π(a) from log-probabilities
/// `[rows, K]`: the entropy floor's pull, whose gradient on the logits is π − 1/K.
fn kl_from_uniform(log_pi: &Tensor) -> Result<Tensor> {
    let k = log_pi.dim(1)? as f64;
    log_pi.mean(D::Minus1)?.mean_all()?.neg()? - k.ln()
}

/// Σ over the actions whose mean probability `action_probs` is below `floor` of −mean log π(a)
/// over the rows of `log_pi` `[rows, K]`: the action floor's pull, whose gradient on such an
/// action's logit is −(1 − π(a)) a row, whatever π(a).
fn floor_pull(log_pi: &Tensor, action_probs: &[f32], floor: f32) -> Result<Tensor> {
    let below: Vec<f32> = action_probs.iter().map(|&p| if p < floor { 1.0 } else { 0.0 }).collect();
    let mask = Tensor::from_vec(below, action_probs.len(), log_pi.device())?;
    (log_pi.mean(0)? * mask)?.sum_all()?.neg()
}

/// One step of dual ascent on a floor's weight: up by `rate` per unit the constraint is violated
/// by, down as much per unit of slack, within [0, 1].
fn dual_step(weight: f32, rate: f32, violation: f32) -> f32 {
    (weight + rate * violation).clamp(0.0, 1.0)
}

/// The learner's optimiser state for the on-policy update.
pub struct A2c {
    pub config: A2cConfig,
    pub opt: Adam,
    vars: Vec<candle_core::Var>,
    /// The entropy floor's extra weight λ (0 without a floor); checkpointed.
    pub entropy_extra: f32,
    /// The action floor's weight λ (0 without a floor, or with every action above it); checkpointed.
    pub action_floor_extra: f32,
    /// The states of each agent's current episode from earlier updates (HbSR over episodes);
    /// not checkpointed: after a restart the first chunk of each episode pairs within itself.
    episode_states: std::cell::RefCell<EpisodeStates>,
    /// While set, the on-policy loss is the critic's alone (the curriculum's critic warm-up).
    pub critic_only: bool,
}

impl A2c {
    pub fn new(model: &Model, config: A2cConfig) -> Result<Self> {
        let opt = Adam::new(model, config.lr)?;
        let vars = opt.state.iter().map(|(_, v, _, _)| v.clone()).collect();
        Ok(Self { config, opt, vars, entropy_extra: 0.0, action_floor_extra: 0.0, episode_states: Default::default(), critic_only: false })
    }

    /// The entropy weight of the next update: β plus the floor's λ.
    pub fn entropy_weight(&self) -> f32 {
        self.config.entropy_coef + self.entropy_extra
    }

    /// Moves the floors' weights after an update with these statistics (dual ascent on the
    /// constraints H ≥ `entropy_floor` and min π̄(a) ≥ `action_floor`); not after a critic-only
    /// update, which did not train the policy. O(1).
    pub fn track_floors(&mut self, stats: &UpdateStats) {
        let c = &self.config;
        if self.critic_only {
            return;
        }
        if c.entropy_floor > 0.0 && stats.entropy.is_finite() {
            self.entropy_extra = dual_step(self.entropy_extra, c.entropy_floor_rate, c.entropy_floor - stats.entropy);
        }
        if c.action_floor > 0.0 && stats.least_action_prob.is_finite() {
            let below = c.action_floor.ln() - stats.least_action_prob.max(1e-12).ln();
            self.action_floor_extra = dual_step(self.action_floor_extra, c.action_floor_rate, below);
        }
    }

    /// One clipped Adam step on `loss` (plus `penalty`, e.g. EWC's). Returns the gradient norm.
    pub fn step(&mut self, loss: &Tensor, penalty: Option<Tensor>) -> Result<f32> {
        let grads = match penalty {
            Some(p) => (loss + p)?.backward()?,
            None => loss.backward()?,
        };
        let norm = grad_norm(&grads, &self.vars)?;
        self.opt.step_scaled(&grads, clip_scale(norm, self.config.max_grad_norm))?;
        Ok(norm)
    }

    /// One gradient step on the batch (with an optional extra penalty). O(B·T) plus the network.
    pub fn update(&mut self, model: &Model, batch: &RolloutBatch, penalty: Option<Tensor>) -> Result<UpdateStats> {
        let (loss, mut stats) = self.loss(model, batch)?;
        stats.grad_norm = self.step(&loss, penalty)?;
        self.track_floors(&stats);
        Ok(stats)
    }

    /// The on-policy loss of the batch and its statistics (`grad_norm` 0: no step taken yet).
    pub fn loss(&self, model: &Model, batch: &RolloutBatch) -> Result<(Tensor, UpdateStats)> {
        self.loss_with(model, batch, |x| batch.forward(model, x))
    }

    /// [`A2c::loss`] with the network's outputs from `forward` (ACKTR's tapped forward pass).
    /// With HbSR over episodes it also records the batch's states as their episodes' history:
    /// one call per batch trained on.
    pub fn loss_with(&self, model: &Model, batch: &RolloutBatch, mut forward: impl FnMut(&Input) -> Result<crate::net::Heads>) -> Result<(Tensor, UpdateStats)> {
        let (t_n, b_n) = (batch.steps, batch.rollouts);
        let dev = &model.device;
        let targets_rows: Vec<u32> = batch.targets.iter().flat_map(|&t| std::iter::repeat_n(t, t_n + 1)).collect();
        let heads = forward(&model.input(&batch.obs, &targets_rows)?)?;
        let values: Vec<f32> = heads.value()?.detach().to_vec1()?;
        let (adv, returns) = advantages(batch, &values, self.config.gamma, self.config.gae_lambda, self.config.novelty_bonus);

        // Rows of the taken steps (every row but each rollout's bootstrap row).
        let step_rows: Vec<u32> = (0..b_n).flat_map(|b| (0..t_n).map(move |t| (b * (t_n + 1) + t) as u32)).collect();
        let rows = Tensor::from_vec(step_rows.clone(), step_rows.len(), dev)?;
        let actions = Tensor::from_slice(&batch.actions, (batch.actions.len(), 1), dev)?;
        let log_pi = heads.log_pi.index_select(&rows, 0)?;
        let pi = heads.pi.index_select(&rows, 0)?;
        let q = heads.q.index_select(&rows, 0)?;
        let log_pi_a = log_pi.gather(&actions, 1)?.squeeze(1)?;
        let q_a = q.gather(&actions, 1)?.squeeze(1)?;

        let pi_a: Vec<f32> = log_pi_a.detach().exp()?.to_vec1()?;
        let rho: Vec<f32> = pi_a.iter().zip(&batch.mu_taken).map(|(p, m)| (p / m.max(1e-8)).min(1.0)).collect();
        let weighted_adv: Vec<f32> = rho.iter().zip(&adv).map(|(r, a)| r * a).collect();

        let n = step_rows.len();
        let weighted_adv = Tensor::from_vec(weighted_adv, n, dev)?;
        let returns_t = Tensor::from_vec(returns, n, dev)?;
        let policy_loss = (log_pi_a * weighted_adv)?.mean_all()?.neg()?;
        let entropy = (&pi * &log_pi)?.sum(D::Minus1)?.mean_all()?.neg()?;
        let value_loss = ((returns_t - self.config.critic.estimate(&pi, &q, q_a)?)?.sqr()?.mean_all()? * 0.5)?;
        let beta = self.entropy_weight();
        let critic_loss = (&value_loss * self.config.value_coef as f64)?;
        let mut loss = if self.critic_only { critic_loss } else { ((&policy_loss + critic_loss)? - (&entropy * self.config.entropy_coef as f64)?)? };
        if self.entropy_extra > 0.0 && !self.critic_only {
            loss = (loss + (kl_from_uniform(&log_pi)? * self.entropy_extra as f64)?)?;
        }
        let action_probs: Vec<f32> = pi.detach().mean(0)?.to_vec1()?;
        let least_action_prob = action_probs.iter().copied().fold(f32::INFINITY, f32::min);
        if self.action_floor_extra > 0.0 && !self.critic_only && least_action_prob < self.config.action_floor {
            loss = (loss + (floor_pull(&log_pi, &action_probs, self.config.action_floor)? * self.action_floor_extra as f64)?)?;
        }
        let mut hbsr_value = 0.0;
        if self.config.hbsr_coef > 0.0 && !self.critic_only {
            let hbsr = match self.config.hbsr_scope {
                HbsrScope::Chunk => hbsr_loss(&heads.torso, batch, self.config.hbsr_gap)?,
                HbsrScope::Episode => hbsr_loss_over_episodes(&heads.torso, batch, self.config.hbsr_gap, &mut self.episode_states.borrow_mut())?,
            };
            hbsr_value = hbsr.to_scalar()?;
            loss = (loss + (hbsr * self.config.hbsr_coef as f64)?)?;
        }

        let stats = UpdateStats {
            loss: loss.to_scalar()?,
            policy_loss: policy_loss.to_scalar()?,
            value_loss: value_loss.to_scalar()?,
            entropy: entropy.to_scalar()?,
            entropy_weight: beta,
            mean_rho: rho.iter().sum::<f32>() / n.max(1) as f32,
            grad_norm: 0.0,
            samples: n,
            hbsr: hbsr_value,
            least_action_prob,
            action_floor_weight: self.action_floor_extra,
        };
        Ok((loss, stats))
    }
}

impl Algorithm for A2c {
    fn kind(&self) -> AlgorithmKind {
        AlgorithmKind::A2c
    }

    fn on_policy(&mut self, model: &Model, batch: &RolloutBatch, penalty: &Penalty, guard: &LossGuard) -> std::result::Result<UpdateStats, LearnerError> {
        let penalty = penalty()?;
        let (loss, mut stats) = self.loss(model, batch)?;
        guard("on-policy loss", stats.loss)?;
        stats.grad_norm = self.step(&loss, penalty)?;
        self.track_floors(&stats);
        Ok(stats)
    }

    fn set_lr_factor(&mut self, factor: f64) {
        self.opt.lr = self.config.lr * factor;
    }

    fn set_critic_only(&mut self, on: bool) {
        self.critic_only = on;
    }

    fn optimiser(&self) -> &Adam {
        &self.opt
    }

    fn save(&self, tensors: &mut HashMap<String, Tensor>, meta: &mut CheckpointMeta) {
        tensors.extend(crate::checkpoint::adam_tensors(&self.opt));
        meta.adam_t = self.opt.t;
        meta.entropy_extra = self.entropy_extra;
        meta.action_floor_extra = self.action_floor_extra;
    }

    fn load(&mut self, tensors: &CheckpointTensors, meta: &CheckpointMeta, _model: &Model) -> std::result::Result<(), LearnerError> {
        self.entropy_extra = meta.entropy_extra;
        self.action_floor_extra = meta.action_floor_extra;
        Ok(crate::checkpoint::restore_adam(tensors, &mut self.opt, meta.adam_t)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_entropy(entropy: f32) -> UpdateStats {
        UpdateStats { entropy, ..Default::default() }
    }

    fn with_least_action_prob(least_action_prob: f32) -> UpdateStats {
        UpdateStats { least_action_prob, entropy: 1.0, ..Default::default() }
    }

    #[test]
    fn the_action_floor_weight_grows_while_an_action_is_below_it_and_returns_to_zero_above() {
        let model = Model::new(crate::net::NetConfig::mlp(4, 2, 1, 8), 1).unwrap();
        let mut a2c = A2c::new(&model, A2cConfig { action_floor: 0.01, action_floor_rate: 0.05, ..Default::default() }).unwrap();
        a2c.track_floors(&with_least_action_prob(0.001)); // ln 10 below: λ = 0.05 · ln 10
        assert!((a2c.action_floor_extra - 0.05 * 10f32.ln()).abs() < 1e-6, "{}", a2c.action_floor_extra);
        a2c.track_floors(&with_least_action_prob(0.02)); // ln 2 above: back by 0.05 · ln 2
        assert!((a2c.action_floor_extra - 0.05 * 5f32.ln()).abs() < 1e-6, "{}", a2c.action_floor_extra);
        for _ in 0..100 {
            a2c.track_floors(&with_least_action_prob(0.2));
        }
        assert_eq!(a2c.action_floor_extra, 0.0, "never below 0: with every action above the floor it is off");
        for _ in 0..1000 {
            a2c.track_floors(&with_least_action_prob(0.0));
        }
        assert_eq!(a2c.action_floor_extra, 1.0, "at most 1, and π̄ = 0 is finite");
        a2c.track_floors(&with_least_action_prob(f32::NAN));
        assert_eq!(a2c.action_floor_extra, 1.0, "a non-finite measure moves nothing");
        a2c.set_critic_only(true);
        a2c.track_floors(&with_least_action_prob(0.5));
        assert_eq!(a2c.action_floor_extra, 1.0, "a critic-only update did not train the policy");
        let mut off = A2c::new(&model, A2cConfig::default()).unwrap();
        off.track_floors(&with_least_action_prob(0.0));
        assert_eq!(off.action_floor_extra, 0.0, "no floor, no λ");
    }

    #[test]
    fn below_the_action_floor_a_neglected_action_is_pulled_back_and_above_it_nothing_is() {
        let model = Model::new(crate::net::NetConfig::mlp(4, 2, 1, 8), 1).unwrap();
        let vars = model.sorted_vars();
        let (_, bias) = vars.iter().find(|(name, _)| name.ends_with("policy.bias")).unwrap();
        let batch = RolloutBatch { steps: 2, obs_len: 4, rollouts: 1, obs: vec![0.0; 12], targets: vec![0], actions: vec![0, 0], rewards: vec![1.0, 1.0], flags: vec![0, 0], mu_taken: vec![1.0, 1.0], policy_versions: vec![0], hosts: vec![0], ..Default::default() };
        let bias_grad = |logits: [f32; 2], extra: f32| {
            bias.set(&Tensor::new(&logits, &model.device).unwrap()).unwrap();
            let mut a2c = A2c::new(&model, A2cConfig { entropy_coef: 0.0, value_coef: 0.0, action_floor: 0.01, ..Default::default() }).unwrap();
            a2c.action_floor_extra = extra;
            let (loss, stats) = a2c.loss(&model, &batch).unwrap();
            (loss.backward().unwrap().get(bias.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), stats.least_action_prob)
        };
        // Logits 40 apart: π(1) ≈ e^−40; the policy loss's gradient is ≈ 0 there, as is the entropy's.
        let (g, least) = bias_grad([20.0, -20.0], 0.0);
        assert!(least < 1e-12 && g.iter().all(|g| g.abs() < 1e-6), "{least} {g:?}");
        // λ = 0.5 adds 0.5·(−log π(1)), whose gradient on the logits is 0.5·(π − e₁) = (0.5, −0.5):
        // descent raises the neglected action whatever its probability.
        let (g, _) = bias_grad([20.0, -20.0], 0.5);
        assert!((g[0] - 0.5).abs() < 1e-4 && (g[1] + 0.5).abs() < 1e-4, "{g:?}");
        // With both actions above the floor the same λ pulls nothing.
        let (g, least) = bias_grad([0.5, -0.5], 0.5);
        let (g0, _) = bias_grad([0.5, -0.5], 0.0);
        assert!(least > 0.1, "{least}");
        assert!(g.iter().zip(&g0).all(|(a, b)| (a - b).abs() < 1e-7), "{g:?} against {g0:?}");
    }

    #[test]
    fn the_entropy_floor_weight_grows_below_the_floor_and_returns_to_zero_above_it() {
        let model = Model::new(crate::net::NetConfig::mlp(4, 2, 1, 8), 1).unwrap();
        let mut a2c = A2c::new(&model, A2cConfig { entropy_floor: 0.3, entropy_floor_rate: 0.05, ..Default::default() }).unwrap();
        assert_eq!(a2c.entropy_weight(), 0.01);
        a2c.track_floors(&with_entropy(0.1)); // 0.2 nats below: λ = 0.05 · 0.2
        assert!((a2c.entropy_extra - 0.01).abs() < 1e-7 && (a2c.entropy_weight() - 0.02).abs() < 1e-7);
        a2c.track_floors(&with_entropy(0.1));
        assert!((a2c.entropy_extra - 0.02).abs() < 1e-7);
        a2c.track_floors(&with_entropy(0.5)); // 0.2 above: back by 0.01
        assert!((a2c.entropy_extra - 0.01).abs() < 1e-7);
        for _ in 0..10 {
            a2c.track_floors(&with_entropy(1.0));
        }
        assert_eq!(a2c.entropy_extra, 0.0, "never below 0: above the floor the update is β's alone");
        for _ in 0..1000 {
            a2c.track_floors(&with_entropy(0.0));
        }
        assert_eq!(a2c.entropy_extra, 1.0, "at most 1");
        a2c.track_floors(&with_entropy(f32::NAN));
        assert_eq!(a2c.entropy_extra, 1.0, "a non-finite entropy moves nothing");
        let mut off = A2c::new(&model, A2cConfig::default()).unwrap();
        off.track_floors(&with_entropy(0.0));
        assert_eq!((off.entropy_extra, off.entropy_weight()), (0.0, 0.01), "no floor, no λ");
    }

    #[test]
    fn a_critic_only_update_is_the_value_loss_and_leaves_the_policy_head_untouched() {
        let model = Model::new(crate::net::NetConfig::mlp(4, 2, 1, 8), 1).unwrap();
        let batch = RolloutBatch { steps: 2, obs_len: 4, rollouts: 1, obs: vec![0.3; 12], targets: vec![0], actions: vec![1, 0], rewards: vec![-1.0, 5.0], flags: vec![0, 0], mu_taken: vec![0.5, 0.5], policy_versions: vec![0], hosts: vec![0], ..Default::default() };
        let mut a2c = A2c::new(&model, A2cConfig { entropy_floor: 0.3, ..Default::default() }).unwrap();
        a2c.entropy_extra = 0.5;
        let (full, full_stats) = a2c.loss(&model, &batch).unwrap();
        a2c.set_critic_only(true);
        let (critic, stats) = a2c.loss(&model, &batch).unwrap();
        let value_part = stats.value_loss * a2c.config.value_coef;
        assert!((critic.to_scalar::<f32>().unwrap() - value_part).abs() < 1e-6, "{} against {value_part}", critic.to_scalar::<f32>().unwrap());
        assert!((full.to_scalar::<f32>().unwrap() - full_stats.loss).abs() < 1e-6 && (full_stats.loss - value_part).abs() > 1e-3);
        let grads = critic.backward().unwrap();
        let vars = model.sorted_vars();
        let head = |suffix: &str| vars.iter().find(|(name, _)| name.ends_with(suffix)).unwrap().1.clone();
        let policy_grad = grads.get(head("policy.weight").as_tensor()).map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()).unwrap_or(0.0);
        assert_eq!(policy_grad, 0.0, "the critic's loss moved the policy head");
        assert!(grads.get(head("q.weight").as_tensor()).is_some(), "the critic's head did not learn");
        // The floor's λ does not move on an update that did not train the policy (the core's path).
        // (Its entropy, ≈ ln 2, is above the floor: a step that tracked it would lower λ.)
        let no_penalty = || -> std::result::Result<Option<Tensor>, LearnerError> { Ok(None) };
        let no_guard = |_: &str, _: f32| -> std::result::Result<(), LearnerError> { Ok(()) };
        Algorithm::on_policy(&mut a2c, &model, &batch, &no_penalty, &no_guard).unwrap();
        assert_eq!(a2c.entropy_extra, 0.5);
        a2c.set_critic_only(false);
        a2c.track_floors(&with_entropy(0.0));
        assert!(a2c.entropy_extra > 0.5, "below the floor λ grows once the policy trains again");
    }

    #[test]
    fn below_the_floor_a_saturated_policy_is_pulled_back_towards_uniform() {
        let model = Model::new(crate::net::NetConfig::mlp(4, 2, 1, 8), 1).unwrap();
        let vars = model.sorted_vars();
        let (_, bias) = vars.iter().find(|(name, _)| name.ends_with("policy.bias")).unwrap();
        // Logits 40 apart: π(1) ≈ e^−40, the entropy and its gradient are zero in f32.
        bias.set(&Tensor::new(&[20.0f32, -20.0], &model.device).unwrap()).unwrap();
        let batch = RolloutBatch { steps: 2, obs_len: 4, rollouts: 1, obs: vec![0.0; 12], targets: vec![0], actions: vec![0, 0], rewards: vec![1.0, 1.0], flags: vec![0, 0], mu_taken: vec![1.0, 1.0], policy_versions: vec![0], hosts: vec![0], ..Default::default() };
        let bias_grad = |extra: f32| {
            let mut a2c = A2c::new(&model, A2cConfig { entropy_coef: 0.0, entropy_floor: 0.1, value_coef: 0.0, ..Default::default() }).unwrap();
            a2c.entropy_extra = extra;
            let (loss, stats) = a2c.loss(&model, &batch).unwrap();
            assert!(stats.entropy < 1e-6, "{}", stats.entropy);
            loss.backward().unwrap().get(bias.as_tensor()).unwrap().to_vec1::<f32>().unwrap()
        };
        // Without λ nothing moves the bias (the taken action's log π is 0, the advantage's push too).
        assert!(bias_grad(0.0).iter().all(|g| g.abs() < 1e-6), "{:?}", bias_grad(0.0));
        // With λ = 0.5 the bias's gradient is λ(π − 1/K) = ±0.25: descent raises the neglected action.
        let g = bias_grad(0.5);
        assert!((g[0] - 0.25).abs() < 1e-4 && (g[1] + 0.25).abs() < 1e-4, "{g:?}");
        assert!((kl_from_uniform(&Tensor::new(&[[0.5f32.ln(), 0.5f32.ln()]], &model.device).unwrap()).unwrap().to_scalar::<f32>().unwrap()).abs() < 1e-6);
    }

    #[test]
    fn hbsr_sums_the_positive_correlations_of_states_more_than_xi_apart_within_an_episode() {
        // One rollout of 4 steps (and its bootstrap row, which is not a step).
        let rows = [[1.0f32, 2.0, 3.0], [3.0, 2.0, 1.0], [1.0, 2.0, 3.0], [1.0, 3.0, 2.0], [9.0, 0.0, 9.0]];
        let torso = Tensor::from_vec(rows.concat(), (5, 3), &candle_core::Device::Cpu).unwrap();
        let batch = |flags: Vec<u8>| RolloutBatch { steps: 4, rollouts: 1, flags, ..Default::default() };
        let hbsr = |b: &RolloutBatch, gap| hbsr_loss(&torso, b, gap).unwrap().to_scalar::<f32>().unwrap();
        // ξ = 1: pairs (2,0) ρ = 1, (3,0) ρ = 0.5, (3,1) ρ = −0.5 → 0; over 4 steps.
        assert!((hbsr(&batch(vec![0; 4]), 1) - 1.5 / 4.0).abs() < 1e-5);
        // ξ = 0 adds the neighbours: (1,0) −1, (2,1) −1, (3,2) 0.5.
        assert!((hbsr(&batch(vec![0; 4]), 0) - 2.0 / 4.0).abs() < 1e-5);
        // An episode ends after step 2: step 3 pairs with nothing before it.
        assert!((hbsr(&batch(vec![0, 0, FLAG_DONE, 0]), 1) - 1.0 / 4.0).abs() < 1e-5);
        assert!((hbsr(&batch(vec![0, 0, FLAG_TRUNCATED, 0]), 1) - 1.0 / 4.0).abs() < 1e-5);
        // Its gradient lowers the correlation it measures.
        let var = candle_core::Var::from_tensor(&torso).unwrap();
        let b = batch(vec![0; 4]);
        let grads = hbsr_loss(var.as_tensor(), &b, 1).unwrap().backward().unwrap();
        let stepped = (var.as_tensor() - (grads.get(var.as_tensor()).unwrap() * 0.1).unwrap()).unwrap();
        assert!(hbsr_loss(&stepped, &b, 1).unwrap().to_scalar::<f32>().unwrap() < hbsr(&b, 1));
    }

    #[test]
    fn hbsr_over_episodes_pairs_a_chunk_with_its_episodes_earlier_chunks_as_one_long_chunk_would() {
        let dev = candle_core::Device::Cpu;
        let rows = [[1.0f32, 2.0, 3.0], [3.0, 2.0, 1.0], [1.0, 2.0, 3.0], [1.0, 3.0, 2.0]];
        let boot = [9.0f32, 0.0, 9.0];
        // The episode as one 4-step chunk: Σ over its pairs more than ξ = 1 apart is 1.5 (test above).
        let whole = Tensor::from_vec([rows.concat(), boot.to_vec()].concat(), (5, 3), &dev).unwrap();
        let one = RolloutBatch { steps: 4, rollouts: 1, flags: vec![0; 4], agent_ids: vec![7], episode_ids: vec![3; 4], ..Default::default() };
        let sum_whole = hbsr_loss(&whole, &one, 1).unwrap().to_scalar::<f32>().unwrap() * 4.0;
        // The same steps as two 2-step chunks of agent 7's episode 3, one update each.
        let half = |k: usize, episode: u32| {
            let torso = Tensor::from_vec([rows[2 * k].to_vec(), rows[2 * k + 1].to_vec(), boot.to_vec()].concat(), (3, 3), &dev).unwrap();
            (torso, RolloutBatch { steps: 2, rollouts: 1, flags: vec![0; 2], agent_ids: vec![7], episode_ids: vec![episode; 2], ..Default::default() })
        };
        let mut history = EpisodeStates::default();
        let mut sum_halves = 0.0;
        for k in 0..2 {
            let (torso, b) = half(k, 3);
            sum_halves += hbsr_loss_over_episodes(&torso, &b, 1, &mut history).unwrap().to_scalar::<f32>().unwrap() * 2.0;
        }
        assert!((sum_halves - sum_whole).abs() < 1e-5 && (sum_whole - 1.5).abs() < 1e-5, "{sum_halves} against {sum_whole}");
        // By chunk, the pairs across the boundary are missing: (2,0) ρ = 1 and (3,0) ρ = 0.5.
        let by_chunk: f32 = (0..2).map(|k| { let (t, b) = half(k, 3); hbsr_loss(&t, &b, 1).unwrap().to_scalar::<f32>().unwrap() * 2.0 }).sum();
        assert!(by_chunk.abs() < 1e-5, "{by_chunk}");
        // A chunk of another episode of the agent pairs with nothing before it.
        let (torso, b) = half(1, 4);
        let mut fresh = EpisodeStates::default();
        let (t0, b0) = half(0, 3);
        hbsr_loss_over_episodes(&t0, &b0, 1, &mut fresh).unwrap();
        assert!(hbsr_loss_over_episodes(&torso, &b, 1, &mut fresh).unwrap().to_scalar::<f32>().unwrap().abs() < 1e-5);
        // An episode that ended at a chunk's last step leaves nothing to pair with.
        let mut ended = EpisodeStates::default();
        let (t0, mut b0) = half(0, 3);
        b0.flags[1] = FLAG_DONE;
        hbsr_loss_over_episodes(&t0, &b0, 1, &mut ended).unwrap();
        assert!(ended.by_agent.is_empty());
        // The gradient reaches only this chunk's states, and lowers the correlation across the boundary.
        let (t1, b1) = half(1, 3);
        let var = candle_core::Var::from_tensor(&t1).unwrap();
        let mut h = EpisodeStates::default();
        let (t0, b0) = half(0, 3);
        hbsr_loss_over_episodes(&t0, &b0, 1, &mut h).unwrap();
        let before = h.by_agent[&7].1.clone();
        let loss = hbsr_loss_over_episodes(var.as_tensor(), &b1, 1, &mut EpisodeStates { by_agent: [(7, (3, before.clone()))].into() }).unwrap();
        let grads = loss.backward().unwrap();
        let stepped = (var.as_tensor() - (grads.get(var.as_tensor()).unwrap() * 0.1).unwrap()).unwrap();
        let after = hbsr_loss_over_episodes(&stepped, &b1, 1, &mut EpisodeStates { by_agent: [(7, (3, before))].into() }).unwrap();
        assert!(after.to_scalar::<f32>().unwrap() < loss.to_scalar::<f32>().unwrap());
    }

    #[test]
    fn a_batch_unrolls_each_rollout_from_the_state_its_chunk_carried_and_resets_after_an_episode_ends() {
        use opr_proto::traj::{ObsDtype, TrajKind, TrajShape, TrajWriter};
        let chunk = |state_len: usize| {
            let shape = TrajShape { agents: 2, steps: 3, obs_len: 1, obs_dtype: ObsDtype::F32, num_actions: 2, state_len };
            let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
            let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
            w.set_agent_ids(&[0, 1]);
            for t in 0..3 {
                for a in 0..2 {
                    w.set_step(t, a, 1, &[t as f32], 0, 0.0, if a == 0 && t == 1 { FLAG_DONE } else { 0 }, &[0.5, 0.5], &[0.0, 0.0]);
                }
            }
            for a in 0..state_len.min(2) {
                w.set_initial_state(a, &vec![a as f32 + 0.5; state_len]);
            }
            buf
        };
        let mut batch = RolloutBatch::default();
        let buf = chunk(2);
        batch.push_chunk(&TrajView::parse(buf.as_bytes(), &opr_proto::traj::Expect::any()).unwrap()).unwrap();
        let seqs = batch.sequences();
        assert_eq!(seqs.lens, vec![4, 4]);
        // Agent 0's episode ended at step 1: its state is zeroed before step 2's row.
        assert_eq!(seqs.resets, vec![false, false, true, false, false, false, false, false]);
        assert_eq!(seqs.h0, vec![0.5, 0.5, 1.5, 1.5]);
        // A chunk of another state size does not join the batch.
        let other = chunk(0);
        let err = batch.push_chunk(&TrajView::parse(other.as_bytes(), &opr_proto::traj::Expect::any()).unwrap()).unwrap_err();
        assert!(err.to_string().contains("recurrent state 0"), "{err}");
    }

    #[test]
    fn n_step_returns_by_hand() {
        // one rollout, 3 steps, bootstrap V(s_3) = 10
        let values = [1.0, 2.0, 3.0, 10.0];
        let r = n_step_returns(&[1.0, 1.0, 1.0], &[0, 0, 0], &values, 3, 0.5);
        assert_eq!(r, vec![1.0 + 0.5 * (1.0 + 0.5 * (1.0 + 0.5 * 10.0)), 1.0 + 0.5 * (1.0 + 0.5 * 10.0), 1.0 + 0.5 * 10.0]);
        let r = n_step_returns(&[1.0, 1.0, 1.0], &[0, FLAG_DONE, 0], &values, 3, 0.5);
        assert_eq!(r, vec![1.5, 1.0, 6.0]);
        let r = n_step_returns(&[1.0, 1.0, 1.0], &[0, FLAG_TRUNCATED, 0], &values, 3, 0.5);
        assert_eq!(r, vec![1.0 + 0.5 * 2.0, 2.0, 6.0]);
    }

    #[test]
    fn the_v_critic_is_the_policy_weighted_q_and_moves_every_action_by_its_probability() {
        let dev = candle_core::Device::Cpu;
        let pi = candle_core::Var::from_slice(&[0.25f32, 0.75], (1, 2), &dev).unwrap();
        let q = candle_core::Var::from_slice(&[1.0f32, 3.0], (1, 2), &dev).unwrap();
        let q_a = q.as_tensor().narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
        let taken = Critic::Q.estimate(pi.as_tensor(), q.as_tensor(), q_a.clone()).unwrap();
        assert_eq!(taken.to_vec1::<f32>().unwrap(), vec![1.0]);
        let v = Critic::V.estimate(pi.as_tensor(), q.as_tensor(), q_a).unwrap();
        assert_eq!(v.to_vec1::<f32>().unwrap(), vec![0.25 + 0.75 * 3.0]);
        // ∂V/∂Q(s,a) = π(a|s); π is held fixed, so the critic loss does not move the policy.
        let grads = v.sum_all().unwrap().backward().unwrap();
        assert_eq!(grads.get(q.as_tensor()).unwrap().to_vec2::<f32>().unwrap(), vec![vec![0.25, 0.75]]);
        assert!(grads.get(pi.as_tensor()).is_none());
    }

    #[test]
    fn advantages_are_the_n_step_ones_at_lambda_one_and_gae_below() {
        // Two rollouts of 3 steps; the second ends its episode at step 1.
        let batch = RolloutBatch { steps: 3, obs_len: 1, rollouts: 2, obs: vec![0.0; 8], targets: vec![0, 0], actions: vec![0; 6], rewards: vec![1.0, 0.0, 2.0, 1.0, 1.0, 1.0], flags: vec![0, 0, 0, 0, FLAG_DONE, 0], mu_taken: vec![0.5; 6], policy_versions: vec![0, 0], hosts: vec![0, 0], ..Default::default() };
        let values = [1.0, 2.0, 3.0, 10.0, 0.5, 0.5, 0.5, 4.0];
        let (adv, returns) = advantages(&batch, &values, 0.5, 1.0, 0.0);
        assert_eq!(returns, n_step_returns(&batch.rewards, &batch.flags, &values, 3, 0.5));
        assert_eq!(adv, vec![returns[0] - 1.0, returns[1] - 2.0, returns[2] - 3.0, returns[3] - 0.5, returns[4] - 0.5, returns[5] - 0.5]);
        let (adv, returns) = advantages(&batch, &values, 0.5, 0.5, 0.0);
        assert_eq!(adv, crate::ppo::gae(&batch.rewards, &batch.flags, &values, 3, 0.5, 0.5));
        // The critic's target is the λ-return A + V(s).
        assert_eq!(returns[2], adv[2] + 3.0);
        assert_eq!(returns[5], adv[5] + 0.5);
    }

    #[test]
    fn the_novelty_bonus_is_paid_on_new_places_only_and_leaves_the_batch_rewards_as_they_were() {
        // One rollout of 3 steps ending in an unsuccessful Done; the first two reached new cells.
        let flags = vec![FLAG_NEW_PLACE, FLAG_NEW_PLACE, FLAG_DONE];
        let batch = RolloutBatch { steps: 3, obs_len: 1, rollouts: 1, obs: vec![0.0; 4], targets: vec![0], actions: vec![0, 0, 5], rewards: vec![-0.01; 3], flags, mu_taken: vec![0.5; 3], policy_versions: vec![0], hosts: vec![0], ..Default::default() };
        let values = [0.0, 0.0, 0.0, 7.0];
        let (_, plain) = advantages(&batch, &values, 0.5, 1.0, 0.0);
        let (_, bonus) = advantages(&batch, &values, 0.5, 1.0, 0.02);
        // By hand: R₂ = −0.01 (Done: no bootstrap), R₁ = 0.01 + 0.5·R₂, R₀ = 0.01 + 0.5·R₁.
        let r2 = -0.01f32;
        let r1 = 0.01 + 0.5 * r2;
        assert_eq!(bonus, vec![0.01 + 0.5 * r1, r1, r2]);
        assert_eq!(plain, vec![-0.01 + 0.5 * (-0.01 + 0.5 * -0.01), -0.01 + 0.5 * -0.01, -0.01]);
        assert_eq!(batch.rewards, vec![-0.01; 3]);
    }
}
