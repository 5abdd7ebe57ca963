//! The network: a shared torso with a policy head π(a|s) and a Q head Q(s,·); V(s) = Σ_a π(a|s) Q(s,a).
//!
//! The torso is two dense layers over the input vector. For a semantic-depth camera the input is
//! encoded first: the image is pooled into 2×2 cells, each described by its nearest depth and how
//! many of its rays hit each class (so a 12 cm alarm clock seen by one ray survives the pooling),
//! followed by the previous action and the target, both one-hot (the first layer's columns for
//! them are the learned target and action embeddings). Pooling keeps the first layer small: the
//! learner trains ≈ 5× more samples/s than with a per-ray embedding of the full image.
//!
//! Parameters have stable names (`torso.fc1`, `policy`, `q`, …) and travel as one flat f32 vector in
//! name order, so the actor's inference copy and the learner's training copy load the same weights.

use candle_core::{DType, Device, Module, Result, Tensor, Var, D};
use crate::sparse::{SparseInputMatmul, SparseRows};
use crate::tanh::tanh;
use std::sync::Arc;
use crate::dense::{add_bias, linear, Linear};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

/// What the torso remembers between steps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Memory {
    /// Two dense layers: each step sees only its own observation.
    #[default]
    None,
    /// A GRU cell in place of the second dense layer: its state (`hidden` floats per agent) is
    /// carried from step to step and zeroed at each episode's start.
    Gru,
    /// HiNL's History-aware State Estimation (seed 004, eqs. 1–5) in place of the second dense
    /// layer: the state is the last τ navigation states and the episode's step count
    /// (τ·`hidden` + 1 floats per agent), zeroed at each episode's start. See [`HaseConfig`].
    Hase,
}

/// What the Q head (the critic) reads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CriticTorso {
    /// The policy's torso: one set of features serves π and Q.
    #[default]
    Shared,
    /// Two dense layers of its own (`critic.fc1`, `critic.fc2`, as wide as the torso's) over the
    /// same input, as Stable Baselines' `MlpPolicy` (the implementations behind seed 001's Table I)
    /// gives π and V separate 64 × 64 networks: the value loss's gradient then never moves the
    /// policy's features. Networks without memory only.
    Separate,
}

/// HaSE's settings (`[learner.hase]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HaseConfig {
    /// τ: the past states the cross-attention reads (HiNL: 5).
    pub tau: usize,
    /// Add the absolute temporal embedding (sinusoidal, of the step each past state was estimated
    /// at) to the past states before the attention reads them, as HiNL does; `false` is HiNL's
    /// "w/o tem." ablation.
    pub temporal_embedding: bool,
}

impl Default for HaseConfig {
    fn default() -> Self {
        Self { tau: 5, temporal_embedding: true }
    }
}

/// Most past states HaSE may read (τ): the state grows by `hidden` floats per one.
pub const MAX_HASE_TAU: usize = 32;
/// Positions of the temporal embedding's table; later steps share its last row.
const HASE_POSITIONS: usize = 4096;

/// Architecture of the actor-critic network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// Observation features per step (after decoding u8 to f32).
    pub obs_len: usize,
    pub num_actions: usize,
    /// With more than one target, a one-hot target id is appended to the input.
    pub num_targets: usize,
    /// Width of the two torso layers.
    pub hidden: usize,
    /// A semantic-depth camera of `camera_cols × camera_rows` rays at the start of the observation:
    /// the depths then the class ids, row-major (0: the observation is a plain feature vector).
    #[serde(default)]
    pub camera_cols: usize,
    #[serde(default)]
    pub camera_rows: usize,
    /// Class ids the camera can report.
    #[serde(default)]
    pub camera_classes: usize,
    /// The observation ends with the previous action id (`num_actions` = none), fed one-hot.
    #[serde(default)]
    pub prev_action: bool,
    /// After that, the observation's last element is the target id (fed one-hot in place of the
    /// chunk's target: the world draws a target every episode).
    #[serde(default)]
    pub target_in_obs: bool,
    #[serde(default)]
    pub memory: Memory,
    /// With `memory = Hase`.
    #[serde(default)]
    pub hase: HaseConfig,
    #[serde(default)]
    pub critic_torso: CriticTorso,
    /// The Q head as V(s) + A(s,·) − mean_a A(s,a) (Wang et al.'s dueling network, Stable
    /// Baselines' DQN default): `q` gives A, `q_value` (one output) V. Networks without memory only.
    #[serde(default)]
    pub dueling: bool,
}

impl NetConfig {
    /// The network for a world's observations and actions, with torso layers `hidden` wide.
    pub fn new(obs: &opr_proto::ObsSpec, hidden: usize) -> Self {
        Self {
            obs_len: obs.obs_len,
            num_actions: obs.num_actions,
            num_targets: obs.num_targets,
            hidden,
            camera_cols: obs.camera_cols,
            camera_rows: obs.camera_rows,
            camera_classes: obs.camera_classes,
            prev_action: obs.prev_action,
            target_in_obs: obs.target_in_obs,
            memory: Memory::None,
            hase: HaseConfig::default(),
            critic_torso: CriticTorso::Shared,
            dueling: false,
        }
    }

    /// A plain MLP over `obs_len` features.
    pub fn mlp(obs_len: usize, num_actions: usize, num_targets: usize, hidden: usize) -> Self {
        Self { obs_len, num_actions, num_targets, hidden, camera_cols: 0, camera_rows: 0, camera_classes: 0, prev_action: false, target_in_obs: false, memory: Memory::None, hase: HaseConfig::default(), critic_torso: CriticTorso::Shared, dueling: false }
    }

    /// The recurrent state's floats per agent (0 without memory).
    pub fn state_len(&self) -> usize {
        match self.memory {
            Memory::None => 0,
            Memory::Gru => self.hidden,
            Memory::Hase => self.hase.tau * self.hidden + 1,
        }
    }

    fn target_len(&self) -> usize {
        if self.num_targets > 1 {
            self.num_targets
        } else {
            0
        }
    }

    fn prev_action_len(&self) -> usize {
        if self.prev_action {
            self.num_actions + 1
        } else {
            0
        }
    }

    pub fn camera_rays(&self) -> usize {
        self.camera_cols * self.camera_rows
    }

    /// Pooled camera cells (2×2 rays each; an odd last column or row pools fewer).
    pub fn camera_cells(&self) -> usize {
        self.camera_cols.div_ceil(2) * self.camera_rows.div_ceil(2)
    }

    /// Observation features that enter the dense layers as they are (after the camera part).
    fn plain_obs_len(&self) -> usize {
        self.obs_len - 2 * self.camera_rays() - self.prev_action as usize - self.target_in_obs as usize
    }

    /// Width of the input built by [`Model::input`].
    pub fn input_len(&self) -> usize {
        self.camera_cells() * (1 + self.camera_classes) + self.plain_obs_len() + self.prev_action_len() + self.target_len()
    }

