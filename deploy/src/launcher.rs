//! `opr up`: starts replay, learner and actor processes for a run, shows progress, restarts crashed
//! actors, stops everything on Ctrl-C or when the learner finishes, and removes the run's shared memory.

use crate::config::RunConfig;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use opr_proto::bus::Bus;
use opr_proto::status::{ProcessStatus, Role};
use std::collections::HashMap;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::process::ChildStderr;
use std::sync::{Arc, Mutex};
use std::os::unix::process::{CommandExt, ExitStatusExt};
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
/// continues from its checkpoint (after a crash, or for `opr up --resume`). `actor_life`: the value
/// an actor of this start begins its later life from (`None`: the run's first start).
fn spawn(run_dir: &Path, role: Role, index: usize, resume: bool, restarts: u32, threads: usize, actor_life: Option<u64>) -> Result<(Child, StderrTee)> {
    let config = run_dir.join("config.toml");
    let name = proc_name(role, index);
    let log_path = run_dir.join("logs").join(format!("{name}.log"));
    let log = std::fs::OpenOptions::new().create(true).append(true).open(&log_path).with_context(|| format!("cannot open {}", log_path.display()))?;
    // The running binary itself, even when the file was replaced (a rebuild) since it started.
    let exe = if Path::new("/proc/self/exe").exists() { PathBuf::from("/proc/self/exe") } else { std::env::current_exe().context("cannot find the opr executable")? };
    let mut cmd = Command::new(exe);
    cmd.arg0("opr").arg(role.as_str()).arg(&config);
    let supervisor = std::process::id() as i32;
    // SAFETY: only async-signal-safe calls between fork and exec. A child outlives no supervisor
    // (SIGKILL included): it gets SIGTERM and stops cleanly; checked again in case the supervisor
    // died before the prctl.
    unsafe {
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            if libc::getppid() != supervisor {
                libc::_exit(1);
            }
            Ok(())
        });
    }
    if role == Role::Actor {
        cmd.arg("--index").arg(index.to_string());
        if let Some(life) = actor_life {
            cmd.env(opr_proto::status::ACTOR_LIFE_ENV, life.to_string());
        }
    } else if resume && matches!(role, Role::Replay | Role::Learner) {
        cmd.arg("--resume");
    }
    // Small networks: one thread per process beats a thread pool fighting the other processes
    // (the learner's `run.learner_threads`, 1 unless tuned).
    cmd.env("RAYON_NUM_THREADS", threads.to_string()).env(opr_proto::status::RESTARTS_ENV, restarts.to_string()).stdin(Stdio::null()).stdout(log.try_clone()?).stderr(Stdio::piped());
    let mut child = cmd.spawn().with_context(|| format!("cannot start {name}"))?;
    let stderr = child.stderr.take().expect("stderr is piped");
    Ok((child, StderrTee::start(stderr, log)))
}

