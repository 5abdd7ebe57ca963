//! The episode log: every change to the store, appended to MCAP files in the run folder, so a
//! restarted server rebuilds exactly the tables it had.
//!
//! Files: `<run>/episodes/segment-NNNN.mcap`, a new one per server start and every
//! `replay.segment_chunks` commits (4096), read in order on resume.
//! Channels (zstd chunks):
//! * `/replay/targets` — JSON `{"target": t}` when a target gets a quota (quotas follow from the
//!   order targets were added);
//! * `/replay/episodes` — protobuf `opr.StoredEpisode` ([`crate::episode_record`],
//!   `proto/opr/episode.proto`; the schema record holds its FileDescriptorSet, so any MCAP tool with
//!   a protobuf decoder reads the episodes). Files written before that hold, on channel 2 with
//!   message encoding `opr-traj-v1`, 24 bytes `seq u64 | key u64 | key u64` (native endian) then
//!   the episode exactly as it travelled (`opr_proto::traj`, layout version 1); both are read;
//! * `/replay/evictions` — JSON `{"seq": s, "target": t}`.
//!
//! **Acknowledged** means: [`EpisodeLog::commit`] returned — the chunk holding the episode is closed
//! and `fdatasync` completed. The server hands every batch it drains (at most 256 episodes) to its
//! log thread, which commits it and only then counts it in `acknowledged_total`. (A sample reply may
//! show an episode a few milliseconds before it is acknowledged.) A SIGKILL can only tear the chunk being written after the last commit;
//! [`recover`] reads every complete record, detects the torn tail, skips and reports it. A damaged
//! chunk anywhere else costs only that chunk: recovery resynchronises at the next valid one and
//! reports what was lost ([`DamagedRegion`]).

use crate::store::{RetentionKey, StoreEvent};
use mcap::records::{op, MessageHeader};
use mcap::{Compression, WriteOptions};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum PersistError {
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{path}: mcap: {err}")]
    Mcap { path: PathBuf, err: mcap::McapError },
    #[error("{path}: stored episode {seq} has no bytes to log")]
    MissingBytes { path: PathBuf, seq: u64 },
    #[error("{path}: stored episode {seq} is not an episode message: {reason}")]
    NotAnEpisode { path: PathBuf, seq: u64, reason: opr_proto::reject::Reject },
}

impl PersistError {
    /// An mcap error, unwrapped to the I/O error inside where there is one (so a full disk reads
    /// "No space left on device", not "mcap: I/O error from writing…").
    fn mcap(path: &Path, err: mcap::McapError) -> Self {
        match err {
            mcap::McapError::Io(err) => Self::Io { path: path.into(), err },
            err => Self::Mcap { path: path.into(), err },
        }
    }

    /// The disk is full, over quota or read-only: retrying (restarting the server) cannot help.
    pub fn is_permanent(&self) -> bool {
        match self {
            Self::Io { err, .. } | Self::Mcap { err: mcap::McapError::Io(err), .. } => io_error_is_permanent(err),
            _ => false,
        }
    }
}

/// Whether an I/O error means the disk is full, over quota or read-only.
pub fn io_error_is_permanent(err: &std::io::Error) -> bool {
    use std::io::ErrorKind::{QuotaExceeded, ReadOnlyFilesystem, StorageFull};
    // ENOSPC, EDQUOT, EROFS on Linux (std maps them to the kinds above; the codes catch errors
    // built from a raw code whose kind was lost on the way).
    const LINUX_CODES: [i32; 3] = [28, 122, 30];
    matches!(err.kind(), StorageFull | QuotaExceeded | ReadOnlyFilesystem) || (cfg!(target_os = "linux") && err.raw_os_error().is_some_and(|c| LINUX_CODES.contains(&c)))
}

/// The 24-byte header of an episode record in the first format (`opr-traj-v1`), before the
/// trajectory message.
const V1_RECORD_HEADER: usize = 24;
const V1_ENCODING: &str = "opr-traj-v1";
const PROTOBUF: &str = "protobuf";

const TARGETS_TOPIC: &str = "/replay/targets";
const EPISODES_TOPIC: &str = "/replay/episodes";
const EVICTIONS_TOPIC: &str = "/replay/evictions";
/// Every channel id [`EpisodeLog`] gives or gave its channels, with topic and message encoding.
/// The writer puts Channel records only into a segment's first chunk (and the summary of a
/// finished file), so recovery falls back to these when that chunk is lost. Ids 1–3 are the ones
/// mcap's allocator gave before they were fixed; protobuf episodes got a new id (4) so that a
/// file whose Channel records are lost still says which format its episodes are in.
const OUR_CHANNELS: [(u16, &str, &str); 4] = [(1, TARGETS_TOPIC, "json"), (2, EPISODES_TOPIC, V1_ENCODING), (3, EVICTIONS_TOPIC, "json"), (4, EPISODES_TOPIC, PROTOBUF)];
/// The channels a new file gets: targets, protobuf episodes, evictions.
const WRITTEN_CHANNELS: [usize; 3] = [0, 3, 2];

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
    /// The encoding buffer, kept between episodes.
    record: Vec<u8>,
    /// Chunks closed in this file: the writer keeps an index entry per chunk in memory until
    /// `finish`, so the server starts a new segment every `replay.segment_chunks` commits.
    pub chunks: u64,
}

fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Runs `f` on the episode message `bytes` (the store's own, already validated copy: only its
/// layout is checked); copied first where it is not 8-aligned.
fn episode_view<R>(bytes: &[u8], f: impl FnOnce(&opr_proto::traj::TrajView) -> R) -> Result<R, opr_proto::reject::Reject> {
    use opr_proto::traj::{Expect, TrajKind, TrajView};
    let aligned;
    let bytes = if bytes.as_ptr() as usize % 8 == 0 {
        bytes
    } else {
        aligned = opr_proto::AlignedBuf::from_bytes(bytes);
        aligned.as_bytes()
    };
    let view = TrajView::parse_layout(bytes, &Expect::any())?;
    if view.kind != TrajKind::Episode {
        return Err(opr_proto::reject::Reject::new(opr_proto::reject::RejectReason::BadShape, "a rollout chunk, not an episode"));
    }
    Ok(f(&view))
}

/// Syncs the directory holding `path`, so a name just linked there survives a crash.
fn sync_parent(path: &Path) -> Result<(), PersistError> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    File::open(dir).and_then(|d| d.sync_all()).map_err(|err| io_error(dir, err))
}

fn io_error(path: &Path, err: std::io::Error) -> PersistError {
    PersistError::Io { path: path.into(), err }
}

