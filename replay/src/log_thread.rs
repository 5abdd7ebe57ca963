//! The episode log's writer thread and the server's start-up over the log (resume or refuse).

use crate::persist::{EpisodeLog, PersistError, SegmentTracker};
use crate::server::{ReplayError, ReplayPlan};
use crate::store::{EpisodeStore, StoreEvent};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

type Batch = Vec<(StoreEvent, Option<Vec<u8>>)>;

/// The episode log on its own thread: the server hands it each batch of store events (with the
/// stored episodes' bytes) and goes on serving; the thread appends, commits (fsync) and then counts
/// the batch's episodes as acknowledged. A full queue (4 batches) makes the server wait for the disk.
pub(crate) struct LogWriter {
    tx: Option<std::sync::mpsc::SyncSender<Batch>>,
    thread: Option<std::thread::JoinHandle<Result<(), PersistError>>>,
    acknowledged: Arc<AtomicU64>,
}

/// Makes `log` the current segment: it starts with the targets in the order they were added (so
/// quotas survive the deletion of older segments) and the carried episodes (the log's copies of
/// those this run cannot serve), committed before any older segment is deleted. Returns how many
/// episodes it carried (logged, but no new episode acknowledged).
fn begin_segment(log: &mut EpisodeLog, tracker: &mut SegmentTracker) -> Result<u64, PersistError> {
    tracker.open_segment(log.path().to_path_buf());
    for t in tracker.targets.clone() {
        log.append(&StoreEvent::TargetAdded(t), None)?;
    }
    // Checked writable when carried: an error here is the disk's, and nothing is deleted.
    for c in &tracker.carried {
        log.append(&StoreEvent::Stored { seq: c.seq, key: c.key, target: 0 }, Some(&c.bytes))?;
    }
    let carried = tracker.carried.len() as u64;
    log.commit()?;
    for path in tracker.collectable() {
        if let Err(e) = std::fs::remove_file(&path) {
            tracing::warn!("{}: cannot remove a collected segment: {e}", path.display());
        }
    }
    Ok(carried)
}

impl LogWriter {
    /// Starts logging into the new segment `log` of `dir`; `tracker` knows the older segments
    /// (empty on a fresh run, rebuilt from the log on resume). Those without live episodes go now.
    pub(crate) fn start(mut log: EpisodeLog, dir: PathBuf, segment_chunks: u64, mut tracker: SegmentTracker) -> Result<Self, ReplayError> {
        let mut carried = match begin_segment(&mut log, &mut tracker) {
            Ok(n) => n,
            Err(e) => {
                // Nothing new is logged in it yet and nothing was deleted: leave no extra segment behind.
                let path = log.path().to_path_buf();
                drop(log);
                let _ = std::fs::remove_file(&path);
                return Err(e.into());
            }
        };
        let (tx, rx) = std::sync::mpsc::sync_channel::<Batch>(4);
        let acknowledged = Arc::new(AtomicU64::new(0));
        let ack = acknowledged.clone();
        let thread = std::thread::Builder::new()
            .name("episode-log".into())
            .spawn(move || {
                let mut earlier_segments = 0;
                for batch in rx {
                    for (event, bytes) in &batch {
                        log.append(event, bytes.as_deref())?;
                        tracker.note(event);
                    }
                    log.commit()?;
                    ack.store(earlier_segments + log.committed_episodes - carried, Ordering::Release);
                    if log.chunks >= segment_chunks.max(1) {
                        earlier_segments += log.committed_episodes - carried;
                        log.finish()?;
                        log = EpisodeLog::create(&dir)?;
                        carried = begin_segment(&mut log, &mut tracker)?;
                    }
                }
                log.finish()
            })
            .map_err(|e| ReplayError::Resume(format!("cannot start the episode-log thread: {e}")))?;
        Ok(Self { tx: Some(tx), thread: Some(thread), acknowledged })
    }

