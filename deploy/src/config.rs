//! Run configs: `deploy/<name>.toml`, parsed in two stages — raw TOML (what the user wrote, with
//! `--set key=value` overrides applied) → a validated [`RunConfig`]. Unknown keys and bad values are
//! errors that name the file and the key.

use anyhow::{bail, Context, Result};
use opr_actor::worker::ActorConfig;
use opr_learner::worker::LearnerConfig;
use opr_replay::server::ReplayConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Actor processes one host can run (their run-wide indices are host × this + local).
pub const MAX_PER_HOST: usize = opr_bridge::config::MAX_ACTOR_PROCS_PER_HOST;

/// The most agents of one run (agent ids index fixed tables; 4096 is 128 × A3C's 32).
pub const MAX_AGENTS: usize = 4096;

/// The `[run]` section.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Run id: namespaces shared memory and names the run folder. `opr up` makes one when empty.
    pub id: String,
    /// Folder that holds run folders (`<runs_dir>/<id>/`).
    pub runs_dir: PathBuf,
    /// The run folder itself, when the user named one (`opr up --run-dir`); empty: `<runs_dir>/<id>`.
    pub dir: PathBuf,
    pub seed: u64,
    /// The simulator: `cartpole`, `pointgoal[:shaping=…][:progress=…][:points=…][:rings=…][:spacing=…]`,
    /// `objnav[:<scene>|<first>-<last>][:random][:anytarget][:reach=<m>]`, `recall[:<delay>]`,
    /// `gym:<id>` ([`opr_actor::world::WorldName`]; parsed when the config is read).
    pub world: opr_actor::world::WorldName,
    /// Agents in all (A3C: 32).
    pub agents: usize,
    /// Actor processes the agents are packed into; 0 = one per core.
    pub actor_procs: usize,
    /// Threads of the learner's tensor library (the other processes run one each).
    pub learner_threads: usize,
    /// Restarts of one process (any role: actor, learner, replay server) before the run gives up.
    pub max_restarts: u32,
    /// The supervisor reports a process that has sent no heartbeat (status) for this long.
    pub heartbeat_warn_s: f64,
    /// ... and kills and restarts it after this long (0: report only, never restart).
    pub hang_restart_s: f64,
    /// The run folder and every file in it readable by its owner only (mode 0700 / 0600).
    pub owner_only: bool,
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            id: String::new(),
            runs_dir: PathBuf::from("runs"),
            dir: PathBuf::new(),
            seed: 1,
            world: opr_actor::world::WorldName::CartPole,
            agents: 32,
            actor_procs: 0,
            learner_threads: 1,
            max_restarts: 20,
            heartbeat_warn_s: 5.0,
            hang_restart_s: 60.0,
            owner_only: true,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub run: RunSection,
    pub actor: ActorConfig,
    pub learner: LearnerConfig,
    pub replay: ReplayConfig,
    /// Several hosts (see opr-bridge); empty: one host, no socket opened.
    pub cluster: opr_bridge::ClusterConfig,
}

/// Parses `key=value` (value as a TOML literal; a bare word is taken as a string).
fn parse_override(s: &str) -> Result<(Vec<String>, toml::Value)> {
    let (key, value) = s.split_once('=').with_context(|| format!("--set {s:?}: expected key=value, e.g. --set learner.max_env_steps=100000"))?;
    let path: Vec<String> = key.trim().split('.').map(str::to_string).collect();
    if path.iter().any(String::is_empty) {
        bail!("--set {s:?}: empty key segment");
    }
    let value = value.trim();
    let parsed = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    Ok((path, parsed))
}

fn apply_override(root: &mut toml::Table, path: &[String], value: toml::Value) -> Result<()> {
    let mut table = root;
    for seg in &path[..path.len() - 1] {
        table = table
            .entry(seg.clone())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .with_context(|| format!("--set {}: {seg} is not a table", path.join(".")))?;
    }
    table.insert(path[path.len() - 1].clone(), value);
    Ok(())
}

