//! The learner process: the shell around [`Learner`] (DESIGN.md §7). It receives chunks over
//! iceoryx2, hands full batches to the core, publishes parameters, moves the actors through the
//! curriculum, writes metrics, snapshots and checkpoints, and stops the run when the core says so.

pub use crate::config::LearnerConfig;
pub use crate::error::LearnerError;
use crate::a2c::{RolloutBatch, UpdateStats};
use crate::acer::{AcerStats, StoredEpisodeBatch};
use crate::learner::{Event, Finish, Learner, ReplaySource, StagePhase};
use crate::metrics::{MetricsCsv, MetricsRow};
use crate::net::NetConfig;
pub use crate::snapshot::{load_snapshot, save_snapshot, SnapshotEntry};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use opr_proto::bus::{topic, wait_for, Bus, BytesPublisher, BytesSubscriber, Ipc, SampleClient, StatsClient};
use opr_proto::control::{Control, Credits, Phase};
use opr_proto::params::{params_len, write_params};
use opr_proto::status::{rss_bytes, ProcessStatus, Role};
use opr_proto::traj::{Expect, TrajView};
use opr_proto::{AlignedBuf, RejectCounts};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Everything the learner process needs, resolved by the launcher.
#[derive(Clone, Debug)]
pub struct LearnerPlan {
    pub run_id: String,
    pub run_dir: PathBuf,
    pub seed: u64,
    pub net: NetConfig,
    pub config: LearnerConfig,
    /// Continue from the run folder's checkpoint (a missing one starts fresh, with a warning).
    pub resume: bool,
}

/// What the run achieved; written as `summary.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    pub run_id: String,
    /// `learner.algorithm` of the run.
    #[serde(default)]
    pub algorithm: String,
    pub solved: bool,
    pub mean_return_last20: f64,
    pub mean_length_last20: f64,
    pub success_last20: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    pub wall_s: f64,
    pub frames_per_s: f64,
    pub mean_policy_lag: f64,
    /// Mean policy lag of each host's rollouts, keyed by host index (`opr up` renames the keys to
    /// the hosts' names).
    #[serde(default)]
    pub policy_lag_by_host: std::collections::BTreeMap<String, f64>,
    pub rejected: u64,
    pub stop_reason: String,
    /// Curriculum stages finished (targets trained, collected and snapshotted).
    pub stages_done: usize,
    pub off_policy_updates: u64,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |err| LearnerError::Io { path: path.to_path_buf(), err }
}

/// The replay server as the core's [`ReplaySource`].
struct BusReplay {
    samples: SampleClient,
    stats: StatsClient,
    wake: Notifier<Ipc>,
    expect: Expect,
}

impl BusReplay {
    /// The replay server's validated reply to `request`, read by `read` (None: no valid reply
    /// within 1 s).
    fn ask<T>(&mut self, request: opr_proto::sample::SampleRequest, read: impl FnOnce(Vec<TrajView>) -> T) -> Option<T> {
        let pending = self.samples.send_copy(request).ok()?;
        let _ = self.wake.notify();
        let deadline = Instant::now() + Duration::from_secs(1);
        while Instant::now() < deadline {
            match pending.receive() {
                Ok(Some(r)) => {
                    return match opr_proto::sample::parse_reply(r.payload(), &self.expect) {
                        Ok((_, views)) => Some(read(views)),
                        Err(e) => {
                            tracing::warn!("sample reply rejected: {e}");
                            None
                        }
                    };
                }
                Ok(None) => std::thread::sleep(Duration::from_micros(50)),
                Err(e) => {
                    tracing::warn!("sample reply: {e:?}");
                    return None;
                }
            }
        }
        tracing::warn!("the replay server did not answer a sample request within 1 s");
        None
    }
}

