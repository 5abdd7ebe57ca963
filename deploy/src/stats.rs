//! `opr stats`: the live replay server's tables, totals, rates and rejections, plus what every
//! process of the run reports on the status topic.

use anyhow::{bail, Context, Result};
use opr_proto::bus::Bus;
use opr_proto::stats::{StatsReply, StatsRequest};
use opr_proto::status::{ProcessStatus, Role};
use opr_proto::{RejectCounts, RejectReason};
use opr_replay::store::Retention;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

/// Asks the replay server of `run_id` for its stats, which also list every process it hears on the
/// status topic. Leaves nothing behind in shared memory when the run is not live.
pub fn query(run_id: &str, timeout: Duration) -> Result<Value> {
    let result = ask(run_id, timeout);
    // The node's own management file stays once the node is gone; a run that holds its locks is
    // left alone (it may be creating its files right now).
    opr_proto::bus::remove_run_files_if_unused(run_id);
    result
}

fn ask(run_id: &str, timeout: Duration) -> Result<Value> {
    let bus = Bus::open(run_id, &format!("stats-{}", std::process::id()))?;
    // Only what a replay server made: nothing is created here, so nothing is left behind.
    let (client, wake) = bus.existing_stats_client().map_err(|e| anyhow::anyhow!("no replay server answered for run {run_id:?}: none is up ({e}); is `opr up` (or `opr replay`) running with that run id?"))?;
    let pending = client.send_copy(StatsRequest::new()).map_err(|e| anyhow::anyhow!("cannot send a stats request: {e:?}"))?;
    let _ = wake.notify();
    let deadline = Instant::now() + timeout;
    let reply: StatsReply = loop {
        if let Some(r) = pending.receive().map_err(|e| anyhow::anyhow!("stats reply: {e:?}"))? {
            break *r.payload();
        }
        if Instant::now() > deadline {
            bail!("no replay server answered for run {run_id:?} within {timeout:?}: is `opr up` (or `opr replay`) running with that run id?");
        }
        std::thread::sleep(Duration::from_micros(500));
    };
    reply.validate().map_err(|r| anyhow::anyhow!("stats reply rejected: {r}"))?;
    let mut procs: Vec<(ProcessStatus, u32)> = reply.process_list().filter(|(p, _)| p.validate().is_ok()).map(|(p, age)| (*p, age)).collect();
    procs.sort_by_key(|(p, _)| (p.role, p.index, p.pid));
    Ok(to_json(run_id, &reply, &procs))
}

fn rejects_json(counts: &RejectCounts) -> Value {
    Value::Object(RejectReason::ALL.iter().map(|r| (r.as_str().to_string(), json!(counts.get(*r)))).collect())
}

pub fn to_json(run_id: &str, r: &StatsReply, procs: &[(ProcessStatus, u32)]) -> Value {
    let targets: Vec<Value> = r
        .targets
        .iter()
        .enumerate()
        .filter(|(_, t)| t.seen != 0)
        .map(|(i, t)| {
            json!({
                "target": i, "stored": t.stored, "quota": t.quota, "bytes": t.bytes,
                "mean_return": t.mean_return, "mean_length": t.mean_length, "success_share": t.success_share,
                "evictions": t.evictions, "offered": t.offered,
            })
        })
        .collect();
    let mut all = r.rejects();
    let processes: Vec<Value> = procs
        .iter()
        .map(|(p, age_ms)| {
            let counts = RejectCounts(p.rejected);
            if p.role != Role::Replay as u32 {
                all.add(&counts);
            }
            json!({
                "role": Role::from_u32(p.role).map(Role::as_str).unwrap_or("?"), "index": p.index, "pid": p.pid, "host": p.host,
                "env_steps": p.env_steps, "updates": p.updates, "episodes": p.episodes, "frames_per_s": p.frames_per_s,
                "mean_return": p.mean_return, "policy_lag": p.policy_lag, "rss_mb": p.rss_bytes as f64 / 1048576.0,
                "rejected": rejects_json(&counts), "heartbeat_age_s": *age_ms as f64 / 1000.0, "restarts": p.restarts,
            })
        })
        .collect();
    json!({
        "run_id": run_id,
        "retention": Retention::from_u16(r.retention).map(Retention::name).unwrap_or("?"),
        "capacity": r.capacity,
        "targets_seen": r.num_targets,
        "stored_total": r.stored_total,
        "bytes_total": r.bytes_total,
        "inserts_total": r.inserts_total,
        "acknowledged_total": r.acknowledged_total,
        "samples_total": r.samples_total,
        "sampled_steps_total": r.sampled_steps_total,
        "insert_rate": r.insert_rate,
        "sample_rate": r.sample_rate,
        "uptime_s": r.uptime_s,
        "transitions_stored": r.transitions_stored,
        "transitions_inserted": r.transitions_inserted,
        "transitions_capacity": r.transitions_capacity,
        "targets": targets,
        "rejected": rejects_json(&r.rejects()),
        "rejected_all_processes": rejects_json(&all),
        "rejected_total": all.total(),
        "processes": processes,
        "hosts": hosts_json(procs),
    })
}

