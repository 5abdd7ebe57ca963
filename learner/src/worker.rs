//! The learner process: receive chunks → update → publish parameters → metrics → stop condition.

use crate::a2c::{A2c, A2cConfig, RolloutBatch, UpdateStats};
use crate::acer::StoredEpisodeBatch;
use rand::{Rng, SeedableRng};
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
    /// Targets one after another, and the method that keeps the earlier ones.
    pub curriculum: crate::curriculum::CurriculumConfig,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self { hidden: 64, rollouts_per_update: 32, max_env_steps: 3_000_000, solve_return: 475.0, solve_window: 20, checkpoint_every: 200, a2c: A2cConfig::default(), curriculum: Default::default() }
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
    /// Curriculum stages finished (targets trained, collected and snapshotted).
    pub stages_done: usize,
    pub off_policy_updates: u64,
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
    #[error("snapshot {0}")]
    Snapshot(String),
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

/// Where the learner is in the current target's stage.
#[derive(Clone, Copy, Debug, PartialEq)]
enum StagePhase {
    Training,
    /// Waiting for the replay server to have been offered `collect_episodes` of the target
    /// (counted from `offered0`).
    Collecting { since: Instant, offered0: u64, last_poll: Instant },
}

/// Samples `count` episodes of the targets in `mask` from the replay server (waits up to 1 s).
fn sample_replay(client: &opr_proto::bus::SampleClient, wake: &iceoryx2::port::notifier::Notifier<iceoryx2::service::ipc::Service>, mask: u64, count: u32, seed: u64, expect: &Expect) -> Vec<StoredEpisodeBatch> {
    let Ok(pending) = client.send_copy(opr_proto::sample::SampleRequest::new(mask, count, seed)) else { return Vec::new() };
    let _ = wake.notify();
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline {
        match pending.receive() {
            Ok(Some(r)) => {
                return match opr_proto::sample::parse_reply(r.payload(), expect) {
                    Ok((_, eps)) => eps.iter().filter(|e| e.shape.steps > 0).map(StoredEpisodeBatch::from_view).collect(),
                    Err(e) => {
                        tracing::warn!("sample reply rejected: {e}");
                        Vec::new()
                    }
                };
            }
            Ok(None) => std::thread::sleep(Duration::from_micros(50)),
            Err(e) => {
                tracing::warn!("sample reply: {e:?}");
                return Vec::new();
            }
        }
    }
    tracing::warn!("the replay server did not answer a sample request within 1 s");
    Vec::new()
}

/// Episodes offered to the replay server's table of `target` so far (None: no answer in 1 s).
fn replay_offered(client: &opr_proto::bus::StatsClient, wake: &iceoryx2::port::notifier::Notifier<iceoryx2::service::ipc::Service>, target: u32) -> Option<u64> {
    let pending = client.send_copy(opr_proto::stats::StatsRequest::new()).ok()?;
    let _ = wake.notify();
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline {
        if let Ok(Some(r)) = pending.receive() {
            let reply = *r.payload();
            reply.validate().ok()?;
            return reply.targets.get(target as usize).map(|t| t.offered);
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    None
}

/// Writes the weights as `snapshots/stage-SS-KK.safetensors` and appends a line to
/// `snapshots/index.jsonl` (what the experiment evaluates).
fn save_snapshot(run_dir: &std::path::Path, model: &Model, entry: &SnapshotEntry) -> Result<(), LearnerError> {
    let dir = run_dir.join("snapshots");
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let path = dir.join(&entry.file);
    let flat = model.flat_params()?;
    let n = flat.len();
    let t = candle_core::Tensor::from_vec(flat, n, &model.device)?;
    let map: std::collections::HashMap<String, candle_core::Tensor> = [("flat".to_string(), t)].into();
    candle_core::safetensors::save(&map, &path)?;
    let index = dir.join("index.jsonl");
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&index).map_err(io(&index))?;
    use std::io::Write;
    writeln!(f, "{}", serde_json::to_string(entry).expect("entry serialises")).map_err(io(&index))?;
    Ok(())
}

/// One line of `snapshots/index.jsonl`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SnapshotEntry {
    /// Curriculum stage (index into the target order) and its target.
    pub stage: usize,
    pub target: u32,
    /// 1..=snapshots_per_target within the stage; the last is the end of the stage.
    pub point: u32,
    pub env_steps: u64,
    pub stage_steps: u64,
    pub file: String,
}