impl ReplaySource for BusReplay {
    /// Waits up to 1 s for the reply.
    fn sample(&mut self, mask: u64, count: u32, seed: u64) -> Vec<StoredEpisodeBatch> {
        let episodes = |eps: Vec<TrajView>| eps.iter().filter(|e| e.shape.steps > 0).map(StoredEpisodeBatch::from_view).collect();
        self.ask(opr_proto::sample::SampleRequest::new(mask, count, seed), episodes).unwrap_or_default()
    }

    /// Waits up to 1 s for the reply: one chunk of `window` steps per window of transitions.
    fn sample_transitions(&mut self, mask: u64, count: u32, window: u32, seed: u64) -> Option<RolloutBatch> {
        let batch = |views: Vec<TrajView>| {
            let mut batch = RolloutBatch::default();
            for v in views.iter().filter(|v| v.kind == opr_proto::traj::TrajKind::Chunk && v.shape.steps == window as usize) {
                batch.push_chunk(v).ok()?;
            }
            (batch.rollouts > 0).then_some(batch)
        };
        self.ask(opr_proto::sample::SampleRequest::transitions(mask, count, window, seed), batch).flatten()
    }

    /// None: no answer in 1 s.
    fn offered(&mut self, target: u32) -> Option<u64> {
        self.stats()?.targets.get(target as usize).map(|t| t.offered)
    }

    /// A server that does not answer (down, or rebuilding from its log) counts as empty: no
    /// gradient steps on transitions it cannot serve.
    fn stored_transitions(&mut self) -> Option<u64> {
        Some(self.stats().map_or(0, |s| s.transitions_stored))
    }
}

