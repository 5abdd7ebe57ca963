//! The bridge process: local iceoryx2 topics ⇄ zenoh, one loop, no protocol of our own.

use crate::config::{ClusterConfig, Mode};
use iceoryx2::port::update_connections::UpdateConnections;
use opr_proto::bus::{send_in_place, topic, wait_for, Bus, BytesPublisher};
use opr_proto::control::{Control, Credits};
use opr_proto::plain::Plain;
use opr_proto::stats::{StatsReply, StatsRequest};
use opr_proto::status::{rss_bytes, ProcessStatus, Role};
use opr_proto::traj::{Expect, TrajKind, TrajView};
use opr_proto::{RejectCounts, RejectReason};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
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

/// Which way the topics flow through this host's bridge.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// The learner's host: chunks, episodes and status come in; params, control, credits go out.
    Main,
    /// A host of actors only: the reverse.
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

/// Counts of what crossed, for the log and the bridge's status.
#[derive(Default)]
struct Traffic {
    sent: u64,
    received: u64,
    bytes: u64,
}

/// Runs the bridge until `stop` is set.
pub fn run(plan: &BridgePlan, stop: &AtomicBool) -> Result<(), BridgeError> {
    let host_index = plan.cluster.host_index().ok_or_else(|| BridgeError::Config(format!("host {:?} is not in cluster.hosts", plan.cluster.host)))? as u32;
    let bus = Bus::open(&plan.run_id, &format!("bridge-{}", plan.cluster.host))?;
    bus.cleanup_dead_nodes();
    let session = zenoh::open(zenoh_config(&plan.cluster)?).wait().map_err(z)?;
    let run = plan.run_id.as_str();
    let _token = session.liveliness().declare_token(key(run, &format!("hosts/{}", plan.cluster.host))).wait().map_err(z)?;
    let hosts = session.liveliness().declare_subscriber(key(run, "hosts/*")).history(true).wait().map_err(z)?;
    tracing::info!("bridge of host {} ({:?} side) for run {run}: zenoh {}", plan.cluster.host, plan.side, session.zid());
    let mut heartbeat = BridgeStatus { publisher: bus.status_publisher()?, status: ProcessStatus::new(Role::Bridge, 0), rejects: RejectCounts::default(), traffic: Traffic::default(), since: Instant::now() };
    let mut present: std::collections::BTreeSet<String> = Default::default();
    let mut each_pass = |rejects_now: &RejectCounts, t: Traffic| {
        while let Ok(Some(s)) = hosts.try_recv() {
            note_host(&mut present, &s);
        }
        heartbeat.fold(rejects_now, t);
    };
    let result = match plan.side {
        Side::Main => main_side(plan, &bus, &session, stop, &mut each_pass),
        Side::Actors => actor_side(plan, host_index, &bus, &session, stop, &mut each_pass),
    };
    let _ = session.close().wait();
    result
}

fn note_host(present: &mut std::collections::BTreeSet<String>, s: &zenoh::sample::Sample) {
    let name = s.key_expr().as_str().rsplit('/').next().unwrap_or("?").to_string();
    match s.kind() {
        SampleKind::Put => {
            if present.insert(name.clone()) {
                tracing::info!("host {name} joined");
            }
        }
        SampleKind::Delete => {
            if present.remove(&name) {
                tracing::warn!("host {name} left");
            }
        }
    }
}

/// The bridge's own status: what crossed and what was rejected, published once a second.
struct BridgeStatus {
    publisher: iceoryx2::port::publisher::Publisher<opr_proto::bus::Ipc, ProcessStatus, ()>,
    status: ProcessStatus,
    rejects: RejectCounts,
    traffic: Traffic,
    since: Instant,
}

impl BridgeStatus {
    /// Adds one pass's counts; publishes when a second has gone by.
    fn fold(&mut self, rejects: &RejectCounts, t: Traffic) {
        self.rejects.add(rejects);
        self.traffic.sent += t.sent;
        self.traffic.received += t.received;
        self.traffic.bytes += t.bytes;
        if self.since.elapsed() >= Duration::from_secs(1) {
            let s = &mut self.status;
            s.updates = self.traffic.sent;
            s.episodes = self.traffic.received;
            s.frames_per_s = self.traffic.bytes as f64 / self.since.elapsed().as_secs_f64();
            s.rss_bytes = rss_bytes();
            s.rejected = self.rejects.0;
            let _ = self.publisher.send_copy(*s);
            self.traffic.bytes = 0;
            self.since = Instant::now();
        }
    }
}

/// Called once per pass of a side's loop with that pass's rejections and traffic.
type Tick<'a> = dyn FnMut(&RejectCounts, Traffic) + 'a;

