//! Any gymnasium environment as a world: `gym:<id>` in a run config. The environments run in a
//! Python worker (`python/opr_gym`, started by the actor that steps them); each step of all of an
//! actor's agents is one request over iceoryx2 shared memory ([`opr_proto::gym`]), so the actor keeps
//! its batched inference and the worker steps its environments in one loop.

use crate::world::{EpisodeInfo, StepOutcome, WorldError, WorldSpec, Worlds};
use opr_proto::bus::{Bus, GymClient, Ipc};
use opr_proto::gym::{self, Op};
use opr_proto::traj::ObsDtype;
use opr_proto::ObsSpec;
use std::io::BufRead;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const MAX_ID: usize = 64;

/// A gymnasium environment id and what its observations and actions look like (asked of Python
/// once, when the name is first parsed; a run folder's config holds the resolved name).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct GymParams {
    id: [u8; MAX_ID],
    id_len: u8,
    pub obs_len: u32,
    pub num_actions: u32,
    /// The environment's own step limit (its TimeLimit; 0: none).
    pub max_steps: u32,
}

impl std::fmt::Debug for GymParams {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GymParams({self})")
    }
}

impl std::fmt::Display for GymParams {
    /// `<id>:obs=<n>:actions=<k>:steps=<s>`, what [`GymParams::parse`] reads back without Python.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:obs={}:actions={}:steps={}", self.id(), self.obs_len, self.num_actions, self.max_steps)
    }
}

/// The Python that runs the worker: `OPR_PYTHON`, else `python3` on the PATH.
pub fn python() -> String {
    std::env::var("OPR_PYTHON").ok().filter(|p| !p.is_empty()).unwrap_or_else(|| "python3".into())
}

const INSTALL: &str = "install the worker with `pip install ./python` (the opr-gym package: iceoryx2, gymnasium) and set OPR_PYTHON to that Python if it is not python3";

impl GymParams {
    pub fn id(&self) -> &str {
        std::str::from_utf8(&self.id[..self.id_len as usize]).expect("ids are ASCII")
    }

    /// `<id>` (asks Python for the spec) or `<id>:obs=<n>:actions=<k>:steps=<s>`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let mut parts = text.split(':');
        let id = parts.next().unwrap_or_default();
        if id.is_empty() || id.len() > MAX_ID || !id.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_./".contains(&b)) {
            return Err(format!("gym:{id}: an environment id is 1 to {MAX_ID} letters, digits and - _ . /"));
        }
        let mut p = Self { id: [0; MAX_ID], id_len: id.len() as u8, obs_len: 0, num_actions: 0, max_steps: 0 };
        p.id[..id.len()].copy_from_slice(id.as_bytes());
        let rest: Vec<&str> = parts.collect();
        if rest.is_empty() {
            return p.resolved();
        }
        for part in rest {
            let value = |v: &str| v.parse::<u32>().map_err(|_| format!("gym:{text}: {part:?} is not a number"));
            match part.split_once('=') {
                Some(("obs", v)) => p.obs_len = value(v)?,
                Some(("actions", v)) => p.num_actions = value(v)?,
                Some(("steps", v)) => p.max_steps = value(v)?,
                _ => return Err(format!("gym:{text}: unknown part {part:?} (obs=, actions=, steps=)")),
            }
        }
        p.checked()
    }

    fn checked(self) -> Result<Self, String> {
        if self.obs_len == 0 || self.obs_len > 1 << 20 {
            return Err(format!("gym:{}: {} observation values (1 to 2^20)", self.id(), self.obs_len));
        }
        if !(1..=opr_proto::MAX_ACTIONS as u32).contains(&self.num_actions) {
            return Err(format!("gym:{}: {} actions; OPR's policies take 1 to {}", self.id(), self.num_actions, opr_proto::MAX_ACTIONS));
        }
        Ok(self)
    }

    /// Asks Python (`python -m opr_gym spec ID`) what the environment looks like.
    fn resolved(mut self) -> Result<Self, String> {
        let out = Command::new(python()).args(["-m", "opr_gym", "spec", self.id()]).stdin(Stdio::null()).output().map_err(|e| format!("gym:{}: could not run {}: {e}; {INSTALL}", self.id(), python()))?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            let hint = if err.contains("No module named") { format!("; {INSTALL}") } else { String::new() };
            return Err(format!("{}{hint}", err.trim().lines().last().unwrap_or("the spec command failed")));
        }
        let stdout = String::from_utf8_lossy(&out.stdout);
        let last = stdout.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or_default();
        let v: serde_json::Value = serde_json::from_str(last).map_err(|e| format!("gym:{}: the spec command printed no JSON ({e}): {stdout}", self.id()))?;
        let id = self.id().to_string();
        let field = |k: &str| v[k].as_u64().and_then(|n| u32::try_from(n).ok()).ok_or_else(|| format!("gym:{id}: the spec has no {k}"));
        self.obs_len = field("obs_len")?;
        self.num_actions = field("num_actions")?;
        self.max_steps = field("max_steps")?;
        self.checked()
    }

    pub fn spec(&self) -> WorldSpec {
        let obs = ObsSpec { obs_len: self.obs_len as usize, obs_dtype: ObsDtype::F32, num_actions: self.num_actions as usize, num_targets: 1, camera_cols: 0, camera_rows: 0, camera_classes: 0, prev_action: false, target_in_obs: false };
        WorldSpec { obs, max_steps: if self.max_steps == 0 { usize::MAX } else { self.max_steps as usize } }
    }
}

