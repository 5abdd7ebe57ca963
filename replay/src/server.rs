//! The replay server process: the only module of this crate that touches iceoryx2.
//!
//! One loop: drain the episodes topic (validate → offer), answer sample and stats requests, publish
//! status. Actors publish into a 64-deep lossless buffer and never wait for an answer, so answering a
//! request never stalls them; the loop waits on the replay wake-up event when idle.

use opr_proto::ConfigError;
use crate::log_thread::{open_log, LogWriter};
use crate::store::{EpisodeStore, Retention, StoredEpisode};
use crate::transitions::TransitionTable;
use opr_proto::bus::{topic, wait_for, Bus};
use opr_proto::sample::{write_reply_header, SampleRequest, REPLY_START, STATUS_EMPTY, STATUS_OK, STATUS_REJECTED};
use opr_proto::stats::{StatsReply, TargetStats, MAX_PROCESSES};
use opr_proto::status::{rss_bytes, ProcessStatus, Role};
use opr_proto::traj::{Expect, TrajView};
use opr_proto::{RejectCounts, MAX_TARGETS};
use rand::{rngs::StdRng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The `[replay]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Total episode budget m, split m/n over the n targets seen.
    pub capacity: usize,
    pub retention: Retention,
    /// Log every stored episode and eviction to MCAP in `<run>/episodes/` (see `persist`).
    pub persist: bool,
    /// Commits (MCAP chunks) per log segment before a new one starts; bounds the writer's memory.
    pub segment_chunks: u64,
    /// DQN's replay: the most transitions (env steps) kept from the actors' rollout chunks, oldest
    /// evicted first, sampled uniformly; 0: no transitions kept. Held in memory only.
    pub transitions: usize,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self { capacity: 50_000, retention: Retention::Optimal, persist: true, segment_chunks: 4096, transitions: 0 }
    }
}

impl ReplayConfig {
    /// The largest budget accepted: far more episodes than memory holds; a larger number is a typo.
    pub const MAX_CAPACITY: usize = 100_000_000;
    /// The writer keeps an index entry (≈ 100 bytes) per chunk of the open segment in memory.
    pub const MAX_SEGMENT_CHUNKS: u64 = 1_000_000;

    /// Checks every numeric key's range; the message names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.capacity == 0 {
            return Err(ConfigError::new("replay.capacity", "must be at least 1"));
        }
        if self.capacity > Self::MAX_CAPACITY {
            return Err(ConfigError::new("replay.capacity", format!("{} is more than the {} episodes allowed", self.capacity, Self::MAX_CAPACITY)));
        }
        if self.transitions > Self::MAX_CAPACITY {
            return Err(ConfigError::new("replay.transitions", format!("{} is more than the {} transitions allowed", self.transitions, Self::MAX_CAPACITY)));
        }
        if self.segment_chunks == 0 {
            return Err(ConfigError::new("replay.segment_chunks", "must be at least 1"));
        }
        if self.segment_chunks > Self::MAX_SEGMENT_CHUNKS {
            return Err(ConfigError::new("replay.segment_chunks", format!("{} is more than the {} chunks a segment may have (the writer indexes each in memory)", self.segment_chunks, Self::MAX_SEGMENT_CHUNKS)));
        }
        Ok(())
    }
}

#[derive(Clone, Debug)]
pub struct ReplayPlan {
    pub run_id: String,
    pub seed: u64,
    /// What the run's world's episodes (and, for DQN, chunks) look like: others are rejected, and
    /// left out of a resumed log.
    pub expect: Expect,
    pub config: ReplayConfig,
    /// Where the episode log lives (`<run>/episodes`).
    pub episodes_dir: std::path::PathBuf,
    /// Rebuild the tables from the episode log before serving.
    pub resume: bool,
    /// This host's index in the cluster (0 on one host), stamped on the server's status.
    pub host: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Bus(#[from] opr_proto::bus::BusError),
    #[error("iceoryx2 {0}")]
    Send(String),
    #[error(transparent)]
    Persist(#[from] crate::persist::PersistError),
    #[error("{0}")]
    Resume(String),
    /// A fresh server on a folder that already holds an episode log: refused every time.
    #[error("{0}")]
    LogExists(String),
}

impl ReplayError {
    /// The disk is full, over quota or read-only: restarting the server cannot help.
    pub fn is_permanent(&self) -> bool {
        matches!(self, Self::Persist(e) if e.is_permanent()) || matches!(self, Self::LogExists(_))
    }
}

/// Counters and rates for stats.
struct Rates {
    start: Instant,
    inserts: u64,
    samples: u64,
    sampled_steps: u64,
    window_start: Instant,
    window_inserts: u64,
    window_samples: u64,
    insert_rate: f64,
    sample_rate: f64,
}

impl Rates {
    fn new() -> Self {
        let now = Instant::now();
        Self { start: now, inserts: 0, samples: 0, sampled_steps: 0, window_start: now, window_inserts: 0, window_samples: 0, insert_rate: 0.0, sample_rate: 0.0 }
    }
    /// Rates over windows of at least 2 s.
    fn roll(&mut self) {
        let dt = self.window_start.elapsed().as_secs_f64();
        if dt >= 2.0 {
            self.insert_rate = (self.inserts - self.window_inserts) as f64 / dt;
            self.sample_rate = (self.samples - self.window_samples) as f64 / dt;
            self.window_start = Instant::now();
            self.window_inserts = self.inserts;
            self.window_samples = self.samples;
        }
    }
}

pub fn stats_reply(store: &EpisodeStore, rates: &RatesView, rejects: &RejectCounts) -> StatsReply {
    let mut r = StatsReply::empty();
    r.retention = store.retention.as_u16();
    r.num_targets = store.targets_seen() as u32;
    r.capacity = store.capacity as u64;
    r.stored_total = store.len() as u64;
    for (i, t) in store.tables.iter().enumerate().take(MAX_TARGETS) {
        r.targets[i] = TargetStats {
            seen: t.seen as u32,
            _pad: 0,
            stored: t.len() as u64,
            quota: t.quota as u64,
            bytes: t.bytes,
            mean_return: t.mean_return(),
            mean_length: t.mean_length(),
            success_share: t.success_share(),
            evictions: t.evictions,
            offered: t.offered,
        };
        r.bytes_total += t.bytes;
    }
    r.inserts_total = rates.inserts;
    r.samples_total = rates.samples;
    r.sampled_steps_total = rates.sampled_steps;
    r.insert_rate = rates.insert_rate;
    r.sample_rate = rates.sample_rate;
    r.uptime_s = rates.uptime_s;
    r.rejected = rejects.0;
    r
}

/// The counters a stats reply reports.
pub struct RatesView {
    pub inserts: u64,
    pub samples: u64,
    pub sampled_steps: u64,
    pub insert_rate: f64,
    pub sample_rate: f64,
    pub uptime_s: f64,
}

impl Rates {
    fn view(&self) -> RatesView {
        RatesView {
            inserts: self.inserts,
            samples: self.samples,
            sampled_steps: self.sampled_steps,
            insert_rate: self.insert_rate,
            sample_rate: self.sample_rate,
            uptime_s: self.start.elapsed().as_secs_f64(),
        }
    }
}

/// The latest status of each process of the run (by pid) and when it arrived, for stats replies.
#[derive(Default)]
struct ProcessTable(Vec<(ProcessStatus, Instant)>);

impl ProcessTable {
    /// Processes silent this long are dropped from the table (they exited or were restarted).
    const FORGET_AFTER: Duration = Duration::from_secs(120);

    fn heard(&mut self, s: &ProcessStatus) {
        if s.validate().is_err() {
            return;
        }
        self.0.retain(|(p, at)| (p.host, p.pid) != (s.host, s.pid) && at.elapsed() < Self::FORGET_AFTER);
        self.0.push((*s, Instant::now()));
        if self.0.len() > MAX_PROCESSES {
            self.0.sort_by_key(|(_, at)| std::cmp::Reverse(*at));
            self.0.truncate(MAX_PROCESSES);
        }
    }

    fn fill(&self, reply: &mut StatsReply) {
        reply.num_processes = self.0.len().min(MAX_PROCESSES) as u32;
        for (i, (s, at)) in self.0.iter().take(MAX_PROCESSES).enumerate() {
            reply.processes[i] = *s;
            reply.heartbeat_age_ms[i] = at.elapsed().as_millis().min(u32::MAX as u128) as u32;
        }
    }
}

/// Keeps the chunks `chunks` holds now (at most 256) in `table`; whether there were any.
fn keep_transitions(table: &mut TransitionTable, chunks: &opr_proto::bus::BytesSubscriber, expect: &Expect, rejects: &mut RejectCounts) -> bool {
    let mut any = false;
    for _ in 0..256 {
        let Ok(Some(sample)) = chunks.receive() else { break };
        any = true;
        match TrajView::parse(sample.payload(), expect) {
            Ok(view) if view.kind == opr_proto::traj::TrajKind::Chunk => table.push(&view),
            Ok(_) => rejects.count(opr_proto::RejectReason::BadKind),
            Err(r) => {
                rejects.count(r.reason);
                tracing::warn!("chunk rejected: {r}");
            }
        }
    }
    any
}

/// The replay server's side of the sample service.
type SampleServer = iceoryx2::port::server::Server<opr_proto::bus::Ipc, SampleRequest, (), [u8], ()>;

/// A sample request as the server holds it while answering.
type SampleRequestIn = iceoryx2::active_request::ActiveRequest<opr_proto::bus::Ipc, SampleRequest, (), [u8], ()>;

/// Answers a (valid) request for transitions with one chunk of `window` steps per window of
/// transitions, written in place into the loaned reply; just the header (status EMPTY) when none
/// of those targets are kept, or their chunks are shorter than the window.
fn answer_transitions(table: Option<&TransitionTable>, req: &SampleRequest, request: &SampleRequestIn, rng: &mut StdRng, rates: &mut Rates) {
    let shape = table.and_then(|t| t.sample_shape(req.count as usize, req.window as usize));
    if let (Some(table), Some(shape)) = (table, shape) {
        let total = REPLY_START + shape.total_len();
        let Ok(mut response) = request.loan_slice_uninit(total) else {
            tracing::warn!("could not loan a {total}-byte sample reply");
            return;
        };
        // SAFETY: u8 has no invalid values; the header and the chunk cover all `total` bytes
        // before the response is sent.
        let buf = unsafe { &mut *(response.payload_mut() as *mut [core::mem::MaybeUninit<u8>] as *mut [u8]) };
        let sampled = table.sample_into(req.target_mask, req.count as usize, req.window as usize, rng, &mut buf[REPLY_START..]);
        if let Err(e @ (crate::transitions::TransitionError::MixedShapes(..) | crate::transitions::TransitionError::WindowTooLong { .. })) = &sampled {
            tracing::warn!("transitions not sampled: {e}");
        }
        if sampled.is_ok() {
            write_reply_header(&mut buf[..], 1, STATUS_OK);
            rates.samples += 1;
            rates.sampled_steps += (req.count * req.window) as u64;
            if let Err(e) = unsafe { response.assume_init() }.send() {
                tracing::warn!("sample reply not delivered: {e:?}");
            }
            return;
        }
    }
    let mut empty = [0u8; REPLY_START];
    write_reply_header(&mut empty, 0, STATUS_EMPTY);
    if let Err(e) = request.loan_slice_uninit(REPLY_START).map(|r| r.write_from_slice(&empty).send()) {
        tracing::warn!("sample reply not delivered: {e:?}");
    }
}

/// Answers every pending sample request; returns whether there were any. Called between bursts
/// of inserts too, so a learner's request waits for at most one burst (16 episodes), not a whole
/// drain of the episodes topic.
fn answer_sample_requests(sample_server: &SampleServer, store: &mut EpisodeStore, transitions: Option<&TransitionTable>, rng: &mut StdRng, rates: &mut Rates, rejects: &mut RejectCounts) -> bool {
    let mut any = false;
    while let Ok(Some(request)) = sample_server.receive() {
        any = true;
        let req = *request.payload();
        match req.validate() {
            Ok(()) if req.kind == SampleRequest::TRANSITIONS => answer_transitions(transitions, &req, &request, rng, rates),
            Ok(()) => answer_episodes(store.sample(req.target_mask, req.count as usize, rng), &req, &request, rates),
            Err(r) => {
                rejects.count(r.reason);
                tracing::warn!("sample request rejected: {r}");
                answer_episodes(Vec::new(), &req, &request, rates);
            }
        }
    }
    any
}

/// Answers a request for episodes with those `picked` (as many as fit `max_bytes`), copied
/// straight into the loaned reply.
fn answer_episodes(picked: Vec<&StoredEpisode>, req: &SampleRequest, request: &SampleRequestIn, rates: &mut Rates) {
    let mut total = REPLY_START;
    let mut n = 0;
    for ep in &picked {
        if req.max_bytes > 0 && total + ep.bytes.len() > req.max_bytes as usize && n > 0 {
            break;
        }
        total += ep.bytes.len();
        n += 1;
    }
    let status_code = if req.validate().is_err() { STATUS_REJECTED } else if n == 0 { STATUS_EMPTY } else { STATUS_OK };
    let Ok(mut response) = request.loan_slice_uninit(total) else {
        tracing::warn!("could not loan a {total}-byte sample reply");
        return;
    };
    // SAFETY: u8 has no invalid values; the header and every episode's bytes cover all `total`
    // bytes before the response is sent.
    let buf = unsafe { &mut *(response.payload_mut() as *mut [core::mem::MaybeUninit<u8>] as *mut [u8]) };
    write_reply_header(&mut buf[..], n as u32, status_code);
    let mut at = REPLY_START;
    for ep in &picked[..n] {
        buf[at..at + ep.bytes.len()].copy_from_slice(ep.bytes.as_bytes());
        at += ep.bytes.len();
        rates.sampled_steps += ep.len as u64;
    }
    rates.samples += n as u64;
    if let Err(e) = unsafe { response.assume_init() }.send() {
        tracing::warn!("sample reply not delivered: {e:?}");
    }
}

/// Runs the server until `stop` is set.
pub fn run(plan: &ReplayPlan, stop: &AtomicBool) -> Result<(), ReplayError> {
    let bus = Bus::open(&plan.run_id, "replay")?;
    bus.cleanup_dead_nodes();
    let episodes = bus.episode_subscriber()?;
    let sample_server = bus.sample_server()?;
    let stats_server = bus.stats_server()?;
    let status_pub = bus.status_publisher()?;
    let status_sub = bus.status_subscriber()?;
    let mut processes = ProcessTable::default();
    let wake = bus.listener(topic::WAKE_REPLAY)?;
    let wake_clients = bus.notifier(topic::WAKE_CLIENTS)?;
    let mut store = EpisodeStore::new(plan.config.retention, plan.config.capacity, plan.seed);
    let mut log = open_log(plan, &mut store)?;
    // DQN's transitions: the actors' chunks, read beside the learner (zero-copy: one shared sample).
    // Subscribed only now: a full buffer of a subscriber still rebuilding its log would hold up
    // the actors (the topic is lossless).
    let mut transitions = (plan.config.transitions > 0).then(|| TransitionTable::new(plan.config.transitions));
    let chunks = if transitions.is_some() { Some(bus.traj_subscriber()?) } else { None };
    let mut rng = StdRng::seed_from_u64(plan.seed ^ 0x5eed);
    let expect = plan.expect;
    let mut rejects = RejectCounts::default();
    let mut rates = Rates::new();
    let mut status = ProcessStatus { host: plan.host, ..ProcessStatus::new(Role::Replay, 0) };
    // The first status goes out at once: the supervisor starts the learner once it has heard it
    // (the server is subscribed to episodes, above, and its log open).
    let mut tick = Instant::now().checked_sub(Duration::from_secs(1)).unwrap_or_else(Instant::now);

    while !stop.load(Ordering::Relaxed) {
        let mut busy = false;
        // Bounded drains, pending sample requests answered before every 16 episodes taken in.
        let mut answered = false;
        for i in 0..256 {
            if i % 16 == 0 && answer_sample_requests(&sample_server, &mut store, transitions.as_ref(), &mut rng, &mut rates, &mut rejects) {
                answered = true;
                let _ = wake_clients.notify();
            }
            let Ok(Some(sample)) = episodes.receive() else { break };
            busy = true;
            match TrajView::parse(sample.payload(), &expect) {
                Ok(view) if view.kind == opr_proto::traj::TrajKind::Episode => {
                    rates.inserts += 1;
                    if let Err(e) = store.offer(&view) {
                        rejects.count(opr_proto::RejectReason::TargetOutOfRange);
                        tracing::warn!("episode refused: {e}");
                    }
                }
                Ok(_) => rejects.count(opr_proto::RejectReason::BadKind),
                Err(r) => {
                    rejects.count(r.reason);
                    tracing::warn!("episode rejected: {r}");
                }
            }
        }
        if answer_sample_requests(&sample_server, &mut store, transitions.as_ref(), &mut rng, &mut rates, &mut rejects) {
            (busy, answered) = (true, true);
        }
        if let (Some(table), Some(chunks)) = (transitions.as_mut(), chunks.as_ref()) {
            busy |= keep_transitions(table, chunks, &expect, &mut rejects);
        }
        while let Ok(Some(s)) = status_sub.receive() {
            processes.heard(&s);
        }
        match log.as_mut() {
            Some(log) => log.submit(&mut store)?,
            // Without a log the journal has no reader: drop it so it cannot grow.
            None => drop(store.take_journal()),
        }
        let acknowledged = log.as_ref().map(LogWriter::acknowledged).unwrap_or(0);
        if answer_sample_requests(&sample_server, &mut store, transitions.as_ref(), &mut rng, &mut rates, &mut rejects) {
            (busy, answered) = (true, true);
        }
        while let Ok(Some(request)) = stats_server.receive() {
            busy = true;
            answered = true;
            if let Err(r) = request.payload().validate() {
                rejects.count(r.reason);
                tracing::warn!("stats request rejected: {r}");
                continue;
            }
            rates.roll();
            let mut reply = stats_reply(&store, &rates.view(), &rejects);
            reply.acknowledged_total = acknowledged;
            if let Some(t) = &transitions {
                (reply.transitions_stored, reply.transitions_inserted, reply.transitions_capacity) = (t.steps() as u64, t.inserted, plan.config.transitions as u64);
            }
            processes.fill(&mut reply);
            if let Err(e) = request.send_copy(reply) {
                tracing::warn!("stats reply not delivered: {e:?}");
            }
        }
        if answered {
            let _ = wake_clients.notify();
        }
        if tick.elapsed() >= Duration::from_secs(1) {
            rates.roll();
            status.episodes = store.len() as u64;
            status.updates = rates.inserts;
            status.rss_bytes = rss_bytes();
            status.rejected = rejects.0;
            let _ = status_pub.send_copy(status);
            tick = Instant::now();
        }
        if !busy {
            // Chunks wake the learner, not this loop: look often when keeping them.
            wait_for(&wake, Duration::from_millis(if transitions.is_some() { 1 } else { 10 }));
        }
    }
    // Drain what actors already sent, so a clean stop loses nothing either.
    while let Ok(Some(sample)) = episodes.receive() {
        if let Ok(view) = TrajView::parse(sample.payload(), &expect) {
            if view.kind == opr_proto::traj::TrajKind::Episode {
                let _ = store.offer(&view);
            }
        }
    }
    if let Some(mut log) = log {
        log.submit(&mut store)?;
        log.finish()?;
    }
    Ok(())
}
