//! The bridge process: local iceoryx2 topics ⇄ zenoh, one loop, no protocol of our own.

use crate::batch::{lone_frame_prefix, BatchReader, BatchWriter, MAX_BATCH_BYTES};
use crate::config::{ClusterConfig, Mode};
use iceoryx2::port::update_connections::UpdateConnections;
use opr_proto::bus::{send_in_place, topic, wait_for, Bus, BytesPublisher};
use opr_proto::control::{Control, Credits};
use opr_proto::plain::Plain;
use opr_proto::sample::{write_reply_header, SampleRequest, REPLY_START, STATUS_REJECTED};
use opr_proto::stats::{StatsReply, StatsRequest};
use opr_proto::status::{rss_bytes, ProcessStatus, Role};
use opr_proto::traj::{Expect, TrajKind, TrajShape, TrajView};
use opr_proto::{Reject, RejectCounts, RejectReason};
use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU64, Ordering};
use std::sync::Arc;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::time::{Duration, Instant};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::Wait;

#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Bus(#[from] opr_proto::bus::BusError),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("cluster config: {0}")]
    Config(String),
}

pub(crate) fn z<E: std::fmt::Display>(e: E) -> BridgeError {
    BridgeError::Zenoh(e.to_string())
}

/// Which way the learner's topics flow through this host's bridge.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// The learner's host: chunks come in; params, control, credits go out.
    Main,
    /// Any other host: the reverse.
    Actors,
}

#[derive(Clone, Debug)]
pub struct BridgePlan {
    pub run_id: String,
    pub cluster: ClusterConfig,
    pub side: Side,
    /// What a valid trajectory of the run's world looks like (remote input is validated).
    pub expect: Expect,
    pub num_targets: usize,
    /// Whether the replay server runs on this host (`cluster.replay_host`): then episodes, statuses,
    /// stats queries and sample requests come in; otherwise this host's go out to it.
    pub replay_here: bool,
}

/// zenoh's session config from the cluster section: explicit endpoints, no multicast scouting,
/// TLS, user/password and access control when given.
pub fn zenoh_config(c: &ClusterConfig) -> Result<zenoh::Config, BridgeError> {
    let mut cfg = zenoh::Config::default();
    let json = |v: &serde_json::Value| v.to_string();
    let path = |p: &std::path::Path| serde_json::Value::String(p.display().to_string());
    let mut set = |key: &str, value: String| cfg.insert_json5(key, &value).map_err(|e| BridgeError::Config(format!("{key}: {e}")));
    set("mode", json(&c.mode.as_str().into()))?;
    set("scouting/multicast/enabled", "false".into())?;
    set("scouting/gossip/enabled", (c.mode != Mode::Client).to_string())?;
    set("listen/endpoints", json(&serde_json::json!(c.listen)))?;
    set("connect/endpoints", json(&serde_json::json!(c.connect)))?;
    // Room for nearly a whole 1 MiB batch (16 batches of 64 KiB, zenoh's most) in the link's queue
    // of the default priority (trajectories, episodes) rather than 2: the put no longer waits on
    // the transmitting thread for every second fragment (measured: 1 MiB chunks 0.76 → 1.04 GB/s through the
    // bridges, raw zenoh 0.98 → 1.42; memory is taken lazily). Params have their own priority.
    set("transport/link/tx/queue/size/data", "16".into())?;
    // A link reads into a pool of rx_buffer_size / 64 KiB buffers, one by default: while a batch's
    // fragments are held (a 1 MiB chunk is 16) each read took a fresh buffer, zeroed (memset was
    // 1.4 % of the 1 MiB phase's profile, gone with 64 pooled; at most 4 MiB per link).
    set("transport/link/rx/buffer_size", (4usize << 20).to_string())?;
    // Keep retrying a connect endpoint that is not up yet (hosts start in any order).
    set("connect/timeout_ms", "-1".into())?;
    set("connect/exit_on_failure", "false".into())?;
    if !c.tls_ca.as_os_str().is_empty() {
        set("transport/link/tls/root_ca_certificate", json(&path(&c.tls_ca)))?;
        set("transport/link/tls/listen_certificate", json(&path(&c.tls_cert)))?;
        set("transport/link/tls/listen_private_key", json(&path(&c.tls_key)))?;
        set("transport/link/tls/connect_certificate", json(&path(&c.tls_cert)))?;
        set("transport/link/tls/connect_private_key", json(&path(&c.tls_key)))?;
        set("transport/link/tls/enable_mtls", c.tls_mutual.to_string())?;
        // Hosts are named by address in endpoints; the CA is the trust anchor.
        set("transport/link/tls/verify_name_on_connect", "false".into())?;
    }
    if !c.user.is_empty() {
        set("transport/auth/usrpwd/user", json(&c.user.clone().into()))?;
        set("transport/auth/usrpwd/password", json(&c.password.clone().into()))?;
    }
    if !c.user_dictionary.as_os_str().is_empty() {
        set("transport/auth/usrpwd/dictionary_file", json(&path(&c.user_dictionary)))?;
    }
    if !c.access_control.as_os_str().is_empty() {
        let text = std::fs::read_to_string(&c.access_control).map_err(|e| BridgeError::Config(format!("cluster.access_control {}: {e}", c.access_control.display())))?;
        set("access_control", text)?;
    }
    Ok(cfg)
}

pub(crate) fn key(run: &str, topic: &str) -> String {
    format!("opr/{run}/{topic}")
}

/// Counts of what crossed, shared by the bridge's two threads.
#[derive(Default)]
struct Traffic {
    sent: AtomicU64,
    received: AtomicU64,
    bytes: AtomicU64,
    /// Rejections of the threads that do not publish the bridge's status.
    rejects: std::sync::Mutex<RejectCounts>,
}

