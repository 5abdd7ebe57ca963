//! Recovery of real episode-log segments after damage: a corrupt byte or 16 flipped bytes at
//! random offsets cost only the chunk they hit, the report names it and counts what it held, and a
//! cut-off file is a torn tail and nothing else.

use opr_proto::traj::{ObsDtype, TrajKind, TrajShape, TrajWriter, FLAG_DONE, FLAG_SUCCESS};
use opr_proto::AlignedBuf;
use opr_replay::persist::{read_segment, recover, EpisodeLog, LogRecord, SegmentReport};
use opr_replay::store::StoreEvent;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::ops::Range;
use std::path::Path;

/// One commit's bytes in the file (its chunk record and the MessageIndex records after it) and the
/// records it holds.
struct Chunk {
    bytes: Range<usize>,
    /// The chunk record alone (without the index after it); empty for the file's start.
    record: Range<usize>,
    records: Vec<LogRecord>,
}

struct Segment {
    file: Vec<u8>,
    chunks: Vec<Chunk>,
    finished: bool,
}

fn episode(rng: &mut StdRng, target: u32) -> Vec<u8> {
    let steps = rng.random_range(5..40);
    let shape = TrajShape { agents: 1, steps, obs_len: 24, obs_dtype: ObsDtype::U8, num_actions: 3, state_len: 0 };
    let mut buf = AlignedBuf::zeroed(shape.total_len());
    let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, shape).unwrap();
    w.set_meta(target, 0, 0);
    w.set_episode_summary(steps as f32, steps as f32, true);
    let mut obs = [0u8; 24];
    for t in 0..steps {
        // Random observations, so the chunks do not compress to nothing.
        rng.fill(&mut obs[..]);
        let flags = if t + 1 == steps { FLAG_DONE | FLAG_SUCCESS } else { 0 };
        w.set_step(t, 0, 1, &obs, (t % 3) as u8, 1.0, flags, &[0.2, 0.3, 0.5], &[0.0, 0.0, 0.0]);
    }
    w.set_bootstrap_obs(0, &obs);
    buf.as_bytes().to_vec()
}

fn file_len(path: &Path) -> usize {
    std::fs::metadata(path).unwrap().len() as usize
}

/// Writes a segment of `chunks` commits: targets, then episodes with evictions among them.
fn write_segment(dir: &Path, chunks: usize, finished: bool, seed: u64) -> Segment {
    let mut rng = StdRng::seed_from_u64(seed);
    let path = dir.join(format!("segment-{seed:04}.mcap"));
    let mut log = EpisodeLog::create_file(&path).unwrap();
    // The file's start: magic, header and the chunk of schemas and channels.
    let mut out = vec![Chunk { bytes: 0..file_len(&path), record: 0..0, records: Vec::new() }];
    let mut seq = 0u64;
    for c in 0..chunks {
        let start = file_len(&path);
        let mut records = Vec::new();
        if c == 0 {
            for t in [2, 0, 1] {
                log.append(&StoreEvent::TargetAdded(t), None).unwrap();
                records.push(LogRecord::Target(t));
            }
        }
        for _ in 0..rng.random_range(1..6) {
            seq += 1;
            let target = rng.random_range(0..3);
            let bytes = episode(&mut rng, target);
            let key = (rng.random(), seq);
            log.append(&StoreEvent::Stored { seq, key, target }, Some(&bytes)).unwrap();
            records.push(LogRecord::Episode { seq, key, bytes });
            if seq > 4 && rng.random_bool(0.4) {
                log.append(&StoreEvent::Evicted { seq: seq - 4, target }, None).unwrap();
                records.push(LogRecord::Eviction { seq: seq - 4, target });
            }
        }
        log.commit().unwrap();
        out.push(Chunk { bytes: start..file_len(&path), record: 0..0, records });
    }
    if finished {
        log.finish().unwrap();
    } else {
        drop(log); // a killed server: no summary (the writer's drop would write one; undo it)
        let end = out.last().unwrap().bytes.end;
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(end as u64).unwrap();
    }
    let file = std::fs::read(&path).unwrap();
    for c in &mut out[1..] {
        assert_eq!(file[c.bytes.start], 0x06, "a commit starts with its chunk");
        let len = u64::from_le_bytes(file[c.bytes.start + 1..c.bytes.start + 9].try_into().unwrap()) as usize;
        c.record = c.bytes.start..c.bytes.start + 9 + len;
    }
    Segment { file, chunks: out, finished }
}