/// Segment files of a run's episode folder, in order.
pub fn segments(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                // Regular files only (DirEntry::file_type does not follow links): a FIFO would hang
                // recovery and a link to a device would read without end.
                .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "mcap") && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("segment-")))
                .collect()
        })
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
        let next = last.checked_add(1).ok_or_else(|| PersistError::Io { path: dir.into(), err: std::io::Error::other("segment numbers are used up (a segment-18446744073709551615.mcap is there)") })?;
        Self::create_file(&dir.join(format!("segment-{next:04}.mcap")))
    }

    /// Opens a new log file at `path` (which must not exist). Its magic, header, schemas and
    /// channels are written and synced under a temporary name (`<path>.part`) first, and only
    /// then linked to `path`: a process killed in between leaves no segment that is not yet an
    /// MCAP file (an empty one was left before, which recovery reads but no MCAP reader opens),
    /// only a `.part` file that no listing counts and the next start at that name removes. On
    /// failure nothing is left behind: an empty or half-written file would be one more segment
    /// for every failed restart.
    pub fn create_file(path: &Path) -> Result<Self, PersistError> {
        let mut part = path.as_os_str().to_owned();
        part.push(".part");
        let part = PathBuf::from(part);
        match std::fs::remove_file(&part) {
            Ok(()) => tracing::info!("{}: removed, a segment start cut short", part.display()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(err) => return Err(PersistError::Io { path: part, err }),
        }
        let file = std::fs::OpenOptions::new().create_new(true).write(true).open(&part).map_err(|err| io_error(&part, err))?;
        let mut linked = false;
        let started = Self::start_file(path, file).and_then(|log| {
            // A hard link, not a rename: it fails where `path` exists instead of replacing it.
            std::fs::hard_link(&part, path).map_err(|err| io_error(path, err))?;
            linked = true;
            std::fs::remove_file(&part).map_err(|err| io_error(&part, err))?;
            sync_parent(path)?;
            Ok(log)
        });
        started.inspect_err(|_| {
            // What this call created, and only that (never a `path` that was there before).
            for p in [part.as_path()].into_iter().chain(linked.then_some(path)) {
                match std::fs::remove_file(p) {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => tracing::warn!("{}: cannot remove the segment that failed to start: {e}", p.display()),
                    _ => {}
                }
            }
        })
    }

    fn start_file(path: &Path, file: File) -> Result<Self, PersistError> {
        let sync = file.try_clone().map_err(|err| PersistError::Io { path: path.into(), err })?;
        let mcap = |err| PersistError::mcap(path, err);
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .compression_level(1)
            .profile("opr")
            .chunk_size(Some(4 << 20))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(mcap)?;
        let json = writer.add_schema("opr.Json", "jsonschema", br#"{"type":"object"}"#).map_err(mcap)?;
        let ep = writer.add_schema(crate::episode_record::SCHEMA_NAME, PROTOBUF, crate::episode_record::DESCRIPTOR_SET).map_err(mcap)?;
        let meta = BTreeMap::new();
        let mut ids = [0u16; 3];
        for (id, i) in ids.iter_mut().zip(WRITTEN_CHANNELS) {
            let (channel, topic, encoding) = OUR_CHANNELS[i];
            let schema = if encoding == PROTOBUF { ep } else { json };
            *id = writer.add_channel_with_id(channel, schema, topic, encoding, &meta).map_err(mcap)?;
        }
        let [ch_targets, ch_episodes, ch_evictions] = ids;
        let mut log = Self { path: path.into(), writer, sync, ch_targets, ch_episodes, ch_evictions, sequence: 0, uncommitted: 0, committed_episodes: 0, chunks: 0, record: Vec::new() };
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
        self.writer.write_to_known_channel(&header, data).map_err(|err| PersistError::mcap(&self.path, err))
    }

    /// Appends one store event; a `Stored` event needs the episode's message bytes.
    pub fn append(&mut self, event: &StoreEvent, bytes: Option<&[u8]>) -> Result<(), PersistError> {
        match *event {
            StoreEvent::TargetAdded(t) => self.write(self.ch_targets, format!("{{\"target\":{t}}}").as_bytes()),
            StoreEvent::Evicted { seq, target } => self.write(self.ch_evictions, format!("{{\"seq\":{seq},\"target\":{target}}}").as_bytes()),
            StoreEvent::Stored { seq, key, .. } => {
                let bytes = bytes.ok_or_else(|| PersistError::MissingBytes { path: self.path.clone(), seq })?;
                let mut record = std::mem::take(&mut self.record);
                record.clear();
                let encoded = episode_view(bytes, |view| crate::episode_record::encode(seq, key, view, &mut record));
                let written = match encoded {
                    Ok(()) => self.write(self.ch_episodes, &record),
                    Err(reason) => Err(PersistError::NotAnEpisode { path: self.path.clone(), seq, reason }),
                };
                self.record = record;
                self.uncommitted += written.is_ok() as usize;
                written
            }
        }
    }

    /// Closes the current chunk and waits for the disk: everything appended so far is acknowledged.
    pub fn commit(&mut self) -> Result<(), PersistError> {
        self.writer.flush().map_err(|err| PersistError::mcap(&self.path, err))?;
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
        self.writer.finish().map_err(|err| PersistError::mcap(&self.path, err))?;
        self.sync.sync_data().map_err(|err| PersistError::Io { path: self.path.clone(), err })
    }
}

/// Which segments still hold live episodes, so old ones can be deleted (the log thread's view; it
/// sees every event in order). A segment may go once none of its episodes is stored any more and
/// every older segment has gone; each new segment repeats the targets, so quotas survive deletion.
#[derive(Debug, Default)]
pub struct SegmentTracker {
    /// Live episode → index of the segment it was logged in.
    home: HashMap<u64, usize>,
    /// Live episodes per segment, oldest first; `first` is the index of `live[0]`.
    live: std::collections::VecDeque<usize>,
    first: usize,
    paths: std::collections::VecDeque<PathBuf>,
    /// Targets in the order they were added.
    pub targets: Vec<u32>,
    /// Logged episodes this run cannot serve, written again into each new segment.
    pub carried: Vec<CarriedEpisode>,
}

/// A logged episode the store left out, kept in the log as it was logged.
#[derive(Clone, Debug, PartialEq)]
pub struct CarriedEpisode {
    pub seq: u64,
    pub key: crate::store::RetentionKey,
    pub bytes: Vec<u8>,
}

impl SegmentTracker {
    /// The tracker of a recovered log: each live episode of `store` (rebuilt from `records`) is
    /// homed in the segment its Stored record came from, so segments whose episodes are all gone
    /// (evicted before a restart, or lost to damage) can be collected. Each episode the restore
    /// left out (`skipped`: another world's, or values this build refuses) is carried: every new
    /// segment logs it again after the targets, so the log keeps it (a resume with the run's own
    /// world, or a build that accepts it, gets it back) while the old segments still go. One this
    /// build cannot write again (a layout it does not read) keeps its segment instead.
    pub fn rebuild(reports: &[SegmentReport], records: &[LogRecord], store: &crate::store::EpisodeStore, skipped: &[crate::store::SkippedEpisode]) -> Self {
        let mut live: HashSet<u64> = store.tables.iter().flat_map(|t| t.iter_keyed().map(|(_, e)| e.seq)).collect();
        let evicted_after: HashMap<u64, usize> = records.iter().enumerate().filter_map(|(i, r)| if let LogRecord::Eviction { seq, .. } = r { Some((*seq, i)) } else { None }).collect();
        let mut carried = Vec::new();
        for s in skipped {
            // A number also live is another episode's (a log that reused numbers); one evicted
            // after it was logged is gone.
            let Some(LogRecord::Episode { seq, key, bytes }) = records.get(s.record) else { continue };
            if live.contains(seq) || evicted_after.get(seq).is_some_and(|&e| e > s.record) {
                continue;
            }
            if episode_view(bytes, |_| ()).is_ok() {
                carried.push(CarriedEpisode { seq: *seq, key: *key, bytes: bytes.clone() });
            } else {
                live.insert(*seq);
            }
        }
        let mut tracker = Self { targets: store.target_order(), carried, ..Self::default() };
        for report in reports {
            tracker.open_segment(report.path.clone());
            let current = tracker.first + tracker.live.len() - 1;
            for record in records.get(report.record_range()).unwrap_or_default() {
                if let LogRecord::Episode { seq, .. } = record {
                    if live.contains(seq) {
                        tracker.home_in(*seq, current);
                    }
                }
            }
        }
        tracker
    }

    fn home_in(&mut self, seq: u64, segment: usize) {
        if let Some(n) = self.home.insert(seq, segment).and_then(|old| self.slot(old)) {
            *n -= 1;
        }
        if let Some(n) = self.slot(segment) {
            *n += 1;
        }
    }

    fn slot(&mut self, segment: usize) -> Option<&mut usize> {
        self.live.get_mut(segment.checked_sub(self.first)?)
    }

    /// A new segment at `path` becomes the current one.
    pub fn open_segment(&mut self, path: PathBuf) {
        self.live.push_back(0);
        self.paths.push_back(path);
    }

    /// Records an event written to the current segment (one must be open).
    pub fn note(&mut self, event: &StoreEvent) {
        match *event {
            StoreEvent::TargetAdded(t) => {
                if !self.targets.contains(&t) {
                    self.targets.push(t);
                }
            }
            StoreEvent::Stored { seq, .. } => {
                if !self.live.is_empty() {
                    self.home_in(seq, self.first + self.live.len() - 1);
                }
            }
            StoreEvent::Evicted { seq, .. } => {
                if let Some(n) = self.home.remove(&seq).and_then(|s| self.slot(s)) {
                    *n -= 1;
                }
            }
        }
    }

    /// Old segments that hold no live episode (never the current one): delete them, in order.
    pub fn collectable(&mut self) -> Vec<PathBuf> {
        let mut out = Vec::new();
        while self.live.len() > 1 && self.live[0] == 0 {
            let Some(path) = self.paths.pop_front() else { break };
            self.live.pop_front();
            out.push(path);
            self.first += 1;
        }
        out
    }

    /// Segments tracked (the current one included).
    pub fn segments(&self) -> usize {
        self.live.len()
    }
}

/// A stretch of a segment that could not be read, other than a torn tail.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct DamagedRegion {
    /// Where it starts in the file and its length (a lost chunk's whole record where that is known).
    pub offset: u64,
    pub len: u64,
    pub error: String,
    /// Log records and episodes it held, from the file's indexes; `None` where they do not tell.
    pub records_lost: Option<usize>,
    pub episodes_lost: Option<usize>,
}

