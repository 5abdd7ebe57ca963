//! `opr up`: starts replay, learner and actor processes for a run, shows progress, restarts crashed
//! actors, stops everything on Ctrl-C or when the learner finishes, and removes the run's shared memory.

use crate::config::RunConfig;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use opr_proto::bus::{remove_run_files, Bus};
use opr_proto::status::{ProcessStatus, Role};
use std::collections::HashMap;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::process::ChildStderr;
use std::sync::{Arc, Mutex};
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
    stderr: StderrTee,
    restarts: u32,
    peak_rss_kb: u64,
    started: Instant,
    /// Reported as silent (no heartbeat for `run.heartbeat_warn_s`) and not heard since.
    silent_reported: bool,
    /// Why the supervisor killed it (a hang), for the restart message.
    killed_because: Option<String>,
}

/// A child's stderr copied line by line into its log by a thread. The last error line is kept in
/// memory too, so the cause of a failure is known even where the log cannot be written (a full
/// disk) — and `opr up` can end with it rather than with a missing file.
struct StderrTee {
    last_error: Arc<Mutex<Option<String>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl StderrTee {
    fn start(stderr: ChildStderr, mut log: std::fs::File) -> Self {
        let last_error = Arc::new(Mutex::new(None));
        let last = last_error.clone();
        let thread = std::thread::spawn(move || {
            for line in BufReader::new(stderr).split(b'\n').map_while(Result::ok) {
                let _ = log.write_all(&line).and_then(|_| log.write_all(b"\n"));
                let text = String::from_utf8_lossy(&line);
                if let Some(cause) = text.strip_prefix("opr: error: ") {
                    *last.lock().unwrap_or_else(|e| e.into_inner()) = Some(cause.trim().to_string());
                } else if text.contains("panicked at") {
                    *last.lock().unwrap_or_else(|e| e.into_inner()) = Some(text.trim().to_string());
                }
            }
        });
        Self { last_error, thread: Some(thread) }
    }

    /// The last error the process printed, once its stderr has closed (it exited).
    fn cause(&mut self) -> Option<String> {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.last_error.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// Starts one process of the run. `resume`: the replay server rebuilds from its log and the learner
/// continues from its checkpoint (after a crash, or for `opr up --resume`).
fn spawn(run_dir: &Path, role: Role, index: usize, resume: bool) -> Result<(Child, StderrTee)> {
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
    cmd.env("RAYON_NUM_THREADS", "1").stdin(Stdio::null()).stdout(log.try_clone()?).stderr(Stdio::piped());
    let mut child = cmd.spawn().with_context(|| format!("cannot start {name}"))?;
    let stderr = child.stderr.take().expect("stderr is piped");
    Ok((child, StderrTee::start(stderr, log)))
}

/// Reports a process that has sent no heartbeat for `heartbeat_warn_s` (and when it is heard again);
/// kills one silent for `hang_restart_s`, so the exit is handled like a crash: restarted.
fn watch_heartbeat(p: &mut Proc, heard: &HashMap<u32, Instant>, run: &crate::config::RunSection, bar: &ProgressBar) {
    if !matches!(p.child.try_wait(), Ok(None)) {
        return;
    }
    let last = heard.get(&p.child.id()).copied().map_or(p.started, |t| t.max(p.started));
    let silent = last.elapsed().as_secs_f64();
    if silent >= run.heartbeat_warn_s && !p.silent_reported {
        p.silent_reported = true;
        bar.suspend(|| eprintln!("opr: {} (pid {}) has sent no heartbeat for {silent:.1} s: stopped or hung?", p.name, p.child.id()));
    } else if silent < run.heartbeat_warn_s && p.silent_reported {
        p.silent_reported = false;
        bar.suspend(|| eprintln!("opr: {} (pid {}) is heard again", p.name, p.child.id()));
    }
    if run.hang_restart_s > 0.0 && silent >= run.hang_restart_s {
        let _ = p.child.kill();
        let _ = p.child.wait();
        p.killed_because = Some(format!("killed after {silent:.1} s without a heartbeat, run.hang_restart_s = {}", run.hang_restart_s));
    }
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

/// Prepares the run folder: `config.toml` (resolved), `logs/`; owner-only unless
/// `run.owner_only = false`. Returns the run folder.
pub fn prepare_run_dir(cfg: &RunConfig) -> Result<PathBuf> {
    let dir = cfg.run_dir();
    crate::owner_only(cfg);
    std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("cannot create run folder {}", dir.display()))?;
    if cfg.run.owner_only {
        use std::os::unix::fs::PermissionsExt;
        for d in [dir.clone(), dir.join("logs")] {
            std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700)).with_context(|| format!("cannot make {} owner-only", d.display()))?;
        }
    }
    std::fs::write(dir.join("config.toml"), cfg.to_toml()).with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
    Ok(dir)
}

/// Claims the run for this supervisor: its folder's lock, held for the run's life, and no live
/// process of the run id anywhere (a run of the same id from another folder). Only then may a dead
/// run's leftovers be removed.
fn claim_run(cfg: &RunConfig) -> Result<opr_proto::run_lock::RunLock> {
    let run_id = &cfg.run.id;
    crate::owner_only(cfg);
    let lock = opr_proto::run_lock::RunLock::acquire(&cfg.run_dir().join("locks/run.lock"), &format!("run {run_id:?} (opr up)"))?;
    let live = opr_proto::bus::live_nodes(run_id)?;
    if !live.is_empty() {
        let who: Vec<String> = live.iter().map(ToString::to_string).collect();
        bail!(
            "run id {run_id:?} is live: {} use its shared memory (an `opr up` of another run folder, or processes started by hand); stop them, or give this run another --run-id",
            who.join(", ")
        );
    }
    Ok(lock)
}

/// Runs the whole service until the learner finishes or `stop` is set. Returns the summary JSON.
pub fn up(cfg: &RunConfig, stop: &AtomicBool, progress: bool, resume: bool) -> Result<serde_json::Value> {
    let _lock = claim_run(cfg)?;
    let run_dir = prepare_run_dir(cfg)?;
    let run_id = cfg.run.id.clone();
    // Files of a dead earlier run with this id (a killed supervisor) would confuse the new one.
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
        let (child, stderr) = spawn(&run_dir, role, index, resume)?;
        procs.push(Proc { name: proc_name(role, index), role, index, child, stderr, restarts: 0, peak_rss_kb: 0, started: Instant::now(), silent_reported: false, killed_because: None });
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
    let mut heard: HashMap<u32, Instant> = HashMap::new();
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
                heard.insert(s.pid, Instant::now());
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
        for p in procs.iter_mut() {
            watch_heartbeat(p, &heard, &cfg.run, &bar);
        }
        for i in 0..procs.len() {
            let Ok(Some(status)) = procs[i].child.try_wait() else { continue };
            let p = &mut procs[i];
            if p.role == Role::Learner && status.success() {
                break 'run;
            }
            if status.code() == Some(opr_proto::status::EXIT_PERMANENT) {
                let cause = p.stderr.cause().unwrap_or_else(|| format!("see {}", run_dir.join("logs").join(format!("{}.log", p.name)).display()));
                outcome = Err(anyhow::anyhow!("{} stopped for a reason a restart cannot fix: {cause}", p.name));
                break 'run;
            }
            let why = p.killed_because.take().unwrap_or_else(|| describe(status));
            if p.restarts >= cfg.run.max_restarts {
                outcome = Err(anyhow::anyhow!("{} failed {} times (last: {why}); giving up, see its log", p.name, p.restarts + 1));
                break 'run;
            }
            let delay = Duration::from_millis(100 * (1 << p.restarts.min(5)));
            bar.suspend(|| eprintln!("opr: {} exited ({why}); restarting in {delay:?} (restart #{})", p.name, p.restarts + 1));
            std::thread::sleep(delay);
            // The replay server and the learner come back from their log and checkpoint.
            match spawn(&run_dir, p.role, p.index, p.role != Role::Actor) {
                Ok((child, stderr)) => (p.child, p.stderr) = (child, stderr),
                Err(e) => {
                    // Stop the others too: never leave a half-run behind.
                    outcome = Err(e.context(format!("restarting {}", p.name)));
                    break 'run;
                }
            }
            (p.started, p.silent_reported) = (Instant::now(), false);
            p.restarts += 1;
            total_restarts += 1;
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