fn read(buf: &[u8]) -> (Vec<LogRecord>, SegmentReport) {
    let mut records = Vec::new();
    let mut report = SegmentReport::default();
    read_segment(buf, &mut records, &mut report);
    (records, report)
}

fn episodes_in(records: &[LogRecord]) -> usize {
    records.iter().filter(|r| matches!(r, LogRecord::Episode { .. })).count()
}

/// Which chunks came back: the recovered records must be whole chunks, in order.
fn present_chunks(seg: &Segment, records: &[LogRecord], what: &str) -> Vec<bool> {
    let mut at = 0;
    let present: Vec<bool> = seg
        .chunks
        .iter()
        .map(|c| {
            let whole = !c.records.is_empty() && records[at..].starts_with(&c.records);
            if whole {
                at += c.records.len();
            }
            whole || c.records.is_empty()
        })
        .collect();
    assert_eq!(at, records.len(), "{what}: the recovered records are not whole chunks in their order");
    present
}

/// Damages `damage` of the segment with `corrupt` and checks what recovery makes of it.
fn check_damage(seg: &Segment, damage: Range<usize>, corrupt: impl Fn(&mut [u8]), what: &str) {
    let mut buf = seg.file.clone();
    corrupt(&mut buf[damage.clone()]);
    let (records, report) = read(&buf);
    assert_eq!(report.records, records.len(), "{what}");
    assert_eq!(report.episodes, episodes_in(&records), "{what}");
    let present = present_chunks(seg, &records, what);
    let overlaps = |a: &Range<usize>, b: &Range<usize>| a.start < b.end && b.start < a.end;
    let missing: Vec<usize> = (0..seg.chunks.len()).filter(|&i| !present[i]).collect();
    for &i in &missing {
        let c = &seg.chunks[i];
        assert!(overlaps(&c.bytes, &damage), "{what}: chunk {i} ({:?}) lost though the damage is at {damage:?}; {report:?}", c.bytes);
        // Named by the report: a damaged region over it.
        let named = report.damaged.iter().any(|d| d.loses_records() && overlaps(&(d.offset as usize..(d.offset + d.len) as usize), &c.record));
        assert!(named, "{what}: chunk {i} ({:?}) lost but not reported: {:?}", c.bytes, report);
    }
    // The file was whole to its end: damage never passes for a write cut short, not even in the
    // last record (a length that now runs past the end of the file).
    assert_eq!(report.torn_tail, None, "{what}: {report:?}");
    // Where the report gives a count, it is the count of what was lost there.
    for d in &report.damaged {
        let region = d.offset as usize..(d.offset + d.len) as usize;
        let lost: Vec<&Chunk> = missing.iter().map(|&i| &seg.chunks[i]).filter(|c| overlaps(&c.record, &region)).collect();
        if let Some(n) = d.records_lost {
            assert_eq!(n, lost.iter().map(|c| c.records.len()).sum::<usize>(), "{what}: {d}");
        }
        if let Some(n) = d.episodes_lost {
            assert_eq!(n, lost.iter().map(|c| episodes_in(&c.records)).sum::<usize>(), "{what}: {d}");
        }
    }
    if !missing.is_empty() {
        assert!(report.lost_records(), "{what}: records lost, none reported: {report:?}");
    }
    // No damage goes unreported, though it cost nothing (an index entry, a chunk's time range),
    // but in the Header's strings of a file without the data section CRC a finished one ends with.
    // Nor bytes of a chunk's zstd frame whose change decodes to the very same records (a window
    // size that still fits, an unused bit): no reader can tell, and nothing was damaged.
    let header_len = u64::from_le_bytes(seg.file[9..17].try_into().unwrap()) as usize;
    let unprotected = !seg.finished && damage.start >= 8 && damage.end <= 17 + header_len;
    let invisible = decodes_alike(&seg.file, &buf, &damage);
    assert!(!report.damaged.is_empty() || unprotected || invisible, "{what}: the damage is not reported: {report:?}");
}