impl DamagedRegion {
    /// Whether records were (or may have been) lost: damage to an index or to the header loses none.
    pub fn loses_records(&self) -> bool {
        self.records_lost != Some(0)
    }
}

impl std::fmt::Display for DamagedRegion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let count = |n: Option<usize>| n.map_or_else(|| "an unknown number of".to_string(), |n| n.to_string());
        write!(f, "bytes {}..{} ({} bytes) skipped: {}; {} records lost ({} episodes)", self.offset, self.offset + self.len, self.len, self.error, count(self.records_lost), count(self.episodes_lost))
    }
}

/// What recovery found in one segment.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SegmentReport {
    pub path: PathBuf,
    /// Where this segment's records start in what [`recover`] returns ([`Self::record_range`]).
    pub first_record: usize,
    pub records: usize,
    pub episodes: usize,
    /// Of `episodes`, those an older segment still on disk logged too (the copies each new segment
    /// carries of logged episodes this run cannot serve, [`SegmentTracker::carried`]), so that the
    /// segments' `episodes − carried` add up to the distinct episodes on disk.
    pub carried: usize,
    /// The last record was cut short (a write the server did not finish), if so: why.
    pub torn_tail: Option<String>,
    /// Damage anywhere else: each skipped stretch and what it held.
    pub damaged: Vec<DamagedRegion>,
    /// The file's summary (chunk index, channels) was intact and guided the reading.
    pub indexed: bool,
}

impl SegmentReport {
    /// This segment's records in what [`recover`] returns.
    pub fn record_range(&self) -> std::ops::Range<usize> {
        self.first_record..self.first_record + self.records
    }

    /// Whether damage (not a torn tail) lost records, or may have.
    pub fn lost_records(&self) -> bool {
        self.damaged.iter().any(DamagedRegion::loses_records)
    }
}

/// Reads every intact record of every segment in `dir`, in order. A segment that ends in a torn
/// write yields the records before the tear; a damaged chunk costs only that chunk. Both are
/// reported per segment (and logged).
pub fn recover(dir: &Path) -> Result<(Vec<LogRecord>, Vec<SegmentReport>), PersistError> {
    let mut records = Vec::new();
    let mut reports = Vec::new();
    // Episode numbers logged by the segments read so far.
    let mut logged = HashSet::new();
    for path in segments(dir) {
        let buf = std::fs::read(&path).map_err(|err| PersistError::Io { path: path.clone(), err })?;
        let mut report = SegmentReport { path: path.clone(), ..Default::default() };
        read_segment(&buf, &mut records, &mut report);
        let seqs: Vec<u64> = records[report.record_range()].iter().filter_map(|r| if let LogRecord::Episode { seq, .. } = r { Some(*seq) } else { None }).collect();
        report.carried = seqs.iter().filter(|s| logged.contains(*s)).count();
        logged.extend(seqs);
        if let Some(t) = &report.torn_tail {
            tracing::warn!("{}: torn tail skipped after {} records: {t}", path.display(), report.records);
        }
        for d in &report.damaged {
            tracing::warn!("{}: {d}", path.display());
        }
        reports.push(report);
    }
    Ok((records, reports))
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const ZSTD_MAGIC: [u8; 4] = [0x28, 0xb5, 0x2f, 0xfd];
/// The largest chunk recovery decompresses: ours are 4 MiB; a header claiming more is corrupt.
const MAX_CHUNK: u64 = 256 << 20;

/// Parses one segment's bytes (never panics on any input; the fuzz target for recovery).
///
/// The record framing (opcode u8, length u64, body) is walked here, every length checked against
/// the bytes that are there, chunks decompressed here into at most their declared (and bounded)
/// size, growing only as far as the data really decompresses; mcap's `parse_record` reads the
/// fields of the records inside chunks. So a corrupt length can neither run past the buffer nor
/// make anything allocate more than the file could hold.
///
/// Where a record fails (bad length, CRC, compression or contents), reading goes on at the next
/// chunk: the summary's chunk index says where it starts if the file was finished and its
/// summary checks out, else the bytes are searched for the next complete chunk whose contents
/// decompress and match their CRC. What the skipped stretch held comes from the MessageIndex
/// records the writer puts after each chunk (or the chunk index's pointers to them).
pub fn read_segment(buf: &[u8], records: &mut Vec<LogRecord>, report: &mut SegmentReport) {
    report.first_record = records.len();
    if buf.len() < MAGIC.len() {
        if MAGIC.starts_with(buf) {
            report.torn_tail = Some(if buf.is_empty() { "the file is empty" } else { "the file ends inside the MCAP magic" }.into());
        } else {
            report.damaged.push(DamagedRegion { offset: 0, len: buf.len() as u64, error: "not an MCAP file".into(), records_lost: None, episodes_lost: None });
        }
        return;
    }
    let mut reader = Reader::new(buf, read_summary(buf));
    if buf[..MAGIC.len()] != *MAGIC {
        reader.regions.push(Region { offset: 0, end: MAGIC.len(), error: "no MCAP magic at the start".into(), lost: Lost::Known(BTreeMap::new()) });
    }
    reader.walk(records, report);
    reader.finish(report);
}

/// Why a record could not be read: `Cut` when it runs past the end of what there is.
enum Fault {
    Cut(String),
    Bad(String),
}

/// The record at `at`: its opcode and body, if its header and body end by `end`.
fn frame(buf: &[u8], at: usize, end: usize) -> Option<(u8, std::ops::Range<usize>)> {
    let end = end.min(buf.len());
    let body = at.checked_add(9).filter(|&b| b <= end)?;
    let len = usize::try_from(u64_at(buf, at + 1)?).ok().filter(|&len| len <= end - body)?;
    Some((buf[at], body..body + len))
}

/// Whether a record that runs past the end of the file can be a write cut short there: its
/// opcode is one the writer puts in the data section, and the sizes inside it that made it to
/// the file agree with its length field. Else a damaged length (or opcode) makes it look cut, and
/// that is damage, with what it held lost, not a torn tail.
fn cut_plausible(buf: &[u8], at: usize) -> bool {
    let opcode = buf[at];
    let Some(len) = u64_at(buf, at + 1) else {
        return matches!(opcode, op::CHUNK | op::MESSAGE_INDEX | op::DATA_END) || (opcode == op::HEADER && at == MAGIC.len());
    };
    let body = at + 9;
    match opcode {
        op::CHUNK => {
            // Start and end time, uncompressed size, CRC, then the compression name and the
            // compressed size: the record's length is those 40 bytes, the name and the data.
            // The writer streams a chunk after a placeholder header (sizes all ones) and patches
            // it when the chunk closes: a kill before that leaves the placeholder.
            let Some(name_len) = u32_at(buf, body + 28) else { return true };
            let agrees = |data: u64| if len == u64::MAX { data == u64::MAX } else { (40 + name_len as u64).checked_add(data) == Some(len) };
            name_len <= 16 && u64_at(buf, body + 32 + name_len as usize).is_none_or(agrees)
        }
        op::MESSAGE_INDEX => u32_at(buf, body + 2).is_none_or(|bytes| bytes as u64 + 6 == len),
        op::DATA_END => len == 4,
        op::HEADER => at == MAGIC.len(),
        _ => false,
    }
}

/// Why [`frame`] found no record at `at`.
fn cut_short(buf: &[u8], at: usize, end: usize) -> String {
    match u64_at(buf, at + 1).filter(|_| at + 9 <= end.min(buf.len())) {
        Some(len) => format!("record at byte {at} runs past the end ({len} bytes)"),
        None => format!("record header cut short at byte {at}"),
    }
}

fn u64_at(buf: &[u8], at: usize) -> Option<u64> {
    buf.get(at..at.checked_add(8)?).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes)
}

