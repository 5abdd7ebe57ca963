//! Several trajectories in one zenoh message. zenoh's cost is per message (routing, framing, a
//! wake-up on each side): a 4 KiB chunk sent alone pays all of it, so an actor host's bridge sends
//! what its actors queued since its last send as one put, and the main host's bridge takes it
//! apart again. A batch starts with a magic and a version (a bridge of another build is refused by
//! name, not misread); then each frame is a little-endian `u32` length and that many bytes, a
//! `proto` layout unchanged. Every frame is validated on its own at the receiving side.

use opr_proto::RejectReason;
use std::io::Read;

/// A batch is sent once it would pass this many bytes (a trajectory larger than that goes alone).
pub const MAX_BATCH_BYTES: usize = 1 << 20;

/// "OPRB", then the framing's version.
pub const BATCH_MAGIC: u32 = u32::from_le_bytes(*b"OPRB");
pub const BATCH_VERSION: u32 = 1;
const HEADER_BYTES: usize = 8;

const LEN_BYTES: usize = 4;

/// The frames of one outgoing batch.
#[derive(Default)]
pub struct BatchWriter {
    buf: Vec<u8>,
    frames: usize,
    last_len: usize,
}

impl BatchWriter {
    /// Whether `len` more bytes still fit (an empty batch takes anything).
    pub fn fits(&self, len: usize) -> bool {
        self.buf.is_empty() || self.buf.len() + LEN_BYTES + len <= MAX_BATCH_BYTES
    }

    pub fn push(&mut self, message: &[u8]) {
        if self.buf.is_empty() {
            self.buf.extend_from_slice(&header());
        }
        self.buf.extend_from_slice(&frame_len(message.len()));
        self.buf.extend_from_slice(message);
        self.frames += 1;
        self.last_len = message.len();
    }

    /// The length of the frame pushed last.
    pub fn last_len(&self) -> usize {
        self.last_len
    }

    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// How many frames the batch holds.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The batch's bytes; the writer is empty again.
    pub fn take(&mut self) -> Vec<u8> {
        self.frames = 0;
        std::mem::take(&mut self.buf)
    }
}

fn header() -> [u8; HEADER_BYTES] {
    let mut h = [0u8; HEADER_BYTES];
    h[..4].copy_from_slice(&BATCH_MAGIC.to_le_bytes());
    h[4..].copy_from_slice(&BATCH_VERSION.to_le_bytes());
    h
}

fn frame_len(len: usize) -> [u8; LEN_BYTES] {
    u32::try_from(len).expect("a trajectory is under 4 GiB (proto's layouts are)").to_le_bytes()
}

/// What precedes a frame `len` bytes long sent as a batch of its own: the batch's header and the
/// frame's length (the frame itself then follows from where it lies, not copied into a writer).
pub fn lone_frame_prefix(len: usize) -> [u8; HEADER_BYTES + LEN_BYTES] {
    let mut p = [0u8; HEADER_BYTES + LEN_BYTES];
    p[..HEADER_BYTES].copy_from_slice(&header());
    p[HEADER_BYTES..].copy_from_slice(&frame_len(len));
    p
}

/// A batch's framing is broken from some frame on: what is left of it cannot be split.
#[derive(Debug, PartialEq, Eq)]
pub struct BrokenFrame {
    /// Bytes of the batch not carried.
    pub rest: usize,
}

/// Reads a batch frame by frame straight from zenoh's slices (no joined copy of the batch).
pub struct BatchReader<'a> {
    reader: zenoh::bytes::ZBytesReader<'a>,
}

impl<'a> BatchReader<'a> {
    /// Reads the batch's header: a payload without this build's magic and version is refused.
    pub fn new(payload: &'a zenoh::bytes::ZBytes) -> Result<Self, RejectReason> {
        let mut reader = payload.reader();
        let mut header = [0u8; HEADER_BYTES];
        reader.read_exact(&mut header).map_err(|_| RejectReason::BadLength)?;
        let word = |i: usize| u32::from_le_bytes(header[i..i + 4].try_into().expect("4 bytes"));
        if word(0) != BATCH_MAGIC {
            return Err(RejectReason::BadMagic);
        }
        if word(4) != BATCH_VERSION {
            return Err(RejectReason::BadVersion);
        }
        Ok(Self { reader })
    }

    /// The next frame's length: `Ok(None)` at the batch's end, an error where a length is cut
    /// short or runs past the end (the rest of the batch is then dropped).
    pub fn next_len(&mut self) -> Result<Option<usize>, BrokenFrame> {
        let rest = self.reader.remaining();
        if rest == 0 {
            return Ok(None);
        }
        let mut len = [0u8; LEN_BYTES];
        if rest < LEN_BYTES || self.reader.read_exact(&mut len).is_err() {
            return Err(self.give_up(rest));
        }
        let len = u32::from_le_bytes(len) as usize;
        if len > self.reader.remaining() {
            return Err(self.give_up(rest));
        }
        Ok(Some(len))
    }

