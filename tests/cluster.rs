//! Several hosts on one machine: each host is a network namespace (a veth pair, addresses this test
//! assigns) with its own /dev/shm and /tmp/iceoryx2 (a mount namespace with private tmpfs), so
//! nothing reaches another host except through the bridges' zenoh sessions. Needs root (CI runs as
//! root); without it the tests fail saying so.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn run(cmd: &str, args: &[&str]) {
    let out = Command::new(cmd).args(args).output().unwrap_or_else(|e| panic!("cannot run {cmd}: {e}"));
    assert!(out.status.success(), "`{cmd} {}` failed (these tests need root for network namespaces): {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
}

/// Two simulated hosts, `a` (main) at 10.78.<k>.1 and `b` at 10.78.<k>.2, removed on drop.
struct Hosts {
    ns: [String; 2],
    subnet: u32,
}

impl Hosts {
    fn new(tag: &str) -> Self {
        let subnet = std::process::id() % 200 + 20;
        let ns = [format!("opr-{tag}-a-{}", std::process::id()), format!("opr-{tag}-b-{}", std::process::id())];
        let veth = [format!("va{}", std::process::id() % 100_000), format!("vb{}", std::process::id() % 100_000)];
        let hosts = Self { ns: ns.clone(), subnet };
        for n in &ns {
            run("ip", &["netns", "add", n]);
            run("ip", &["-n", n, "link", "set", "lo", "up"]);
        }
        run("ip", &["link", "add", &veth[0], "type", "veth", "peer", "name", &veth[1]]);
        for i in 0..2 {
            run("ip", &["link", "set", &veth[i], "netns", &ns[i]]);
            run("ip", &["-n", &ns[i], "addr", "add", &format!("{}/24", hosts.addr(i)), "dev", &veth[i]]);
            run("ip", &["-n", &ns[i], "link", "set", &veth[i], "up"]);
        }
        hosts
    }

    fn addr(&self, host: usize) -> String {
        format!("10.78.{}.{}", self.subnet, host + 1)
    }

    /// `opr ARGS` on host `host`, in its own network and mount namespaces.
    fn opr(&self, host: usize, args: &[String]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.ns[host], "unshare", "-m", "--propagation", "private", "sh", "-c"])
            .arg("mount -t tmpfs tmpfs /dev/shm && mkdir -p /tmp/iceoryx2 && mount -t tmpfs tmpfs /tmp/iceoryx2 && exec \"$@\"")
            .arg("host")
            .arg(env!("CARGO_BIN_EXE_opr"))
            .args(args)
            .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
            .env("OPR_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::from(stderr_file(&format!("{}-{host}", self.ns[host]))));
        c
    }

    /// `opr ARGS` inside the namespaces of the running process `pid` (e.g. `opr stats` on that host).
    fn opr_beside(&self, pid: u32, args: &[&str]) -> Output {
        Command::new("nsenter").args(["-t", &pid.to_string(), "-m", "-n", "--"]).arg(env!("CARGO_BIN_EXE_opr")).args(args).output().unwrap()
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for n in &self.ns {
            let _ = Command::new("ip").args(["netns", "del", n]).status();
        }
    }
}

