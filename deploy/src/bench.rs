//! `opr bench transport|learner|e2e|replay`: figures a person can compare. Every benchmark that
//! crosses processes starts real ones (`opr bench-peer …`, `opr replay`), on the same shared memory
//! the service uses. `--json` prints one JSON object.

use crate::config::RunConfig;
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use opr_proto::bus::{remove_run_files, topic, Bus, BytesPublisher, BytesSubscriber};
use opr_proto::sample::{parse_reply, SampleRequest};
use opr_proto::traj::{Expect, ObsDtype, TrajKind, TrajShape, TrajView, TrajWriter, FLAG_DONE, FLAG_SUCCESS};
use serde_json::{json, Value};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Which {
    /// Trajectory chunks between two processes: GB/s and msg/s at 4 KiB / 64 KiB / 1 MiB, latency, and the GB/s of validating a chunk.
    Transport,
    /// Learner updates on CartPole-sized chunks: samples/s.
    Learner,
    /// The whole service on CartPole with 32 agents: trained frames/s and peak RSS.
    E2e,
    /// 50-step objnav-sized episodes inserted into and sampled from a replay server process.
    Replay,
    /// Steps per second on one core of every world (random actions, resets included).
    Worlds,
    /// An actor process's rollouts on one core (16 agents, the policy's inference, chunks and
    /// episodes written) in cartpole, pointgoal and objnav: env steps per CPU second.
    Actor,
    /// Two simulated hosts (network namespaces, needs root and the `cluster` feature): chunks
    /// through the bridges against raw zenoh, and CartPole frames/s with half the agents remote.
    Cluster,
}

#[derive(Args)]
pub struct BenchArgs {
    which: Which,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Seconds per measurement (transport and replay phases, learner updates).
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    /// Config overrides for the processes a benchmark starts (replay, e2e), e.g. --set replay.persist=false.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// `learner`: the algorithm to time (default: the config's `learner.algorithm`).
    #[arg(long, value_enum)]
    algo: Option<AlgoArg>,
}

/// The algorithms `opr bench learner --algo` can time.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum AlgoArg {
    A2c,
    Acer,
    Ppo,
    Dqn,
    Acktr,
}