/// Loads a snapshot's weights into `model`.
pub fn load_snapshot(path: &std::path::Path, model: &Model) -> Result<(), LearnerError> {
    let map = candle_core::safetensors::load(path, &model.device)?;
    let flat = map.get("flat").ok_or_else(|| LearnerError::Snapshot(format!("{}: no tensor `flat` (not a learner snapshot)", path.display())))?;
    model.load_flat(&flat.to_vec1::<f32>()?)?;
    Ok(())
}

/// Runs until the stop condition (budget, solved, or the curriculum's last stage) or until `stop`
/// is set. Returns the summary.
pub fn run(plan: &LearnerPlan, stop: &AtomicBool) -> Result<Summary, LearnerError> {
    let cfg = &plan.config;
    let cur = &cfg.curriculum;
    let curriculum = cur.enabled();
    let order: Vec<u32> = if curriculum { cur.targets.clone() } else { vec![0] };
    let bus = Bus::open(&plan.run_id, "learner")?;
    bus.cleanup_dead_nodes();
    let traj = bus.traj_subscriber()?;
    let wake = bus.listener(topic::WAKE_LEARNER)?;
    let wake_actors = bus.notifier(topic::WAKE_ACTORS)?;
    let wake_replay = bus.notifier(topic::WAKE_REPLAY)?;
    let sample_client = bus.sample_client()?;
    let stats_client = bus.stats_client()?;
    let model = Model::new(plan.net, plan.seed)?;
    let arch = plan.net.arch_hash();
    let params = bus.params_publisher(params_len(model.num_params()))?;
    let control = bus.control_publisher()?;
    let credits_pub = bus.credits_publisher()?;
    let mut credits = Credits::new(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(1) ^ std::process::id() as u64);
    let _ = credits_pub.send_copy(credits);
    let status_pub = bus.status_publisher()?;
    let mut a2c = A2c::new(&model, cfg.a2c)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(plan.seed ^ 0x1ea2_4e2);
    let mut ewc = cur.method.ewc_online().map(|online| crate::ewc::Ewc::new(cur.ewc_lambda, online.then_some(cur.ewc_gamma)));

    let metrics_path = plan.run_dir.join("metrics.csv");
    let mut csv = MetricsCsv::open(&metrics_path).map_err(io(&metrics_path))?;
    let mut version = 0u64;
    let (mut env_steps, mut updates, mut episodes_before, mut wall_before) = (0u64, 0u64, 0u64, 0.0f64);
    let (mut stage, mut stage_steps) = (0usize, 0u64);
    if plan.resume {
        match crate::checkpoint::load(&plan.run_dir, &model, &mut a2c.opt)? {
            Some(m) => {
                let weights_l1: f64 = model.flat_params()?.iter().map(|w| w.abs() as f64).sum();
                tracing::info!("resumed from {}: version {}, {} env steps, {} updates, weights L1 {weights_l1:.6}, stage {} ({} steps in)", m.tensors, m.policy_version, m.env_steps, m.updates, m.stage, m.stage_steps);
                (version, env_steps, updates, episodes_before, wall_before) = (m.policy_version, m.env_steps, m.updates, m.episodes, m.wall_s);
                (stage, stage_steps) = (m.stage.min(order.len() - 1), m.stage_steps);
                if ewc.is_some() && stage > 0 {
                    tracing::warn!("--resume: EWC anchors of earlier targets are not in checkpoints; the penalty restarts empty");
                }
            }
            None => tracing::warn!("--resume: no checkpoint in {}; starting fresh", plan.run_dir.display()),
        }
    }
    publish_params(&params, version, arch, &model.flat_params()?)?;
    // ACER's trust region: an average network that follows the weights slowly.
    let average = if cur.acer.trust_region { Some(Model::new(plan.net, plan.seed)?) } else { None };
    if let Some(avg) = &average {
        avg.load_flat(&model.flat_params()?)?;
    }
    let follow = |avg: &Option<Model>, model: &Model| -> Result<(), LearnerError> {
        if let Some(avg) = avg {
            let a = cur.acer.trust_alpha;
            let blended: Vec<f32> = avg.flat_params()?.iter().zip(model.flat_params()?).map(|(x, y)| a * x + (1.0 - a) * y).collect();
            avg.load_flat(&blended)?;
        }
        Ok(())
    };
    let mut control_seq = 1u64;
    let store_in_training = !curriculum || cur.method.stores_during_training(cur.online);
    let mut command = |phase: Phase, target: u32, store: bool| {
        control_seq += 1;
        let _ = control.send_copy(Control::new(phase, target, control_seq).with_store(store));
        let _ = wake_actors.notify();
    };
    command(Phase::Train, order[stage], store_in_training);
    let mut phase = StagePhase::Training;

    let expect = Expect { obs_len: Some(plan.net.obs_len), num_actions: Some(plan.net.num_actions), num_targets: Some(plan.net.num_targets), skip_obs_scan: false };
    let mut rejects = RejectCounts::default();
    let mut tracker = EpisodeTracker::new(cfg.solve_window.max(1));
    let mut batch = RolloutBatch::default();
    let mut last = UpdateStats::default();
    let mut last_acer = crate::acer::AcerStats::default();
    let mut off_updates = 0u64;
    let (mut lag_sum, mut lag_n) = (0.0f64, 0u64);
    let mut batch_lag = 0.0;
    let start = Instant::now();
    let checkpoint = |model: &Model, a2c: &A2c, version, env_steps, updates, episodes, wall_s, stage, stage_steps| {
        let meta = crate::checkpoint::CheckpointMeta {
            tensors: String::new(),
            policy_version: version,
            env_steps,
            updates,
            episodes,
            adam_t: a2c.opt.t,
            target: order[stage],
            stage,
            stage_steps,
            arch_hash: arch,
            wall_s,
        };
        crate::checkpoint::save(&plan.run_dir, model, &a2c.opt, meta)
    };
    let snapshot_every = (cur.steps_per_target / cur.snapshots_per_target as u64).max(1);
    let mut next_snapshot = if curriculum { (stage_steps / snapshot_every + 1) * snapshot_every } else { u64::MAX };
    let (mut tick, mut tick_steps) = (Instant::now(), 0u64);
    let mut status = ProcessStatus::new(Role::Learner, 0);
    let mut stop_reason = String::from("stopped by signal");
    let mut solved = false;
    let mut stages_done = stage;
    let mut finished = false;

    while !stop.load(Ordering::Relaxed) && !finished {
        let mut got = false;
        let training = phase == StagePhase::Training;
        while let Ok(Some(sample)) = traj.receive() {
            got = true;
            match TrajView::parse(sample.payload(), &expect) {
                Ok(view) => {
                    if let Some(c) = credits.consumed.get_mut(view.header.actor_id as usize) {
                        *c += 1;
                    }
                    // Chunks of a finished target (still in flight at the switch) are not trained on.
                    if !training || view.header.target_id != order[stage] {
                        continue;
                    }
                    tracker.observe(&view);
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
        if !training && got {
            // Collecting: credits for the drained leftovers, so no actor waits on them.
            let _ = credits_pub.send_copy(credits);
        }
        if training && batch.rollouts >= cfg.rollouts_per_update {
            let penalty = match &ewc {
                Some(e) => e.penalty(&model)?,
                None => None,
            };
            last = a2c.update(&model, &batch, penalty)?;
            follow(&average, &model)?;
            // OPR's off-policy half: k ~ Poisson(r) ACER updates on replayed episodes.
            let mask = if curriculum { cur.method.replay_mask(&order, stage) } else { 0 };
            if mask != 0 {
                for _ in 0..crate::acer::poisson(&mut rng, cur.replay_ratio) {
                    let eps = sample_replay(&sample_client, &wake_replay, mask, cur.replay_batch, rng.random(), &expect);
                    if eps.is_empty() {
                        break;
                    }
                    last_acer = a2c.off_policy_update(&model, &eps, &cur.acer, None, average.as_ref())?;
                    follow(&average, &model)?;
                    off_updates += 1;
                }
            }
            let n = batch.samples() as u64;
            env_steps += n;
            stage_steps += n;
            tick_steps += n;
            lag_sum += batch_lag / batch.rollouts as f64;
            lag_n += 1;
            updates += 1;
            version += 1;
            publish_params(&params, version, arch, &model.flat_params()?)?;
            let _ = credits_pub.send_copy(credits);
            if cfg.checkpoint_every > 0 && updates % cfg.checkpoint_every == 0 {
                checkpoint(&model, &a2c, version, env_steps, updates, episodes_before + tracker.episodes, wall_before + start.elapsed().as_secs_f64(), stage, stage_steps)?;
            }
            let _ = wake_actors.notify();
            if curriculum && stage_steps >= next_snapshot.min(cur.steps_per_target) {
                let point = (stage_steps.min(cur.steps_per_target) / snapshot_every).clamp(1, cur.snapshots_per_target as u64) as u32;
                let file = format!("stage-{stage:02}-{point:02}.safetensors");
                save_snapshot(&plan.run_dir, &model, &SnapshotEntry { stage, target: order[stage], point, env_steps, stage_steps, file })?;
                next_snapshot += snapshot_every;
            }
            if curriculum && stage_steps >= cur.steps_per_target {
                // The target's budget is spent: consolidate (EWC), then collect or move on.
                if let Some(e) = ewc.as_mut() {
                    let (rows, o) = (batch.obs.len() / plan.net.obs_len, plan.net.obs_len);
                    let take = cur.ewc_states.clamp(1, rows);
                    let picked: Vec<usize> = (0..take).map(|k| k * rows / take).collect();
                    let obs: Vec<f32> = picked.iter().flat_map(|&r| batch.obs[r * o..(r + 1) * o].iter().copied()).collect();
                    let mean_f = e.consolidate(&model, &obs, &vec![order[stage]; take], &mut rng)?;
                    tracing::info!("EWC: Fisher of target {} on {take} states, mean {mean_f:.3e}", order[stage]);
                }
                if cur.method.collects(cur.online) {
                    let offered0 = replay_offered(&stats_client, &wake_replay, order[stage]).unwrap_or(0);
                    command(Phase::Collect, order[stage], true);
                    phase = StagePhase::Collecting { since: Instant::now(), offered0, last_poll: Instant::now() };
                    tracing::info!("target {} trained ({stage_steps} steps); collecting {} episodes", order[stage], cur.collect_episodes);
                } else {
                    phase = StagePhase::Collecting { since: Instant::now(), offered0: 0, last_poll: Instant::now() };
                }
            }
            batch.clear();
            batch_lag = 0.0;
        } else if !got {
            // A history-1 topic hands its latest sample to a late subscriber only when the publisher
            // looks at its connections: do so while idle, so a (re)started actor gets parameters.
            let _ = params.update_connections();
            let _ = control.update_connections();
            let _ = credits_pub.update_connections();
            wait_for(&wake, Duration::from_millis(if training { 10 } else { 2 }));
        }

        if let StagePhase::Collecting { since, offered0, last_poll } = phase {
            let done = if !cur.method.collects(cur.online) {
                true
            } else if last_poll.elapsed() >= Duration::from_millis(50) {
                phase = StagePhase::Collecting { since, offered0, last_poll: Instant::now() };
                let offered = replay_offered(&stats_client, &wake_replay, order[stage]).unwrap_or(offered0);
                let timed_out = since.elapsed().as_secs_f64() >= cur.collect_timeout_s;
                if timed_out {
                    tracing::warn!("collection of target {} timed out after {:.0} s with {} episodes", order[stage], cur.collect_timeout_s, offered - offered0);
                }
                offered - offered0 >= cur.collect_episodes || timed_out
            } else {
                false
            };
            if done {
                stages_done = stage + 1;
                if stage + 1 == order.len() {
                    stop_reason = format!("curriculum of {} targets done", order.len());
                    finished = true;
                } else {
                    stage += 1;
                    stage_steps = 0;
                    next_snapshot = snapshot_every;
                    tracker = EpisodeTracker::new(cfg.solve_window.max(1));
                    command(Phase::Train, order[stage], store_in_training);
                    phase = StagePhase::Training;
                    tracing::info!("stage {stage}: training target {}", order[stage]);
                }
            }
        }

        let (mean_return, mean_length, success) = tracker.means();
        if !curriculum {
            if cfg.solve_return > 0.0 && tracker.full() && mean_return >= cfg.solve_return {
                solved = true;
                stop_reason = format!("solved: mean return {mean_return:.1} over the last {} episodes", cfg.solve_window);
            } else if env_steps >= cfg.max_env_steps {
                stop_reason = format!("step budget of {} env steps spent", cfg.max_env_steps);
            }
            finished = solved || env_steps >= cfg.max_env_steps;
        }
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
                target: order[stage],
                stage: stage as u32,
                collecting: !matches!(phase, StagePhase::Training) as u32,
                off_updates,
                acer: last_acer,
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
    }
    checkpoint(&model, &a2c, version, env_steps, updates, episodes_before + tracker.episodes, wall_before + start.elapsed().as_secs_f64(), stage, stage_steps)?;
    // Tell the actors to stop either way: a stopped learner has no use for their chunks.
    command(Phase::Stop, order[stage], false);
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
        stages_done,
        off_policy_updates: off_updates,
    };
    let path = plan.run_dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary).expect("summary serialises")).map_err(io(&path))?;
    Ok(summary)
}