/// A process's agents' environments, in the Python worker this started (it dies with the actor:
/// the worker's parent-death signal; and the worker is killed when this is dropped).
pub struct GymWorlds {
    params: GymParams,
    spec: WorldSpec,
    worker: Child,
    /// The namespace's ports and node; taken in `drop` so its files can be removed after them.
    ports: Option<Ports>,
    private: String,
    /// What each agent acts on next (a new episode's first observation once one ended).
    obs: Vec<f32>,
    /// Where each agent's last step ended.
    final_obs: Vec<f32>,
    /// Agents whose episode ended in the last step: the worker reset them with this seed already.
    auto_reset: Vec<Option<u64>>,
    steps: Vec<usize>,
    success: Vec<bool>,
    limit: usize,
    request: Vec<u8>,
    seeds: Vec<u64>,
    values: Vec<u32>,
}

struct Ports {
    client: GymClient,
    wake_worker: iceoryx2::port::notifier::Notifier<Ipc>,
    wake_actor: iceoryx2::port::listener::Listener<Ipc>,
    // Last: the node outlives its ports.
    _bus: Bus,
}

/// A private namespace's id: `gym-<actor pid>-<n>`.
fn private_id(pid: u32, n: u32) -> String {
    format!("gym-{pid}-{n}")
}

/// Removes the files of gym namespaces whose actor is dead (killed before it could clean up).
fn sweep_dead_namespaces() {
    let prefix = opr_proto::bus::run_prefix("gym-");
    let prefix = prefix.trim_end_matches('_');
    let Ok(entries) = std::fs::read_dir("/dev/shm") else { return };
    let mut dead = std::collections::BTreeSet::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let Some(rest) = name.strip_prefix(prefix) else { continue };
        let mut parts = rest.splitn(3, ['-', '_']);
        let (Some(pid), Some(n)) = (parts.next().and_then(|p| p.parse::<u32>().ok()), parts.next().and_then(|n| n.parse::<u32>().ok())) else { continue };
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            dead.insert(private_id(pid, n));
        }
    }
    for id in dead {
        opr_proto::bus::remove_run_files(&id);
    }
}

static WORKERS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);

/// How long a worker may take to answer a step (a slow environment; a hung worker is an error).
const REPLY_TIMEOUT: Duration = Duration::from_secs(60);