fn u32_at(buf: &[u8], at: usize) -> Option<u32> {
    buf.get(at..at.checked_add(4)?).and_then(|b| b.try_into().ok()).map(u32::from_le_bytes)
}

/// A MessageIndex record's channel and message count, if its body is exactly one.
fn message_index(body: &[u8]) -> Option<(u16, usize)> {
    let channel = u16::from_le_bytes(body.get(..2)?.try_into().ok()?);
    let bytes = u32_at(body, 2)? as usize;
    (bytes.checked_add(6) == Some(body.len()) && bytes.is_multiple_of(16)).then_some((channel, bytes / 16))
}

/// A Header record's body is two length-prefixed strings and nothing else.
fn header_ok(body: &[u8]) -> bool {
    let Some(library_at) = u32_at(body, 0).and_then(|profile| (profile as usize).checked_add(4)) else { return false };
    u32_at(body, library_at).is_some_and(|library| (library as usize).checked_add(library_at + 4) == Some(body.len()))
}

struct ChunkHead<'a> {
    /// The first and last log time of the chunk's messages ((0, 0) when it has none).
    message_times: (u64, u64),
    uncompressed_size: u64,
    uncompressed_crc: u32,
    compression: &'a [u8],
    data: &'a [u8],
}

impl<'a> ChunkHead<'a> {
    fn parse(body: &'a [u8]) -> Result<Self, String> {
        let bad = || "chunk header does not parse".to_string();
        let clen = u32_at(body, 28).ok_or_else(bad)? as usize;
        let size_at = clen.checked_add(32).ok_or_else(bad)?;
        let compression = body.get(32..size_at).ok_or_else(bad)?;
        let compressed = u64_at(body, size_at).ok_or_else(bad)?;
        let data = &body[size_at + 8..];
        if data.len() as u64 != compressed {
            return Err("chunk record length differs from its header".into());
        }
        let message_times = (u64_at(body, 0).ok_or_else(bad)?, u64_at(body, 8).ok_or_else(bad)?);
        Ok(Self { message_times, uncompressed_size: u64_at(body, 16).ok_or_else(bad)?, uncompressed_crc: u32_at(body, 24).ok_or_else(bad)?, compression, data })
    }
}

/// Where a chunk whose body starts at `body` ends by its header's own sizes (independent of the
/// record's length field).
fn chunk_end_by_header(buf: &[u8], body: usize) -> Option<usize> {
    let clen = u32_at(buf, body.checked_add(28)?)? as usize;
    let compressed = usize::try_from(u64_at(buf, body.checked_add(32)?.checked_add(clen)?)?).ok()?;
    body.checked_add(40)?.checked_add(clen)?.checked_add(compressed).filter(|&e| e <= buf.len())
}

/// A chunk's records, decompressed and checked against its CRC.
fn decode_chunk(body: &[u8]) -> Result<Vec<u8>, String> {
    let head = ChunkHead::parse(body)?;
    if head.uncompressed_size > MAX_CHUNK {
        return Err(format!("implausible chunk of {} bytes", head.uncompressed_size));
    }
    let plain = match head.compression {
        b"" => head.data.to_vec(),
        b"zstd" => unzstd(head.data, head.uncompressed_size)?,
        other => return Err(format!("chunk compression {:?} is not ours", String::from_utf8_lossy(other))),
    };
    if plain.len() as u64 != head.uncompressed_size {
        return Err("chunk size differs from its header".into());
    }
    if head.uncompressed_crc != 0 && crc32fast::hash(&plain) != head.uncompressed_crc {
        return Err("chunk CRC mismatch".into());
    }
    Ok(plain)
}

thread_local! {
    /// One decompression context per thread: creating one costs more than decoding a small chunk.
    static ZSTD_CONTEXT: std::cell::RefCell<Option<zstd::zstd_safe::DCtx<'static>>> = const { std::cell::RefCell::new(None) };
}

/// Decompresses at most `size + 1` bytes; the buffer grows with what really comes out, so a
/// header that lies about the size cannot make it allocate more.
fn unzstd(data: &[u8], size: u64) -> Result<Vec<u8>, String> {
    use std::io::Read;
    if !data.starts_with(&ZSTD_MAGIC) {
        return Err("chunk does not decompress: no zstd frame".into());
    }
    let failed = |e: &dyn std::fmt::Display| format!("chunk does not decompress: {e}");
    ZSTD_CONTEXT
        .try_with(|cell| {
            let mut slot = cell.try_borrow_mut().map_err(|e| failed(&e))?;
            if slot.is_none() {
                *slot = Some(zstd::zstd_safe::DCtx::try_create().ok_or_else(|| failed(&"no zstd context"))?);
            }
            let context = slot.as_mut().ok_or_else(|| failed(&"no zstd context"))?;
            let mut plain = Vec::with_capacity((size as usize).min(data.len().saturating_mul(8)));
            zstd::stream::read::Decoder::with_context(data, context).take(size + 1).read_to_end(&mut plain).map_err(|e| failed(&e))?;
            Ok(plain)
        })
        .map_err(|e| failed(&e))?
}