/// Whether `damage` lies inside the compressed data of one chunk record whose damaged frame
/// decompresses to the same bytes as the original.
fn decodes_alike(original: &[u8], damaged: &[u8], damage: &Range<usize>) -> bool {
    let mut at = 8;
    while at + 9 <= original.len() {
        let len = u64::from_le_bytes(original[at + 1..at + 9].try_into().unwrap()) as usize;
        let body = at + 9..(at + 9 + len).min(original.len());
        if damage.start < body.end {
            if original[at] != 0x06 || damage.start < body.start || damage.end > body.end {
                return false;
            }
            // Chunk body: start, end, uncompressed size (u64 each), CRC (u32), compression (u32
            // length + bytes), records length (u64), then the records.
            let b = &original[body.clone()];
            let name_len = u32::from_le_bytes(b[28..32].try_into().unwrap()) as usize;
            let data = body.start + 32 + name_len + 8;
            if &b[32..32 + name_len] != b"zstd" || damage.start < data {
                return false;
            }
            let decode = |file: &[u8]| zstd::stream::decode_all(&file[data..body.end]).ok();
            return decode(original).is_some() && decode(original) == decode(damaged);
        }
        at = body.end;
    }
    false
}

fn damage_trials(finished: bool, seed: u64) {
    let dir = tempfile::tempdir().unwrap();
    let seg = write_segment(dir.path(), 120, finished, seed);
    assert!(seg.file.len() > 200_000, "{} bytes", seg.file.len());
    // Intact, it reads whole, and a finished file is read along its index.
    let (records, report) = read(&seg.file);
    assert!(present_chunks(&seg, &records, "intact").iter().all(|&p| p));
    assert_eq!((report.torn_tail.as_deref(), report.damaged.len(), report.indexed), (None, 0, finished), "{report:?}");
    let mut rng = StdRng::seed_from_u64(seed ^ 0xdead);
    for trial in 0..200 {
        let at = rng.random_range(0..seg.file.len());
        let x: u8 = rng.random_range(1..=255);
        check_damage(&seg, at..at + 1, |b| b[0] ^= x, &format!("finished {finished}, trial {trial}: byte {at} ^= {x:#04x}"));
        let at = rng.random_range(0..seg.file.len());
        let flipped = at..(at + 16).min(seg.file.len());
        check_damage(&seg, flipped.clone(), |b| b.iter_mut().for_each(|v| *v ^= 0xff), &format!("finished {finished}, trial {trial}: bytes {flipped:?} flipped"));
    }
}

#[test]
fn damage_in_an_unfinished_segment_costs_only_the_chunk_it_hits() {
    damage_trials(false, 7);
}

#[test]
fn damage_in_a_finished_segment_costs_only_the_chunk_it_hits() {
    damage_trials(true, 8);
}

#[test]
fn a_lost_first_chunk_keeps_the_rest_readable_though_it_held_the_channels() {
    for finished in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let seg = write_segment(dir.path(), 20, finished, 3);
        // The first chunk (schemas and channels) ends where the first commit starts; hit its middle.
        let first = seg.chunks[1].bytes.start;
        let mut buf = seg.file.clone();
        for b in &mut buf[first - 40..first - 30] {
            *b ^= 0x55;
        }
        let (records, report) = read(&buf);
        assert!(present_chunks(&seg, &records, "first chunk lost").iter().all(|&p| p), "{report:?}");
        assert_eq!(report.damaged.len(), 1, "{report:?}");
        assert_eq!(report.damaged[0].records_lost, Some(0), "it held no log records: {report:?}");
    }
}

#[test]
fn sixteen_flipped_bytes_in_the_middle_lose_one_chunk_and_say_how_many_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let seg = write_segment(dir.path(), 200, false, 11);
    let mid = seg.file.len() / 2;
    let hit = seg.chunks.iter().position(|c| c.bytes.contains(&mid)).unwrap();
    // Inside that chunk's compressed data, away from its header and index.
    let at = (seg.chunks[hit].bytes.start + seg.chunks[hit].bytes.end) / 2 - 8;
    let mut buf = seg.file.clone();
    buf[at..at + 16].iter_mut().for_each(|b| *b ^= 0xff);
    let (records, report) = read(&buf);
    let present = present_chunks(&seg, &records, "middle");
    assert_eq!(present.iter().filter(|&&p| !p).count(), 1);
    assert!(!present[hit]);
    assert_eq!(report.torn_tail, None);
    assert_eq!(report.damaged.len(), 1, "{report:?}");
    let d = &report.damaged[0];
    assert_eq!(d.records_lost, Some(seg.chunks[hit].records.len()));
    assert_eq!(d.episodes_lost, Some(episodes_in(&seg.chunks[hit].records)));
    assert_eq!(d.offset as usize, seg.chunks[hit].bytes.start);
    assert!(d.error.contains("CRC") || d.error.contains("decompress"), "{d}");
}

