//! Process status (every process → supervisor and `opr stats`), once a second, history 1 per process.

use crate::header::check_magic_version;
use crate::reject::{Reject, RejectReason};
use crate::{LAYOUT_VERSION, MAGIC};
use iceoryx2::prelude::ZeroCopySend;

/// Exit code of a process that stopped for a reason a restart cannot fix (a bad config, a full
/// disk, another live run holding its lock, non-finite weights): the supervisor then stops the run
/// with that reason instead of restarting the process.
pub const EXIT_PERMANENT: i32 = 3;

/// The most actor processes one host runs: an actor process's run-wide index (the `actor_id` of its
/// chunks) is host × this + its index on the host, so a chunk says which host it came from.
pub const ACTOR_PROCS_PER_HOST: u32 = 32;

/// The most hosts a run spans (every actor process index fits under `MAX_ACTOR_PROCS`).
pub const MAX_HOSTS: usize = crate::control::MAX_ACTOR_PROCS / ACTOR_PROCS_PER_HOST as usize;

#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Replay = 0,
    Learner = 1,
    Actor = 2,
    Bridge = 3,
}

impl Role {
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            0 => Self::Replay,
            1 => Self::Learner,
            2 => Self::Actor,
            3 => Self::Bridge,
            _ => return None,
        })
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Replay => "replay",
            Self::Learner => "learner",
            Self::Actor => "actor",
            Self::Bridge => "bridge",
        }
    }
}

/// The environment variable a supervisor sets to a process's restart count ([`ProcessStatus::restarts`]).
pub const RESTARTS_ENV: &str = "OPR_RESTARTS";

/// The environment variable a supervisor sets, for the actors of a start that is not a fresh one of
/// the main host (`opr up --resume`, or any other host's, which may be joining again), to a value
/// of that start's own: the actors begin a later life from it.
pub const ACTOR_LIFE_ENV: &str = "OPR_ACTOR_LIFE";

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("opr::ProcessStatus")]
pub struct ProcessStatus {
    pub magic: u32,
    pub version: u16,
    /// How often this host's supervisor restarted this process before this start (it says so in
    /// `OPR_RESTARTS`), so every host's restarts are seen wherever the statuses are.
    pub restarts: u16,
    pub role: u32,
    /// Actor process index; 0 for the others.
    pub index: u32,
    pub pid: u32,
    /// 1 when the process finished its work (the learner: the run's stop condition was met).
    pub finished: u32,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    pub policy_version: u64,
    pub frames_per_s: f64,
    pub mean_return: f64,
    pub mean_length: f64,
    pub policy_lag: f64,
    pub rss_bytes: u64,
    pub current_target: u32,
    /// The process's host: its index in `cluster.hosts` (0, the main host, without a cluster), set by
    /// the process and stamped again by the bridge that carries the status off its host.
    pub host: u32,
    /// Messages this process refused, per [`RejectReason`].
    pub rejected: [u64; RejectReason::COUNT],
    /// The main host's bridge: how often each host (by index) joined and left the run, as zenoh's
    /// liveliness tokens say (a host is present while it joined more often than it left).
    pub host_joins: [u32; MAX_HOSTS],
    pub host_leaves: [u32; MAX_HOSTS],
}

impl ProcessStatus {
    pub fn new(role: Role, index: u32) -> Self {
        Self {
            magic: MAGIC,
            version: LAYOUT_VERSION,
            restarts: std::env::var(RESTARTS_ENV).ok().and_then(|v| v.parse::<u64>().ok()).map_or(0, |n| n.min(u16::MAX as u64) as u16),
            role: role as u32,
            index,
            pid: std::process::id(),
            finished: 0,
            env_steps: 0,
            updates: 0,
            episodes: 0,
            policy_version: 0,
            frames_per_s: 0.0,
            mean_return: 0.0,
            mean_length: 0.0,
            policy_lag: 0.0,
            rss_bytes: 0,
            current_target: 0,
            host: 0,
            rejected: [0; RejectReason::COUNT],
            host_joins: [0; MAX_HOSTS],
            host_leaves: [0; MAX_HOSTS],
        }
    }

    /// An unused slot of a fixed table (magic 0: never valid).
    pub fn unused() -> Self {
        Self { magic: 0, pid: 0, ..Self::new(Role::Replay, 0) }
    }

    pub fn validate(&self) -> Result<Role, Reject> {
        check_magic_version(self.magic, self.version)?;
        Role::from_u32(self.role).ok_or_else(|| Reject::new(RejectReason::BadField, format!("role {}", self.role)))
    }
}

/// This process's resident set size, from /proc/self/statm (0 where unavailable).
pub fn rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|p| p.parse::<u64>().ok()))
        .map(|pages| pages * 4096)
        .unwrap_or(0)
}
