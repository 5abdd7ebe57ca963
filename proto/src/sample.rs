//! Replay sampling (learner → replay, request-response).
//!
//! Request: a typed [`SampleRequest`]. Reply: bytes `MsgHeader | SampleReplyHeader | episode…`, each
//! episode a complete [`crate::traj`] message (its own header and length, 8-aligned), so the learner
//! validates each as it would one from an actor.

use crate::header::{check_magic_version, MsgHeader, MsgKind};
use crate::reject::{Reject, RejectReason};
use crate::traj::{Expect, TrajView};
use crate::{LAYOUT_VERSION, MAGIC};
use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
#[type_name("opr::SampleRequest")]
pub struct SampleRequest {
    pub magic: u32,
    pub version: u16,
    /// [`SampleRequest::EPISODES`] or [`SampleRequest::TRANSITIONS`].
    pub kind: u16,
    /// Bit i set: episodes (transitions) of target i may be returned.
    pub target_mask: u64,
    /// How many episodes (drawn uniformly with replacement over the stored episodes of those
    /// targets), or transitions (drawn uniformly over the stored steps; the reply holds them as one
    /// chunk of a step per transition: s and s′ as its two observations).
    pub count: u32,
    /// Stop adding episodes once the reply would exceed this many bytes (0: no limit).
    pub max_bytes: u32,
    pub seed: u64,
    /// Transitions: consecutive steps of one agent per sampled window (1..=[`Self::MAX_WINDOW`];
    /// 1: single transitions), and `count` windows of them; episodes: 0.
    pub window: u32,
    pub _reserved: u32,
}

impl SampleRequest {
    pub const MAX_COUNT: u32 = 4096;
    pub const EPISODES: u16 = 0;
    pub const TRANSITIONS: u16 = 1;
    /// The longest window of consecutive transitions (n-step Q-learning's n).
    pub const MAX_WINDOW: u32 = 64;

    pub fn new(target_mask: u64, count: u32, seed: u64) -> Self {
        Self { magic: MAGIC, version: LAYOUT_VERSION, kind: Self::EPISODES, target_mask, count, max_bytes: 0, seed, window: 0, _reserved: 0 }
    }

    /// `count` windows of `window` consecutive transitions of one agent each, of the targets in
    /// `target_mask`, their first steps drawn uniformly over the stored steps that begin one.
    pub fn transitions(target_mask: u64, count: u32, window: u32, seed: u64) -> Self {
        Self { kind: Self::TRANSITIONS, window, ..Self::new(target_mask, count, seed) }
    }

    pub fn validate(&self) -> Result<(), Reject> {
        check_magic_version(self.magic, self.version)?;
        if self.kind > Self::TRANSITIONS {
            return Err(Reject::new(RejectReason::BadKind, format!("sample kind {}", self.kind)));
        }
        // A transitions reply is one chunk, which names one target.
        if self.kind == Self::TRANSITIONS && self.target_mask.count_ones() > 1 {
            return Err(Reject::new(RejectReason::BadField, format!("transitions of one target at a time, not mask {:#x}", self.target_mask)));
        }
        if self.count == 0 || self.count > Self::MAX_COUNT {
            return Err(Reject::new(RejectReason::BadField, format!("count {} (1..={})", self.count, Self::MAX_COUNT)));
        }
        let windows = if self.kind == Self::TRANSITIONS { 1..=Self::MAX_WINDOW } else { 0..=0 };
        if !windows.contains(&self.window) || self._reserved != 0 {
            return Err(Reject::new(RejectReason::BadField, format!("window {} of a sample of kind {} ({windows:?}; reserved {})", self.window, self.kind, self._reserved)));
        }
        // Every transition of the reply counts, so a window does not multiply its size.
        if self.kind == Self::TRANSITIONS && self.count * self.window > Self::MAX_COUNT {
            return Err(Reject::new(RejectReason::BadField, format!("{} windows of {} transitions (at most {} in all)", self.count, self.window, Self::MAX_COUNT)));
        }
        if self.target_mask == 0 || self.target_mask >> crate::MAX_TARGETS != 0 {
            return Err(Reject::new(RejectReason::TargetOutOfRange, format!("target mask {:#x}", self.target_mask)));
        }
        Ok(())
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq, Eq)]
pub struct SampleReplyHeader {
    pub count: u32,
    /// 0 ok; 1 the request was rejected (count 0); 2 no episodes stored for those targets.
    pub status: u32,
}

