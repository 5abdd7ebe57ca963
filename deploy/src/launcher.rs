//! `opr up`: starts replay, learner and actor processes for a run, shows progress, restarts crashed
//! actors, stops everything on Ctrl-C or when the learner finishes, and removes the run's shared memory.

use crate::config::RunConfig;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use opr_proto::bus::{remove_run_files, Bus};
use opr_proto::status::{ProcessStatus, Role};
use std::collections::HashMap;
use std::io::IsTerminal;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// One supervised process.
struct Proc {
    name: String,
    role: Role,
    index: usize,
    child: Child,
    restarts: u32,
    peak_rss_kb: u64,
}

/// Starts one process of the run. `resume`: the replay server rebuilds from its log and the learner
/// continues from its checkpoint (after a crash, or for `opr up --resume`).
fn spawn(run_dir: &Path, role: Role, index: usize, resume: bool) -> Result<Child> {
    let config = run_dir.join("config.toml");
    let name = proc_name(role, index);
    let log_path = run_dir.join("logs").join(format!("{name}.log"));
    let log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path).with_context(|| format!("cannot open {}", log_path.display()))?;
    let mut cmd = Command::new(std::env::current_exe().context("cannot find the opr executable")?);
    cmd.arg(role.as_str()).arg(&config);
    if role == Role::Actor {
        cmd.arg("--index").arg(index.to_string());
    } else if resume {
        cmd.arg("--resume");
    }
    // Small networks: one thread per process beats a thread pool fighting the other processes.
    cmd.env("RAYON_NUM_THREADS", "1").stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    cmd.spawn().with_context(|| format!("cannot start {name}"))
}

fn proc_name(role: Role, index: usize) -> String {
    match role {
        Role::Actor => format!("actor-{index}"),
        r => r.as_str().to_string(),
    }
}

fn describe(status: std::process::ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (_, Some(s)) => format!("signal {s}"),
        _ => "unknown status".into(),
    }
}

fn vm_hwm_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines().find(|l| l.starts_with("VmHWM:"))?.split_whitespace().nth(1)?.parse().ok()
}

/// SIGTERM to every child still running, then SIGKILL after `grace`. Children already reaped are
/// skipped (their pid may belong to another process by now).
fn terminate(procs: &mut [Proc], grace: Duration) {
    for p in procs.iter_mut() {
        if let Ok(None) = p.child.try_wait() {
            unsafe { libc::kill(p.child.id() as i32, libc::SIGTERM) };
        }
    }
    let deadline = Instant::now() + grace;
    for p in procs.iter_mut() {
        while Instant::now() < deadline {
            if let Ok(Some(_)) = p.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if let Ok(None) = p.child.try_wait() {
            let _ = p.child.kill();
            let _ = p.child.wait();
        }
    }
}

/// The run's children; dropping it (an early error return included) stops those still running, so
/// `opr up` never leaves a half-run behind.
struct Supervised(Vec<Proc>);

impl Drop for Supervised {
    fn drop(&mut self) {
        terminate(&mut self.0, Duration::from_secs(5));
    }
}

impl std::ops::Deref for Supervised {
    type Target = Vec<Proc>;
    fn deref(&self) -> &Vec<Proc> {
        &self.0
    }
}

impl std::ops::DerefMut for Supervised {
    fn deref_mut(&mut self) -> &mut Vec<Proc> {
        &mut self.0
    }
}

/// Prepares the run folder: `config.toml` (resolved), `logs/`. Returns the run folder.
pub fn prepare_run_dir(cfg: &RunConfig) -> Result<PathBuf> {
    let dir = cfg.run_dir();
    std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("cannot create run folder {}", dir.display()))?;
    std::fs::write(dir.join("config.toml"), cfg.to_toml()).with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
    Ok(dir)
}

