//! The episode store: a [`Table`] per target, each a retention policy's ordering plus a quota.
//!
//! Every retention policy here is "keep the `quota` episodes with the greatest [`RetentionKey`]":
//! * [`Retention::Optimal`] — the key is (return, then shorter, then newer); only successful episodes
//!   are admitted. Keeps the best episodes of each target (OPR's optimal-episode storage).
//! * [`Retention::Reservoir`] — the key is a uniform random number: keeping the largest k keys of a
//!   stream is a uniform sample of everything offered (bottom-k reservoir sampling).
//! * [`Retention::Fifo`] — the key is the arrival number: the newest are kept.
//!
//! Quotas: a total budget of `capacity` episodes split evenly over the targets seen so far (m/n each,
//! the remainder to the earliest targets). When a new target appears every quota shrinks and each
//! table evicts its lowest keys. The store knows nothing of transport. Never called concurrently.

use opr_proto::traj::TrajView;
use opr_proto::{AlignedBuf, MAX_TARGETS};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::collections::{BTreeSet, HashMap};

pub use opr_proto::stats::Retention;

/// Total order of episodes within a table: the table keeps the greatest keys.
pub type RetentionKey = (u64, u64);

/// Maps an f32 to a u32 with the same order (for keys).
fn ordered_bits(x: f32) -> u32 {
    let b = x.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// A logged episode [`EpisodeStore::restore`] left out, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct SkippedEpisode {
    pub seq: u64,
    pub reason: String,
    /// Where its first record is in the records restored.
    pub record: usize,
}

/// A stored episode: its validated message bytes and what retention and stats need.
#[derive(Clone, Debug)]
pub struct StoredEpisode {
    pub bytes: AlignedBuf,
    pub target: u32,
    pub episode_return: f32,
    pub len: u32,
    pub success: bool,
    pub seq: u64,
}

impl StoredEpisode {
    pub fn from_view(v: &TrajView, seq: u64) -> Self {
        Self {
            bytes: AlignedBuf::from_bytes(v.bytes()),
            target: v.header.target_id,
            episode_return: v.header.episode_return,
            len: v.shape.steps as u32,
            success: v.success(),
            seq,
        }
    }
}

/// What happened to an offered episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Offer {
    Stored,
    /// Stored, and the lowest-key episode was evicted to make room.
    Replaced,
    /// Not admitted (unsuccessful under optimal retention, or not better than the worst stored).
    Refused,
}

/// A change to the store, in the order it happened: what the episode log records.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreEvent {
    TargetAdded(u32),
    Stored { seq: u64, key: RetentionKey, target: u32 },
    Evicted { seq: u64, target: u32 },
}

/// One target's episodes. Insert and evict O(log n), uniform sample O(1).
#[derive(Debug, Default)]
pub struct Table {
    slots: Vec<Option<(RetentionKey, StoredEpisode)>>,
    by_seq: HashMap<u64, usize>,
    free: Vec<usize>,
    order: BTreeSet<(RetentionKey, usize)>,
    /// Occupied slots, dense, for uniform sampling.
    live: Vec<usize>,
    live_pos: Vec<usize>,
    pub quota: usize,
    pub bytes: u64,
    pub evictions: u64,
    pub offered: u64,
    pub seen: bool,
    return_sum: f64,
    length_sum: f64,
    successes: u64,
}

impl Table {
    pub fn len(&self) -> usize {
        self.live.len()
    }
    pub fn is_empty(&self) -> bool {
        self.live.is_empty()
    }

    fn insert(&mut self, key: RetentionKey, ep: StoredEpisode) {
        self.bytes += ep.bytes.len() as u64;
        self.return_sum += ep.episode_return as f64;
        self.length_sum += ep.len as f64;
        self.successes += ep.success as u64;
        let slot = match self.free.pop() {
            Some(s) => s,
            None => {
                self.slots.push(None);
                self.live_pos.push(0);
                self.slots.len() - 1
            }
        };
        self.by_seq.insert(ep.seq, slot);
        self.slots[slot] = Some((key, ep));
        self.order.insert((key, slot));
        self.live_pos[slot] = self.live.len();
        self.live.push(slot);
    }