impl Traffic {
    fn sent(&self, bytes: usize) {
        self.sent.fetch_add(1, Ordering::Relaxed);
        self.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
    }
    fn received(&self, bytes: usize) {
        self.received.fetch_add(1, Ordering::Relaxed);
        self.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
    }
    fn rejected(&self, rejects: &RejectCounts) {
        if rejects.total() > 0 {
            self.rejects.lock().unwrap_or_else(|e| e.into_inner()).add(rejects);
        }
    }
    fn take_rejects(&self) -> RejectCounts {
        std::mem::take(&mut *self.rejects.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

/// What zenoh delivered, in the order it arrived: samples of the topics a thread subscribes to
/// and (the replay server's host) other hosts' queries. Callbacks push into one bounded channel
/// per thread, so it sleeps until something arrives, and a full channel stalls zenoh's receiving
/// side (back-pressure to the sender) rather than dropping.
enum Inbound {
    Sample(&'static str, zenoh::bytes::ZBytes),
    Query(&'static str, zenoh::query::Query),
}

/// Zenoh messages queued for the inbound thread: batches of up to 1 MiB, so at most 64 MiB held.
const INBOUND_QUEUE: usize = 64;

/// Subscribes to the run's `topic` with a callback that queues each sample on `tx`.
fn subscribe(session: &zenoh::Session, run: &str, topic: &'static str, tx: &SyncSender<Inbound>) -> Result<zenoh::pubsub::Subscriber<()>, BridgeError> {
    let tx = tx.clone();
    session
        .declare_subscriber(key(run, topic))
        .callback(move |s| {
            let _ = tx.send(Inbound::Sample(topic, s.payload().clone()));
        })
        .wait()
        .map_err(z)
}

/// Answers the run's `topic` queries with a callback that queues each on `tx`.
fn queryable(session: &zenoh::Session, run: &str, topic: &'static str, tx: &SyncSender<Inbound>) -> Result<zenoh::query::Queryable<()>, BridgeError> {
    let tx = tx.clone();
    session
        .declare_queryable(key(run, topic))
        .callback(move |q| {
            let _ = tx.send(Inbound::Query(topic, q));
        })
        .wait()
        .map_err(z)
}

/// A publisher on the run's `topic` with the congestion control that fits it.
pub(crate) fn publisher<'a>(session: &'a zenoh::Session, run: &str, topic: &str, cc: CongestionControl) -> Result<zenoh::pubsub::Publisher<'a>, BridgeError> {
    session.declare_publisher(key(run, topic)).congestion_control(cc).wait().map_err(z)
}

/// [`publisher`] for what actors wait on (params, control, credits): at a zenoh priority of its
/// own (each has its own queue on a link; higher ones go first) and express, sent at once rather
/// than held for a batch. Measured (`opr bench cluster`, CartPole split 16 + 16): the remote
/// host's policy lag, medians of 5 alternating runs, 2.61 → 1.43 updates; frames/s unchanged.
fn urgent_publisher<'a>(session: &'a zenoh::Session, run: &str, topic: &str, cc: CongestionControl, priority: Priority) -> Result<zenoh::pubsub::Publisher<'a>, BridgeError> {
    session.declare_publisher(key(run, topic)).congestion_control(cc).priority(priority).express(true).wait().map_err(z)
}

/// The next queued arrivals: waits up to 100 ms for the first (so the loop still sees `stop` and
/// its once-a-second status), then takes what else is queued, at most a queue's worth.
fn arrivals(rx: &Receiver<Inbound>) -> impl Iterator<Item = Inbound> + '_ {
    rx.recv_timeout(Duration::from_millis(100)).ok().into_iter().chain(std::iter::from_fn(|| rx.try_recv().ok()).take(INBOUND_QUEUE))
}

/// Held by each of the bridge's threads: however one ends (done, failed, panicked), the others
/// see `stop` and end too; a panic also marks `failed`.
struct StopAllOnExit<'a> {
    stop: &'a AtomicBool,
    failed: &'a AtomicBool,
}

impl Drop for StopAllOnExit<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.failed.store(true, Ordering::SeqCst);
        }
        self.stop.store(true, Ordering::SeqCst);
    }
}

/// Runs one of the bridge's threads: `failed` marked if it errs or panics, `stop` set as it ends.
fn watched(stop: &AtomicBool, failed: &AtomicBool, body: impl FnOnce() -> Result<(), BridgeError>) -> Result<(), BridgeError> {
    let _stop = StopAllOnExit { stop, failed };
    let result = body();
    if result.is_err() {
        failed.store(true, Ordering::SeqCst);
    }
    result
}

/// Runs the bridge until `stop` is set: one thread carries what comes in from zenoh onto this
/// host's topics (validated), another what this host publishes out to zenoh, each woken by its
/// own source.
pub fn run(plan: &BridgePlan, stop: &AtomicBool) -> Result<(), BridgeError> {
    let host_index = plan.cluster.host_index().ok_or_else(|| BridgeError::Config(format!("host {:?} is not in cluster.hosts", plan.cluster.host)))? as u32;
    let bus = Bus::open(&plan.run_id, &format!("bridge-{}", plan.cluster.host))?;
    bus.cleanup_dead_nodes();
    let session = zenoh::open(zenoh_config(&plan.cluster)?).wait().map_err(z)?;
    let run = plan.run_id.as_str();
    let hosts = session.liveliness().declare_subscriber(key(run, "hosts/*")).history(true).wait().map_err(z)?;
    tracing::info!("bridge of host {} ({:?} side) for run {run}: zenoh {}", plan.cluster.host, plan.side, session.zid());
    let traffic = Traffic::default();
    let mut heartbeat = BridgeStatus { publisher: bus.status_publisher()?, status: ProcessStatus { host: host_index, ..ProcessStatus::new(Role::Bridge, 0) }, rejects: RejectCounts::default(), bytes_before: 0, since: Instant::now() };
    let mut present: std::collections::BTreeSet<String> = Default::default();
    // Actor hosts: changes each time chunks find a route to the learner's host ([`relay_credits`]).
    let route_epoch = Arc::new(AtomicU16::new(first_route_epoch()));
    let mut each_pass = |rejects_now: &RejectCounts| {
        while let Ok(Some(s)) = hosts.try_recv() {
            if let Some((name, joined)) = note_host(&mut present, &s) {
                heartbeat.count_host(&plan.cluster, &name, joined);
            }
        }
        heartbeat.fold(rejects_now, &traffic);
    };
    // Set when a thread fails (an error or a panic): the bridge then stops, but the run has not
    // ended, so the other hosts' actors are not told to stop.
    let failed = AtomicBool::new(false);
    let result = std::thread::scope(|scope| {
        let outbound = scope.spawn(|| {
            watched(stop, &failed, || match plan.side {
                Side::Main => main_outbound(plan, &session, stop, &failed, &traffic),
                Side::Actors => actor_outbound(plan, &session, stop, &traffic, route_epoch.clone()),
            })
        });
        let replay = scope.spawn(|| {
            watched(stop, &failed, || {
                if plan.replay_here {
                    replay_inbound(plan, &session, stop, &traffic)
                } else {
                    replay_outbound(plan, host_index, &session, stop, &traffic)
                }
            })
        });
        let inbound = watched(stop, &failed, || match plan.side {
            Side::Main => main_inbound(plan, &bus, &session, stop, &traffic, &mut each_pass),
            Side::Actors => actor_inbound(plan, &bus, &session, stop, &traffic, &route_epoch, &mut each_pass),
        });
        let joined = |t: std::thread::ScopedJoinHandle<'_, Result<(), BridgeError>>, name: &str| t.join().unwrap_or_else(|_| Err(BridgeError::Zenoh(format!("the {name} thread panicked"))));
        let (outbound, replay) = (joined(outbound, "outbound"), joined(replay, "replay"));
        inbound.and(outbound).and(replay)
    });
    let _ = session.close().wait();
    result
}