/// Runs the whole service until the learner finishes or `stop` is set. Returns the summary JSON.
pub fn up(cfg: &RunConfig, stop: &AtomicBool, progress: bool, resume: bool) -> Result<serde_json::Value> {
    let run_dir = prepare_run_dir(cfg)?;
    let run_id = cfg.run.id.clone();
    // Stale files of an earlier run with this id (a killed supervisor) would confuse the new one.
    remove_run_files(&run_id);
    let actor_procs = cfg.actor_procs();
    eprintln!(
        "opr: run {run_id}: {} agents of {} in {actor_procs} actor process(es), run folder {}",
        cfg.run.agents,
        cfg.run.world,
        run_dir.display()
    );

    let mut procs = Supervised(Vec::new());
    let mut start = |role, index| -> Result<()> {
        let child = spawn(&run_dir, role, index, resume)?;
        procs.push(Proc { name: proc_name(role, index), role, index, child, restarts: 0, peak_rss_kb: 0 });
        Ok(())
    };
    start(Role::Replay, 0)?;
    start(Role::Learner, 0)?;
    for i in 0..actor_procs {
        start(Role::Actor, i)?;
    }

    let bus = Bus::open(&run_id, "supervisor")?;
    let status_sub = bus.status_subscriber()?;
    let mut latest: HashMap<(u32, u32), ProcessStatus> = HashMap::new();
    let cur = &cfg.learner.curriculum;
    let budget = if cur.enabled() { cur.steps_per_target * cur.targets.len() as u64 } else { cfg.learner.max_env_steps };
    let bar = ProgressBar::with_draw_target(Some(budget), if progress { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    bar.set_style(ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps  {msg}").expect("template").progress_chars("=> "));
    let plain_progress = progress && !std::io::stderr().is_terminal();
    let (t0, mut last_line, mut last_rss) = (Instant::now(), Instant::now(), Instant::now());
    let mut outcome: Result<()> = Ok(());
    let mut total_restarts = 0u32;

    'run: while !stop.load(Ordering::Relaxed) {
        while let Ok(Some(s)) = status_sub.receive() {
            if s.validate().is_ok() {
                latest.insert((s.role, s.index), *s);
            }
        }
        let learner = latest.get(&(Role::Learner as u32, 0)).copied();
        let replay_size = latest.get(&(Role::Replay as u32, 0)).map(|s| s.episodes).unwrap_or(0);
        if let Some(l) = learner {
            bar.set_position(l.env_steps);
            let msg = format!(
                "{:.0} frames/s  return {:.1}  lag {:.2}  replay {} eps  restarts {}",
                l.frames_per_s, l.mean_return, l.policy_lag, replay_size, total_restarts
            );
            if plain_progress && last_line.elapsed() >= Duration::from_secs(5) {
                eprintln!("opr: {:>6.1}s {} steps  {msg}", t0.elapsed().as_secs_f64(), l.env_steps);
                last_line = Instant::now();
            }
            bar.set_message(msg);
        }
        if last_rss.elapsed() >= Duration::from_millis(500) {
            for p in procs.iter_mut() {
                p.peak_rss_kb = p.peak_rss_kb.max(vm_hwm_kb(p.child.id()).unwrap_or(0));
            }
            last_rss = Instant::now();
        }
        for i in 0..procs.len() {
            let Ok(Some(status)) = procs[i].child.try_wait() else { continue };
            let p = &procs[i];
            match p.role {
                Role::Learner if status.success() => break 'run,
                role => {
                    if p.restarts >= cfg.run.max_restarts {
                        outcome = Err(anyhow::anyhow!("{} failed {} times ({}); giving up, see its log", p.name, p.restarts + 1, describe(status)));
                        break 'run;
                    }
                    let delay = Duration::from_millis(100 * (1 << p.restarts.min(5)));
                    bar.suspend(|| eprintln!("opr: {} exited ({}); restarting in {:?} (restart #{})", p.name, describe(status), delay, p.restarts + 1));
                    std::thread::sleep(delay);
                    let index = p.index;
                    // The replay server and the learner come back from their log and checkpoint.
                    match spawn(&run_dir, role, index, role != Role::Actor) {
                        Ok(child) => procs[i].child = child,
                        Err(e) => {
                            // Stop the others too: never leave a half-run behind.
                            outcome = Err(e.context(format!("restarting {}", procs[i].name)));
                            break 'run;
                        }
                    }
                    procs[i].restarts += 1;
                    total_restarts += 1;
                }
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    bar.finish_and_clear();
    terminate(&mut procs, Duration::from_secs(5));
    drop(status_sub);
    drop(bus);
    let removed = remove_run_files(&run_id);
    tracing::debug!("removed {removed} shared-memory files of run {run_id}");
    outcome?;

    let summary_path = run_dir.join("summary.json");
    let text = std::fs::read_to_string(&summary_path).with_context(|| format!("the learner wrote no {}", summary_path.display()))?;
    let mut summary: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{} is not JSON", summary_path.display()))?;
    let peak_total_mb: f64 = procs.iter().map(|p| p.peak_rss_kb as f64 / 1024.0).sum();
    let per_proc: serde_json::Map<String, serde_json::Value> = procs.iter().map(|p| (p.name.clone(), serde_json::json!(p.peak_rss_kb as f64 / 1024.0))).collect();
    summary["peak_rss_mb_total"] = serde_json::json!(peak_total_mb);
    summary["peak_rss_mb"] = serde_json::Value::Object(per_proc);
    summary["restarts"] = serde_json::json!(total_restarts);
    summary["agents"] = serde_json::json!(cfg.run.agents);
    summary["actor_procs"] = serde_json::json!(actor_procs);
    summary["run_dir"] = serde_json::json!(run_dir.display().to_string());
    std::fs::write(&summary_path, serde_json::to_string_pretty(&summary)?)?;
    if stop.load(Ordering::Relaxed) {
        bail!("stopped by Ctrl-C; partial summary in {}", summary_path.display());
    }
    Ok(summary)
}
