//! `opr tune`: which packing of a run's processes trains fastest on this machine. Tries a few
//! packings — actor processes (so agents per process), rollouts per learner update, learner threads
//! — one knob at a time, each for a short real run of `opr up`, prints frames/s and policy lag per
//! packing, and writes the fastest whose policy lag stays near the config's own into a config.

use crate::config::RunConfig;
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

#[derive(clap::Args)]
pub struct TuneArgs {
    /// Run config to tune (default: deploy/cartpole.toml when present, else built-in defaults).
    pub config: Option<PathBuf>,
    /// Override a config key for every trial, e.g. --set run.agents=64 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Seconds each packing trains.
    #[arg(long, default_value_t = 8.0)]
    pub seconds: f64,
    /// Where to write the config with the best packing (default: the config's name with -tuned,
    /// beside it — deploy/cartpole-tuned.toml for the default config — or tuned.toml with built-in
    /// defaults). The --set keys are written too.
    #[arg(long, conflicts_with = "apply")]
    pub out: Option<PathBuf>,
    /// Write the best packing into CONFIG itself (its comments and other keys are kept).
    #[arg(long, requires = "config")]
    pub apply: bool,
    /// Print one JSON object (the trials, the best, the file written) instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// One way to pack a run onto this machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Packing {
    pub actor_procs: usize,
    pub rollouts_per_update: usize,
    pub learner_threads: usize,
}

impl Packing {
    fn overrides(&self) -> [String; 3] {
        [format!("run.actor_procs={}", self.actor_procs), format!("learner.rollouts_per_update={}", self.rollouts_per_update), format!("run.learner_threads={}", self.learner_threads)]
    }
}

#[derive(Clone, Debug)]
pub struct Trial {
    pub packing: Packing,
    /// Env steps trained per second after the first quarter of the trial (start-up left out).
    pub frames_per_s: f64,
    /// In learner updates.
    pub policy_lag: f64,
    /// The lag in rounds of every agent's rollout (updates × rollouts per update / agents): a
    /// smaller batch makes more updates of the same data, so its lag in updates is not staler.
    pub lag_rounds: f64,
    pub env_steps: u64,
}

/// A trial's lag (in rounds) may exceed the config's own packing's by a quarter (or reach 1.5):
/// faster at the price of staler data is not better.
fn lag_limit(baseline: &Trial) -> f64 {
    (baseline.lag_rounds * 1.25).max(1.5)
}

/// The fastest trial whose lag is within the limit (the baseline always is).
pub fn best(trials: &[Trial]) -> &Trial {
    let limit = lag_limit(&trials[0]);
    trials.iter().filter(|t| t.lag_rounds <= limit).max_by(|a, b| a.frames_per_s.total_cmp(&b.frames_per_s)).unwrap_or(&trials[0])
}

/// Env steps per second over `metrics.csv`'s rows after `warmup_s` of the run (None: too few rows).
fn steady_rate(run_dir: &Path, warmup_s: f64) -> Option<f64> {
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).ok()?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').collect();
    let (w, e) = (header.iter().position(|h| *h == "wall_s")?, header.iter().position(|h| *h == "env_steps")?);
    let rows: Vec<(f64, f64)> = lines.filter_map(|l| {
        let f: Vec<&str> = l.split(',').collect();
        Some((f.get(w)?.parse().ok()?, f.get(e)?.parse().ok()?))
    }).filter(|&(wall, _)| wall >= warmup_s).collect();
    let (first, last) = (rows.first()?, rows.last()?);
    (last.0 - first.0 > 0.5).then(|| (last.1 - first.1) / (last.0 - first.0))
}

fn dedup(mut v: Vec<usize>) -> Vec<usize> {
    v.sort_unstable();
    v.dedup();
    v
}