/// Hosts of the run: those with processes in the table and those the main host's bridge saw join
/// (by index in `cluster.hosts`; 0 is the main host). Present: by the bridge's liveliness count
/// where there is a bridge, else while a process of it was heard in the last 5 s.
fn hosts_json(procs: &[(ProcessStatus, u32)]) -> Value {
    use opr_proto::status::MAX_HOSTS;
    let bridge = procs.iter().find(|(p, _)| p.role == Role::Bridge as u32 && p.host == 0).map(|(p, _)| p);
    let hosts: std::collections::BTreeSet<usize> = procs
        .iter()
        .map(|(p, _)| p.host as usize)
        .filter(|&h| h < MAX_HOSTS)
        .chain(bridge.into_iter().flat_map(|b| (0..MAX_HOSTS).filter(|&h| b.host_joins[h] > 0)))
        .collect();
    let rows: Vec<Value> = hosts
        .into_iter()
        .map(|h| {
            let ages: Vec<u32> = procs.iter().filter(|(p, _)| p.host as usize == h).map(|(_, age)| *age).collect();
            let heard = ages.iter().min().map(|&a| a as f64 / 1000.0);
            let present = match bridge {
                Some(b) => b.host_joins[h] > b.host_leaves[h],
                None => heard.is_some_and(|s| s < 5.0),
            };
            let (joins, leaves) = bridge.map_or((Value::Null, Value::Null), |b| (json!(b.host_joins[h]), json!(b.host_leaves[h])));
            json!({"host": h, "present": present, "processes": ages.len(), "heard_s_ago": heard, "joins": joins, "leaves": leaves})
        })
        .collect();
    Value::Array(rows)
}

/// The human-readable table.
pub fn render(v: &Value) -> String {
    let mut s = String::new();
    let f = |x: &Value| x.as_f64().unwrap_or(0.0);
    let u = |x: &Value| x.as_u64().unwrap_or(0);
    s += &format!(
        "run {}   retention {}   capacity {}   up {:.0}s\n\n",
        v["run_id"].as_str().unwrap_or("?"),
        v["retention"].as_str().unwrap_or("?"),
        v["capacity"],
        f(&v["uptime_s"])
    );
    s += &format!("{:>6} {:>8} {:>8} {:>10} {:>11} {:>11} {:>8} {:>9}\n", "target", "stored", "quota", "MiB", "mean ret", "mean len", "success", "evicted");
    for t in v["targets"].as_array().into_iter().flatten() {
        s += &format!(
            "{:>6} {:>8} {:>8} {:>10.2} {:>11.2} {:>11.1} {:>7.0}% {:>9}\n",
            u(&t["target"]), u(&t["stored"]), u(&t["quota"]), f(&t["bytes"]) / 1048576.0, f(&t["mean_return"]), f(&t["mean_length"]), 100.0 * f(&t["success_share"]), u(&t["evictions"])
        );
    }
    s += &format!(
        "{:>6} {:>8} {:>8} {:>10.2}\n\ninserts {} ({:.1}/s)   sampled {} episodes ({:.1}/s), {} steps\n",
        "total",
        u(&v["stored_total"]),
        u(&v["capacity"]),
        f(&v["bytes_total"]) / 1048576.0,
        v["inserts_total"],
        f(&v["insert_rate"]),
        v["samples_total"],
        f(&v["sample_rate"]),
        v["sampled_steps_total"]
    );
    if u(&v["transitions_capacity"]) > 0 {
        s += &format!("transitions (DQN) {} of {} kept, {} ever\n", u(&v["transitions_stored"]), u(&v["transitions_capacity"]), u(&v["transitions_inserted"]));
    }
    let rejected: Vec<String> = v["rejected_all_processes"]
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(_, n)| n.as_u64().unwrap_or(0) > 0)
        .map(|(k, n)| format!("{k}={n}"))
        .collect();
    s += &format!("rejected messages: {}\n", if rejected.is_empty() { "none".to_string() } else { rejected.join(" ") });
    if v["hosts"].as_array().is_some_and(|h| h.len() > 1 || h.iter().any(|h| !h["joins"].is_null())) {
        s += "\nhost  present  processes  joined  left\n";
        for h in v["hosts"].as_array().into_iter().flatten() {
            let yes = if h["present"] == true { "yes" } else { "no" };
            s += &format!("{:>4}  {yes:>7}  {:>9}  {:>6}  {:>4}\n", u(&h["host"]), u(&h["processes"]), u(&h["joins"]), u(&h["leaves"]));
        }
    }
    s += "\nprocess     pid      steps    frames/s   rss MiB  rejected  heard\n";
    for p in v["processes"].as_array().into_iter().flatten() {
        let name = if p["role"] == "actor" { format!("actor-{}", p["index"]) } else { p["role"].as_str().unwrap_or("?").to_string() };
        let rej: u64 = p["rejected"].as_object().into_iter().flatten().map(|(_, n)| n.as_u64().unwrap_or(0)).sum();
        s += &format!("{name:<10} {:>6} {:>10} {:>11.0} {:>9.1} {:>9} {:>5.1}s ago\n", u(&p["pid"]), u(&p["env_steps"]), f(&p["frames_per_s"]), f(&p["rss_mb"]), rej, f(&p["heartbeat_age_s"]));
    }
    s
}

/// The newest run folder's id under `runs_dir` (for `opr stats` without `--run-id`).
pub fn newest_run(runs_dir: &std::path::Path) -> Result<String> {
    let mut best: Option<(std::time::SystemTime, String)> = None;
    for e in std::fs::read_dir(runs_dir).with_context(|| format!("no run folder {}: pass --run-id", runs_dir.display()))?.flatten() {
        let cfg = e.path().join("config.toml");
        if let Ok(m) = cfg.metadata().and_then(|m| m.modified()) {
            if best.as_ref().is_none_or(|(t, _)| m > *t) {
                best = Some((m, e.file_name().to_string_lossy().to_string()));
            }
        }
    }
    best.map(|(_, id)| id).with_context(|| format!("no runs in {}: pass --run-id", runs_dir.display()))
}