    /// Copies the next `into.len()` bytes of the frame whose length `next_len` gave into `into`
    /// (the whole frame, or its parts one after another).
    pub fn read_frame(&mut self, into: &mut [u8]) {
        self.reader.read_exact(into).expect("next_len checked that the frame is there");
    }

    /// Passes over the next `len` bytes of the frame (the rest of a refused one).
    pub fn skip_frame(&mut self, len: usize) {
        std::io::copy(&mut std::io::Read::take(&mut self.reader, len as u64), &mut std::io::sink()).expect("next_len checked that the frame is there");
    }

    fn give_up(&mut self, rest: usize) -> BrokenFrame {
        std::io::copy(&mut self.reader, &mut std::io::sink()).ok();
        BrokenFrame { rest }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use zenoh::bytes::ZBytes;

    /// A batch's frames, and where its framing broke if it did.
    pub(crate) fn frames(payload: &ZBytes) -> (Vec<Vec<u8>>, Option<BrokenFrame>) {
        let mut r = BatchReader::new(payload).unwrap();
        let mut out = Vec::new();
        loop {
            match r.next_len() {
                Ok(Some(n)) => {
                    let mut f = vec![0u8; n];
                    r.read_frame(&mut f);
                    out.push(f);
                }
                Ok(None) => return (out, None),
                Err(e) => return (out, Some(e)),
            }
        }
    }

    #[test]
    fn frames_come_back_as_they_went_in_also_from_several_slices() {
        let messages: Vec<Vec<u8>> = (0..5).map(|i| vec![i as u8; 100 * i + 1]).collect();
        let mut w = BatchWriter::default();
        for m in &messages {
            assert!(w.fits(m.len()));
            w.push(m);
        }
        assert_eq!(w.frames(), 5);
        let bytes = w.take();
        assert!(w.is_empty() && w.frames() == 0 && w.take().is_empty());
        assert_eq!(frames(&ZBytes::from(bytes.clone())), (messages.clone(), None));
        // The same batch as zenoh hands over a fragmented message: in pieces that split lengths.
        let mut writer = ZBytes::writer();
        for piece in bytes.chunks(3) {
            writer.append(ZBytes::from(piece.to_vec()));
        }
        assert_eq!(frames(&writer.finish()), (messages, None));
    }

    #[test]
    fn a_lone_frame_after_its_prefix_is_the_batch_a_writer_makes_of_it() {
        let message = vec![7u8; 3000];
        let mut w = BatchWriter::default();
        w.push(&message);
        assert_eq!([lone_frame_prefix(message.len()).as_slice(), &message].concat(), w.take());
        let mut writer = ZBytes::writer();
        writer.append(ZBytes::from(lone_frame_prefix(message.len()).to_vec()));
        writer.append(ZBytes::from(message.clone()));
        assert_eq!(frames(&writer.finish()), (vec![message], None));
    }

    #[test]
    fn a_broken_length_ends_the_batch_and_says_how_much_was_lost() {
        let mut w = BatchWriter::default();
        w.push(b"first");
        let mut bytes = w.take();
        let header = bytes[..HEADER_BYTES].to_vec();
        bytes.extend_from_slice(&1000u32.to_le_bytes());
        bytes.extend_from_slice(b"short");
        let (ok, broken) = frames(&ZBytes::from(bytes));
        assert_eq!(ok, vec![b"first".to_vec()]);
        assert_eq!(broken, Some(BrokenFrame { rest: 9 }));
        // A length cut short.
        let (ok, broken) = frames(&ZBytes::from([header, vec![1u8, 0]].concat()));
        assert!(ok.is_empty() && broken == Some(BrokenFrame { rest: 2 }));
    }

    #[test]
    fn a_payload_of_another_build_or_none_is_refused_by_its_header() {
        let batch = |magic: u32, version: u32| ZBytes::from([magic.to_le_bytes(), version.to_le_bytes()].concat());
        assert!(BatchReader::new(&batch(BATCH_MAGIC, BATCH_VERSION)).is_ok());
        assert_eq!(BatchReader::new(&batch(0x4f50_5200, BATCH_VERSION)).err(), Some(RejectReason::BadMagic));
        assert_eq!(BatchReader::new(&batch(BATCH_MAGIC, 2)).err(), Some(RejectReason::BadVersion));
        assert_eq!(BatchReader::new(&ZBytes::from(vec![1u8, 2, 3])).err(), Some(RejectReason::BadLength));
    }

    #[test]
    fn a_full_batch_takes_no_more_but_an_empty_one_takes_anything() {
        let mut w = BatchWriter::default();
        assert!(w.fits(MAX_BATCH_BYTES * 2));
        w.push(&vec![0u8; MAX_BATCH_BYTES - 100]);
        // The header, its frame's length and the next length take 16 bytes of the 100 left.
        assert!(w.fits(84) && !w.fits(85));
        // Another frame as long as the last does not fit: the bridge sends without waiting.
        assert!(!w.fits(w.last_len()));
        w.take();
        w.push(&[0u8; 4096]);
        assert!(w.last_len() == 4096 && w.fits(w.last_len()));
    }
}
