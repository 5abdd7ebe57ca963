//! The episode log: every change to the store, appended to MCAP files in the run folder, so a
//! restarted server rebuilds exactly the tables it had.
//!
//! Files: `<run>/episodes/segment-NNNN.mcap`, a new one per server start and every
//! `replay.segment_chunks` commits (4096), read in order on resume.
//! Channels (zstd chunks):
//! * `/replay/targets` — JSON `{"target": t}` when a target gets a quota (quotas follow from the
//!   order targets were added);
//! * `/replay/episodes` — schema `opr.StoredEpisode`: 24 bytes `seq u64 | key u64 | key u64`
//!   (native endian) then the episode exactly as it travelled (`opr_proto::traj`, layout version 1);
//! * `/replay/evictions` — JSON `{"seq": s, "target": t}`.
//!
//! **Acknowledged** means: [`EpisodeLog::commit`] returned — the chunk holding the episode is closed
//! and `fdatasync` completed. The server hands every batch it drains (at most 256 episodes) to its
//! log thread, which commits it and only then counts it in `acknowledged_total`. (A sample reply may
//! show an episode a few milliseconds before it is acknowledged.) A SIGKILL can only tear the chunk being written after the last commit;
//! [`recover`] reads every complete record, detects the torn tail, skips and reports it.

use crate::store::{RetentionKey, StoreEvent};
use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum PersistError {
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{path}: mcap: {err}")]
    Mcap { path: PathBuf, err: mcap::McapError },
}

pub const SCHEMA_TEXT: &str = "opr.StoredEpisode: seq u64 | key.0 u64 | key.1 u64 | opr_proto::traj episode message (MsgHeader magic OPR1, layout version 1)";
const RECORD_HEADER: usize = 24;

/// One logged change.
#[derive(Clone, Debug, PartialEq)]
pub enum LogRecord {
    Target(u32),
    Episode { seq: u64, key: RetentionKey, bytes: Vec<u8> },
    Eviction { seq: u64, target: u32 },
}

/// Appends store events to the current segment.
pub struct EpisodeLog {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    sync: File,
    ch_targets: u16,
    ch_episodes: u16,
    ch_evictions: u16,
    sequence: u32,
    uncommitted: usize,
    pub committed_episodes: u64,
    /// Chunks closed in this file: the writer keeps an index entry per chunk in memory until
    /// `finish`, so the server starts a new segment every `replay.segment_chunks` commits.
    pub chunks: u64,
}

fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Segment files of a run's episode folder, in order.
pub fn segments(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "mcap") && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("segment-"))).collect())
        .unwrap_or_default();
    // By number: segment-10000 comes after segment-9999.
    v.sort_by_key(|p| (p.file_stem().and_then(|s| s.to_str()).and_then(|s| s.strip_prefix("segment-")).and_then(|n| n.parse::<u64>().ok()).unwrap_or(u64::MAX), p.clone()));
    v
}

impl EpisodeLog {
    /// Opens a new segment after the existing ones in `dir`.
    pub fn create(dir: &Path) -> Result<Self, PersistError> {
        std::fs::create_dir_all(dir).map_err(|err| PersistError::Io { path: dir.into(), err })?;
        // After the last existing one (older ones may have been collected, so not len() + 1).
        let last = segments(dir)
            .iter()
            .filter_map(|p| p.file_stem()?.to_str()?.strip_prefix("segment-")?.parse::<u64>().ok())
            .max()
            .unwrap_or(0);
        Self::create_file(&dir.join(format!("segment-{:04}.mcap", last + 1)))
    }