impl BusReplay {
    /// The replay server's stats, validated; None: no valid answer in 1 s.
    fn stats(&mut self) -> Option<opr_proto::stats::StatsReply> {
        let pending = self.stats.send_copy(opr_proto::stats::StatsRequest::new()).ok()?;
        let _ = self.wake.notify();
        let deadline = Instant::now() + Duration::from_secs(1);
        while Instant::now() < deadline {
            if let Ok(Some(r)) = pending.receive() {
                let reply = *r.payload();
                reply.validate().ok()?;
                return Some(reply);
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        None
    }
}

/// The learner's output ports on the bus.
struct Ports {
    wake: Listener<Ipc>,
    wake_actors: Notifier<Ipc>,
    params: BytesPublisher,
    control: Publisher<Ipc, Control, ()>,
    credits_pub: Publisher<Ipc, Credits, ()>,
    status_pub: Publisher<Ipc, ProcessStatus, ()>,
    credits: Credits,
    control_seq: u64,
    arch: u32,
}

impl Ports {
    fn command(&mut self, phase: Phase, target: u32, store: bool) {
        self.control_seq += 1;
        let _ = self.control.send_copy(Control::new(phase, target, self.control_seq).with_store(store));
        let _ = self.wake_actors.notify();
    }

    fn publish(&self, version: u64, behaviour: opr_proto::params::Behaviour, weights: &[f32]) -> Result<(), LearnerError> {
        opr_proto::bus::send_in_place(&self.params, params_len(weights.len()), |buf| {
            write_params(buf, version, self.arch, behaviour, weights);
            Ok::<(), std::convert::Infallible>(())
        })?
        .map_err(|never| match never {})
    }

    fn send_credits(&self) {
        let _ = self.credits_pub.send_copy(self.credits);
    }

    /// A history-1 topic hands its latest sample to a late subscriber only when the publisher
    /// looks at its connections: do so while idle, so a (re)started actor gets parameters.
    fn idle(&self, training: bool) {
        let _ = self.params.update_connections();
        let _ = self.control.update_connections();
        let _ = self.credits_pub.update_connections();
        wait_for(&self.wake, Duration::from_millis(if training { 10 } else { 2 }));
    }
}

/// A collection phase in progress.
struct Collection {
    since: Instant,
    last_poll: Instant,
    /// Episodes of the target offered before the collection (lowered if the replay server restarted).
    offered0: u64,
}

/// The process loop's state around the core.
struct Shell<'p> {
    plan: &'p LearnerPlan,
    learner: Learner,
    traj: BytesSubscriber,
    ports: Ports,
    replay: BusReplay,
    csv: MetricsCsv,
    metrics_path: PathBuf,
    expect: Expect,
    batch: RolloutBatch,
    /// Chunks that came while the batch was full, oldest first ([`Shell::receive_chunks`]); at
    /// most a trajectory subscriber's buffer of them.
    held: VecDeque<AlignedBuf>,
    rejects: RejectCounts,
    last: UpdateStats,
    last_acer: AcerStats,
    status: ProcessStatus,
    start: Instant,
    wall_before: f64,
    tick: Instant,
    tick_steps: u64,
    /// Env steps at the last metrics row.
    row_steps: u64,
    collection: Option<Collection>,
    finish: Option<Finish>,
    /// Since when a started batch has had nothing new ([`STARVED`]).
    starved_since: Option<Instant>,
}

/// How long a started batch may go without a chunk before the learner credits what it consumed:
/// its actors may all be waiting for credits of the chunks the batch holds (a batch larger than
/// the agents' `max_inflight` rollouts can give, or a chunk lost on the way), and credits come
/// otherwise only with the update the batch waits for.
const STARVED: Duration = Duration::from_millis(50);

/// Runs until the stop condition (budget, solved, or the curriculum's last stage) or until `stop`
/// is set. Returns the summary; a non-finite loss or weight stops the run with
/// [`LearnerError::NonFinite`] after writing the summary (the last checkpoint stays as it was).
pub fn run(plan: &LearnerPlan, stop: &AtomicBool) -> Result<Summary, LearnerError> {
    let mut shell = Shell::open(plan)?;
    shell.begin()?;
    let result = shell.run_loop(stop);
    shell.end(result)
}

impl<'p> Shell<'p> {
    fn open(plan: &'p LearnerPlan) -> Result<Self, LearnerError> {
        let mut learner = Learner::new(plan.net, plan.config.clone(), plan.seed)?;
        let bus = Bus::open(&plan.run_id, "learner")?;
        bus.cleanup_dead_nodes();
        let traj = bus.traj_subscriber()?;
        let expect = Expect { obs_len: Some(plan.net.obs_len), num_actions: Some(plan.net.num_actions), num_targets: Some(plan.net.num_targets), state_len: Some(plan.net.state_len()), skip_obs_scan: false };
        let replay = BusReplay { samples: bus.sample_client()?, stats: bus.stats_client()?, wake: bus.notifier(topic::WAKE_REPLAY)?, expect };
        let session = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(1) ^ std::process::id() as u64;
        let ports = Ports {
            wake: bus.listener(topic::WAKE_LEARNER)?,
            wake_actors: bus.notifier(topic::WAKE_ACTORS)?,
            params: bus.params_publisher(params_len(learner.model().num_params()))?,
            control: bus.control_publisher()?,
            credits_pub: bus.credits_publisher()?,
            status_pub: bus.status_publisher()?,
            credits: Credits::new(session),
            control_seq: 1,
            arch: plan.net.arch_hash(),
        };
        ports.send_credits();
        let metrics_path = plan.run_dir.join("metrics.csv");
        let wall_before = if plan.resume { resume(&mut learner, &plan.run_dir)? } else { 0.0 };
        let csv = MetricsCsv::open(&metrics_path, plan.resume.then(|| learner.progress().updates)).map_err(io(&metrics_path))?;
        let now = Instant::now();
        Ok(Self {
            plan,
            learner,
            traj,
            ports,
            replay,
            csv,
            metrics_path,
            expect,
            batch: RolloutBatch::default(),
            held: VecDeque::new(),
            rejects: RejectCounts::default(),
            last: UpdateStats::default(),
            last_acer: AcerStats::default(),
            status: ProcessStatus::new(Role::Learner, 0),
            start: now,
            wall_before,
            tick: now,
            tick_steps: 0,
            row_steps: 0,
            collection: None,
            finish: None,
            starved_since: None,
        })
    }

