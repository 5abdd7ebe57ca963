//! # opr-proto — the one contract between OPR processes
//!
//! Every message that crosses a process boundary is laid out here, as `#[repr(C)]` bytes that start
//! with a [`MsgHeader`] (magic, layout version, kind, total length). Receivers never trust a message:
//! they call the `parse` of its layout, which checks the header, the lengths, the ranges and that every
//! float is finite, and returns a [`Reject`] with its [`RejectReason`] otherwise. Rejections are
//! counted per reason in a [`RejectCounts`].
//!
//! | topic (service)  | payload                       | from → to                  | order / QoS                          |
//! |------------------|-------------------------------|----------------------------|--------------------------------------|
//! | `traj`           | [`traj`] chunk (A agents × T) | actors → learner           | per actor in rollout order, lossless |
//! | `episodes`       | [`traj`] episode (1 × len)    | actors → replay            | per actor in completion order, lossless |
//! | `params`         | [`params`] snapshot           | learner → actors           | history 1: a late actor gets the latest |
//! | `control`        | [`control::Control`]          | learner → actors           | history 1: the latest phase/target    |
//! | `credits`        | [`control::Credits`]          | learner → actors           | history 1: chunks consumed per actor  |
//! | `sample`         | [`sample::SampleRequest`] → sample reply bytes | learner/bench → replay | request-response        |
//! | `stats`          | [`stats::StatsRequest`] → [`stats::StatsReply`] | `opr stats` → replay | request-response        |
//! | `status`         | [`status::ProcessStatus`]     | every process → supervisor | history 1 per process, lossy          |
//! | `opr/gym`        | [`gym`] request → reply bytes | actor ⇄ its gym worker     | request-response, in the actor's own namespace |
//!
//! The byte layouts are native-endian: iceoryx2 never leaves the host, and the zenoh bridge
//! (DESIGN.md §6) carries the same bytes between hosts of one endianness.
//!
//! ```
//! use opr_proto::traj::{TrajShape, TrajKind, TrajWriter, TrajView, Expect, ObsDtype};
//! let shape = TrajShape { agents: 1, steps: 2, obs_len: 4, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
//! let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
//! let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
//! for t in 0..2 { w.set_step(t, 0, 0, &[0.5f32; 4], 1, 1.0, 0, &[0.5, 0.5], &[0.0, 1.0]); }
//! w.set_bootstrap_obs(0, &[0.0f32; 4]);
//! let view = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
//! assert_eq!(view.actions(), &[1, 1]);
//! ```

pub mod bus;
pub mod control;
pub mod gym;
pub mod header;
pub mod params;
pub mod plain;
pub mod reject;
pub mod run_lock;
pub mod sample;
pub mod spec;
pub mod stats;
pub mod status;
pub mod traj;

pub use header::{MsgHeader, MsgKind, LAYOUT_VERSION, MAGIC};
pub use reject::{ConfigError, Reject, RejectCounts, RejectReason};
pub use spec::ObsSpec;

/// The most targets a run can have (the OPR paper uses 10). Bounds fixed-size stats tables.
pub const MAX_TARGETS: usize = 16;
/// The most discrete actions a world can have.
pub const MAX_ACTIONS: usize = 16;
/// The most recurrent-state floats per agent a chunk may carry.
pub const MAX_STATE_LEN: usize = 4096;
/// The largest magnitude a trajectory's rewards, Q estimates, f32 observations and recurrent
/// state may have: finite values far beyond it (1e20) overflow the learner's squared errors to
/// inf, which would stop training for good, so a receiver refuses them as it refuses NaN.
pub const MAX_VALUE_MAGNITUDE: f32 = 1e6;
/// The same for an episode's summed return and path length.
pub const MAX_EPISODE_MAGNITUDE: f32 = 1e12;

/// A byte buffer whose start is 8-byte aligned, so every section of a layout can be read in place.
#[derive(Clone, Debug, Default)]
pub struct AlignedBuf {
    words: Vec<u64>,
    len: usize,
}

impl AlignedBuf {
    pub fn zeroed(len: usize) -> Self {
        Self { words: vec![0; len.div_ceil(8)], len }
    }

    /// Copies `bytes` into a new aligned buffer. O(len).
    pub fn from_bytes(bytes: &[u8]) -> Self {
        let mut b = Self::zeroed(bytes.len());
        b.as_mut_bytes().copy_from_slice(bytes);
        b
    }

    pub fn as_bytes(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }

    pub fn as_mut_bytes(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut(&mut self.words)[..self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Rounds `n` up to a multiple of 8: every section of every layout starts 8-aligned.
pub const fn align8(n: usize) -> usize {
    (n + 7) & !7
}
