//! `opr episodes RUN_DIR`: what a run's replay server stored, read from its MCAP episode log
//! (works on a stopped or crashed run); `--export FILE.mcap` writes the live episodes compacted.
//! Exits with 2 (after printing everything) when damage, not just a torn tail, lost records.

use crate::config::RunConfig;
use anyhow::{Context, Result};
use clap::Args;
use opr_replay::persist;
use opr_replay::store::EpisodeStore;
use serde_json::json;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
pub struct EpisodesArgs {
    /// The run folder (holds config.toml and episodes/).
    run_dir: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Also list every stored episode (seq, target, return, length, success, and the actor process,
    /// agent and episode id that made it).
    #[arg(long)]
    all: bool,
    /// Write the stored episodes to this MCAP file.
    #[arg(long, value_name = "FILE.mcap")]
    export: Option<PathBuf>,
}

pub fn run(a: EpisodesArgs) -> Result<ExitCode> {
    let cfg = RunConfig::load(Some(&a.run_dir.join("config.toml")), &[])?;
    let dir = a.run_dir.join("episodes");
    anyhow::ensure!(dir.is_dir(), "{} has no episode log (was replay.persist off?)", dir.display());
    let (records, reports) = persist::recover(&dir)?;
    let mut store = EpisodeStore::new(cfg.replay.retention, cfg.replay.capacity, cfg.run.seed);
    // As the replay server resumes it: episodes that do not validate for the run (another world's, or values this version refuses) are left out and listed.
    let skipped = store.restore(&records, &cfg.run.world.spec().expect()).map_err(anyhow::Error::msg).with_context(|| format!("rebuilding from {}", dir.display()))?;
    let segments: Vec<_> = reports
        .iter()
        .map(|r| json!({"file": r.path.display().to_string(), "records": r.records, "episodes": r.episodes, "carried": r.carried, "torn_tail": r.torn_tail, "damaged": r.damaged, "indexed": r.indexed}))
        .collect();
    let damaged: Vec<&persist::DamagedRegion> = reports.iter().flat_map(|r| &r.damaged).collect();
    let losing: Vec<_> = damaged.iter().filter(|d| d.loses_records()).collect();
    // Exact where every damaged chunk's index survived, else null (with the known part as a floor).
    let total = |f: fn(&persist::DamagedRegion) -> Option<usize>| (losing.iter().filter_map(|d| f(d)).sum::<usize>(), losing.iter().all(|d| f(d).is_some()));
    let (lost_episodes, episodes_exact) = total(|d| d.episodes_lost);
    let (lost_records, records_exact) = total(|d| d.records_lost);
    let targets: Vec<_> = store
        .tables
        .iter()
        .enumerate()
        .filter(|(_, t)| t.seen)
        .map(|(i, t)| json!({"target": i, "stored": t.len(), "quota": t.quota, "bytes": t.bytes, "mean_return": t.mean_return(), "mean_length": t.mean_length(), "success_share": t.success_share(), "evictions": t.evictions}))
        .collect();
    let mut out = json!({
        "run_dir": a.run_dir.display().to_string(),
        "retention": cfg.replay.retention.name(),
        "capacity": cfg.replay.capacity,
        "stored_total": store.len(),
        "segments": segments,
        "targets": targets,
        "damaged_chunks": losing.len(),
        "damaged_regions": damaged.len(),
        "lost_episodes": episodes_exact.then_some(lost_episodes),
        "lost_episodes_at_least": lost_episodes,
        "lost_records": records_exact.then_some(lost_records),
        "lost_records_at_least": lost_records,
        "torn_tails": reports.iter().filter(|r| r.torn_tail.is_some()).count(),
        "skipped_episodes": skipped.iter().map(|s| json!({"seq": s.seq, "reason": s.reason})).collect::<Vec<_>>(),
    });
    let code = if losing.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(2) };
    if a.all {
        let eps: Vec<_> = store
            .tables
            .iter()
            .flat_map(|t| t.iter_best_first())
            .map(|e| {
                // Who made it: validated when it was stored.
                let v = opr_proto::traj::TrajView::parse(e.bytes.as_bytes(), &opr_proto::traj::Expect::any()).ok();
                let (actor, agent, episode_id) = v.map_or((None, None, None), |v| (Some(v.header.actor_id), v.agent_ids().first().copied(), v.episode_ids().first().copied()));
                json!({"seq": e.seq, "target": e.target, "return": e.episode_return, "length": e.len, "success": e.success, "actor": actor, "agent": agent, "episode_id": episode_id})
            })
            .collect();
        out["episodes"] = json!(eps);
    }
    if let Some(path) = &a.export {
        let n = persist::export(&store, path)?;
        out["exported"] = json!({"file": path.display().to_string(), "episodes": n});
    }
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
        return Ok(code);
    }
    println!("{}: {} episodes stored ({} retention, capacity {})", a.run_dir.display(), store.len(), cfg.replay.retention.name(), cfg.replay.capacity);
    for s in &reports {
        let torn = s.torn_tail.as_deref().map(|t| format!(", torn tail skipped: {t}")).unwrap_or_default();
        let carried = if s.carried > 0 { format!(" ({} of them carried from older segments)", s.carried) } else { String::new() };
        println!("  {}: {} records, {} episodes{carried}{torn}", s.path.display(), s.records, s.episodes);
        for d in &s.damaged {
            println!("    {d}");
        }
    }
    if !losing.is_empty() {
        let floor = |exact: bool| if exact { "" } else { "at least " };
        println!(
            "DAMAGED LOG: {} chunk(s) unreadable, {}{lost_records} records and {}{lost_episodes} episodes lost (the rest was recovered)",
            losing.len(),
            floor(records_exact),
            floor(episodes_exact)
        );
    }
    if let Some(first) = skipped.first() {
        println!("{} logged episode(s) left out: they do not validate as this run's episodes (the first, seq {}: {})", skipped.len(), first.seq, first.reason);
    }
    println!("{:>6} {:>8} {:>8} {:>11} {:>11} {:>8}", "target", "stored", "quota", "mean ret", "mean len", "success");
    for (i, t) in store.tables.iter().enumerate().filter(|(_, t)| t.seen) {
        println!("{i:>6} {:>8} {:>8} {:>11.2} {:>11.1} {:>7.0}%", t.len(), t.quota, t.mean_return(), t.mean_length(), 100.0 * t.success_share());
    }
    if let Some(eps) = out["episodes"].as_array() {
        for e in eps {
            println!("  {e}");
        }
    }
    if let Some(x) = out.get("exported") {
        println!("exported {} episodes to {}", x["episodes"], x["file"]);
    }
    Ok(code)
}