    /// Identifies the architecture on the params topic (FNV-1a of the dimensions).
    pub fn arch_hash(&self) -> u32 {
        let mut h: u32 = 0x811c_9dc5;
        // A network without memory keeps the hash it had before memory existed.
        let memory: &[usize] = match self.memory {
            Memory::None => &[],
            Memory::Gru => &[1],
            Memory::Hase => &[2, self.hase.tau, self.hase.temporal_embedding as usize],
        };
        // So does one that takes its target from the chunk.
        let target_in_obs: &[usize] = if self.target_in_obs { &[3] } else { &[] };
        // And one whose critic shares the torso through a plain Q head.
        let critic: &[usize] = match (self.critic_torso, self.dueling) {
            (CriticTorso::Shared, false) => &[],
            (CriticTorso::Separate, false) => &[4],
            (CriticTorso::Shared, true) => &[5],
            (CriticTorso::Separate, true) => &[4, 5],
        };
        let dims = [self.obs_len, self.num_actions, self.num_targets, self.hidden, self.camera_cols, self.camera_rows, self.camera_classes, self.prev_action as usize];
        for v in dims.into_iter().chain(memory.iter().copied()).chain(target_in_obs.iter().copied()).chain(critic.iter().copied()) {
            for b in (v as u64).to_le_bytes() {
                h = (h ^ b as u32).wrapping_mul(0x0100_0193);
            }
        }
        h
    }
}

/// Outputs of one forward pass over a batch of B states.
pub struct Heads {
    /// [B, N] log π(·|s).
    pub log_pi: Tensor,
    /// [B, N] π(·|s).
    pub pi: Tensor,
    /// [B, N] Q(s,·).
    pub q: Tensor,
    /// [B, hidden] the torso's output: with memory, the navigation state sₜ (HbSR regularises it).
    pub torso: Tensor,
}

impl Heads {
    /// [B] V(s) = Σ_a π(a|s) Q(s,a).
    pub fn value(&self) -> Result<Tensor> {
        (&self.pi * &self.q)?.sum(D::Minus1)
    }
}

/// The torso's second stage: a dense layer, or a recurrent cell with its state.
enum Torso2 {
    Dense(Linear),
    Gru(GruCell),
    Hase(HaseCell),
}

impl Torso2 {
    /// The part of a recurrent step that needs no state, for all rows at once: `h1` [B, H] → the
    /// input side of the gates.
    fn input_side(&self, h1: &Tensor) -> Result<Tensor> {
        match self {
            Self::Dense(fc2) => fc2.forward(h1),
            Self::Gru(c) => c.ih.forward(h1),
            Self::Hase(c) => c.ih.forward(h1),
        }
    }

    /// One recurrent step: `gi` from [`Torso2::input_side`], `state` [B, state_len] → the torso's
    /// output [B, H] and the next state.
    fn step(&self, gi: &Tensor, state: &Tensor) -> Result<(Tensor, Tensor)> {
        match self {
            Self::Dense(_) => Ok((tanh(gi)?, state.clone())),
            Self::Gru(c) => {
                let h = c.step(gi, state)?;
                Ok((h.clone(), h))
            }
            Self::Hase(c) => c.step(gi, state),
        }
    }
}

/// A GRU cell as PyTorch's: r = σ(W_ir x + W_hr h), z = σ(W_iz x + W_hz h),
/// n = tanh(W_in x + r ⊙ (W_hn h)), h' = (1 − z) ⊙ n + z ⊙ h (each W with its bias).
struct GruCell {
    /// x → [r | z | n], 3H wide.
    ih: Linear,
    /// h → [r | z | n], 3H wide.
    hh: Linear,
}

impl GruCell {
    /// One step for B rows: `gi` = ih(x) [B, 3H], `h` [B, H] → h' [B, H].
    fn step(&self, gi: &Tensor, h: &Tensor) -> Result<Tensor> {
        let hidden = h.dim(1)?;
        let gh = self.hh.forward(h)?;
        let part = |t: &Tensor, i: usize| t.narrow(1, i * hidden, hidden);
        let r = candle_nn::ops::sigmoid(&(part(gi, 0)? + part(&gh, 0)?)?)?;
        let z = candle_nn::ops::sigmoid(&(part(gi, 1)? + part(&gh, 1)?)?)?;
        let n = tanh(&(part(gi, 2)? + (r * part(&gh, 2)?)?)?)?;
        // (1 − z) ⊙ n + z ⊙ h = n + z ⊙ (h − n)
        &n + (z * (h - &n)?)?
    }
}

/// HiNL's HaSE (seed 004, eqs. 1–5), over v = the first torso layer's output (which carries the
/// camera, the previous action and the target):
/// s′ₜ = σ(FFN(sₜ₋₁) + FFN(v)) (1); zₜ = cross-attention from s′ₜ over the last τ states, each plus
/// the temporal embedding of its step (2); gₜ = σ(sₜ₋₁ − zₜ) (3); iₜ = tanh(FFN(sₜ₋₁) + FFN(v)) ⊙
/// σ(FFN(sₜ₋₁) + FFN(v)) (4); sₜ = tanh(sₜ₋₁ ⊙ gₜ + iₜ) (5). Each FFN is one linear layer; the
/// three of each side are one 3H-wide layer. The attention has one head, scaled dot products,
/// and reads only the states of the current episode (the zero state before its first step
/// included, so it always has one).
///
/// The state per agent is [sₜ₋₁, sₜ₋₂, …, sₜ₋τ, t]: the τ newest states, newest first, and the
/// steps taken in the episode (a float; slot k was estimated at step t − 1 − k).
struct HaseCell {
    /// v → [s′ | i's tanh | i's gate], 3H wide.
    ih: Linear,
    /// sₜ₋₁ → the same.
    hh: Linear,
    query: Linear,
    key: Linear,
    value: Linear,
    tau: usize,
    /// [HASE_POSITIONS, H] sinusoidal embeddings of positions 0.. (position = step + 1, so the
    /// zero state before the first step has 0); `None` without the temporal embedding.
    positions: Option<Tensor>,
}

impl HaseCell {
    fn new(h: usize, config: HaseConfig, vb: &VarBuilder) -> Result<Self> {
        let positions = if config.temporal_embedding {
            let table: Vec<f32> = (0..HASE_POSITIONS)
                .flat_map(|p| {
                    (0..h).map(move |d| {
                        let angle = p as f64 / 10_000f64.powf((d / 2 * 2) as f64 / h as f64);
                        (if d % 2 == 0 { angle.sin() } else { angle.cos() }) as f32
                    })
                })
                .collect();
            Some(Tensor::from_vec(table, (HASE_POSITIONS, h), vb.device())?)
        } else {
            None
        };
        Ok(Self {
            ih: linear(h, 3 * h, vb.pp("torso.hase.ih"))?,
            hh: linear(h, 3 * h, vb.pp("torso.hase.hh"))?,
            query: linear(h, h, vb.pp("torso.hase.query"))?,
            key: linear(h, h, vb.pp("torso.hase.key"))?,
            value: linear(h, h, vb.pp("torso.hase.value"))?,
            tau: config.tau,
            positions,
        })
    }