    /// Opens a new log file at `path` (which must not exist).
    pub fn create_file(path: &Path) -> Result<Self, PersistError> {
        let path = path.to_path_buf();
        let io = |err| PersistError::Io { path: path.clone(), err };
        let file = std::fs::OpenOptions::new().create_new(true).write(true).open(&path).map_err(io)?;
        let sync = file.try_clone().map_err(io)?;
        let mcap = |err| PersistError::Mcap { path: path.clone(), err };
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .compression_level(1)
            .profile("opr")
            .chunk_size(Some(4 << 20))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(mcap)?;
        let json = writer.add_schema("opr.Json", "jsonschema", br#"{"type":"object"}"#).map_err(mcap)?;
        let ep = writer.add_schema("opr.StoredEpisode", "opr-traj", SCHEMA_TEXT.as_bytes()).map_err(mcap)?;
        let meta = BTreeMap::new();
        let ch_targets = writer.add_channel(json, "/replay/targets", "json", &meta).map_err(mcap)?;
        let ch_episodes = writer.add_channel(ep, "/replay/episodes", "opr-traj-v1", &meta).map_err(mcap)?;
        let ch_evictions = writer.add_channel(json, "/replay/evictions", "json", &meta).map_err(mcap)?;
        let mut log = Self { path, writer, sync, ch_targets, ch_episodes, ch_evictions, sequence: 0, uncommitted: 0, committed_episodes: 0, chunks: 0 };
        log.commit()?;
        Ok(log)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, channel: u16, data: &[u8]) -> Result<(), PersistError> {
        self.sequence = self.sequence.wrapping_add(1);
        let t = now_ns();
        let header = MessageHeader { channel_id: channel, sequence: self.sequence, log_time: t, publish_time: t };
        self.writer.write_to_known_channel(&header, data).map_err(|err| PersistError::Mcap { path: self.path.clone(), err })
    }

    /// Appends one store event; `bytes_of(seq)` gives a stored episode's message bytes.
    pub fn append(&mut self, event: &StoreEvent, bytes: Option<&[u8]>) -> Result<(), PersistError> {
        match *event {
            StoreEvent::TargetAdded(t) => self.write(self.ch_targets, format!("{{\"target\":{t}}}").as_bytes()),
            StoreEvent::Evicted { seq, target } => self.write(self.ch_evictions, format!("{{\"seq\":{seq},\"target\":{target}}}").as_bytes()),
            StoreEvent::Stored { seq, key, .. } => {
                let bytes = bytes.expect("a stored episode has bytes");
                let mut data = Vec::with_capacity(RECORD_HEADER + bytes.len());
                data.extend_from_slice(&seq.to_ne_bytes());
                data.extend_from_slice(&key.0.to_ne_bytes());
                data.extend_from_slice(&key.1.to_ne_bytes());
                data.extend_from_slice(bytes);
                self.uncommitted += 1;
                self.write(self.ch_episodes, &data)
            }
        }
    }

    /// Closes the current chunk and waits for the disk: everything appended so far is acknowledged.
    pub fn commit(&mut self) -> Result<(), PersistError> {
        self.writer.flush().map_err(|err| PersistError::Mcap { path: self.path.clone(), err })?;
        self.sync.sync_data().map_err(|err| PersistError::Io { path: self.path.clone(), err })?;
        self.committed_episodes += self.uncommitted as u64;
        self.uncommitted = 0;
        self.chunks += 1;
        Ok(())
    }

    /// Writes the summary and footer (a clean stop). A killed server leaves a file without them,
    /// which [`recover`] reads all the same.
    pub fn finish(mut self) -> Result<(), PersistError> {
        self.commit()?;
        self.writer.finish().map_err(|err| PersistError::Mcap { path: self.path.clone(), err })?;
        self.sync.sync_data().map_err(|err| PersistError::Io { path: self.path.clone(), err })
    }
}

/// Which segments still hold live episodes, so old ones can be deleted (the log thread's view; it
/// sees every event in order). A segment may go once none of its episodes is stored any more and
/// every older segment has gone; each new segment repeats the targets, so quotas survive deletion.
#[derive(Debug, Default)]
pub struct SegmentTracker {
    /// Live episode → index of the segment it was logged in.
    home: std::collections::HashMap<u64, usize>,
    /// Live episodes per segment, oldest first; `first` is the index of `live[0]`.
    live: std::collections::VecDeque<usize>,
    first: usize,
    paths: std::collections::VecDeque<PathBuf>,
    /// Targets in the order they were added.
    pub targets: Vec<u32>,
}

impl SegmentTracker {
    /// A new segment at `path` becomes the current one.
    pub fn open_segment(&mut self, path: PathBuf) {
        self.live.push_back(0);
        self.paths.push_back(path);
    }

