//! Why a message was refused, and how often.

use core::fmt;

/// Every reason a receiver refuses a message. The discriminant indexes [`RejectCounts`].
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RejectReason {
    Truncated = 0,
    BadMagic,
    BadVersion,
    BadKind,
    BadLength,
    BadShape,
    NonFinite,
    ActionOutOfRange,
    TargetOutOfRange,
    BadPolicy,
    BadField,
}

impl RejectReason {
    pub const COUNT: usize = 11;
    pub const ALL: [RejectReason; Self::COUNT] = [
        Self::Truncated,
        Self::BadMagic,
        Self::BadVersion,
        Self::BadKind,
        Self::BadLength,
        Self::BadShape,
        Self::NonFinite,
        Self::ActionOutOfRange,
        Self::TargetOutOfRange,
        Self::BadPolicy,
        Self::BadField,
    ];

    /// The name used in stats output (`opr stats`, JSON keys, logs).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Truncated => "truncated",
            Self::BadMagic => "bad_magic",
            Self::BadVersion => "bad_version",
            Self::BadKind => "bad_kind",
            Self::BadLength => "bad_length",
            Self::BadShape => "bad_shape",
            Self::NonFinite => "non_finite",
            Self::ActionOutOfRange => "action_out_of_range",
            Self::TargetOutOfRange => "target_out_of_range",
            Self::BadPolicy => "bad_policy",
            Self::BadField => "bad_field",
        }
    }
}

/// A refused message: the reason (counted) and a detail for the log.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}: {detail}", reason.as_str())]
pub struct Reject {
    pub reason: RejectReason,
    pub detail: String,
}

impl Reject {
    pub fn new(reason: RejectReason, detail: impl Into<String>) -> Self {
        Self { reason, detail: detail.into() }
    }
}

/// Rejections per reason. Plain counters: each receiver owns one and reports it in its status.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RejectCounts(pub [u64; RejectReason::COUNT]);

impl RejectCounts {
    pub fn count(&mut self, reason: RejectReason) {
        self.0[reason as usize] += 1;
    }

    pub fn get(&self, reason: RejectReason) -> u64 {
        self.0[reason as usize]
    }

    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }

    /// (name, count) for every reason with a non-zero count.
    pub fn nonzero(&self) -> impl Iterator<Item = (&'static str, u64)> + '_ {
        RejectReason::ALL.iter().filter(|r| self.get(**r) > 0).map(|r| (r.as_str(), self.get(*r)))
    }

    pub fn add(&mut self, other: &RejectCounts) {
        for (a, b) in self.0.iter_mut().zip(other.0.iter()) {
            *a += b;
        }
    }
}

impl fmt::Display for RejectCounts {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let parts: Vec<String> = self.nonzero().map(|(n, c)| format!("{n}={c}")).collect();
        if parts.is_empty() {
            write!(f, "none")
        } else {
            write!(f, "{}", parts.join(" "))
        }
    }
}

/// A config value a process refuses: the key (or keys) and why, read "key `k`: why".
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{} `{key}`: {problem}", if key.contains('`') { "keys" } else { "key" })]
pub struct ConfigError {
    pub key: String,
    pub problem: String,
}

impl ConfigError {
    pub fn new(key: impl Into<String>, problem: impl Into<String>) -> Self {
        Self { key: key.into(), problem: problem.into() }
    }
}