impl RunConfig {
    /// Loads `file` (or the defaults when `None`), applies `overrides`, validates.
    pub fn load(file: Option<&Path>, overrides: &[String]) -> Result<Self> {
        let (mut raw, origin) = match file {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("cannot read config {}", p.display()))?;
                let raw: toml::Table = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
                (raw, p.display().to_string())
            }
            None => (toml::Table::new(), "built-in defaults".to_string()),
        };
        for o in overrides {
            let (path, value) = parse_override(o)?;
            apply_override(&mut raw, &path, value)?;
        }
        let text = toml::to_string(&raw).expect("a toml table serialises");
        let de = toml::Deserializer::parse(&text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        let cfg: RunConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            anyhow::anyhow!("{origin}: key `{key}`: {}", e.inner().message().trim())
        })?;
        let mut cfg = cfg;
        cfg.resolve();
        cfg.validate().with_context(|| format!("{origin}: invalid value"))?;
        Ok(cfg)
    }

    /// Values derived from others, fixed once so every process of the run reads the same.
    fn resolve(&mut self) {
        if self.cluster.enabled() {
            self.run.agents = self.cluster.total_agents();
        }
        if self.learner.rollouts_per_update == 0 {
            self.learner.rollouts_per_update = self.run.agents;
        }
    }

    fn validate(&self) -> Result<()> {
        self.cluster.validate().map_err(|e| anyhow::anyhow!(e))?;
        if self.cluster.hosts.len() > opr_proto::control::MAX_ACTOR_PROCS / MAX_PER_HOST {
            bail!("key `cluster.hosts`: at most {} hosts", opr_proto::control::MAX_ACTOR_PROCS / MAX_PER_HOST);
        }
        let r = &self.run;
        if r.agents == 0 {
            bail!("key `run.agents`: must be at least 1");
        }
        if !r.id.is_empty() && !r.id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') {
            bail!("key `run.id`: {:?} may hold only letters, digits, '-' and '_'", r.id);
        }
        if r.agents > MAX_AGENTS {
            bail!("key `run.agents`: {} is more than {MAX_AGENTS}", r.agents);
        }
        if !(1..=64).contains(&r.learner_threads) {
            bail!("key `run.learner_threads`: {} (1 to 64)", r.learner_threads);
        }
        if r.actor_procs > MAX_PER_HOST {
            bail!("key `run.actor_procs`: {} is more than {MAX_PER_HOST} per host", r.actor_procs);
        }
        if !(r.heartbeat_warn_s >= 1.0) {
            bail!("key `run.heartbeat_warn_s`: {} s is shorter than the 1 s between two heartbeats", r.heartbeat_warn_s);
        }
        for (key, v) in [("run.heartbeat_warn_s", r.heartbeat_warn_s), ("run.hang_restart_s", r.hang_restart_s)] {
            if !v.is_finite() || v < 0.0 {
                bail!("key `{key}`: {v} is not a number of seconds ≥ 0");
            }
        }
        if r.hang_restart_s > 0.0 && r.hang_restart_s < 1.0 {
            bail!("key `run.hang_restart_s`: {} s is shorter than the 1 s between two heartbeats (0 turns restarts off)", r.hang_restart_s);
        }
        self.actor.validate().map_err(|e| anyhow::anyhow!(e))?;
        self.learner.validate_for_world(r.world.spec().num_targets).map_err(|e| anyhow::anyhow!(e))?;
        if r.world.spec().target_in_obs && self.learner.curriculum.enabled() {
            bail!("key `learner.curriculum.targets`: world {} draws its own target every episode (`:anytarget`), so a curriculum's targets would not be the ones trained on; drop `:anytarget` or the curriculum", r.world);
        }
        self.replay.validate().map_err(|e| anyhow::anyhow!(e))?;
        // Each actor process holds at most max_inflight chunks of its agents' rollouts in flight: a
        // bigger batch is only ever filled by the actors' wait timeout (a crawl, not an error).
        let in_flight = r.agents as u64 * self.actor.max_inflight;
        if self.learner.rollouts_per_update as u64 > in_flight {
            bail!(
                "key `learner.rollouts_per_update`: {} rollouts per update, but {} agents × actor.max_inflight {} can only have {in_flight} in flight; leave it out (it defaults to run.agents) or set it to at most {in_flight}",
                self.learner.rollouts_per_update,
                r.agents,
                self.actor.max_inflight
            );
        }
        let dqn = self.learner.algorithm == opr_learner::algorithm::AlgorithmKind::Dqn;
        if dqn && self.replay.transitions == 0 {
            bail!("key `replay.transitions`: learner.algorithm = \"dqn\" learns from transitions the replay server keeps; set how many (e.g. --set replay.transitions=100000)");
        }
        if !dqn && self.replay.transitions > 0 {
            bail!("key `replay.transitions`: only learner.algorithm = \"dqn\" replays transitions; leave it out (0) with {}", self.learner.algorithm.name());
        }
        if dqn && self.learner.dqn.n_step as usize > self.actor.t_max {
            bail!("key `learner.dqn.n_step`: windows of {} transitions, but the actors' chunks (actor.t_max) hold {} steps and a window lies within one; set it to at most {}", self.learner.dqn.n_step, self.actor.t_max, self.actor.t_max);
        }
        if dqn && self.cluster.replay_index() != 0 {
            bail!("key `cluster.replay_host`: DQN's replay server reads the actors' chunks beside the learner; leave replay_host out (the main host)");
        }
        let cur = &self.learner.curriculum;
        if let Some(want) = cur.method.retention().filter(|_| cur.replays_episodes()) {
            if self.replay.retention.name() != want {
                bail!(
                    "key `replay.retention`: method {} needs replay.retention = \"{want}\", not \"{}\" (set both, e.g. --set replay.retention={want})",
                    cur.method.name(),
                    self.replay.retention.name()
                );
            }
        }
        Ok(())
    }

    /// This host's position in the cluster (0 without one) and its agents (run-wide ids start,
    /// count).
    pub fn this_host(&self) -> (usize, usize, usize) {
        match self.cluster.host_index() {
            Some(h) if self.cluster.enabled() => (h, self.cluster.first_agent(h), self.cluster.hosts[h].agents),
            _ => (0, 0, self.run.agents),
        }
    }

    /// Actor processes on this host: `actor_procs`, or one per core, never more than its agents.
    pub fn actor_procs(&self) -> usize {
        let (_, _, agents) = self.this_host();
        let p = if self.run.actor_procs > 0 { self.run.actor_procs } else { std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) };
        p.clamp(agents.min(1), agents.min(MAX_PER_HOST))
    }

    /// The run-wide index of this host's actor process `local` (unique across hosts: it is the
    /// actor id in chunks and credits).
    pub fn actor_index(&self, local: usize) -> usize {
        self.this_host().0 * MAX_PER_HOST + local
    }

    /// The run-wide agent ids of actor process `index` of this host (contiguous blocks, sizes differ
    /// by at most 1).
    pub fn agents_of(&self, index: usize) -> Vec<u32> {
        let (_, first, n) = self.this_host();
        let (p, local) = (self.actor_procs(), index % MAX_PER_HOST);
        let start = first + local * n / p;
        let end = first + (local + 1) * n / p;
        (start as u32..end as u32).collect()
    }

    pub fn run_dir(&self) -> PathBuf {
        if self.run.dir.as_os_str().is_empty() {
            self.run.runs_dir.join(&self.run.id)
        } else {
            self.run.dir.clone()
        }
    }

    pub fn net(&self) -> opr_learner::net::NetConfig {
        self.learner.net_for(opr_learner::net::NetConfig::new(&self.run.world.spec(), self.learner.hidden))
    }

    /// Whether a resume of the run stored as `stored` may run as `self`: the world's observation
    /// and actions, the network, the algorithm and the replay's retention stay as they were (the
    /// episode limit, rates and budgets may change). Another world's
    /// episodes would not validate against the log (left out of the store) and the checkpoint
    /// would not load; another retention would rank the log anew.
    pub fn check_resumes(&self, stored: &RunConfig) -> Result<()> {
        let changed = |key: &str, was: String, now: String| {
            anyhow::anyhow!("a resume keeps the run's {key}: its config.toml has {was}, this resume gives {now}; drop that --set, or start a new run folder for the other setting")
        };
        if self.run.world.spec().obs != stored.run.world.spec().obs {
            return Err(changed("world (its observation and actions)", format!("run.world = {:?}", stored.run.world.to_string()), format!("{:?}", self.run.world.to_string())));
        }
        if self.net().arch_hash() != stored.net().arch_hash() {
            return Err(changed("network", format!("{:?}", stored.net()), format!("{:?}", self.net())));
        }
        if self.learner.algorithm != stored.learner.algorithm {
            return Err(changed("learner.algorithm", format!("{:?}", stored.learner.algorithm), format!("{:?}", self.learner.algorithm)));
        }
        if self.replay.retention != stored.replay.retention {
            return Err(changed("replay.retention", format!("{:?}", stored.replay.retention.name()), format!("{:?}", self.replay.retention.name())));
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_and_bad_values_name_the_key() {
        let e = RunConfig::load(None, &["actor.t_maxx=3".into()]).unwrap_err().to_string();
        assert!(e.contains("t_maxx"), "{e}");
        let e = RunConfig::load(None, &["learner.max_env_steps=\"many\"".into()]).unwrap_err().to_string();
        assert!(e.contains("learner.max_env_steps"), "{e}");
        let e = format!("{:#}", RunConfig::load(None, &["run.world=chess".into()]).unwrap_err());
        assert!(e.contains("run.world") && e.contains("chess"), "{e}");
        let e = RunConfig::load(Some(Path::new("/nonexistent.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("/nonexistent.toml"), "{e}");
    }

    #[test]
    fn overrides_apply_and_agents_pack_into_processes() {
        let c = RunConfig::load(None, &["run.agents=32".into(), "run.actor_procs=3".into(), "learner.a2c.lr=0.01".into()]).unwrap();
        assert_eq!(c.learner.a2c.lr, 0.01);
        let sizes: Vec<usize> = (0..3).map(|i| c.agents_of(i).len()).collect();
        assert_eq!(sizes, vec![10, 11, 11]);
        let all: Vec<u32> = (0..3).flat_map(|i| c.agents_of(i)).collect();
        assert_eq!(all, (0..32).collect::<Vec<u32>>());
    }

    #[test]
    fn dqn_windows_lie_within_one_chunk() {
        let dqn = |n: &str| RunConfig::load(None, &["learner.algorithm=\"dqn\"".into(), "replay.transitions=1000".into(), "actor.t_max=5".into(), format!("learner.dqn.n_step={n}")]);
        assert!(dqn("5").is_ok());
        let e = format!("{:#}", dqn("6").unwrap_err());
        assert!(e.contains("learner.dqn.n_step") && e.contains("actor.t_max") && e.contains("at most 5"), "{e}");
        let e = format!("{:#}", dqn("0").unwrap_err());
        assert!(e.contains("learner.dqn.n_step"), "{e}");
    }

    #[test]
    fn a_resume_keeps_the_world_the_network_and_the_retention() {
        let load = |sets: &[&str]| RunConfig::load(None, &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
        let stored = load(&[]);
        load(&["learner.a2c.lr=0.01", "learner.max_env_steps=5000"]).check_resumes(&stored).unwrap();
        load(&["run.world=\"recall:6\""]).check_resumes(&load(&["run.world=\"recall:5\""])).unwrap();
        for (set, key) in [("run.world=\"pointgoal\"", "world"), ("learner.hidden=32", "network"), ("learner.algorithm=\"ppo\"", "learner.algorithm"), ("replay.retention=\"fifo\"", "replay.retention")] {
            let e = load(&[set]).check_resumes(&stored).unwrap_err().to_string();
            assert!(e.contains(key) && e.contains("start a new run folder"), "{set}: {e}");
        }
    }

    #[test]
    fn a_curriculum_method_needs_its_retention() {
        let objnav = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/objnav-opr.toml"));
        let c = RunConfig::load(Some(objnav), &[]).unwrap();
        assert_eq!(c.learner.curriculum.targets.len(), 10);
        let e = format!("{:#}", RunConfig::load(Some(objnav), &["learner.curriculum.method=gdm".into()]).unwrap_err());
        assert!(e.contains("replay.retention") && e.contains("reservoir"), "{e}");
        RunConfig::load(Some(objnav), &["learner.curriculum.method=gdm".into(), "replay.retention=reservoir".into()]).unwrap();
        let e = format!("{:#}", RunConfig::load(Some(objnav), &["run.world=\"objnav:0-3:anytarget\"".into()]).unwrap_err());
        assert!(e.contains("learner.curriculum.targets") && e.contains(":anytarget"), "{e}");
        let e = format!("{:#}", RunConfig::load(Some(objnav), &["learner.curriculum.targets=[0,10]".into()]).unwrap_err());
        assert!(e.contains("learner.curriculum.targets"), "{e}");
        let e = format!("{:#}", RunConfig::load(Some(objnav), &["learner.curriculum.method=forget".into()]).unwrap_err());
        assert!(e.contains("learner.curriculum.method"), "{e}");
    }

    #[test]
    fn shipped_configs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        for entry in std::fs::read_dir(dir).unwrap().flatten() {
            if entry.path().extension().is_some_and(|e| e == "toml") && entry.file_name() != "Cargo.toml" {
                let text = std::fs::read_to_string(entry.path()).unwrap();
                if text.parse::<toml::Table>().unwrap().contains_key("comparison") {
                    crate::compare::load(&entry.path()).unwrap_or_else(|e| panic!("{}: {e:#}", entry.path().display()));
                    continue;
                }
                if text.parse::<toml::Table>().unwrap().contains_key("ablation") {
                    crate::ablation::load(&entry.path()).unwrap_or_else(|e| panic!("{}: {e:#}", entry.path().display()));
                    continue;
                }
                if text.parse::<toml::Table>().unwrap().contains_key("experiment") {
                    crate::experiment::load_sweep(&entry.path()).unwrap_or_else(|e| panic!("{}: {e:#}", entry.path().display()));
                    continue;
                }
                RunConfig::load(Some(&entry.path()), &[]).unwrap_or_else(|e| panic!("{}: {e:#}", entry.path().display()));
            }
        }
    }
}