    /// One step for B rows: `gi` = ih(v) [B, 3H], `state` [B, τH + 1] → (sₜ [B, H], next state).
    fn step(&self, gi: &Tensor, state: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, tau) = (state.dim(0)?, self.tau);
        let h = gi.dim(1)? / 3;
        let dev = state.device();
        let history = state.narrow(1, 0, tau * h)?;
        let s_prev = history.narrow(1, 0, h)?;
        let steps: Vec<f32> = state.narrow(1, tau * h, 1)?.flatten_all()?.to_vec1()?;
        let gh = self.hh.forward(&s_prev)?;
        let part = |t: &Tensor, i: usize| t.narrow(1, i * h, h);
        let sigmoid = candle_nn::ops::sigmoid;
        // (1) the prior state, the attention's query.
        let prior = sigmoid(&(part(gi, 0)? + part(&gh, 0)?)?)?;
        // (2) the dominant historical states: attention over the episode's past states.
        let mut past = history.reshape((b, tau, h))?;
        if let Some(table) = &self.positions {
            let at: Vec<u32> = steps.iter().flat_map(|&t| (0..tau).map(move |k| (t as i64 - k as i64).clamp(0, HASE_POSITIONS as i64 - 1) as u32)).collect();
            past = (past + table.index_select(&Tensor::from_vec(at, b * tau, dev)?, 0)?.reshape((b, tau, h))?)?;
        }
        let keys = self.key.forward(&past)?;
        let values = self.value.forward(&past)?;
        let query = self.query.forward(&prior)?.unsqueeze(2)?;
        let scores = (keys.matmul(&query)?.squeeze(2)? / (h as f64).sqrt())?;
        // Slot k holds the state of step t − 1 − k: it belongs to this episode while k ≤ t.
        let mask: Vec<f32> = steps.iter().flat_map(|&t| (0..tau).map(move |k| if k as f32 <= t { 0.0 } else { -1e9 })).collect();
        // softmax, not softmax_last_dim: candle's fused op has no backward pass.
        let weights = candle_nn::ops::softmax(&(scores + Tensor::from_vec(mask, (b, tau), dev)?)?, D::Minus1)?;
        let dominant = weights.unsqueeze(1)?.matmul(&values)?.squeeze(1)?;
        // (3) the guidance, (4) the innovation, (5) the fusion.
        let guidance = sigmoid(&(&s_prev - dominant)?)?;
        let innovation = (tanh(&(part(gi, 1)? + part(&gh, 1)?)?)? * sigmoid(&(part(gi, 2)? + part(&gh, 2)?)?)?)?;
        let s = tanh(&((s_prev * guidance)? + innovation)?)?;
        let next_steps = Tensor::from_vec(steps.iter().map(|t| t + 1.0).collect::<Vec<f32>>(), (b, 1), dev)?;
        let mut parts = vec![s.clone()];
        if tau > 1 {
            parts.push(history.narrow(1, 0, (tau - 1) * h)?);
        }
        parts.push(next_steps);
        Ok((s, Tensor::cat(&parts, 1)?))
    }
}

/// How the rows of a recurrent forward pass form sequences: consecutive rows, `lens[s]` of them
/// for sequence s, in order; `resets[r]`: the state is zeroed before row r (an episode starts
/// there); `h0`: each sequence's state before its first row (S × state_len, empty: zeros).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sequences {
    pub lens: Vec<usize>,
    pub resets: Vec<bool>,
    pub h0: Vec<f32>,
}

impl Sequences {
    /// Whole episodes of `lens` rows each, every one from a zero state.
    pub fn episodes(lens: Vec<usize>) -> Self {
        let rows = lens.iter().sum();
        Self { lens, resets: vec![false; rows], h0: Vec::new() }
    }

    pub fn rows(&self) -> usize {
        self.lens.iter().sum()
    }
}

/// A batch of network inputs [B, input_len]: dense, or a camera network's larger batch as its
/// non-zero values only (built so by [`Model::input`]).
#[derive(Clone, Debug)]
pub enum Input {
    Dense(Tensor),
    Sparse(Arc<SparseRows>),
}

impl From<Tensor> for Input {
    fn from(x: Tensor) -> Self {
        Self::Dense(x)
    }
}

impl Input {
    pub fn rows(&self) -> Result<usize> {
        match self {
            Self::Dense(x) => x.dim(0),
            Self::Sparse(x) => Ok(x.rows()),
        }
    }

    /// The batch as a dense tensor (written out when sparse).
    pub fn to_dense(&self, device: &Device) -> Result<Tensor> {
        match self {
            Self::Dense(x) => Ok(x.clone()),
            Self::Sparse(x) => Tensor::from_vec(x.to_dense(), (x.rows(), x.width()), device),
        }
    }
}

/// Batches of at least this many rows use the sparse first layer: a learner's on-policy batch is
/// hundreds of rows, an off-policy one of 16 episodes at least 32, and its backward pass is where
/// the sparse product gains most (the dense one also forms the input's gradient). An actor steps
/// 16 agents, forward only, where the weight's transpose costs about what the zeros do.
const SPARSE_FROM_ROWS: usize = 32;

pub struct ActorCritic {
    pub config: NetConfig,
    fc1: Linear,
    torso2: Torso2,
    policy: Linear,
    q: Linear,
    /// With [`CriticTorso::Separate`]: the Q head's own two layers.
    critic: Option<(Linear, Linear)>,
    /// With [`NetConfig::dueling`]: V(s), one output.
    q_value: Option<Linear>,
}

/// The linear layers of a network without memory, as an actor's inference reads them.
pub(crate) struct DenseLayers<'a> {
    pub fc1: &'a Linear,
    pub fc2: &'a Linear,
    pub policy: &'a Linear,
    pub q: &'a Linear,
    pub critic: Option<(&'a Linear, &'a Linear)>,
    pub q_value: Option<&'a Linear>,
}

impl ActorCritic {
    pub fn new(config: NetConfig, vb: VarBuilder) -> Result<Self> {
        let h = config.hidden;
        let torso2 = match config.memory {
            Memory::None => Torso2::Dense(linear(h, h, vb.pp("torso.fc2"))?),
            Memory::Gru => Torso2::Gru(GruCell { ih: linear(h, 3 * h, vb.pp("torso.gru.ih"))?, hh: linear(h, 3 * h, vb.pp("torso.gru.hh"))? }),
            Memory::Hase => Torso2::Hase(HaseCell::new(h, config.hase, &vb)?),
        };
        let critic = match (config.critic_torso, config.memory) {
            (CriticTorso::Shared, _) => None,
            (CriticTorso::Separate, Memory::None) => Some((linear(config.input_len(), h, vb.pp("critic.fc1"))?, linear(h, h, vb.pp("critic.fc2"))?)),
            (CriticTorso::Separate, _) => candle_core::bail!("a separate critic torso is built for networks without memory only"),
        };
        let q_value = match (config.dueling, config.memory) {
            (false, _) => None,
            (true, Memory::None) => Some(linear(h, 1, vb.pp("q_value"))?),
            (true, _) => candle_core::bail!("a dueling Q head is built for networks without memory only"),
        };
        Ok(Self {
            config,
            fc1: linear(config.input_len(), h, vb.pp("torso.fc1"))?,
            torso2,
            policy: linear(h, config.num_actions, vb.pp("policy"))?,
            q: linear(h, config.num_actions, vb.pp("q"))?,
            critic,
            q_value,
        })
    }

