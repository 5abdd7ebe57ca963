//! The learner process: receive chunks → update → publish parameters → metrics → stop condition.

use crate::a2c::{A2c, A2cConfig, RolloutBatch, UpdateStats};
use crate::metrics::{EpisodeTracker, MetricsCsv, MetricsRow};
use crate::net::{Model, NetConfig};
use iceoryx2::port::update_connections::UpdateConnections;
use opr_proto::bus::{topic, wait_for, Bus, BytesPublisher};
use opr_proto::control::{Control, Credits, Phase};
use opr_proto::params::{params_len, write_params};
use opr_proto::status::{rss_bytes, ProcessStatus, Role};
use opr_proto::traj::{Expect, TrajView};
use opr_proto::RejectCounts;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The `[learner]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Width of the network's torso layers.
    pub hidden: usize,
    /// Agent-rollouts (of t_max steps) per gradient step: 32 = one rollout of each of A3C's 32 agents.
    pub rollouts_per_update: usize,
    /// Stop after this many environment steps have been trained on.
    pub max_env_steps: u64,
    /// Stop early once the mean return over the last `solve_window` episodes reaches this (0: never).
    pub solve_return: f64,
    pub solve_window: usize,
    /// Write a checkpoint every this many updates (and at stop); 0 = only at stop.
    pub checkpoint_every: u64,
    /// On-policy update hyperparameters.
    pub a2c: A2cConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self { hidden: 64, rollouts_per_update: 32, max_env_steps: 3_000_000, solve_return: 475.0, solve_window: 20, checkpoint_every: 200, a2c: A2cConfig::default() }
    }
}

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
    pub rejected: u64,
    pub stop_reason: String,
}

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Bus(#[from] opr_proto::bus::BusError),
    #[error("network: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error("iceoryx2 {0}")]
    Send(String),
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
}

fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> LearnerError + '_ {
    move |err| LearnerError::Io { path: path.to_path_buf(), err }
}

fn publish_params(publisher: &BytesPublisher, version: u64, arch: u32, weights: &[f32]) -> Result<(), LearnerError> {
    opr_proto::bus::send_in_place(publisher, params_len(weights.len()), |buf| {
        write_params(buf, version, arch, weights);
        Ok::<(), std::convert::Infallible>(())
    })?
    .map_err(|never| match never {})
}

/// Runs until the stop condition (budget or solved) or until `stop` is set. Returns the summary.
pub fn run(plan: &LearnerPlan, stop: &AtomicBool) -> Result<Summary, LearnerError> {
    let cfg = &plan.config;
    let bus = Bus::open(&plan.run_id, "learner")?;
    bus.cleanup_dead_nodes();
    let traj = bus.traj_subscriber()?;
    let wake = bus.listener(topic::WAKE_LEARNER)?;
    let wake_actors = bus.notifier(topic::WAKE_ACTORS)?;
    let model = Model::new(plan.net, plan.seed)?;
    let arch = plan.net.arch_hash();
    let params = bus.params_publisher(params_len(model.num_params()))?;
    let control = bus.control_publisher()?;
    let credits_pub = bus.credits_publisher()?;
    let mut credits = Credits::new(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(1) ^ std::process::id() as u64);
    let _ = credits_pub.send_copy(credits);
    let status_pub = bus.status_publisher()?;
    let mut a2c = A2c::new(&model, cfg.a2c)?;

    let metrics_path = plan.run_dir.join("metrics.csv");
    let mut csv = MetricsCsv::open(&metrics_path).map_err(io(&metrics_path))?;
    let mut version = 0u64;
    let (mut env_steps, mut updates, mut episodes_before, mut wall_before) = (0u64, 0u64, 0u64, 0.0f64);
    if plan.resume {
        match crate::checkpoint::load(&plan.run_dir, &model, &mut a2c.opt)? {
            Some(m) => {
                let weights_l1: f64 = model.flat_params()?.iter().map(|w| w.abs() as f64).sum();
                tracing::info!("resumed from {}: version {}, {} env steps, {} updates, weights L1 {weights_l1:.6}", m.tensors, m.policy_version, m.env_steps, m.updates);
                (version, env_steps, updates, episodes_before, wall_before) = (m.policy_version, m.env_steps, m.updates, m.episodes, m.wall_s);
            }
            None => tracing::warn!("--resume: no checkpoint in {}; starting fresh", plan.run_dir.display()),
        }
    }
    publish_params(&params, version, arch, &model.flat_params()?)?;
    control.send_copy(Control::new(Phase::Train, 0, 1)).map_err(|e| LearnerError::Send(format!("{e:?}")))?;
    let _ = wake_actors.notify();

    let expect = Expect { obs_len: Some(plan.net.obs_len), num_actions: Some(plan.net.num_actions), num_targets: Some(plan.net.num_targets), skip_obs_scan: false };
    let mut rejects = RejectCounts::default();
    let mut tracker = EpisodeTracker::new(cfg.solve_window.max(1));
    let mut batch = RolloutBatch::default();
    let mut last = UpdateStats::default();
    let (mut lag_sum, mut lag_n) = (0.0f64, 0u64);
    let mut batch_lag = 0.0;
    let start = Instant::now();
    let checkpoint = |model: &Model, a2c: &A2c, version, env_steps, updates, episodes, wall_s| {
        let meta = crate::checkpoint::CheckpointMeta {
            tensors: String::new(),
            policy_version: version,
            env_steps,
            updates,
            episodes,
            adam_t: a2c.opt.t,
            target: 0,
            arch_hash: arch,
            wall_s,
        };
        crate::checkpoint::save(&plan.run_dir, model, &a2c.opt, meta)
    };
    let (mut tick, mut tick_steps) = (Instant::now(), 0u64);
    let mut status = ProcessStatus::new(Role::Learner, 0);
    let mut stop_reason = String::from("stopped by signal");
    let mut solved = false;

    while !stop.load(Ordering::Relaxed) {
        let mut got = false;
        while let Ok(Some(sample)) = traj.receive() {
            got = true;
            match TrajView::parse(sample.payload(), &expect) {
                Ok(view) => {
                    tracker.observe(&view);
                    if let Some(c) = credits.consumed.get_mut(view.header.actor_id as usize) {
                        *c += 1;
                    }
                    if let Err(e) = batch.push_chunk(&view) {
                        rejects.count(opr_proto::RejectReason::BadShape);
                        tracing::warn!("chunk refused: {e}");
                        continue;
                    }
                    batch_lag += (version - view.header.policy_version.min(version)) as f64 * view.shape.agents as f64;
                }
                Err(r) => {
                    rejects.count(r.reason);
                    tracing::warn!("trajectory chunk rejected: {r}");
                }
            }
            if batch.rollouts >= cfg.rollouts_per_update {
                break;
            }
        }
        if batch.rollouts >= cfg.rollouts_per_update {
            last = a2c.update(&model, &batch)?;
            env_steps += batch.samples() as u64;
            tick_steps += batch.samples() as u64;
            lag_sum += batch_lag / batch.rollouts as f64;
            lag_n += 1;
            updates += 1;
            version += 1;
            publish_params(&params, version, arch, &model.flat_params()?)?;
            let _ = credits_pub.send_copy(credits);
            if cfg.checkpoint_every > 0 && updates % cfg.checkpoint_every == 0 {
                checkpoint(&model, &a2c, version, env_steps, updates, episodes_before + tracker.episodes, wall_before + start.elapsed().as_secs_f64())?;
            }
            let _ = wake_actors.notify();
            batch.clear();
            batch_lag = 0.0;
        } else if !got {
            // A history-1 topic hands its latest sample to a late subscriber only when the publisher
            // looks at its connections: do so while idle, so a (re)started actor gets parameters.
            let _ = params.update_connections();
            let _ = control.update_connections();
            let _ = credits_pub.update_connections();
            wait_for(&wake, Duration::from_millis(10));
        }

        let (mean_return, mean_length, success) = tracker.means();
        if cfg.solve_return > 0.0 && tracker.full() && mean_return >= cfg.solve_return {
            solved = true;
            stop_reason = format!("solved: mean return {mean_return:.1} over the last {} episodes", cfg.solve_window);
        } else if env_steps >= cfg.max_env_steps {
            stop_reason = format!("step budget of {} env steps spent", cfg.max_env_steps);
        }
        let finished = solved || env_steps >= cfg.max_env_steps;
        if tick.elapsed() >= Duration::from_secs(1) || finished {
            let fps = tick_steps as f64 / tick.elapsed().as_secs_f64();
            tick = Instant::now();
            tick_steps = 0;
            let row = MetricsRow {
                wall_s: wall_before + start.elapsed().as_secs_f64(),
                env_steps,
                updates,
                frames_per_s: fps,
                policy_lag: if lag_n > 0 { lag_sum / lag_n as f64 } else { 0.0 },
                update: last,
                episodes: episodes_before + tracker.episodes,
                mean_return,
                mean_length,
                success,
                target: 0,
            };
            csv.append(&row).and_then(|_| csv.flush()).map_err(io(&metrics_path))?;
            status.env_steps = env_steps;
            status.updates = updates;
            status.episodes = episodes_before + tracker.episodes;
            status.policy_version = version;
            status.frames_per_s = fps;
            status.mean_return = mean_return;
            status.mean_length = mean_length;
            status.policy_lag = row.policy_lag;
            status.rss_bytes = rss_bytes();
            status.rejected = rejects.0;
            status.finished = finished as u32;
            let _ = status_pub.send_copy(status);
        }
        if finished {
            break;
        }
    }
    checkpoint(&model, &a2c, version, env_steps, updates, episodes_before + tracker.episodes, wall_before + start.elapsed().as_secs_f64())?;
    // Tell the actors to stop either way: a stopped learner has no use for their chunks.
    let _ = control.send_copy(Control::new(Phase::Stop, 0, 2));
    let _ = wake_actors.notify();
    let (mean_return, mean_length, success) = tracker.means();
    let wall_s = wall_before + start.elapsed().as_secs_f64();
    let summary = Summary {
        run_id: plan.run_id.clone(),
        solved,
        mean_return_last20: mean_return,
        mean_length_last20: mean_length,
        success_last20: success,
        env_steps,
        updates,
        episodes: episodes_before + tracker.episodes,
        wall_s,
        frames_per_s: env_steps as f64 / wall_s.max(1e-9),
        mean_policy_lag: if lag_n > 0 { lag_sum / lag_n as f64 } else { 0.0 },
        rejected: rejects.total(),
        stop_reason,
    };
    let path = plan.run_dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary).expect("summary serialises")).map_err(io(&path))?;
    Ok(summary)
}
