//! The requests an actor sends its gymnasium environment worker (a Python process, `python/opr_gym`)
//! and the replies it reads back. Little-endian (the Python side spells every field's byte order);
//! both payloads 8-byte aligned. The worker is another program: every reply is checked — magic,
//! version, lengths, finite values — before anything of it is used.
//!
//! Request: `"OPRG"`, u16 version, u16 op, u32 count, u32 reserved, then u64 seeds [count] and u32
//! values [count]. [`Op::Reset`] resets the environments whose indices the values list, each with
//! its seed; [`Op::Step`] steps all of them with the values as actions, and an environment whose
//! episode ends resets at once with its seed. Reply: `"OPRG"`, u16 version, u16 status, u32 count,
//! u32 obs_len; for an error a u32 length and UTF-8 text; for a reset the f32 observations
//! [count × obs_len]; for a step the observations to act on next (a new episode's first where one
//! ended), the observations the step ended in, f32 rewards [count] and u8 flags [count]
//! ([`TERMINATED`], [`TRUNCATED`], [`SUCCESS`]).

use crate::{Reject, RejectReason};

pub const MAGIC: u32 = u32::from_le_bytes(*b"OPRG");
pub const VERSION: u16 = 1;
pub const HEADER: usize = 16;
pub const TERMINATED: u8 = 1;
pub const TRUNCATED: u8 = 2;
pub const SUCCESS: u8 = 4;
const STATUS_OK: u16 = 0;
const STATUS_ERROR: u16 = 1;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u16)]
pub enum Op {
    Reset = 1,
    Step = 2,
}

/// Bytes of a request for `count` environments.
pub fn request_len(count: usize) -> usize {
    HEADER + 12 * count
}

/// Writes a request into `out` (exactly [`request_len`] bytes).
pub fn write_request(out: &mut [u8], op: Op, seeds: &[u64], values: &[u32]) {
    let n = seeds.len();
    assert!(values.len() == n && out.len() == request_len(n), "a request's arrays and buffer agree");
    out[0..4].copy_from_slice(&MAGIC.to_le_bytes());
    out[4..6].copy_from_slice(&VERSION.to_le_bytes());
    out[6..8].copy_from_slice(&(op as u16).to_le_bytes());
    out[8..12].copy_from_slice(&(n as u32).to_le_bytes());
    out[12..16].fill(0);
    for (chunk, s) in out[HEADER..HEADER + 8 * n].chunks_exact_mut(8).zip(seeds) {
        chunk.copy_from_slice(&s.to_le_bytes());
    }
    for (chunk, v) in out[HEADER + 8 * n..].chunks_exact_mut(4).zip(values) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
}

/// A checked reply: observations are copied out by the caller from these slices' bytes.
#[derive(Debug)]
pub struct Reply<'a> {
    pub count: usize,
    pub obs_len: usize,
    /// f32 little-endian bytes, count × obs_len.
    pub obs: &'a [u8],
    /// Step only: where each environment's step ended (the last observation of an ended episode).
    pub final_obs: &'a [u8],
    pub rewards: &'a [u8],
    pub flags: &'a [u8],
}

/// What a worker's reply can be, other than good.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReplyError {
    #[error("the environment worker reported: {0}")]
    Worker(String),
    #[error("malformed reply from the environment worker: {0}")]
    Malformed(Reject),
}

fn bad(reason: RejectReason, detail: impl Into<String>) -> ReplyError {
    ReplyError::Malformed(Reject::new(reason, detail))
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes(b[at..at + 2].try_into().expect("2 bytes"))
}

/// Checks a reply to a request `op` for `count` environments with observations of `obs_len`.
pub fn parse_reply(b: &[u8], op: Op, count: usize, obs_len: usize) -> Result<Reply<'_>, ReplyError> {
    if b.len() < HEADER {
        return Err(bad(RejectReason::BadLength, format!("{} bytes, shorter than the header", b.len())));
    }
    if u32_at(b, 0) != MAGIC {
        return Err(bad(RejectReason::BadMagic, "no OPRG magic"));
    }
    if u16_at(b, 4) != VERSION {
        return Err(bad(RejectReason::BadVersion, format!("version {} (this build speaks {VERSION})", u16_at(b, 4))));
    }
    match u16_at(b, 6) {
        STATUS_OK => {}
        STATUS_ERROR => {
            let len = if b.len() >= HEADER + 4 { u32_at(b, HEADER) as usize } else { 0 };
            let text = b.get(HEADER + 4..HEADER + 4 + len).map(String::from_utf8_lossy).unwrap_or_default();
            return Err(ReplyError::Worker(text.into_owned()));
        }
        s => return Err(bad(RejectReason::BadKind, format!("status {s}"))),
    }
    let (got_count, got_obs) = (u32_at(b, 8) as usize, u32_at(b, 12) as usize);
    if got_count != count || got_obs != obs_len {
        return Err(bad(RejectReason::BadShape, format!("{got_count} environments × {got_obs} values, expected {count} × {obs_len}")));
    }
    let n = count.checked_mul(obs_len).and_then(|n| n.checked_mul(4)).ok_or_else(|| bad(RejectReason::BadShape, "too large"))?;
    let want = match op {
        Op::Reset => HEADER + n,
        Op::Step => HEADER + 2 * n + 5 * count,
    };
    if b.len() != want {
        return Err(bad(RejectReason::BadLength, format!("{} bytes, expected {want}", b.len())));
    }
    let body = &b[HEADER..];
    let (obs, rest) = body.split_at(n);
    let (final_obs, rest) = if op == Op::Step { rest.split_at(n) } else { (&rest[..0], rest) };
    let (rewards, flags) = rest.split_at(4 * if op == Op::Step { count } else { 0 });
    let finite = |bytes: &[u8]| bytes.chunks_exact(4).all(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")).is_finite());
    if !finite(obs) || !finite(final_obs) || !finite(rewards) {
        return Err(bad(RejectReason::NonFinite, "an observation or reward is not finite"));
    }
    if flags.iter().any(|&f| f & !(TERMINATED | TRUNCATED | SUCCESS) != 0) {
        return Err(bad(RejectReason::BadField, "unknown step flags"));
    }
    Ok(Reply { count, obs_len, obs, final_obs, rewards, flags })
}