/// The tensor library's threads of a process of `role`.
fn threads_of(cfg: &RunConfig, role: Role) -> usize {
    if role == Role::Learner {
        cfg.run.learner_threads
    } else {
        1
    }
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

/// `restarts.json` in the run folder: every process of this host by name, with its restarts so far
/// (what `opr top` shows). Written whole and renamed into place, so a reader never sees half.
fn write_restarts(run_dir: &Path, procs: &[Proc]) {
    let counts: serde_json::Map<String, serde_json::Value> = procs.iter().map(|p| (p.name.clone(), serde_json::json!(p.restarts))).collect();
    let (path, tmp) = (run_dir.join("restarts.json"), run_dir.join("restarts.json.tmp"));
    if let Err(e) = std::fs::write(&tmp, serde_json::Value::Object(counts).to_string()).and_then(|()| std::fs::rename(&tmp, &path)) {
        tracing::warn!("cannot write {}: {e}", path.display());
    }
}

fn proc_name(role: Role, index: usize) -> String {
    match role {
        Role::Actor => format!("actor-{index}"),
        Role::Bridge => "bridge".to_string(),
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
            // Short: a run's end waits on this for each process in turn.
            std::thread::sleep(Duration::from_millis(2));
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
    opr_learner::checkpoint::write_atomically(&dir.join("config.toml"), cfg.to_toml().as_bytes()).with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
    Ok(dir)
}

/// Claims the run for this supervisor: the run id's host-wide lock and its folder's lock, both held
/// for the run's life, and no live process of the run id (processes started by hand). Only then
/// may a dead run's leftovers be removed. A fresh run needs a new or empty folder.
fn claim_run(cfg: &RunConfig, resume: bool) -> Result<[opr_proto::run_lock::RunLock; 2]> {
    let run_id = &cfg.run.id;
    let dir = cfg.run_dir();
    crate::owner_only(cfg);
    // A live run first (its message says so), then whether the folder may take a new one.
    let host = opr_proto::run_lock::host_lock(run_id, "run").map_err(|e| anyhow::anyhow!("{e}: an `opr up` of run id {run_id:?} (from this or another run folder) is live; stop it, or give this run another --run-id"))?;
    check_owner(&dir)?;
    let folder = opr_proto::run_lock::RunLock::acquire(&dir.join("locks/run.lock"), &format!("run {run_id:?} (opr up)"))?;
    check_folder(&dir, resume)?;
    // A process of the run; tools that only look (`opr stats`) are no owners.
    let live: Vec<_> = opr_proto::bus::live_nodes(run_id)?.into_iter().filter(|n| !n.name.starts_with("stats-")).collect();
    if !live.is_empty() {
        let who: Vec<String> = live.iter().map(ToString::to_string).collect();
        bail!(
            "run id {run_id:?} is live: {} use its shared memory (processes started by hand, or left by a killed `opr up`); stop them, or give this run another --run-id",
            who.join(", ")
        );
    }
    Ok([host, folder])
}

/// The run folder, when it exists, is a folder of this user (nothing is written into another's).
fn check_owner(dir: &Path) -> Result<()> {
    use std::os::unix::fs::MetadataExt;
    let Ok(meta) = std::fs::metadata(dir) else { return Ok(()) };
    // SAFETY: geteuid has no preconditions.
    if !meta.is_dir() || meta.uid() != unsafe { libc::geteuid() } {
        bail!("{} is not a folder of yours: choose another --run-dir", dir.display());
    }
    Ok(())
}

/// A fresh run starts in a new or empty folder of this user (a `locks/` folder left by a refused
/// start aside); a run folder that exists is continued with `--resume` only.
fn check_folder(dir: &Path, resume: bool) -> Result<()> {
    if resume {
        return Ok(());
    }
    let entries: Vec<String> = std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?.flatten().map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n != "locks").collect();
    if entries.is_empty() {
        return Ok(());
    }
    if entries.iter().any(|n| n == "config.toml") {
        bail!("{} already holds a run: continue it with `opr up --resume {}`, or start a new one in another --run-dir", dir.display(), dir.display());
    }
    bail!("{} is not empty and holds no run ({}, …): a new run needs a new or empty folder", dir.display(), entries[0])
}

/// What this host runs of a run of several hosts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum HostRole {
    /// Learner, replay server (unless `cluster.replay_host` names another host), this host's actors
    /// (and its bridge, with a cluster).
    Main,
    /// This host's actors and its bridge.
    Actors,
    /// The replay server of a run whose `cluster.replay_host` is this host, this host's actors and
    /// its bridge.
    Replay,
}

impl HostRole {
    /// What the host at `index` of `cluster.hosts` runs: the first is the main one.
    pub fn of_host(cluster: &opr_bridge::ClusterConfig, index: usize) -> Self {
        if index == 0 {
            Self::Main
        } else if index == cluster.replay_index() {
            Self::Replay
        } else {
            Self::Actors
        }
    }

    fn as_str(self) -> &'static str {
        match self {
            Self::Main => "main",
            Self::Actors => "actors",
            Self::Replay => "replay",
        }
    }
}

