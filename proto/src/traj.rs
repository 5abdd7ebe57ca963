//! Trajectories: rollout chunks (actors → learner) and finished episodes (actors → replay) share one
//! layout, A agents × T steps, structure-of-arrays, every section 8-aligned:
//!
//! ```text
//! MsgHeader | TrajHeader | agent_ids u32[A] | episode_ids u32[T·A] | obs dtype[(T+1)·A·obs_len]
//!           | actions u8[T·A] | rewards f32[T·A] | flags u8[T·A] | mu f32[T·A·N] | q f32[T·A·N]
//!           | state f32[A·S]
//! ```
//!
//! Step-major: step t of agent a is index `t·A + a`. `obs` holds T+1 observations per agent: the last
//! is the observation after step T−1 (the bootstrap state of a chunk; the final state of an episode).
//! `mu` is the behaviour policy μ(·|s_t) the actor sampled from, `q` its Q(s_t,·). Target and policy
//! version are per message: actors pick both up only at rollout boundaries, so they are constant
//! within a chunk. An episode carries the version of its last step (μ per step is what off-policy needs).
//!
//! `state` is a recurrent policy's state of each agent before the chunk's first step (S floats
//! per agent, S = 0 without memory: then the section is empty and the layout is the one before
//! memory existed), so the learner unrolls the chunk from where the actor was. An episode has
//! none: it is replayed from its start, from a zero state.

use crate::header::{MsgHeader, MsgKind};
use crate::reject::{Reject, RejectReason};
use crate::{align8, MAX_ACTIONS, MAX_STATE_LEN, MAX_TARGETS};
use bytemuck::{Pod, Zeroable};

/// The id of an agent's first episode in a run's first actor process; each reset numbers the next
/// episode one on.
pub const FIRST_EPISODE_ID: u32 = 1;

/// An actor process's later life (a restart, `opr up --resume`, the actors of a host other than the
/// main one)
/// numbers its agents' episodes from `base + FIRST_EPISODE_ID`, with a base of its own at or above
/// this whose low 16 bits are 0, so no episode of it takes the id of one an earlier life left
/// unfinished.
pub const LATER_LIFE_IDS: u32 = 1 << 31;

/// Whether `episode_id` is the first episode of an actor's life (its first or a later one).
pub fn starts_a_life(episode_id: u32) -> bool {
    episode_id == FIRST_EPISODE_ID || (episode_id >= LATER_LIFE_IDS && episode_id & 0xffff == FIRST_EPISODE_ID)
}

/// Step flag bits.
pub const FLAG_DONE: u8 = 1;
pub const FLAG_TRUNCATED: u8 = 2;
/// Set with DONE or TRUNCATED on the last step of an episode that met the world's success condition.
pub const FLAG_SUCCESS: u8 = 4;
/// Set on a step that brought the agent to a place it had not been in during this episode, in a
/// world that reports places (objnav: its grid cell). A learner may pay a novelty bonus on it.
pub const FLAG_NEW_PLACE: u8 = 8;
/// Every flag bit a valid step may carry.
pub const FLAGS_KNOWN: u8 = FLAG_DONE | FLAG_TRUNCATED | FLAG_SUCCESS | FLAG_NEW_PLACE;

/// How observations are stored on the wire: u8 where the sensor is quantised.
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObsDtype {
    U8 = 1,
    F32 = 4,
}

impl ObsDtype {
    pub fn size(self) -> usize {
        self as usize
    }
    fn from_u8(v: u8) -> Option<Self> {
        match v {
            1 => Some(Self::U8),
            4 => Some(Self::F32),
            _ => None,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrajKind {
    Chunk,
    Episode,
}

impl TrajKind {
    fn msg_kind(self) -> MsgKind {
        match self {
            Self::Chunk => MsgKind::Chunk,
            Self::Episode => MsgKind::Episode,
        }
    }
}

/// The dimensions that fix a trajectory's layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrajShape {
    pub agents: usize,
    pub steps: usize,
    pub obs_len: usize,
    pub obs_dtype: ObsDtype,
    pub num_actions: usize,
    /// Recurrent state floats per agent carried with a chunk (0: none).
    pub state_len: usize,
}

/// Per-message fields after the [`MsgHeader`].
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq)]
pub struct TrajHeader {
    pub agents: u16,
    pub steps: u16,
    pub obs_len: u32,
    pub obs_dtype: u8,
    pub num_actions: u8,
    /// Episode: 1 if it reached the world's success condition.
    pub success: u8,
    pub _pad: u8,
    pub target_id: u32,
    pub actor_id: u32,
    /// [`TrajShape::state_len`].
    pub state_len: u32,
    pub policy_version: u64,
    /// Episode: undiscounted return. Chunk: 0.
    pub episode_return: f32,
    /// Episode: world-specific path length (metres; steps for cartpole). Chunk: 0.
    pub path_length: f32,
}

/// Byte offsets of each section, computed once per shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrajLayout {
    pub agent_ids: usize,
    pub episode_ids: usize,
    pub obs: usize,
    pub actions: usize,
    pub rewards: usize,
    pub flags: usize,
    pub mu: usize,
    pub q: usize,
    pub state: usize,
    pub total: usize,
}