    fn wall_s(&self) -> f64 {
        self.wall_before + self.start.elapsed().as_secs_f64()
    }

    /// Publishes the starting weights and sends the actors to the phase the learner is in.
    fn begin(&mut self) -> Result<(), LearnerError> {
        if matches!(self.learner.progress().phase, StagePhase::Collecting { .. }) {
            tracing::info!("resuming the collection of target {}", self.learner.target());
        }
        for event in self.learner.start_events()? {
            self.apply(event)?;
        }
        Ok(())
    }

    fn run_loop(&mut self, stop: &AtomicBool) -> Result<(), LearnerError> {
        while !stop.load(Ordering::Relaxed) && self.finish.is_none() {
            let training = self.learner.training();
            let got = self.receive_chunks();
            if !training && got {
                // Collecting: credits for the drained leftovers, so no actor waits on them.
                self.ports.send_credits();
            }
            if training && self.batch.rollouts >= self.plan.config.rollouts_per_update {
                self.starved_since = None;
                self.update()?;
            } else if !got {
                if training && self.batch.rollouts > 0 && self.starved_since.get_or_insert_with(Instant::now).elapsed() >= STARVED {
                    self.ports.send_credits();
                    self.starved_since = None;
                }
                self.ports.idle(training);
            } else {
                self.starved_since = None;
            }
            self.poll_collection()?;
            self.finish = self.learner.finished();
            self.report()?;
        }
        Ok(())
    }

    /// Fills the batch, first from the chunks held back earlier (oldest first), then from the
    /// trajectory topic; what else the topic holds once the batch is full is held back (copied) for
    /// the next. iceoryx2 hands a subscriber its samples publisher by publisher, always starting
    /// with the same one: a learner that stopped at a full batch left the later publishers' chunks
    /// waiting behind the first one's fresh ones, many updates long (a remote host's chunks 3–6
    /// updates old in some runs). Returns whether anything arrived.
    fn receive_chunks(&mut self) -> bool {
        let full = |s: &Self| s.batch.rollouts >= s.plan.config.rollouts_per_update;
        let mut got = false;
        while !full(self) {
            let Some(chunk) = self.held.pop_front() else { break };
            got = true;
            self.take_chunk(chunk.as_bytes());
        }
        // Held back at most a subscriber's buffer more: past that (actors that wrote off chunks
        // the learner was slow to credit, and sent more) the topic's own back-pressure rules again.
        while !(full(self) && self.held.len() >= opr_proto::bus::TRAJ_BUFFER) {
            let Ok(Some(sample)) = self.traj.receive() else { break };
            got = true;
            if full(self) {
                self.held.push_back(AlignedBuf::from_bytes(sample.payload()));
            } else {
                self.take_chunk(sample.payload());
            }
        }
        got
    }

    /// Validates a chunk, counts it consumed (its actor's credit) and adds it to the batch if it is
    /// of the target being trained.
    fn take_chunk(&mut self, bytes: &[u8]) {
        let Self { learner, batch, rejects, ports, expect, .. } = self;
        match TrajView::parse(bytes, expect) {
            Ok(view) => {
                if let Some(c) = ports.credits.consumed.get_mut(view.header.actor_id as usize) {
                    *c += 1;
                }
                if !learner.accepts(view.header.target_id) {
                    return;
                }
                learner.observe_episodes(&view);
                if let Err(e) = batch.push_chunk(&view) {
                    rejects.count(opr_proto::RejectReason::BadShape);
                    tracing::warn!("chunk refused: {e}");
                }
            }
            Err(r) => {
                rejects.count(r.reason);
                tracing::warn!("trajectory chunk rejected: {r}");
            }
        }
    }