/// Runs the packing for `seconds` (a fresh run in a temporary folder) and reads its summary.
fn trial(file: Option<&Path>, set: &[String], p: Packing, seconds: f64, n: usize, interrupted: &AtomicBool) -> Result<Trial> {
    let dir = std::env::temp_dir().join(format!("opr-tune-{}", std::process::id()));
    let mut overrides = set.to_vec();
    overrides.extend([
        format!("run.runs_dir={:?}", dir.display().to_string()),
        format!("run.id=\"tune-{}-{n}\"", std::process::id()),
        "learner.solve_return=0".into(),
        "learner.max_env_steps=1000000000000".into(),
        "run.dir=\"\"".into(),
    ]);
    overrides.extend(p.overrides());
    let cfg = RunConfig::load(file, &overrides)?;
    let (stop, timed_out) = (AtomicBool::new(false), AtomicBool::new(false));
    let ran = std::thread::scope(|s| {
        s.spawn(|| {
            let t0 = std::time::Instant::now();
            while !stop.load(Ordering::Relaxed) && !interrupted.load(Ordering::Relaxed) && t0.elapsed().as_secs_f64() < seconds {
                std::thread::sleep(Duration::from_millis(50));
            }
            timed_out.store(!stop.swap(true, Ordering::Relaxed), Ordering::Relaxed);
        });
        let r = crate::launcher::up(&cfg, crate::launcher::HostRole::Main, &stop, false, false);
        stop.store(true, Ordering::Relaxed);
        r
    });
    // Stopped when its time was up, the run leaves its (partial) summary and says so by an error.
    let summary = match ran {
        Ok(s) => Ok(s),
        Err(e) if timed_out.load(Ordering::Relaxed) => std::fs::read_to_string(cfg.run_dir().join("summary.json")).map_err(|_| e).and_then(|t| serde_json::from_str::<Value>(&t).map_err(anyhow::Error::from)),
        Err(e) => Err(e),
    };
    let steady = steady_rate(&cfg.run_dir(), seconds / 4.0);
    let _ = std::fs::remove_dir_all(&dir);
    if interrupted.load(Ordering::Relaxed) {
        bail!("interrupted");
    }
    let summary = summary?;
    let num = |k: &str| summary[k].as_f64().with_context(|| format!("the run's summary has no {k}: {summary}"));
    let policy_lag = num("mean_policy_lag")?;
    let frames_per_s = steady.unwrap_or(num("frames_per_s")?);
    Ok(Trial { packing: p, frames_per_s, policy_lag, lag_rounds: policy_lag * p.rollouts_per_update as f64 / cfg.run.agents as f64, env_steps: summary["env_steps"].as_u64().unwrap_or(0) })
}

const NOTE: &str = "# opr tune: ";

/// The config file written: `file`'s text (or an empty one) with the `--set` keys and the
/// packing's keys set, and a first line saying what was measured (replacing an earlier tune's).
fn tuned_toml(file: Option<&Path>, set: &[String], p: &Packing, note: &str) -> Result<String> {
    let text = match file {
        Some(f) => std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?,
        None => String::new(),
    };
    let text = match text.strip_prefix(NOTE) {
        Some(rest) => rest.split_once('\n').map_or("", |(_, r)| r).to_string(),
        None => text,
    };
    let mut doc: toml_edit::DocumentMut = text.parse().with_context(|| format!("{} is not TOML", file.map_or("the config".into(), |f| f.display().to_string())))?;
    let mut put = |path: &[&str], mut v: toml_edit::Value| -> Result<()> {
        let (key, tables) = path.split_last().context("an empty key")?;
        let mut item = doc.as_item_mut();
        for t in tables {
            if item.get(t).is_none_or(|i| !i.is_table_like()) {
                item[t] = toml_edit::table();
            }
            item = &mut item[t];
        }
        // The line's own comment stays (`actor_procs = 0  # one per core` keeps its note).
        if let Some(decor) = item.get(key).and_then(toml_edit::Item::as_value).map(|old| old.decor().clone()) {
            *v.decor_mut() = decor;
        }
        item[key] = toml_edit::Item::Value(v);
        Ok(())
    };
    for kv in set {
        let (key, value) = kv.split_once('=').with_context(|| format!("--set {kv:?}: expected key=value"))?;
        let v = value.trim().parse::<toml_edit::Value>().unwrap_or_else(|_| toml_edit::Value::from(value.trim()));
        put(&key.trim().split('.').collect::<Vec<_>>(), v)?;
    }
    put(&["run", "actor_procs"], (p.actor_procs as i64).into())?;
    put(&["run", "learner_threads"], (p.learner_threads as i64).into())?;
    put(&["learner", "rollouts_per_update"], (p.rollouts_per_update as i64).into())?;
    Ok(format!("{NOTE}{note}\n{doc}"))
}

/// Writes `text` to `out` only once it loads as a config: a temporary file beside it, checked,
/// then renamed over `out` (the user's config is never left half-written or invalid).
fn write_checked(out: &Path, text: &str) -> Result<()> {
    let tmp = out.with_extension("toml.tune-tmp");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    if let Err(e) = RunConfig::load(Some(&tmp), &[]) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("the tuned config for {} does not load", out.display())));
    }
    std::fs::rename(&tmp, out).with_context(|| format!("cannot write {}", out.display()))
}