#[test]
fn a_kill_before_the_writer_patched_its_chunk_header_is_a_torn_tail() {
    for finished in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let seg = write_segment(dir.path(), 10, finished, 23);
        let last = &seg.chunks[seg.chunks.len() - 1];
        // The mcap writer streams a chunk after a placeholder: length and sizes all ones, no times.
        let mut buf = seg.file[..last.record.end].to_vec();
        let body = last.record.start + 9;
        let name_len = u32::from_le_bytes(buf[body + 28..body + 32].try_into().unwrap()) as usize;
        // Length; start and end time; uncompressed size and CRC.
        let placeholder: Vec<u8> = [&[0xff; 8][..], &[0; 16], &[0xff; 12]].concat();
        buf[last.record.start + 1..body + 28].copy_from_slice(&placeholder);
        buf[body + 32 + name_len..body + 40 + name_len].fill(0xff);
        for cut in [buf.len(), (body + buf.len()) / 2] {
            let (records, report) = read(&buf[..cut]);
            let present = present_chunks(&seg, &records, "placeholder");
            assert!(present[..seg.chunks.len() - 1].iter().all(|&p| p), "cut at {cut}: {report:?}");
            assert!(report.torn_tail.is_some() && report.damaged.is_empty(), "cut at {cut}: {report:?}");
        }
    }
}

/// Flips 16 bytes over the record length of chunk `hit` (and `also`, bytes of its data).
fn flip_length(seg: &Segment, hit: usize, also: Option<usize>) -> Vec<u8> {
    let at = seg.chunks[hit].bytes.start;
    let mut buf = seg.file.clone();
    buf[at + 1..at + 17].iter_mut().for_each(|b| *b ^= 0xff);
    if let Some(x) = also {
        buf[x] ^= 0x5a;
    }
    buf
}

#[test]
fn a_damaged_length_in_the_last_chunk_is_damage_not_a_torn_tail() {
    for finished in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let seg = write_segment(dir.path(), 12, finished, 21);
        let last = seg.chunks.len() - 1;
        // Only the length (and the times after it) hit: the chunk's header still frames it, its
        // CRC checks out, nothing is lost, and the damage is named.
        let (records, report) = read(&flip_length(&seg, last, None));
        assert!(present_chunks(&seg, &records, "length hit").iter().all(|&p| p), "{report:?}");
        assert_eq!(report.torn_tail, None, "{report:?}");
        assert!(!report.damaged.is_empty() && !report.lost_records(), "{report:?}");
        // The length and the data hit: the chunk is lost, counted by the index after it.
        let data = (seg.chunks[last].record.start + seg.chunks[last].record.end) / 2;
        let (records, report) = read(&flip_length(&seg, last, Some(data)));
        let present = present_chunks(&seg, &records, "length and data hit");
        assert!(!present[last] && present[..last].iter().all(|&p| p), "{report:?}");
        assert_eq!(report.torn_tail, None, "{report:?}");
        assert_eq!(report.damaged.len(), 1, "{report:?}");
        assert_eq!(report.damaged[0].records_lost, Some(seg.chunks[last].records.len()), "{report:?}");
        assert_eq!(report.damaged[0].episodes_lost, Some(episodes_in(&seg.chunks[last].records)), "{report:?}");
    }
}

#[test]
fn a_damaged_length_in_the_middle_keeps_the_chunk_it_framed() {
    for finished in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let seg = write_segment(dir.path(), 30, finished, 22);
        for hit in [1, 15, seg.chunks.len() - 2] {
            let (records, report) = read(&flip_length(&seg, hit, None));
            assert!(present_chunks(&seg, &records, "length hit").iter().all(|&p| p), "chunk {hit}: {report:?}");
            assert_eq!((report.torn_tail.as_deref(), report.lost_records()), (None, false), "chunk {hit}: {report:?}");
            // The length and the start time after it: both named, at the chunk.
            assert!(!report.damaged.is_empty() && report.damaged.iter().all(|d| d.offset as usize == seg.chunks[hit].bytes.start), "chunk {hit}: {report:?}");
        }
    }
}