    /// The layers of a network without memory.
    pub(crate) fn dense_layers(&self) -> Option<DenseLayers<'_>> {
        match &self.torso2 {
            Torso2::Dense(fc2) => Some(DenseLayers { fc1: &self.fc1, fc2, policy: &self.policy, q: &self.q, critic: self.critic.as_ref().map(|(a, b)| (a, b)), q_value: self.q_value.as_ref() }),
            _ => None,
        }
    }

    /// The linear layers [`ActorCritic::forward_tapped`] taps, in the order of its taps (their
    /// variables are `<name>.weight` and `<name>.bias`).
    pub fn tapped_layers(&self) -> Vec<&'static str> {
        let mut names = vec!["torso.fc1", "torso.fc2", "policy", "q"];
        if self.critic.is_some() {
            names.extend(["critic.fc1", "critic.fc2"]);
        }
        names
    }

    pub fn is_recurrent(&self) -> bool {
        !matches!(self.torso2, Torso2::Dense(_))
    }

    /// `x`: [B, input_len], built by [`Model::input`]. A recurrent network needs its state: use
    /// [`ActorCritic::step`] or [`ActorCritic::forward_sequences`].
    pub fn forward(&self, x: &Input) -> Result<Heads> {
        if self.is_recurrent() {
            candle_core::bail!("a recurrent network runs with its state (step or forward_sequences), not row by row");
        }
        Ok(self.forward_inner(x, None)?.0)
    }

    /// One step of B agents: `x` [B, input_len], `h` [B, state_len] → the heads and the next
    /// state. Without memory the state is ignored (and returned as it came).
    pub fn step(&self, x: &Input, h: &Tensor) -> Result<(Heads, Tensor)> {
        if !self.is_recurrent() {
            return Ok((self.forward(x)?, h.clone()));
        }
        let gi = self.torso2.input_side(&tanh(&self.first_layer(x)?)?)?;
        let (out, h) = self.torso2.step(&gi, h)?;
        Ok((self.heads(&out)?, h))
    }

    /// The recurrent forward pass over `seqs` (rows of `x` in sequence order), unrolled in time:
    /// all sequences advance together, one recurrent step per time index (a shorter sequence's
    /// last row repeats; its outputs there are not used). The heads come back in the rows' order.
    pub fn forward_sequences(&self, x: &Input, seqs: &Sequences) -> Result<Heads> {
        if !self.is_recurrent() {
            return self.forward(x);
        }
        let (rows, h_n, s_n) = (x.rows()?, self.config.state_len(), seqs.lens.len());
        if seqs.rows() != rows || seqs.resets.len() != rows || !(seqs.h0.is_empty() || seqs.h0.len() == s_n * h_n) || seqs.lens.contains(&0) {
            candle_core::bail!("{rows} rows do not form the sequences given ({} rows in {s_n} sequences, {} resets, {} state values)", seqs.rows(), seqs.resets.len(), seqs.h0.len());
        }
        let dev = self.fc1.weight().device();
        // Everything that does not depend on the state, for all rows at once.
        let gi = self.torso2.input_side(&tanh(&self.first_layer(x)?)?)?;
        let starts: Vec<usize> = seqs.lens.iter().scan(0, |at, &l| Some(std::mem::replace(at, *at + l))).collect();
        let t_max = seqs.lens.iter().copied().max().unwrap_or(0);
        let mut h = if seqs.h0.is_empty() { Tensor::zeros((s_n, h_n), DType::F32, dev)? } else { Tensor::from_slice(&seqs.h0, (s_n, h_n), dev)? };
        let mut outputs = Vec::with_capacity(t_max);
        for t in 0..t_max {
            let at: Vec<u32> = starts.iter().zip(&seqs.lens).map(|(&s, &l)| (s + t.min(l - 1)) as u32).collect();
            if at.iter().any(|&r| seqs.resets[r as usize]) {
                let keep: Vec<f32> = at.iter().map(|&r| if seqs.resets[r as usize] { 0.0 } else { 1.0 }).collect();
                h = h.broadcast_mul(&Tensor::from_vec(keep, (s_n, 1), dev)?)?;
            }
            let (out, next) = self.torso2.step(&gi.index_select(&Tensor::from_vec(at, s_n, dev)?, 0)?, &h)?;
            h = next;
            outputs.push(out);
        }
        // Output (t, s) is row t·S + s of the stacked states; row r of sequence s at time t reads it.
        let back: Vec<u32> = starts.iter().zip(&seqs.lens).enumerate().flat_map(|(s, (_, &l))| (0..l).map(move |t| (t * s_n + s) as u32)).collect();
        let states = Tensor::cat(&outputs, 0)?.index_select(&Tensor::from_vec(back, rows, dev)?, 0)?;
        self.heads(&states)
    }

    /// fc1. Over a camera's pooled cells (mostly zeros) in a learner's batch, by the product that
    /// skips zero inputs ([`crate::sparse`]); other inputs are dense.
    fn first_layer(&self, x: &Input) -> Result<Tensor> {
        Self::input_layer(&self.fc1, x)
    }

    /// A layer over the network's input (fc1, critic.fc1): sparse inputs by the product that skips zeros.
    fn input_layer(layer: &Linear, x: &Input) -> Result<Tensor> {
        let y = match x {
            Input::Dense(x) => return layer.forward(x),
            Input::Sparse(x) => layer.weight().apply_op1(SparseInputMatmul::new(x.clone()))?,
        };
        match layer.bias() {
            Some(b) => add_bias(&y, b),
            None => Ok(y),
        }
    }

    /// The policy and Q heads over the torso's output.
    fn heads(&self, h2: &Tensor) -> Result<Heads> {
        let log_pi = candle_nn::ops::log_softmax(&self.policy.forward(h2)?, D::Minus1)?;
        Ok(Heads { pi: log_pi.exp()?, log_pi, q: self.q.forward(h2)?, torso: h2.clone() })
    }

    /// [`ActorCritic::forward`] with a zero "tap" added to the output of each linear layer of
    /// [`ActorCritic::tapped_layers`] (fc1, fc2, policy, q, then a separate critic's two): a tap's gradient is ∂L/∂s at that layer (K-FAC's G factor), returned with each
    /// layer's input (its A factor), detached.
    pub fn forward_tapped(&self, x: &Input) -> Result<(Heads, Vec<Tensor>, Vec<Var>)> {
        let (rows, h, n) = (x.rows()?, self.config.hidden, self.config.num_actions);
        let widths = [h, h, n, n, h, h];
        let taps: Vec<Var> = widths[..self.tapped_layers().len()].iter().map(|&w| Var::zeros((rows, w), DType::F32, self.fc1.weight().device())).collect::<Result<_>>()?;
        let (heads, inputs) = self.forward_inner(x, Some(&taps))?;
        Ok((heads, inputs, taps))
    }

    /// The forward pass (taps added when given) and the input of each linear layer.
    fn forward_inner(&self, x: &Input, taps: Option<&[Var]>) -> Result<(Heads, Vec<Tensor>)> {
        let tapped = |s: Tensor, i: usize| match taps {
            Some(t) => s + t[i].as_tensor(),
            None => Ok(s),
        };
        let Torso2::Dense(fc2) = &self.torso2 else { candle_core::bail!("a recurrent network runs with its state, not row by row") };
        let h1 = tanh(&tapped(self.first_layer(x)?, 0)?)?;
        let h2 = tanh(&tapped(fc2.forward(&h1)?, 1)?)?;
        let logits = tapped(self.policy.forward(&h2)?, 2)?;
        let log_pi = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let pi = log_pi.exp()?;
        // The Q head's features, and with a separate critic its second layer's input.
        let (critic_features, critic_hidden) = match &self.critic {
            None => (h2.clone(), None),
            Some((c1, c2)) => {
                let g1 = tanh(&tapped(Self::input_layer(c1, x)?, 4)?)?;
                (tanh(&tapped(c2.forward(&g1)?, 5)?)?, Some(g1))
            }
        };
        let mut q = tapped(self.q.forward(&critic_features)?, 3)?;
        if let Some(v) = &self.q_value {
            q = q.broadcast_sub(&q.mean_keepdim(D::Minus1)?)?.broadcast_add(&v.forward(&critic_features)?)?;
        }
        // Each tapped layer's input, in tap order (`tapped_layers`).
        let mut inputs = Vec::new();
        if taps.is_some() {
            let x = x.to_dense(self.fc1.weight().device())?.detach();
            inputs = vec![x.clone(), h1.detach(), h2.detach(), critic_features.detach()];
            if let Some(g1) = critic_hidden {
                inputs.extend([x, g1.detach()]);
            }
        }
        Ok((Heads { log_pi, pi, q, torso: h2 }, inputs))
    }
}