    /// Removes the lowest-key episode. O(log n).
    fn evict_lowest(&mut self) -> Option<StoredEpisode> {
        let (_, slot) = *self.order.first()?;
        self.remove_slot(slot)
    }

    /// Removes the episode with arrival number `seq`, if stored. O(log n).
    pub fn remove_seq(&mut self, seq: u64) -> Option<StoredEpisode> {
        let slot = *self.by_seq.get(&seq)?;
        self.remove_slot(slot)
    }

    pub fn get_seq(&self, seq: u64) -> Option<&StoredEpisode> {
        self.by_seq.get(&seq).and_then(|&s| self.slots[s].as_ref()).map(|(_, e)| e)
    }

    fn remove_slot(&mut self, slot: usize) -> Option<StoredEpisode> {
        let (key, ep) = self.slots[slot].take()?;
        self.order.remove(&(key, slot));
        self.by_seq.remove(&ep.seq);
        let pos = self.live_pos[slot];
        self.live.swap_remove(pos);
        if pos < self.live.len() {
            self.live_pos[self.live[pos]] = pos;
        }
        self.free.push(slot);
        self.bytes -= ep.bytes.len() as u64;
        self.return_sum -= ep.episode_return as f64;
        self.length_sum -= ep.len as f64;
        self.successes -= ep.success as u64;
        self.evictions += 1;
        Some(ep)
    }

    fn lowest_key(&self) -> Option<RetentionKey> {
        self.order.first().map(|(k, _)| *k)
    }

    /// Offers an episode under key `key`: admitted when there is room or when it outranks the
    /// lowest. Returns the outcome and the evicted episode's seq.
    fn offer(&mut self, key: RetentionKey, ep: StoredEpisode) -> (Offer, Option<u64>) {
        self.offered += 1;
        if self.quota == 0 {
            return (Offer::Refused, None);
        }
        if self.len() < self.quota {
            self.insert(key, ep);
            return (Offer::Stored, None);
        }
        match self.lowest_key() {
            Some(low) if key > low => {
                let evicted = self.evict_lowest().map(|e| e.seq);
                self.insert(key, ep);
                (Offer::Replaced, evicted)
            }
            _ => (Offer::Refused, None),
        }
    }

    /// Evicts the lowest keys until the table fits its quota; returns their seqs.
    fn shrink_to_quota(&mut self) -> Vec<u64> {
        let mut out = Vec::new();
        while self.len() > self.quota {
            match self.evict_lowest() {
                Some(e) => out.push(e.seq),
                None => break,
            }
        }
        out
    }

    /// A uniformly drawn stored episode. O(1).
    pub fn sample(&self, rng: &mut StdRng) -> Option<&StoredEpisode> {
        if self.live.is_empty() {
            return None;
        }
        let slot = self.live[rng.random_range(0..self.live.len())];
        self.slots[slot].as_ref().map(|(_, e)| e)
    }

    /// Stored episodes with their keys, lowest key first.
    pub fn iter_keyed(&self) -> impl Iterator<Item = (RetentionKey, &StoredEpisode)> {
        self.order.iter().map(|(_, s)| {
            let (k, e) = self.slots[*s].as_ref().expect("ordered slot is occupied");
            (*k, e)
        })
    }

    /// Stored episodes, best key first (the order retention keeps them in).
    pub fn iter_best_first(&self) -> impl Iterator<Item = &StoredEpisode> {
        self.order.iter().rev().map(|(_, s)| &self.slots[*s].as_ref().expect("ordered slot is occupied").1)
    }

    pub fn mean_return(&self) -> f64 {
        if self.is_empty() { 0.0 } else { self.return_sum / self.len() as f64 }
    }
    pub fn mean_length(&self) -> f64 {
        if self.is_empty() { 0.0 } else { self.length_sum / self.len() as f64 }
    }
    pub fn success_share(&self) -> f64 {
        if self.is_empty() { 0.0 } else { self.successes as f64 / self.len() as f64 }
    }
}