impl AlgoArg {
    fn kind(self) -> opr_learner::algorithm::AlgorithmKind {
        use opr_learner::algorithm::AlgorithmKind as K;
        match self {
            Self::A2c => K::A2c,
            Self::Acer => K::Acer,
            Self::Ppo => K::Ppo,
            Self::Dqn => K::Dqn,
            Self::Acktr => K::Acktr,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PeerMode {
    /// Receive and validate chunks (or raw bytes), report counts and latencies.
    Recv,
    /// Receive raw byte messages and checksum them (the iceoryx2 baseline).
    RecvRaw,
    /// Insert objnav-sized episodes into the replay server.
    Insert,
    /// Request samples from the replay server.
    Sample,
    /// Publish CartPole-shaped chunks of about --size bytes on the trajectory topic until killed
    /// (`opr bench cluster`: what an actor host's bridge carries).
    ChunkSource,
    /// Count --count chunks on the trajectory topic and print what arrived as JSON (`opr bench cluster`).
    ChunkSink,
}

#[derive(Args)]
pub struct PeerArgs {
    #[arg(long)]
    mode: PeerMode,
    #[arg(long)]
    run_id: String,
    /// Messages to receive (recv modes).
    #[arg(long, default_value_t = 0)]
    count: u64,
    /// Seconds to run (insert / sample).
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
    /// Recv: each chunk carries its send time (CLOCK_MONOTONIC ns) as policy version; acknowledge each.
    #[arg(long)]
    latency: bool,
    /// Chunk-source: message size in bytes.
    #[arg(long, default_value_t = 4096)]
    size: usize,
    /// Insert: the world whose episodes to write (a replay server keeps only its run's world's).
    #[arg(long, default_value = "objnav:0")]
    world: String,
}

/// A CartPole chunk (4 f32 observations, 2 actions, 20 steps) with as many agents as fit in
/// `size` bytes (at least one): what the bridge validates against a CartPole run.
pub fn cartpole_chunk_shape(size: usize) -> TrajShape {
    let shape = |agents| TrajShape { agents, steps: 20, obs_len: 4, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
    let per_agent = shape(2).total_len() - shape(1).total_len();
    let agents = 1 + size.saturating_sub(shape(1).total_len()) / per_agent.max(1);
    (1..=agents).rev().map(shape).find(|s| s.total_len() <= size).unwrap_or(shape(1))
}

/// A complete CartPole chunk of `cartpole_chunk_shape(size)`, every agent and step written.
fn cartpole_chunk(size: usize) -> opr_proto::AlignedBuf {
    let shape = cartpole_chunk_shape(size);
    let mut chunk = opr_proto::AlignedBuf::zeroed(shape.total_len());
    let ids: Vec<u32> = (0..shape.agents as u32).collect();
    let obs = [0.1f32; 4];
    let mut w = TrajWriter::new(chunk.as_mut_bytes(), TrajKind::Chunk, shape).expect("shape fits");
    w.set_meta(0, 0, 0);
    w.set_agent_ids(&ids);
    for t in 0..shape.steps {
        for a in 0..shape.agents {
            w.set_step(t, a, 1, &obs, (t % 2) as u8, 1.0, 0, &[0.5, 0.5], &[0.0, 0.0]);
        }
    }
    for a in 0..shape.agents {
        w.set_bootstrap_obs(a, &obs);
    }
    chunk
}

/// The world of the replay benchmark's episodes: objnav's camera rows, the largest episodes.
const REPLAY_BENCH_WORLD: &str = "objnav:0";

/// A 50-step episode of `world`, as the replay benchmark inserts.
fn replay_bench_shape(world: &str) -> Result<TrajShape> {
    let spec = world.parse::<opr_actor::world::WorldName>().map_err(anyhow::Error::msg)?.spec();
    Ok(TrajShape { agents: 1, steps: 50, obs_len: spec.obs_len, obs_dtype: spec.obs_dtype, num_actions: spec.num_actions, state_len: 0 })
}

fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn spawn_peer(run_id: &str, mode: &str, extra: &[String]) -> Result<Child> {
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(["bench-peer", "--mode", mode, "--run-id", run_id]).args(extra).stdin(Stdio::null()).stdout(Stdio::null());
    cmd.spawn().context("cannot start a bench peer")
}

/// Sends a byte message written in place by `fill` (which writes every byte).
fn send_bytes(publisher: &BytesPublisher, len: usize, fill: impl FnOnce(&mut [u8])) -> Result<()> {
    opr_proto::bus::send_in_place(publisher, len, |b| {
        fill(b);
        Ok::<(), std::convert::Infallible>(())
    })?
    .map_err(|never| match never {})
}

/// Waits for the next message on `sub` (busy-polling) and returns a copy.
fn recv_bytes(sub: &BytesSubscriber, timeout: Duration) -> Result<Vec<u8>> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(s) = sub.receive().map_err(|e| anyhow::anyhow!("receive: {e:?}"))? {
            return Ok(s.payload().to_vec());
        }
        if Instant::now() > deadline {
            bail!("bench peer did not answer within {timeout:?}");
        }
        std::hint::spin_loop();
    }
}

/// Writes a complete chunk of `shape` into `buf` as an actor does, step by step: header, every
/// section, each step's observation copied from `obs` (a prepared row, as the raw baseline
/// copies a prepared buffer).
fn write_chunk(buf: &mut [u8], shape: TrajShape, obs: &[u8], stamp: u64) {
    let mut w = TrajWriter::new(buf, TrajKind::Chunk, shape).expect("shape fits");
    w.set_meta(0, 0, stamp);
    w.set_agent_ids(&[0]);
    for t in 0..shape.steps {
        w.set_step(t, 0, 1, obs, 1, 1.0, 0, &[0.5, 0.5], &[0.0, 0.0]);
    }
    w.set_bootstrap_obs(0, obs);
}

fn checksum(bytes: &[u8]) -> u64 {
    let words: &[u64] = bytemuck::cast_slice(&bytes[..bytes.len() / 8 * 8]);
    words.iter().fold(0u64, |a, &w| a.wrapping_add(w))
}

/// One throughput run: `count` messages of `size`, chunk path or raw bytes.
fn throughput(run_id: &str, size: usize, raw: bool, count: u64) -> Result<(f64, f64)> {
    let bus = Bus::open(run_id, &format!("bench-pub-{}", std::process::id()))?;
    let publisher = bus.bench_publisher(topic::BENCH, size)?;
    let acks = bus.bench_subscriber(topic::BENCH_ACK)?;
    let mut peer = spawn_peer(run_id, if raw { "recv-raw" } else { "recv" }, &["--count".into(), count.to_string()])?;
    recv_bytes(&acks, Duration::from_secs(10))?; // ready
    let shape = TrajShape::for_message_size(size);
    let len = if raw { size } else { shape.total_len() };
    // The raw baseline copies a prepared buffer, as a sender of real data would.
    let source = vec![3u8; len];
    let obs = &source[..shape.obs_len];
    let t0 = Instant::now();
    for i in 0..count {
        if raw {
            send_bytes(&publisher, len, |b| b.copy_from_slice(&source))?;
        } else {
            send_bytes(&publisher, len, |b| write_chunk(b, shape, obs, i))?;
        }
    }
    let report: Value = serde_json::from_slice(&recv_bytes(&acks, Duration::from_secs(60))?)?;
    let dt = t0.elapsed().as_secs_f64();
    let _ = peer.wait();
    if report["received"].as_u64() != Some(count) {
        bail!("peer received {} of {count} messages", report["received"]);
    }
    Ok((count as f64 * len as f64 / dt / 1e9, count as f64 / dt))
}

/// One-way latency of 4 KiB chunks, ping-pong paced, measured by the receiver on CLOCK_MONOTONIC.
fn latency(run_id: &str, count: u64) -> Result<(f64, f64)> {
    let bus = Bus::open(run_id, &format!("bench-lat-{}", std::process::id()))?;
    let publisher = bus.bench_publisher(topic::BENCH, 4096)?;
    let acks = bus.bench_subscriber(topic::BENCH_ACK)?;
    let mut peer = spawn_peer(run_id, "recv", &["--count".into(), count.to_string(), "--latency".into()])?;
    recv_bytes(&acks, Duration::from_secs(10))?;
    let shape = TrajShape::for_message_size(4096);
    let obs = vec![3u8; shape.obs_len];
    let mut report = Value::Null;
    for _ in 0..count {
        send_bytes(&publisher, shape.total_len(), |b| write_chunk(b, shape, &obs, monotonic_ns()))?;
        let ack = recv_bytes(&acks, Duration::from_secs(10))?;
        if ack.len() > 8 {
            report = serde_json::from_slice(&ack)?;
        }
    }
    if report.is_null() {
        report = serde_json::from_slice(&recv_bytes(&acks, Duration::from_secs(10))?)?;
    }
    let _ = peer.wait();
    Ok((report["p50_us"].as_f64().unwrap_or(f64::NAN), report["p99_us"].as_f64().unwrap_or(f64::NAN)))
}

/// The run with the median message rate.
fn median_pair(mut runs: Vec<(f64, f64)>) -> (f64, f64) {
    runs.sort_by(|a, b| a.1.total_cmp(&b.1));
    runs[runs.len() / 2]
}

fn bench_transport(seconds: f64) -> Result<Value> {
    let run_id = format!("bench-{}", std::process::id());
    let mut out = serde_json::Map::new();
    for (name, size) in [("4kib", 4096usize), ("64kib", 65536), ("1mib", 1 << 20)] {
        // Sized for roughly `seconds` at the expected rate.
        let count = ((seconds * 2e9 / size as f64) as u64).clamp(1000, 1_000_000);
        // Chunk path and raw bytes alternate, three runs each; the medians are reported, and the
        // ratio as the median of each adjacent pair's (this machine's load drifts between runs
        // far more than within a pair).
        let (mut chunk, mut raw) = (Vec::new(), Vec::new());
        for _ in 0..3 {
            chunk.push(throughput(&run_id, size, false, count)?);
            raw.push(throughput(&run_id, size, true, count)?);
        }
        let mut ratios: Vec<f64> = chunk.iter().zip(&raw).map(|(c, r)| c.1 / r.1).collect();
        ratios.sort_by(f64::total_cmp);
        let (gbs, mps) = median_pair(chunk);
        let (raw_gbs, raw_mps) = median_pair(raw);
        out.insert(format!("gb_per_s_{name}"), json!(gbs));
        out.insert(format!("msgs_per_s_{name}"), json!(mps));
        out.insert(format!("raw_gb_per_s_{name}"), json!(raw_gbs));
        out.insert(format!("raw_msgs_per_s_{name}"), json!(raw_mps));
        out.insert(format!("chunk_vs_raw_{name}"), json!(ratios[ratios.len() / 2]));
    }
    for (name, size) in [("4kib", 4096usize), ("1mib", 1 << 20)] {
        out.insert(format!("validate_gb_per_s_{name}"), json!(validation(size, seconds.min(1.0))?));
    }
    let (p50, p99) = latency(&run_id, 20_000)?;
    out.insert("p50_us".into(), json!(p50));
    out.insert("p99_us".into(), json!(p99));
    remove_run_files(&run_id);
    Ok(Value::Object(out))
}

/// GB/s of `TrajView::parse` (every check a learner, the replay server and a bridge run on each
/// message) over one CartPole chunk of about `size` bytes, in this process.
fn validation(size: usize, seconds: f64) -> Result<f64> {
    let chunk = cartpole_chunk(size);
    let (t0, mut n) = (Instant::now(), 0u64);
    while t0.elapsed().as_secs_f64() < seconds {
        for _ in 0..16 {
            std::hint::black_box(TrajView::parse(std::hint::black_box(chunk.as_bytes()), &Expect::any())?);
        }
        n += 16;
    }
    Ok(n as f64 * chunk.len() as f64 / t0.elapsed().as_secs_f64() / 1e9)
}

fn bench_learner(seconds: f64, set: &[String], algo: Option<AlgoArg>) -> Result<Value> {
    use opr_actor::pool::{AgentPool, Policy};
    use opr_learner::a2c::RolloutBatch;
    use opr_learner::net::Model;
    let mut cfg = RunConfig::load(None, set)?;
    if let Some(a) = algo {
        cfg.learner.algorithm = a.kind();
        cfg.learner.validate().context("learner.algorithm (--algo)")?;
    }
    let net = cfg.net();
    let worlds = cfg.run.world.open(32)?;
    let mut pool = AgentPool::new(worlds, (0..32).collect(), 1, 0)?;
    let policy = Policy::new(Model::new(net, 1)?);
    let shape = pool.chunk_shape(cfg.actor.t_max, net.state_len());
    let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
    // Roll out until 16 episodes finished (for the off-policy figure); the last chunk is the batch.
    let mut finished = Vec::new();
    for _ in 0..200 {
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape)?;
        pool.rollout(&policy, &mut w, 0)?;
        finished.extend(pool.take_finished());
        if finished.len() >= 16 {
            break;
        }
    }
    let mut batch = RolloutBatch::default();
    batch.push_chunk(&TrajView::parse(buf.as_bytes(), &Expect::any())?)?;
    let model = Model::new(net, 2)?;
    // The run's algorithm (`--set learner.algorithm=…`), as the learner core drives it.
    let mut algorithm = opr_learner::algorithm::make(cfg.learner.algorithm, &model, &cfg.learner, 2)?;
    let unguarded = |_: &str, _: f32| Ok(());
    let no_penalty = || Ok(None);
    // An algorithm that learns from replayed transitions (DQN) trains on a sample of its batch size.
    let transitions = match algorithm.transition_plan(batch.samples(), &mut || u64::MAX) {
        Some(plan) => {
            let mut table = opr_replay::transitions::TransitionTable::new(1 << 20);
            table.push(&TrajView::parse(buf.as_bytes(), &Expect::any())?);
            Some(crate::serial::transition_batch(&table, 1, plan.windows, plan.window, 3).context("a chunk is stored")?)
        }
        None => None,
    };
    let t0 = Instant::now();
    let (mut updates, mut trained) = (0u64, 0usize);
    while t0.elapsed().as_secs_f64() < seconds {
        let stats = match &transitions {
            Some(t) => algorithm.transition_update(&model, t, &no_penalty, &unguarded)?,
            None => algorithm.on_policy(&model, &batch, &no_penalty, &unguarded)?,
        };
        // What a step trained on (DQN's LaBER draws its batch from a larger sample).
        trained = stats.samples;
        updates += 1;
    }
    let dt = t0.elapsed().as_secs_f64();
    // Off-policy: ACER + CLEAR on 16 replayed episodes of the rollout's agents.
    let episodes: Vec<opr_learner::acer::StoredEpisodeBatch> = finished
        .iter()
        .take(16)
        .map(|e| {
            let mut b = opr_proto::AlignedBuf::zeroed(e.shape(&pool.spec()).total_len());
            e.write(&pool.spec(), 0, b.as_mut_bytes()).expect("episode fits");
            opr_learner::acer::StoredEpisodeBatch::from_view(&TrajView::parse(b.as_bytes(), &Expect::any()).expect("valid episode"))
        })
        .collect();
    let (mut off_updates, mut off_steps) = (0u64, 0u64);
    let t1 = Instant::now();
    while cfg.learner.algorithm.replays() && !episodes.is_empty() && t1.elapsed().as_secs_f64() < seconds {
        off_steps += algorithm.off_policy(&model, &episodes, &unguarded)?.steps as u64;
        off_updates += 1;
    }
    let dt1 = t1.elapsed().as_secs_f64();
    Ok(json!({
        "world": cfg.run.world,
        "algorithm": cfg.learner.algorithm.name(),
        "samples_per_s": (updates * trained as u64) as f64 / dt,
        "replay_steps_per_s": off_steps as f64 / dt1,
        "off_policy_steps_per_s": off_steps as f64 / dt1,
        "off_policy_updates_per_s": off_updates as f64 / dt1,
        "off_policy_episodes": episodes.len(),
        "updates_per_s": updates as f64 / dt,
        "batch_samples": trained,
        "hidden": net.hidden,
        "threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all cores".into()),
    }))
}