impl TrajShape {
    pub const HEADER_END: usize = MsgHeader::SIZE + core::mem::size_of::<TrajHeader>();

    /// Bytes of each section in layout order: agent_ids, episode_ids, obs, actions, rewards, flags, mu, q, state.
    pub fn section_sizes(&self) -> [usize; 9] {
        let (a, t, n) = (self.agents, self.steps, self.num_actions);
        [4 * a, 4 * t * a, (t + 1) * a * self.obs_len * self.obs_dtype.size(), t * a, 4 * t * a, t * a, 4 * t * a * n, 4 * t * a * n, 4 * a * self.state_len]
    }

    /// O(1).
    pub fn layout(&self) -> TrajLayout {
        let mut at = align8(Self::HEADER_END);
        let mut starts = [0usize; 9];
        for (start, size) in starts.iter_mut().zip(self.section_sizes()) {
            *start = at;
            at = align8(at + size);
        }
        let [agent_ids, episode_ids, obs, actions, rewards, flags, mu, q, state] = starts;
        TrajLayout { agent_ids, episode_ids, obs, actions, rewards, flags, mu, q, state, total: at }
    }

    pub fn total_len(&self) -> usize {
        self.layout().total
    }

    /// The trajectory shape whose total length is closest to (and not above) `bytes`, for benchmarks
    /// that ask for a message size: one agent, 20 steps, 2 actions, u8 observations.
    pub fn for_message_size(bytes: usize) -> Self {
        let base = Self { agents: 1, steps: 20, obs_len: 0, obs_dtype: ObsDtype::U8, num_actions: 2, state_len: 0 };
        let fixed = base.total_len();
        let obs_len = bytes.saturating_sub(fixed + 8) / 21;
        Self { obs_len, ..base }
    }
}

/// What a receiver expects of a trajectory. `None` accepts any value.
#[derive(Clone, Copy, Debug, Default)]
pub struct Expect {
    pub obs_len: Option<usize>,
    pub num_actions: Option<usize>,
    pub num_targets: Option<usize>,
    /// The recurrent state a chunk carries per agent (episodes carry none).
    pub state_len: Option<usize>,
    /// Check observation floats for NaN/inf (always on for f32 observations unless a benchmark opts out).
    pub skip_obs_scan: bool,
}

impl Expect {
    pub fn any() -> Self {
        Self::default()
    }
}

/// Writes a trajectory in place into a caller's buffer (for actors: a loaned shared-memory sample).
/// Every byte of the layout is written: the header and padding by `new`, the sections by the setters.
pub struct TrajWriter<'a> {
    buf: &'a mut [u8],
    shape: TrajShape,
    layout: TrajLayout,
}

/// Buffers up to this size are zeroed whole by [`TrajWriter::new`]. At 64 KiB it is a pass more,
/// likely repaid by taking the lines without fetching what the reader's core held; measured both
/// ways: one machine lost by it (`msgs_per_s_64kib` median 193 k → 127 k), a later one gained
/// (`chunk_vs_raw_64kib` median 0.53 → 0.74 over seven alternating runs). Pointgoal's chunks
/// (51 KB for 16 agents) are under it.
const ZERO_WHOLE_UP_TO: usize = 64 << 10;

fn put<T: Pod>(buf: &mut [u8], offset: usize, values: &[T]) {
    let bytes: &[u8] = bytemuck::cast_slice(values);
    buf[offset..offset + bytes.len()].copy_from_slice(bytes);
}

impl<'a> TrajWriter<'a> {
    /// Fails with `BadLength` if `buf` is not exactly the shape's total length.
    pub fn new(buf: &'a mut [u8], kind: TrajKind, shape: TrajShape) -> Result<Self, Reject> {
        let layout = shape.layout();
        if buf.len() != layout.total {
            return Err(Reject::new(RejectReason::BadLength, format!("buffer {} bytes, layout {}", buf.len(), layout.total)));
        }
        if shape.agents > u16::MAX as usize || shape.steps > u16::MAX as usize || shape.num_actions > MAX_ACTIONS || shape.state_len > MAX_STATE_LEN || (kind == TrajKind::Episode && shape.state_len > 0) {
            return Err(Reject::new(RejectReason::BadShape, format!("{shape:?} exceeds the layout's limits")));
        }
        if layout.total <= ZERO_WHOLE_UP_TO {
            // One bulk write takes every cache line of a small buffer at once (a loaned chunk's
            // lines were last held by the reader's core): the setters' scattered stores would
            // otherwise each wait for their line to change core (`opr bench transport`, 4 KiB
            // chunks against raw iceoryx2: median 0.585 → 0.67 of it).
            buf.fill(0);
        } else {
            // Zero only the header and the alignment gaps; the sections are overwritten by the setters.
            buf[..layout.agent_ids].fill(0);
            let l = layout;
            let starts = [l.agent_ids, l.episode_ids, l.obs, l.actions, l.rewards, l.flags, l.mu, l.q, l.state, l.total];
            for (i, size) in shape.section_sizes().into_iter().enumerate() {
                buf[starts[i] + size..starts[i + 1]].fill(0);
            }
        }
        put(buf, 0, &[MsgHeader::new(kind.msg_kind(), layout.total)]);
        let h = TrajHeader {
            agents: shape.agents as u16,
            steps: shape.steps as u16,
            obs_len: shape.obs_len as u32,
            obs_dtype: shape.obs_dtype as u8,
            num_actions: shape.num_actions as u8,
            success: 0,
            _pad: 0,
            target_id: 0,
            actor_id: 0,
            state_len: shape.state_len as u32,
            policy_version: 0,
            episode_return: 0.0,
            path_length: 0.0,
        };
        put(buf, MsgHeader::SIZE, &[h]);
        Ok(Self { buf, shape, layout })
    }