impl GymWorlds {
    /// Starts a worker with `n` environments, in an iceoryx2 namespace of this process's own.
    pub fn start(params: GymParams, n: usize) -> Result<Self, WorldError> {
        let err = |what: &str, e: &dyn std::fmt::Display| WorldError(format!("gym:{}: {what}: {e}", params.id()));
        sweep_dead_namespaces();
        let private = private_id(std::process::id(), WORKERS.fetch_add(1, std::sync::atomic::Ordering::Relaxed));
        let bus = Bus::open(&private, "actor").map_err(|e| err("shared memory", &e))?;
        let (client, wake_worker, wake_actor) = bus.gym_client().map_err(|e| err("shared memory", &e))?;
        let mut cmd = Command::new(python());
        let parent = std::process::id().to_string();
        cmd.args(["-m", "opr_gym", "worker", "--env", params.id(), "--envs", &n.to_string(), "--prefix", &opr_proto::bus::run_prefix(&private), "--service", opr_proto::bus::topic::GYM, "--parent", &parent]);
        cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::inherit());
        #[cfg(target_os = "linux")]
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let mut worker = cmd.spawn().map_err(|e| err(&format!("could not start {}", python()), &format!("{e}; {INSTALL}")))?;
        let ports = Ports { client, wake_worker, wake_actor, _bus: bus };
        if let Err(e) = wait_ready(&mut worker, params.obs_len) {
            stop_worker(&mut worker, Some(ports), &private);
            return Err(err("the worker did not start", &e));
        }
        tracing::info!("gym:{}: worker pid {} steps {n} environments", params.id(), worker.id());
        let o = params.obs_len as usize;
        let spec = params.spec();
        Ok(Self {
            params,
            spec,
            worker,
            ports: Some(ports),
            private,
            obs: vec![0.0; n * o],
            final_obs: vec![0.0; n * o],
            auto_reset: vec![None; n],
            steps: vec![0; n],
            success: vec![false; n],
            limit: spec.max_steps,
            request: Vec::new(),
            seeds: Vec::new(),
            values: Vec::new(),
        })
    }

    /// The worker's process id (tests kill it).
    pub fn worker_pid(&self) -> u32 {
        self.worker.id()
    }

    /// Sends the request in `self.seeds`/`self.values` and hands the checked reply to `read`.
    fn round_trip(&mut self, op: Op, read: &mut dyn FnMut(&gym::Reply)) -> Result<(), WorldError> {
        let id = self.params.id().to_string();
        let fail = |what: String| WorldError(format!("gym:{id}: {what}"));
        self.request.resize(gym::request_len(self.seeds.len()), 0);
        gym::write_request(&mut self.request, op, &self.seeds, &self.values);
        let ports = self.ports.as_ref().expect("ports are taken only in drop");
        let loan = ports.client.loan_slice_uninit(self.request.len()).map_err(|e| fail(format!("loan: {e:?}")))?;
        let pending = loan.write_from_slice(&self.request).send().map_err(|e| fail(format!("send: {e:?}")))?;
        let _ = ports.wake_worker.notify();
        let t0 = Instant::now();
        loop {
            if let Some(reply) = pending.receive().map_err(|e| fail(format!("receive: {e:?}")))? {
                let r = gym::parse_reply(reply.payload(), op, self.seeds.len(), self.params.obs_len as usize).map_err(|e| fail(e.to_string()))?;
                read(&r);
                return Ok(());
            }
            if let Ok(Some(status)) = self.worker.try_wait() {
                return Err(fail(format!("the worker (pid {}) exited ({status}); see the log above for its error", self.worker.id())));
            }
            if t0.elapsed() > REPLY_TIMEOUT {
                return Err(fail(format!("no reply from the worker (pid {}) in {} s", self.worker.id(), REPLY_TIMEOUT.as_secs())));
            }
            opr_proto::bus::wait_for(&ports.wake_actor, Duration::from_millis(50));
        }
    }
}

/// How long a worker may take to make its environments (under the supervisor's hang limit).
const READY_TIMEOUT: Duration = Duration::from_secs(45);