    /// Records an event written to the current segment.
    pub fn note(&mut self, event: &StoreEvent) {
        let current = self.first + self.live.len() - 1;
        match *event {
            StoreEvent::TargetAdded(t) => {
                if !self.targets.contains(&t) {
                    self.targets.push(t);
                }
            }
            StoreEvent::Stored { seq, .. } => {
                self.home.insert(seq, current);
                *self.live.back_mut().expect("a segment is open") += 1;
            }
            StoreEvent::Evicted { seq, .. } => {
                if let Some(s) = self.home.remove(&seq) {
                    self.live[s - self.first] -= 1;
                }
            }
        }
    }

    /// Old segments that hold no live episode (never the current one): delete them, in order.
    pub fn collectable(&mut self) -> Vec<PathBuf> {
        let mut out = Vec::new();
        while self.live.len() > 1 && self.live[0] == 0 {
            self.live.pop_front();
            out.push(self.paths.pop_front().expect("paths follow live"));
            self.first += 1;
        }
        out
    }
}

/// What recovery found in one segment.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SegmentReport {
    pub path: PathBuf,
    pub records: usize,
    pub episodes: usize,
    /// The error at which reading stopped before the end (a torn tail), if any.
    pub torn_tail: Option<String>,
}

/// Reads every complete record of every segment in `dir`, in order. A segment that ends in a torn
/// write yields the records before the tear and reports it; nothing after it in that file is used.
pub fn recover(dir: &Path) -> Result<(Vec<LogRecord>, Vec<SegmentReport>), PersistError> {
    let mut records = Vec::new();
    let mut reports = Vec::new();
    for path in segments(dir) {
        let buf = std::fs::read(&path).map_err(|err| PersistError::Io { path: path.clone(), err })?;
        let mut report = SegmentReport { path: path.clone(), ..Default::default() };
        read_segment(&buf, &mut records, &mut report);
        if let Some(t) = &report.torn_tail {
            tracing::warn!("{}: torn tail skipped after {} records: {t}", path.display(), report.records);
        }
        reports.push(report);
    }
    Ok((records, reports))
}

/// Parses one segment's bytes (never panics on any input; the fuzz target for recovery).
///
/// The record framing (opcode u8, length u64, body) is walked here, every length checked against
/// the bytes that are there, chunks decompressed here into at most their declared (and bounded)
/// size; mcap's `parse_record` reads each record's fields. So a corrupt length can neither run past
/// the buffer nor make anything allocate more than the file could hold.
pub fn read_segment(buf: &[u8], records: &mut Vec<LogRecord>, report: &mut SegmentReport) {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    if buf.len() < MAGIC.len() || &buf[..MAGIC.len()] != MAGIC {
        report.torn_tail = Some("no MCAP magic at the start".into());
        return;
    }
    let mut topics = std::collections::HashMap::new();
    if let Err(e) = walk(&buf[MAGIC.len()..], true, &mut topics, records, report) {
        report.torn_tail = Some(e);
    }
}

/// Walks records in `buf`; `top` is the file level (where chunks and the end magic may appear).
fn walk(buf: &[u8], top: bool, topics: &mut std::collections::HashMap<u16, String>, records: &mut Vec<LogRecord>, report: &mut SegmentReport) -> Result<(), String> {
    use mcap::records::Record;
    const END_MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let mut at = 0;
    while at < buf.len() {
        if top && &buf[at..] == END_MAGIC {
            return Ok(());
        }
        let header = buf.get(at..at + 9).ok_or_else(|| format!("torn record header at byte {at}"))?;
        let op = header[0];
        let len = u64::from_le_bytes(header[1..9].try_into().expect("8 bytes"));
        let body_at = at + 9;
        if len > (buf.len() - body_at) as u64 {
            return Err(format!("record at byte {at} runs past the end ({len} bytes)"));
        }
        let body = &buf[body_at..body_at + len as usize];
        at = body_at + len as usize;
        match mcap::parse_record(op, body).map_err(|e| format!("record at byte {}: {e}", body_at - 9))? {
            Record::Channel(c) => {
                topics.insert(c.id, c.topic);
            }
            Record::Message { header, data } => take_message(topics, header.channel_id, &data, records, report)?,
            Record::Chunk { header, data } if top => {
                if header.uncompressed_size > MAX_CHUNK {
                    return Err(format!("implausible chunk of {} bytes", header.uncompressed_size));
                }
                let plain = match header.compression.as_str() {
                    "" => data.into_owned(),
                    "zstd" => zstd::bulk::decompress(&data, header.uncompressed_size as usize).map_err(|e| format!("chunk does not decompress: {e}"))?,
                    other => return Err(format!("chunk compression {other:?} is not ours")),
                };
                if plain.len() as u64 != header.uncompressed_size {
                    return Err("chunk size differs from its header".into());
                }
                if header.uncompressed_crc != 0 && crc32fast::hash(&plain) != header.uncompressed_crc {
                    return Err("chunk CRC mismatch".into());
                }
                walk(&plain, false, topics, records, report)?;
            }
            Record::DataEnd(_) if top => return Ok(()),
            _ => {}
        }
    }
    Ok(())
}