/// Whether a complete chunk starts at `at` (before `end`) whose contents decompress and match a
/// CRC: a place to resume reading after damage.
fn valid_chunk_at(buf: &[u8], at: usize, end: usize) -> bool {
    match frame(buf, at, end) {
        Some((op::CHUNK, body)) => ChunkHead::parse(&buf[body.clone()]).is_ok_and(|h| h.uncompressed_crc != 0) && decode_chunk(&buf[body]).is_ok(),
        _ => false,
    }
}

/// The first valid chunk at or after `from`.
fn find_chunk(buf: &[u8], from: usize, end: usize) -> Option<usize> {
    let end = end.min(buf.len());
    let mut at = from;
    while end.checked_sub(at).is_some_and(|n| n >= 9) {
        at += buf[at..end - 8].iter().position(|&b| b == op::CHUNK)?;
        if valid_chunk_at(buf, at, end) {
            return Some(at);
        }
        at += 1;
    }
    None
}

/// The start of a run of MessageIndex records in `from..stop` that ends exactly at `stop` (the
/// index of the chunk before them).
fn index_run(buf: &[u8], from: usize, stop: usize) -> Option<usize> {
    let reaches = |mut at: usize| {
        while at < stop {
            match frame(buf, at, stop) {
                Some((op::MESSAGE_INDEX, body)) if message_index(&buf[body.clone()]).is_some() => at = body.end,
                _ => return false,
            }
        }
        true
    };
    (from..stop).find(|&at| buf[at] == op::MESSAGE_INDEX && reaches(at))
}

struct IndexedChunk {
    start: usize,
    len: usize,
    /// Channel → offset of the chunk's MessageIndex record for it.
    message_indexes: BTreeMap<u16, usize>,
}

/// A finished file's summary section, used only when its CRC checks out.
struct Summary {
    start: usize,
    chunks: Vec<IndexedChunk>,
    channels: HashMap<u16, ChannelInfo>,
}

/// A channel's topic and message encoding, as its Channel record gives them.
#[derive(Clone, Debug)]
struct ChannelInfo {
    topic: String,
    encoding: String,
}

impl From<mcap::records::Channel> for ChannelInfo {
    fn from(c: mcap::records::Channel) -> Self {
        Self { topic: c.topic, encoding: c.message_encoding }
    }
}

/// The Footer record: opcode, length 20, summary start, summary offset start, CRC.
const FOOTER_RECORD: usize = 9 + 20;

/// Where the Footer record starts, if `buf` ends in one and the magic.
fn footer_at(buf: &[u8]) -> Option<usize> {
    let footer_at = buf.len().checked_sub(MAGIC.len() + FOOTER_RECORD)?;
    (footer_at >= MAGIC.len() && buf[buf.len() - MAGIC.len()..] == *MAGIC && buf[footer_at] == op::FOOTER && u64_at(buf, footer_at + 1)? == 20).then_some(footer_at)
}

fn read_summary(buf: &[u8]) -> Option<Summary> {
    use mcap::records::Record;
    let footer_at = footer_at(buf)?;
    let fields = footer_at + 9;
    let start = usize::try_from(u64_at(buf, fields)?).ok()?;
    let crc = u32_at(buf, fields + 16)?;
    // The CRC covers the summary and the footer up to the CRC field.
    if start < MAGIC.len() || start > footer_at || crc == 0 || crc32fast::hash(&buf[start..fields + 16]) != crc {
        return None;
    }
    let mut summary = Summary { start, chunks: Vec::new(), channels: HashMap::new() };
    let mut at = start;
    while at < footer_at {
        let (opcode, body) = frame(buf, at, footer_at)?;
        match opcode {
            op::CHANNEL => match mcap::parse_record(opcode, &buf[body.clone()]).ok()? {
                Record::Channel(c) => {
                    summary.channels.insert(c.id, c.into());
                }
                _ => return None,
            },
            op::CHUNK_INDEX => match mcap::parse_record(opcode, &buf[body.clone()]).ok()? {
                Record::ChunkIndex(c) => summary.chunks.push(IndexedChunk {
                    start: usize::try_from(c.chunk_start_offset).ok()?,
                    len: usize::try_from(c.chunk_length).ok()?,
                    message_indexes: c.message_index_offsets.into_iter().map(|(ch, off)| Some((ch, usize::try_from(off).ok()?))).collect::<Option<_>>()?,
                }),
                _ => return None,
            },
            _ => {}
        }
        at = body.end;
    }
    // In order, apart, inside the data section: else the index is not ours to trust.
    let mut prev_end = MAGIC.len();
    for c in &summary.chunks {
        let end = c.start.checked_add(c.len)?;
        if c.start < prev_end || c.len < 9 || end > start {
            return None;
        }
        prev_end = end;
    }
    Some(summary)
}

/// What a skipped stretch held.
enum Lost {
    /// Messages per channel id.
    Known(BTreeMap<u16, usize>),
    /// A chunk with no MessageIndex after it: it held no messages if the writer indexes chunks
    /// (it does if any other chunk in the file has an index).
    Unindexed,
    Unknown,
}

impl Lost {
    fn plus(self, other: Lost) -> Lost {
        match (self, other) {
            (Lost::Known(mut a), Lost::Known(b)) => {
                for (ch, n) in b {
                    *a.entry(ch).or_default() += n;
                }
                Lost::Known(a)
            }
            _ => Lost::Unknown,
        }
    }
}

struct Region {
    offset: usize,
    end: usize,
    error: String,
    lost: Lost,
}

struct Reader<'a> {
    buf: &'a [u8],
    /// Where the data section's records end: the summary's start, or the end of the file.
    end: usize,
    summary: Option<Summary>,
    channels: HashMap<u16, ChannelInfo>,
    /// Starts of the chunks read.
    chunks_read: HashSet<usize>,
    regions: Vec<Region>,
    /// A lost chunk (index into `regions`) whose MessageIndex records are being counted.
    pending: Option<usize>,
    /// The messages of the chunk just read, to check the MessageIndex records after it against.
    last_chunk: Option<ChunkMessages>,
    saw_message_index: bool,
    torn: Option<String>,
}

/// Where each message of a chunk starts in its decompressed records, its channel and log time.
#[derive(Default)]
struct ChunkMessages {
    at: HashMap<u64, (u16, u64)>,
    per_channel: HashMap<u16, usize>,
    times: Option<(u64, u64)>,
}

impl ChunkMessages {
    fn add(&mut self, offset: usize, channel: u16, log_time: u64) {
        self.at.insert(offset as u64, (channel, log_time));
        *self.per_channel.entry(channel).or_default() += 1;
        self.times = Some(self.times.map_or((log_time, log_time), |(a, b)| (a.min(log_time), b.max(log_time))));
    }