/// A network with its variables, on the CPU.
pub struct Model {
    pub varmap: VarMap,
    pub net: ActorCritic,
    pub device: Device,
}

impl Model {
    /// Fresh weights. `seed` makes the initialisation reproducible.
    pub fn new(config: NetConfig, seed: u64) -> Result<Self> {
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let net = ActorCritic::new(config, vb)?;
        let model = Self { varmap, net, device };
        // candle's CPU initialisers cannot be seeded: draw the weights from our own generator so
        // two processes with one seed agree (uniform ±1/√fan_in, biases 0).
        let n = model.num_params();
        let mut state = seed ^ 0x9e37_79b9_7f4a_7c15;
        let mut flat = model.flat_params()?;
        let names = model.sorted_vars();
        let mut at = 0;
        for (_, var) in names {
            let shape = var.dims().to_vec();
            let count: usize = shape.iter().product();
            let fan_in = if shape.len() == 2 { shape[1] } else { shape[0] };
            let bound = if shape.len() == 2 { (1.0 / fan_in as f64).sqrt() as f32 } else { 0.0 };
            for w in &mut flat[at..at + count] {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let u = ((state >> 40) as f32) / ((1u64 << 24) as f32);
                *w = (2.0 * u - 1.0) * bound;
            }
            at += count;
        }
        debug_assert_eq!(at, n);
        model.load_flat(&flat)?;
        Ok(model)
    }