#[test]
fn a_cut_off_segment_is_a_torn_tail_and_nothing_else() {
    for finished in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let seg = write_segment(dir.path(), 60, finished, 5);
        let mut rng = StdRng::seed_from_u64(99);
        for trial in 0..100 {
            let cut = rng.random_range(0..seg.file.len());
            let what = format!("finished {finished}, trial {trial}: cut at {cut}");
            let (records, report) = read(&seg.file[..cut]);
            assert!(report.damaged.is_empty(), "{what}: {report:?}");
            let present = present_chunks(&seg, &records, &what);
            for (c, p) in seg.chunks.iter().zip(&present) {
                if c.bytes.end <= cut {
                    assert!(p, "{what}: chunk {:?} lies before the cut", c.bytes);
                }
                if c.bytes.start >= cut && !c.records.is_empty() {
                    assert!(!p, "{what}: chunk {:?} lies after the cut", c.bytes);
                }
            }
            // Only a cut exactly between two records leaves no tear (then it read every chunk begun).
            if report.torn_tail.is_none() {
                assert!(seg.chunks.iter().zip(&present).all(|(c, &p)| p || c.bytes.start >= cut), "{what}: {report:?}");
            }
        }
        // A cut inside a chunk's record always tears.
        let c = &seg.chunks[10].bytes;
        let (_, report) = read(&seg.file[..c.start + 20]);
        assert!(report.torn_tail.is_some() && report.damaged.is_empty(), "{report:?}");
    }
}

#[test]
fn recover_keeps_going_after_a_damaged_segment_and_says_which_records_came_from_where() {
    let dir = tempfile::tempdir().unwrap();
    let a = write_segment(dir.path(), 10, true, 1);
    let b = write_segment(dir.path(), 10, false, 2);
    // Damage a's fourth commit.
    let hit = &a.chunks[4].bytes;
    let mut buf = a.file.clone();
    buf[(hit.start + hit.end) / 2] ^= 0x10;
    std::fs::write(dir.path().join("segment-0001.mcap"), &buf).unwrap();
    let (records, reports) = recover(dir.path()).unwrap();
    assert_eq!(reports.len(), 2);
    assert!(reports[0].lost_records() && !reports[1].lost_records());
    let a_records: Vec<LogRecord> = a.chunks.iter().enumerate().filter(|(i, _)| *i != 4).flat_map(|(_, c)| c.records.clone()).collect();
    let b_records: Vec<LogRecord> = b.chunks.iter().flat_map(|c| c.records.clone()).collect();
    assert_eq!(records[reports[0].record_range()], a_records[..]);
    assert_eq!(records[reports[1].record_range()], b_records[..]);
    assert_eq!(reports[0].damaged[0].records_lost, Some(a.chunks[4].records.len()));
}

#[test]
fn garbage_and_tiny_files_do_not_panic() {
    let mut rng = StdRng::seed_from_u64(4);
    for len in [0usize, 1, 7, 8, 9, 30, 1000, 100_000] {
        let mut buf = vec![0u8; len];
        rng.fill(&mut buf[..]);
        let (records, report) = read(&buf);
        assert!(records.is_empty());
        assert!(len == 0 || report.torn_tail.is_some() || !report.damaged.is_empty(), "{len}: {report:?}");
        // With the magic in front, still nothing to read and nothing invented.
        if len >= 8 {
            buf[..8].copy_from_slice(b"\x89MCAP0\r\n");
            let (records, _) = read(&buf);
            assert!(records.is_empty());
        }
    }
    assert_eq!(read(b"").1.torn_tail.as_deref(), Some("the file is empty"));
}

/// A segment the first format's server wrote (`opr-traj-v1` records on channel 2), with what that
/// server's `opr episodes --json --all` printed about it.
fn first_format_fixture() -> (std::path::PathBuf, serde_json::Value) {
    // The package folder as cargo gives it when the test runs (a binary built in another checkout
    // sharing this target folder still finds this checkout's files), else as it was at build time.
    let package = std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf(), std::path::PathBuf::from);
    let dir = package.join("tests/fixtures/opr-traj-v1");
    let expected = serde_json::from_slice(&std::fs::read(dir.join("expected.json")).unwrap()).unwrap();
    (dir.join("episodes"), expected)
}

