//! The header every message starts with.

use crate::reject::{Reject, RejectReason};
use bytemuck::{Pod, Zeroable};

/// `b"OPR1"` read as a native u32.
pub const MAGIC: u32 = u32::from_ne_bytes(*b"OPR1");
/// Bumped whenever any layout in this crate changes; receivers reject other versions.
pub const LAYOUT_VERSION: u16 = 2;
/// The trajectory layouts (chunks, episodes) are unchanged since version 1: episode logs written
/// then still read. Version 2 changed the params header (behaviour), the stats reply (transitions)
/// and the sample request (kind).
const TRAJ_SINCE: u16 = 1;

#[repr(u16)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MsgKind {
    Chunk = 1,
    Episode = 2,
    Params = 3,
    SampleReply = 4,
}

impl MsgKind {
    pub fn from_u16(v: u16) -> Option<Self> {
        Some(match v {
            1 => Self::Chunk,
            2 => Self::Episode,
            3 => Self::Params,
            4 => Self::SampleReply,
            _ => return None,
        })
    }
}

/// 16 bytes at offset 0 of every byte-layout message.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq, Eq)]
pub struct MsgHeader {
    pub magic: u32,
    pub version: u16,
    pub kind: u16,
    /// Total bytes of the message, header included.
    pub total_len: u32,
    pub _reserved: u32,
}

impl MsgHeader {
    pub const SIZE: usize = core::mem::size_of::<Self>();

    pub fn new(kind: MsgKind, total_len: usize) -> Self {
        Self { magic: MAGIC, version: LAYOUT_VERSION, kind: kind as u16, total_len: total_len as u32, _reserved: 0 }
    }

    /// Reads and checks the header of `bytes`: magic, version, kind and that `total_len` is the
    /// buffer's length. O(1).
    pub fn check(bytes: &[u8], want: MsgKind) -> Result<Self, Reject> {
        Self::check_prefix(bytes, bytes.len(), want)
    }

    /// [`MsgHeader::check`] of a message of `len` bytes from its first bytes alone (`prefix`, at
    /// least the header): what a receiver can check before it sets aside room for the rest.
    pub fn check_prefix(prefix: &[u8], len: usize, want: MsgKind) -> Result<Self, Reject> {
        if prefix.len() < Self::SIZE || len < Self::SIZE {
            return Err(Reject::new(RejectReason::Truncated, format!("{} bytes, header needs {}", len.min(prefix.len()), Self::SIZE)));
        }
        let h: Self = bytemuck::pod_read_unaligned(&prefix[..Self::SIZE]);
        if h.magic != MAGIC {
            return Err(Reject::new(RejectReason::BadMagic, format!("magic {:#010x}", h.magic)));
        }
        let traj = matches!(want, MsgKind::Chunk | MsgKind::Episode) && (TRAJ_SINCE..=LAYOUT_VERSION).contains(&h.version);
        if h.version != LAYOUT_VERSION && !traj {
            return Err(Reject::new(
                RejectReason::BadVersion,
                format!("layout version {} (this build speaks {})", h.version, LAYOUT_VERSION),
            ));
        }
        match MsgKind::from_u16(h.kind) {
            Some(k) if k == want => {}
            _ => return Err(Reject::new(RejectReason::BadKind, format!("kind {} where {:?} was expected", h.kind, want))),
        }
        if h.total_len as usize != len {
            return Err(Reject::new(RejectReason::BadLength, format!("header says {} bytes, message has {len}", h.total_len)));
        }
        Ok(h)
    }
}

/// Checks a fixed-size typed message's magic and version (those that travel as typed iceoryx2 payloads).
pub fn check_magic_version(magic: u32, version: u16) -> Result<(), Reject> {
    if magic != MAGIC {
        return Err(Reject::new(RejectReason::BadMagic, format!("magic {magic:#010x}")));
    }
    if version != LAYOUT_VERSION {
        return Err(Reject::new(RejectReason::BadVersion, format!("layout version {version} (this build speaks {LAYOUT_VERSION})")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(kind: MsgKind, version: u16) -> [u8; MsgHeader::SIZE] {
        let mut h = MsgHeader::new(kind, MsgHeader::SIZE);
        h.version = version;
        bytemuck::cast(h)
    }

    #[test]
    fn trajectories_of_layout_1_still_read_and_other_messages_of_it_are_refused() {
        for kind in [MsgKind::Chunk, MsgKind::Episode] {
            assert!(MsgHeader::check(&header(kind, 1), kind).is_ok(), "{kind:?}");
            assert!(MsgHeader::check(&header(kind, LAYOUT_VERSION), kind).is_ok());
            assert_eq!(MsgHeader::check(&header(kind, LAYOUT_VERSION + 1), kind).unwrap_err().reason, RejectReason::BadVersion);
        }
        assert_eq!(MsgHeader::check(&header(MsgKind::Params, 1), MsgKind::Params).unwrap_err().reason, RejectReason::BadVersion);
        assert_eq!(check_magic_version(MAGIC, 1).unwrap_err().reason, RejectReason::BadVersion);
    }
}