fn bench_e2e(set: &[String]) -> Result<Value> {
    let dir = std::env::temp_dir().join(format!("opr-bench-{}", std::process::id()));
    let mut overrides = vec![
        format!("run.runs_dir={:?}", dir.display().to_string()),
        format!("run.id=\"bench-e2e-{}\"", std::process::id()),
        "learner.solve_return=0".into(),
        "learner.max_env_steps=2000000".into(),
        "replay.capacity=2000".into(),
    ];
    overrides.extend_from_slice(set);
    let cfg = RunConfig::load(None, &overrides)?;
    let stop = AtomicBool::new(false);
    let summary = crate::launcher::up(&cfg, crate::launcher::HostRole::Main, &stop, false, false)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(json!({
        "frames_per_s": summary["frames_per_s"],
        "peak_rss_mb_total": summary["peak_rss_mb_total"],
        "peak_rss_mb": summary["peak_rss_mb"],
        "env_steps": summary["env_steps"],
        "wall_s": summary["wall_s"],
        "agents": summary["agents"],
        "actor_procs": summary["actor_procs"],
        "mean_policy_lag": summary["mean_policy_lag"],
    }))
}

fn bench_replay(seconds: f64, set: &[String]) -> Result<Value> {
    let run_id = format!("bench-replay-{}", std::process::id());
    let runs_dir = std::env::temp_dir().join(&run_id);
    let mut server = Command::new(std::env::current_exe()?)
        .args(["replay", "--run-id", &run_id, "--set", "replay.capacity=20000", "--set", &format!("run.world={REPLAY_BENCH_WORLD:?}"), "--set"])
        .arg(format!("run.runs_dir={:?}", runs_dir.display().to_string()))
        .args(set.iter().flat_map(|kv| ["--set".to_string(), kv.clone()]))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("cannot start the replay server")?;
    let result = (|| -> Result<Value> {
        let before = wait_for_stats(&run_id)?;
        let secs = ["--seconds".to_string(), seconds.to_string()];
        // The inserter writes the server's world (a `--set run.world=…` given replaces the bench's).
        let world = set.iter().rev().find_map(|kv| kv.strip_prefix("run.world=")).map_or(REPLAY_BENCH_WORLD, |w| w.trim_matches('"'));
        let insert = [&secs[..], &["--world".to_string(), world.to_string()][..]].concat();
        let mut peers = vec![spawn_peer(&run_id, "insert", &insert)?, spawn_peer(&run_id, "sample", &secs)?];
        let t0 = Instant::now();
        for p in &mut peers {
            p.wait()?;
        }
        let after = crate::stats::query(&run_id, Duration::from_secs(5))?;
        let dt = t0.elapsed().as_secs_f64();
        let d = |k: &str| after[k].as_f64().unwrap_or(0.0) - before[k].as_f64().unwrap_or(0.0);
        Ok(json!({
            "episodes_inserted_per_s": d("inserts_total") / dt,
            "steps_sampled_per_s": d("sampled_steps_total") / dt,
            "episodes_sampled_per_s": d("samples_total") / dt,
            "episode_bytes": replay_bench_shape(world)?.total_len(),
            "stored": after["stored_total"],
            "acknowledged": after["acknowledged_total"],
            "rejected_total": after["rejected_total"],
        }))
    })();
    unsafe { libc::kill(server.id() as i32, libc::SIGTERM) };
    let _ = server.wait();
    remove_run_files(&run_id);
    let _ = std::fs::remove_dir_all(&runs_dir);
    let mut result = result?;
    for (k, v) in bench_episode_log(seconds)? {
        result[k] = v;
    }
    Ok(result)
}