/// The shared run config of the two hosts: 16 agents each.
fn cluster_args(hosts: &Hosts, run_id: &str, run_dir: &Path, host: usize, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = ["up", "deploy/cartpole.toml", "--quiet", "--actor-procs", "1", "--seed", "1", "--run-id", run_id].iter().map(|s| s.to_string()).collect();
    a.extend(["--run-dir".into(), run_dir.display().to_string(), "--host".into(), ["a", "b"][host].into(), "--role".into(), ["main", "actors"][host].into()]);
    a.extend(["--set".into(), r#"cluster.hosts=[{name="a",agents=16},{name="b",agents=16}]"#.into()]);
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
struct Running(Option<Child>);

impl Running {
    fn id(&self) -> u32 {
        self.0.as_ref().map(Child::id).unwrap_or(0)
    }
    fn take(mut self) -> Child {
        self.0.take().expect("running")
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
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
    let hosts = Hosts::new("solve");
    let dir = tmp("solve");
    let main = Running(Some(hosts.opr(0, &cluster_args(&hosts, "cl-solve", &dir.join("a"), 0, &[])).spawn().unwrap()));
    let actors = Running(Some(hosts.opr(1, &cluster_args(&hosts, "cl-solve", &dir.join("b"), 1, &[])).spawn().unwrap()));
    let (m, a) = (summary(&finish_within(main.take(), Duration::from_secs(180))), summary(&finish_within(actors.take(), Duration::from_secs(60))));
    assert_eq!(m["solved"], true, "{m}");
    assert_eq!(m["agents"], 32, "{m}");
    assert_eq!(m["rejected"], 0, "{m}");
    // Host b's actors stopped on the learner's word and made steps: their chunks crossed.
    assert!(a["env_steps"].as_u64().unwrap() > 0, "{a}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// What the main host's bridge has received from the network so far (its status counts it).
fn received_by_main_bridge(hosts: &Hosts, main_pid: u32, run_id: &str) -> Option<u64> {
    let out = hosts.opr_beside(main_pid, &["stats", "--json", "--run-id", run_id, "--timeout-s", "1"]);
    let v: Value = serde_json::from_slice(&out.stdout).ok()?;
    v["processes"].as_array()?.iter().find(|p| p["role"] == "bridge" && p["host"] == 0).and_then(|p| p["episodes"].as_u64())
}

#[test]
fn traffic_crosses_only_through_the_bridge() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = Hosts::new("cross");
    let dir = tmp("cross");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=200000000", "--set", "run.hang_restart_s=0"];
    let main = Running(Some(hosts.opr(0, &cluster_args(&hosts, "cl-cross", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let actors = Running(Some(hosts.opr(1, &cluster_args(&hosts, "cl-cross", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    let wait = |what: &str, f: &mut dyn FnMut() -> bool| {
        let t0 = Instant::now();
        while !f() {
            assert!(t0.elapsed() < Duration::from_secs(60), "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(200));
        }
    };
    wait("chunks from host b", &mut || received_by_main_bridge(&hosts, main.id(), "cl-cross").is_some_and(|n| n > 100));
    // `opr stats` on host b (no replay server there) is answered by the main host's, through zenoh.
    let mut from_b = Value::Null;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) && from_b.is_null() {
        from_b = stats_on(&hosts, actors.id(), "cl-cross").unwrap_or(Value::Null);
        std::thread::sleep(Duration::from_millis(300));
    }
    let roles: Vec<(String, u64)> = from_b["processes"].as_array().map(|ps| ps.iter().map(|p| (p["role"].as_str().unwrap_or("?").to_string(), p["host"].as_u64().unwrap_or(9))).collect()).unwrap_or_default();
    assert!(roles.contains(&("learner".into(), 0)) && roles.contains(&("actor".into(), 1)), "opr stats on host b: {from_b}");
    // Host b's bridge stopped: nothing of b's reaches the main host.
    let bridge_b = pids_of(actors.id(), "bridge");
    assert_eq!(bridge_b.len(), 1, "{bridge_b:?}");
    unsafe { libc::kill(bridge_b[0], libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(1500));
    let before = received_by_main_bridge(&hosts, main.id(), "cl-cross").unwrap();
    std::thread::sleep(Duration::from_secs(3));
    let during = received_by_main_bridge(&hosts, main.id(), "cl-cross").unwrap();
    assert!(during <= before + 2, "traffic reached the main host without host b's bridge: {before} → {during}");
    // Back: host b's chunks flow again.
    unsafe { libc::kill(bridge_b[0], libc::SIGCONT) };
    wait("chunks again after the bridge resumed", &mut || received_by_main_bridge(&hosts, main.id(), "cl-cross").is_some_and(|n| n > during + 100));
    unsafe { libc::kill(main.id() as i32, libc::SIGINT) };
    let _ = finish_within(main.take(), Duration::from_secs(60));
    let b = finish_within(actors.take(), Duration::from_secs(60));
    assert!(b.status.success(), "host b ends when the main host stops the run: {}", String::from_utf8_lossy(&b.stderr));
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

fn stats_on(hosts: &Hosts, pid: u32, run_id: &str) -> Option<Value> {
    let out = hosts.opr_beside(pid, &["stats", "--json", "--run-id", run_id, "--timeout-s", "1"]);
    if !out.status.success() {
        eprintln!("opr stats on pid {pid}: {}", String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout).ok()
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
    let hosts = Hosts::new("junk");
    let dir = tmp("junk");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=2500000"];
    let main = Running(Some(hosts.opr(0, &cluster_args(&hosts, "cl-junk", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let actors = Running(Some(hosts.opr(1, &cluster_args(&hosts, "cl-junk", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    wait_for("chunks from host b", Duration::from_secs(60), &mut || received_by_main_bridge(&hosts, main.id(), "cl-junk").is_some_and(|n| n > 100));
    let config = dir.join("a/config.toml").display().to_string();
    let endpoint = format!("tcp/{}:7447", hosts.addr(0));
    let args: Vec<String> = ["cluster-tool", "junk", &config, "--run-id", "cl-junk", "--host", "b", "--connect", &endpoint, "--rounds", "10"].iter().map(|s| s.to_string()).collect();
    let junk = hosts.opr(1, &args).output().unwrap();
    assert!(junk.status.success(), "{}", String::from_utf8_lossy(&junk.stderr));
    let mut v = Value::Null;
    wait_for("the rejections to show", Duration::from_secs(30), &mut || {
        v = stats_on(&hosts, main.id(), "cl-junk").unwrap_or(Value::Null);
        v["processes"].as_array().into_iter().flatten().any(|p| p["role"] == "bridge" && p["host"] == 0 && p["rejected"].as_object().is_some_and(|r| r.values().map(|n| n.as_u64().unwrap_or(0)).sum::<u64>() >= 40))
    });
    let r = &v["rejected_all_processes"];
    assert!(r["bad_magic"].as_u64().unwrap() >= 10 && r["non_finite"].as_u64().unwrap() >= 10, "{r}");
    let m = summary(&finish_within(main.take(), Duration::from_secs(120)));
    assert!(m["env_steps"].as_u64().unwrap() >= 2_500_000 && m["restarts"] == 0, "{m}");
    assert!(finish_within(actors.take(), Duration::from_secs(60)).status.success());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_link_limited_to_100_mbit_and_cut_for_5_s_the_run_goes_on_and_nothing_acknowledged_is_lost() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = Hosts::new("link");
    let dir = tmp("link");
    let budget = ["--set", "learner.solve_return=0", "--set", "learner.max_env_steps=8000000", "--set", "run.hang_restart_s=0"];
    let main = Running(Some(hosts.opr(0, &cluster_args(&hosts, "cl-link", &dir.join("a"), 0, &budget)).spawn().unwrap()));
    let actors = Running(Some(hosts.opr(1, &cluster_args(&hosts, "cl-link", &dir.join("b"), 1, &budget)).spawn().unwrap()));
    // 100 Mbit/s on b's side of the link (a burst above veth's 64 KiB GSO packets, which tbf would drop).
    let veth_b = format!("vb{}", std::process::id() % 100_000);
    run("ip", &["netns", "exec", &hosts.ns[1], "tc", "qdisc", "add", "dev", &veth_b, "root", "tbf", "rate", "100mbit", "burst", "512kb", "latency", "400ms"]);
    wait_for("chunks from host b", Duration::from_secs(60), &mut || received_by_main_bridge(&hosts, main.id(), "cl-link").is_some_and(|n| n > 100));
    let acked_before = stats_on(&hosts, main.id(), "cl-link").unwrap()["acknowledged_total"].as_u64().unwrap();
    run("ip", &["-n", &hosts.ns[1], "link", "set", &veth_b, "down"]);
    std::thread::sleep(Duration::from_secs(5));
    run("ip", &["-n", &hosts.ns[1], "link", "set", &veth_b, "up"]);
    let after_cut = received_by_main_bridge(&hosts, main.id(), "cl-link").unwrap();
    wait_for("host b's chunks after the cut", Duration::from_secs(60), &mut || received_by_main_bridge(&hosts, main.id(), "cl-link").is_some_and(|n| n > after_cut + 100));
    let v = stats_on(&hosts, main.id(), "cl-link").unwrap();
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

/// Host b runs for a few seconds: did any of its chunks reach the main host?
fn b_gets_through(hosts: &Hosts, main: &Running, run_id: &str, args: Vec<String>) -> bool {
    let before = received_by_main_bridge(hosts, main.id(), run_id).unwrap_or(0);
    let b = Running(Some(hosts.opr(1, &args).spawn().unwrap()));
    let t0 = Instant::now();
    let mut through = false;
    while t0.elapsed() < Duration::from_secs(25) && !through {
        through = received_by_main_bridge(hosts, main.id(), run_id).is_some_and(|n| n > before + 50);
        std::thread::sleep(Duration::from_millis(300));
    }
    drop(b);
    through
}

#[test]
fn a_host_with_a_certificate_of_another_ca_is_refused() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = Hosts::new("tls");
    let dir = tmp("tls");
    let certs = dir.join("certs");
    make_certs(&certs, &hosts);
    let tls = |ca: &str, name: &str| -> Vec<String> {
        let p = |f: String| format!("{:?}", certs.join(f).display().to_string());
        vec![format!("cluster.tls_ca={}", p(format!("{ca}.pem"))), format!("cluster.tls_cert={}", p(format!("{name}.pem"))), format!("cluster.tls_key={}", p(format!("{name}.key"))), "cluster.tls_mutual=true".into()]
    };
    let main = Running(Some(hosts.opr(0, &secured_args(&hosts, "cl-tls", &dir.join("a"), 0, "tls", &tls("ca1", "a"))).spawn().unwrap()));
    wait_for("the main host", Duration::from_secs(60), &mut || received_by_main_bridge(&hosts, main.id(), "cl-tls").is_some());
    assert!(!b_gets_through(&hosts, &main, "cl-tls", secured_args(&hosts, "cl-tls", &dir.join("evil"), 1, "tls", &tls("ca2", "evil"))), "a host with another CA's certificate got through");
    assert!(b_gets_through(&hosts, &main, "cl-tls", secured_args(&hosts, "cl-tls", &dir.join("b"), 1, "tls", &tls("ca1", "b"))), "the host with a certificate of the cluster's CA did not get through");
    drop(main);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_host_outside_the_access_control_list_cannot_publish() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = Hosts::new("acl");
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
    let main = Running(Some(hosts.opr(0, &secured_args(&hosts, "cl-acl", &dir.join("a"), 0, "tcp", &main_sets)).spawn().unwrap()));
    wait_for("the main host", Duration::from_secs(60), &mut || received_by_main_bridge(&hosts, main.id(), "cl-acl").is_some());
    let login = |user: &str| vec![format!("cluster.user={user:?}"), format!("cluster.password=\"secret-{user}\"")];
    assert!(!b_gets_through(&hosts, &main, "cl-acl", secured_args(&hosts, "cl-acl", &dir.join("c"), 1, "tcp", &login("c"))), "a user outside the ACL published");
    assert!(b_gets_through(&hosts, &main, "cl-acl", secured_args(&hosts, "cl-acl", &dir.join("b"), 1, "tcp", &login("b"))), "the user in the ACL could not publish");
    drop(main);
    let _ = std::fs::remove_dir_all(&dir);
}