/// Reads little-endian f32s into `out`.
pub fn read_f32s(bytes: &[u8], out: &mut [f32]) {
    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
        *o = f32::from_le_bytes(c.try_into().expect("4 bytes"));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reply(op: Op, count: usize, obs_len: usize) -> Vec<u8> {
        let n = count * obs_len * 4;
        let len = if op == Op::Reset { HEADER + n } else { HEADER + 2 * n + 5 * count };
        let mut b = vec![0u8; len];
        b[0..4].copy_from_slice(&MAGIC.to_le_bytes());
        b[4..6].copy_from_slice(&VERSION.to_le_bytes());
        b[8..12].copy_from_slice(&(count as u32).to_le_bytes());
        b[12..16].copy_from_slice(&(obs_len as u32).to_le_bytes());
        for (i, c) in b[HEADER..HEADER + n].chunks_exact_mut(4).enumerate() {
            c.copy_from_slice(&(i as f32 * 0.5).to_le_bytes());
        }
        b
    }

    #[test]
    fn a_request_is_laid_out_as_the_python_side_reads_it() {
        let mut b = vec![0u8; request_len(2)];
        write_request(&mut b, Op::Step, &[7, u64::MAX], &[1, 0]);
        assert_eq!(&b[0..4], b"OPRG");
        assert_eq!(u16_at(&b, 4), 1);
        assert_eq!(u16_at(&b, 6), 2);
        assert_eq!(u32_at(&b, 8), 2);
        assert_eq!(&b[16..24], &7u64.to_le_bytes());
        assert_eq!(&b[24..32], &u64::MAX.to_le_bytes());
        assert_eq!(u32_at(&b, 32), 1);
        assert_eq!(u32_at(&b, 36), 0);
    }

    #[test]
    fn good_replies_parse_and_their_values_read_back() {
        let b = reply(Op::Step, 3, 4);
        let r = parse_reply(&b, Op::Step, 3, 4).unwrap();
        let mut obs = [0.0f32; 12];
        read_f32s(r.obs, &mut obs);
        assert_eq!(obs[5], 2.5);
        assert_eq!((r.final_obs.len(), r.rewards.len(), r.flags.len()), (48, 12, 3));
        assert!(parse_reply(&reply(Op::Reset, 1, 4), Op::Reset, 1, 4).is_ok());
    }

    #[test]
    fn malformed_replies_are_refused_by_name() {
        let good = reply(Op::Step, 2, 3);
        let mut cases: Vec<(Vec<u8>, &str)> = Vec::new();
        cases.push((good[..10].to_vec(), "shorter than the header"));
        let mut m = good.clone();
        m[0] ^= 1;
        cases.push((m, "magic"));
        let mut m = good.clone();
        m[4] = 9;
        cases.push((m, "version"));
        let mut m = good.clone();
        m[8] = 5;
        cases.push((m, "expected 2 × 3"));
        cases.push((good[..good.len() - 1].to_vec(), "bytes, expected"));
        let mut m = good.clone();
        m[HEADER..HEADER + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        cases.push((m, "not finite"));
        let mut m = good.clone();
        *m.last_mut().unwrap() = 0x80;
        cases.push((m, "flags"));
        let mut m = good.clone();
        m[6] = 7;
        cases.push((m, "status 7"));
        for (bytes, why) in cases {
            let e = parse_reply(&bytes, Op::Step, 2, 3).unwrap_err();
            assert!(e.to_string().contains(why), "{why}: {e}");
        }
        // The worker's own error comes back as its text.
        let mut e = good[..HEADER].to_vec();
        e[6] = 1;
        e.extend_from_slice(&5u32.to_le_bytes());
        e.extend_from_slice(b"boom!");
        assert_eq!(parse_reply(&e, Op::Step, 2, 3).unwrap_err(), ReplyError::Worker("boom!".into()));
    }
}
