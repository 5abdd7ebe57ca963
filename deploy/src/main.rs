//! `opr` — launch, run and inspect OPR training services.

mod ablation;
mod bench;
mod bench_cluster;
mod bridge;
mod compare;
mod config;
mod episodes;
mod experiment;
mod fuzz;
mod launcher;
mod plot;
mod render;
mod serial;
mod stats;
mod top;
mod tune;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use config::RunConfig;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "opr",
    version,
    about = "Distributed actor-learner training for navigation agents",
    long_about = "OPR runs many actor processes that step simulators and ship trajectories over shared memory \
to a learner and a replay server.\n\nQuick start:\n  opr up                      train CartPole with 32 agents (deploy/cartpole.toml)\n  \
opr stats --watch 1         watch the live replay server\n\nEvery process also runs alone from the same config: \
opr replay|learner|actor CONFIG --run-id ID."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Clone)]
struct ConfigArgs {
    /// Run config (TOML). Default: deploy/cartpole.toml when present, else built-in defaults.
    config: Option<PathBuf>,
    /// Override a config key, e.g. --set learner.max_env_steps=200000 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Run id (namespaces shared memory; names the run folder).
    #[arg(long)]
    run_id: Option<String>,
    /// Seed of the run.
    #[arg(long)]
    seed: Option<u64>,
}