/// Checks that the run config and the role fit together on this build.
fn check_role(cfg: &RunConfig, role: HostRole) -> Result<()> {
    let c = &cfg.cluster;
    if !c.enabled() {
        anyhow::ensure!(role == HostRole::Main, "--role {} needs a [cluster] section listing the hosts (see README, Several hosts)", role.as_str());
        return Ok(());
    }
    anyhow::ensure!(crate::bridge::BUILT, "{}", crate::bridge::NOT_BUILT);
    let index = cfg.this_host().0;
    let expected = HostRole::of_host(c, index);
    if role != expected {
        let why = match expected {
            HostRole::Main => "the first of cluster.hosts (the main one)".to_string(),
            HostRole::Replay => "cluster.replay_host".to_string(),
            HostRole::Actors => format!("neither the first of cluster.hosts nor cluster.replay_host ({:?})", c.hosts[c.replay_index()].name),
        };
        bail!("host {:?} is {why}, so it runs --role {}", c.host, expected.as_str());
    }
    Ok(())
}

/// A value of this start's own (the OS-seeded keys of a std hasher, and the time).
fn start_value() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()));
    h.finish()
}

/// Runs this host's part of the run until the learner finishes (main) or the actors stop (actor
/// host), or `stop` is set. Returns the summary JSON.
pub fn up(cfg: &RunConfig, role: HostRole, stop: &AtomicBool, progress: bool, resume: bool) -> Result<serde_json::Value> {
    check_role(cfg, role)?;
    let _locks = claim_run(cfg, resume)?;
    let run_dir = prepare_run_dir(cfg)?;
    let run_id = cfg.run.id.clone();
    // Files of a dead earlier run with this id (a killed supervisor) would confuse the new one; but
    // not while a looking tool (`opr stats --watch`) holds some of them open: then the processes'
    // own cleanup of dead nodes takes care of what the dead run left.
    opr_proto::bus::remove_run_files_if_unused(&run_id);
    let actor_procs = cfg.actor_procs();
    let replay_here = cfg.this_host().0 == cfg.cluster.replay_index();
    if resume && !cfg.replay.persist && replay_here {
        eprintln!("opr: warning: replay.persist = false in this run's config: the replay server resumes empty (a resumed curriculum has no stored episodes of earlier targets)");
    }
    let here = match cfg.cluster.enabled() {
        true => format!("host {} (--role {}): {} of {} agents", cfg.cluster.host, role.as_str(), cfg.this_host().2, cfg.cluster.total_agents()),
        false => format!("{} agents", cfg.run.agents),
    };
    eprintln!("opr: run {run_id}: {here} of {} in {actor_procs} actor process(es), run folder {}", cfg.run.world, run_dir.display());

    // Actors of a resumed run, or of any host but the main one (which may be joining again), begin
    // a later life: other episodes than the run's first start, numbered apart.
    let actor_life = (resume || role != HostRole::Main).then(start_value);
    let mut procs = Supervised(Vec::new());
    let start = |procs: &mut Supervised, role, index| -> Result<()> {
        let (child, stderr) = spawn(&run_dir, role, index, resume, 0, threads_of(cfg, role), actor_life)?;
        procs.push(Proc { name: proc_name(role, index), role, index, child, stderr, restarts: 0, peak_rss_kb: 0, started: Instant::now(), silent_reported: false, killed_because: None });
        Ok(())
    };
    if replay_here {
        start(&mut procs, Role::Replay, 0)?;
    }
    // The main host of a cluster starts its learner once the other hosts joined ([`HostsAwaited`]).
    let mut awaited = HostsAwaited::new(cfg, role);
    let mut main_host = MainHostWatch::new(cfg, role);
    let bus = Bus::open(&run_id, "supervisor")?;
    let status_sub = bus.status_subscriber()?;
    let this_host = cfg.this_host().0 as u32;
    let mut latest: HashMap<(u32, u32), ProcessStatus> = HashMap::new();
    let mut heard: HashMap<u32, Instant> = HashMap::new();
    if role == HostRole::Main && awaited.is_none() {
        if replay_here {
            let mut heard_replay = || {
                take_statuses(&status_sub, this_host, &mut latest, &mut heard);
                latest.get(&(Role::Replay as u32, 0)).map(|s| s.pid)
            };
            await_replay_ready(&mut heard_replay, &mut procs[0], stop);
        }
        start(&mut procs, Role::Learner, 0)?;
    }
    for i in 0..actor_procs {
        start(&mut procs, Role::Actor, cfg.actor_index(i))?;
    }
    if cfg.cluster.enabled() {
        start(&mut procs, Role::Bridge, 0)?;
    }

    // The replay server's own host ends its part on the learner's Stop (its bridge carries it).
    let control_sub = if role == HostRole::Replay { Some(bus.control_subscriber()?) } else { None };
    let cur = &cfg.learner.curriculum;
    let budget = if cur.enabled() { cur.steps_per_target * cur.targets.len() as u64 } else { cfg.learner.max_env_steps };
    let bar = ProgressBar::with_draw_target(Some(budget), if progress { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    bar.set_style(ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {human_pos}/{human_len} steps  {msg}").expect("template").progress_chars("=> "));
    let plain_progress = progress && !std::io::stderr().is_terminal();
    let (t0, mut last_line, mut last_rss) = (Instant::now(), Instant::now(), Instant::now());
    let mut outcome: Result<()> = Ok(());
    let mut total_restarts = 0u32;
    write_restarts(&run_dir, &procs);

    'run: while !stop.load(Ordering::Relaxed) {
        take_statuses(&status_sub, this_host, &mut latest, &mut heard);
        while let Some(Ok(Some(c))) = control_sub.as_ref().map(|c| c.receive()) {
            if c.payload().validate(usize::MAX).is_ok_and(|p| p == opr_proto::control::Phase::Stop) {
                break 'run;
            }
        }
        if let Some(a) = &mut awaited {
            if a.over(latest.get(&(Role::Bridge as u32, 0)), &bar) {
                awaited = None;
                if let Err(e) = start(&mut procs, Role::Learner, 0) {
                    outcome = Err(e.context("starting the learner"));
                    break 'run;
                }
                write_restarts(&run_dir, &procs);
            }
        }
        if let Some(w) = &mut main_host {
            w.check(latest.get(&(Role::Bridge as u32, 0)), &bar);
        }
        let learner = latest.get(&(Role::Learner as u32, 0)).copied();
        // (The replay server's status, when it runs on another host, stays there.)
        let replay_size = match latest.get(&(Role::Replay as u32, 0)) {
            _ if !replay_here => format!("on host {}", cfg.cluster.hosts[cfg.cluster.replay_index()].name),
            s => format!("{} eps", s.map_or(0, |s| s.episodes)),
        };
        if let Some(l) = learner {
            bar.set_position(l.env_steps);
            let msg = format!("{:.0} frames/s  return {:.1}  lag {:.2}  replay {replay_size}  restarts {total_restarts}", l.frames_per_s, l.mean_return, l.policy_lag);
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
            // An actor exits cleanly only when told to stop (the learner's Stop, or a signal): it is
            // done, not crashed. On the main host the learner's end follows (it writes its last
            // checkpoint and summary after its Stop, so its actors may go first); an actor host is
            // done once all its actors stopped.
            if p.role == Role::Actor && status.success() {
                if role == HostRole::Actors && procs.iter_mut().filter(|q| q.role == Role::Actor).all(|q| matches!(q.child.try_wait(), Ok(Some(s)) if s.success())) {
                    break 'run;
                }
                continue;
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
            if p.role == Role::Replay && !cfg.replay.persist {
                bar.suspend(|| eprintln!("opr: replay.persist = false: the restarted replay server starts empty (its stored episodes are lost)"));
            }
            let delay = Duration::from_millis(100 * (1 << p.restarts.min(5)));
            bar.suspend(|| eprintln!("opr: {} exited ({why}); restarting in {delay:?} (restart #{})", p.name, p.restarts + 1));
            std::thread::sleep(delay);
            // The replay server and the learner come back from their log and checkpoint.
            match spawn(&run_dir, p.role, p.index, p.role != Role::Actor, p.restarts + 1, threads_of(cfg, p.role), actor_life) {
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
            write_restarts(&run_dir, &procs);
        }
        // 10 ms: the run's end is noticed at most this late (a short run's wall clock is mostly
        // its start and end); a pass costs microseconds.
        std::thread::sleep(Duration::from_millis(10));
    }
    bar.finish_and_clear();
    terminate(&mut procs, Duration::from_secs(5));
    // The last statuses the processes sent as they stopped (an actor's final steps, say).
    take_statuses(&status_sub, this_host, &mut latest, &mut heard);
    drop(status_sub);
    drop(bus);
    // Not unconditionally: a process of the run started by hand may still use them.
    let removed = opr_proto::bus::remove_run_files_if_unused(&run_id);
    tracing::debug!("removed {removed} shared-memory files of run {run_id}");
    outcome?;
    if awaited.is_some() {
        bail!("stopped while waiting for the other hosts to join, before the learner started: nothing was trained");
    }
    if role != HostRole::Main {
        let steps: u64 = latest.values().filter(|s| s.role == Role::Actor as u32).map(|s| s.env_steps).sum();
        let mut summary = serde_json::json!({"run_id": run_id, "host": cfg.cluster.host, "role": role.as_str(), "env_steps": steps, "restarts": total_restarts, "actor_procs": actor_procs, "run_dir": run_dir.display().to_string()});
        if let Some(r) = latest.get(&(Role::Replay as u32, 0)) {
            summary["replay_stored_episodes"] = serde_json::json!(r.episodes);
            summary["replay_inserts"] = serde_json::json!(r.updates);
        }
        opr_learner::checkpoint::write_atomically(&run_dir.join("summary.json"), serde_json::to_string_pretty(&summary)?.as_bytes())?;
        return Ok(summary);
    }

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
    name_hosts(&mut summary["policy_lag_by_host"], cfg);
    match crate::plot::run_curves(&run_dir) {
        Ok(path) => summary["curves"] = serde_json::json!(path.display().to_string()),
        Err(e) => tracing::warn!("no curves.png: {e:#}"),
    }
    opr_learner::checkpoint::write_atomically(&summary_path, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    if stop.load(Ordering::Relaxed) {
        bail!("stopped by Ctrl-C; partial summary in {}", summary_path.display());
    }
    Ok(summary)
}

/// The learner's per-host figures are keyed by host index: key them by the hosts' names (`main`
/// on a single host).
/// How long the learner's start waits for the replay server to be ready.
const REPLAY_READY_WAIT: Duration = Duration::from_secs(30);

/// Waits until the replay server (`replay`, just started) is ready: its first status heard
/// (`heard_replay`: the pid of the newest replay status), which it sends once it has subscribed to
/// finished episodes and opened its log. The learner, started next, is what sets the actors going
/// (they wait for its first params), and the topic keeps no history: a short run started at once
/// could end with its episodes sent to no one, or with a replay server stopped before it served.
/// A replay server that exits first is left to the supervisor's loop (restart, or its cause).
fn await_replay_ready(heard_replay: &mut impl FnMut() -> Option<u32>, replay: &mut Proc, stop: &AtomicBool) {
    let (t0, pid) = (Instant::now(), replay.child.id());
    while heard_replay() != Some(pid) {
        if stop.load(Ordering::Relaxed) || !matches!(replay.child.try_wait(), Ok(None)) {
            return;
        }
        if t0.elapsed() >= REPLAY_READY_WAIT {
            eprintln!("opr: warning: the replay server is not ready {} s after its start; starting the learner anyway (episodes sent before it subscribes are lost)", REPLAY_READY_WAIT.as_secs());
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn name_hosts(by_index: &mut serde_json::Value, cfg: &RunConfig) {
    let Some(map) = by_index.as_object() else { return };
    let name = |i: &str| -> String {
        let i: usize = i.parse().unwrap_or(usize::MAX);
        cfg.cluster.hosts.get(i).map_or_else(|| if i == 0 { "main".to_string() } else { format!("host{i}") }, |h| h.name.clone())
    };
    *by_index = serde_json::Value::Object(map.iter().map(|(k, v)| (name(k), v.clone())).collect());
}

/// The main host's wait for the other hosts of its cluster before its learner starts: until the
/// bridge's status shows each of them joined, or `cluster.wait_for_hosts_s` went by.
struct HostsAwaited<'a> {
    cluster: &'a opr_bridge::ClusterConfig,
    since: Instant,
    said: Instant,
}

impl<'a> HostsAwaited<'a> {
    /// None where nothing is awaited: no cluster, not the main host, or no wait configured.
    fn new(cfg: &'a RunConfig, role: HostRole) -> Option<Self> {
        let c = &cfg.cluster;
        (c.enabled() && role == HostRole::Main && c.hosts.len() > 1 && c.wait_for_hosts_s > 0).then(|| Self { cluster: c, since: Instant::now(), said: Instant::now() })
    }

    /// Whether the wait is over, saying every 5 s which hosts it still waits for.
    fn over(&mut self, bridge: Option<&ProcessStatus>, bar: &ProgressBar) -> bool {
        let absent = bridge.map_or_else(|| self.cluster.hosts.iter().skip(1).map(|h| h.name.as_str()).collect(), |b| self.cluster.absent_hosts(&b.host_joins, &b.host_leaves));
        let waited = self.since.elapsed();
        if absent.is_empty() {
            tracing::info!("every host joined after {:.1} s; the learner starts", waited.as_secs_f64());
            return true;
        }
        let list = absent.join(", ");
        if waited >= Duration::from_secs(self.cluster.wait_for_hosts_s) {
            bar.suspend(|| eprintln!("opr: host(s) {list} did not join within cluster.wait_for_hosts_s = {} s; the learner starts without them (they join when they come)", self.cluster.wait_for_hosts_s));
            return true;
        }
        if self.said.elapsed() >= Duration::from_secs(5) {
            bar.suspend(|| eprintln!("opr: waiting for host(s) {list} to join ({:.0} s of cluster.wait_for_hosts_s = {} s); start each with `opr up CONFIG --host NAME --role … --connect …`", waited.as_secs_f64(), self.cluster.wait_for_hosts_s));
            self.said = Instant::now();
        }
        false
    }
}

/// On a host other than the main one: says, after 10 s and then every 30 s, that the main host
/// is not present, so an operator whose `opr up` seems to do nothing (the run ended, or a wrong
/// `--connect`) learns why its actors wait.
struct MainHostWatch<'a> {
    cluster: &'a opr_bridge::ClusterConfig,
    absent_since: Option<Instant>,
    said: Option<Instant>,
}

impl<'a> MainHostWatch<'a> {
    fn new(cfg: &'a RunConfig, role: HostRole) -> Option<Self> {
        (cfg.cluster.enabled() && role != HostRole::Main).then(|| Self { cluster: &cfg.cluster, absent_since: None, said: None })
    }

    fn check(&mut self, bridge: Option<&ProcessStatus>, bar: &ProgressBar) {
        let main = self.cluster.hosts[0].name.as_str();
        let present = bridge.is_some_and(|b| !self.cluster.absent_hosts(&b.host_joins, &b.host_leaves).contains(&main));
        if present {
            self.absent_since = None;
            return;
        }
        let since = *self.absent_since.get_or_insert_with(Instant::now);
        if since.elapsed() >= Duration::from_secs(10) && self.said.is_none_or(|t| t.elapsed() >= Duration::from_secs(30)) {
            bar.suspend(|| eprintln!("opr: the main host {main} has not been present for {:.0} s (no zenoh liveliness token of its bridge): this host's actors wait for it; check that its `opr up --role main` runs (a run that ended does not come back) and that --connect names its cluster.listen endpoint", since.elapsed().as_secs_f64()));
            self.said = Some(Instant::now());
        }
    }
}

/// Notes every status that arrived from this host's processes: the latest per process, and when
/// each pid was last heard. Statuses of other hosts' processes (carried here by the bridge, to the
/// replay server) are not ours to watch.
fn take_statuses(sub: &iceoryx2::port::subscriber::Subscriber<opr_proto::bus::Ipc, ProcessStatus, ()>, this_host: u32, latest: &mut HashMap<(u32, u32), ProcessStatus>, heard: &mut HashMap<u32, Instant>) {
    while let Ok(Some(s)) = sub.receive() {
        if s.validate().is_ok() && s.host == this_host {
            latest.insert((s.role, s.index), *s);
            heard.insert(s.pid, Instant::now());
        }
    }
}
