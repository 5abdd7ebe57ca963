//! The actor process: parameters and control at rollout boundaries → one rollout written in place
//! into a loaned chunk → send → finished episodes to the replay server → status.

use opr_proto::ConfigError;
use crate::pool::{AgentPool, Policy};
use opr_policy::net::{Model, NetConfig};
use opr_proto::bus::{send_in_place, topic, wait_for, Bus, BytesSubscriber};
use opr_proto::control::{Credits, Phase};
use opr_proto::params::ParamsView;
use opr_proto::status::{rss_bytes, ProcessStatus, Role};
use opr_proto::traj::{TrajKind, TrajWriter};
use opr_proto::RejectCounts;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The `[actor]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Steps per rollout chunk (A3C's t_max).
    pub t_max: usize,
    /// Chunks this process may have sent that the learner has not consumed yet: bounds the policy lag
    /// (1 = synchronous A2C; 2 = one rollout is collected while the learner updates on the other).
    pub max_inflight: u64,
    /// After waiting this long for the learner, collect anyway (a learner that restarted or waits for
    /// a dead actor's chunks must not stall the others).
    pub max_wait_ms: u64,
    /// Send finished episodes to the replay server.
    pub send_episodes: bool,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self { t_max: 20, max_inflight: 2, max_wait_ms: 1000, send_episodes: true }
    }
}

impl ActorConfig {
    /// Checks every numeric key's range; the message names the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.t_max == 0 || self.t_max > 1000 {
            return Err(ConfigError::new("actor.t_max", format!("{} is outside 1..=1000", self.t_max)));
        }
        if self.max_inflight == 0 || self.max_inflight > 64 {
            return Err(ConfigError::new("actor.max_inflight", format!("{} is outside 1..=64", self.max_inflight)));
        }
        if self.max_wait_ms == 0 || self.max_wait_ms > 600_000 {
            return Err(ConfigError::new("actor.max_wait_ms", format!("{} is outside 1..=600000 (ms)", self.max_wait_ms)));
        }
        Ok(())
    }
}

/// Everything one actor process needs, resolved by the launcher.
#[derive(Clone, Debug)]
pub struct ActorPlan {
    pub run_id: String,
    pub seed: u64,
    pub world: crate::world::WorldName,
    /// Index of this actor process (0..procs).
    pub index: u32,
    /// Run-wide ids of the agents this process steps.
    pub agent_ids: Vec<u32>,
    pub net: NetConfig,
    pub config: ActorConfig,
    /// The later life this process begins ([`crate::pool::later_life`]); `None`: the run's first.
    pub life: Option<u64>,
}

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Bus(#[from] opr_proto::bus::BusError),
    #[error("network: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Config(String),
    #[error("iceoryx2 {0}")]
    Send(String),
    #[error(transparent)]
    World(#[from] crate::world::WorldError),
    #[error(transparent)]
    Rollout(#[from] crate::pool::RolloutError),
}

/// Loads the newest valid parameters on the topic if they are newer than the policy's (or the
/// policy has none yet, `loaded` false). Rejected snapshots are counted. Returns whether it loaded.
fn newest_params(sub: &BytesSubscriber, arch: u32, loaded: &mut bool, policy: &mut Policy, rejects: &mut RejectCounts) -> Result<bool, ActorError> {
    let mut updated = false;
    loop {
        let sample = match sub.receive() {
            Ok(Some(s)) => s,
            Ok(None) => break,
            Err(e) => {
                tracing::warn!("receiving parameters: {e:?}");
                break;
            }
        };
        match ParamsView::parse(sample.payload(), Some(arch)) {
            Ok(p) if !*loaded || p.header.version > policy.version => {
                policy.load_flat(p.weights)?;
                policy.version = p.header.version;
                policy.behaviour = p.behaviour;
                *loaded = true;
                updated = true;
            }
            Ok(_) => {}
            Err(r) => {
                rejects.count(r.reason);
                tracing::warn!("parameters rejected: {r}");
            }
        }
    }
    Ok(updated)
}

/// This actor's view of the learner's flow-control credits.
#[derive(Debug, Default)]
struct Inflight {
    incarnation: Option<u64>,
    /// The route epoch of the last credits ([`Credits::link_epoch`]).
    link_epoch: Option<u16>,
    sent: u64,
    consumed: u64,
}

impl Inflight {
    fn update(&mut self, c: &Credits, index: usize) {
        let consumed = c.consumed.get(index).copied().unwrap_or(0);
        if self.incarnation != Some(c.incarnation) {
            // A new learner (or our first credits): start counting from what it has consumed.
            self.incarnation = Some(c.incarnation);
            self.sent = consumed;
        }
        self.consumed = consumed;
        if self.link_epoch.is_some_and(|e| e != c.link_epoch) {
            // The route to the learner's host was lost and is back: what was in flight is gone.
            self.write_off();
        }
        self.link_epoch = Some(c.link_epoch);
    }
    fn count(&self) -> u64 {
        self.sent.saturating_sub(self.consumed)
    }
    /// After waiting `max_wait_ms` in vain, or at once when credits say so: the chunks not consumed
    /// yet are written off (lost with a restarted learner or a broken link), so one loss does not
    /// slow every later chunk.
    fn write_off(&mut self) {
        self.sent = self.sent.min(self.consumed);
    }
}

/// Runs until the learner says stop or `stop` is set.
pub fn run(plan: &ActorPlan, stop: &AtomicBool) -> Result<(), ActorError> {
    let cfg = &plan.config;
    let worlds = plan.world.open(plan.agent_ids.len())?;
    let mut pool = AgentPool::new(worlds, plan.agent_ids.clone(), plan.seed, 0)?;
    if let Some(life) = plan.life {
        pool.begin_life(life)?;
    }
    pool.record_episodes = cfg.send_episodes;
    let spec = pool.spec();
    let shape = pool.chunk_shape(cfg.t_max, plan.net.state_len());
    let bus = Bus::open(&plan.run_id, &format!("actor-{}", plan.index))?;
    bus.cleanup_dead_nodes();
    let traj = bus.traj_publisher(shape.total_len())?;
    let episodes = bus.episode_publisher(64 * 1024)?;
    let params = bus.params_subscriber()?;
    let control = bus.control_subscriber()?;
    let credits = bus.credits_subscriber()?;
    let mut inflight = Inflight::default();
    let status_pub = bus.status_publisher()?;
    let wake = bus.listener(topic::WAKE_ACTORS)?;
    let wake_learner = bus.notifier(topic::WAKE_LEARNER)?;
    let wake_replay = bus.notifier(topic::WAKE_REPLAY)?;
    let arch = plan.net.arch_hash();
    let mut policy = Policy::new(Model::new(plan.net, plan.seed)?);
    let mut rejects = RejectCounts::default();
    // Its host is in its run-wide index.
    let mut status = ProcessStatus { host: plan.index / opr_proto::status::ACTOR_PROCS_PER_HOST, ..ProcessStatus::new(Role::Actor, plan.index) };
    let mut loaded = false;
    let mut phase = Phase::Train;
    let mut store = true;
    // Collection rollouts are not trained on: they are written here and only their episodes leave.
    let mut scratch = opr_proto::AlignedBuf::zeroed(shape.total_len());
    let (mut episodes_sent, mut tick, mut tick_steps, mut last_return) = (0u64, Instant::now(), 0u64, 0.0f64);

    // Once a second, wherever the loop is (also while it waits for parameters or credits): the
    // supervisor reads a silent process as hung.
    // `last`: the final one, sent however soon (a short run's steps are counted too).
    let mut heartbeat = |pool: &AgentPool, version: u64, rejects: &RejectCounts, episodes_sent: u64, last_return: f64, tick_steps: &mut u64, last: bool| {
        if last || tick.elapsed() >= Duration::from_secs(1) {
            status.env_steps = pool.env_steps;
            status.episodes = episodes_sent;
            status.policy_version = version;
            status.frames_per_s = *tick_steps as f64 / tick.elapsed().as_secs_f64();
            status.mean_return = last_return;
            status.rss_bytes = rss_bytes();
            status.rejected = rejects.0;
            let _ = status_pub.send_copy(status);
            tick = Instant::now();
            *tick_steps = 0;
        }
    };
    // The learner's newest word: phase, target, whether episodes are stored.
    let read_control = |pool: &mut AgentPool, phase: &mut Phase, store: &mut bool, rejects: &mut RejectCounts| -> Result<(), ActorError> {
        while let Ok(Some(c)) = control.receive() {
            match c.validate(spec.num_targets) {
                Ok(p) => {
                    *phase = p;
                    *store = c.stores_episodes();
                    pool.set_target(c.target_id)?;
                }
                Err(r) => {
                    rejects.count(r.reason);
                    tracing::warn!("control rejected: {r}");
                }
            }
        }
        Ok(())
    };
    while !stop.load(Ordering::Relaxed) {
        heartbeat(&pool, policy.version, &rejects, episodes_sent, last_return, &mut tick_steps, false);
        read_control(&mut pool, &mut phase, &mut store, &mut rejects)?;
        if phase == Phase::Stop {
            break;
        }
        if phase != Phase::Train {
            // Collect (and Evaluate, which the experiment runs from snapshots): run the trained
            // policy with no chunks for the learner, so no flow control either.
            newest_params(&params, arch, &mut loaded, &mut policy, &mut rejects)?;
            if !loaded || phase != Phase::Collect {
                wait_for(&wake, Duration::from_millis(20));
                continue;
            }
            let mut w = TrajWriter::new(scratch.as_mut_bytes(), TrajKind::Chunk, shape).map_err(|r| ActorError::Config(r.to_string()))?;
            pool.rollout(&policy, &mut w, plan.index)?;
            tick_steps += (shape.steps * shape.agents) as u64;
            episodes_sent += send_finished(&mut pool, &episodes, &spec, plan.index, cfg.send_episodes && store, &mut last_return)?;
            let _ = wake_replay.notify();
            continue;
        }
        // Bound the policy lag: wait while the learner has not consumed our earlier chunks.
        let waited = Instant::now();
        loop {
            newest_params(&params, arch, &mut loaded, &mut policy, &mut rejects)?;
            while let Ok(Some(c)) = credits.receive() {
                match c.validate() {
                    Ok(()) => inflight.update(&c, plan.index as usize),
                    Err(r) => rejects.count(r.reason),
                }
            }
            heartbeat(&pool, policy.version, &rejects, episodes_sent, last_return, &mut tick_steps, false);
            // A stop (or a switch to collection) must not wait for credits that may never come.
            read_control(&mut pool, &mut phase, &mut store, &mut rejects)?;
            let ready = loaded && inflight.count() < cfg.max_inflight;
            if ready || phase != Phase::Train || stop.load(Ordering::Relaxed) {
                break;
            }
            if loaded && waited.elapsed() >= Duration::from_millis(cfg.max_wait_ms) {
                inflight.write_off();
                break;
            }
            wait_for(&wake, Duration::from_millis(20));
        }
        if !loaded || phase != Phase::Train || stop.load(Ordering::Relaxed) {
            continue;
        }

        let sent = send_in_place(&traj, shape.total_len(), |buf| -> Result<(), ActorError> {
            let mut w = TrajWriter::new(buf, TrajKind::Chunk, shape).map_err(|r| ActorError::Config(r.to_string()))?;
            pool.rollout(&policy, &mut w, plan.index)?;
            Ok(())
        })?;
        sent?;
        let _ = wake_learner.notify();
        inflight.sent += 1;
        tick_steps += (shape.steps * shape.agents) as u64;

        episodes_sent += send_finished(&mut pool, &episodes, &spec, plan.index, cfg.send_episodes && store, &mut last_return)?;
        if cfg.send_episodes && store {
            let _ = wake_replay.notify();
        }

    }
    heartbeat(&pool, policy.version, &rejects, episodes_sent, last_return, &mut tick_steps, true);
    Ok(())
}

/// Sends the pool's finished episodes to the replay server (when `send`) and recycles them.
fn send_finished(pool: &mut AgentPool, episodes: &opr_proto::bus::BytesPublisher, spec: &crate::world::WorldSpec, index: u32, send: bool, last_return: &mut f64) -> Result<u64, ActorError> {
    let mut sent = 0;
    for ep in pool.take_finished() {
        *last_return = ep.episode_return as f64;
        if send {
            let len = ep.shape(spec).total_len();
            send_in_place(episodes, len, |buf| ep.write(spec, index, buf))?.map_err(|r| ActorError::Config(r.to_string()))?;
            sent += 1;
        }
        pool.recycle(ep);
    }
    Ok(sent)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn credits(incarnation: u64, consumed: u64, link_epoch: u16) -> Credits {
        let mut c = Credits::new(incarnation);
        c.consumed[3] = consumed;
        c.link_epoch = link_epoch;
        c
    }

    #[test]
    fn in_flight_chunks_are_written_off_at_once_when_the_route_epoch_changes() {
        let mut f = Inflight::default();
        f.update(&credits(7, 10, 40), 3);
        f.sent += 2;
        assert_eq!(f.count(), 2);
        // The same epoch, however often: still two in flight (the actor would wait).
        f.update(&credits(7, 10, 40), 3);
        f.update(&credits(7, 10, 40), 3);
        assert_eq!(f.count(), 2);
        // The route to the learner's host was lost and is back: nothing counts in flight any more,
        // and later credits of that epoch (the flag is sticky, not one message) change nothing.
        f.update(&credits(7, 10, 41), 3);
        assert_eq!(f.count(), 0);
        f.sent += 1;
        f.update(&credits(7, 10, 41), 3);
        assert_eq!(f.count(), 1);
        // A chunk of the old session arriving late cannot make the count negative.
        f.update(&credits(7, 13, 41), 3);
        assert_eq!(f.count(), 0);
    }
}