    pub fn shape(&self) -> TrajShape {
        self.shape
    }

    fn header_mut(&mut self) -> &mut TrajHeader {
        bytemuck::from_bytes_mut(&mut self.buf[MsgHeader::SIZE..TrajShape::HEADER_END])
    }

    pub fn set_meta(&mut self, target_id: u32, actor_id: u32, policy_version: u64) {
        let h = self.header_mut();
        h.target_id = target_id;
        h.actor_id = actor_id;
        h.policy_version = policy_version;
    }

    pub fn set_episode_summary(&mut self, episode_return: f32, path_length: f32, success: bool) {
        let h = self.header_mut();
        h.episode_return = episode_return;
        h.path_length = path_length;
        h.success = success as u8;
    }

    pub fn set_agent_ids(&mut self, ids: &[u32]) {
        put(self.buf, self.layout.agent_ids, &ids[..self.shape.agents]);
    }

    /// Observation bytes of one agent at step t (t = steps is the bootstrap observation).
    pub fn obs_bytes_mut(&mut self, t: usize, agent: usize) -> &mut [u8] {
        let row = self.shape.obs_len * self.shape.obs_dtype.size();
        let at = self.layout.obs + (t * self.shape.agents + agent) * row;
        &mut self.buf[at..at + row]
    }

    /// Writes step `t` of `agent`. `obs` is in the wire dtype's element type (f32 or u8) as bytes-castable.
    #[allow(clippy::too_many_arguments)]
    pub fn set_step<O: Pod>(&mut self, t: usize, agent: usize, episode_id: u32, obs: &[O], action: u8, reward: f32, flags: u8, mu: &[f32], q: &[f32]) {
        let (a, n) = (self.shape.agents, self.shape.num_actions);
        let i = t * a + agent;
        self.obs_bytes_mut(t, agent).copy_from_slice(bytemuck::cast_slice(obs));
        put(self.buf, self.layout.episode_ids + 4 * i, &[episode_id]);
        self.buf[self.layout.actions + i] = action;
        put(self.buf, self.layout.rewards + 4 * i, &[reward]);
        self.buf[self.layout.flags + i] = flags;
        put(self.buf, self.layout.mu + 4 * i * n, &mu[..n]);
        put(self.buf, self.layout.q + 4 * i * n, &q[..n]);
    }

    /// Agent `agent`'s recurrent state before the chunk's first step (`state_len` floats).
    pub fn set_initial_state(&mut self, agent: usize, state: &[f32]) {
        let s = self.shape.state_len;
        put(self.buf, self.layout.state + 4 * agent * s, &state[..s]);
    }

    pub fn set_bootstrap_obs<O: Pod>(&mut self, agent: usize, obs: &[O]) {
        let t = self.shape.steps;
        self.obs_bytes_mut(t, agent).copy_from_slice(bytemuck::cast_slice(obs));
    }

    /// Copies whole sections at once (the fast path for episodes assembled from an actor's buffers).
    pub fn set_sections(&mut self, episode_ids: &[u32], obs: &[u8], actions: &[u8], rewards: &[f32], flags: &[u8], mu: &[f32], q: &[f32]) {
        let l = self.layout;
        put(self.buf, l.episode_ids, episode_ids);
        put(self.buf, l.obs, obs);
        put(self.buf, l.actions, actions);
        put(self.buf, l.rewards, rewards);
        put(self.buf, l.flags, flags);
        put(self.buf, l.mu, mu);
        put(self.buf, l.q, q);
    }
}

/// A validated, borrowed trajectory. Sections are read in place (no copy).
#[derive(Clone, Copy, Debug)]
pub struct TrajView<'a> {
    bytes: &'a [u8],
    pub kind: TrajKind,
    pub header: TrajHeader,
    pub shape: TrajShape,
    layout: TrajLayout,
}

fn section<T: Pod>(bytes: &[u8], offset: usize, count: usize) -> &[T] {
    bytemuck::cast_slice(&bytes[offset..offset + count * core::mem::size_of::<T>()])
}

const F32_SIGN: u32 = 0x8000_0000;

/// Whether every value is within ±`bound` (NaN and ±inf are not). Without the sign bit a float's
/// bits order as its magnitude, NaN above inf above every finite value, and fit an i32: an OR of
/// lane-wise signed compares vectorises even on baseline x86-64 (SSE2 has no unsigned compare);
/// a float fold would not, nor an early-exit loop.
fn all_within(xs: &[f32], bound: f32) -> bool {
    let limit = bound.to_bits() as i32;
    xs.chunks(1024).all(|c| c.iter().fold(0u32, |n, x| n | (((x.to_bits() & !F32_SIGN) as i32) > limit) as u32) == 0)
}