/// `interrupted`: Ctrl-C (the trial under way stops and cleans up, then the tune ends).
pub fn run(args: TuneArgs, interrupted: &AtomicBool) -> Result<()> {
    let default = PathBuf::from("deploy/cartpole.toml");
    let file = args.config.clone().or_else(|| (!args.apply && default.exists()).then_some(default));
    if args.seconds < 1.0 {
        bail!("--seconds {}: give each packing at least 1 s", args.seconds);
    }
    let base = RunConfig::load(file.as_deref(), &args.set)?;
    if base.cluster.enabled() {
        bail!("opr tune packs one host's run; this config has a [cluster] (tune a copy without it on one of its hosts)");
    }
    let (agents, cores) = (base.run.agents, std::thread::available_parallelism().map_or(1, |n| n.get()));
    let baseline = Packing { actor_procs: base.actor_procs(), rollouts_per_update: base.learner.rollouts_per_update, learner_threads: base.run.learner_threads };
    let bar = indicatif::ProgressBar::new(0).with_style(indicatif::ProgressStyle::with_template("opr tune [{bar:20}] {pos}/{len} {msg}").expect("template"));
    let mut trials: Vec<Trial> = Vec::new();
    let run_one = |p: Packing, trials: &mut Vec<Trial>| -> Result<()> {
        if trials.iter().any(|t| t.packing == p) {
            return Ok(());
        }
        bar.set_message(format!("{} actor processes, {} rollouts per update, {} learner threads", p.actor_procs, p.rollouts_per_update, p.learner_threads));
        match trial(file.as_deref(), &args.set, p, args.seconds, trials.len(), interrupted) {
            Ok(t) if trials.is_empty() && t.frames_per_s <= 0.0 => bail!("the config's own packing trained no frames in {} s: give it more --seconds", args.seconds),
            Ok(t) => trials.push(t),
            Err(e) if interrupted.load(Ordering::Relaxed) => return Err(e),
            // A packing the config refuses (more processes than agents, say) is skipped, not fatal.
            Err(e) if trials.is_empty() => return Err(e.context("the config's own packing did not run")),
            Err(e) => bar.suspend(|| eprintln!("opr tune: {p:?} skipped: {e:#}")),
        }
        bar.inc(1);
        Ok(())
    };
    // One knob at a time, each from the best so far: processes, then batch, then threads.
    bar.set_length(7);
    run_one(baseline, &mut trials)?;
    for procs in dedup(vec![1, cores, 2 * cores, baseline.actor_procs]).into_iter().filter(|&n| n <= agents) {
        run_one(Packing { actor_procs: procs, ..baseline }, &mut trials)?;
    }
    let b = best(&trials).packing;
    for rollouts in dedup(vec![(agents / 2).max(1), agents, 2 * agents]) {
        run_one(Packing { rollouts_per_update: rollouts, ..b }, &mut trials)?;
    }
    let b = best(&trials).packing;
    for threads in dedup(vec![1, cores.min(2)]) {
        run_one(Packing { learner_threads: threads, ..b }, &mut trials)?;
    }
    bar.finish_and_clear();
    let (won, first) = (best(&trials).clone(), trials[0].clone());
    let out = match (&args.out, args.apply, &file) {
        (Some(o), _, _) => o.clone(),
        (None, true, Some(f)) => f.clone(),
        (None, _, Some(f)) => f.with_file_name(format!("{}-tuned.toml", f.file_stem().map_or("config".into(), |s| s.to_string_lossy()))),
        (None, _, None) => PathBuf::from("tuned.toml"),
    };
    let note = format!(
        "{:.0} frames/s, policy lag {:.2} ({:.2}x the config's own packing, {:.0} frames/s), {} s per packing on {cores} cores",
        won.frames_per_s,
        won.policy_lag,
        won.frames_per_s / first.frames_per_s,
        first.frames_per_s,
        args.seconds
    );
    write_checked(&out, &tuned_toml(file.as_deref(), &args.set, &won.packing, &note)?)?;
    if args.json {
        let row = |t: &Trial| json!({"actor_procs": t.packing.actor_procs, "agents_per_process": agents.div_ceil(t.packing.actor_procs), "rollouts_per_update": t.packing.rollouts_per_update, "learner_threads": t.packing.learner_threads, "frames_per_s": t.frames_per_s, "policy_lag": t.policy_lag, "lag_rounds": t.lag_rounds, "env_steps": t.env_steps});
        let v: Value = json!({"trials": trials.iter().map(row).collect::<Vec<_>>(), "best": row(&won), "lag_limit": lag_limit(&first), "written": out.display().to_string(), "seconds_per_packing": args.seconds, "cores": cores});
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("{:>11} {:>11} {:>15} {:>15} {:>10} {:>10} {:>10} {:>8}", "actor procs", "agents/proc", "rollouts/update", "learner threads", "frames/s", "lag (upd)", "lag (rnd)", "vs own");
    for t in &trials {
        let mark = if t.packing == won.packing { "  ← best" } else if t.lag_rounds > lag_limit(&first) { "  (lag too high)" } else { "" };
        println!("{:>11} {:>11} {:>15} {:>15} {:>10.0} {:>10.2} {:>10.2} {:>7.2}x{mark}", t.packing.actor_procs, agents.div_ceil(t.packing.actor_procs), t.packing.rollouts_per_update, t.packing.learner_threads, t.frames_per_s, t.policy_lag, t.lag_rounds, t.frames_per_s / first.frames_per_s);
    }
    println!("first row: the config's own packing; frames/s after the first quarter of each run; lag in updates and in rounds of all agents' rollouts\nbest: the most frames/s with a lag of at most {:.2} rounds\nwrote {}", lag_limit(&first), out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(procs: usize, fps: f64, lag: f64) -> Trial {
        Trial { packing: Packing { actor_procs: procs, rollouts_per_update: 32, learner_threads: 1 }, frames_per_s: fps, policy_lag: lag, lag_rounds: lag, env_steps: 0 }
    }

    #[test]
    fn the_best_packing_is_the_fastest_whose_lag_stays_near_the_configs_own() {
        // The fastest one lags 3 updates against the config's 1: it loses to the next fastest.
        let trials = [t(2, 100.0, 1.0), t(1, 120.0, 1.4), t(4, 200.0, 3.0)];
        assert_eq!(best(&trials).packing.actor_procs, 1);
        // A config whose own packing lags 2: up to 2.5 is allowed.
        let trials = [t(2, 100.0, 2.0), t(4, 150.0, 2.5), t(8, 160.0, 2.6)];
        assert_eq!(best(&trials).packing.actor_procs, 4);
        // Nothing faster: the config's own.
        assert_eq!(best(&[t(2, 100.0, 1.0), t(1, 90.0, 1.0)]).packing.actor_procs, 2);
    }

    #[test]
    fn the_tuned_config_keeps_the_given_ones_text_and_sets_the_packing() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("c.toml");
        std::fs::write(&f, "# my run\n[run]\nagents = 32 # A3C\nactor_procs = 0   # per core\n\n[learner]\nhidden = 64\n").unwrap();
        let p = Packing { actor_procs: 4, rollouts_per_update: 16, learner_threads: 2 };
        let text = tuned_toml(Some(&f), &["run.seed=7".into(), "learner.a2c.lr=0.01".into()], &p, "note").unwrap();
        assert!(text.starts_with("# opr tune: note\n# my run\n") && text.contains("agents = 32 # A3C") && text.contains("hidden = 64"), "{text}");
        assert!(text.contains("actor_procs = 4   # per core"), "{text}");
        let out = dir.path().join("tuned.toml");
        std::fs::write(&out, &text).unwrap();
        let cfg = RunConfig::load(Some(&out), &[]).unwrap();
        assert_eq!((cfg.run.actor_procs, cfg.learner.rollouts_per_update, cfg.run.learner_threads, cfg.run.agents), (4, 16, 2, 32));
        // The --set keys the trials ran with are in it too.
        assert_eq!((cfg.run.seed, cfg.learner.a2c.lr), (7, 0.01));
        // A second tune replaces the first one's note.
        let again = tuned_toml(Some(&out), &[], &p, "second").unwrap();
        assert!(again.starts_with("# opr tune: second\n# my run\n"), "{again}");
        // Without a config: only the packing's keys.
        let bare = tuned_toml(None, &[], &p, "n").unwrap();
        std::fs::write(&out, &bare).unwrap();
        assert_eq!(RunConfig::load(Some(&out), &[]).unwrap().run.actor_procs, 4);
    }
}