/// This host's liveliness token, declared by the inbound thread once it can take what other
/// hosts send: the main host starts its learner when it sees every host's token, so a token
/// declared earlier could let a short run's Stop go out before this host listened.
fn announce(plan: &BridgePlan, session: &zenoh::Session) -> Result<zenoh::liveliness::LivelinessToken, BridgeError> {
    session.liveliness().declare_token(key(&plan.run_id, &format!("hosts/{}", plan.cluster.host))).wait().map_err(z)
}

/// Notes a liveliness change; returns the host and whether it joined (true) or left (false), when
/// that changed whether it is present.
fn note_host(present: &mut std::collections::BTreeSet<String>, s: &zenoh::sample::Sample) -> Option<(String, bool)> {
    let name = s.key_expr().as_str().rsplit('/').next().unwrap_or("?").to_string();
    match s.kind() {
        SampleKind::Put if present.insert(name.clone()) => {
            tracing::info!("host {name} joined");
            Some((name, true))
        }
        SampleKind::Delete if present.remove(&name) => {
            tracing::warn!("host {name} left");
            Some((name, false))
        }
        _ => None,
    }
}

/// The bridge's own status: what crossed and what was rejected, published once a second.
struct BridgeStatus {
    publisher: iceoryx2::port::publisher::Publisher<opr_proto::bus::Ipc, ProcessStatus, ()>,
    status: ProcessStatus,
    rejects: RejectCounts,
    bytes_before: u64,
    since: Instant,
}

impl BridgeStatus {
    /// Counts a join or leave of the host `name` (one outside `cluster.hosts` is only logged).
    fn count_host(&mut self, cluster: &ClusterConfig, name: &str, joined: bool) {
        let Some(i) = cluster.hosts.iter().position(|h| h.name == name).filter(|&i| i < opr_proto::status::MAX_HOSTS) else {
            tracing::warn!("a host named {name:?}, not one of cluster.hosts, announced itself");
            return;
        };
        let n = if joined { &mut self.status.host_joins[i] } else { &mut self.status.host_leaves[i] };
        *n = n.saturating_add(1);
    }

    /// Adds one pass's rejections; publishes when a second has gone by.
    fn fold(&mut self, rejects: &RejectCounts, traffic: &Traffic) {
        self.rejects.add(rejects);
        self.rejects.add(&traffic.take_rejects());
        if self.since.elapsed() >= Duration::from_secs(1) {
            let bytes = traffic.bytes.load(Ordering::Relaxed);
            let s = &mut self.status;
            s.updates = traffic.sent.load(Ordering::Relaxed);
            s.episodes = traffic.received.load(Ordering::Relaxed);
            s.frames_per_s = (bytes - self.bytes_before) as f64 / self.since.elapsed().as_secs_f64();
            s.rss_bytes = rss_bytes();
            s.rejected = self.rejects.0;
            let _ = self.publisher.send_copy(*s);
            self.bytes_before = bytes;
            self.since = Instant::now();
        }
    }
}

/// Called once per pass of the inbound loop with that pass's rejections.
type Tick<'a> = dyn FnMut(&RejectCounts) + 'a;