    /// Whether a MessageIndex body lists exactly this chunk's messages of its channel.
    fn indexed_by(&self, body: &[u8], channel: u16, n: usize) -> bool {
        let entry = |i: usize| Some((u64_at(body, 6 + 16 * i)?, u64_at(body, 14 + 16 * i)?));
        self.per_channel.get(&channel).copied().unwrap_or(0) == n
            && (0..n).all(|i| entry(i).is_some_and(|(time, offset)| self.at.get(&offset) == Some(&(channel, time))))
    }
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8], summary: Option<Summary>) -> Self {
        let channels = summary.as_ref().map(|s| s.channels.clone()).unwrap_or_default();
        let end = summary.as_ref().map_or(buf.len(), |s| s.start);
        Self { buf, end, summary, channels, chunks_read: HashSet::new(), regions: Vec::new(), pending: None, last_chunk: None, saw_message_index: false, torn: None }
    }

    fn walk(&mut self, records: &mut Vec<LogRecord>, report: &mut SegmentReport) {
        let buf = self.buf;
        let mut at = MAGIC.len();
        let mut data_end = None;
        while at < self.end {
            let step = match frame(buf, at, self.end) {
                None => Err(Fault::Cut(cut_short(buf, at, self.end))),
                Some((opcode, body)) => match self.record(at, opcode, &buf[body.clone()], records, report) {
                    Ok(ended) => Ok((ended, body.end)),
                    Err(e) => Err(Fault::Bad(e)),
                },
            };
            match step {
                Ok((true, next)) => {
                    data_end = Some(next);
                    break;
                }
                Ok((false, next)) => at = next,
                Err(fault) => at = self.reframed_chunk(at, records, report).unwrap_or_else(|| self.damaged(at, fault)),
            }
        }
        self.settle_pending(true);
        if let (Some(after), None) = (data_end, &self.summary) {
            self.check_trailer(after);
        }
    }

    /// Reads one top-level record of the data section; `Ok(true)` at its end (DataEnd).
    fn record(&mut self, at: usize, opcode: u8, body: &[u8], records: &mut Vec<LogRecord>, report: &mut SegmentReport) -> Result<bool, String> {
        match opcode {
            op::MESSAGE_INDEX => {
                let (channel, n) = message_index(body).ok_or("a MessageIndex record does not parse")?;
                self.saw_message_index = true;
                // An index that points elsewhere than its chunk's messages misleads any reader
                // that seeks by it, though no record is lost.
                if self.last_chunk.as_ref().is_some_and(|c| !c.indexed_by(body, channel, n)) {
                    self.damage_without_loss(at, at + 9 + body.len(), format!("the MessageIndex record of channel {channel} does not match its chunk"));
                }
                if let Some(Region { lost: Lost::Known(counts), .. }) = self.pending.and_then(|i| self.regions.get_mut(i)) {
                    *counts.entry(channel).or_default() += n;
                }
                Ok(false)
            }
            op::CHUNK => {
                self.settle_pending(true);
                self.last_chunk = None;
                let plain = decode_chunk(body)?;
                let mut chunk = Vec::new();
                let messages = self.chunk_records(&plain, &mut chunk)?;
                if ChunkHead::parse(body).map(|h| h.message_times).ok() != Some(messages.times.unwrap_or((0, 0))) {
                    self.damage_without_loss(at, at + 9 + 16, "the chunk header's time range does not match its messages".into());
                }
                self.last_chunk = Some(messages);
                report.records += chunk.len();
                report.episodes += chunk.iter().filter(|r| matches!(r, LogRecord::Episode { .. })).count();
                records.extend(chunk);
                self.chunks_read.insert(at);
                Ok(false)
            }
            op::HEADER if at == MAGIC.len() => header_ok(body).then_some(false).ok_or_else(|| "the Header record does not parse".into()),
            op::DATA_END => {
                self.settle_pending(true);
                let crc = u32_at(body, 0).filter(|_| body.len() == 4).ok_or("the DataEnd record does not parse")?;
                // Damage the checks above cannot see (in a Header's strings, say) still shows here.
                if crc != 0 && self.regions.is_empty() && crc32fast::hash(&self.buf[..at]) != crc {
                    self.damage_without_loss(0, at, "the data section CRC does not match, though every chunk checked out".into());
                }
                Ok(true)
            }
            other => Err(format!("unexpected record (opcode {other:#04x}) in the data section")),
        }
    }

    /// A chunk whose record length alone is damaged: its header's own sizes still frame it up to
    /// the next record, and its contents check out by their CRC. Reads it, notes the damage (no
    /// record lost) and returns where to go on.
    fn reframed_chunk(&mut self, at: usize, records: &mut Vec<LogRecord>, report: &mut SegmentReport) -> Option<usize> {
        let buf = self.buf;
        if buf[at] != op::CHUNK {
            return None;
        }
        let end = chunk_end_by_header(buf, at + 9).filter(|&e| e <= self.end && self.boundary(e))?;
        if frame(buf, at, self.end).is_some_and(|(_, body)| body.end == end) {
            return None; // the length is right: the damage is inside
        }
        self.record(at, op::CHUNK, &buf[at + 9..end], records, report).ok()?;
        self.damage_without_loss(at, at + 9, "the chunk's record length is damaged; its contents were read by its header's sizes".into());
        Some(end)
    }

    /// Damage at `at..end` that cost no record.
    fn damage_without_loss(&mut self, at: usize, end: usize, error: String) {
        self.regions.push(Region { offset: at, end, error, lost: Lost::Known(BTreeMap::new()) });
    }

    /// The records of a decompressed chunk (all or nothing) and where its messages are.
    fn chunk_records(&mut self, plain: &[u8], out: &mut Vec<LogRecord>) -> Result<ChunkMessages, String> {
        use mcap::records::Record;
        let mut messages = ChunkMessages::default();
        let mut at = 0;
        while at < plain.len() {
            let (opcode, body) = frame(plain, at, plain.len()).ok_or("a record runs past the end of its chunk")?;
            match mcap::parse_record(opcode, &plain[body.clone()]).map_err(|e| format!("a record in the chunk does not parse: {e}"))? {
                Record::Channel(c) => {
                    self.channels.insert(c.id, c.into());
                }
                Record::Schema { .. } => {}
                Record::Message { header, data } => {
                    messages.add(at, header.channel_id, header.log_time);
                    out.push(self.message(header.channel_id, &data)?);
                }
                _ => return Err(format!("unexpected record (opcode {opcode:#04x}) in a chunk")),
            }
            at = body.end;
        }
        Ok(messages)
    }

    /// A channel's topic and message encoding: from its Channel record, else from our fixed ids.
    fn channel(&self, channel: u16) -> Option<(&str, &str)> {
        match self.channels.get(&channel) {
            Some(c) => Some((c.topic.as_str(), c.encoding.as_str())),
            None => OUR_CHANNELS.iter().find(|(id, ..)| *id == channel).map(|&(_, t, e)| (t, e)),
        }
    }

    fn topic(&self, channel: u16) -> Option<&str> {
        self.channel(channel).map(|(topic, _)| topic)
    }

    fn message(&self, channel: u16, data: &[u8]) -> Result<LogRecord, String> {
        match self.channel(channel) {
            Some((EPISODES_TOPIC, PROTOBUF)) => {
                let e = crate::episode_record::decode(data).map_err(|e| e.to_string())?;
                Ok(LogRecord::Episode { seq: e.seq, key: e.key, bytes: e.message.as_bytes().to_vec() })
            }
            Some((EPISODES_TOPIC, V1_ENCODING)) => {
                if data.len() < V1_RECORD_HEADER {
                    return Err("an episode record is shorter than its 24-byte header".into());
                }
                let word = |i: usize| u64::from_ne_bytes(std::array::from_fn(|k| data[i * 8 + k]));
                Ok(LogRecord::Episode { seq: word(0), key: (word(1), word(2)), bytes: data[V1_RECORD_HEADER..].to_vec() })
            }
            Some((EPISODES_TOPIC, other)) => Err(format!("episodes in message encoding {other:?}, which this version does not read")),
            Some((TARGETS_TOPIC | EVICTIONS_TOPIC, _)) => {
                let v = serde_json::from_slice::<serde_json::Value>(data).map_err(|_| "a JSON record does not parse".to_string())?;
                match (v["target"].as_u64(), v["seq"].as_u64()) {
                    (Some(t), Some(seq)) if t <= u32::MAX as u64 => Ok(LogRecord::Eviction { seq, target: t as u32 }),
                    (Some(t), None) if t <= u32::MAX as u64 => Ok(LogRecord::Target(t as u32)),
                    _ => Err("a JSON record lacks its fields".into()),
                }
            }
            Some((other, _)) => Err(format!("unexpected record on {other:?}")),
            None => Err(format!("message on unknown channel {channel}")),
        }
    }

    /// Ends the count of a lost chunk's MessageIndex records; `complete`: nothing of them was lost.
    fn settle_pending(&mut self, complete: bool) {
        if let Some(r) = self.pending.take().and_then(|i| self.regions.get_mut(i)) {
            match &r.lost {
                _ if !complete => r.lost = Lost::Unknown,
                Lost::Known(counts) if counts.is_empty() => r.lost = Lost::Unindexed,
                _ => {}
            }
        }
    }

    /// Whether a record the walk can go on with starts at `at`.
    fn boundary(&self, at: usize) -> bool {
        at == self.end
            || match frame(self.buf, at, self.end) {
                Some((op::MESSAGE_INDEX, body)) => message_index(&self.buf[body]).is_some(),
                Some((op::CHUNK | op::DATA_END, _)) => true,
                _ => false,
            }
    }

    /// The record at `at` failed: notes the damage (or the torn tail) and returns where to go on.
    fn damaged(&mut self, at: usize, fault: Fault) -> usize {
        self.last_chunk = None;
        let buf = self.buf;
        let opcode = buf[at];
        let (cut, error) = match fault {
            Fault::Cut(e) => (true, e),
            Fault::Bad(e) => (false, e),
        };
        // A chunk's MessageIndex records are all there once the next chunk (or the data end) begins.
        self.settle_pending(matches!(opcode, op::CHUNK | op::DATA_END));
        if self.summary.is_some() {
            return self.damaged_indexed(at, error);
        }
        let record_end = frame(buf, at, self.end).map(|(_, body)| body.end);
        let header_end = chunk_end_by_header(buf, at + 9).filter(|&e| e <= self.end);
        // A chunk whose length field and header agree, followed by a record: exactly it is lost.
        if let Some(e) = record_end.filter(|&e| opcode == op::CHUNK && header_end == Some(e) && self.boundary(e)) {
            return self.lost_chunk(at, e, error);
        }
        let next_chunk = find_chunk(buf, at + 1, self.end);
        if cut && next_chunk.is_none() && cut_plausible(buf, at) {
            self.torn = Some(error);
            return self.end;
        }
        let stop = next_chunk.unwrap_or(self.end);
        let resume = index_run(buf, at + 1, stop).unwrap_or(stop);
        // A chunk ends where its MessageIndex records (or the next chunk) begin; its length field
        // or its header (or, where the opcode was hit, both) say where that is.
        let chunk_ends_at = |x: usize| (opcode == op::CHUNK && (record_end == Some(x) || header_end == Some(x))) || (record_end == Some(x) && header_end == Some(x));
        if let Some(e) = [resume, stop].into_iter().find(|&x| chunk_ends_at(x)) {
            return self.lost_chunk(at, e, error);
        }
        // A damaged index or header, whole up to the next record: it held no records.
        if let Some(e) = record_end.filter(|&e| matches!(opcode, op::MESSAGE_INDEX | op::HEADER | op::DATA_END) && (e == resume || e == stop)) {
            self.regions.push(Region { offset: at, end: e, error, lost: Lost::Known(BTreeMap::new()) });
            return e;
        }
        self.regions.push(Region { offset: at, end: resume, error, lost: Lost::Unknown });
        resume
    }

    /// A chunk at `at..end` is lost; the MessageIndex records that follow it say what it held.
    fn lost_chunk(&mut self, at: usize, end: usize, error: String) -> usize {
        self.regions.push(Region { offset: at, end, error, lost: Lost::Known(BTreeMap::new()) });
        self.pending = Some(self.regions.len() - 1);
        end
    }

    /// Damage in a file whose chunk index is intact: skip to the next indexed chunk (or past the
    /// chunk that failed), count from the index what the skipped chunks held.
    fn damaged_indexed(&mut self, at: usize, error: String) -> usize {
        let Some(summary) = &self.summary else { return self.end };
        let lost_in = |c: &IndexedChunk| {
            c.message_indexes.iter().fold(Lost::Known(BTreeMap::new()), |lost, (&ch, &off)| match frame(self.buf, off, self.end) {
                Some((op::MESSAGE_INDEX, body)) => match message_index(&self.buf[body]) {
                    Some((channel, n)) if channel == ch => lost.plus(Lost::Known(BTreeMap::from([(ch, n)]))),
                    _ => Lost::Unknown,
                },
                _ => Lost::Unknown,
            })
        };
        let (end, lost) = match summary.chunks.iter().find(|c| c.start == at) {
            Some(c) => (at + c.len, lost_in(c)),
            None => {
                let next = summary.chunks.iter().map(|c| c.start).find(|&s| s > at).unwrap_or(self.end);
                // A chunk the walk went astray in (through a wrong length that parsed) is lost too.
                let astray = summary.chunks.iter().filter(|c| c.start < next && c.start + c.len > at && !self.chunks_read.contains(&c.start));
                (next, astray.fold(Lost::Known(BTreeMap::new()), |lost, c| lost.plus(lost_in(c))))
            }
        };
        self.regions.push(Region { offset: at, end, error, lost });
        end
    }

    /// After the DataEnd of a file whose summary did not check out: a cut-off summary is a torn
    /// tail, a whole but wrong one damage that lost no records.
    fn check_trailer(&mut self, after: usize) {
        let buf = self.buf;
        let mut at = after;
        loop {
            // A file that ends in a footer and the magic was written to its end: what does not
            // read before them is damage, not a cut.
            if buf[at..] == *MAGIC || footer_at(buf).is_some() && frame(buf, at, buf.len()).is_none_or(|(_, body)| body.end >= buf.len()) {
                let error = "the summary section or footer is damaged".into();
                self.regions.push(Region { offset: after, end: buf.len(), error, lost: Lost::Known(BTreeMap::new()) });
                return;
            }
            match frame(buf, at, buf.len()) {
                // After a whole Footer record only the magic is left to write.
                Some((op::FOOTER, body)) if body.len() == 20 && buf.len() - body.end >= MAGIC.len() && buf[body.end..] != *MAGIC => {
                    self.regions.push(Region { offset: body.end, end: buf.len(), error: "the MCAP magic at the end is damaged".into(), lost: Lost::Known(BTreeMap::new()) });
                    return;
                }
                Some((_, body)) if body.end < buf.len() => at = body.end,
                _ => {
                    self.torn = Some(format!("the summary section is cut short at byte {at}"));
                    return;
                }
            }
        }
    }

    fn finish(self, report: &mut SegmentReport) {
        for r in &self.regions {
            let (records_lost, episodes_lost) = match &r.lost {
                Lost::Known(counts) => (Some(counts.values().sum()), Some(counts.iter().filter(|(ch, _)| self.topic(**ch) == Some(EPISODES_TOPIC)).map(|(_, n)| n).sum())),
                Lost::Unindexed if self.saw_message_index => (Some(0), Some(0)),
                _ => (None, None),
            };
            report.damaged.push(DamagedRegion { offset: r.offset as u64, len: (r.end - r.offset) as u64, error: r.error.clone(), records_lost, episodes_lost });
        }
        report.torn_tail = self.torn;
        report.indexed = self.summary.is_some();
    }
}