/// 50-step objnav episodes of real camera frames, a random walk with random μ and Q (so they
/// compress as a run's do, not as constant bytes would).
fn objnav_episodes(n: usize) -> Result<Vec<opr_proto::AlignedBuf>> {
    let mut world = opr_actor::world::make_world("objnav").map_err(anyhow::Error::msg)?;
    let spec = world.spec();
    let shape = TrajShape { agents: 1, steps: 50, obs_len: spec.obs_len, obs_dtype: spec.obs_dtype, num_actions: spec.num_actions, state_len: 0 };
    let mut rng = 11u64;
    let mut uniform = || {
        rng = opr_actor::world::mix_seed(rng, 1);
        (rng >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut obs = vec![0u8; spec.obs_bytes()];
    let mut out = Vec::with_capacity(n);
    for e in 0..n {
        world.reset(e as u64, 0);
        let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Episode, shape).map_err(|r| anyhow::anyhow!("{r}"))?;
        w.set_meta(0, 0, e as u64);
        w.set_agent_ids(&[0]);
        let mut ret = 0.0;
        for t in 0..50 {
            world.observe(&mut obs);
            let raw: Vec<f32> = (0..spec.num_actions).map(|_| 0.1 + uniform()).collect();
            let sum: f32 = raw.iter().sum();
            let mu: Vec<f32> = raw.iter().map(|x| x / sum).collect();
            let q: Vec<f32> = (0..spec.num_actions).map(|_| uniform() - 0.5).collect();
            let action = (uniform() * spec.num_actions as f32) as u8 % spec.num_actions as u8;
            let reward = world.step(action).reward;
            ret += reward;
            let flags = if t == 49 { opr_proto::traj::FLAG_TRUNCATED } else { 0 };
            w.set_step(t, 0, e as u32, &obs, action, reward, flags, &mu, &q);
        }
        world.observe(&mut obs);
        w.set_bootstrap_obs(0, &obs);
        w.set_episode_summary(ret, 50.0, false);
        out.push(buf);
    }
    Ok(out)
}

/// The episode log alone, in this process: objnav episodes appended and committed (fdatasync)
/// 256 at a time, as the replay server's log thread does, into a segment under `runs/`; 256
/// distinct episodes (more than a 4 MiB chunk holds, so zstd cannot match whole repeats).
fn bench_episode_log(seconds: f64) -> Result<Vec<(&'static str, Value)>> {
    use opr_replay::store::StoreEvent;
    let episodes = objnav_episodes(256)?;
    // In the runs folder, where a run's log goes: the system's temporary folder may be a tmpfs,
    // where fdatasync costs nothing.
    let dir = std::path::Path::new("runs").join(format!(".bench-episode-log-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut log = opr_replay::persist::EpisodeLog::create(&dir)?;
    log.append(&StoreEvent::TargetAdded(0), None)?;
    let (t0, mut n, mut raw) = (Instant::now(), 0u64, 0u64);
    while t0.elapsed().as_secs_f64() < seconds {
        for _ in 0..256 {
            let ep = &episodes[n as usize % episodes.len()];
            log.append(&StoreEvent::Stored { seq: n, key: (n, 0), target: 0 }, Some(ep.as_bytes()))?;
            raw += ep.as_bytes().len() as u64;
            n += 1;
        }
        log.commit()?;
    }
    let dt = t0.elapsed().as_secs_f64();
    let path = log.path().to_path_buf();
    log.finish()?;
    let file = std::fs::metadata(&path)?.len();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(vec![
        ("log_episodes_per_s", json!(n as f64 / dt)),
        ("log_mb_per_s", json!(raw as f64 / dt / 1e6)),
        ("log_bytes_per_episode", json!(file as f64 / n as f64)),
        ("log_episode_bytes", json!(episodes[0].as_bytes().len())),
    ])
}

/// Random-action steps/s of one world on this thread, observation included.
fn world_steps_per_s(name: &str, seconds: f64) -> Result<f64> {
    let mut w = opr_actor::world::make_world(name).map_err(anyhow::Error::msg)?;
    let spec = w.spec();
    let mut obs = vec![0u8; spec.obs_bytes()];
    let mut rng = 7u64;
    let (mut steps, mut episode) = (0u64, 0u64);
    w.reset(episode, 0);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds {
        for _ in 0..1000 {
            rng = opr_actor::world::mix_seed(rng, steps);
            if w.step((rng % spec.num_actions as u64) as u8).ended() {
                episode += 1;
                w.reset(episode, (episode % spec.num_targets as u64) as u32);
            }
            w.observe(&mut obs);
            steps += 1;
        }
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64())
}

fn bench_worlds(seconds: f64) -> Result<Value> {
    let mut out = serde_json::Map::new();
    for name in ["cartpole", "pointgoal", "objnav"] {
        out.insert(format!("{name}_steps_per_s_per_core"), json!(world_steps_per_s(name, seconds)?));
    }
    // objnav's camera image is ray cast on a pose's first visit: time that alone on a fresh scene.
    let scene = opr_actor::objnav::Scene::build(opr_actor::objnav::ObjNavParams::default(), 0);
    let cells: Vec<usize> = scene.start_cells.iter().copied().take(40).collect();
    let t0 = Instant::now();
    let mut n = 0;
    for &c in &cells {
        for heading in 0..opr_actor::objnav::HEADINGS {
            let p = opr_actor::objnav::GridPose { i: c % scene.nx, j: c / scene.nx, heading, horizon: 1 };
            std::hint::black_box(scene.observation(p));
            n += 1;
        }
    }
    let per_view = t0.elapsed().as_secs_f64() / n as f64;
    let rays = scene.params.cols * scene.params.rows;
    out.insert("objnav_first_view_us".into(), json!(per_view * 1e6));
    out.insert("objnav_rays_per_view".into(), json!(rays));
    out.insert("objnav_ray_ns".into(), json!(per_view * 1e9 / rays as f64));
    out.insert("objnav_uncached_steps_per_s_per_core".into(), json!(1.0 / per_view));
    match gym_steps_per_s("CartPole-v1", GYM_BENCH_ENVS, seconds) {
        Ok(figures) => out.extend(figures),
        Err(e) => {
            eprintln!("opr bench worlds: gym:CartPole-v1 not measured: {e:#}");
            out.insert("gym_cartpole_error".into(), json!(format!("{e:#}")));
        }
    }
    Ok(Value::Object(out))
}

/// What an actor process does per chunk, on this thread, for `seconds` per world: 16 agents
/// (a default process's share of 32) step with the config's network, untrained (its inference
/// costs the same), into a chunk buffer, their finished episodes written out as for the replay
/// server. Per CPU second of this thread (what a core does, whatever else runs), and per wall second.
fn bench_actor(seconds: f64, set: &[String]) -> Result<Value> {
    use opr_actor::pool::{AgentPool, Policy};
    // An actor process runs one tensor thread (`opr up` sets it so); read before candle's first op.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let mut out = serde_json::Map::new();
    for world in ["cartpole", "pointgoal", "objnav:0"] {
        let mut keys = set.to_vec();
        keys.push(format!("run.world={world:?}"));
        let cfg = RunConfig::load(None, &keys)?;
        let net = cfg.net();
        let mut pool = AgentPool::new(cfg.run.world.open(16)?, (0..16).collect(), 1, 0)?;
        pool.record_episodes = true;
        let policy = Policy::new(opr_learner::net::Model::new(net, 1)?);
        let shape = pool.chunk_shape(cfg.actor.t_max, net.state_len());
        let (spec, mut buf) = (pool.spec(), opr_proto::AlignedBuf::zeroed(shape.total_len()));
        let mut episode = opr_proto::AlignedBuf::zeroed(0);
        let mut rollout = |pool: &mut AgentPool| -> Result<()> {
            let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape)?;
            pool.rollout(&policy, &mut w, 0)?;
            for ep in pool.take_finished() {
                let len = ep.shape(&spec).total_len();
                if episode.as_bytes().len() < len {
                    episode = opr_proto::AlignedBuf::zeroed(len);
                }
                ep.write(&spec, 0, &mut episode.as_mut_bytes()[..len])?;
                pool.recycle(ep);
            }
            Ok(())
        };
        // objnav ray casts a view on its first visit: a warm-up fills the cache as a run's first seconds do.
        let warm = Instant::now();
        while warm.elapsed().as_secs_f64() < seconds / 4.0 {
            rollout(&mut pool)?;
        }
        let (t0, cpu0, steps0) = (Instant::now(), thread_cpu_s(), pool.env_steps);
        while t0.elapsed().as_secs_f64() < seconds {
            rollout(&mut pool)?;
        }
        let steps = (pool.env_steps - steps0) as f64;
        let name = world.split(':').next().unwrap_or(world);
        out.insert(format!("{name}_steps_per_cpu_s"), json!(steps / (thread_cpu_s() - cpu0)));
        out.insert(format!("{name}_steps_per_s"), json!(steps / t0.elapsed().as_secs_f64()));
    }
    Ok(Value::Object(out))
}

/// A default actor process's agents on two cores (32 agents, 2 processes).
const GYM_BENCH_ENVS: usize = 16;

/// CPU seconds this thread has run.
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// CPU seconds process `pid` has run (utime + stime from /proc).
fn process_cpu_s(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    let fields: Vec<&str> = stat.rsplit_once(')').map(|(_, rest)| rest.split_whitespace().collect()).unwrap_or_default();
    let ticks = |i: usize| fields.get(i).and_then(|f| f.parse::<f64>().ok()).ok_or_else(|| anyhow::anyhow!("/proc/{pid}/stat has no field {i}"));
    Ok((ticks(11)? + ticks(12)?) / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64)
}

/// `envs` environments of `id` in a gymnasium worker, stepped with random actions as an actor
/// steps them (one request per step of all): steps per wall second, and per CPU second of the
/// worker and this thread together (what one core does); and gymnasium's own `env.step` loop in
/// the same Python for comparison.
fn gym_steps_per_s(id: &str, envs: usize, seconds: f64) -> Result<Vec<(String, Value)>> {
    use opr_actor::world::Worlds;
    let params = opr_actor::gym::GymParams::parse(id).map_err(anyhow::Error::msg)?;
    let mut worlds = opr_actor::gym::GymWorlds::start(params, envs)?;
    let n_act = params.num_actions as u64;
    let mut obs = vec![0u8; params.spec().obs_bytes()];
    let (mut actions, mut outcomes) = (vec![0u8; envs], vec![opr_actor::world::StepOutcome::default(); envs]);
    let mut seeds: Vec<u64> = (0..envs as u64).collect();
    for a in 0..envs {
        worlds.reset(a, seeds[a], 0)?;
    }
    let (mut rng, mut steps) = (7u64, 0u64);
    let (t0, cpu0, worker0) = (Instant::now(), thread_cpu_s(), process_cpu_s(worlds.worker_pid())?);
    while t0.elapsed().as_secs_f64() < seconds {
        for a in actions.iter_mut() {
            rng = opr_actor::world::mix_seed(rng, steps);
            *a = (rng % n_act) as u8;
        }
        for s in seeds.iter_mut() {
            *s += envs as u64;
        }
        worlds.step_all(&actions, &seeds, &mut outcomes)?;
        for (a, o) in outcomes.iter().enumerate() {
            worlds.observe(a, &mut obs);
            if o.ended() {
                worlds.reset(a, seeds[a], 0)?;
            }
        }
        steps += envs as u64;
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = thread_cpu_s() - cpu0 + process_cpu_s(worlds.worker_pid())? - worker0;
    drop(worlds);
    let script = format!(
        "import time, gymnasium as g\nenv = g.make({id:?}); env.reset(seed=0); n = 0; t0 = time.perf_counter()\n\
         while time.perf_counter() - t0 < {seconds}:\n    for _ in range(1000):\n        o, r, te, tr, _ = env.step(env.action_space.sample()); n += 1\n        if te or tr: env.reset()\n\
         print(n / (time.perf_counter() - t0))"
    );
    let out = std::process::Command::new(opr_actor::gym::python()).args(["-c", &script]).output()?;
    let python_loop: Option<f64> = String::from_utf8_lossy(&out.stdout).trim().parse().ok();
    Ok(vec![
        ("gym_cartpole_steps_per_s".into(), json!(steps as f64 / wall)),
        ("gym_cartpole_steps_per_cpu_s".into(), json!(steps as f64 / cpu)),
        ("gym_cartpole_envs".into(), json!(envs)),
        ("gym_cartpole_python_loop_steps_per_s".into(), json!(python_loop)),
    ])
}

fn wait_for_stats(run_id: &str) -> Result<Value> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match crate::stats::query(run_id, Duration::from_millis(300)) {
            Ok(v) => return Ok(v),
            Err(e) if Instant::now() > deadline => return Err(e),
            Err(_) => {}
        }
    }
}

pub fn run(args: BenchArgs) -> Result<ExitCode> {
    let v = match args.which {
        Which::Transport => bench_transport(args.seconds)?,
        Which::Learner => bench_learner(args.seconds, &args.set, args.algo)?,
        Which::E2e => bench_e2e(&args.set)?,
        Which::Replay => bench_replay(args.seconds, &args.set)?,
        Which::Worlds => bench_worlds(args.seconds)?,
        Which::Actor => bench_actor(args.seconds, &args.set)?,
        Which::Cluster => crate::bench_cluster::run(args.seconds)?,
    };
    if args.json {
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!("opr bench {:?}", args.which);
        for (k, val) in v.as_object().into_iter().flatten() {
            match val.as_f64() {
                Some(x) if !val.is_u64() => println!("  {k:<28} {x:>14.3}"),
                _ => println!("  {k:<28} {val:>14}"),
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The processes on the other side of a benchmark.
pub fn peer(args: PeerArgs) -> Result<ExitCode> {
    let bus = Bus::open(&args.run_id, &format!("bench-peer-{}", std::process::id()))?;
    match args.mode {
        PeerMode::Recv | PeerMode::RecvRaw => {
            let sub = bus.bench_subscriber(topic::BENCH)?;
            let acks = bus.bench_publisher(topic::BENCH_ACK, 4096)?;
            send_bytes(&acks, 8, |b| b.fill(0))?;
            let raw = args.mode == PeerMode::RecvRaw;
            let (mut received, mut sum, mut rejected) = (0u64, 0u64, 0u64);
            let mut lat = Vec::with_capacity(args.count as usize);
            while received < args.count {
                let Some(s) = sub.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? else {
                    std::hint::spin_loop();
                    continue;
                };
                let now = monotonic_ns();
                let bytes = s.payload();
                if !raw {
                    match TrajView::parse(bytes, &Expect::any()) {
                        Ok(v) if args.latency => lat.push((now.saturating_sub(v.header.policy_version)) as f64 / 1000.0),
                        Ok(_) => {}
                        Err(_) => rejected += 1,
                    }
                }
                sum = sum.wrapping_add(checksum(bytes));
                received += 1;
                drop(s);
                if args.latency && received < args.count {
                    send_bytes(&acks, 8, |b| b.fill(1))?;
                }
            }
            lat.sort_by(f64::total_cmp);
            let pct = |p: f64| if lat.is_empty() { f64::NAN } else { lat[((lat.len() - 1) as f64 * p) as usize] };
            let report = serde_json::to_vec(&json!({"received": received, "rejected": rejected, "checksum": sum, "p50_us": pct(0.5), "p99_us": pct(0.99)}))?;
            send_bytes(&acks, report.len(), |b| b.copy_from_slice(&report))?;
        }
        PeerMode::Insert => {
            let publisher = bus.episode_publisher(64 * 1024)?;
            let wake = bus.notifier(topic::WAKE_REPLAY)?;
            let shape = replay_bench_shape(&args.world)?;
            let n = shape.num_actions;
            let (mu, q) = (vec![1.0 / n as f32; n], vec![0.0f32; n]);
            // Small finite values read as either dtype (0x07070707 is ≈ 1e-34 as f32).
            let obs = vec![7u8; shape.obs_len * shape.obs_dtype.size()];
            let t0 = Instant::now();
            let mut i = 0u64;
            while t0.elapsed().as_secs_f64() < args.seconds {
                send_bytes(&publisher, shape.total_len(), |b| {
                    let mut w = TrajWriter::new(b, TrajKind::Episode, shape).expect("shape fits");
                    w.set_meta(0, 0, i);
                    // Returns in a sawtooth (falling over 97 episodes, then back up): optimal retention keeps re-ranking.
                    let reward = 0.1 - (i % 97) as f32 * 2e-4;
                    w.set_episode_summary((0..50).fold(0.0, |s, _| s + reward), 10.0, true);
                    w.set_agent_ids(&[0]);
                    for t in 0..50 {
                        let flags = if t == 49 { FLAG_DONE | FLAG_SUCCESS } else { 0 };
                        w.set_step(t, 0, i as u32, &obs, (t % n) as u8, reward, flags, &mu, &q);
                    }
                    w.set_bootstrap_obs(0, &obs);
                })?;
                i += 1;
                if i % 16 == 0 {
                    let _ = wake.notify();
                }
            }
            let _ = wake.notify();
        }
        PeerMode::ChunkSource => {
            let publisher = bus.traj_publisher(args.size)?;
            // Wakes the bridge after each chunk, as an actor does.
            let wake = bus.notifier(topic::WAKE_LEARNER)?;
            // One chunk written once and copied into every loan, as the raw zenoh sender copies a
            // prepared payload: the benchmark measures the carrying, not the writing.
            let chunk = cartpole_chunk(args.size);
            let shape = cartpole_chunk_shape(args.size);
            loop {
                let mut sample = publisher.loan_slice_uninit(shape.total_len()).map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
                // SAFETY: u8 has no invalid values, and every byte is copied in before the send.
                let buf = unsafe { &mut *(sample.payload_mut() as *mut [core::mem::MaybeUninit<u8>] as *mut [u8]) };
                buf.copy_from_slice(chunk.as_bytes());
                // No subscriber (the bridge) yet: wait for one instead of spinning.
                if unsafe { sample.assume_init() }.send().map_err(|e| anyhow::anyhow!("send: {e:?}"))? == 0 {
                    std::thread::sleep(Duration::from_millis(10));
                }
                let _ = wake.notify();
            }
        }
        PeerMode::ChunkSink => {
            let sub = bus.traj_subscriber()?;
            // Woken by the bridge as the learner is.
            let wake = bus.listener(topic::WAKE_LEARNER)?;
            let mut rejected = 0u64;
            let got = opr_bridge::measure::Received::measure(args.count, Duration::from_secs(30), || {
                let Some(s) = sub.receive().map_err(|e| format!("receive: {e:?}"))? else {
                    opr_proto::bus::wait_for(&wake, Duration::from_millis(1));
                    return Ok(None);
                };
                if TrajView::parse(s.payload(), &Expect::any()).is_err() {
                    rejected += 1;
                }
                Ok(Some(s.payload().len()))
            })
            .map_err(anyhow::Error::msg)?;
            println!("{}", json!({"messages": got.messages, "bytes": got.bytes, "seconds": got.seconds, "rejected": rejected}));
        }
        PeerMode::Sample => {
            let client = bus.sample_client()?;
            let wake = bus.notifier(topic::WAKE_REPLAY)?;
            let answered = bus.listener(topic::WAKE_CLIENTS)?;
            let t0 = Instant::now();
            let mut seed = 0u64;
            while t0.elapsed().as_secs_f64() < args.seconds {
                seed += 1;
                let pending = client.send_copy(SampleRequest::new(1, 32, seed)).map_err(|e| anyhow::anyhow!("{e:?}"))?;
                let _ = wake.notify();
                let deadline = Instant::now() + Duration::from_secs(5);
                loop {
                    if let Some(r) = pending.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
                        let (_, eps) = parse_reply(r.payload(), &Expect::any()).map_err(|e| anyhow::anyhow!("bad reply: {e}"))?;
                        std::hint::black_box(eps.len());
                        break;
                    }
                    if Instant::now() > deadline {
                        bail!("no sample reply within 5 s");
                    }
                    opr_proto::bus::wait_for(&answered, Duration::from_millis(1));
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