    /// Queues the store's new events. Fails when the log thread stopped on an error.
    pub(crate) fn submit(&mut self, store: &mut EpisodeStore) -> Result<(), ReplayError> {
        let events = store.take_journal();
        if events.is_empty() {
            return Ok(());
        }
        let batch: Batch = events
            .into_iter()
            .filter_map(|e| match e {
                // An episode stored and evicted within one batch has no bytes left: log the eviction only.
                StoreEvent::Stored { seq, target, .. } => store.episode_bytes(target, seq).map(|b| (e, Some(b.to_vec()))),
                _ => Some((e, None)),
            })
            .collect();
        if self.tx.as_ref().is_some_and(|tx| tx.send(batch).is_ok()) {
            return Ok(());
        }
        self.finish().and(Err(ReplayError::Resume("the episode log thread stopped".into())))
    }

    pub(crate) fn acknowledged(&self) -> u64 {
        self.acknowledged.load(Ordering::Acquire)
    }

    /// Commits what is queued, writes the footer, and returns the thread's error if it had one.
    pub(crate) fn finish(&mut self) -> Result<(), ReplayError> {
        self.tx.take();
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r.map_err(ReplayError::from),
            Some(Err(_)) => Err(ReplayError::Resume("the episode log thread panicked".into())),
            None => Ok(()),
        }
    }
}

/// Rebuilds `store` from the log in `dir` and returns the tracker of its segments. Damage is
/// warned about (by `recover`, with what was lost) and skipped: the server goes on with the rest.
fn resume(dir: &Path, store: &mut EpisodeStore, expect: &opr_proto::traj::Expect) -> Result<SegmentTracker, ReplayError> {
    let (records, reports) = crate::persist::recover(dir)?;
    let skipped = store.restore(&records, expect).map_err(ReplayError::Resume)?;
    if let Some(first) = skipped.first() {
        tracing::warn!("{} logged episode(s) do not validate as this run's episodes (another world's, or values this version refuses) and were left out (the first, seq {}: {}); resuming with the rest", skipped.len(), first.seq, first.reason);
    }
    for r in &reports {
        tracing::info!("{}: {} records, {} episodes", r.path.display(), r.records, r.episodes);
    }
    let lost: Vec<_> = reports.iter().flat_map(|r| &r.damaged).filter(|d| d.loses_records()).collect();
    if !lost.is_empty() {
        let episodes: usize = lost.iter().filter_map(|d| d.episodes_lost).sum();
        let unknown = if lost.iter().any(|d| d.episodes_lost.is_none()) { " (and an unknown number more)" } else { "" };
        tracing::warn!("the episode log is damaged: {} chunk(s) skipped, {episodes} episode(s) lost{unknown}; resuming with the rest", lost.len());
    }
    tracing::info!("resumed {} stored episodes over {} targets from {} segment(s)", store.len(), store.targets_seen(), reports.len());
    Ok(SegmentTracker::rebuild(&reports, &records, store, &skipped))
}

