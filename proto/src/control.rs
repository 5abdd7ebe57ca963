//! Control (learner → actors): which phase, which target, stop. Typed, fixed size, history 1.

use crate::header::check_magic_version;
use crate::reject::{Reject, RejectReason};
use crate::{LAYOUT_VERSION, MAGIC, MAX_TARGETS};
use iceoryx2::prelude::ZeroCopySend;

#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Sample from π and publish chunks to the learner and episodes to the replay server.
    Train = 0,
    /// Run the trained policy on the target and send its episodes to the replay server only.
    Collect = 1,
    /// Greedy episodes for evaluation (no chunks, no episodes stored).
    Evaluate = 2,
    /// Finish the current rollout and exit.
    Stop = 3,
}

impl Phase {
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            0 => Self::Train,
            1 => Self::Collect,
            2 => Self::Evaluate,
            3 => Self::Stop,
            _ => return None,
        })
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[type_name("opr::Control")]
pub struct Control {
    pub magic: u32,
    pub version: u16,
    /// [`Control::STORE_EPISODES`]: actors send their finished episodes to the replay server.
    pub flags: u16,
    pub phase: u32,
    pub target_id: u32,
    /// Incremented on every change, so a receiver can tell a new command from a repeat.
    pub seq: u64,
}

impl Control {
    pub const STORE_EPISODES: u16 = 1;

    /// A command with episodes stored (the service's default outside a curriculum).
    pub fn new(phase: Phase, target_id: u32, seq: u64) -> Self {
        Self { magic: MAGIC, version: LAYOUT_VERSION, flags: Self::STORE_EPISODES, phase: phase as u32, target_id, seq }
    }

    pub fn with_store(mut self, store: bool) -> Self {
        self.flags = if store { Self::STORE_EPISODES } else { 0 };
        self
    }

    pub fn stores_episodes(&self) -> bool {
        self.flags & Self::STORE_EPISODES != 0
    }

    pub fn validate(&self, num_targets: usize) -> Result<Phase, Reject> {
        check_magic_version(self.magic, self.version)?;
        let phase = Phase::from_u32(self.phase).ok_or_else(|| Reject::new(RejectReason::BadField, format!("phase {}", self.phase)))?;
        if self.target_id as usize >= num_targets.min(MAX_TARGETS) {
            return Err(Reject::new(RejectReason::TargetOutOfRange, format!("target {} of {num_targets}", self.target_id)));
        }
        Ok(phase)
    }
}

/// Most actor processes one run can have (bounds [`Credits`]).
pub const MAX_ACTOR_PROCS: usize = 256;

/// Flow control (learner → actors, history 1): chunks the learner has consumed from each actor
/// process. An actor keeps `sent − consumed` at most its in-flight limit, which bounds the policy lag
/// without a deep queue. `incarnation` changes when the learner restarts (counts start over).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[type_name("opr::Credits")]
pub struct Credits {
    pub magic: u32,
    pub version: u16,
    /// 0 from the learner. An actor host's bridge stamps its route epoch on the credits it relays:
    /// a value of its own, changed each time its chunks find a route to the learner's host again
    /// (after a broken link, or a restart of either bridge). Chunks put while there was no route
    /// were dropped and those in flight went with the old session, so an actor that sees the
    /// epoch change writes off what it counts in flight at once, not after `actor.max_wait_ms`.
    pub link_epoch: u16,
    pub incarnation: u64,
    pub consumed: [u64; MAX_ACTOR_PROCS],
}

impl Credits {
    pub fn new(incarnation: u64) -> Self {
        Self { magic: MAGIC, version: LAYOUT_VERSION, link_epoch: 0, incarnation, consumed: [0; MAX_ACTOR_PROCS] }
    }
    pub fn validate(&self) -> Result<(), Reject> {
        check_magic_version(self.magic, self.version)
    }
}