    fn update(&mut self) -> Result<(), LearnerError> {
        let out = self.learner.on_policy_update(&self.batch, &mut self.replay)?;
        self.last = out.stats;
        if let Some(a) = out.acer {
            self.last_acer = a;
        }
        self.tick_steps += self.batch.samples() as u64;
        for event in out.events {
            self.apply(event)?;
        }
        self.batch.clear();
        Ok(())
    }

    /// Carries out one of the core's events on the bus or the disk.
    fn apply(&mut self, event: Event) -> Result<(), LearnerError> {
        match event {
            Event::Params { version, behaviour, weights } => {
                self.ports.publish(version, behaviour, &weights)?;
                self.ports.send_credits();
                let _ = self.ports.wake_actors.notify();
            }
            Event::Checkpoint => self.learner.save_checkpoint(&self.plan.run_dir, self.wall_s())?,
            Event::Snapshot(entry) => save_snapshot(&self.plan.run_dir, self.learner.model(), &entry)?,
            Event::Control { phase, stage, target, store } => {
                self.collection = None;
                self.ports.command(phase, target, store);
                match phase {
                    Phase::Collect => tracing::info!("target {target} trained ({} steps); collecting {} episodes", self.learner.progress().stage_steps, self.plan.config.curriculum.collect_episodes),
                    _ => tracing::info!("stage {stage}: training target {target}"),
                }
            }
            Event::Finished(f) => self.finish = Some(f),
        }
        Ok(())
    }

    /// While collecting: ends the stage once the replay server has been offered enough episodes
    /// of the target (or the collection timed out). Polls every 50 ms.
    fn poll_collection(&mut self) -> Result<(), LearnerError> {
        let StagePhase::Collecting { offered0 } = self.learner.progress().phase else { return Ok(()) };
        let now = Instant::now();
        let c = self.collection.get_or_insert(Collection { since: now, last_poll: now, offered0 });
        if c.last_poll.elapsed() < Duration::from_millis(50) {
            return Ok(());
        }
        c.last_poll = now;
        let cur = &self.plan.config.curriculum;
        let target = self.learner.target();
        let offered = self.replay.offered(target).unwrap_or(c.offered0);
        c.offered0 = c.offered0.min(offered);
        let timed_out = c.since.elapsed().as_secs_f64() >= cur.collect_timeout_s;
        if timed_out {
            tracing::warn!("collection of target {target} timed out after {:.0} s with {} episodes", cur.collect_timeout_s, offered - c.offered0);
        }
        if offered - c.offered0 >= cur.collect_episodes || timed_out {
            for event in self.learner.end_of_stage()? {
                self.apply(event)?;
            }
        }
        Ok(())
    }

    /// A metrics row and a status message once a second, after `learner.metrics_every_steps`
    /// env steps, and when the run is finished.
    fn report(&mut self) -> Result<(), LearnerError> {
        let steps_due = self.learner.progress().env_steps >= self.row_steps.saturating_add(self.plan.config.metrics_every_steps);
        if self.tick.elapsed() < Duration::from_secs(1) && !steps_due && self.finish.is_none() {
            return Ok(());
        }
        self.row_steps = self.learner.progress().env_steps;
        let fps = self.tick_steps as f64 / self.tick.elapsed().as_secs_f64();
        (self.tick, self.tick_steps) = (Instant::now(), 0);
        let (l, p) = (&self.learner, self.learner.progress());
        let (mean_return, mean_length, success) = l.tracker().means();
        let row = MetricsRow {
            wall_s: self.wall_s(),
            env_steps: p.env_steps,
            updates: p.updates,
            frames_per_s: fps,
            policy_lag: p.mean_policy_lag(),
            update: self.last,
            episodes: l.tracker().episodes,
            mean_return,
            mean_length,
            success,
            target: l.target(),
            stage: p.stage as u32,
            collecting: !l.training() as u32,
            off_updates: p.off_policy_updates,
            acer: self.last_acer,
        };
        self.csv.append(&row).and_then(|_| self.csv.flush()).map_err(io(&self.metrics_path))?;
        let s = &mut self.status;
        (s.env_steps, s.updates, s.episodes, s.policy_version) = (p.env_steps, p.updates, row.episodes, p.policy_version);
        (s.frames_per_s, s.mean_return, s.mean_length, s.policy_lag) = (fps, mean_return, mean_length, row.policy_lag);
        s.rss_bytes = rss_bytes();
        s.rejected = self.rejects.0;
        s.finished = self.finish.is_some() as u32;
        let _ = self.ports.status_pub.send_copy(*s);
        Ok(())
    }