/// All tables of a replay server.
#[derive(Debug)]
pub struct EpisodeStore {
    pub retention: Retention,
    pub capacity: usize,
    pub tables: Vec<Table>,
    seq: u64,
    /// The run's seed: the reservoir's key stream is drawn from it and, after a restore, from the
    /// last sequence number too (a restarted server must not draw the keys its first life drew).
    seed: u64,
    rng: StdRng,
    journal: Vec<StoreEvent>,
    /// Targets in the order they were added (quotas follow from it).
    order: Vec<u32>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum StoreError {
    #[error("target {0} is outside 0..{MAX_TARGETS}")]
    TargetOutOfRange(u32),
}

impl EpisodeStore {
    pub fn new(retention: Retention, capacity: usize, seed: u64) -> Self {
        Self { retention, capacity, tables: (0..MAX_TARGETS).map(|_| Table::default()).collect(), seq: 0, seed, rng: StdRng::seed_from_u64(seed), journal: Vec::new(), order: Vec::new() }
    }

    pub fn targets_seen(&self) -> usize {
        self.tables.iter().filter(|t| t.seen).count()
    }

    pub fn len(&self) -> usize {
        self.tables.iter().map(Table::len).sum()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// m/n per seen target, the remainder to the earliest. O(targets).
    fn rebalance(&mut self) {
        let n = self.targets_seen();
        if n == 0 {
            return;
        }
        let (each, mut extra) = (self.capacity / n, self.capacity % n);
        for (i, t) in self.tables.iter_mut().enumerate().filter(|(_, t)| t.seen) {
            t.quota = each + (extra > 0) as usize;
            extra = extra.saturating_sub(1);
            for seq in t.shrink_to_quota() {
                self.journal.push(StoreEvent::Evicted { seq, target: i as u32 });
            }
        }
    }

    /// Makes `target` known (it gets a quota; the others shrink) without storing anything.
    pub fn add_target(&mut self, target: u32) -> Result<(), StoreError> {
        let t = self.tables.get_mut(target as usize).ok_or(StoreError::TargetOutOfRange(target))?;
        if !t.seen {
            t.seen = true;
            self.order.push(target);
            self.journal.push(StoreEvent::TargetAdded(target));
            self.rebalance();
        }
        Ok(())
    }

    /// Targets in the order they got a quota.
    pub fn target_order(&self) -> Vec<u32> {
        self.order.clone()
    }

    /// Events since the last call, in order (for the episode log).
    pub fn take_journal(&mut self) -> Vec<StoreEvent> {
        std::mem::take(&mut self.journal)
    }

    /// The message bytes of a stored episode.
    pub fn episode_bytes(&self, target: u32, seq: u64) -> Option<&[u8]> {
        self.tables.get(target as usize)?.get_seq(seq).map(|e| e.bytes.as_bytes())
    }

    /// Rebuilds the store from its log, record by record, in order. Records that no longer apply
    /// (an eviction of an episode a rebalance already evicted) are no-ops. A logged episode that
    /// does not parse as `expect` (another world's shape, a record of an older rule) is left out
    /// and counted, as a damaged chunk's episodes are: the rest is served. Returns those skipped.
    pub fn restore(&mut self, records: &[crate::persist::LogRecord], expect: &opr_proto::traj::Expect) -> Result<Vec<SkippedEpisode>, String> {
        use crate::persist::LogRecord;
        let mut skipped = Vec::new();
        let mut skipped_seqs = std::collections::HashSet::new();
        let mut refused_by_retention = 0;
        for (record, r) in records.iter().enumerate() {
            match r {
                LogRecord::Target(t) => self.add_target(*t).map_err(|e| e.to_string())?,
                LogRecord::Episode { seq, key, bytes } => {
                    // Its number is taken whether it is served or not: a new episode must not reuse it.
                    self.seq = self.seq.max(*seq);
                    let buf = AlignedBuf::from_bytes(bytes);
                    let view = match TrajView::parse(buf.as_bytes(), expect) {
                        Ok(view) => view,
                        Err(reject) => {
                            // The log carries it forward (a copy per segment), so it is listed once.
                            if skipped_seqs.insert(*seq) {
                                skipped.push(SkippedEpisode { seq: *seq, reason: reject.to_string(), record });
                            }
                            continue;
                        }
                    };
                    let ep = StoredEpisode::from_view(&view, *seq);
                    self.add_target(ep.target).map_err(|e| e.to_string())?;
                    // A segment copied beside itself logs every episode twice: keep one.
                    if self.tables[ep.target as usize].get_seq(*seq).is_some() {
                        continue;
                    }
                    // Ranked as this run's retention ranks it (the log may be of another).
                    let Some(key) = self.restored_key(*key, &ep) else {
                        refused_by_retention += 1;
                        continue;
                    };
                    self.tables[ep.target as usize].insert(key, ep);
                }
                LogRecord::Eviction { seq, target } => {
                    if let Some(t) = self.tables.get_mut(*target as usize) {
                        t.remove_seq(*seq);
                    }
                    self.seq = self.seq.max(*seq);
                }
            }
        }
        if refused_by_retention > 0 {
            tracing::info!("{refused_by_retention} logged unsuccessful episode(s) not kept: optimal retention keeps successes only (the log was kept under another retention)");
        }
        self.journal.clear();
        self.rng = StdRng::seed_from_u64(self.seed ^ self.seq.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        // An eviction lost with a damaged chunk would leave its table over quota for good: shrink
        // now, and keep those evictions in the journal so the log records them.
        self.rebalance();
        Ok(skipped)
    }

    /// The key of a logged episode under this store's retention. Optimal and FIFO keys follow
    /// from the episode, so they are computed again: a log kept under another retention is then
    /// ranked as this one ranks (a FIFO key would otherwise sit below every random rank, or a
    /// random rank above every newer FIFO key, for good). A reservoir keeps its logged rank unless
    /// the log was another retention's.
    fn restored_key(&mut self, logged: RetentionKey, ep: &StoredEpisode) -> Option<RetentionKey> {
        let deterministic = |r| Self::ranked(r, ep);
        match self.retention {
            Retention::Reservoir if logged.1 == ep.seq && Some(logged) != deterministic(Retention::Optimal) => Some(logged),
            Retention::Reservoir => self.key(ep),
            r => deterministic(r),
        }
    }

    /// The key of a retention that ranks by the episode alone (`None` for the reservoir).
    fn ranked(retention: Retention, ep: &StoredEpisode) -> Option<RetentionKey> {
        match retention {
            Retention::Optimal if !ep.success => None,
            Retention::Optimal => Some((((ordered_bits(ep.episode_return) as u64) << 32) | (u32::MAX - ep.len) as u64, ep.seq)),
            Retention::Fifo => Some((ep.seq, 0)),
            Retention::Reservoir => None,
        }
    }

    fn key(&mut self, ep: &StoredEpisode) -> Option<RetentionKey> {
        match self.retention {
            Retention::Reservoir => Some((self.rng.random(), ep.seq)),
            r => Self::ranked(r, ep),
        }
    }

    /// Offers a validated episode. O(log n).
    pub fn offer(&mut self, view: &TrajView) -> Result<Offer, StoreError> {
        self.add_target(view.header.target_id)?;
        self.seq += 1;
        let ep = StoredEpisode::from_view(view, self.seq);
        let table_idx = ep.target as usize;
        let (seq, target) = (ep.seq, ep.target);
        match self.key(&ep) {
            Some(key) => {
                let (outcome, evicted) = self.tables[table_idx].offer(key, ep);
                if let Some(old) = evicted {
                    self.journal.push(StoreEvent::Evicted { seq: old, target });
                }
                if outcome != Offer::Refused {
                    self.journal.push(StoreEvent::Stored { seq, key, target });
                }
                Ok(outcome)
            }
            None => {
                self.tables[table_idx].offered += 1;
                Ok(Offer::Refused)
            }
        }
    }

    /// `count` episodes drawn uniformly (with replacement) over the stored episodes of the targets in
    /// `mask`. O(count · targets).
    pub fn sample(&mut self, mask: u64, count: usize, rng: &mut StdRng) -> Vec<&StoredEpisode> {
        let sizes: Vec<usize> = (0..MAX_TARGETS).map(|t| if mask >> t & 1 == 1 { self.tables[t].len() } else { 0 }).collect();
        let total: usize = sizes.iter().sum();
        if total == 0 {
            return Vec::new();
        }
        let mut out = Vec::with_capacity(count);
        for _ in 0..count {
            let mut u = rng.random_range(0..total);
            let t = sizes.iter().position(|&s| if u < s { true } else { u -= s; false }).expect("u < total");
            if let Some(ep) = self.tables[t].sample(rng) {
                out.push(ep);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opr_proto::traj::{Expect, ObsDtype, TrajKind, TrajShape, TrajWriter, FLAG_DONE, FLAG_SUCCESS};

    fn episode(target: u32, ret: f32, len: usize, success: bool) -> AlignedBuf {
        let shape = TrajShape { agents: 1, steps: len, obs_len: 2, obs_dtype: ObsDtype::U8, num_actions: 2, state_len: 0 };
        let mut buf = AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, shape).unwrap();
        w.set_meta(target, 0, 0);
        w.set_episode_summary(ret, len as f32, success);
        for t in 0..len {
            // The whole return on the last step: the rewards add up to `ret` exactly.
            let (reward, flags) = if t + 1 == len { (ret, if success { FLAG_DONE | FLAG_SUCCESS } else { FLAG_DONE }) } else { (0.0, 0) };
            w.set_step(t, 0, 1, &[0u8, 1], 0, reward, flags, &[0.5, 0.5], &[0.0, 0.0]);
        }
        w.set_bootstrap_obs(0, &[0u8, 0]);
        buf
    }

    fn offer(s: &mut EpisodeStore, target: u32, ret: f32, len: usize, success: bool) -> Offer {
        let b = episode(target, ret, len, success);
        let v = TrajView::parse(b.as_bytes(), &Expect::any()).unwrap();
        s.offer(&v).unwrap()
    }

    fn returns(t: &Table) -> Vec<f32> {
        t.iter_best_first().map(|e| e.episode_return).collect()
    }

    #[test]
    fn optimal_keeps_the_best_successful_and_prefers_shorter() {
        let mut s = EpisodeStore::new(Retention::Optimal, 3, 0);
        assert_eq!(offer(&mut s, 0, 9.0, 5, false), Offer::Refused);
        for r in [1.0, 5.0, 3.0] {
            assert_eq!(offer(&mut s, 0, r, 5, true), Offer::Stored);
        }
        assert_eq!(offer(&mut s, 0, 0.5, 5, true), Offer::Refused);
        assert_eq!(offer(&mut s, 0, 4.0, 5, true), Offer::Replaced);
        assert_eq!(returns(&s.tables[0]), vec![5.0, 4.0, 3.0]);
        // equal return: the shorter wins over the longer
        assert_eq!(offer(&mut s, 0, 3.0, 2, true), Offer::Replaced);
        let t = &s.tables[0];
        assert_eq!(t.iter_best_first().map(|e| e.len).collect::<Vec<_>>(), vec![5, 5, 2]);
        assert_eq!(t.evictions, 2);
    }

    #[test]
    fn quotas_split_m_over_n_and_rebalance_evicts_the_worst() {
        let mut s = EpisodeStore::new(Retention::Optimal, 4, 0);
        for r in [1.0, 2.0, 3.0, 4.0] {
            offer(&mut s, 0, r, 3, true);
        }
        assert_eq!(s.tables[0].len(), 4);
        offer(&mut s, 1, 7.0, 3, true);
        assert_eq!((s.tables[0].quota, s.tables[1].quota), (2, 2));
        assert_eq!(returns(&s.tables[0]), vec![4.0, 3.0]);
        offer(&mut s, 2, 7.0, 3, true);
        assert_eq!((s.tables[0].quota, s.tables[1].quota, s.tables[2].quota), (2, 1, 1));
        assert_eq!(s.len(), 4);
    }

    #[test]
    fn fifo_keeps_newest_and_reservoir_is_uniform() {
        let mut s = EpisodeStore::new(Retention::Fifo, 2, 0);
        for r in [1.0, 2.0, 3.0] {
            offer(&mut s, 0, r, 3, false);
        }
        let mut kept = returns(&s.tables[0]);
        kept.sort_by(f32::total_cmp);
        assert_eq!(kept, vec![2.0, 3.0]);

        // Reservoir of 10 over 100 offered: each item kept with p = 0.1; over 400 runs the first
        // item's count is ~40 (binomial sd ~6).
        let mut first_kept = 0;
        for seed in 0..400 {
            let mut s = EpisodeStore::new(Retention::Reservoir, 10, seed);
            for i in 0..100 {
                offer(&mut s, 0, i as f32, 3, false);
            }
            assert_eq!(s.tables[0].len(), 10);
            first_kept += s.tables[0].iter_best_first().any(|e| e.episode_return == 0.0) as u32;
        }
        assert!((20..=60).contains(&first_kept), "{first_kept}");
    }

    #[test]
    fn a_log_that_lost_an_eviction_rebuilds_a_store_within_quota_and_logs_the_eviction() {
        use crate::persist::LogRecord;
        let mut s = EpisodeStore::new(Retention::Fifo, 2, 0);
        let mut records = vec![LogRecord::Target(0)];
        for i in 0..3 {
            offer(&mut s, 0, i as f32, 3, true);
            for e in s.take_journal() {
                if let StoreEvent::Stored { seq, key, target } = e {
                    records.push(LogRecord::Episode { seq, key, bytes: s.episode_bytes(target, seq).unwrap().to_vec() });
                }
                // The eviction records are "lost" (a damaged chunk): not pushed.
            }
        }
        let mut r = EpisodeStore::new(Retention::Fifo, 2, 0);
        r.restore(&records, &Expect::any()).unwrap();
        assert_eq!(r.tables[0].len(), 2, "over quota after restore");
        assert_eq!(r.take_journal(), vec![StoreEvent::Evicted { seq: 1, target: 0 }]);
    }

    /// The store's log as records (every event, in order).
    fn log_records(s: &mut EpisodeStore, records: &mut Vec<crate::persist::LogRecord>) {
        use crate::persist::LogRecord;
        for e in s.take_journal() {
            records.push(match e {
                StoreEvent::TargetAdded(t) => LogRecord::Target(t),
                StoreEvent::Stored { seq, key, target } => LogRecord::Episode { seq, key, bytes: s.episode_bytes(target, seq).unwrap().to_vec() },
                StoreEvent::Evicted { seq, target } => LogRecord::Eviction { seq, target },
            });
        }
    }

    /// A restarted reservoir draws new ranks, not its first life's again (the n-th episode after
    /// a restart got the n-th rank of the first, so the store was no uniform sample).
    #[test]
    fn a_restored_reservoir_does_not_repeat_its_ranks() {
        let mut s = EpisodeStore::new(Retention::Reservoir, 50, 7);
        let mut records = Vec::new();
        for i in 0..200 {
            offer(&mut s, 0, i as f32, 3, false);
            log_records(&mut s, &mut records);
        }
        let first_life: std::collections::HashSet<u64> = records.iter().filter_map(|r| if let crate::persist::LogRecord::Episode { key, .. } = r { Some(key.0) } else { None }).collect();
        let mut r = EpisodeStore::new(Retention::Reservoir, 50, 7);
        r.restore(&records, &Expect::any()).unwrap();
        assert_eq!(r.tables[0].iter_keyed().map(|(k, _)| k).collect::<Vec<_>>(), s.tables[0].iter_keyed().map(|(k, _)| k).collect::<Vec<_>>(), "the logged ranks are kept");
        let mut second_life = Vec::new();
        for i in 0..200 {
            offer(&mut r, 0, i as f32, 3, false);
            second_life.extend(r.take_journal().into_iter().filter_map(|e| if let StoreEvent::Stored { key, .. } = e { Some(key.0) } else { None }));
        }
        assert!(!second_life.is_empty());
        assert!(second_life.iter().all(|k| !first_life.contains(k)), "ranks drawn again after the restart");
    }

    /// A log kept under one retention, resumed under another, is ranked as the new one ranks.
    #[test]
    fn a_log_resumed_under_another_retention_is_ranked_by_the_new_one() {
        let log_of = |retention, seed| {
            let mut records = Vec::new();
            let mut s = EpisodeStore::new(retention, 20, seed);
            for i in 0..20 {
                offer(&mut s, 0, i as f32, 3, i % 4 != 0);
                log_records(&mut s, &mut records);
            }
            records
        };
        // Reservoir → FIFO: the newest episodes push the restored ones out (their random ranks
        // sat above every FIFO key, so every new episode was refused for good).
        let mut f = EpisodeStore::new(Retention::Fifo, 20, 3);
        f.restore(&log_of(Retention::Reservoir, 3), &Expect::any()).unwrap();
        for i in 0..20 {
            offer(&mut f, 0, 100.0 + i as f32, 3, false);
        }
        assert!(returns(&f.tables[0]).iter().all(|&r| r >= 100.0), "{:?}", returns(&f.tables[0]));
        // FIFO → optimal: the best successful ones, by return; the unsuccessful are not kept
        // (optimal retention would not have kept them) and not named as refused.
        let mut o = EpisodeStore::new(Retention::Optimal, 5, 3);
        assert_eq!(o.restore(&log_of(Retention::Fifo, 3), &Expect::any()).unwrap(), vec![]);
        let mut kept = returns(&o.tables[0]);
        kept.sort_by(f32::total_cmp);
        assert_eq!(kept, vec![14.0, 15.0, 17.0, 18.0, 19.0]);
    }

    /// A log holding an episode of another world's shape (a run resumed with another `run.world`)
    /// and one whose summary its steps do not bear out (logged by a version that did not check it):
    /// each is left out and named, and the others are served.
    #[test]
    fn a_restore_leaves_out_and_names_the_logged_episodes_not_of_the_expected_shape() {
        use crate::persist::LogRecord;
        let ours = |seq| LogRecord::Episode { seq, key: (seq, 0), bytes: episode(0, 1.0, 3, true).as_bytes().to_vec() };
        let written = |shape: TrajShape, claimed: f32| {
            let mut buf = AlignedBuf::zeroed(shape.total_len());
            let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, shape).unwrap();
            w.set_episode_summary(claimed, 3.0, false);
            for t in 0..3 {
                w.set_step(t, 0, 1, &vec![0u8; shape.obs_len], 0, 0.5, 0, &[0.5, 0.5], &[0.0, 0.0]);
            }
            buf.as_bytes().to_vec()
        };
        let other = TrajShape { agents: 1, steps: 3, obs_len: 5, obs_dtype: ObsDtype::U8, num_actions: 2, state_len: 0 };
        let forged = written(TrajShape { obs_len: 2, ..other }, 9.0);
        let records = vec![
            LogRecord::Target(0),
            ours(1),
            LogRecord::Episode { seq: 2, key: (2, 0), bytes: written(other, 1.5) },
            ours(3),
            LogRecord::Episode { seq: 4, key: (4, 0), bytes: forged },
        ];
        let mut r = EpisodeStore::new(Retention::Fifo, 10, 0);
        let expect = Expect { obs_len: Some(2), num_actions: Some(2), ..Expect::any() };
        let skipped = r.restore(&records, &expect).unwrap();
        assert_eq!(skipped.iter().map(|s| s.seq).collect::<Vec<_>>(), [2, 4]);
        assert!(skipped[0].reason.contains("obs_len 5"), "{}", skipped[0].reason);
        assert!(skipped[1].reason.contains("episode return 9"), "{}", skipped[1].reason);
        assert_eq!(r.tables[0].iter_best_first().map(|e| e.seq).collect::<std::collections::BTreeSet<_>>(), [1, 3].into());
        // Without a shape to hold them to, the other world's comes back too; the forged one does not.
        let skipped = EpisodeStore::new(Retention::Fifo, 10, 0).restore(&records, &Expect::any()).unwrap();
        assert_eq!(skipped.iter().map(|s| s.seq).collect::<Vec<_>>(), [4]);
    }

    #[test]
    fn a_store_rebuilt_from_its_log_equals_the_original() {
        use crate::persist::{recover, EpisodeLog};
        let dir = tempfile::tempdir().unwrap();
        let mut s = EpisodeStore::new(Retention::Optimal, 5, 0);
        let mut log = EpisodeLog::create(dir.path()).unwrap();
        for i in 0..40 {
            offer(&mut s, (i % 3) as u32, (i * 7 % 11) as f32, 3 + i % 4, i % 5 != 0);
            for e in s.take_journal() {
                let bytes = match e {
                    StoreEvent::Stored { seq, target, .. } => s.episode_bytes(target, seq).map(|b| b.to_vec()),
                    _ => None,
                };
                log.append(&e, bytes.as_deref()).unwrap();
            }
            if i % 7 == 0 {
                log.commit().unwrap();
            }
        }
        log.commit().unwrap();
        // No finish(): the server was killed. Everything committed is recovered.
        let (records, reports) = recover(dir.path()).unwrap();
        assert_eq!(reports[0].torn_tail, None);
        let mut r = EpisodeStore::new(Retention::Optimal, 5, 0);
        r.restore(&records, &Expect::any()).unwrap();
        for t in 0..3 {
            let a: Vec<u64> = s.tables[t].iter_best_first().map(|e| e.seq).collect();
            let b: Vec<u64> = r.tables[t].iter_best_first().map(|e| e.seq).collect();
            assert_eq!(a, b, "target {t}");
            assert_eq!(s.tables[t].quota, r.tables[t].quota);
            assert_eq!(s.tables[t].bytes, r.tables[t].bytes);
        }
        // A torn tail: cut the file inside its last chunk. Everything before is recovered.
        let seg = crate::persist::segments(dir.path())[0].clone();
        let full = std::fs::read(&seg).unwrap();
        for cut in [full.len() - 10, full.len() / 2] {
            std::fs::write(&seg, &full[..cut]).unwrap();
            let (partial, reports) = recover(dir.path()).unwrap();
            assert!(reports[0].torn_tail.is_some(), "cut at {cut}: tear not detected");
            assert!(partial[..] == records[..partial.len()], "cut at {cut}: not a prefix");
            if cut == full.len() / 2 {
                assert!(partial.len() < records.len());
            }
        }
    }

    #[test]
    fn sampling_is_uniform_over_requested_targets() {
        let mut s = EpisodeStore::new(Retention::Fifo, 30, 0);
        for i in 0..10 {
            offer(&mut s, 0, i as f32, 3, true);
            offer(&mut s, 1, 100.0 + i as f32, 3, true);
        }
        let mut rng = StdRng::seed_from_u64(1);
        let got = s.sample(0b10, 200, &mut rng);
        assert_eq!(got.len(), 200);
        assert!(got.iter().all(|e| e.target == 1));
        let got = s.sample(0b11, 2000, &mut rng);
        let from0 = got.iter().filter(|e| e.target == 0).count();
        assert!((850..1150).contains(&from0), "{from0}");
        assert!(s.sample(0b100, 5, &mut rng).is_empty());
    }
}