fn restored(records: &[LogRecord]) -> opr_replay::store::EpisodeStore {
    let mut store = opr_replay::store::EpisodeStore::new(opr_replay::store::Retention::Fifo, 40, 1);
    store.restore(records, &opr_proto::traj::Expect::any()).unwrap();
    store
}

fn summary(store: &opr_replay::store::EpisodeStore) -> Vec<serde_json::Value> {
    store.tables.iter().flat_map(|t| t.iter_best_first()).map(|e| serde_json::json!({"seq": e.seq, "target": e.target, "return": e.episode_return, "length": e.len, "success": e.success})).collect()
}

#[test]
fn a_segment_in_the_first_format_reads_as_the_server_that_wrote_it_stored_it() {
    let (dir, expected) = first_format_fixture();
    let (records, reports) = recover(&dir).unwrap();
    assert_eq!(reports.len(), 1);
    assert!(reports[0].damaged.is_empty() && reports[0].torn_tail.is_none(), "{reports:?}");
    assert_eq!((reports[0].records as u64, reports[0].episodes as u64), (expected["records"].as_u64().unwrap(), expected["logged_episodes"].as_u64().unwrap()));
    let store = restored(&records);
    assert_eq!(store.len() as u64, expected["stored_total"].as_u64().unwrap());
    assert_eq!(serde_json::Value::from(summary(&store)), expected["episodes"]);
    assert_eq!(store.tables[0].evictions, expected["targets"][0]["evictions"].as_u64().unwrap());
}

#[test]
fn a_log_of_old_and_new_segments_resumes_whole_and_the_new_format_keeps_every_byte() {
    let (old_dir, expected) = first_format_fixture();
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(old_dir.join("segment-0001.mcap"), dir.path().join("segment-0001.mcap")).unwrap();
    let (old_records, _) = recover(dir.path()).unwrap();
    let old_store = restored(&old_records);
    // A restarted server appends a protobuf segment after the old one.
    let mut log = EpisodeLog::create(dir.path()).unwrap();
    assert!(log.path().ends_with("segment-0002.mcap"));
    let mut rng = StdRng::seed_from_u64(5);
    let bytes = episode(&mut rng, 0);
    log.append(&StoreEvent::Stored { seq: 1000, key: (1000, 0), target: 0 }, Some(&bytes)).unwrap();
    log.append(&StoreEvent::Evicted { seq: expected["episodes"][39]["seq"].as_u64().unwrap(), target: 0 }, None).unwrap();
    log.finish().unwrap();
    let (records, reports) = recover(dir.path()).unwrap();
    assert_eq!(reports.len(), 2);
    assert_eq!(&records[..old_records.len()], &old_records[..]);
    assert_eq!(records[old_records.len()..], [LogRecord::Episode { seq: 1000, key: (1000, 0), bytes: bytes.clone() }, LogRecord::Eviction { seq: expected["episodes"][39]["seq"].as_u64().unwrap(), target: 0 }]);
    let store = restored(&records);
    assert_eq!(store.len(), 40);
    assert_eq!(summary(&store)[0]["seq"], 1000);
    // Every old episode written again in the new format comes back byte for byte.
    let export = tempfile::tempdir().unwrap();
    let file = export.path().join("segment-0001.mcap");
    // A killed export's leftover does not stand in the way, and none is left.
    std::fs::write(export.path().join("segment-0001.mcap.exporting"), b"half").unwrap();
    opr_replay::persist::export(&old_store, &file).unwrap();
    assert_eq!(std::fs::read_dir(export.path()).unwrap().count(), 1, "only the finished file");
    let e = opr_replay::persist::export(&old_store, &file).unwrap_err().to_string();
    assert!(e.contains("exists"), "{e}");
    let (again, _) = recover(export.path()).unwrap();
    let episodes = |rs: &[LogRecord]| rs.iter().filter_map(|r| if let LogRecord::Episode { seq, key, bytes } = r { Some((*seq, *key, bytes.clone())) } else { None }).collect::<std::collections::BTreeSet<_>>();
    let live: std::collections::BTreeSet<_> = episodes(&old_records).into_iter().filter(|(seq, ..)| old_store.tables[0].get_seq(*seq).is_some()).collect();
    assert_eq!(live.len(), 40);
    assert_eq!(episodes(&again), live);
}