    /// The variables by name, in name order.
    pub fn sorted_vars(&self) -> Vec<(String, candle_core::Var)> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut vars: Vec<(String, candle_core::Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    pub fn num_params(&self) -> usize {
        self.sorted_vars().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// All weights in name order. O(params).
    pub fn flat_params(&self) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(self.num_params());
        for (_, v) in self.sorted_vars() {
            out.extend(v.as_tensor().flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Loads weights written by [`Model::flat_params`] of the same architecture.
    pub fn load_flat(&self, flat: &[f32]) -> Result<()> {
        let mut at = 0;
        for (name, v) in self.sorted_vars() {
            let n = v.elem_count();
            if at + n > flat.len() {
                candle_core::bail!("flat parameters too short at {name}: {} < {}", flat.len(), at + n);
            }
            v.set(&Tensor::from_slice(&flat[at..at + n], v.dims(), &self.device)?)?;
            at += n;
        }
        if at != flat.len() {
            candle_core::bail!("flat parameters too long: {} > {at}", flat.len());
        }
        Ok(())
    }

    /// Builds the network input [B, input_len] from decoded observations (u8 / 255) and target
    /// ids: for a camera network's batch of [`SPARSE_FROM_ROWS`] rows or more its non-zero values
    /// (no [B, input_len] buffer to fill and scan), else those values written out dense.
    /// O(B·obs_len).
    pub fn input(&self, obs: &[f32], targets: &[u32]) -> Result<Input> {
        let c = self.net.config;
        let x = self.encode(obs, targets)?;
        if c.camera_rays() > 0 && x.rows() >= SPARSE_FROM_ROWS {
            return Ok(Input::Sparse(Arc::new(x)));
        }
        Ok(Input::Dense(Tensor::from_vec(x.to_dense(), (x.rows(), c.input_len()), &self.device)?))
    }

    /// The network input of each observation (row) and its target, as non-zero values.
    pub fn encode(&self, obs: &[f32], targets: &[u32]) -> Result<SparseRows> {
        let c = self.net.config;
        let b = targets.len();
        if obs.len() != b * c.obs_len {
            candle_core::bail!("{} observation values for {b} rows of {}", obs.len(), c.obs_len);
        }
        // A cell has a depth and at most 4 classes; then the plain values, the action and the target.
        let mut x = SparseRows::with_capacity(c.input_len(), b, b * (c.camera_cells() * 5 + c.plain_obs_len() + 2));
        let mut ids = Vec::with_capacity(c.camera_rays());
        for (row, &t) in obs.chunks_exact(c.obs_len).zip(targets) {
            encode_row(&c, row, t, &mut x, &mut ids);
        }
        Ok(x)
    }
}

/// Appends the network input of one observation with target `t` to `x` as its non-zero values:
/// per pooled camera cell (2 × 2 rays; an odd last column or row pools fewer) the nearest depth
/// and the share of its rays that saw each class, then the plain values, the previous action
/// one-hot and the target one-hot. `ids` is scratch space (any length).
fn encode_row(c: &NetConfig, row: &[f32], t: u32, x: &mut SparseRows, ids: &mut Vec<i32>) {
    let (cols, rays, k) = (c.camera_cols, c.camera_rays(), 1 + c.camera_classes);
    let (depths, classes) = (&row[..rays], &row[rays..2 * rays]);
    let top = c.camera_classes.saturating_sub(1) as i32;
    // Every ray's class id first, in one loop that vectorises (u8 / 255 back to the id: + 0.5
    // rounds); converted one by one in the cell loop they were most of its time.
    ids.clear();
    let top_f = top as f32;
    // SAFETY: max/min return the other operand for NaN, so the value is finite, in [0, top].
    ids.extend(classes.iter().map(|&v| unsafe { (v * 255.0 + 0.5).max(0.0).min(top_f).to_int_unchecked::<i32>() }));
    let class = |r: usize| ids[r];
    let mut at = 0;
    for cy in 0..c.camera_rows.div_ceil(2) {
        for cx in 0..cols.div_ceil(2) {
            let r0 = 2 * cy * cols + 2 * cx;
            if 2 * cx + 1 < cols && 2 * cy + 1 < c.camera_rows {
                // A whole 2 × 2 cell: fixed rays, a sorting network, no loops.
                let r = [r0, r0 + 1, r0 + cols, r0 + cols + 1];
                x.put(at, r.iter().fold(1.0f32, |d, &r| d.min(depths[r])));
                let mut ids = [class(r[0]), class(r[1]), class(r[2]), class(r[3])];
                for (i, j) in [(0, 1), (2, 3), (0, 2), (1, 3), (1, 2)] {
                    (ids[i], ids[j]) = (ids[i].min(ids[j]), ids[i].max(ids[j]));
                }
                put_class_counts(x, at + 1, &ids);
            } else {
                // The last column or row of an odd-sized camera: fewer rays.
                let (mut depth, mut cell) = (1.0f32, Vec::with_capacity(4));
                for y in 2 * cy..(2 * cy + 2).min(c.camera_rows) {
                    for r in y * cols + 2 * cx..y * cols + (2 * cx + 2).min(cols) {
                        depth = depth.min(depths[r]);
                        cell.push(class(r));
                    }
                }
                cell.sort_unstable();
                x.put(at, depth);
                put_class_counts(x, at + 1, &cell);
            }
            at += k;
        }
    }
    let plain_end = 2 * rays + c.plain_obs_len();
    for (j, &v) in row[2 * rays..plain_end].iter().enumerate() {
        x.put(at + j, v);
    }
    at += c.plain_obs_len();
    if c.prev_action {
        x.put(at + ((row[plain_end] * 255.0).round() as usize).min(c.num_actions), 1.0);
        at += c.num_actions + 1;
    }
    if c.num_targets > 1 {
        let t = if c.target_in_obs { (row[c.obs_len - 1] * 255.0).round() as usize } else { t as usize };
        x.put(at + t.min(c.num_targets - 1), 1.0);
    }
    x.end_row();
}

/// Each class of the sorted `ids` once, at `first + id`, with a quarter per ray that saw it.
#[inline(always)]
fn put_class_counts(x: &mut SparseRows, first: usize, ids: &[i32]) {
    let mut run = 1;
    for i in 1..ids.len() {
        if ids[i] == ids[i - 1] {
            run += 1;
        } else {
            x.put(first + ids[i - 1] as usize, 0.25 * run as f32);
            run = 1;
        }
    }
    if let Some(&last) = ids.last() {
        x.put(first + last as usize, 0.25 * run as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> NetConfig {
        NetConfig::mlp(4, 2, 1, 8)
    }

    #[test]
    fn camera_input_pools_cells_and_adds_the_previous_action_and_target() {
        // A 4×2 camera (2 cells), 4 classes, previous action byte, 2 targets.
        let c = NetConfig { obs_len: 17, num_actions: 2, num_targets: 2, hidden: 8, camera_cols: 4, camera_rows: 2, camera_classes: 4, prev_action: true, target_in_obs: false, memory: Memory::None, hase: HaseConfig::default(), critic_torso: CriticTorso::Shared, dueling: false };
        let m = Model::new(c, 1).unwrap();
        let depth = [10u8, 20, 30, 40, 50, 60, 70, 80];
        let class = [1u8, 1, 3, 9, 0, 2, 3, 3];
        let bytes: Vec<u8> = depth.iter().chain(&class).copied().chain([1u8]).collect();
        let obs: Vec<f32> = bytes.iter().map(|&b| b as f32 / 255.0).collect();
        let x = m.input(&obs, &[1]).unwrap().to_dense(&m.device).unwrap().to_vec2::<f32>().unwrap().remove(0);
        assert_eq!(x.len(), c.input_len());
        // cell 0: rays (0,0) (0,1) (1,0) (1,1): depths 10 20 50 60 → 10; classes 1 1 0 2
        assert!((x[0] - 10.0 / 255.0).abs() < 1e-6);
        assert_eq!(&x[1..5], &[0.25, 0.5, 0.25, 0.0]);
        // cell 1: classes 3, 9 (clamped to 3), 3, 3
        assert!((x[5] - 30.0 / 255.0).abs() < 1e-6);
        assert_eq!(&x[6..10], &[0.0, 0.0, 0.0, 1.0]);
        // previous action 1 of {0, 1, none}, then target 1 of 2
        assert_eq!(&x[10..], &[0.0, 1.0, 0.0, 0.0, 1.0]);
        let h = m.net.forward(&m.input(&obs, &[1]).unwrap()).unwrap();
        assert_eq!(h.pi.dims(), &[1, 2]);
        // A world that names the target in the observation's last byte: that byte, not the
        // chunk's target, is fed one-hot.
        let c = NetConfig { obs_len: 18, target_in_obs: true, ..c };
        let m = Model::new(c, 1).unwrap();
        let with_target: Vec<f32> = obs.iter().copied().chain([0.0]).collect();
        let x = m.input(&with_target, &[1]).unwrap().to_dense(&m.device).unwrap().to_vec2::<f32>().unwrap().remove(0);
        assert_eq!(x.len(), c.input_len());
        assert_eq!(&x[10..], &[0.0, 1.0, 0.0, 1.0, 0.0], "target 0 from the observation, not 1");
        assert_ne!(c.arch_hash(), NetConfig { target_in_obs: false, ..c }.arch_hash());
    }

    #[test]
    fn a_camera_networks_first_layer_skips_zeros_and_equals_the_dense_layer() {
        // objnav's layout: a 32 × 12 camera, 20 classes, the previous action; and an odd-sized
        // camera (its last cells pool fewer rays) that names its target.
        sparse_batch_equals_dense(32, 12, false);
        sparse_batch_equals_dense(5, 3, true);
    }

    fn sparse_batch_equals_dense(cols: usize, cam_rows: usize, target_in_obs: bool) {
        let rays = cols * cam_rows;
        let c = NetConfig { obs_len: rays * 2 + 1 + target_in_obs as usize, num_actions: 6, num_targets: 10, hidden: 16, camera_cols: cols, camera_rows: cam_rows, camera_classes: 20, prev_action: true, target_in_obs, memory: Memory::Gru, hase: HaseConfig::default(), critic_torso: CriticTorso::Shared, dueling: false };
        let m = Model::new(c, 5).unwrap();
        let rows = SPARSE_FROM_ROWS;
        let obs: Vec<f32> = (0..rows * c.obs_len).map(|k| {
            let (row, at) = (k / c.obs_len, k % c.obs_len);
            let byte = if at < rays { (at * 7 + row * 31) % 256 } else if at < 2 * rays { (at / 5 + row) % 23 } else { row % 7 };
            byte as f32 / 255.0
        }).collect();
        let targets: Vec<u32> = (0..rows as u32).map(|r| r % 10).collect();
        let x = m.input(&obs, &targets).unwrap();
        assert!(matches!(x, Input::Sparse(_)), "a batch of {rows} camera rows is built sparse");
        let dense_x = x.to_dense(&m.device).unwrap();
        let zeros = dense_x.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().filter(|&&v| v == 0.0).count();
        assert!(zeros * 4 > 3 * dense_x.elem_count(), "{zeros} zeros of {}", dense_x.elem_count());
        // The same rows one at a time are built dense, and are the same values.
        let one_by_one: Vec<Tensor> = (0..rows).map(|r| m.input(&obs[r * c.obs_len..][..c.obs_len], &targets[r..r + 1]).unwrap().to_dense(&m.device).unwrap()).collect();
        assert_eq!(Tensor::cat(&one_by_one, 0).unwrap().to_vec2::<f32>().unwrap(), dense_x.to_vec2::<f32>().unwrap());
        let sparse = m.net.first_layer(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let dense = m.net.first_layer(&dense_x.into()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in sparse.iter().zip(&dense) {
            assert!((a - b).abs() < 1e-5, "{a} against {b}");
        }
    }

    #[test]
    fn flat_roundtrip_and_same_seed_same_weights() {
        let a = Model::new(cfg(), 3).unwrap();
        let b = Model::new(cfg(), 3).unwrap();
        let c = Model::new(cfg(), 4).unwrap();
        assert_eq!(a.flat_params().unwrap(), b.flat_params().unwrap());
        assert_ne!(a.flat_params().unwrap(), c.flat_params().unwrap());
        c.load_flat(&a.flat_params().unwrap()).unwrap();
        assert_eq!(a.flat_params().unwrap(), c.flat_params().unwrap());
        assert!(a.load_flat(&[0.0; 3]).is_err());
    }

    /// What an actor runs: one step at a time, the state zeroed where an episode starts.
    fn step_by_step(m: &Model, x: &[Vec<f32>], seqs: &Sequences) -> Vec<Vec<f32>> {
        let h_n = m.net.config.state_len();
        let mut out = Vec::new();
        let mut row = 0;
        for (s, &len) in seqs.lens.iter().enumerate() {
            let mut h = if seqs.h0.is_empty() { vec![0.0; h_n] } else { seqs.h0[s * h_n..(s + 1) * h_n].to_vec() };
            for _ in 0..len {
                if seqs.resets[row] {
                    h.fill(0.0);
                }
                let xt = Tensor::from_slice(&x[row], (1, x[row].len()), &m.device).unwrap();
                let (heads, next) = m.net.step(&xt.into(), &Tensor::from_slice(&h, (1, h_n), &m.device).unwrap()).unwrap();
                h = next.flatten_all().unwrap().to_vec1().unwrap();
                out.push(heads.pi.flatten_all().unwrap().to_vec1::<f32>().unwrap());
                row += 1;
            }
        }
        out
    }

    /// The recurrent torsos under test: the GRU, HaSE, HaSE without its temporal embedding.
    fn recurrent(obs: usize, actions: usize, hidden: usize) -> Vec<NetConfig> {
        let base = NetConfig::mlp(obs, actions, 1, hidden);
        vec![
            NetConfig { memory: Memory::Gru, ..base },
            NetConfig { memory: Memory::Hase, hase: HaseConfig { tau: 3, temporal_embedding: true }, ..base },
            NetConfig { memory: Memory::Hase, hase: HaseConfig { tau: 3, temporal_embedding: false }, ..base },
        ]
    }

    #[test]
    fn the_unrolled_forward_equals_the_step_by_step_forward_the_actor_ran() {
        for cfg in recurrent(3, 4, 6) {
            let m = Model::new(cfg, 5).unwrap();
            let s_len = cfg.state_len();
            // Three sequences of unequal length, one with an episode starting inside it, one from a
            // carried state.
            let lens = vec![4, 7, 2];
            let rows: usize = lens.iter().sum();
            let x: Vec<Vec<f32>> = (0..rows).map(|r| (0..3).map(|i| ((r * 3 + i) as f32 * 0.37).sin()).collect()).collect();
            let mut resets = vec![false; rows];
            resets[4 + 3] = true;
            // A reset on a sequence's first row overrides its carried state.
            resets[4 + 7] = true;
            let mut h0: Vec<f32> = (0..3 * s_len).map(|i| (i as f32 * 0.21).cos() * 0.5).collect();
            if cfg.memory == Memory::Hase {
                // HaSE's step counts: one sequence starts mid-episode with a full history, one
                // with fewer past states than τ, one at an episode's start.
                for (s, t) in [7.0, 1.0, 0.0].into_iter().enumerate() {
                    h0[(s + 1) * s_len - 1] = t;
                }
            }
            let seqs = Sequences { lens, resets, h0 };
            let flat: Vec<f32> = x.concat();
            let heads = m.net.forward_sequences(&Tensor::from_vec(flat, (rows, 3), &m.device).unwrap().into(), &seqs).unwrap();
            let unrolled = heads.pi.to_vec2::<f32>().unwrap();
            let stepped = step_by_step(&m, &x, &seqs);
            for (r, (a, b)) in unrolled.iter().zip(&stepped).enumerate() {
                for (u, v) in a.iter().zip(b) {
                    assert!((u - v).abs() < 1e-5, "{:?} row {r}: {a:?} against {b:?}", cfg.memory);
                }
            }
            // The state matters: the same rows from zero states differ where h0 was not zero (and
            // not in the sequence reset at its first row).
            assert_eq!(heads.pi.narrow(0, 11, 2).unwrap().to_vec2::<f32>().unwrap(), m.net.forward_sequences(&Tensor::from_vec(x[11..].concat(), (2, 3), &m.device).unwrap().into(), &Sequences::episodes(vec![2])).unwrap().pi.to_vec2::<f32>().unwrap());
            let zero = Sequences { h0: Vec::new(), ..seqs.clone() };
            let from_zero = m.net.forward_sequences(&Tensor::from_vec(x.concat(), (rows, 3), &m.device).unwrap().into(), &zero).unwrap().pi.to_vec2::<f32>().unwrap();
            assert!((from_zero[0][0] - unrolled[0][0]).abs() > 1e-4, "{:?}", cfg.memory);
            // A recurrent network refuses to run row by row.
            assert!(m.net.forward(&Tensor::zeros((2, 3), DType::F32, &m.device).unwrap().into()).is_err());
        }
    }

    #[test]
    fn hase_keeps_the_last_tau_states_newest_first_and_counts_the_steps() {
        let cfg = NetConfig { memory: Memory::Hase, hase: HaseConfig { tau: 3, temporal_embedding: true }, ..NetConfig::mlp(2, 2, 1, 4) };
        assert_eq!(cfg.state_len(), 13);
        let m = Model::new(cfg, 9).unwrap();
        let x: Input = Tensor::from_vec(vec![0.5f32, -0.5], (1, 2), &m.device).unwrap().into();
        let mut h = Tensor::zeros((1, 13), DType::F32, &m.device).unwrap();
        let mut outs = Vec::new();
        for _ in 0..4 {
            let (heads, next) = m.net.step(&x, &h).unwrap();
            outs.push(heads.torso.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            h = next;
        }
        let state = h.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(&state[0..4], &outs[3][..], "slot 0 is the newest state");
        assert_eq!(&state[4..8], &outs[2][..]);
        assert_eq!(&state[8..12], &outs[1][..], "τ = 3: the first state has left");
        assert_eq!(state[12], 4.0, "four steps taken");
        // The history and the temporal embedding change what the attention reads: the same
        // states at another step count give another next state.
        let mut later = state.clone();
        later[12] = 40.0;
        let (_, a) = m.net.step(&x, &Tensor::from_vec(state, (1, 13), &m.device).unwrap()).unwrap();
        let (_, b) = m.net.step(&x, &Tensor::from_vec(later, (1, 13), &m.device).unwrap()).unwrap();
        let (a, b) = (a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert!(a[..4].iter().zip(&b[..4]).any(|(u, v)| (u - v).abs() > 1e-6));
        let arch = |tau, te| NetConfig { hase: HaseConfig { tau, temporal_embedding: te }, ..cfg }.arch_hash();
        assert!(arch(3, true) != arch(3, false) && arch(3, true) != arch(5, true));
        assert_ne!(arch(3, true), NetConfig { memory: Memory::Gru, ..cfg }.arch_hash());
    }

    #[test]
    fn gradients_flow_back_through_time_into_the_recurrent_weights() {
      for cfg in recurrent(2, 2, 4) {
        let m = Model::new(cfg, 2).unwrap();
        // The loss reads only the last row: the first row reaches it only through the state.
        let x: Input = Tensor::from_vec(vec![1.0f32, -1.0, 0.0, 0.0, 0.0, 0.0], (3, 2), &m.device).unwrap().into();
        let heads = m.net.forward_sequences(&x, &Sequences::episodes(vec![3])).unwrap();
        let loss = heads.q.narrow(0, 2, 1).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let vars = m.sorted_vars();
        let grad_of = |name: &str| grads.get(vars.iter().find(|(n, _)| n == name).unwrap().1.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient")).abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        let recurrent_weights: &[&str] = if cfg.memory == Memory::Gru { &["torso.gru.hh.weight"] } else { &["torso.hase.hh.weight", "torso.hase.key.weight", "torso.hase.value.weight", "torso.hase.query.weight"] };
        for name in recurrent_weights {
            assert!(grad_of(name) > 0.0, "{name}");
        }
        assert!(grad_of("torso.fc1.weight") > 0.0, "the first row's input reaches the last row's loss");
        assert_ne!(cfg.arch_hash(), NetConfig::mlp(2, 2, 1, 4).arch_hash());
      }
    }

    #[test]
    fn a_separate_critic_torso_keeps_the_value_loss_out_of_the_policys_features_and_back() {
        let shared = Model::new(cfg(), 1).unwrap();
        let m = Model::new(NetConfig { critic_torso: CriticTorso::Separate, ..cfg() }, 1).unwrap();
        assert_eq!(m.num_params(), shared.num_params() + (4 * 8 + 8) + (8 * 8 + 8), "critic.fc1 and critic.fc2, as wide as the torso");
        assert_ne!(m.net.config.arch_hash(), shared.net.config.arch_hash());
        let x = m.input(&[0.1, -0.2, 0.3, 0.0, 1.0, 1.0, 1.0, 1.0], &[0, 0]).unwrap();
        let vars = m.sorted_vars();
        let grad = |loss: Tensor, name: &str| {
            let grads = loss.backward().unwrap();
            grads.get(vars.iter().find(|(n, _)| n == name).unwrap().1.as_tensor()).map_or(0.0, |g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
        };
        let heads = || m.net.forward(&x).unwrap();
        for name in ["critic.fc1.weight", "critic.fc2.weight", "q.weight"] {
            assert!(grad(heads().q.sum_all().unwrap(), name) > 0.0, "the Q loss trains {name}");
            assert_eq!(grad(heads().log_pi.sum_all().unwrap(), name), 0.0, "the policy loss leaves {name}");
        }
        for name in ["torso.fc1.weight", "torso.fc2.weight", "policy.weight"] {
            assert_eq!(grad(heads().q.sum_all().unwrap(), name), 0.0, "the Q loss leaves {name}");
            assert!(grad(heads().log_pi.narrow(1, 0, 1).unwrap().sum_all().unwrap(), name) > 0.0, "the policy loss trains {name}");
        }
        // K-FAC taps the critic's layers too, each with its own input.
        let (_, inputs, taps) = m.net.forward_tapped(&x).unwrap();
        assert_eq!(m.net.tapped_layers(), ["torso.fc1", "torso.fc2", "policy", "q", "critic.fc1", "critic.fc2"]);
        assert_eq!((inputs.len(), taps.len()), (6, 6));
        assert_eq!(inputs[4].dims(), inputs[0].dims());
        let gru = NetConfig { memory: Memory::Gru, critic_torso: CriticTorso::Separate, ..cfg() };
        assert!(Model::new(gru, 1).is_err(), "with memory the critic shares the torso");
    }

    #[test]
    fn a_dueling_q_head_is_its_value_plus_the_advantages_centred() {
        let plain = Model::new(cfg(), 1).unwrap();
        let m = Model::new(NetConfig { dueling: true, ..cfg() }, 1).unwrap();
        assert_eq!(m.num_params(), plain.num_params() + 8 + 1, "q_value: one output over the torso");
        assert_ne!(m.net.config.arch_hash(), plain.net.config.arch_hash());
        let x = m.input(&[0.1, -0.2, 0.3, 0.0, 1.0, 1.0, 1.0, 1.0], &[0, 0]).unwrap();
        let heads = m.net.forward(&x).unwrap();
        let v: Vec<f32> = m.net.q_value.as_ref().unwrap().forward(&heads.torso).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let a: Vec<f32> = m.net.q.forward(&heads.torso).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let q: Vec<f32> = heads.q.flatten_all().unwrap().to_vec1().unwrap();
        for r in 0..2 {
            let mean_a = (a[2 * r] + a[2 * r + 1]) / 2.0;
            for k in 0..2 {
                assert!((q[2 * r + k] - (v[r] + a[2 * r + k] - mean_a)).abs() < 1e-6, "row {r} action {k}");
            }
            assert!(((q[2 * r] + q[2 * r + 1]) / 2.0 - v[r]).abs() < 1e-6, "the mean of Q over actions is V");
        }
        assert!(Model::new(NetConfig { memory: Memory::Gru, dueling: true, ..cfg() }, 1).is_err());
    }

    #[test]
    fn policy_is_a_distribution() {
        let m = Model::new(cfg(), 1).unwrap();
        let x = m.input(&[0.1, -0.2, 0.3, 0.0, 1.0, 1.0, 1.0, 1.0], &[0, 0]).unwrap();
        let h = m.net.forward(&x).unwrap();
        for row in h.pi.to_vec2::<f32>().unwrap() {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
        assert_eq!(h.value().unwrap().dims(), &[2]);
    }
}

/// The index of the largest value (the first of equal ones): the greedy action of π or Q.
pub fn argmax(xs: &[f32]) -> usize {
    xs.iter().enumerate().fold(0, |best, (i, &x)| if x > xs[best] { i } else { best })
}
