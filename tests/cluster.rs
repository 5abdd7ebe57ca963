//! Several hosts on one machine: each host is a network namespace (a veth pair, addresses this test
//! assigns) with its own /dev/shm and /tmp/iceoryx2 (a mount namespace with private tmpfs), so
//! nothing reaches another host except through the bridges' zenoh sessions. Needs root (CI runs as
//! root); without it the tests fail saying so.

mod common;
use common::Running;
use opr_bridge::netns::Hosts;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// `opr ARGS` on simulated host `host`, its stderr in a file named after the namespace.
fn opr_on(hosts: &Hosts, host: usize, args: &[String]) -> Command {
    let mut c = hosts.command(host, Path::new(env!("CARGO_BIN_EXE_opr")));
    c.args(args)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        // OPR_LOG=info,zenoh_transport=debug cargo test … shows zenoh's sessions in the run folders' logs.
        .env("OPR_LOG", std::env::var("OPR_LOG").unwrap_or("info".into()))
        .stdout(Stdio::piped())
        .stderr(Stdio::from(stderr_file(&format!("{}-{host}", hosts.ns(host)))));
    c
}

/// `opr ARGS` inside the namespaces of the running process `pid` (e.g. `opr stats` on that host).
fn opr_beside(pid: u32, args: &[&str]) -> Output {
    Hosts::beside(pid, Path::new(env!("CARGO_BIN_EXE_opr"))).args(args).output().unwrap()
}

fn new_hosts(tag: &str) -> Hosts {
    Hosts::new(tag).unwrap_or_else(|e| panic!("{e}"))
}