impl ConfigArgs {
    fn load(&self, extra: &[String]) -> Result<RunConfig> {
        let default = PathBuf::from("deploy/cartpole.toml");
        let file = self.config.clone().or_else(|| default.exists().then_some(default));
        let mut overrides = self.set.clone();
        overrides.extend_from_slice(extra);
        if let Some(id) = &self.run_id {
            overrides.push(format!("run.id=\"{id}\""));
        }
        if let Some(s) = self.seed {
            overrides.push(format!("run.seed={s}"));
        }
        // A process started with a bad config fails the same way every time: never restart it.
        RunConfig::load(file.as_deref(), &overrides).map_err(|e| permanent_if(true, e))
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Start replay, learner and actors; show progress; stop when the run is done (or on Ctrl-C).
    Up {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Agents in all (A3C: 32).
        #[arg(long)]
        agents: Option<usize>,
        /// Actor processes to pack the agents into (default: one per core).
        #[arg(long)]
        actor_procs: Option<usize>,
        /// Run folder (default runs/<run-id>/).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// No progress line.
        #[arg(long)]
        quiet: bool,
        /// Continue the run in this folder: its config, replay contents and learner checkpoint.
        #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "run_dir", "run_id", "seed"])]
        resume: Option<PathBuf>,
        /// Several hosts (a `[cluster]` config): `main` runs the learner, the replay server (unless
        /// cluster.replay_host is another host), this host's actors and its bridge (the first of
        /// cluster.hosts); `replay` the replay server, actors and bridge of cluster.replay_host;
        /// `actors` this host's actors and bridge.
        #[arg(long, value_enum, default_value = "main")]
        role: launcher::HostRole,
        /// Which host of cluster.hosts this is (sets cluster.host).
        #[arg(long, value_name = "NAME")]
        host: Option<String>,
        /// A zenoh endpoint of another host to connect to, e.g. tcp/10.0.0.1:7447 (repeatable).
        #[arg(long, value_name = "ENDPOINT")]
        connect: Vec<String>,
    },
    /// The whole run in this one process and thread, no transport: actors' agents, learner core
    /// and replay store moved by a plain loop. Deterministic for its seed; slower than `opr up`.
    /// Prints success on every learned target after each stage, as JSON.
    Serial {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Evaluation episodes per learned target after each stage.
        #[arg(long, default_value_t = 100)]
        eval_episodes: usize,
        /// How evaluation picks actions: sampled (from π, the policy as trained) or greedy
        /// (argmax π; a memoryless objnav policy's argmax can loop against a wall).
        #[arg(long, default_value = "sampled")]
        eval_policy: opr_actor::evaluate::EvalPolicy,
        /// Step limit of an evaluation episode.
        #[arg(long, default_value_t = 200)]
        eval_max_steps: usize,
    },
    /// Run this host's bridge alone: the run's topics between this host and the others, over zenoh.
    Bridge {
        #[command(flatten)]
        cfg: ConfigArgs,
    },
    /// Run the replay server alone.
    Replay {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Rebuild the tables from the run's episode log (<run>/episodes/*.mcap) before serving.
        #[arg(long)]
        resume: bool,
    },
    /// Run the learner alone.
    Learner {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Continue from the run's last checkpoint (<run>/checkpoint.json).
        #[arg(long)]
        resume: bool,
    },
    /// List the episodes a run's replay server stored (its MCAP episode log), or export them.
    Episodes(episodes::EpisodesArgs),
    /// Run one actor process alone.
    Actor {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Which actor process of the run this is (its agents follow from run.agents and run.actor_procs).
        #[arg(long, default_value_t = 0)]
        index: usize,
    },
    /// Print the live replay server's stats (tables per target, totals, rates, rejections).
    Stats {
        /// Run id (default: the newest run under runs/).
        #[arg(long)]
        run_id: Option<String>,
        /// Folder of run folders, to find the newest run.
        #[arg(long, default_value = "runs")]
        runs_dir: PathBuf,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Refresh every SECONDS until Ctrl-C.
        #[arg(long, value_name = "SECONDS", value_parser = seconds)]
        watch: Option<f64>,
        /// How long to wait for the server's answer.
        #[arg(long, default_value_t = 3.0, value_parser = seconds)]
        timeout_s: f64,
    },
    /// A live dashboard of a run (default: the newest): every process by host and role, the
    /// learning curve so far, the replay server's tables and rates. Keys: 1 processes, 2 curve,
    /// 3 replay, 0 all, tab, q quit. `--once` prints one frame as text.
    Top(top::TopArgs),
    /// Run a sweep, evaluate it and write its tables and plots: curriculum runs (methods ×
    /// memory sizes × seeds: matrix.csv, table.md; evaluated with π sampled unless the sweep's
    /// eval_policy = "greedy") or algorithms compared on one task (seed 001's Table I:
    /// results.csv, table.md, curves.png; greedy unless eval_policy = "sampled").
    Experiment(experiment::ExperimentArgs),
    /// Benchmarks: transport, learner, e2e, replay, worlds, actor, cluster.
    Bench(bench::BenchArgs),
    /// Find the fastest packing of a run on this machine: tries actor processes (agents per
    /// process), rollouts per learner update and learner threads, one at a time, each for a short
    /// real run; prints frames/s and policy lag per packing and writes the fastest whose policy lag
    /// stays within 1.25x the config's own (at least 1.5 updates) into a config (--apply: into CONFIG).
    Tune(tune::TuneArgs),
    /// Feed every decoder (and MCAP recovery) mutated messages; fails if any panics.
    Fuzz(fuzz::FuzzArgs),
    /// Draw an objnav scene and an episode's path top-down to PNG, with the camera's rays.
    Render(render::RenderArgs),
    /// Redraw plots: a run folder's curves.png from its metrics.csv (mean return, success,
    /// frames/s and policy lag over env steps; `opr up` draws it when a run ends), or a curriculum
    /// sweep's curves-*.png and as.png from its matrix.csv.
    Plot {
        /// A run folder (runs/<run-id>/) or a sweep's output folder (with matrix.csv).
        dir: PathBuf,
    },
    #[command(hide = true)]
    BenchPeer(bench::PeerArgs),
    /// Test tools for a cluster: a hostile host's junk, a delaying TCP relay.
    #[command(hide = true)]
    ClusterTool(bridge::ToolArgs),
}

fn install_stop() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    // SIGINT and SIGTERM (ctrlc's `termination` feature): finish the current step, then exit cleanly.
    let _ = ctrlc::set_handler(move || s.store(true, Ordering::Relaxed));
    stop
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("OPR_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(std::io::stderr().is_terminal()).try_init();
}

fn need_run_id(cfg: &RunConfig) -> Result<()> {
    if cfg.run.id.is_empty() {
        anyhow::bail!("this process joins a run: give its id with --run-id ID (or run.id in the config)");
    }
    Ok(())
}

fn run() -> Result<ExitCode> {
    let cli = Cli::parse();
    init_logging();
    match cli.cmd {
        Cmd::Up { cfg, agents, actor_procs, run_dir, quiet, resume, role, host, connect } => {
            let mut cfg = cfg;
            if let Some(h) = &host {
                cfg.set.push(format!("cluster.host={h:?}"));
            }
            let cluster_args = |c: &mut RunConfig| {
                c.cluster.connect.extend(connect.iter().cloned());
            };
            if let Some(dir) = resume {
                // The folder named is the run folder, wherever it has moved since.
                let dir = absolute(&dir)?;
                let mut overrides = cfg.set.clone();
                overrides.push(format!("run.dir={:?}", dir.display().to_string()));
                let mut config = RunConfig::load(Some(&dir.join("config.toml")), &overrides)?;
                config.check_resumes(&RunConfig::load(Some(&dir.join("config.toml")), &overrides[overrides.len() - 1..])?)?;
                cluster_args(&mut config);
                let stop = install_stop();
                let summary = launcher::up(&config, role, &stop, !quiet, true)?;
                println!("{}", serde_json::to_string_pretty(&summary)?);
                return Ok(ExitCode::SUCCESS);
            }
            let mut extra = Vec::new();
            if let Some(a) = agents {
                extra.push(format!("run.agents={a}"));
            }
            if let Some(p) = actor_procs {
                extra.push(format!("run.actor_procs={p}"));
            }
            if let Some(dir) = &run_dir {
                // The folder the user names is the run folder; the run id (the shared-memory
                // namespace) follows from its name unless --run-id gives one.
                let dir = absolute(dir)?;
                let name = dir.file_name().context("--run-dir needs a folder name")?.to_string_lossy().to_string();
                extra.push(format!("run.dir={:?}", dir.display().to_string()));
                if cfg.run_id.is_none() {
                    extra.push(format!("run.id={:?}", sanitize(&name)));
                }
            }
            let mut config = cfg.load(&extra)?;
            cluster_args(&mut config);
            if config.run.id.is_empty() {
                anyhow::ensure!(!config.cluster.enabled(), "a run of several hosts needs one run id on every host: give --run-id ID");
                config.run.id = format!("{}-{}", config.run.world.slug(), timestamp());
            }
            let stop = install_stop();
            let summary = launcher::up(&config, role, &stop, !quiet, false)?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Serial { cfg, eval_episodes, eval_policy, eval_max_steps } => {
            let config = cfg.load(&[])?;
            let out = serial::run(&config, eval_policy, eval_episodes, eval_max_steps)?;
            let evals: Vec<_> = out.evals.iter().map(|e| serde_json::json!({"stage": e.stage, "success": e.success.iter().map(|(t, s)| serde_json::json!({"target": t, "success": s})).collect::<Vec<_>>()})).collect();
            println!("{}", serde_json::to_string_pretty(&serde_json::json!({"evals": evals, "eval_policy": eval_policy.name(), "env_steps": out.env_steps, "off_policy_updates": out.off_policy_updates, "stop_reason": out.stop_reason}))?);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Replay { cfg, resume } => {
            let config = cfg.load(&[])?;
            need_run_id(&config)?;
            let _claim = claim_role(&config, "replay")?;
            let stop = install_stop();
            let spec = config.run.world.spec();
            let plan = opr_replay::server::ReplayPlan {
                run_id: config.run.id.clone(),
                seed: config.run.seed,
                expect: spec.expect(),
                config: config.replay.clone(),
                episodes_dir: config.run_dir().join("episodes"),
                resume,
                host: config.this_host().0 as u32,
            };
            tracing::info!("replay server for run {} ({} retention, capacity {})", plan.run_id, plan.config.retention.name(), plan.config.capacity);
            let result = opr_replay::server::run(&plan, &stop);
            leave_run(&config);
            result.map_err(|e| permanent_if(e.is_permanent(), e.into()))?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Learner { cfg, resume } => {
            let config = cfg.load(&[])?;
            need_run_id(&config)?;
            let _claim = claim_role(&config, "learner")?;
            let stop = install_stop();
            let run_dir = config.run_dir();
            std::fs::create_dir_all(&run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
            if !resume && run_dir.join("checkpoint.json").exists() {
                return Err(permanent_if(true, anyhow::anyhow!("{} holds a learner checkpoint: continue it with --resume, or start the run in a new folder", run_dir.display())));
            }
            let plan = opr_learner::worker::LearnerPlan { run_id: config.run.id.clone(), run_dir, seed: config.run.seed, net: config.net(), config: config.learner.clone(), resume };
            tracing::info!("learner for run {}: {:?}", plan.run_id, plan.net);
            let result = opr_learner::worker::run(&plan, &stop);
            leave_run(&config);
            let summary = result.map_err(|e| permanent_if(e.is_permanent(), e.into()))?;
            tracing::info!("learner done: {}", summary.stop_reason);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Actor { cfg, index } => {
            let config = cfg.load(&[])?;
            need_run_id(&config)?;
            let procs = config.actor_procs();
            let first = config.actor_index(0);
            if !(first..first + procs).contains(&index) {
                anyhow::bail!("--index {index}: this host runs actor processes {first}..{} (run.actor_procs, cluster.hosts)", first + procs);
            }
            let _claim = claim_role(&config, &format!("actor-{index}"))?;
            let stop = install_stop();
            // A restarted actor, or one of a resumed run or of any host but the main one, draws
            // other episodes than the earlier lives and numbers them apart (`AgentPool::begin_life`).
            let env_u64 = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<u64>().ok());
            let restarts = env_u64(opr_proto::status::RESTARTS_ENV).unwrap_or(0);
            let plan = opr_actor::worker::ActorPlan {
                run_id: config.run.id.clone(),
                seed: config.run.seed,
                life: opr_actor::pool::later_life(env_u64(opr_proto::status::ACTOR_LIFE_ENV), restarts),
                world: config.run.world,
                index: index as u32,
                agent_ids: config.agents_of(index),
                net: config.net(),
                config: config.actor.clone(),
            };
            tracing::info!("actor {index} of run {}: agents {:?}", plan.run_id, plan.agent_ids);
            let result = opr_actor::worker::run(&plan, &stop);
            leave_run(&config);
            result?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Stats { run_id, runs_dir, json, watch, timeout_s } => {
            let run_id = match run_id {
                Some(id) => id,
                None => stats::newest_run(&runs_dir)?,
            };
            let stop = install_stop();
            loop {
                let v = stats::query(&run_id, Duration::from_secs_f64(timeout_s))?;
                if json {
                    println!("{}", serde_json::to_string(&v)?);
                } else {
                    if watch.is_some() {
                        print!("\x1b[2J\x1b[H");
                    }
                    print!("{}", stats::render(&v));
                }
                match watch {
                    Some(s) if !stop.load(Ordering::Relaxed) => std::thread::sleep(Duration::from_secs_f64(s.max(0.1))),
                    _ => break,
                }
                if stop.load(Ordering::Relaxed) {
                    break;
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Bridge { cfg } => {
            let config = cfg.load(&[])?;
            need_run_id(&config)?;
            let _claim = claim_role(&config, "bridge")?;
            let stop = install_stop();
            let result = bridge::run(&config, &stop);
            leave_run(&config);
            result?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Episodes(args) => episodes::run(args),
        Cmd::Top(args) => top::run(args).map(|()| ExitCode::SUCCESS),
        Cmd::Fuzz(args) => fuzz::run(args),
        Cmd::Experiment(args) => experiment::run(args).map(|()| ExitCode::SUCCESS),
        Cmd::Bench(args) => bench::run(args),
        Cmd::Tune(args) => tune::run(args, &install_stop()).map(|()| ExitCode::SUCCESS),
        Cmd::Render(args) => {
            render::run(args)?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Plot { dir } => {
            let written = if dir.join("matrix.csv").exists() {
                experiment::replot(&dir)?
            } else if dir.join("metrics.csv").exists() {
                vec![plot::run_curves(&dir)?]
            } else {
                anyhow::bail!("{} has neither metrics.csv (a run folder) nor matrix.csv (a curriculum sweep's folder); a comparison's curves: opr experiment SWEEP --no-train", dir.display());
            };
            for path in written {
                println!("{}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::BenchPeer(args) => bench::peer(args),
        Cmd::ClusterTool(args) => bridge::tool(args),
    }
}

/// An error a restart cannot fix: the process exits with [`EXIT_PERMANENT`] so its supervisor
/// stops the run with this reason instead of restarting it.
#[derive(Debug)]
struct Permanent(anyhow::Error);

impl std::fmt::Display for Permanent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#}", self.0)
    }
}

impl std::error::Error for Permanent {}

fn permanent_if(permanent: bool, e: anyhow::Error) -> anyhow::Error {
    if permanent {
        anyhow::Error::new(Permanent(e))
    } else {
        e
    }
}

/// This process's claim on its role in the run: the role's lock in the run folder (held until
/// exit), and no live process of the run with that role. Refused claims are permanent errors.
fn claim_role(cfg: &RunConfig, role: &str) -> Result<[opr_proto::run_lock::RunLock; 2]> {
    owner_only(cfg);
    let what = format!("the {role} of run {:?}", cfg.run.id);
    // Host-wide first (the shared memory is per host), then the folder's (its files are per folder).
    let host = opr_proto::run_lock::host_lock(&cfg.run.id, role).map_err(|e| permanent_if(true, e.into()))?;
    let folder = opr_proto::run_lock::RunLock::acquire(&cfg.run_dir().join("locks").join(format!("{role}.lock")), &what).map_err(|e| permanent_if(true, e.into()))?;
    let live: Vec<String> = opr_proto::bus::live_nodes(&cfg.run.id)?.into_iter().filter(|n| n.name == role).map(|n| n.to_string()).collect();
    if !live.is_empty() {
        return Err(permanent_if(true, anyhow::anyhow!("{what} is already live: {} (started from another run folder?); stop it first", live.join(", "))));
    }
    Ok([host, folder])
}

/// Files this process creates in the run folder are its owner's only (`run.owner_only`).
pub fn owner_only(cfg: &RunConfig) {
    if cfg.run.owner_only {
        // SAFETY: umask only changes this process's file-creation mask.
        unsafe { libc::umask(0o077) };
    }
}

/// A process leaving the run: the last one out removes the run's shared memory.
fn leave_run(cfg: &RunConfig) {
    opr_proto::bus::remove_run_files_if_unused(&cfg.run.id);
}

/// A number of seconds a `Duration` can hold (clap value parser).
fn seconds(s: &str) -> std::result::Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number of seconds"))?;
    if !(0.0..=86_400.0).contains(&v) {
        return Err(format!("{s} is outside 0..=86400 seconds"));
    }
    Ok(v)
}

fn absolute(p: &std::path::Path) -> Result<PathBuf> {
    std::path::absolute(p).with_context(|| format!("{}: cannot make the path absolute", p.display()))
}

fn sanitize(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

fn timestamp() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    // UTC yyyymmdd-hhmmss without a date crate: days since the epoch → civil date (Howard Hinnant's algorithm).
    let (days, rem) = ((secs / 86400) as i64, secs % 86400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!("{y:04}{m:02}{d:02}-{:02}{:02}{:02}-{}", rem / 3600, rem / 60 % 60, rem % 60, std::process::id() % 10000)
}

/// glibc's malloc gives buffers of a few MB their own mmap, returns them to the kernel when
/// they are freed, and trims the heap above 128 KB: a learner update allocates and frees several
/// such tensors (an objnav gradient is 1 MB), and the page faults of the fresh pages and candle's
/// zeroed gradients were a fifth of an objnav A2C update (`perf`, `opr bench learner`). Fixed
/// thresholds keep them on the heap for reuse (a process keeps what it held at its peak).
fn keep_freed_memory_for_reuse() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called first thing in main, before any thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}

fn main() -> ExitCode {
    keep_freed_memory_for_reuse();
    match run() {
        Ok(code) => code,
        Err(e) => {
            // Not eprintln!: it panics when stderr cannot be written (a log file on a full disk).
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "opr: error: {e:#}");
            if e.downcast_ref::<Permanent>().is_some() {
                ExitCode::from(opr_proto::status::EXIT_PERMANENT as u8)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