/// Whether every row of `n` sums to 1 within 1e-3. The usual action counts get a row length the
/// compiler knows (unrolled, branch-free); others the plain loop.
fn rows_sum_to_one(xs: &[f32], n: usize) -> bool {
    fn fixed<const N: usize>(xs: &[f32]) -> bool {
        let (rows, rest) = xs.as_chunks::<N>();
        rest.is_empty() && rows.chunks(256).all(|c| c.iter().fold(true, |ok, r| ok & ((r.iter().sum::<f32>() - 1.0).abs() <= 1e-3)))
    }
    match n {
        2 => fixed::<2>(xs),
        3 => fixed::<3>(xs),
        4 => fixed::<4>(xs),
        6 => fixed::<6>(xs),
        _ => xs.chunks_exact(n).all(|r| (r.iter().sum::<f32>() - 1.0).abs() <= 1e-3),
    }
}

/// Whether every value is in [0, 1] (so finite): as bits, a non-negative float at most 1.0 is at
/// most 1.0's bits, and a negative one, NaN or ±inf is above them; −0.0 counts as 0.
fn all_unit_interval(xs: &[f32]) -> bool {
    let one = 1.0f32.to_bits();
    xs.chunks(1024).all(|c| c.iter().fold(0u32, |bad, x| bad | ((x.to_bits() > one) & (x.to_bits() != 0x8000_0000)) as u32) == 0)
}

impl<'a> TrajView<'a> {
    /// Validates everything a learner or the replay store relies on. O(message length).
    pub fn parse(bytes: &'a [u8], expect: &Expect) -> Result<Self, Reject> {
        let view = Self::parse_layout(bytes, expect)?;
        view.check_values(expect)?;
        if view.kind == TrajKind::Episode {
            view.check_episode_summary()?;
        }
        Ok(view)
    }

    /// Header, shape and length only, not the values: for bytes this process validated with
    /// [`TrajView::parse`] once already and kept (a store's own copies). O(1).
    #[inline]
    pub fn parse_layout(bytes: &'a [u8], expect: &Expect) -> Result<Self, Reject> {
        if bytes.len() >= MsgHeader::SIZE && bytes.as_ptr() as usize % 8 != 0 {
            MsgHeader::check(bytes, Self::kind_of(bytes).msg_kind())?;
            return Err(Reject::new(RejectReason::BadLength, "message start is not 8-byte aligned"));
        }
        let (kind, header, shape, layout) = Self::parse_header(bytes, bytes.len(), expect)?;
        Ok(Self { bytes, kind, header, shape, layout })
    }

    /// Every check of [`TrajView::parse_layout`] on a message of `len` bytes from its first
    /// [`TrajShape::HEADER_END`] bytes alone (`prefix`): a receiver copying a message out of a
    /// stream (the bridge) refuses one of another shape or a length its header does not give
    /// before it sets aside `len` bytes for it. O(1).
    pub fn check_prefix(prefix: &[u8], len: usize, expect: &Expect) -> Result<TrajKind, Reject> {
        Self::parse_header(prefix, len, expect).map(|(kind, ..)| kind)
    }

    fn kind_of(prefix: &[u8]) -> TrajKind {
        if prefix.len() >= MsgHeader::SIZE && bytemuck::pod_read_unaligned::<MsgHeader>(&prefix[..MsgHeader::SIZE]).kind == MsgKind::Episode as u16 {
            TrajKind::Episode
        } else {
            TrajKind::Chunk
        }
    }

    fn parse_header(prefix: &[u8], len: usize, expect: &Expect) -> Result<(TrajKind, TrajHeader, TrajShape, TrajLayout), Reject> {
        let kind = Self::kind_of(prefix);
        MsgHeader::check_prefix(prefix, len, kind.msg_kind())?;
        if prefix.len() < TrajShape::HEADER_END || len < TrajShape::HEADER_END {
            return Err(Reject::new(RejectReason::Truncated, "shorter than the trajectory header"));
        }
        let header: TrajHeader = bytemuck::pod_read_unaligned(&prefix[MsgHeader::SIZE..TrajShape::HEADER_END]);
        let obs_dtype = ObsDtype::from_u8(header.obs_dtype)
            .ok_or_else(|| Reject::new(RejectReason::BadShape, format!("observation dtype {}", header.obs_dtype)))?;
        let shape = TrajShape {
            agents: header.agents as usize,
            steps: header.steps as usize,
            obs_len: header.obs_len as usize,
            obs_dtype,
            num_actions: header.num_actions as usize,
            state_len: header.state_len as usize,
        };
        if shape.agents == 0 || shape.steps == 0 || shape.num_actions == 0 || shape.num_actions > MAX_ACTIONS {
            return Err(Reject::new(RejectReason::BadShape, format!("{} agents, {} steps, {} actions", shape.agents, shape.steps, shape.num_actions)));
        }
        if kind == TrajKind::Episode && shape.agents != 1 {
            return Err(Reject::new(RejectReason::BadShape, format!("an episode has 1 agent, not {}", shape.agents)));
        }
        // A message is at most u32::MAX bytes (its header's length): a forged observation section
        // beyond that could overflow the layout's arithmetic.
        let obs_bytes = (shape.steps as u128 + 1) * shape.agents as u128 * shape.obs_len as u128 * obs_dtype.size() as u128;
        if obs_bytes > u32::MAX as u128 {
            return Err(Reject::new(RejectReason::BadShape, format!("observations of {obs_bytes} bytes, more than a message holds")));
        }
        if shape.state_len > MAX_STATE_LEN || (kind == TrajKind::Episode && shape.state_len > 0) {
            return Err(Reject::new(RejectReason::BadShape, format!("recurrent state of {} floats in {kind:?} (episodes carry none; at most {MAX_STATE_LEN})", shape.state_len)));
        }
        if expect.state_len.is_some_and(|n| n != shape.state_len && kind == TrajKind::Chunk) {
            return Err(Reject::new(RejectReason::BadShape, format!("recurrent state of {} floats, the network's is {:?}", shape.state_len, expect.state_len)));
        }
        if expect.obs_len.is_some_and(|n| n != shape.obs_len) || expect.num_actions.is_some_and(|n| n != shape.num_actions) {
            return Err(Reject::new(
                RejectReason::BadShape,
                format!("obs_len {} / {} actions, expected {:?} / {:?}", shape.obs_len, shape.num_actions, expect.obs_len, expect.num_actions),
            ));
        }
        let layout = shape.layout();
        if layout.total != len {
            return Err(Reject::new(RejectReason::BadLength, format!("layout needs {} bytes, message has {len}", layout.total)));
        }
        let num_targets = expect.num_targets.unwrap_or(MAX_TARGETS);
        if header.target_id as usize >= num_targets {
            return Err(Reject::new(RejectReason::TargetOutOfRange, format!("target {} of {}", header.target_id, num_targets)));
        }
        Ok((kind, header, shape, layout))
    }