/// Copies `bytes` into a loan of `publisher` and sends it only if it parses as a trajectory of
/// `kind` (validated in place, in the aligned loan).
fn republish_traj(publisher: &BytesPublisher, bytes: &[u8], expect: &Expect, kind: TrajKind, rejects: &mut RejectCounts) -> Result<bool, BridgeError> {
    let sent = send_in_place(publisher, bytes.len(), |buf| {
        buf.copy_from_slice(bytes);
        match TrajView::parse(buf, expect) {
            Ok(v) if v.kind == kind => Ok(()),
            Ok(_) => Err(RejectReason::BadKind),
            Err(r) => Err(r.reason),
        }
    })?;
    match sent {
        Ok(()) => Ok(true),
        Err(reason) => {
            rejects.count(reason);
            tracing::warn!("remote {kind:?} rejected: {}", reason.as_str());
            Ok(false)
        }
    }
}

fn main_side(plan: &BridgePlan, bus: &Bus, session: &zenoh::Session, stop: &AtomicBool, tick: &mut Tick) -> Result<(), BridgeError> {
    let run = plan.run_id.as_str();
    let z_traj = session.declare_subscriber(key(run, "traj")).wait().map_err(z)?;
    let z_episodes = session.declare_subscriber(key(run, "episodes")).wait().map_err(z)?;
    let z_status = session.declare_subscriber(key(run, "status")).wait().map_err(z)?;
    let traj = bus.traj_publisher(64 << 10)?;
    let episodes = bus.episode_publisher(64 << 10)?;
    let status = bus.status_publisher()?;
    let wake_learner = bus.notifier(topic::WAKE_LEARNER)?;
    let wake_replay = bus.notifier(topic::WAKE_REPLAY)?;
    let params = bus.params_subscriber()?;
    let control = bus.control_subscriber()?;
    let credits = bus.credits_subscriber()?;
    let wake = bus.listener(topic::WAKE_ACTORS)?;
    let put = |topic: &str, cc: CongestionControl| session.declare_publisher(key(run, topic)).congestion_control(cc).wait().map_err(z);
    let (z_params, z_control, z_credits) = (put("params", CongestionControl::Drop)?, put("control", CongestionControl::Block)?, put("credits", CongestionControl::Block)?);
    let mut last_control: Option<Control> = None;
    // Other hosts' `opr stats`: their bridges ask here, this host's replay server answers.
    let z_stats = session.declare_queryable(key(run, "stats")).wait().map_err(z)?;
    let stats_client = bus.stats_client()?;
    while !stop.load(Ordering::Relaxed) {
        while let Ok(Some(query)) = z_stats.try_recv() {
            if let Some(reply) = local_stats(&stats_client, &wake_replay) {
                let _ = query.reply(query.key_expr().clone(), reply.as_bytes().to_vec()).wait();
            }
        }
        let mut rejects = RejectCounts::default();
        let mut t = Traffic::default();
        let mut busy = false;
        for _ in 0..64 {
            let Ok(Some(s)) = z_traj.try_recv() else { break };
            let bytes = s.payload().to_bytes();
            t.received += 1;
            t.bytes += bytes.len() as u64;
            busy = true;
            if republish_traj(&traj, &bytes, &plan.expect, TrajKind::Chunk, &mut rejects)? {
                let _ = wake_learner.notify();
            }
        }
        for _ in 0..64 {
            let Ok(Some(s)) = z_episodes.try_recv() else { break };
            let bytes = s.payload().to_bytes();
            t.received += 1;
            busy = true;
            if republish_traj(&episodes, &bytes, &Expect { obs_len: None, num_actions: None, ..plan.expect }, TrajKind::Episode, &mut rejects)? {
                let _ = wake_replay.notify();
            }
        }
        while let Ok(Some(s)) = z_status.try_recv() {
            match ProcessStatus::from_bytes(&s.payload().to_bytes()).filter(|p| p.validate().is_ok()) {
                Some(p) => {
                    let _ = status.send_copy(p);
                }
                None => rejects.count(RejectReason::BadLength),
            }
        }
        // Outgoing: the latest of each, as the learner publishes them.
        while let Ok(Some(p)) = params.receive() {
            z_params.put(p.payload().to_vec()).wait().map_err(z)?;
            t.sent += 1;
            t.bytes += p.payload().len() as u64;
            busy = true;
        }
        while let Ok(Some(c)) = control.receive() {
            z_control.put(c.payload().as_bytes().to_vec()).wait().map_err(z)?;
            last_control = Some(*c.payload());
            t.sent += 1;
        }
        while let Ok(Some(c)) = credits.receive() {
            z_credits.put(c.payload().as_bytes().to_vec()).wait().map_err(z)?;
            t.sent += 1;
        }
        tick(&rejects, t);
        if !busy {
            wait_for(&wake, Duration::from_millis(1));
        }
    }
    // The main host's bridge goes when the run does (the learner finished, or Ctrl-C): tell the
    // other hosts' actors to stop, since the learner's own Stop may not have crossed yet.
    let (target, seq) = last_control.map_or((0, 1), |c| (c.target_id, c.seq + 1));
    let _ = z_control.put(Control::new(opr_proto::control::Phase::Stop, target, seq).with_store(false).as_bytes().to_vec()).wait();
    Ok(())
}