/// The shared run config of the two hosts: 16 agents each.
fn cluster_args(hosts: &Hosts, run_id: &str, run_dir: &Path, host: usize, extra: &[&str]) -> Vec<String> {
    let roles = ["main", "actors"];
    up_args(hosts, "deploy/cartpole.toml", r#"cluster.hosts=[{name="a",agents=16},{name="b",agents=16}]"#, roles[host], run_id, run_dir, host, extra)
}

/// `opr up CONFIG` as host `host` (a or b) of `cluster_hosts` in `role`; b connects to a.
#[allow(clippy::too_many_arguments)]
fn up_args(hosts: &Hosts, config: &str, cluster_hosts: &str, role: &str, run_id: &str, run_dir: &Path, host: usize, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = ["up", config, "--quiet", "--actor-procs", "1", "--seed", "1", "--run-id", run_id].iter().map(|s| s.to_string()).collect();
    a.extend(["--run-dir".into(), run_dir.display().to_string(), "--host".into(), ["a", "b"][host].into(), "--role".into(), role.into()]);
    a.extend(["--set".into(), cluster_hosts.into()]);
    let endpoint = format!("tcp/{}:7447", hosts.addr(0));
    if host == 0 {
        a.extend(["--set".into(), format!("cluster.listen=[{endpoint:?}]")]);
    } else {
        a.extend(["--connect".into(), endpoint]);
    }
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// Where a simulated host's `opr` writes its stderr (a file: a pipe nobody reads would block it).
fn stderr_file(name: &str) -> std::fs::File {
    let path = std::env::temp_dir().join(format!("{name}.stderr"));
    std::fs::OpenOptions::new().create(true).append(true).open(path).unwrap()
}

/// A running simulated host's `opr up`, killed if the test fails before it ends (its children
/// follow through their parent-death signal).
/// Stops a running `opr up` as Ctrl-C does and waits for it (at most 60 s), so its learner writes
/// its last summary before the test removes the run folder: a SIGKILLed `opr up` leaves its
/// learner to write one into a folder the test already removed.
fn stop_run(main: Running) -> Output {
    unsafe { libc::kill(main.id() as i32, libc::SIGINT) };
    finish_within(main.take(), Duration::from_secs(60))
}

fn finish_within(mut child: Child, timeout: Duration) -> Output {
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > timeout {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("still running after {timeout:?}: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    child.wait_with_output().unwrap()
}

fn summary(out: &Output) -> Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "opr up failed: {}\n{stdout}\n{}", out.status, String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("opr-cluster-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn cartpole_is_solved_by_16_agents_here_and_16_on_another_host() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("solve");
    let dir = tmp("solve");
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-solve", &dir.join("a"), 0, &[])).spawn().unwrap()));
    // b comes 6 s late, longer than a's learner alone needs to solve: a waits for it to join
    // (cluster.wait_for_hosts_s), else it would train without b and b would never hear a Stop.
    std::thread::sleep(Duration::from_secs(6));
    let actors = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-solve", &dir.join("b"), 1, &[])).spawn().unwrap()));
    let (m, a) = (summary(&finish_within(main.take(), Duration::from_secs(180))), summary(&finish_within(actors.take(), Duration::from_secs(60))));
    assert_eq!(m["solved"], true, "{m}");
    assert_eq!(m["agents"], 32, "{m}");
    assert_eq!(m["rejected"], 0, "{m}");
    // Policy lag per host: both hosts' rollouts trained the learner.
    let lag = &m["policy_lag_by_host"];
    assert!(lag["a"].as_f64().is_some() && lag["b"].as_f64().is_some(), "{m}");
    // Host b's actors stopped on the learner's word and made steps: their chunks crossed.
    assert!(a["env_steps"].as_u64().unwrap() > 0, "{a}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_replay_server_on_a_host_of_its_own_stores_the_episodes_and_serves_the_learners_samples() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("replay");
    let dir = tmp("replay");
    // A short curriculum of two objnav targets whose second stage replays the first's episodes
    // (GDM: every episode kept), all agents on a; b runs only the replay server.
    let cluster_hosts = r#"cluster.hosts=[{name="a",agents=16},{name="b",agents=0}]"#;
    let sets = ["--set", r#"cluster.replay_host="b""#, "--set", "learner.curriculum.targets=[0,5]", "--set", "learner.curriculum.steps_per_target=40000", "--set", "learner.curriculum.method=\"gdm\"", "--set", "replay.retention=\"reservoir\"", "--set", "replay.persist=true"];
    let args = |host: usize, role: &str| up_args(&hosts, "deploy/objnav-opr.toml", cluster_hosts, role, "cl-replay", &dir.join(["a", "b"][host]), host, &sets);
    // A role that does not fit the host is refused, naming why.
    let wrong = opr_on(&hosts, 1, &args(1, "actors")).stderr(Stdio::piped()).output().unwrap();
    assert!(!wrong.status.success() && String::from_utf8_lossy(&wrong.stderr).contains("--role replay"), "{}", String::from_utf8_lossy(&wrong.stderr));
    let replay = Running(Some(opr_on(&hosts, 1, &args(1, "replay")).spawn().unwrap()));
    let main = Running(Some(opr_on(&hosts, 0, &args(0, "main")).spawn().unwrap()));
    // `opr stats` on the learner's host is answered by the replay server on b, which hears the
    // statuses of both hosts' processes.
    let mut v = Value::Null;
    wait_for("stats from the replay host", Duration::from_secs(60), &mut || {
        v = stats_on(main.id(), "cl-replay").unwrap_or(Value::Null);
        let procs = v["processes"].as_array().cloned().unwrap_or_default();
        let on = |role: &str, host: u64| procs.iter().any(|p| p["role"] == role && p["host"] == host);
        on("replay", 1) && on("learner", 0) && on("actor", 0) && on("bridge", 0) && on("bridge", 1) && v["inserts_total"].as_u64() > Some(0)
    });
    let m = summary(&finish_within(main.take(), Duration::from_secs(240)));
    let r = summary(&finish_within(replay.take(), Duration::from_secs(60)));
    assert_eq!(m["stop_reason"], "curriculum of 2 targets done", "{m}");
    assert_eq!(m["rejected"], 0, "{m}");
    // The second stage trained on episodes sampled across the network.
    assert!(m["off_policy_updates"].as_u64().unwrap() > 0, "{m}");
    assert_eq!(r["role"], "replay", "{r}");
    assert!(r["replay_inserts"].as_u64().unwrap() > 100, "{r}");
    // The episodes are in b's log, none in a's folder.
    let out = Command::new(env!("CARGO_BIN_EXE_opr")).arg("episodes").arg(dir.join("b")).arg("--json").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let log: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(log["stored_total"].as_u64().unwrap() > 100 && log["damaged_chunks"] == 0, "{log}");
    assert!(!dir.join("a/episodes").exists());
    eprintln!("replay on host b: {} off-policy updates, {} episodes inserted, {} stored", m["off_policy_updates"], r["replay_inserts"], log["stored_total"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// What the main host's bridge has received from the network so far (its status counts it).
fn received_by_main_bridge(main_pid: u32, run_id: &str) -> Option<u64> {
    let out = opr_beside(main_pid, &["stats", "--json", "--run-id", run_id, "--timeout-s", "1"]);
    let v: Value = serde_json::from_slice(&out.stdout).ok()?;
    v["processes"].as_array()?.iter().find(|p| p["role"] == "bridge" && p["host"] == 0).and_then(|p| p["episodes"].as_u64())
}

#[test]
fn traffic_crosses_only_through_the_bridge() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("cross");
    let dir = tmp("cross");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=200000000", "--set", "run.hang_restart_s=0"];
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-cross", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let actors = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-cross", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    let wait = |what: &str, f: &mut dyn FnMut() -> bool| {
        let t0 = Instant::now();
        while !f() {
            assert!(t0.elapsed() < Duration::from_secs(60), "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(200));
        }
    };
    wait_for_chunks_from_b(&main, "cl-cross");
    // `opr stats` on host b (no replay server there) is answered by the main host's, through zenoh.
    let mut from_b = Value::Null;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) && from_b.is_null() {
        from_b = stats_on(actors.id(), "cl-cross").unwrap_or(Value::Null);
        std::thread::sleep(Duration::from_millis(300));
    }
    let roles: Vec<(String, u64)> = from_b["processes"].as_array().map(|ps| ps.iter().map(|p| (p["role"].as_str().unwrap_or("?").to_string(), p["host"].as_u64().unwrap_or(9))).collect()).unwrap_or_default();
    assert!(roles.contains(&("learner".into(), 0)) && roles.contains(&("actor".into(), 1)), "opr stats on host b: {from_b}");
    // Host b's bridge stopped: nothing of b's reaches the main host.
    let bridge_b = pids_of(actors.id(), "bridge");
    assert_eq!(bridge_b.len(), 1, "{bridge_b:?}");
    unsafe { libc::kill(bridge_b[0], libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(1500));
    let before = received_by_main_bridge(main.id(), "cl-cross").unwrap();
    std::thread::sleep(Duration::from_secs(3));
    let during = received_by_main_bridge(main.id(), "cl-cross").unwrap();
    assert!(during <= before + 2, "traffic reached the main host without host b's bridge: {before} → {during}");
    // Back: host b's chunks flow again.
    unsafe { libc::kill(bridge_b[0], libc::SIGCONT) };
    wait("chunks again after the bridge resumed", &mut || received_by_main_bridge(main.id(), "cl-cross").is_some_and(|n| n > during + 100));
    let _ = stop_run(main);
    let b = finish_within(actors.take(), Duration::from_secs(60));
    assert!(b.status.success(), "host b ends when the main host stops the run: {}", String::from_utf8_lossy(&b.stderr));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Host `host`'s row in the main host's `opr stats --json` hosts table.
fn host_row(main_pid: u32, run_id: &str, host: u64) -> Option<Value> {
    stats_on(main_pid, run_id)?["hosts"].as_array()?.iter().find(|h| h["host"] == host).cloned()
}

fn learner_updates(main_pid: u32, run_id: &str) -> Option<u64> {
    stats_on(main_pid, run_id)?["processes"].as_array()?.iter().find(|p| p["role"] == "learner").and_then(|p| p["updates"].as_u64())
}

#[test]
fn a_lost_host_is_reported_gone_the_run_goes_on_and_its_actors_resume_when_it_returns() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("lost");
    let dir = tmp("lost");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=200000000", "--set", "run.hang_restart_s=0"];
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-lost", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let b = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-lost", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    wait_for_chunks_from_b(&main, "cl-lost");
    let row = host_row(main.id(), "cl-lost", 1).unwrap();
    assert!(row["present"] == true && row["joins"] == 1 && row["leaves"] == 0, "{row}");
    // Host b goes away at once (its `opr up` killed; its bridge and actors follow it).
    drop(b);
    wait_for("host b to be reported gone", Duration::from_secs(40), &mut || host_row(main.id(), "cl-lost", 1).is_some_and(|r| r["present"] == false && r["leaves"] == 1));
    // The learner trains on the main host's agents meanwhile.
    let u0 = learner_updates(main.id(), "cl-lost").unwrap();
    wait_for("learner updates without host b", Duration::from_secs(30), &mut || learner_updates(main.id(), "cl-lost").is_some_and(|u| u > u0 + 20));
    // It comes back (a fresh run folder on that host): it joins again and its chunks flow.
    let before = received_by_main_bridge(main.id(), "cl-lost").unwrap();
    let b = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-lost", &dir.join("b2"), 1, &budget)).spawn().unwrap()));
    wait_for("host b's chunks after it returned", Duration::from_secs(60), &mut || received_by_main_bridge(main.id(), "cl-lost").is_some_and(|n| n > before + 100));
    let row = host_row(main.id(), "cl-lost", 1).unwrap();
    assert!(row["present"] == true && row["joins"] == 2 && row["leaves"] == 1, "{row}");
    let out = stop_run(main);
    // Stopped by Ctrl-C, the main host still leaves its (partial) summary, lag per host included.
    let m: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("a/summary.json")).unwrap()).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
    let lag = &m["policy_lag_by_host"];
    assert!(lag["a"].as_f64().is_some() && lag["b"].as_f64().is_some(), "{m}");
    assert!(finish_within(b.take(), Duration::from_secs(60)).status.success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn opr_top_on_the_main_host_shows_every_hosts_processes_and_presence() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("top");
    let dir = tmp("top");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=200000000", "--set", "run.hang_restart_s=0"];
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-top", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let b = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-top", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    wait_for_chunks_from_b(&main, "cl-top");
    let run_dir = dir.join("a").display().to_string();
    let mut frame = String::new();
    // Until the replay server has heard b's actor (its statuses cross with the chunks).
    let t0 = Instant::now();
    while !frame.lines().any(|l| l.starts_with("│b ") && l.contains("actor-32")) {
        assert!(t0.elapsed() < Duration::from_secs(30), "opr top does not list host b's actor:\n{frame}");
        std::thread::sleep(Duration::from_millis(200));
        let out = opr_beside(main.id(), &["top", "--once", "--run-dir", &run_dir, "--width", "160", "--height", "40"]);
        frame = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    }
    let row = |host: &str, process: &str| frame.lines().find(|l| l.starts_with(&format!("│{host} ")) && l.split_whitespace().nth(1) == Some(process)).unwrap_or_else(|| panic!("no {process} on {host}:\n{frame}")).to_string();
    for (host, process) in [("a", "learner"), ("a", "replay"), ("a", "actor-0"), ("a", "bridge"), ("b", "actor-32"), ("b", "bridge")] {
        row(host, process);
    }
    assert!(frame.contains("hosts: a present (joined 1, left 0), b present (joined 1, left 0)"), "{frame}");
    // b's actor has made steps and was not restarted. (An actor's policy-lag cell is empty, so its
    // restarts are the eighth word.)
    let words = |line: String| -> Vec<String> { line.trim_matches('│').split_whitespace().map(str::to_string).collect() };
    let b_actor = words(row("b", "actor-32"));
    assert!(b_actor[3].parse::<u64>().is_ok_and(|n| n > 0), "{b_actor:?}");
    assert_eq!(b_actor[7], "0", "{b_actor:?}");
    // b's actor killed: b's supervisor restarts it, and the main host's dashboard counts that
    // restart (it travels in the actor's status, not in a's run folder).
    let b_actors = pids_of(b.id(), "actor");
    assert_eq!(b_actors.len(), 1, "{b_actors:?}");
    unsafe { libc::kill(b_actors[0], libc::SIGKILL) };
    let t0 = Instant::now();
    loop {
        let out = opr_beside(main.id(), &["top", "--once", "--run-dir", &run_dir, "--width", "160", "--height", "40"]);
        frame = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        if frame.lines().any(|l| l.starts_with("│b ") && l.split_whitespace().nth(1) == Some("actor-32") && words(l.to_string()).get(7).map(String::as_str) == Some("1")) {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(40), "the main host's opr top does not count b's actor's restart:\n{frame}");
        std::thread::sleep(Duration::from_millis(300));
    }
    let _ = stop_run(main);
    assert!(finish_within(b.take(), Duration::from_secs(60)).status.success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Env steps of host `host`'s actor processes, as the main host's `opr stats` last heard them
/// (`None` until it heard one).
fn actor_steps_of_host(main_pid: u32, run_id: &str, host: u64) -> Option<u64> {
    let v = stats_on(main_pid, run_id)?;
    let steps: Vec<u64> = v["processes"].as_array()?.iter().filter(|p| p["role"] == "actor" && p["host"] == host).filter_map(|p| p["env_steps"].as_u64()).collect();
    (!steps.is_empty()).then(|| steps.iter().sum())
}

#[test]
fn the_learner_hosts_bridge_killed_is_restarted_and_host_bs_actors_resume_at_once() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("rejoin");
    let dir = tmp("rejoin");
    // Actors that would wait ten minutes for credits of chunks lost in flight, one chunk in flight
    // each (so a single lost chunk stalls an actor): only the write-off that b's bridge signals
    // when its chunks are routed to the learner's host again lets them go on. (Without it the
    // test failed 1 of 3 runs, whenever a chunk was in flight at the kill.)
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=200000000", "--set", "run.hang_restart_s=0", "--set", "actor.max_wait_ms=600000", "--set", "actor.max_inflight=1"];
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-rejoin", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let b = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-rejoin", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    wait_for_chunks_from_b(&main, "cl-rejoin");
    let mut steps = 0;
    wait_for("host b's actors heard stepping", Duration::from_secs(30), &mut || {
        steps = actor_steps_of_host(main.id(), "cl-rejoin", 1).unwrap_or(0);
        steps > 0
    });
    let bridge = pids_of(main.id(), "bridge");
    assert_eq!(bridge.len(), 1, "{bridge:?}");
    unsafe { libc::kill(bridge[0], libc::SIGKILL) };
    let t0 = Instant::now();
    wait_for("the main host's bridge restarted", Duration::from_secs(30), &mut || pids_of(main.id(), "bridge").iter().any(|&p| p != bridge[0]));
    let restarted = t0.elapsed();
    wait_for("host b's actors stepping again", Duration::from_secs(40), &mut || actor_steps_of_host(main.id(), "cl-rejoin", 1).is_some_and(|n| n > steps + 20_000));
    eprintln!("main host's bridge killed: restarted after {:.1} s; b's actors made 20 k more steps {:.1} s after that", restarted.as_secs_f64(), (t0.elapsed() - restarted).as_secs_f64());
    let _ = stop_run(main);
    assert!(finish_within(b.take(), Duration::from_secs(60)).status.success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Child processes of `parent` (direct) whose command line contains `needle`.
fn pids_of(parent: u32, needle: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        let ppid: u32 = stat.rsplit(')').next().and_then(|r| r.split_whitespace().nth(1)).and_then(|p| p.parse().ok()).unwrap_or(0);
        let cmd = String::from_utf8_lossy(&std::fs::read(e.path().join("cmdline")).unwrap_or_default()).replace('\0', " ");
        if ppid == parent && cmd.contains(needle) {
            out.push(pid);
        }
    }
    out
}

fn stats_on(pid: u32, run_id: &str) -> Option<Value> {
    let out = opr_beside(pid, &["stats", "--json", "--run-id", run_id, "--timeout-s", "1"]);
    if !out.status.success() {
        eprintln!("opr stats on pid {pid}: {}", String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout).ok()
}

/// Waits for host b's first chunks at the main host; on a timeout, says what every process of both
/// hosts reports (the bridges' counts show which way nothing went).
fn wait_for_chunks_from_b(main: &Running, run_id: &str) {
    let t0 = Instant::now();
    let mut last = Value::Null;
    loop {
        if let Some(v) = stats_on(main.id(), run_id) {
            let from_b = v["processes"].as_array().into_iter().flatten().find(|p| p["role"] == "bridge" && p["host"] == 0).and_then(|p| p["episodes"].as_u64());
            if from_b.is_some_and(|n| n > 100) {
                return;
            }
            last = v;
        }
        if t0.elapsed() > Duration::from_secs(60) {
            panic!("timed out waiting for chunks from host b; the main host's last stats: {:#}", last["processes"]);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn wait_for(what: &str, timeout: Duration, f: &mut dyn FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn a_remote_host_sending_malformed_chunks_is_rejected_counted_and_training_goes_on() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("junk");
    let dir = tmp("junk");
    // A budget no run here reaches: the run must still be up when the junk is counted (with 2.5 M
    // steps CI's run ended before the junk tool had sent its rounds); it is stopped as Ctrl-C does.
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=200000000"];
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-junk", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let actors = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-junk", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    wait_for_chunks_from_b(&main, "cl-junk");
    let config = dir.join("a/config.toml").display().to_string();
    let endpoint = format!("tcp/{}:7447", hosts.addr(0));
    let args: Vec<String> = ["cluster-tool", "junk", &config, "--run-id", "cl-junk", "--host", "b", "--connect", &endpoint, "--rounds", "10"].iter().map(|s| s.to_string()).collect();
    let junk = opr_on(&hosts, 1, &args).output().unwrap();
    assert!(junk.status.success(), "{}", String::from_utf8_lossy(&junk.stderr));
    let mut v = Value::Null;
    wait_for("the rejections to show", Duration::from_secs(30), &mut || {
        v = stats_on(main.id(), "cl-junk").unwrap_or(Value::Null);
        v["processes"].as_array().into_iter().flatten().any(|p| p["role"] == "bridge" && p["host"] == 0 && p["rejected"].as_object().is_some_and(|r| r.values().map(|n| n.as_u64().unwrap_or(0)).sum::<u64>() >= 40))
    });
    let r = &v["rejected_all_processes"];
    assert!(r["bad_magic"].as_u64().unwrap() >= 10 && r["non_finite"].as_u64().unwrap() >= 10, "{r}");
    // Training goes on after the junk: the learner keeps updating and host b's chunks keep arriving.
    let (u0, b0) = (learner_updates(main.id(), "cl-junk").unwrap(), received_by_main_bridge(main.id(), "cl-junk").unwrap());
    wait_for("learner updates after the junk", Duration::from_secs(30), &mut || learner_updates(main.id(), "cl-junk").is_some_and(|u| u > u0 + 20));
    wait_for("host b's chunks after the junk", Duration::from_secs(30), &mut || received_by_main_bridge(main.id(), "cl-junk").is_some_and(|n| n > b0 + 100));
    let out = stop_run(main);
    let m: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("a/summary.json")).unwrap()).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
    assert!(m["restarts"] == 0, "no process of the main host may have died of the junk: {m}");
    assert!(finish_within(actors.take(), Duration::from_secs(60)).status.success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_link_limited_to_100_mbit_and_cut_for_5_s_the_run_goes_on_and_nothing_acknowledged_is_lost() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("link");
    let dir = tmp("link");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=8000000", "--set", "run.hang_restart_s=0"];
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-link", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let actors = Running(Some(opr_on(&hosts, 1, &cluster_args(&hosts, "cl-link", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    // 100 Mbit/s on b's side of the link (a burst above veth's 64 KiB GSO packets, which tbf would drop).
    let veth_b = hosts.veth(1).to_string();
    hosts.tc(1, &["qdisc", "add", "dev", &veth_b, "root", "tbf", "rate", "100mbit", "burst", "512kb", "latency", "400ms"]).unwrap();
    wait_for_chunks_from_b(&main, "cl-link");
    let acked_before = stats_on(main.id(), "cl-link").unwrap()["acknowledged_total"].as_u64().unwrap();
    hosts.ip(1, &["link", "set", &veth_b, "down"]).unwrap();
    std::thread::sleep(Duration::from_secs(5));
    hosts.ip(1, &["link", "set", &veth_b, "up"]).unwrap();
    let after_cut = received_by_main_bridge(main.id(), "cl-link").unwrap();
    wait_for("host b's chunks after the cut", Duration::from_secs(60), &mut || received_by_main_bridge(main.id(), "cl-link").is_some_and(|n| n > after_cut + 100));
    let v = stats_on(main.id(), "cl-link").unwrap();
    assert!(v["acknowledged_total"].as_u64().unwrap() >= acked_before, "{v}");
    let m = summary(&finish_within(main.take(), Duration::from_secs(240)));
    assert!(m["env_steps"].as_u64().unwrap() >= 8_000_000, "{m}");
    assert!(finish_within(actors.take(), Duration::from_secs(60)).status.success());
    // Everything the replay server acknowledged is in its log, undamaged.
    let out = Command::new(env!("CARGO_BIN_EXE_opr")).arg("episodes").arg(dir.join("a")).arg("--json").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let log: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(log["damaged_chunks"], 0, "{log}");
    eprintln!("100 Mbit/s link cut for 5 s: mean policy lag {} over {} env steps, {:.0} frames/s", m["mean_policy_lag"], m["env_steps"], m["frames_per_s"].as_f64().unwrap());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_link_with_50_ms_of_latency_each_way_the_run_goes_on_and_host_b_lags_more() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("delay");
    let dir = tmp("delay");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=4000000", "--set", "run.hang_restart_s=0"];
    let main = Running(Some(opr_on(&hosts, 0, &cluster_args(&hosts, "cl-delay", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    // Host b reaches the main host only through a relay on b that holds every byte 50 ms each way
    // (this kernel has no netem).
    let relay_args: Vec<String> = ["cluster-tool", "relay", "--listen", "127.0.0.1:7500", "--to", &format!("{}:7447", hosts.addr(0)), "--delay-ms", "50", "--seconds", "300"].iter().map(|s| s.to_string()).collect();
    let relay = Running(Some(opr_on(&hosts, 1, &relay_args).spawn().unwrap()));
    let b_args: Vec<String> = cluster_args(&hosts, "cl-delay", &dir.join("b"), 1, &budget).into_iter().map(|a| if a.starts_with("tcp/") { "tcp/127.0.0.1:7500".into() } else { a }).collect();
    assert!(b_args.iter().any(|a| a == "tcp/127.0.0.1:7500"), "{b_args:?}");
    // The relay binds before b connects (b retries its connect endpoint anyway).
    std::thread::sleep(Duration::from_millis(500));
    let actors = Running(Some(opr_on(&hosts, 1, &b_args).spawn().unwrap()));
    wait_for("chunks from host b through the delaying relay", Duration::from_secs(90), &mut || received_by_main_bridge(main.id(), "cl-delay").is_some_and(|n| n > 100));
    let m = summary(&finish_within(main.take(), Duration::from_secs(240)));
    assert!(m["env_steps"].as_u64().unwrap() >= 4_000_000, "{m}");
    assert!(finish_within(actors.take(), Duration::from_secs(60)).status.success());
    drop(relay);
    let lag = &m["policy_lag_by_host"];
    let (a, b) = (lag["a"].as_f64().unwrap(), lag["b"].as_f64().unwrap());
    assert!(b > a, "100 ms of round trip shows in host b's policy lag: {lag}");
    let out = Command::new(env!("CARGO_BIN_EXE_opr")).arg("episodes").arg(dir.join("a")).arg("--json").output().unwrap();
    let log: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(out.status.success() && log["damaged_chunks"] == 0, "{log}");
    eprintln!("50 ms each way: policy lag a {a:.2}, b {b:.2} updates; {:.0} frames/s", m["frames_per_s"].as_f64().unwrap());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A CA and host certificates made with openssl in `dir`: `ca1` signs a and b, `ca2` signs `evil`.
fn make_certs(dir: &Path, hosts: &Hosts) {
    std::fs::create_dir_all(dir).unwrap();
    let sh = |script: &str| {
        let out = Command::new("sh").arg("-c").arg(script).current_dir(dir).output().unwrap();
        assert!(out.status.success(), "openssl failed (the TLS test needs the openssl command): {}", String::from_utf8_lossy(&out.stderr));
    };
    for ca in ["ca1", "ca2"] {
        sh(&format!("openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout {ca}.key -out {ca}.pem -days 2 -subj /CN={ca} -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign"));
    }
    for (name, ca, host) in [("a", "ca1", 0), ("b", "ca1", 1), ("evil", "ca2", 1)] {
        let ip = hosts.addr(host);
        sh(&format!(
            "openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout {name}.key -out {name}.csr -subj /CN={name} && \
             printf 'subjectAltName=IP:{ip}\\nbasicConstraints=CA:FALSE\\nkeyUsage=critical,digitalSignature\\nextendedKeyUsage=serverAuth,clientAuth\\n' > {name}.ext && \
             openssl x509 -req -in {name}.csr -CA {ca}.pem -CAkey {ca}.key -CAcreateserial -out {name}.pem -days 2 -extfile {name}.ext"
        ));
    }
}

/// `cluster_args` with the endpoint scheme and extra `--set`s for TLS or authentication.
fn secured_args(hosts: &Hosts, run_id: &str, run_dir: &Path, host: usize, scheme: &str, sets: &[String]) -> Vec<String> {
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=200000000", "--set", "run.hang_restart_s=0"];
    let mut a: Vec<String> = cluster_args(hosts, run_id, run_dir, host, &budget).into_iter().map(|x| x.replacen("tcp/", &format!("{scheme}/"), 1)).collect();
    for s in sets {
        a.extend(["--set".to_string(), s.clone()]);
    }
    a
}

/// Host b runs for a few seconds: did any of its chunks reach the main host? When they did, b's
/// row in the main host's hosts table 3 s later (how often it joined and left).
fn b_gets_through(hosts: &Hosts, main: &Running, run_id: &str, args: Vec<String>) -> Option<Value> {
    let before = received_by_main_bridge(main.id(), run_id).unwrap_or(0);
    let b = Running(Some(opr_on(&hosts, 1, &args).spawn().unwrap()));
    let t0 = Instant::now();
    let mut through = false;
    while t0.elapsed() < Duration::from_secs(25) && !through {
        through = received_by_main_bridge(main.id(), run_id).is_some_and(|n| n > before + 50);
        std::thread::sleep(Duration::from_millis(300));
    }
    if !through {
        return None;
    }
    std::thread::sleep(Duration::from_secs(3));
    let row = host_row(main.id(), run_id, 1);
    drop(b);
    Some(row.unwrap_or(Value::Null))
}

#[test]
fn a_host_with_a_certificate_of_another_ca_is_refused() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("tls");
    let dir = tmp("tls");
    let certs = dir.join("certs");
    make_certs(&certs, &hosts);
    let tls = |ca: &str, name: &str| -> Vec<String> {
        let p = |f: String| format!("{:?}", certs.join(f).display().to_string());
        vec![format!("cluster.tls_ca={}", p(format!("{ca}.pem"))), format!("cluster.tls_cert={}", p(format!("{name}.pem"))), format!("cluster.tls_key={}", p(format!("{name}.key"))), "cluster.tls_mutual=true".into()]
    };
    let main = Running(Some(opr_on(&hosts, 0, &secured_args(&hosts, "cl-tls", &dir.join("a"), 0, "tls", &tls("ca1", "a"))).spawn().unwrap()));
    wait_for("the main host", Duration::from_secs(60), &mut || received_by_main_bridge(main.id(), "cl-tls").is_some());
    assert!(b_gets_through(&hosts, &main, "cl-tls", secured_args(&hosts, "cl-tls", &dir.join("evil"), 1, "tls", &tls("ca2", "evil"))).is_none(), "a host with another CA's certificate got through");
    let row = b_gets_through(&hosts, &main, "cl-tls", secured_args(&hosts, "cl-tls", &dir.join("b"), 1, "tls", &tls("ca1", "b")));
    let row = row.expect("the host with a certificate of the cluster's CA did not get through");
    // One session that stays (zenoh-link-tls 1.10.2 unpatched dropped and reopened it 1-5 times
    // in its first seconds: vendor/zenoh-link-tls/OPR-PATCH.md).
    assert!(row["present"] == true && row["joins"] == 1 && row["leaves"] == 0, "host b over TLS: {row}");
    let _ = stop_run(main);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_host_outside_the_access_control_list_cannot_publish() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = new_hosts("acl");
    let dir = tmp("acl");
    std::fs::create_dir_all(&dir).unwrap();
    // Both users can log in; only b may publish or subscribe on the run's keys.
    let users = dir.join("users.txt");
    std::fs::write(&users, "b:secret-b\nc:secret-c\n").unwrap();
    let acl = dir.join("acl.json5");
    std::fs::write(
        &acl,
        r#"{ enabled: true, default_permission: "deny",
             rules: [{ id: "opr", permission: "allow", flows: ["ingress", "egress"], key_exprs: ["opr/**"],
                       messages: ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"] }],
             subjects: [{ id: "actor-hosts", usernames: ["b"] }],
             policies: [{ rules: ["opr"], subjects: ["actor-hosts"] }] }"#,
    )
    .unwrap();
    let q = |p: &Path| format!("{:?}", p.display().to_string());
    let main_sets = vec![format!("cluster.user_dictionary={}", q(&users)), format!("cluster.access_control={}", q(&acl))];
    let main = Running(Some(opr_on(&hosts, 0, &secured_args(&hosts, "cl-acl", &dir.join("a"), 0, "tcp", &main_sets)).spawn().unwrap()));
    wait_for("the main host", Duration::from_secs(60), &mut || received_by_main_bridge(main.id(), "cl-acl").is_some());
    let login = |user: &str| vec![format!("cluster.user={user:?}"), format!("cluster.password=\"secret-{user}\"")];
    assert!(b_gets_through(&hosts, &main, "cl-acl", secured_args(&hosts, "cl-acl", &dir.join("c"), 1, "tcp", &login("c"))).is_none(), "a user outside the ACL published");
    assert!(b_gets_through(&hosts, &main, "cl-acl", secured_args(&hosts, "cl-acl", &dir.join("b"), 1, "tcp", &login("b"))).is_some(), "the user in the ACL could not publish");
    let _ = stop_run(main);
    let _ = std::fs::remove_dir_all(&dir);
}