    /// The last checkpoint (unless training went non-finite), Stop to the actors, `summary.json`.
    fn end(mut self, result: Result<(), LearnerError>) -> Result<Summary, LearnerError> {
        let non_finite = match result {
            Ok(()) => None,
            Err(LearnerError::NonFinite(what)) => Some(what),
            Err(e) => return Err(e),
        };
        if non_finite.is_none() {
            self.learner.save_checkpoint(&self.plan.run_dir, self.wall_s())?;
        }
        // Tell the actors to stop either way: a stopped learner has no use for their chunks.
        self.ports.command(Phase::Stop, self.learner.target(), false);
        let reason = match (&non_finite, &self.finish) {
            (Some(what), _) => what.clone(),
            (None, Some(f)) => f.to_string(),
            (None, None) => "stopped by signal".to_string(),
        };
        let summary = self.summary(reason);
        let path = self.plan.run_dir.join("summary.json");
        let json = serde_json::to_string_pretty(&summary).map_err(|e| LearnerError::Io { path: path.clone(), err: e.into() })?;
        crate::checkpoint::write_atomically(&path, json.as_bytes()).map_err(io(&path))?;
        match non_finite {
            Some(what) => {
                tracing::error!("stopping the run: {what}");
                Err(LearnerError::NonFinite(what))
            }
            None => Ok(summary),
        }
    }

    fn summary(&self, stop_reason: String) -> Summary {
        let (l, p) = (&self.learner, self.learner.progress());
        let (mean_return, mean_length, success) = l.tracker().means();
        let wall_s = self.wall_s();
        Summary {
            run_id: self.plan.run_id.clone(),
            solved: self.finish.as_ref().is_some_and(Finish::solved),
            algorithm: l.algorithm().kind().name().into(),
            mean_return_last20: mean_return,
            mean_length_last20: mean_length,
            success_last20: success,
            env_steps: p.env_steps,
            updates: p.updates,
            episodes: l.tracker().episodes,
            wall_s,
            frames_per_s: p.env_steps as f64 / wall_s.max(1e-9),
            mean_policy_lag: p.mean_policy_lag(),
            policy_lag_by_host: p.policy_lag_by_host().into_iter().map(|(h, lag)| (h.to_string(), lag)).collect(),
            rejected: self.rejects.total(),
            stop_reason,
            stages_done: l.stages_done(),
            off_policy_updates: p.off_policy_updates,
        }
    }
}

/// Loads the run folder's checkpoint into `learner`; returns the training time it had run.
fn resume(learner: &mut Learner, run_dir: &Path) -> Result<f64, LearnerError> {
    let Some(m) = learner.load_checkpoint(run_dir)? else {
        tracing::warn!("--resume: no checkpoint in {}; starting fresh", run_dir.display());
        return Ok(0.0);
    };
    learner.lost_chunks_since_checkpoint();
    let weights_l1: f64 = learner.model().flat_params()?.iter().map(|w| w.abs() as f64).sum();
    let p = &m.progress;
    tracing::info!(
        "resumed from {}: version {}, {} env steps, {} updates, weights L1 {weights_l1:.6}, stage {} ({} steps in), {:?}, {} EWC anchors",
        m.tensors,
        p.policy_version,
        p.env_steps,
        p.updates,
        p.stage,
        p.stage_steps,
        p.phase,
        m.ewc_anchors
    );
    Ok(m.wall_s)
}