    #[inline]
    fn check_values(&self, expect: &Expect) -> Result<(), Reject> {
        let n = self.shape.num_actions as u8;
        // Folds first (they vectorise); the position of a bad value is looked for only when there is one.
        if self.actions().iter().fold(0u8, |m, &a| m.max(a)) >= n {
            let i = self.actions().iter().position(|&a| a >= n).unwrap_or(0);
            return Err(Reject::new(RejectReason::ActionOutOfRange, format!("action {} at step {} of {} actions", self.actions()[i], i, n)));
        }
        if self.flags().iter().fold(0u8, |m, &f| m | f) & !FLAGS_KNOWN != 0 {
            return Err(Reject::new(RejectReason::BadField, "unknown step flag bits"));
        }
        let scan_obs = self.shape.obs_dtype == ObsDtype::F32 && !expect.skip_obs_scan;
        // μ in [0, 1] implies μ finite: its scan is the distribution check below.
        let mu_ok = all_unit_interval(self.mu()) && rows_sum_to_one(self.mu(), self.shape.num_actions);
        let (v, e) = (crate::MAX_VALUE_MAGNITUDE, crate::MAX_EPISODE_MAGNITUDE);
        let finite = all_within(self.rewards(), v)
            && (mu_ok || all_within(self.mu(), f32::MAX))
            && all_within(self.q(), v)
            && self.header.episode_return.abs() <= e
            && self.header.path_length.abs() <= e
            && all_within(self.initial_state(), v)
            && (!scan_obs || all_within(self.obs_f32(), v));
        if !finite {
            return Err(Reject::new(RejectReason::NonFinite, format!("NaN, inf or a magnitude above {v:e} in rewards, mu, q, observations or the recurrent state (above {e:e} in the episode's return or length)")));
        }
        let n = self.shape.num_actions;
        let sum_is_one = |row: &[f32]| (row.iter().sum::<f32>() - 1.0).abs() <= 1e-3;
        if !mu_ok {
            let i = self.mu().chunks_exact(n).position(|row| row.iter().any(|&p| !(0.0..=1.0).contains(&p)) || !sum_is_one(row)).unwrap_or(0);
            let sum: f32 = self.mu().chunks_exact(n).nth(i).map_or(f32::NAN, |row| row.iter().sum());
            return Err(Reject::new(RejectReason::BadPolicy, format!("mu at row {i} is not a distribution (sum {sum})")));
        }
        Ok(())
    }