/// The local replay server's stats (None when it does not answer within a second).
fn local_stats(client: &opr_proto::bus::StatsClient, wake: &iceoryx2::port::notifier::Notifier<opr_proto::bus::Ipc>) -> Option<StatsReply> {
    let pending = client.send_copy(StatsRequest::new()).ok()?;
    let _ = wake.notify();
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline {
        if let Ok(Some(r)) = pending.receive() {
            return Some(*r.payload());
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    None
}

/// This host's `opr stats`, answered by the main host's replay server (a zenoh query).
fn remote_stats(session: &zenoh::Session, run: &str) -> Option<StatsReply> {
    let replies = session.get(key(run, "stats")).timeout(Duration::from_secs(2)).wait().ok()?;
    let sample = replies.recv().ok()?.into_result().ok()?;
    StatsReply::from_bytes(&sample.payload().to_bytes()).filter(|r| r.validate().is_ok())
}

fn actor_side(plan: &BridgePlan, host_index: u32, bus: &Bus, session: &zenoh::Session, stop: &AtomicBool, tick: &mut Tick) -> Result<(), BridgeError> {
    let run = plan.run_id.as_str();
    let z_params = session.declare_subscriber(key(run, "params")).wait().map_err(z)?;
    let z_control = session.declare_subscriber(key(run, "control")).wait().map_err(z)?;
    let z_credits = session.declare_subscriber(key(run, "credits")).wait().map_err(z)?;
    let params = bus.params_publisher(64 << 10)?;
    let control = bus.control_publisher()?;
    let credits = bus.credits_publisher()?;
    let wake_actors = bus.notifier(topic::WAKE_ACTORS)?;
    let traj = bus.traj_subscriber()?;
    let episodes = bus.episode_subscriber()?;
    let status = bus.status_subscriber()?;
    let wake = bus.listener(topic::WAKE_LEARNER)?;
    let put = |topic: &str, cc: CongestionControl| session.declare_publisher(key(run, topic)).congestion_control(cc).wait().map_err(z);
    let (z_traj, z_episodes, z_status) = (put("traj", CongestionControl::Block)?, put("episodes", CongestionControl::Block)?, put("status", CongestionControl::Drop)?);
    // There is no replay server here: `opr stats` on this host is answered from the main host's.
    let stats_server = bus.stats_server()?;
    while !stop.load(Ordering::Relaxed) {
        while let Ok(Some(request)) = stats_server.receive() {
            if request.payload().validate().is_ok() {
                if let Some(reply) = remote_stats(session, run) {
                    let _ = request.send_copy(reply);
                }
            }
        }
        let mut rejects = RejectCounts::default();
        let mut t = Traffic::default();
        let mut busy = false;
        while let Ok(Some(s)) = z_params.try_recv() {
            let bytes = s.payload().to_bytes();
            t.received += 1;
            t.bytes += bytes.len() as u64;
            busy = true;
            let sent = send_in_place(&params, bytes.len(), |buf| {
                buf.copy_from_slice(&bytes);
                opr_proto::params::ParamsView::parse(buf, None).map(|_| ()).map_err(|r| r.reason)
            })?;
            match sent {
                Ok(()) => {
                    let _ = wake_actors.notify();
                }
                Err(reason) => rejects.count(reason),
            }
        }
        while let Ok(Some(s)) = z_control.try_recv() {
            busy = true;
            match Control::from_bytes(&s.payload().to_bytes()).map(|c| (c, c.validate(plan.num_targets))) {
                Some((c, Ok(_))) => {
                    let _ = control.send_copy(c);
                    let _ = wake_actors.notify();
                }
                Some((_, Err(r))) => rejects.count(r.reason),
                None => rejects.count(RejectReason::BadLength),
            }
        }
        while let Ok(Some(s)) = z_credits.try_recv() {
            busy = true;
            match Credits::from_bytes(&s.payload().to_bytes()).map(|c| (c, c.validate())) {
                Some((c, Ok(()))) => {
                    let _ = credits.send_copy(c);
                    let _ = wake_actors.notify();
                }
                Some((_, Err(r))) => rejects.count(r.reason),
                None => rejects.count(RejectReason::BadLength),
            }
        }
        // Outgoing: every chunk and episode, reliably, in order; status once a second per process.
        for _ in 0..64 {
            let Ok(Some(s)) = traj.receive() else { break };
            z_traj.put(s.payload().to_vec()).wait().map_err(z)?;
            t.sent += 1;
            t.bytes += s.payload().len() as u64;
            busy = true;
        }
        for _ in 0..64 {
            let Ok(Some(s)) = episodes.receive() else { break };
            z_episodes.put(s.payload().to_vec()).wait().map_err(z)?;
            t.sent += 1;
            busy = true;
        }
        while let Ok(Some(s)) = status.receive() {
            let mut p = *s.payload();
            p.host = host_index;
            z_status.put(p.as_bytes().to_vec()).wait().map_err(z)?;
        }
        tick(&rejects, t);
        if !busy {
            // A history-1 topic hands its latest to a late subscriber only when the publisher looks
            // at its connections: a (re)started actor gets the parameters.
            let _ = params.update_connections();
            let _ = control.update_connections();
            let _ = credits.update_connections();
            wait_for(&wake, Duration::from_millis(1));
        }
    }
    Ok(())
}