/// Waits for the worker's "ready <obs_len>" line (it has made its environments and opened the
/// services). Its stdout is read to the end on a thread of its own, so the pipe stays open;
/// any other line there is passed on to stderr (the worker sends everything else to stderr).
fn wait_ready(worker: &mut Child, obs_len: u32) -> Result<(), String> {
    let stdout = worker.stdout.take().ok_or("no stdout")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            match line.trim().strip_prefix("ready ") {
                Some(n) => {
                    let _ = tx.send(n.to_string());
                }
                None => eprintln!("{line}"),
            }
        }
    });
    let t0 = Instant::now();
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(n) if n.parse() == Ok(obs_len) => return Ok(()),
            Ok(n) => return Err(format!("its environment has {n} observation values, the run's spec says {obs_len}")),
            Err(_) => {}
        }
        if let Ok(Some(status)) = worker.try_wait() {
            return Err(format!("it exited ({status}) before it was ready; its error is in the log above"));
        }
        if t0.elapsed() > READY_TIMEOUT {
            return Err(format!("no ready line in {} s", READY_TIMEOUT.as_secs()));
        }
    }
}

/// Stops the worker, then removes the private namespace's files once nothing holds them.
fn stop_worker(worker: &mut Child, ports: Option<Ports>, private: &str) {
    let _ = worker.kill();
    let _ = worker.wait();
    drop(ports);
    opr_proto::bus::remove_run_files(private);
}

impl Drop for GymWorlds {
    fn drop(&mut self) {
        stop_worker(&mut self.worker, self.ports.take(), &self.private);
    }
}

impl Worlds for GymWorlds {
    fn spec(&self) -> WorldSpec {
        self.spec
    }

    fn len(&self) -> usize {
        self.auto_reset.len()
    }

    fn reset(&mut self, a: usize, seed: u64, _target: u32) -> Result<(), WorldError> {
        self.steps[a] = 0;
        self.success[a] = false;
        if self.auto_reset[a].take() == Some(seed) {
            return Ok(());
        }
        self.seeds.clear();
        self.seeds.push(seed);
        self.values.clear();
        self.values.push(a as u32);
        let o = self.params.obs_len as usize;
        let mut into = vec![0.0f32; o];
        self.round_trip(Op::Reset, &mut |r| gym::read_f32s(r.obs, &mut into))?;
        self.obs[a * o..(a + 1) * o].copy_from_slice(&into);
        Ok(())
    }

    fn step_all(&mut self, actions: &[u8], reset_seeds: &[u64], out: &mut [StepOutcome]) -> Result<(), WorldError> {
        self.seeds.clear();
        self.seeds.extend_from_slice(reset_seeds);
        self.values.clear();
        self.values.extend(actions.iter().map(|&a| a as u32));
        let (mut obs, mut final_obs) = (std::mem::take(&mut self.obs), std::mem::take(&mut self.final_obs));
        let mut flags = vec![0u8; actions.len()];
        let result = self.round_trip(Op::Step, &mut |r| {
            gym::read_f32s(r.obs, &mut obs);
            gym::read_f32s(r.final_obs, &mut final_obs);
            for ((o, c), &f) in out.iter_mut().zip(r.rewards.chunks_exact(4)).zip(r.flags) {
                *o = StepOutcome { reward: f32::from_le_bytes(c.try_into().expect("4 bytes")), terminal: f & gym::TERMINATED != 0, truncated: f & gym::TRUNCATED != 0 };
            }
            flags.copy_from_slice(r.flags);
        });
        (self.obs, self.final_obs) = (obs, final_obs);
        result?;
        for (a, o) in out.iter_mut().enumerate() {
            self.steps[a] += 1;
            if o.ended() {
                self.auto_reset[a] = Some(reset_seeds[a]);
                self.success[a] = flags[a] & gym::SUCCESS != 0;
            } else if self.steps[a] >= self.limit {
                // Our limit (an evaluation's) before the environment's own: the next reset is explicit.
                o.truncated = true;
            }
        }
        Ok(())
    }

    fn observe(&self, a: usize, out: &mut [u8]) {
        let o = self.params.obs_len as usize;
        let from = if self.auto_reset[a].is_some() { &self.final_obs } else { &self.obs };
        out.copy_from_slice(bytemuck::cast_slice(&from[a * o..(a + 1) * o]));
    }

    fn episode_info(&self, a: usize) -> EpisodeInfo {
        EpisodeInfo { success: self.success[a], path_length: self.steps[a] as f32, shortest_path: None, shortest_steps: None, end_distance: None, end_speed: None }
    }

    fn set_episode_limit(&mut self, steps: usize) {
        self.limit = steps.min(self.spec.max_steps);
    }
}