/// Republishes every frame of a batch (`payload`, read straight from the slices zenoh reassembled
/// it in) into a loan of `publisher`, each sent only if it parses as a trajectory of `kind`
/// (validated in place, in the aligned loan); `wake` is told of each sent.
fn republish_batch(publisher: &BytesPublisher, payload: &zenoh::bytes::ZBytes, expect: &Expect, kind: TrajKind, wake: &mut Wake, traffic: &Traffic, rejects: &mut RejectCounts) -> Result<(), BridgeError> {
    let mut frames = match BatchReader::new(payload) {
        Ok(frames) => frames,
        Err(reason) => {
            rejects.count(reason);
            tracing::warn!("remote {kind:?} batch rejected: {} (a bridge of another build, or not a bridge)", reason.as_str());
            return Ok(());
        }
    };
    loop {
        let len = match frames.next_len() {
            Ok(Some(len)) => len,
            Ok(None) => return Ok(()),
            Err(broken) => {
                rejects.count(RejectReason::BadLength);
                tracing::warn!("remote {kind:?} batch rejected from a broken frame on ({} bytes dropped)", broken.rest);
                return Ok(());
            }
        };
        traffic.received(len);
        // The header first: a frame of another shape, or whose length its header does not give,
        // is refused before room for it is set aside (a forged length could ask for gigabytes).
        let mut head = [0u8; TrajShape::HEADER_END];
        let head = &mut head[..len.min(TrajShape::HEADER_END)];
        frames.read_frame(head);
        if let Err(r) = TrajView::check_prefix(head, len, expect).and_then(|k| if k == kind { Ok(()) } else { Err(Reject::new(RejectReason::BadKind, format!("{k:?} where {kind:?} was expected"))) }) {
            frames.skip_frame(len - head.len());
            rejects.count(r.reason);
            tracing::warn!("remote {kind:?} rejected: {r}");
            continue;
        }
        let outcome = send_in_place(publisher, len, |buf| {
            buf[..head.len()].copy_from_slice(head);
            frames.read_frame(&mut buf[head.len()..]);
            TrajView::parse(buf, expect).map(|_| ())
        });
        match outcome {
            Ok(Ok(())) => wake.sent(),
            Ok(Err(r)) => {
                rejects.count(r.reason);
                tracing::warn!("remote {kind:?} rejected: {r}");
            }
            // No room for a frame this large (the rest of the batch still goes on).
            Err(opr_proto::bus::BusError::Loan { detail, .. }) => {
                frames.skip_frame(len - head.len());
                rejects.count(RejectReason::BadLength);
                tracing::warn!("remote {kind:?} of {len} bytes dropped: no shared memory for it ({detail})");
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Wakes the consumer of a topic the bridge publishes on: once per pass, and also whenever half
/// its buffer has been sent since (a batch can hold more than the buffer: the bridge would wait
/// on a full buffer that nobody was told to drain).
struct Wake {
    notifier: iceoryx2::port::notifier::Notifier<opr_proto::bus::Ipc>,
    every: usize,
    pending: usize,
}

impl Wake {
    fn new(notifier: iceoryx2::port::notifier::Notifier<opr_proto::bus::Ipc>, buffer: usize) -> Self {
        Self { notifier, every: (buffer / 2).max(1), pending: 0 }
    }

    fn sent(&mut self) {
        self.pending += 1;
        if self.pending >= self.every {
            self.flush();
        }
    }

    /// The end of a pass: wakes the consumer if anything was sent since it was last woken.
    fn flush(&mut self) {
        if self.pending > 0 {
            let _ = self.notifier.notify();
            self.pending = 0;
        }
    }
}

/// Main host, inbound: other hosts' chunks, validated onto this host's topic (the learner woken).
fn main_inbound(plan: &BridgePlan, bus: &Bus, session: &zenoh::Session, stop: &AtomicBool, traffic: &Traffic, tick: &mut Tick) -> Result<(), BridgeError> {
    let (tx, rx) = sync_channel(INBOUND_QUEUE);
    let _subscriber = subscribe(session, &plan.run_id, "traj", &tx)?;
    drop(tx);
    let traj = bus.traj_publisher(64 << 10)?;
    let mut wake_learner = Wake::new(bus.notifier(topic::WAKE_LEARNER)?, opr_proto::bus::TRAJ_BUFFER);
    let _token = announce(plan, session)?;
    while !stop.load(Ordering::Relaxed) {
        let mut rejects = RejectCounts::default();
        for arrival in arrivals(&rx) {
            if let Inbound::Sample(_, payload) = arrival {
                republish_batch(&traj, &payload, &plan.expect, TrajKind::Chunk, &mut wake_learner, traffic, &mut rejects)?;
            }
        }
        // The learner drains its topic when woken.
        wake_learner.flush();
        tick(&rejects);
    }
    Ok(())
}

/// The replay server's host, inbound: every other host's episodes and statuses, validated onto
/// this host's topics (the replay server woken); their stats queries and the learner's sample
/// requests, answered by this host's replay server.
fn replay_inbound(plan: &BridgePlan, session: &zenoh::Session, stop: &AtomicBool, traffic: &Traffic) -> Result<(), BridgeError> {
    let run = plan.run_id.as_str();
    let bus = Bus::open(run, &format!("bridge-{}-replay", plan.cluster.host))?;
    let (tx, rx) = sync_channel(INBOUND_QUEUE);
    let _subscribers = [subscribe(session, run, "episodes", &tx)?, subscribe(session, run, "status", &tx)?];
    let _queryables = [queryable(session, run, "stats", &tx)?, queryable(session, run, "samples", &tx)?];
    drop(tx);
    let episodes = bus.episode_publisher(64 << 10)?;
    let status = bus.status_publisher()?;
    // The replay server's one wake-up serves its episodes, its stats queries and sample requests.
    let mut wake_replay = Wake::new(bus.notifier(topic::WAKE_REPLAY)?, opr_proto::bus::EPISODE_BUFFER);
    let (stats_client, sample_client) = (bus.stats_client()?, bus.sample_client()?);
    // Episodes of the run's world only, as the replay server takes them (chunks' recurrent state
    // is not checked on episodes, which carry none).
    let episode_expect = plan.expect;
    while !stop.load(Ordering::Relaxed) {
        let mut rejects = RejectCounts::default();
        for arrival in arrivals(&rx) {
            match arrival {
                Inbound::Sample("episodes", payload) => republish_batch(&episodes, &payload, &episode_expect, TrajKind::Episode, &mut wake_replay, traffic, &mut rejects)?,
                Inbound::Sample(_, payload) => {
                    traffic.received(payload.len());
                    match ProcessStatus::from_bytes(&payload.to_bytes()).filter(|p| p.validate().is_ok()) {
                        Some(p) => {
                            let _ = status.send_copy(p);
                        }
                        None => rejects.count(RejectReason::BadLength),
                    }
                }
                Inbound::Query("stats", query) => {
                    let Ok(pending) = stats_client.send_copy(StatsRequest::new()) else { continue };
                    let _ = wake_replay.notifier.notify();
                    if let Some(reply) = within_a_second(|| pending.receive().ok().flatten().map(|r| r.payload().as_bytes().to_vec())) {
                        let _ = query.reply(query.key_expr().clone(), reply).wait();
                    }
                }
                Inbound::Query(_, query) => {
                    let request = query.payload().and_then(|p| SampleRequest::from_bytes(&p.to_bytes()));
                    let Some(request) = request else {
                        rejects.count(RejectReason::BadLength);
                        tracing::warn!("a sample request from the network of the wrong size was rejected");
                        continue;
                    };
                    if let Err(r) = request.validate() {
                        rejects.count(r.reason);
                        tracing::warn!("a sample request from the network was rejected: {r}");
                        continue;
                    }
                    traffic.received(std::mem::size_of::<SampleRequest>());
                    let Ok(pending) = sample_client.send_copy(request) else { continue };
                    let _ = wake_replay.notifier.notify();
                    if let Some(reply) = within_a_second(|| pending.receive().ok().flatten().map(|r| r.payload().to_vec())) {
                        traffic.sent(reply.len());
                        let _ = query.reply(query.key_expr().clone(), reply).wait();
                    }
                }
            }
        }
        wake_replay.flush();
        traffic.rejected(&rejects);
    }
    Ok(())
}

/// Main host, outbound: params (latest wins), control and credits to every other host, as the
/// learner publishes them (it wakes this thread). When the run ends, a final Stop.
fn main_outbound(plan: &BridgePlan, session: &zenoh::Session, stop: &AtomicBool, failed: &AtomicBool, traffic: &Traffic) -> Result<(), BridgeError> {
    let run = plan.run_id.as_str();
    let bus = Bus::open(run, &format!("bridge-{}-out", plan.cluster.host))?;
    let params = bus.params_subscriber()?;
    let control = bus.control_subscriber()?;
    let credits = bus.credits_subscriber()?;
    let wake = bus.listener(topic::WAKE_ACTORS)?;
    // Params go at a priority of their own, whose queue keeps zenoh's 2 batches: behind a busy
    // link (or a transmitting thread short of CPU) they are dropped, the latest winning, rather
    // than queued 16 deep as the trajectories' priority is ([`zenoh_config`]).
    // Control and credits, a few bytes each, go ahead of params: actors waiting on credits must
    // not wait behind a queue of params (zenoh sends the higher priority's queue first).
    let put = |topic, cc, priority| urgent_publisher(session, run, topic, cc, priority);
    let z_params = put("params", CongestionControl::Drop, Priority::DataHigh)?;
    let (z_control, z_credits) = (put("control", CongestionControl::Block, Priority::InteractiveLow)?, put("credits", CongestionControl::Block, Priority::InteractiveLow)?);
    let mut last_control: Option<Control> = None;
    while !stop.load(Ordering::Relaxed) {
        let mut busy = false;
        while let Ok(Some(p)) = params.receive() {
            z_params.put(p.payload().to_vec()).wait().map_err(z)?;
            traffic.sent(p.payload().len());
            busy = true;
        }
        while let Ok(Some(c)) = control.receive() {
            z_control.put(c.payload().as_bytes().to_vec()).wait().map_err(z)?;
            last_control = Some(*c.payload());
            traffic.sent(std::mem::size_of::<Control>());
        }
        while let Ok(Some(c)) = credits.receive() {
            z_credits.put(c.payload().as_bytes().to_vec()).wait().map_err(z)?;
            traffic.sent(std::mem::size_of::<Credits>());
        }
        if !busy {
            wait_for(&wake, Duration::from_millis(5));
        }
    }
    // The main host's bridge goes when the run does (the learner finished, or Ctrl-C): tell the
    // other hosts' actors to stop, since the learner's own Stop may not have crossed yet. Not when
    // a thread of this bridge failed: the supervisor restarts it and the run goes on.
    if !failed.load(Ordering::SeqCst) {
        let (target, seq) = last_control.map_or((0, 1), |c| (c.target_id, c.seq + 1));
        let _ = z_control.put(Control::new(opr_proto::control::Phase::Stop, target, seq).with_store(false).as_bytes().to_vec()).wait();
    }
    Ok(())
}

/// `poll`ed until it gives a value (a reply of this host's replay server), at most a second.
fn within_a_second<T>(mut poll: impl FnMut() -> Option<T>) -> Option<T> {
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline {
        if let Some(v) = poll() {
            return Some(v);
        }
        std::thread::sleep(Duration::from_micros(100));
    }
    None
}

/// What the replay server's host answers to a query on `topic` (None: no answer in time).
fn ask_remote(session: &zenoh::Session, run: &str, topic: &str, payload: Vec<u8>, timeout: Duration) -> Option<Vec<u8>> {
    let replies = session.get(key(run, topic)).payload(payload).timeout(timeout).wait().ok()?;
    let sample = replies.recv().ok()?.into_result().ok()?;
    Some(sample.payload().to_bytes().into_owned())
}

/// Actor host, inbound: params, control and credits from the main host, validated onto this
/// host's topics (actors woken). Credits carry this bridge's route epoch ([`relay_credits`]).
#[allow(clippy::too_many_arguments)]
fn actor_inbound(plan: &BridgePlan, bus: &Bus, session: &zenoh::Session, stop: &AtomicBool, traffic: &Traffic, route_epoch: &AtomicU16, tick: &mut Tick) -> Result<(), BridgeError> {
    let run = plan.run_id.as_str();
    let (tx, rx) = sync_channel(INBOUND_QUEUE);
    let _subscribers = [subscribe(session, run, "params", &tx)?, subscribe(session, run, "control", &tx)?, subscribe(session, run, "credits", &tx)?];
    drop(tx);
    let params = bus.params_publisher(64 << 10)?;
    let control = bus.control_publisher()?;
    let credits = bus.credits_publisher()?;
    let wake_actors = bus.notifier(topic::WAKE_ACTORS)?;
    let _token = announce(plan, session)?;
    let mut looked = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let mut rejects = RejectCounts::default();
        let mut delivered = false;
        for arrival in arrivals(&rx) {
            let Inbound::Sample(topic, payload) = arrival else { continue };
            let bytes = payload.to_bytes();
            traffic.received(bytes.len());
            let outcome = match topic {
                "params" => send_in_place(&params, bytes.len(), |buf| {
                    buf.copy_from_slice(&bytes);
                    opr_proto::params::ParamsView::parse(buf, None).map(|_| ()).map_err(|r| r.reason)
                })?,
                "control" => match Control::from_bytes(&bytes).map(|c| (c, c.validate(plan.num_targets))) {
                    Some((c, Ok(_))) => {
                        let _ = control.send_copy(c);
                        Ok(())
                    }
                    Some((_, Err(r))) => Err(r.reason),
                    None => Err(RejectReason::BadLength),
                },
                _ => match Credits::from_bytes(&bytes).map(|c| (c, c.validate())) {
                    Some((c, Ok(()))) => {
                        let _ = credits.send_copy(relay_credits(c, route_epoch));
                        Ok(())
                    }
                    Some((_, Err(r))) => Err(r.reason),
                    None => Err(RejectReason::BadLength),
                },
            };
            match outcome {
                Ok(()) => delivered = true,
                Err(reason) => rejects.count(reason),
            }
        }
        if delivered {
            let _ = wake_actors.notify();
        }
        // A history-1 topic hands its latest to a late subscriber only when the publisher looks at
        // its connections: a (re)started actor gets the parameters, control and credits. At least
        // every 100 ms, busy or not (params may arrive on every pass).
        if !delivered || looked.elapsed() >= Duration::from_millis(100) {
            let _ = params.update_connections();
            let _ = control.update_connections();
            let _ = credits.update_connections();
            looked = Instant::now();
        }
        tick(&rejects);
    }
    Ok(())
}

/// Credits as this host's actors get them: stamped with this bridge's route epoch, which changes
/// each time chunks find a route to the learner's host again. Chunks put while there was none (the
/// link or the learner host's bridge was down) were dropped and those in flight went with the old
/// session: an actor that sees the epoch change stops waiting for them. Every relayed credit
/// carries the epoch, so one overwritten message (the topic keeps only the latest) loses nothing.
/// The value that came over the network is replaced: only this bridge knows its route.
fn relay_credits(mut c: Credits, route_epoch: &AtomicU16) -> Credits {
    c.link_epoch = route_epoch.load(Ordering::Relaxed);
    c
}

/// A restarted bridge must not repeat its predecessor's epoch (its actors would miss the change):
/// start from the clock (the same value again has a 1 in 65 536 chance; then `max_wait_ms` rules).
fn first_route_epoch() -> u16 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| (d.as_nanos() >> 10) as u16)
}

/// Actor host, outbound: every chunk, reliably and in order (back-pressure). Actors wake this
/// thread as they send chunks.
/// `route_epoch` moves on each time the learner host's subscriber matches again.
fn actor_outbound(plan: &BridgePlan, session: &zenoh::Session, stop: &AtomicBool, traffic: &Traffic, route_epoch: Arc<AtomicU16>) -> Result<(), BridgeError> {
    let run = plan.run_id.as_str();
    let bus = Bus::open(run, &format!("bridge-{}-out", plan.cluster.host))?;
    let traj = bus.traj_subscriber()?;
    let wake = bus.listener(topic::WAKE_LEARNER)?;
    let z_traj = publisher(session, run, "traj", CongestionControl::Block)?;
    let _routes = z_traj
        .matching_listener()
        .callback(move |m| {
            if m.matching() {
                route_epoch.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(z)?;
    let mut batch = BatchWriter::default();
    // When the batch being filled got its first frame, and whether chunks come densely enough to
    // gather (the last batch sent held more than one): a lone chunk now and then goes at once.
    let (mut since, mut gathering): (Option<Instant>, bool) = (None, false);
    while !stop.load(Ordering::Relaxed) {
        let took = take_into(&traj, &z_traj, &mut batch, traffic)?;
        if batch.is_empty() {
            if !took {
                wait_for(&wake, Duration::from_millis(5));
            }
            continue;
        }
        // Large chunks fill a batch at once: waiting for another that cannot fit only delays it.
        let due = !gathering || !batch.fits(batch.last_len()) || since.get_or_insert_with(Instant::now).elapsed() >= CHUNK_LINGER;
        if due {
            gathering = batch.frames() > 1;
            z_traj.put(batch.take()).wait().map_err(z)?;
            since = None;
        } else {
            std::thread::sleep(CHUNK_LINGER / 4);
        }
    }
    if !batch.is_empty() {
        z_traj.put(batch.take()).wait().map_err(z)?;
    }
    Ok(())
}

/// How long the chunks of one batch wait for more once it has its first, while they come densely.
/// Small chunks then come faster than a subscriber's buffer holds them: waiting, one put carries
/// a hundred 4 KiB chunks instead of eight (zenoh's, the kernel's and the wake-ups' cost is per
/// put), and 100 µs is little beside a network's latency and an actor's rollout.
const CHUNK_LINGER: Duration = Duration::from_micros(100);

/// A host without the replay server, outbound: its episodes (reliably, in order) and each of its
/// processes' status (stamped with this host's index) to the replay server's host; this host's
/// stats queries (`opr stats`, the learner's) and, on the learner's host, its sample requests,
/// answered there (zenoh queries, their replies validated here). Woken as the replay server
/// would be.
fn replay_outbound(plan: &BridgePlan, host_index: u32, session: &zenoh::Session, stop: &AtomicBool, traffic: &Traffic) -> Result<(), BridgeError> {
    let run = plan.run_id.as_str();
    let bus = Bus::open(run, &format!("bridge-{}-replay", plan.cluster.host))?;
    let episodes = bus.episode_subscriber()?;
    let status = bus.status_subscriber()?;
    let wake = bus.listener(topic::WAKE_REPLAY)?;
    let (z_episodes, z_status) = (publisher(session, run, "episodes", CongestionControl::Block)?, publisher(session, run, "status", CongestionControl::Drop)?);
    let stats_server = bus.stats_server()?;
    // Only the learner samples: on its host the bridge stands in for the replay server.
    let sample_server = if plan.side == Side::Main { Some(bus.sample_server()?) } else { None };
    let wake_clients = bus.notifier(topic::WAKE_CLIENTS)?;
    let mut batch = BatchWriter::default();
    while !stop.load(Ordering::Relaxed) {
        let mut rejects = RejectCounts::default();
        let mut busy = false;
        while let Some(Ok(Some(request))) = sample_server.as_ref().map(|s| s.receive()) {
            busy = true;
            let reply = ask_remote(session, run, "samples", request.payload().as_bytes().to_vec(), Duration::from_millis(900));
            let reply = reply.filter(|b| match opr_proto::sample::parse_reply(b, &plan.expect) {
                Ok(_) => true,
                Err(r) => {
                    rejects.count(r.reason);
                    tracing::warn!("a sample reply from the network was rejected: {r}");
                    false
                }
            });
            // Without a valid reply, an empty one: the learner need not wait out its deadline.
            let bytes = reply.unwrap_or_else(|| {
                let mut empty = vec![0u8; REPLY_START];
                write_reply_header(&mut empty, 0, STATUS_REJECTED);
                empty
            });
            traffic.received(bytes.len());
            match request.loan_slice_uninit(bytes.len()) {
                Ok(response) => {
                    let _ = response.write_from_slice(&bytes).send();
                }
                Err(e) => tracing::warn!("could not loan a {}-byte sample reply: {e:?}", bytes.len()),
            }
        }
        while let Ok(Some(request)) = stats_server.receive() {
            busy = true;
            let reply = ask_remote(session, run, "stats", Vec::new(), Duration::from_millis(900)).and_then(|b| StatsReply::from_bytes(&b));
            match reply.filter(|r| r.validate().is_ok()) {
                Some(reply) => {
                    let _ = request.send_copy(reply);
                }
                None => tracing::warn!("no valid stats reply from the replay server's host"),
            }
        }
        if busy {
            let _ = wake_clients.notify();
        }
        busy |= send_batched(&episodes, &z_episodes, &mut batch, traffic)?;
        while let Ok(Some(s)) = status.receive() {
            let mut p = *s.payload();
            p.host = host_index;
            z_status.put(p.as_bytes().to_vec()).wait().map_err(z)?;
        }
        traffic.rejected(&rejects);
        if !busy {
            wait_for(&wake, Duration::from_millis(5));
        }
    }
    Ok(())
}

/// Sends what `from` holds now (at most 64 messages) to `to` in batches; whether there was any.
/// A lone message still goes at once: nothing waits for a batch to fill.
fn send_batched(from: &opr_proto::bus::BytesSubscriber, to: &zenoh::pubsub::Publisher, batch: &mut BatchWriter, traffic: &Traffic) -> Result<bool, BridgeError> {
    let any = take_into(from, to, batch, traffic)?;
    if !batch.is_empty() {
        to.put(batch.take()).wait().map_err(z)?;
    }
    Ok(any)
}

/// Moves what `from` holds now (at most 64 messages) into `batch`, putting it to `to` whenever
/// it is full; whether there was any.
fn take_into(from: &opr_proto::bus::BytesSubscriber, to: &zenoh::pubsub::Publisher, batch: &mut BatchWriter, traffic: &Traffic) -> Result<bool, BridgeError> {
    let mut any = false;
    for _ in 0..64 {
        let Ok(Some(s)) = from.receive() else { break };
        let len = s.payload().len();
        traffic.sent(len);
        any = true;
        if len >= ALONE_BYTES {
            if !batch.is_empty() {
                to.put(batch.take()).wait().map_err(z)?;
            }
            put_lent(to, s)?;
            continue;
        }
        if !batch.fits(len) {
            to.put(batch.take()).wait().map_err(z)?;
        }
        batch.push(s.payload());
    }
    Ok(any)
}

/// Trajectories at least this long go as a batch of their own (a second would not fit beside
/// one), put straight from their shared-memory sample rather than copied into a batch first.
const ALONE_BYTES: usize = MAX_BATCH_BYTES / 2;

/// A received sample's bytes lent to zenoh for one put: zenoh takes an owner it can move between
/// threads, and an iceoryx2 sample is not `Send`. Each view zenoh keeps holds `_lent`.
struct LentSample {
    ptr: *const u8,
    len: usize,
    _lent: Arc<()>,
}

// SAFETY: the bytes are shared memory this process only reads, mapped and unchanged while the
// sample is held; `LentUntilReleased` holds the sample until no `LentSample` is left.
unsafe impl Send for LentSample {}

impl AsRef<[u8]> for LentSample {
    fn as_ref(&self) -> &[u8] {
        // SAFETY: `ptr` and `len` are the held sample's payload (see the `Send` impl).
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }
}

/// Puts `sample` as a batch of its own without copying it here: zenoh copies it into its batches
/// (or fragments) during the put and lets go of it then; [`LentUntilReleased`] keeps the sample
/// until it has.
fn put_lent(to: &zenoh::pubsub::Publisher, sample: iceoryx2::sample::Sample<opr_proto::bus::Ipc, [u8], ()>) -> Result<(), BridgeError> {
    let payload = sample.payload();
    let (ptr, len) = (payload.as_ptr(), payload.len());
    let held = LentUntilReleased { sample: Some(sample), lent: Arc::new(()) };
    let view = LentSample { ptr, len, _lent: held.lent.clone() };
    let mut message = zenoh::bytes::ZBytes::writer();
    message.append(lone_frame_prefix(len).to_vec().into());
    message.append(bytes::Bytes::from_owner(view).into());
    to.put(message.finish()).wait().map_err(z)
}

/// A lent sample, released only once no [`LentSample`] view of it is left, however the put ended
/// (a panic included). A put that gave up on a stalled link can leave zenoh's fragmenting stage
/// holding the view until the link's transport is closed: meanwhile this waits, as a blocked put
/// would have, and says so every 5 s.
struct LentUntilReleased {
    sample: Option<iceoryx2::sample::Sample<opr_proto::bus::Ipc, [u8], ()>>,
    lent: Arc<()>,
}

impl Drop for LentUntilReleased {
    fn drop(&mut self) {
        let since = Instant::now();
        let mut warned = 0;
        // `get_mut` succeeds once this is the last reference, with acquire ordering: zenoh's
        // reads of the bytes happen before the sample goes back.
        while Arc::get_mut(&mut self.lent).is_none() {
            if since.elapsed() >= Duration::from_secs(5 * (warned + 1)) {
                warned += 1;
                tracing::warn!("zenoh still holds a trajectory's shared memory {} s after its put (a stalled link?); the bridge waits for it", 5 * warned);
            }
            std::thread::sleep(Duration::from_micros(20));
        }
        self.sample.take();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Large trajectories go from their shared-memory samples without a copy: each arrives whole,
    /// as a batch of one frame, and each sample is released after its put (more of them pass than
    /// a subscriber may hold borrowed at once).
    #[test]
    fn large_trajectories_are_put_from_their_samples_and_the_samples_released() {
        let run = format!("bridge-lent-{}", std::process::id());
        let bus = Bus::open(&run, "lent-test").unwrap();
        let (traj, from) = (bus.traj_publisher(1 << 20).unwrap(), bus.traj_subscriber().unwrap());
        let config = zenoh_config(&ClusterConfig { mode: Mode::Peer, ..ClusterConfig::default() }).unwrap();
        let session = zenoh::open(config).wait().unwrap();
        let got = Arc::new(std::sync::Mutex::new(Vec::new()));
        let sink = got.clone();
        let _sub = session.declare_subscriber(key(&run, "traj")).callback(move |s| sink.lock().unwrap().push(s.payload().to_bytes().into_owned())).wait().unwrap();
        let to = publisher(&session, &run, "traj", CongestionControl::Block).unwrap();
        let (mut batch, traffic) = (BatchWriter::default(), Traffic::default());
        let sizes = [ALONE_BYTES, 3000, ALONE_BYTES + 7, 1 << 20, ALONE_BYTES, ALONE_BYTES, ALONE_BYTES];
        for (i, &len) in sizes.iter().enumerate() {
            send_in_place(&traj, len, |b| {
                b.fill(i as u8);
                Ok::<(), std::convert::Infallible>(())
            })
            .unwrap()
            .unwrap();
            while take_into(&from, &to, &mut batch, &traffic).unwrap() {}
        }
        if !batch.is_empty() {
            to.put(batch.take()).wait().unwrap();
        }
        let frames: Vec<Vec<u8>> = got.lock().unwrap().iter().flat_map(|m| crate::batch::tests::frames(&m.clone().into()).0).collect();
        let want: Vec<Vec<u8>> = sizes.iter().enumerate().map(|(i, &len)| vec![i as u8; len]).collect();
        assert_eq!(frames.len(), want.len());
        assert!(frames == want, "the frames came back changed or out of order");
        drop((traj, from, bus));
        opr_proto::bus::remove_run_files(&run);
    }

    /// A remote batch with forged frames among good ones: each bad frame is refused for its own
    /// reason from its header alone (no room set aside for it), and the good frames after it
    /// still arrive on this host's topic.
    #[test]
    fn forged_frames_are_refused_by_their_headers_and_the_rest_of_the_batch_goes_on() {
        use opr_proto::traj::{ObsDtype, TrajWriter};
        use opr_proto::AlignedBuf;
        let run = format!("bridge-forged-{}", std::process::id());
        let bus = Bus::open(&run, "forged-test").unwrap();
        let (traj, local) = (bus.traj_publisher(4096).unwrap(), bus.traj_subscriber().unwrap());
        let chunk = |obs_len: usize| {
            let shape = TrajShape { agents: 1, steps: 4, obs_len, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
            let mut buf = AlignedBuf::zeroed(shape.total_len());
            let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
            for t in 0..4 {
                w.set_step(t, 0, 1, &vec![0.5f32; obs_len], 1, 0.1, 0, &[0.5, 0.5], &[0.0, 0.0]);
            }
            buf.as_bytes().to_vec()
        };
        let good = chunk(4);
        // Its header claims twice its length (the length a forger would make huge).
        let mut long_claim = good.clone();
        long_claim[8..12].copy_from_slice(&(2 * good.len() as u32).to_le_bytes());
        let mut batch = BatchWriter::default();
        for frame in [&chunk(3), &good, &long_claim, &good[..10].to_vec(), &good] {
            batch.push(frame);
        }
        let expect = Expect { obs_len: Some(4), num_actions: Some(2), ..Expect::any() };
        let (mut wake, traffic, mut rejects) = (Wake::new(bus.notifier(topic::WAKE_LEARNER).unwrap(), 8), Traffic::default(), RejectCounts::default());
        republish_batch(&traj, &batch.take().into(), &expect, TrajKind::Chunk, &mut wake, &traffic, &mut rejects).unwrap();
        assert_eq!((rejects.get(RejectReason::BadShape), rejects.get(RejectReason::BadLength), rejects.get(RejectReason::Truncated)), (1, 1, 1));
        let mut arrived = Vec::new();
        while let Ok(Some(s)) = local.receive() {
            arrived.push(s.payload().to_vec());
        }
        assert!(arrived == [good.clone(), good], "{} frames arrived", arrived.len());
        drop((traj, local, wake, bus));
        opr_proto::bus::remove_run_files(&run);
    }

    #[test]
    fn every_relayed_credit_carries_this_bridges_route_epoch_not_the_remote_value() {
        let epoch = AtomicU16::new(7);
        let mut remote = Credits::new(3);
        remote.link_epoch = 99;
        assert_eq!(relay_credits(remote, &epoch).link_epoch, 7, "a remote host cannot make actors write off");
        assert_eq!(relay_credits(Credits::new(3), &epoch).link_epoch, 7);
        epoch.fetch_add(1, Ordering::Relaxed);
        let c = relay_credits(Credits::new(3), &epoch);
        assert!(c.link_epoch == 8 && c.validate().is_ok());
        assert_eq!(relay_credits(Credits::new(3), &epoch).link_epoch, 8);
    }
}