/// Writes the live contents of `store` as one compacted log file (targets in order, then every
/// stored episode), readable by [`recover`] and any MCAP tool. The file appears at `path` only
/// once it is whole and synced (written as `<path>.exporting` until then): a failed or killed
/// export leaves no partial file under the name asked for.
pub fn export(store: &crate::store::EpisodeStore, path: &Path) -> Result<usize, PersistError> {
    if path.exists() {
        return Err(io_error(path, std::io::Error::new(std::io::ErrorKind::AlreadyExists, "the export's file exists; name another")));
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".exporting");
    let tmp = PathBuf::from(tmp);
    // An export killed before: its leftover, never a finished file.
    let _ = std::fs::remove_file(&tmp);
    let written = write_export(store, &tmp).and_then(|n| {
        std::fs::hard_link(&tmp, path).map_err(|err| io_error(path, err))?;
        Ok(n)
    });
    let _ = std::fs::remove_file(&tmp);
    let n = written?;
    sync_parent(path)?;
    Ok(n)
}

fn write_export(store: &crate::store::EpisodeStore, path: &Path) -> Result<usize, PersistError> {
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

    #[test]
    fn a_segment_appears_only_as_an_mcap_file_and_a_start_cut_short_leaves_none() {
        let dir = tempfile::tempdir().unwrap();
        // A start killed before its header reached the disk: the partial file under `.part`.
        std::fs::write(dir.path().join("segment-0001.mcap.part"), b"\x89MC").unwrap();
        assert!(segments(dir.path()).is_empty(), "a .part is not a segment");
        let log = EpisodeLog::create(dir.path()).unwrap();
        let path = dir.path().join("segment-0001.mcap");
        assert_eq!(log.path(), path);
        // Before any episode: already a whole MCAP start, synced, and the stale part is gone.
        assert_eq!(&std::fs::read(&path).unwrap()[..8], MAGIC);
        assert!(!dir.path().join("segment-0001.mcap.part").exists());
        assert_eq!(segments(dir.path()), vec![path.clone()]);
        log.finish().unwrap();
        // A name that is taken stays as it was, and nothing else is left.
        let before = std::fs::read(&path).unwrap();
        assert!(matches!(EpisodeLog::create_file(&path), Err(PersistError::Io { .. })));
        assert_eq!(std::fs::read(&path).unwrap(), before);
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("segment-0001.mcap")]);
    }

    #[test]
    fn a_full_disk_reads_as_the_io_error_and_is_permanent() {
        let enospc = || std::io::Error::from_raw_os_error(28);
        let e = PersistError::mcap(Path::new("seg.mcap"), mcap::McapError::Io(enospc()));
        assert!(matches!(e, PersistError::Io { .. }), "{e:?}");
        assert!(e.to_string().contains("No space left on device") && !e.to_string().contains("I/O error from writing"), "{e}");
        assert!(e.is_permanent());
        let io = |err| PersistError::Io { path: "x".into(), err };
        for kind in [std::io::ErrorKind::StorageFull, std::io::ErrorKind::QuotaExceeded, std::io::ErrorKind::ReadOnlyFilesystem] {
            assert!(io(kind.into()).is_permanent(), "{kind:?}");
        }
        for code in [122, 30] {
            assert!(io(std::io::Error::from_raw_os_error(code)).is_permanent(), "{code}");
        }
        for code in [5, 13, 27] {
            assert!(!io(std::io::Error::from_raw_os_error(code)).is_permanent(), "{code}");
        }
        assert!(!PersistError::Mcap { path: "x".into(), err: mcap::McapError::UnexpectedEof }.is_permanent());
        assert!(crate::server::ReplayError::Persist(io(enospc())).is_permanent());
        assert!(!crate::server::ReplayError::Resume("x".into()).is_permanent());
    }

    #[test]
    fn our_channel_ids_are_the_ones_mcap_gave_before_they_were_fixed() {
        // Older segments were written with add_channel: recovery's fallback must match them too.
        let mut w = mcap::Writer::new(std::io::Cursor::new(Vec::new())).unwrap();
        let json = w.add_schema("opr.Json", "jsonschema", b"{}").unwrap();
        let ep = w.add_schema("opr.StoredEpisode", "opr-traj", b"").unwrap();
        let meta = BTreeMap::new();
        let ids = [(json, TARGETS_TOPIC), (ep, EPISODES_TOPIC), (json, EVICTIONS_TOPIC)].map(|(schema, topic)| (w.add_channel(schema, topic, "json", &meta).unwrap(), topic));
        assert_eq!(ids.to_vec(), OUR_CHANNELS[..3].iter().map(|&(id, topic, _)| (id, topic)).collect::<Vec<_>>());
    }

    #[test]
    fn a_stored_event_without_bytes_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = EpisodeLog::create(dir.path()).unwrap();
        let e = log.append(&StoreEvent::Stored { seq: 7, key: (0, 0), target: 0 }, None).unwrap_err();
        assert!(matches!(e, PersistError::MissingBytes { seq: 7, .. }), "{e}");
    }

    #[test]
    fn the_tracker_rebuilt_from_a_log_homes_only_live_episodes_in_their_segments() {
        use opr_proto::traj::{Expect, ObsDtype, TrajKind, TrajShape, TrajView, TrajWriter, FLAG_DONE, FLAG_SUCCESS};
        let shape = TrajShape { agents: 1, steps: 2, obs_len: 1, obs_dtype: ObsDtype::U8, num_actions: 2, state_len: 0 };
        let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, shape).unwrap();
        w.set_meta(0, 0, 0);
        w.set_episode_summary(1.0, 2.0, true);
        for t in 0..2 {
            w.set_step(t, 0, 1, &[0u8], 0, 0.5, if t == 1 { FLAG_DONE | FLAG_SUCCESS } else { 0 }, &[0.5, 0.5], &[0.0, 0.0]);
        }
        w.set_bootstrap_obs(0, &[0u8]);
        let bytes = buf.as_bytes().to_vec();
        let dir = tempfile::tempdir().unwrap();
        let mut store = crate::store::EpisodeStore::new(crate::store::Retention::Fifo, 2, 0);
        // Segment 1: episodes 1, 2; segment 2: episode 3 (evicting 1), then 4 (evicting 2).
        for seqs in [[1u64, 2], [3, 4]] {
            let mut log = EpisodeLog::create(dir.path()).unwrap();
            for seq in seqs {
                store.offer(&TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap()).unwrap();
                for e in store.take_journal() {
                    let b = matches!(e, StoreEvent::Stored { .. }).then_some(&bytes[..]);
                    log.append(&e, b).unwrap();
                }
                assert!(store.tables[0].get_seq(seq).is_some());
            }
            log.finish().unwrap();
        }
        let (records, reports) = recover(dir.path()).unwrap();
        let mut rebuilt = crate::store::EpisodeStore::new(crate::store::Retention::Fifo, 2, 0);
        rebuilt.restore(&records, &opr_proto::traj::Expect::any()).unwrap();
        let mut t = SegmentTracker::rebuild(&reports, &records, &rebuilt, &[]);
        assert_eq!((t.segments(), t.targets.clone()), (2, vec![0]));
        t.open_segment("new".into());
        assert_eq!(t.collectable(), vec![reports[0].path.clone()], "segment 1 holds nothing live");
        t.note(&StoreEvent::Evicted { seq: 3, target: 0 });
        assert!(t.collectable().is_empty(), "episode 4 still lives in segment 2");
        t.note(&StoreEvent::Evicted { seq: 4, target: 0 });
        assert_eq!(t.collectable(), vec![reports[1].path.clone()]);
    }
}