pub const REPLY_START: usize = MsgHeader::SIZE + core::mem::size_of::<SampleReplyHeader>();
pub const STATUS_OK: u32 = 0;
pub const STATUS_REJECTED: u32 = 1;
pub const STATUS_EMPTY: u32 = 2;

pub fn write_reply_header(buf: &mut [u8], count: u32, status: u32) {
    let h = MsgHeader::new(MsgKind::SampleReply, buf.len());
    buf[..MsgHeader::SIZE].copy_from_slice(bytemuck::bytes_of(&h));
    buf[MsgHeader::SIZE..REPLY_START].copy_from_slice(bytemuck::bytes_of(&SampleReplyHeader { count, status }));
}

/// Splits a reply into validated episodes. O(reply length).
pub fn parse_reply<'a>(bytes: &'a [u8], expect: &Expect) -> Result<(SampleReplyHeader, Vec<TrajView<'a>>), Reject> {
    MsgHeader::check(bytes, MsgKind::SampleReply)?;
    if bytes.len() < REPLY_START {
        return Err(Reject::new(RejectReason::Truncated, "shorter than the reply header"));
    }
    let h: SampleReplyHeader = bytemuck::pod_read_unaligned(&bytes[MsgHeader::SIZE..REPLY_START]);
    // The count is untrusted: each episode needs at least a trajectory header.
    let most = (bytes.len() - REPLY_START) / crate::traj::TrajShape::HEADER_END;
    if h.count as usize > most {
        return Err(Reject::new(RejectReason::BadLength, format!("{} episodes cannot fit in {} bytes", h.count, bytes.len())));
    }
    let mut at = REPLY_START;
    let mut out = Vec::with_capacity(h.count as usize);
    for _ in 0..h.count {
        if bytes.len() < at + MsgHeader::SIZE {
            return Err(Reject::new(RejectReason::Truncated, "reply ends inside an episode header"));
        }
        let eh: MsgHeader = bytemuck::pod_read_unaligned(&bytes[at..at + MsgHeader::SIZE]);
        let end = at + eh.total_len as usize;
        if end > bytes.len() || eh.total_len == 0 {
            return Err(Reject::new(RejectReason::BadLength, "episode runs past the reply"));
        }
        out.push(TrajView::parse(&bytes[at..end], expect)?);
        at = end;
    }
    if at != bytes.len() {
        return Err(Reject::new(RejectReason::BadLength, "bytes after the last episode"));
    }
    Ok((h, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transitions_are_asked_of_one_target_and_unknown_kinds_are_refused() {
        assert!(SampleRequest::transitions(1 << 3, 64, 1, 1).validate().is_ok());
        assert_eq!(SampleRequest::transitions(0b11, 64, 1, 1).validate().unwrap_err().reason, RejectReason::BadField);
        // Windows of 1..=64 transitions, at most 4096 transitions in all; episodes have none.
        assert!(SampleRequest::transitions(1, 64, 64, 1).validate().is_ok());
        for bad in [SampleRequest::transitions(1, 8, 0, 1), SampleRequest::transitions(1, 1, 65, 1), SampleRequest::transitions(1, 65, 64, 1), SampleRequest { window: 1, ..SampleRequest::new(1, 8, 1) }] {
            assert_eq!(bad.validate().unwrap_err().reason, RejectReason::BadField, "{bad:?}");
        }
        assert!(SampleRequest::new(0b11, 8, 1).validate().is_ok());
        let r = SampleRequest { kind: 7, ..SampleRequest::new(1, 8, 1) };
        assert_eq!(r.validate().unwrap_err().reason, RejectReason::BadKind);
    }
}
