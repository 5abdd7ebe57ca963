//! `opr bench cluster`: two simulated hosts on this machine (network namespaces joined by a veth
//! pair, each process with its host's own shared memory), so everything that crosses goes through
//! TCP and zenoh as between two machines. Measures trajectory chunks through the two bridges
//! against raw zenoh put/subscribe on the same endpoints, alternating, three runs each (medians),
//! and CartPole frames/s with half the agents on the other host against all of them local (also
//! alternating, three runs each).

use crate::config::RunConfig;
use anyhow::{bail, Context, Result};
use opr_bridge::measure::Received;
use opr_bridge::netns::Hosts;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A process of the benchmark, killed if still running when dropped (its shared memory is its
/// namespace's tmpfs, which goes with it).
struct Proc(Option<Child>);

impl Proc {
    fn spawn(mut cmd: Command, log: &Path) -> Result<Self> {
        let stderr = std::fs::OpenOptions::new().create(true).append(true).open(log).with_context(|| format!("cannot open {}", log.display()))?;
        let child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(stderr).spawn().context("cannot start a benchmark process")?;
        Ok(Self(Some(child)))
    }

    fn pid(&self) -> u32 {
        self.0.as_ref().map_or(0, Child::id)
    }

    /// Waits until the process has become `exe` (the namespace wrappers exec into it), so that
    /// entering its namespaces enters the host's.
    fn wait_exec(&self, exe: &Path) -> Result<()> {
        let t0 = Instant::now();
        while std::fs::read_link(format!("/proc/{}/exe", self.pid())).ok().as_deref() != Some(exe) {
            if t0.elapsed() > Duration::from_secs(10) {
                bail!("process {} did not start within 10 s", self.pid());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(())
    }

    /// Its output once it exits, or an error after `timeout` (the process is killed).
    fn output_within(mut self, timeout: Duration, log: &Path) -> Result<Output> {
        let mut child = self.0.take().expect("running");
        let t0 = Instant::now();
        while child.try_wait()?.is_none() {
            if t0.elapsed() > timeout {
                let _ = child.kill();
                let _ = child.wait();
                bail!("a benchmark process ran past {timeout:?}; its log: {}", log.display());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let out = child.wait_with_output()?;
        if !out.status.success() {
            bail!("a benchmark process failed ({}); its log: {}", out.status, log.display());
        }
        Ok(out)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The two hosts and what every phase needs to start processes on them.
struct Bench {
    hosts: Hosts,
    exe: PathBuf,
    dir: PathBuf,
    /// The cluster config (hosts a and b, 16 agents each; endpoints given per host).
    config: PathBuf,
    endpoint: String,
    runs: u32,
}

impl Bench {
    fn new() -> Result<Self> {
        let hosts = Hosts::new("bench").map_err(anyhow::Error::msg)?;
        let exe = std::env::current_exe()?.canonicalize()?;
        let dir = std::env::temp_dir().join(format!("opr-bench-cluster-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        let cfg = RunConfig::load(None, &[r#"cluster.hosts=[{name="a",agents=16},{name="b",agents=16}]"#.into(), r#"cluster.host="a""#.into()])?;
        let config = dir.join("cluster.toml");
        std::fs::write(&config, cfg.to_toml())?;
        let endpoint = format!("tcp/{}:7447", hosts.addr(0));
        Ok(Self { hosts, exe, dir, config, endpoint, runs: 0 })
    }

    fn log(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.log"))
    }

    /// `opr ARGS` on `host` in a fresh mount namespace of its own shared memory.
    fn on(&self, host: usize, args: &[String], log: &str) -> Result<Proc> {
        let mut c = self.hosts.command(host, &self.exe);
        c.args(args);
        Proc::spawn(c, &self.log(log))
    }

    /// `opr ARGS` beside the running `opr` process `of` (same host, same shared memory).
    fn beside(&self, of: &Proc, args: &[String], log: &str) -> Result<Proc> {
        of.wait_exec(&self.exe)?;
        let mut c = Hosts::beside(of.pid(), &self.exe);
        c.args(args);
        Proc::spawn(c, &self.log(log))
    }

    /// A fresh run id (the processes of one measurement never meet those of another).
    fn run_id(&mut self) -> String {
        self.runs += 1;
        format!("bench-cl-{}-{}", std::process::id(), self.runs)
    }

    fn config_args(&self, what: &[&str], run_id: &str) -> Vec<String> {
        let mut a: Vec<String> = what.iter().map(|s| s.to_string()).collect();
        a.extend([self.config.display().to_string(), "--run-id".into(), run_id.into()]);
        a
    }

    /// Raw zenoh: a subscriber on a, a publisher on b, `count` messages of `size` after the first.
    fn raw_zenoh(&mut self, size: usize, count: u64) -> Result<Received> {
        let id = self.run_id();
        let mut recv = self.config_args(&["cluster-tool", "raw-recv"], &id);
        recv.extend(["--host".into(), "a".into(), "--listen".into(), self.endpoint.clone(), "--count".into(), count.to_string()]);
        let receiver = self.on(0, &recv, "raw-recv")?;
        let mut send = self.config_args(&["cluster-tool", "raw-send"], &id);
        send.extend(["--host".into(), "b".into(), "--connect".into(), self.endpoint.clone(), "--size".into(), size.to_string()]);
        let _sender = self.on(1, &send, "raw-send")?;
        let out = receiver.output_within(Duration::from_secs(180), &self.log("raw-recv"))?;
        serde_json::from_slice(&out.stdout).context("raw-recv printed no measurement")
    }

    /// The bridges: CartPole chunks published on b's trajectory topic, carried by b's bridge and
    /// a's, validated and republished on a's, counted there.
    fn through_bridges(&mut self, size: usize, count: u64) -> Result<Received> {
        let id = self.run_id();
        let folder = |h: &str| format!("run.dir={:?}", self.dir.join(&id).join(h).display().to_string());
        let mut a = self.config_args(&["bridge"], &id);
        a.extend(["--set".into(), "cluster.host=\"a\"".into(), "--set".into(), format!("cluster.listen=[{:?}]", self.endpoint), "--set".into(), folder("a")]);
        let bridge_a = self.on(0, &a, "bridge-a")?;
        let sink = self.beside(&bridge_a, &["bench-peer".into(), "--mode".into(), "chunk-sink".into(), "--run-id".into(), id.clone(), "--count".into(), count.to_string()], "chunk-sink")?;
        let mut b = self.config_args(&["bridge"], &id);
        b.extend(["--set".into(), "cluster.host=\"b\"".into(), "--set".into(), format!("cluster.connect=[{:?}]", self.endpoint), "--set".into(), folder("b")]);
        let bridge_b = self.on(1, &b, "bridge-b")?;
        let _source = self.beside(&bridge_b, &["bench-peer".into(), "--mode".into(), "chunk-source".into(), "--run-id".into(), id.clone(), "--size".into(), size.to_string()], "chunk-source")?;
        let out = sink.output_within(Duration::from_secs(180), &self.log("chunk-sink"))?;
        let v: Value = serde_json::from_slice(&out.stdout).context("the chunk sink printed no measurement")?;
        if v["rejected"].as_u64() != Some(0) {
            bail!("the sink rejected chunks the bridges carried: {v}");
        }
        Ok(Received { messages: v["messages"].as_u64().unwrap_or(0), bytes: v["bytes"].as_u64().unwrap_or(0), seconds: v["seconds"].as_f64().unwrap_or(f64::NAN) })
    }

    /// CartPole on 32 agents for `steps` env steps: all on host a, or 16 on a and 16 on b.
    fn frames_per_s(&mut self, split: bool, steps: u64) -> Result<Value> {
        let id = self.run_id();
        let budget = ["--set".to_string(), "learner.solve_return=0".into(), "--set".into(), format!("learner.max_env_steps={steps}"), "--set".into(), "replay.persist=false".into()];
        let common = |host: &str, procs: u32| -> Vec<String> {
            let mut a = vec!["up".into(), "--quiet".into(), "--run-id".into(), id.clone(), "--run-dir".into(), self.dir.join(&id).join(host).display().to_string(), "--actor-procs".into(), procs.to_string()];
            a.extend(budget.iter().cloned());
            a
        };
        if !split {
            // The same config without its hosts: one host, two actor processes.
            let mut a = common("local", 2);
            a.insert(1, self.config.display().to_string());
            a.extend(["--set".into(), "cluster.hosts=[]".into()]);
            let out = self.on(0, &a, "up-local")?.output_within(Duration::from_secs(300), &self.log("up-local"))?;
            return serde_json::from_slice(&out.stdout).context("opr up printed no summary");
        }
        let mut a = common("a", 1);
        a.insert(1, self.config.display().to_string());
        a.extend(["--host".into(), "a".into(), "--role".into(), "main".into(), "--set".into(), format!("cluster.listen=[{:?}]", self.endpoint)]);
        let main = self.on(0, &a, "up-main")?;
        let mut b = common("b", 1);
        b.insert(1, self.config.display().to_string());
        b.extend(["--host".into(), "b".into(), "--role".into(), "actors".into(), "--connect".into(), self.endpoint.clone()]);
        let actors = self.on(1, &b, "up-actors")?;
        let out = main.output_within(Duration::from_secs(300), &self.log("up-main"))?;
        actors.output_within(Duration::from_secs(60), &self.log("up-actors"))?;
        serde_json::from_slice(&out.stdout).context("opr up --role main printed no summary")
    }
}

fn rates(r: &Received) -> (f64, f64) {
    (r.bytes as f64 / r.seconds / 1e9, r.messages as f64 / r.seconds)
}

/// The run with the median message rate.
fn median(mut runs: Vec<Received>) -> (f64, f64) {
    runs.sort_by(|a, b| rates(a).1.total_cmp(&rates(b).1));
    rates(&runs[runs.len() / 2])
}

fn frames(summary: &Value) -> f64 {
    summary["frames_per_s"].as_f64().unwrap_or(f64::NAN)
}

/// The `opr up` summary with the median frames/s (its lag figures go with it).
fn median_run(mut runs: Vec<Value>) -> Value {
    runs.sort_by(|a, b| frames(a).total_cmp(&frames(b)));
    runs.swap_remove(runs.len() / 2)
}

/// Bytes a chunk carries per env step of each world (16 agents × 20 steps, as an actor process
/// of 16 agents with t_max 20 sends them): what the capacity model multiplies by frames/s.
fn bytes_per_env_step() -> Result<serde_json::Map<String, Value>> {
    let mut out = serde_json::Map::new();
    for name in ["cartpole", "pointgoal", "objnav"] {
        let spec = name.parse::<opr_actor::world::WorldName>()?.spec();
        let shape = opr_proto::traj::TrajShape { agents: 16, steps: 20, obs_len: spec.obs_len, obs_dtype: spec.obs_dtype, num_actions: spec.num_actions, state_len: 0 };
        out.insert(format!("bytes_per_env_step_{name}"), json!(shape.total_len() as f64 / (16.0 * 20.0)));
    }
    Ok(out)
}

pub fn run(seconds: f64) -> Result<Value> {
    if !crate::bridge::BUILT {
        bail!("{}", crate::bridge::NOT_BUILT);
    }
    let mut bench = Bench::new()?;
    let mut out = bytes_per_env_step()?;
    let pb = indicatif::ProgressBar::new(18).with_message("opr bench cluster");
    pb.set_style(indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed}").expect("template").progress_chars("=> "));
    for (name, size, rate) in [("1mib", 1usize << 20, 1000.0), ("4kib", 4096, 100_000.0)] {
        let count = ((seconds * rate) as u64).max(200);
        let (mut bridged, mut raw) = (Vec::new(), Vec::new());
        for _ in 0..3 {
            pb.set_message(format!("{name} through the bridges"));
            bridged.push(bench.through_bridges(size, count)?);
            pb.inc(1);
            pb.set_message(format!("{name} raw zenoh"));
            raw.push(bench.raw_zenoh(size, count)?);
            pb.inc(1);
        }
        let ((gbs, mps), (raw_gbs, raw_mps)) = (median(bridged), median(raw));
        out.insert(format!("gb_per_s_{name}"), json!(gbs));
        out.insert(format!("msgs_per_s_{name}"), json!(mps));
        out.insert(format!("raw_gb_per_s_{name}"), json!(raw_gbs));
        out.insert(format!("raw_msgs_per_s_{name}"), json!(raw_mps));
        out.insert(format!("bridge_vs_raw_{name}"), json!(mps / raw_mps));
        out.insert(format!("bridge_us_per_msg_{name}"), json!(1e6 / mps));
    }
    // Alternating, three of each: the machine drifts within a minute, and one pair can land on
    // either side of it.
    let (mut local, mut split) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        pb.set_message("CartPole, 32 agents local");
        local.push(bench.frames_per_s(false, 3_000_000)?);
        pb.inc(1);
        pb.set_message("CartPole, 16 + 16 agents on two hosts");
        split.push(bench.frames_per_s(true, 3_000_000)?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let (local, split) = (median_run(local), median_run(split));
    let (fl, fs) = (frames(&local), frames(&split));
    out.insert("frames_per_s_local".into(), json!(fl));
    out.insert("frames_per_s_split".into(), json!(fs));
    out.insert("split_vs_local".into(), json!(fs / fl));
    out.insert("mean_policy_lag_local".into(), local["mean_policy_lag"].clone());
    out.insert("mean_policy_lag_split".into(), split["mean_policy_lag"].clone());
    out.insert("policy_lag_by_host_split".into(), split["policy_lag_by_host"].clone());
    let _ = std::fs::remove_dir_all(&bench.dir);
    Ok(Value::Object(out))
}
