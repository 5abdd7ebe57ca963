//! Replay statistics (`opr stats` → replay, request-response). Fixed-size, typed.

use crate::header::check_magic_version;
use crate::reject::{Reject, RejectCounts};
use crate::status::ProcessStatus;
use crate::{LAYOUT_VERSION, MAGIC, MAX_TARGETS};
use iceoryx2::prelude::ZeroCopySend;

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[type_name("opr::StatsRequest")]
pub struct StatsRequest {
    pub magic: u32,
    pub version: u16,
    pub _pad: u16,
}

impl StatsRequest {
    pub fn new() -> Self {
        Self { magic: MAGIC, version: LAYOUT_VERSION, _pad: 0 }
    }
    pub fn validate(&self) -> Result<(), Reject> {
        check_magic_version(self.magic, self.version)
    }
}

impl Default for StatsRequest {
    fn default() -> Self {
        Self::new()
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("opr::TargetStats")]
pub struct TargetStats {
    /// 1 once an episode of this target arrived (it then holds a quota).
    pub seen: u32,
    pub _pad: u32,
    pub stored: u64,
    pub quota: u64,
    pub bytes: u64,
    pub mean_return: f64,
    pub mean_length: f64,
    /// Share of stored episodes that succeeded.
    pub success_share: f64,
    pub evictions: u64,
    /// Episodes offered (stored or refused by retention).
    pub offered: u64,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("opr::StatsReply")]
pub struct StatsReply {
    pub magic: u32,
    pub version: u16,
    /// [`Retention::as_u16`]: 0 optimal, 1 reservoir, 2 fifo.
    pub retention: u16,
    pub num_targets: u32,
    pub _pad: u32,
    pub capacity: u64,
    pub stored_total: u64,
    pub bytes_total: u64,
    pub inserts_total: u64,
    /// Stored episodes written to the episode log and fsynced (see opr-replay's `persist`).
    pub acknowledged_total: u64,
    pub samples_total: u64,
    pub sampled_steps_total: u64,
    pub insert_rate: f64,
    pub sample_rate: f64,
    pub uptime_s: f64,
    /// DQN's replay (`replay.transitions`): transitions kept now, ever kept, at most kept (0: off).
    pub transitions_stored: u64,
    pub transitions_inserted: u64,
    pub transitions_capacity: u64,
    pub targets: [TargetStats; MAX_TARGETS],
    pub rejected: [u64; crate::RejectReason::COUNT],
    /// The latest status of every process the replay server heard on the status topic (so
    /// `opr stats` answers at once instead of listening for a second), with its age.
    pub num_processes: u32,
    pub _pad2: u32,
    pub processes: [ProcessStatus; MAX_PROCESSES],
    pub heartbeat_age_ms: [u32; MAX_PROCESSES],
}

/// Processes a stats reply lists.
pub const MAX_PROCESSES: usize = 64;

impl StatsReply {
    pub fn empty() -> Self {
        Self {
            magic: MAGIC,
            version: LAYOUT_VERSION,
            retention: 0,
            num_targets: 0,
            _pad: 0,
            capacity: 0,
            stored_total: 0,
            bytes_total: 0,
            inserts_total: 0,
            acknowledged_total: 0,
            samples_total: 0,
            sampled_steps_total: 0,
            insert_rate: 0.0,
            sample_rate: 0.0,
            uptime_s: 0.0,
            transitions_stored: 0,
            transitions_inserted: 0,
            transitions_capacity: 0,
            targets: [TargetStats::default(); MAX_TARGETS],
            rejected: [0; crate::RejectReason::COUNT],
            num_processes: 0,
            _pad2: 0,
            processes: [ProcessStatus::unused(); MAX_PROCESSES],
            heartbeat_age_ms: [0; MAX_PROCESSES],
        }
    }

    /// The listed processes (at most [`MAX_PROCESSES`]) with their heartbeats' age in ms.
    pub fn process_list(&self) -> impl Iterator<Item = (&ProcessStatus, u32)> {
        let n = (self.num_processes as usize).min(MAX_PROCESSES);
        self.processes[..n].iter().zip(self.heartbeat_age_ms[..n].iter().copied())
    }

    pub fn validate(&self) -> Result<(), Reject> {
        check_magic_version(self.magic, self.version)
    }

    pub fn rejects(&self) -> RejectCounts {
        RejectCounts(self.rejected)
    }
}

/// How a table of the replay server chooses what it keeps (a run config names it; a stats reply
/// carries it as [`Retention::as_u16`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Retention {
    Optimal,
    Reservoir,
    Fifo,
}

impl Retention {
    pub fn as_u16(self) -> u16 {
        match self {
            Self::Optimal => 0,
            Self::Reservoir => 1,
            Self::Fifo => 2,
        }
    }
    pub fn from_u16(v: u16) -> Option<Self> {
        [Self::Optimal, Self::Reservoir, Self::Fifo].into_iter().find(|r| r.as_u16() == v)
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Optimal => "optimal",
            Self::Reservoir => "reservoir",
            Self::Fifo => "fifo",
        }
    }
}