    /// Optimal retention ranks an episode by its header's return and admits it only on its header's
    /// success: the return must be its rewards added in step order in f32 from zero (as an actor
    /// adds them, so exactly) and the success its last step's flag, or a forged header would keep a
    /// poor episode above the best ones. O(steps).
    fn check_episode_summary(&self) -> Result<(), Reject> {
        let rewards = self.rewards();
        let sum = rewards.iter().fold(0f32, |s, &r| s + r);
        let claimed = self.header.episode_return;
        if claimed != sum {
            return Err(Reject::new(RejectReason::BadField, format!("episode return {claimed} is not its {} rewards added in order ({sum})", rewards.len())));
        }
        let ended_in_success = self.flags().last().is_some_and(|f| f & FLAG_SUCCESS != 0);
        if self.header.success > 1 || self.success() != ended_in_success {
            return Err(Reject::new(RejectReason::BadField, format!("episode success {} but its last step's success flag is {}", self.header.success, ended_in_success)));
        }
        Ok(())
    }

    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
    pub fn agent_ids(&self) -> &'a [u32] {
        section(self.bytes, self.layout.agent_ids, self.shape.agents)
    }
    pub fn episode_ids(&self) -> &'a [u32] {
        section(self.bytes, self.layout.episode_ids, self.shape.steps * self.shape.agents)
    }
    /// All T+1 observation rows as raw bytes.
    pub fn obs_bytes(&self) -> &'a [u8] {
        let n = (self.shape.steps + 1) * self.shape.agents * self.shape.obs_len * self.shape.obs_dtype.size();
        &self.bytes[self.layout.obs..self.layout.obs + n]
    }
    /// Observations as f32 (empty for u8 observations).
    pub fn obs_f32(&self) -> &'a [f32] {
        match self.shape.obs_dtype {
            ObsDtype::F32 => bytemuck::cast_slice(self.obs_bytes()),
            ObsDtype::U8 => &[],
        }
    }
    pub fn actions(&self) -> &'a [u8] {
        section(self.bytes, self.layout.actions, self.shape.steps * self.shape.agents)
    }
    pub fn rewards(&self) -> &'a [f32] {
        section(self.bytes, self.layout.rewards, self.shape.steps * self.shape.agents)
    }
    pub fn flags(&self) -> &'a [u8] {
        section(self.bytes, self.layout.flags, self.shape.steps * self.shape.agents)
    }
    pub fn mu(&self) -> &'a [f32] {
        section(self.bytes, self.layout.mu, self.shape.steps * self.shape.agents * self.shape.num_actions)
    }
    pub fn q(&self) -> &'a [f32] {
        section(self.bytes, self.layout.q, self.shape.steps * self.shape.agents * self.shape.num_actions)
    }
    /// Each agent's recurrent state before the first step, agent-major (`state_len` floats each).
    pub fn initial_state(&self) -> &'a [f32] {
        section(self.bytes, self.layout.state, self.shape.agents * self.shape.state_len)
    }
    pub fn success(&self) -> bool {
        self.header.success != 0
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn the_first_episode_of_a_first_or_later_life_is_told_apart() {
        let base = LATER_LIFE_IDS | 0x1234_0000;
        for (id, first) in [(FIRST_EPISODE_ID, true), (2, false), (0x0001_0001, false), (base + FIRST_EPISODE_ID, true), (base + 2, false), (u32::MAX, false)] {
            assert_eq!(starts_a_life(id), first, "{id:#x}");
        }
    }

    use super::*;
    use crate::AlignedBuf;

    #[test]
    fn the_bitwise_checks_agree_with_the_float_ones_on_every_edge_case() {
        let bound = crate::MAX_VALUE_MAGNITUDE;
        let (above, below) = (f32::from_bits(bound.to_bits() + 1), f32::from_bits(bound.to_bits() - 1));
        let edges = [0.0f32, -0.0, 1.0, 0.5, f32::MIN_POSITIVE, 1e-45, -1e-45, -1e-30, 1.000_000_1, 0.999_999_9, f32::MAX, f32::MIN, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, -f32::NAN, 2.0, -1.0, bound, -bound, above, -above, below, -below, 1e20, -1e20];
        for &x in &edges {
            // Alone, and in a long run of good values (the chunked folds' every position).
            for at in [0usize, 1, 1023, 1024, 2500] {
                let mut xs = vec![0.25f32; 3000];
                xs[at] = x;
                assert_eq!(all_within(&xs, f32::MAX), x.is_finite(), "{x} at {at}");
                assert_eq!(all_within(&xs, bound), x.abs() <= bound, "{x} at {at}");
                // NaN and ±inf are outside [0, 1] too: μ's interval check stands for its finiteness.
                assert_eq!(all_unit_interval(&xs), (0.0..=1.0).contains(&x), "{x} at {at}");
            }
            assert_eq!(all_within(&[x], f32::MAX), x.is_finite(), "{x}");
            assert_eq!(all_within(&[x], bound), x.abs() <= bound, "{x}");
        }
        assert!(all_within(&[], bound) && all_unit_interval(&[]));
        for n in 1..=8 {
            let mut xs = vec![1.0 / n as f32; n * 700];
            assert!(rows_sum_to_one(&xs, n), "{n}");
            for at in [0, n * 300 + n / 2, n * 700 - 1] {
                xs[at] += 0.01;
                assert!(!rows_sum_to_one(&xs, n), "{n} {at}");
                xs[at] -= 0.01;
            }
        }
    }

    fn shape() -> TrajShape {
        TrajShape { agents: 3, steps: 5, obs_len: 4, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 }
    }

    fn filled() -> AlignedBuf {
        let s = shape();
        let mut buf = AlignedBuf::zeroed(s.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, s).unwrap();
        w.set_meta(1, 7, 42);
        w.set_agent_ids(&[10, 11, 12]);
        for t in 0..5 {
            for a in 0..3 {
                let o = [t as f32, a as f32, 0.0, 1.0];
                w.set_step(t, a, 100 + a as u32, &o, (t % 2) as u8, 1.0, if t == 4 { FLAG_DONE } else { 0 }, &[0.25, 0.75], &[1.0, 2.0]);
            }
        }
        for a in 0..3 {
            w.set_bootstrap_obs(a, &[9.0f32; 4]);
        }
        buf
    }

    #[test]
    fn roundtrip_reads_what_was_written() {
        let buf = filled();
        let v = TrajView::parse(buf.as_bytes(), &Expect { num_targets: Some(2), ..Expect::any() }).unwrap();
        assert_eq!(v.header.policy_version, 42);
        assert_eq!(v.agent_ids(), &[10, 11, 12]);
        assert_eq!(v.actions()[3..6], [1, 1, 1]);
        assert_eq!(v.obs_f32()[(2 * 3 + 1) * 4], 2.0);
        assert_eq!(v.obs_f32()[(5 * 3) * 4], 9.0);
        assert_eq!(v.flags()[4 * 3], FLAG_DONE);
        assert_eq!(v.mu().len(), 30);
    }

    #[test]
    fn a_chunk_carries_each_agents_recurrent_state_and_is_checked_for_it() {
        let s = TrajShape { state_len: 3, ..shape() };
        let mut buf = AlignedBuf::zeroed(s.total_len());
        assert!(s.total_len() >= shape().total_len() + 3 * 3 * 4, "the state section adds A·S floats");
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, s).unwrap();
        w.set_agent_ids(&[0, 1, 2]);
        for t in 0..5 {
            for a in 0..3 {
                w.set_step(t, a, 1, &[0.0f32; 4], 0, 0.0, 0, &[0.5, 0.5], &[0.0, 0.0]);
            }
        }
        for a in 0..3 {
            w.set_initial_state(a, &[a as f32, -0.5, 0.25]);
        }
        let v = TrajView::parse(buf.as_bytes(), &Expect { state_len: Some(3), ..Expect::any() }).unwrap();
        assert_eq!(v.shape.state_len, 3);
        assert_eq!(v.initial_state(), &[0.0, -0.5, 0.25, 1.0, -0.5, 0.25, 2.0, -0.5, 0.25]);
        // A learner whose network has another state size (or none) refuses it by name.
        let err = TrajView::parse(buf.as_bytes(), &Expect { state_len: Some(0), ..Expect::any() }).unwrap_err();
        assert_eq!(err.reason, RejectReason::BadShape);
        assert!(err.to_string().contains("recurrent state"), "{err}");
        // A NaN in the state is caught like one in the rewards.
        let at = s.layout().state + 4;
        buf.as_mut_bytes()[at..at + 4].copy_from_slice(&f32::NAN.to_ne_bytes());
        assert_eq!(TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap_err().reason, RejectReason::NonFinite);
        // Without a state the layout is the one before memory existed.
        assert_eq!(shape().layout().state, shape().layout().total);
        // Episodes are replayed from their start: they carry none.
        let ep = TrajShape { agents: 1, ..s };
        assert!(TrajWriter::new(&mut vec![0u8; ep.total_len()], TrajKind::Episode, ep).is_err());
    }

    fn reason_after(edit: impl FnOnce(&mut [u8])) -> RejectReason {
        let mut buf = filled();
        edit(buf.as_mut_bytes());
        TrajView::parse(buf.as_bytes(), &Expect { num_targets: Some(2), ..Expect::any() }).unwrap_err().reason
    }

    #[test]
    fn every_corruption_is_rejected_with_its_reason() {
        let l = shape().layout();
        assert_eq!(reason_after(|b| b[0] ^= 1), RejectReason::BadMagic);
        assert_eq!(reason_after(|b| b[4] = 9), RejectReason::BadVersion);
        assert_eq!(reason_after(|b| b[6] = 99), RejectReason::BadKind);
        assert_eq!(reason_after(|b| b[8] = 3), RejectReason::BadLength);
        assert_eq!(reason_after(|b| b[l.actions] = 2), RejectReason::ActionOutOfRange);
        assert_eq!(reason_after(|b| b[l.rewards..l.rewards + 4].copy_from_slice(&f32::NAN.to_ne_bytes())), RejectReason::NonFinite);
        assert_eq!(reason_after(|b| b[l.obs..l.obs + 4].copy_from_slice(&f32::INFINITY.to_ne_bytes())), RejectReason::NonFinite);
        assert_eq!(reason_after(|b| b[l.mu..l.mu + 4].copy_from_slice(&0.9f32.to_ne_bytes())), RejectReason::BadPolicy);
        assert_eq!(reason_after(|b| b[l.mu + 4..l.mu + 8].copy_from_slice(&(-0.25f32).to_ne_bytes())), RejectReason::BadPolicy);
        // A NaN in μ fails its interval check and is named for what it is.
        assert_eq!(reason_after(|b| b[l.mu + 4..l.mu + 8].copy_from_slice(&f32::NAN.to_ne_bytes())), RejectReason::NonFinite);
        assert_eq!(reason_after(|b| b[l.q..l.q + 4].copy_from_slice(&f32::NEG_INFINITY.to_ne_bytes())), RejectReason::NonFinite);
        // Finite but huge: a reward of 1e20 would overflow the learner's squared errors.
        assert_eq!(reason_after(|b| b[l.rewards..l.rewards + 4].copy_from_slice(&1e20f32.to_ne_bytes())), RejectReason::NonFinite);
        assert_eq!(reason_after(|b| b[l.obs..l.obs + 4].copy_from_slice(&(-2e6f32).to_ne_bytes())), RejectReason::NonFinite);
        assert_eq!(reason_after(|b| b[l.q..l.q + 4].copy_from_slice(&3e7f32.to_ne_bytes())), RejectReason::NonFinite);
        // ±1e6 itself is accepted.
        assert!(TrajView::parse({ let mut buf = filled(); buf.as_mut_bytes()[l.rewards..l.rewards + 4].copy_from_slice(&(-1e6f32).to_ne_bytes()); buf }.as_bytes(), &Expect::any()).is_ok());
        // target_id lives at MsgHeader::SIZE + 12
        assert_eq!(reason_after(|b| b[MsgHeader::SIZE + 12] = 5), RejectReason::TargetOutOfRange);
        assert_eq!(reason_after(|b| b[MsgHeader::SIZE] = 0), RejectReason::BadShape);
    }

    /// An episode of `rewards` whose header claims `claimed` and `success`; the last step ends it,
    /// with the success flag where `flagged`.
    fn episode(rewards: &[f32], claimed: f32, success: bool, flagged: bool) -> AlignedBuf {
        let s = TrajShape { agents: 1, steps: rewards.len(), obs_len: 2, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
        let mut buf = AlignedBuf::zeroed(s.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, s).unwrap();
        w.set_episode_summary(claimed, 1.0, success);
        for (t, &r) in rewards.iter().enumerate() {
            let end = t + 1 == rewards.len();
            let flags = if end { FLAG_DONE | if flagged { FLAG_SUCCESS } else { 0 } } else { 0 };
            w.set_step(t, 0, 1, &[0.0f32; 2], 0, r, flags, &[0.5, 0.5], &[0.0, 0.0]);
        }
        buf
    }

    #[test]
    fn an_episode_whose_header_claims_another_return_or_success_than_its_steps_is_refused() {
        let refused = |b: AlignedBuf| TrajView::parse(b.as_bytes(), &Expect::any()).map(|_| ()).unwrap_err();
        // Rewards added in f32 one step at a time, as the actor adds them, are accepted whatever their magnitudes.
        let rewards: Vec<f32> = (0..4000).map(|i| ((i * 7919 % 1000) as f32 - 480.0) * 1e-3 + if i % 97 == 0 { 900.0 } else { 0.0 }).collect();
        let f32_sum = rewards.iter().fold(0f32, |s, &r| s + r);
        assert!(TrajView::parse(episode(&rewards, f32_sum, true, true).as_bytes(), &Expect::any()).is_ok());
        assert!(TrajView::parse(episode(&[-0.01; 3], -0.03, false, false).as_bytes(), &Expect::any()).is_ok());
        assert!(TrajView::parse(episode(&[0.0; 7], 0.0, false, false).as_bytes(), &Expect::any()).is_ok());
        // A return inflated by a hundredth of the true one, or by 1 on all-zero rewards, is not.
        let err = refused(episode(&rewards, f32_sum * 1.01, true, true));
        assert_eq!(err.reason, RejectReason::BadField);
        assert!(err.detail.contains("not its 4000 rewards added in order"), "{err}");
        assert_eq!(refused(episode(&[0.0; 7], 1.0, false, false)).reason, RejectReason::BadField);
        // Rewards of ±1e6 that cancel leave no room for a larger claim.
        let alternating: Vec<f32> = (0..1000).map(|i| if i % 2 == 0 { 1e6 } else { -1e6 }).collect();
        assert!(TrajView::parse(episode(&alternating, 0.0, false, false).as_bytes(), &Expect::any()).is_ok());
        assert_eq!(refused(episode(&alternating, 1.0, false, false)).reason, RejectReason::BadField);
        // A success the last step does not carry (optimal retention admits only successes), and the other way round.
        let err = refused(episode(&[1.0, 2.0], 3.0, true, false));
        assert_eq!(err.reason, RejectReason::BadField);
        assert!(err.detail.contains("success"), "{err}");
        assert_eq!(refused(episode(&[1.0, 2.0], 3.0, false, true)).reason, RejectReason::BadField);
        let mut two = episode(&[1.0, 2.0], 3.0, true, true);
        two.as_mut_bytes()[MsgHeader::SIZE + 10] = 2; // TrajHeader::success
        assert_eq!(refused(two).reason, RejectReason::BadField);
        // A chunk carries no summary: its header's zero return is not checked.
        assert!(TrajView::parse(filled().as_bytes(), &Expect::any()).is_ok());
    }

    #[test]
    fn truncated_and_extended_buffers_are_rejected() {
        let buf = filled();
        let short = AlignedBuf::from_bytes(&buf.as_bytes()[..buf.len() - 8]);
        assert_eq!(TrajView::parse(short.as_bytes(), &Expect::any()).unwrap_err().reason, RejectReason::BadLength);
        assert_eq!(TrajView::parse(&buf.as_bytes()[..10], &Expect::any()).unwrap_err().reason, RejectReason::Truncated);
    }

    #[test]
    fn shape_for_message_size_fits() {
        for size in [4096usize, 65536, 1 << 20] {
            let s = TrajShape::for_message_size(size);
            assert!(s.total_len() <= size && s.total_len() + 64 > size, "{size}: {}", s.total_len());
        }
    }
}