/// The largest chunk recovery decompresses: ours are 4 MiB; a header claiming more is corrupt.
const MAX_CHUNK: u64 = 256 << 20;

fn take_message(topics: &std::collections::HashMap<u16, String>, channel: u16, data: &[u8], records: &mut Vec<LogRecord>, report: &mut SegmentReport) -> Result<(), String> {
    let topic = topics.get(&channel).ok_or_else(|| format!("message on unknown channel {channel}"))?;
    let rec = match topic.as_str() {
        "/replay/episodes" if data.len() >= RECORD_HEADER => {
            let word = |i: usize| u64::from_ne_bytes(data[i * 8..i * 8 + 8].try_into().expect("8 bytes"));
            report.episodes += 1;
            LogRecord::Episode { seq: word(0), key: (word(1), word(2)), bytes: data[RECORD_HEADER..].to_vec() }
        }
        "/replay/targets" | "/replay/evictions" => {
            let v = serde_json::from_slice::<serde_json::Value>(data).map_err(|_| "a JSON record does not parse".to_string())?;
            match (v["target"].as_u64(), v["seq"].as_u64()) {
                (Some(t), Some(seq)) if t <= u32::MAX as u64 => LogRecord::Eviction { seq, target: t as u32 },
                (Some(t), None) if t <= u32::MAX as u64 => LogRecord::Target(t as u32),
                _ => return Err("a JSON record lacks its fields".into()),
            }
        }
        other => return Err(format!("unexpected record on {other:?}")),
    };
    report.records += 1;
    records.push(rec);
    Ok(())
}

/// Writes the live contents of `store` as one compacted log file (targets in order, then every
/// stored episode), readable by [`recover`] and any MCAP tool.
pub fn export(store: &crate::store::EpisodeStore, path: &Path) -> Result<usize, PersistError> {
    let mut log = EpisodeLog::create_file(path)?;
    let mut n = 0;
    for target in store.target_order() {
        log.append(&StoreEvent::TargetAdded(target), None)?;
    }
    for (t, table) in store.tables.iter().enumerate() {
        for (key, ep) in table.iter_keyed() {
            log.append(&StoreEvent::Stored { seq: ep.seq, key, target: t as u32 }, Some(ep.bytes.as_bytes()))?;
            n += 1;
        }
    }
    log.finish()?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_segment_is_collected_once_its_episodes_are_gone_and_older_ones_went_first() {
        let mut t = SegmentTracker::default();
        let stored = |seq| StoreEvent::Stored { seq, key: (0, 0), target: 0 };
        let evicted = |seq| StoreEvent::Evicted { seq, target: 0 };
        t.open_segment("a".into());
        t.note(&StoreEvent::TargetAdded(0));
        t.note(&stored(1));
        t.note(&stored(2));
        t.open_segment("b".into());
        t.note(&stored(3));
        t.note(&evicted(3)); // b is empty, but a is not: nothing goes
        assert!(t.collectable().is_empty());
        t.note(&evicted(1));
        t.note(&evicted(2));
        t.open_segment("c".into());
        assert_eq!(t.collectable(), vec![PathBuf::from("a"), PathBuf::from("b")]);
        t.note(&evicted(99)); // unknown episodes (stored and evicted in one batch) are ignored
        assert!(t.collectable().is_empty(), "the current segment is never collected");
        assert_eq!(t.targets, vec![0]);
    }
}