/// Opens the episode log: rebuilds `store` from it when resuming, refuses to mix runs otherwise.
pub(crate) fn open_log(plan: &ReplayPlan, store: &mut EpisodeStore) -> Result<Option<LogWriter>, ReplayError> {
    if !plan.config.persist {
        return Ok(None);
    }
    let tracker = if plan.resume {
        resume(&plan.episodes_dir, store, &plan.expect)?
    } else if !crate::persist::segments(&plan.episodes_dir).is_empty() {
        return Err(ReplayError::LogExists(format!(
            "{} already holds an episode log; resume it (`opr replay --resume`, `opr up --resume`) or start a new run",
            plan.episodes_dir.display()
        )));
    } else {
        SegmentTracker::default()
    };
    let log = EpisodeLog::create(&plan.episodes_dir)?;
    LogWriter::start(log, plan.episodes_dir.clone(), plan.config.segment_chunks, tracker).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::persist::{recover, segments, LogRecord};
    use crate::server::ReplayConfig;
    use crate::store::Retention;
    use opr_proto::traj::{Expect, ObsDtype, TrajKind, TrajShape, TrajView, TrajWriter, FLAG_DONE, FLAG_SUCCESS};
    use opr_proto::AlignedBuf;

    fn offer(store: &mut EpisodeStore, target: u32) {
        let shape = TrajShape { agents: 1, steps: 3, obs_len: 2, obs_dtype: ObsDtype::U8, num_actions: 2, state_len: 0 };
        let mut buf = AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, shape).unwrap();
        w.set_meta(target, 0, 0);
        w.set_episode_summary(1.5, 3.0, true);
        for t in 0..3 {
            w.set_step(t, 0, 1, &[0u8, 1], 0, 0.5, if t == 2 { FLAG_DONE | FLAG_SUCCESS } else { 0 }, &[0.5, 0.5], &[0.0, 0.0]);
        }
        w.set_bootstrap_obs(0, &[0u8, 0]);
        store.offer(&TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap()).unwrap();
    }

    type Contents = (Vec<u32>, Vec<(usize, Vec<u64>, u64)>);

    /// Target order and, per seen table, its quota, stored seqs and bytes.
    fn contents(s: &EpisodeStore) -> Contents {
        let tables = s.tables.iter().filter(|t| t.seen).map(|t| (t.quota, t.iter_keyed().map(|(_, e)| e.seq).collect(), t.bytes)).collect();
        (s.target_order(), tables)
    }

    #[test]
    fn restarts_keep_deleting_dead_segments_and_rebuild_the_same_store() {
        let dir = tempfile::tempdir().unwrap();
        // 13 over 3 targets: quotas 5, 4, 4, so the order targets were added in matters.
        let config = ReplayConfig { capacity: 13, retention: Retention::Fifo, persist: true, segment_chunks: 3, ..Default::default() };
        let plan = |resume| ReplayPlan { run_id: "t".into(), seed: 1, expect: Expect { num_targets: Some(3), ..Expect::any() }, config: config.clone(), episodes_dir: dir.path().into(), resume, host: 0 };
        let mut live: Option<Contents> = None;
        for restart in 0..8 {
            let mut store = EpisodeStore::new(Retention::Fifo, 13, 1);
            let mut log = open_log(&plan(restart > 0), &mut store).unwrap().unwrap();
            if let Some(before) = &live {
                assert_eq!(&contents(&store), before, "restart {restart}: the rebuilt store differs");
            }
            // Start-up deleted the oldest segments that held nothing live any more.
            let (records, reports) = recover(dir.path()).unwrap();
            let oldest = &records[reports[0].record_range()];
            let holds_live = oldest.iter().any(|r| matches!(r, LogRecord::Episode { seq, .. } if store.tables.iter().any(|t| t.get_seq(*seq).is_some())));
            assert!(reports.len() == 1 || holds_live, "restart {restart}: {} holds nothing live but stays", reports[0].path.display());
            // The new segment starts with the targets in the order they were added.
            let newest = &records[reports[reports.len() - 1].record_range()];
            assert_eq!(newest, store.target_order().into_iter().map(LogRecord::Target).collect::<Vec<_>>(), "restart {restart}");
            for batch in 0..12 {
                for k in 0..4 {
                    offer(&mut store, [2, 0, 1][(batch * 4 + k) % 3]);
                }
                log.submit(&mut store).unwrap();
            }
            log.finish().unwrap();
            live = Some(contents(&store));
            // 13 live episodes span at most 4 batches, a segment holds one or two: a bounded log.
            let n = segments(dir.path()).len();
            assert!(n <= 6, "restart {restart}: {n} segments");
        }
        assert_eq!(live.unwrap().1.iter().map(|t| t.0).collect::<Vec<_>>(), vec![5, 4, 4]);
    }

    /// Copies a resume carries of refused episodes are counted as carried where their first
    /// logging is still on disk, so the segments' counts less the carried add up to the episodes.
    #[test]
    fn the_carried_copies_of_refused_episodes_are_counted_apart() {
        let dir = tempfile::tempdir().unwrap();
        let config = ReplayConfig { capacity: 50, retention: Retention::Fifo, persist: true, segment_chunks: 2, ..Default::default() };
        let plan = |expect, resume| ReplayPlan { run_id: "t".into(), seed: 1, expect, config: config.clone(), episodes_dir: dir.path().into(), resume, host: 0 };
        let mut store = EpisodeStore::new(Retention::Fifo, 50, 1);
        let mut log = open_log(&plan(Expect::any(), false), &mut store).unwrap().unwrap();
        for target in [0, 2, 0, 2, 0, 2] {
            offer(&mut store, target);
            log.submit(&mut store).unwrap();
        }
        log.finish().unwrap();
        let (_, before) = recover(dir.path()).unwrap();
        assert!(before.iter().all(|r| r.carried == 0), "{before:?}");
        // A resume of one target refuses target 2's three: its segments stay (they hold target 0's
        // live episodes), and the new segment logs the three again.
        let mut one = EpisodeStore::new(Retention::Fifo, 50, 1);
        open_log(&plan(Expect { num_targets: Some(1), ..Expect::any() }, true), &mut one).unwrap().unwrap().finish().unwrap();
        assert_eq!(one.len(), 3);
        let (_, after) = recover(dir.path()).unwrap();
        assert_eq!(after.len(), before.len() + 1);
        assert_eq!((after.last().unwrap().episodes, after.last().unwrap().carried), (3, 3), "{after:?}");
        assert_eq!(after.iter().map(|r| r.episodes - r.carried).sum::<usize>(), 6);
    }

    #[test]
    fn a_resume_that_refuses_the_logged_episodes_keeps_them_in_the_log() {
        let dir = tempfile::tempdir().unwrap();
        let config = ReplayConfig { capacity: 50, retention: Retention::Fifo, persist: true, segment_chunks: 2, ..Default::default() };
        let plan = |obs_len| ReplayPlan { run_id: "t".into(), seed: 1, expect: Expect { obs_len: Some(obs_len), ..Expect::any() }, config: config.clone(), episodes_dir: dir.path().into(), resume: true, host: 0 };
        let mut store = EpisodeStore::new(Retention::Fifo, 50, 1);
        let mut log = open_log(&ReplayPlan { resume: false, ..plan(2) }, &mut store).unwrap().unwrap();
        for _ in 0..6 {
            offer(&mut store, 0);
            log.submit(&mut store).unwrap();
        }
        log.finish().unwrap();
        assert!(segments(dir.path()).len() >= 3);
        // Resumes under another world's shape (`--set run.world=…` by mistake, or a stricter
        // build) serve none of them and log them again in each new segment: the old segments go,
        // the episodes stay, and the log stays bounded.
        for round in 0..4 {
            let mut wrong = EpisodeStore::new(Retention::Fifo, 50, 1);
            let mut log = open_log(&plan(5), &mut wrong).unwrap().unwrap();
            assert_eq!((wrong.len(), log.acknowledged()), (0, 0), "round {round}: carried copies are no new episodes");
            log.finish().unwrap();
            assert_eq!(segments(dir.path()).len(), 1, "round {round}");
        }
        // The run's own world gets every episode back, as it was.
        let mut right = EpisodeStore::new(Retention::Fifo, 50, 1);
        open_log(&plan(2), &mut right).unwrap().unwrap().finish().unwrap();
        assert_eq!(contents(&right), contents(&store));
        // The left-out episodes keep their numbers: a store that served none of them numbers
        // its next episode after them (a reused number would shadow one of them at a resume).
        let mut wrong = EpisodeStore::new(Retention::Fifo, 50, 1);
        open_log(&plan(5), &mut wrong).unwrap().unwrap().finish().unwrap();
        let last = store.tables[0].iter_keyed().map(|(_, e)| e.seq).max().unwrap();
        offer(&mut wrong, 0);
        assert_eq!(wrong.tables[0].iter_keyed().map(|(_, e)| e.seq).collect::<Vec<_>>(), [last + 1]);
    }
}
