//! Parameter snapshots (learner → actors): `MsgHeader | ParamsHeader | f32[count]`.
//!
//! The weights are the network's variables flattened in the order of their names, so the actor's and
//! the learner's copies of one architecture line up; `arch_hash` names the architecture and an actor
//! refuses a snapshot of another. The header also says how actors pick actions ([`Behaviour`]):
//! sampling π, or ε-greedy on Q with the learner's current ε (DQN's schedule).

use crate::header::{MsgHeader, MsgKind};
use crate::reject::{Reject, RejectReason};
use bytemuck::{Pod, Zeroable};

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq)]
pub struct ParamsHeader {
    /// Incremented by every learner update; actors stamp their chunks with it.
    pub version: u64,
    pub count: u32,
    pub arch_hash: u32,
    /// [`Behaviour`] as a number: −1 samples π, ε ∈ [0, 1] is ε-greedy on Q.
    pub epsilon: f32,
    pub _pad: u32,
}

/// How actors choose actions with these weights.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Behaviour {
    /// Sample the policy head π(·|s).
    SamplePolicy,
    /// argmax Q(s,·) with probability 1 − ε, else uniform (μ records that mixture).
    EpsilonGreedy(f32),
}

impl Behaviour {
    fn to_f32(self) -> f32 {
        match self {
            Self::SamplePolicy => -1.0,
            Self::EpsilonGreedy(e) => e,
        }
    }
    fn from_f32(e: f32) -> Option<Self> {
        match e {
            -1.0 => Some(Self::SamplePolicy),
            e if (0.0..=1.0).contains(&e) => Some(Self::EpsilonGreedy(e)),
            _ => None,
        }
    }
}

pub const PARAMS_START: usize = MsgHeader::SIZE + core::mem::size_of::<ParamsHeader>();

pub fn params_len(count: usize) -> usize {
    PARAMS_START + 4 * count
}

/// Writes a snapshot into `buf` (exactly `params_len(weights.len())` bytes).
pub fn write_params(buf: &mut [u8], version: u64, arch_hash: u32, behaviour: Behaviour, weights: &[f32]) {
    let h = MsgHeader::new(MsgKind::Params, buf.len());
    buf[..MsgHeader::SIZE].copy_from_slice(bytemuck::bytes_of(&h));
    let p = ParamsHeader { version, count: weights.len() as u32, arch_hash, epsilon: behaviour.to_f32(), _pad: 0 };
    buf[MsgHeader::SIZE..PARAMS_START].copy_from_slice(bytemuck::bytes_of(&p));
    buf[PARAMS_START..].copy_from_slice(bytemuck::cast_slice(weights));
}

/// A validated snapshot, read in place.
#[derive(Debug)]
pub struct ParamsView<'a> {
    pub header: ParamsHeader,
    pub behaviour: Behaviour,
    pub weights: &'a [f32],
}

impl<'a> ParamsView<'a> {
    /// Checks header, architecture, length and that every weight is finite. O(count).
    pub fn parse(bytes: &'a [u8], arch_hash: Option<u32>) -> Result<Self, Reject> {
        MsgHeader::check(bytes, MsgKind::Params)?;
        if bytes.len() < PARAMS_START {
            return Err(Reject::new(RejectReason::Truncated, "shorter than the params header"));
        }
        let header: ParamsHeader = bytemuck::pod_read_unaligned(&bytes[MsgHeader::SIZE..PARAMS_START]);
        if params_len(header.count as usize) != bytes.len() {
            return Err(Reject::new(RejectReason::BadLength, format!("{} weights need {} bytes, message has {}", header.count, params_len(header.count as usize), bytes.len())));
        }
        let behaviour = Behaviour::from_f32(header.epsilon).ok_or_else(|| Reject::new(RejectReason::BadField, format!("epsilon {} (−1 or in [0, 1])", header.epsilon)))?;
        if let Some(h) = arch_hash {
            if h != header.arch_hash {
                return Err(Reject::new(RejectReason::BadShape, format!("architecture {:#x}, this actor runs {h:#x}", header.arch_hash)));
            }
        }
        let weights: &[f32] = bytemuck::try_cast_slice(&bytes[PARAMS_START..])
            .map_err(|_| Reject::new(RejectReason::BadLength, "weights not 4-byte aligned"))?;
        if weights.iter().any(|w| !w.is_finite()) {
            return Err(Reject::new(RejectReason::NonFinite, "NaN or inf in weights"));
        }
        Ok(Self { header, behaviour, weights })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::AlignedBuf;

    #[test]
    fn roundtrip_and_rejections() {
        let w = [1.0f32, 2.0, 3.0];
        let mut buf = AlignedBuf::zeroed(params_len(3));
        write_params(buf.as_mut_bytes(), 5, 0xabc, Behaviour::EpsilonGreedy(0.25), &w);
        let v = ParamsView::parse(buf.as_bytes(), Some(0xabc)).unwrap();
        assert_eq!((v.header.version, v.behaviour, v.weights), (5, Behaviour::EpsilonGreedy(0.25), &w[..]));
        let mut bad = AlignedBuf::from_bytes(buf.as_bytes());
        write_params(bad.as_mut_bytes(), 5, 0xabc, Behaviour::EpsilonGreedy(1.5), &w);
        assert_eq!(ParamsView::parse(bad.as_bytes(), None).unwrap_err().reason, RejectReason::BadField);
        write_params(bad.as_mut_bytes(), 5, 0xabc, Behaviour::SamplePolicy, &w);
        assert_eq!(ParamsView::parse(bad.as_bytes(), None).unwrap().behaviour, Behaviour::SamplePolicy);
        assert_eq!(ParamsView::parse(buf.as_bytes(), Some(1)).unwrap_err().reason, RejectReason::BadShape);
        buf.as_mut_bytes()[PARAMS_START..PARAMS_START + 4].copy_from_slice(&f32::NAN.to_ne_bytes());
        assert_eq!(ParamsView::parse(buf.as_bytes(), None).unwrap_err().reason, RejectReason::NonFinite);
        let short = AlignedBuf::from_bytes(&buf.as_bytes()[..buf.len() - 4]);
        assert_eq!(ParamsView::parse(short.as_bytes(), None).unwrap_err().reason, RejectReason::BadLength);
    }
}
