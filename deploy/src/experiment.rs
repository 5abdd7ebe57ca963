//! `opr experiment <sweep>.toml`: runs methods × memory sizes × seeds of a curriculum config,
//! evaluates every weight snapshot (π sampled, or greedy) on every learned target, writes the success matrix
//! (`matrix.csv`), a Markdown table in the shape of seed 000's Table I (`table.md`), and plots:
//! per run, success per target over training with the current target shaded (`curves-<run>.png`,
//! like the paper's Figs. 2–3), and AS against stage per method (`as.png`).
//!
//! Runs are `opr up` child processes, one at a time; a run whose `summary.json` says it finished
//! every stage is not trained again, and evaluations are cached in `<run>/eval.csv`, so an
//! interrupted experiment continues where it stopped.

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use opr_actor::evaluate::{evaluate_policy, EvalPolicy, EvalResult};
use opr_actor::pool::Policy;
use opr_learner::net::Model;
use opr_learner::worker::{load_snapshot, SnapshotEntry, Summary};
use plotters::prelude::*;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct ExperimentArgs {
    /// Sweep file (TOML): an [experiment] section (curriculum runs), a [comparison] section
    /// (algorithms × seeds on one task, seed 001's Table I) or an [ablation] section (variants of
    /// one config × seeds, evaluated on held-out worlds, HiNL's Table 2).
    pub sweep: PathBuf,
    /// Output folder (default: <runs_dir of the base config>/<sweep file name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only evaluate and tabulate runs that exist; train nothing.
    #[arg(long)]
    pub no_train: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    experiment: Sweep,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sweep {
    /// The run config every run starts from (relative to the sweep file).
    base: PathBuf,
    /// Methods: none, opr, ewc, ewc_online, gdm, fifo; `name@M` pins the memory size of one entry.
    methods: Vec<String>,
    /// Memory sizes m (episodes) for the methods with a memory that do not pin one.
    #[serde(default = "default_memory")]
    memory: Vec<usize>,
    #[serde(default = "default_seeds")]
    seeds: Vec<u64>,
    /// Evaluation episodes per target at the end of each stage (the matrix).
    #[serde(default = "default_eval")]
    eval_episodes: usize,
    /// Evaluation episodes per target at the other snapshots (the curves).
    #[serde(default = "default_curve")]
    curve_episodes: usize,
    /// Step limit of an evaluation episode.
    #[serde(default = "default_eval_steps")]
    eval_max_steps: usize,
    /// How evaluation picks actions: "sampled" (default: from π, the policy as trained; a
    /// memoryless navigation policy's argmax loops, see [`EvalPolicy`]) or "greedy" (argmax π).
    #[serde(default = "default_eval_policy")]
    eval_policy: EvalPolicy,
    /// Overrides for every run (`key=value`, as with --set).
    #[serde(default)]
    set: Vec<String>,
}

fn default_memory() -> Vec<usize> {
    vec![50_000, 30_000, 5_000, 2_000]
}
fn default_seeds() -> Vec<u64> {
    vec![1]
}
fn default_eval() -> usize {
    100
}
fn default_curve() -> usize {
    32
}
fn default_eval_steps() -> usize {
    200
}
fn default_eval_policy() -> EvalPolicy {
    EvalPolicy::Sampled
}

/// One run of the sweep.
#[derive(Clone, Debug)]
pub struct RunSpec {
    method: opr_learner::curriculum::Method,
    memory: Option<usize>,
    seed: u64,
}

impl RunSpec {
    fn label(&self) -> String {
        match self.memory {
            Some(m) if m % 1000 == 0 => format!("{} {}k", self.method.name(), m / 1000),
            Some(m) => format!("{} {m}", self.method.name()),
            None => self.method.name().to_string(),
        }
    }
    fn dir_name(&self) -> String {
        let mem = self.memory.map(|m| format!("-m{m}")).unwrap_or_default();
        format!("{}{mem}-s{}", self.method.name(), self.seed)
    }
    fn overrides(&self) -> Vec<String> {
        let mut o = vec![format!("learner.curriculum.method={:?}", self.method.name()), format!("run.seed={}", self.seed)];
        if let Some(m) = self.memory {
            o.push(format!("replay.capacity={m}"));
        }
        if let Some(r) = self.method.retention() {
            o.push(format!("replay.retention={r:?}"));
        }
        o
    }
}

fn parse_method(s: &str) -> Result<opr_learner::curriculum::Method> {
    let v = toml::Value::String(s.to_string());
    v.try_into().map_err(|_| anyhow::anyhow!("unknown method {s:?} (none, opr, ewc, ewc_online, gdm, fifo)"))
}

fn expand(sweep: &Sweep) -> Result<Vec<RunSpec>> {
    let mut runs = Vec::new();
    for entry in &sweep.methods {
        let (name, pinned) = match entry.split_once('@') {
            Some((n, m)) => (n, Some(m.parse::<usize>().with_context(|| format!("methods: {entry:?}: memory after @ must be a number of episodes"))?)),
            None => (entry.as_str(), None),
        };
        let method = parse_method(name)?;
        let memories: Vec<Option<usize>> = match (method.replays(), pinned) {
            (false, _) => vec![None],
            (true, Some(m)) => vec![Some(m)],
            (true, None) => sweep.memory.iter().map(|&m| Some(m)).collect(),
        };
        for memory in memories {
            for &seed in &sweep.seeds {
                runs.push(RunSpec { method, memory, seed });
            }
        }
    }
    if runs.is_empty() {
        bail!("experiment.methods is empty");
    }
    Ok(runs)
}

/// One evaluated point: a snapshot on one target.
#[derive(Clone, Debug)]
struct Point {
    snap: SnapshotEntry,
    result: EvalResult,
    /// The stage's last snapshot (the matrix uses these).
    last: bool,
}

fn read_snapshots(run_dir: &Path) -> Result<Vec<SnapshotEntry>> {
    let path = run_dir.join("snapshots/index.jsonl");
    let (snaps, torn) = opr_learner::snapshot::read_index(run_dir).with_context(|| format!("{}: no snapshots (did the run finish?)", path.display()))?;
    if let Some(first) = torn.first() {
        tracing::warn!("{}: {} line(s) torn by a kill skipped (the first: {first:?})", path.display(), torn.len());
    }
    Ok(snaps)
}

/// Evaluates every snapshot of a run on every target learned by then (cached in eval.csv).
fn evaluate_run(run_dir: &Path, cfg: &crate::config::RunConfig, sweep: &Sweep, bar: &ProgressBar) -> Result<Vec<Point>> {
    let snaps = read_snapshots(run_dir)?;
    let order = &cfg.learner.curriculum.targets;
    let per_stage = cfg.learner.curriculum.snapshots_per_target;
    let cache_path = run_dir.join("eval.csv");
    let mut cache = read_eval_cache(&cache_path)?;
    let mut policy = evaluated_policy(Model::new(cfg.net(), 0)?, cfg.learner.algorithm);
    let mut points = Vec::new();
    for snap in snaps {
        let last = snap.point == per_stage;
        let episodes = if last { sweep.eval_episodes } else { sweep.curve_episodes };
        let mut loaded = false;
        for &target in &order[..=snap.stage.min(order.len() - 1)] {
            // The step limit is part of what was evaluated (as in a comparison's cache).
            let key = (format!("{}@{}", snap.file, sweep.eval_max_steps), target);
            let result = match cache.get(&key).filter(|r| r.episodes == episodes && r.policy == sweep.eval_policy) {
                Some(r) => *r,
                None => {
                    if !loaded {
                        policy.update(|m| load_snapshot(&run_dir.join("snapshots").join(&snap.file), m))?;
                        policy.version = snap.env_steps;
                        loaded = true;
                    }
                    let r = evaluate_policy(&cfg.run.world, &policy, sweep.eval_policy, target, episodes, sweep.eval_max_steps, 0x5eed ^ cfg.run.seed)?;
                    cache.insert(key, r);
                    r
                }
            };
            points.push(Point { snap: snap.clone(), result, last });
        }
        bar.inc(1);
    }
    write_eval_cache(&cache_path, &cache)?;
    Ok(points)
}

/// The policy that evaluates `model`: π, or for a value-based learner ε-greedy on Q with ε = 0.
pub(crate) fn evaluated_policy(model: Model, algorithm: opr_learner::algorithm::AlgorithmKind) -> Policy {
    let mut policy = Policy::new(model);
    if algorithm == opr_learner::algorithm::AlgorithmKind::Dqn {
        policy.behaviour = opr_proto::params::Behaviour::EpsilonGreedy(0.0);
    }
    policy
}

/// A run's evaluations, by (weights file, target): `eval.csv` in the run's folder.
pub(crate) type EvalCache = BTreeMap<(String, u32), EvalResult>;

/// Reads an [`EvalCache`] (none is empty); rows of older builds, without `mean_reward` or the
/// long-episode figures, read them as 0.
pub(crate) fn read_eval_cache(path: &Path) -> Result<EvalCache> {
    let mut cache = EvalCache::new();
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(cache) };
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if (6..=15).contains(&f.len()) {
            let bad = || format!("{}: bad line {line:?}", path.display());
            let r = EvalResult {
                target: f[1].parse().with_context(bad)?,
                episodes: f[2].parse().with_context(bad)?,
                success: f[3].parse().with_context(bad)?,
                spl: f[4].parse().with_context(bad)?,
                mean_length: f[5].parse().with_context(bad)?,
                mean_reward: f.get(6).map_or(Ok(0.0), |v| v.parse()).with_context(bad)?,
                policy: f.get(7).map_or(Ok(EvalPolicy::Greedy), |v| v.parse()).map_err(anyhow::Error::msg).with_context(bad)?,
                long_episodes: f.get(8).map_or(Ok(0), |v| v.parse()).with_context(bad)?,
                long_success: f.get(9).map_or(Ok(0.0), |v| v.parse()).with_context(bad)?,
                long_spl: f.get(10).map_or(Ok(0.0), |v| v.parse()).with_context(bad)?,
                // NaN: an evaluation from before these columns (a comparison evaluates it again).
                ended_unsuccessful: f.get(11).map_or(Ok(f64::NAN), |v| v.parse()).with_context(bad)?,
                timed_out: f.get(12).map_or(Ok(f64::NAN), |v| v.parse()).with_context(bad)?,
                // Empty: the world does not say (or an evaluation from before these columns).
                ended_unsuccessful_speed: f.get(13).filter(|v| !v.is_empty()).map(|v| v.parse()).transpose().with_context(bad)?,
                timed_out_distance: f.get(14).filter(|v| !v.is_empty()).map(|v| v.parse()).transpose().with_context(bad)?,
            };
            cache.insert((f[0].to_string(), r.target), r);
        }
    }
    Ok(cache)
}

/// An optional figure as a CSV field, `digits` after the point (all: None): empty for None.
pub(crate) fn optional(x: Option<f64>, digits: Option<usize>) -> String {
    match (x, digits) {
        (None, _) => String::new(),
        (Some(x), None) => x.to_string(),
        (Some(x), Some(d)) => format!("{x:.d$}"),
    }
}

pub(crate) fn write_eval_cache(path: &Path, cache: &EvalCache) -> Result<()> {
    let mut out = String::from("file,target,episodes,success,spl,mean_length,mean_reward,policy,long_episodes,long_success,long_spl,ended_unsuccessful,timed_out,ended_unsuccessful_speed,timed_out_distance\n");
    for ((file, _), r) in cache {
        let _ = writeln!(out, "{file},{},{},{},{},{},{},{},{},{},{},{},{},{},{}", r.target, r.episodes, r.success, r.spl, r.mean_length, r.mean_reward, r.policy.name(), r.long_episodes, r.long_success, r.long_spl, r.ended_unsuccessful, r.timed_out, optional(r.ended_unsuccessful_speed, None), optional(r.timed_out_distance, None));
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

/// stage × target success of a run's stage-end snapshots: `m[stage][target index in order]`.
fn success_matrix(points: &[Point], order: &[u32]) -> Vec<Vec<Option<EvalResult>>> {
    let mut m = vec![vec![None; order.len()]; order.len()];
    for p in points.iter().filter(|p| p.last) {
        if let Some(i) = order.iter().position(|&t| t == p.result.target) {
            m[p.snap.stage][i] = Some(p.result);
        }
    }
    m
}

/// AS after each stage: mean success over the targets learned so far.
fn average_success(m: &[Vec<Option<EvalResult>>]) -> Vec<Option<f64>> {
    m.iter()
        .enumerate()
        .map(|(s, row)| {
            let got: Vec<f64> = row[..=s].iter().flatten().map(|r| r.success).collect();
            (got.len() == s + 1).then(|| got.iter().sum::<f64>() / got.len() as f64)
        })
        .collect()
}

fn spec_overrides(spec: &RunSpec, sweep: &Sweep) -> Vec<String> {
    sweep.set.iter().cloned().chain(spec.overrides()).collect()
}

fn run_training(spec: &RunSpec, sweep_dir: &Path, sweep: &Sweep, run_dir: &Path) -> Result<()> {
    train_run(&sweep_dir.join(&sweep.base), &spec_overrides(spec, sweep), run_dir, curriculum_finished)
}

/// Trains one run of a sweep as an `opr up` child process (its output in `<run_dir>.log`), unless
/// its `summary.json` says `finished` and it was trained with these `overrides`
/// ([`check_overrides`]); an unfinished run's folder is started again from scratch.
pub(crate) fn train_run(base: &Path, overrides: &[String], run_dir: &Path, finished: impl Fn(&Summary) -> bool) -> Result<()> {
    if let Ok(text) = std::fs::read_to_string(run_dir.join("summary.json")) {
        if serde_json::from_str::<Summary>(&text).is_ok_and(|s| finished(&s)) {
            return check_overrides(run_dir, overrides);
        }
    }
    if run_dir.exists() {
        // An interrupted run: start it again from the beginning.
        std::fs::remove_dir_all(run_dir).with_context(|| format!("removing the unfinished run {}", run_dir.display()))?;
    }
    std::fs::create_dir_all(run_dir.parent().expect("runs folder"))?;
    // Recorded before it trains: a run that finishes was trained with these.
    write_overrides(&overrides_record(run_dir), overrides)?;
    let exe = std::env::current_exe().context("finding the opr binary")?;
    let mut cmd = std::process::Command::new(exe);
    cmd.arg("up").arg(base).arg("--run-dir").arg(run_dir).arg("--quiet");
    for s in overrides {
        cmd.arg("--set").arg(s);
    }
    let log_path = run_dir.with_extension("log");
    let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let status = cmd.stdout(log.try_clone()?).stderr(log).status().context("starting opr up")?;
    if !status.success() {
        let name = run_dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        bail!("run {name} failed ({status}); its log is {}", log_path.display());
    }
    Ok(())
}

/// A curriculum run that went through its last stage.
fn curriculum_finished(s: &Summary) -> bool {
    s.stop_reason.starts_with("curriculum")
}

fn write_overrides(path: &Path, overrides: &[String]) -> Result<()> {
    opr_learner::checkpoint::write_atomically(path, serde_json::to_string(overrides)?.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

/// Beside the run folder (`<run>.set.json`, as `<run>.log`): a new run needs an empty folder.
fn overrides_record(run_dir: &Path) -> PathBuf {
    PathBuf::from(format!("{}.set.json", run_dir.display()))
}

/// A sweep's run folder is named by its method (algorithm, variant) and seed only, so the
/// overrides it was trained with are recorded (`<run>.set.json`; an ablation's older folders
/// hold `ablation-set.json`): a finished run whose sweep's settings changed since is refused
/// rather than answered from. A finished run of an older build without a record is taken as
/// trained with these, and says so.
pub(crate) fn check_overrides(run_dir: &Path, overrides: &[String]) -> Result<()> {
    let path = overrides_record(run_dir);
    let recorded = [path.clone(), run_dir.join("ablation-set.json")].into_iter().find_map(|p| std::fs::read_to_string(&p).ok().map(|t| (p, t)));
    let Some((from, text)) = recorded else {
        eprintln!("  {}: no record of the settings it was trained with (an older build's run): taken as this sweep's", run_dir.display());
        return write_overrides(&path, overrides);
    };
    let old: Vec<String> = serde_json::from_str(&text).with_context(|| format!("{} is damaged", from.display()))?;
    anyhow::ensure!(
        old == overrides,
        "{} was trained with {old:?}, but the sweep now sets {overrides:?}: remove the folder to train it again, or give the sweep another output folder (--out)",
        run_dir.display()
    );
    Ok(())
}

/// The sweep's output folder (`--out`, else `<runs_dir of the base config>/<sweep file name>`),
/// with its `runs/` and a copy of the sweep file.
pub(crate) fn output_folder(args: &ExperimentArgs, base: &crate::config::RunConfig, text: &str) -> Result<PathBuf> {
    let name = args.sweep.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "experiment".into());
    let out = args.out.clone().unwrap_or_else(|| base.run.runs_dir.join(&name));
    std::fs::create_dir_all(out.join("runs")).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("sweep.toml"), text).with_context(|| format!("writing {}/sweep.toml", out.display()))?;
    Ok(out)
}

/// A sweep file's text, parsed as `T`, and its folder (the base config is relative to it).
pub(crate) fn read_sweep_file<T: serde::de::DeserializeOwned>(path: &Path) -> Result<(T, String, PathBuf)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read sweep {}", path.display()))?;
    let file: T = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok((file, text, path.parent().map(Path::to_path_buf).unwrap_or_default()))
}

/// Reads a sweep file and checks it: its base config and every run's config must load.
/// Returns the sweep, its text, the base config and the runs.
pub fn load_sweep(path: &Path) -> Result<(Sweep, String, crate::config::RunConfig, Vec<RunSpec>)> {
    let (file, text, sweep_dir) = read_sweep_file::<SweepFile>(path)?;
    let sweep = file.experiment;
    let base = crate::config::RunConfig::load(Some(&sweep_dir.join(&sweep.base)), &sweep.set)?;
    anyhow::ensure!(base.learner.curriculum.enabled(), "{}: the base config has no learner.curriculum.targets", sweep.base.display());
    let runs = expand(&sweep)?;
    for r in &runs {
        let mut o = sweep.set.clone();
        o.extend(r.overrides());
        crate::config::RunConfig::load(Some(&sweep_dir.join(&sweep.base)), &o).with_context(|| format!("{}: run {}", path.display(), r.dir_name()))?;
    }
    Ok((sweep, text, base, runs))
}

pub fn run(args: ExperimentArgs) -> Result<()> {
    if crate::compare::is_comparison(&args.sweep)? {
        return crate::compare::run(&args);
    }
    if crate::ablation::is_ablation(&args.sweep)? {
        return crate::ablation::run(&args);
    }
    let (sweep, text, base, runs) = load_sweep(&args.sweep)?;
    let sweep_dir = args.sweep.parent().map(Path::to_path_buf).unwrap_or_default();
    let out = output_folder(&args, &base, &text)?;
    let order = base.learner.curriculum.targets.clone();
    let started = std::time::Instant::now();

    let mut results: Vec<(RunSpec, Vec<Point>, Summary)> = Vec::new();
    for (i, spec) in runs.iter().enumerate() {
        let run_dir = out.join("runs").join(spec.dir_name());
        if !args.no_train {
            eprintln!("[{}/{}] training {} ({:.0} s so far)", i + 1, runs.len(), spec.dir_name(), started.elapsed().as_secs_f64());
            run_training(spec, &sweep_dir, &sweep, &run_dir)?;
        }
        let Ok(summary_text) = std::fs::read_to_string(run_dir.join("summary.json")) else {
            eprintln!("skipping {}: not trained", spec.dir_name());
            continue;
        };
        let summary: Summary = serde_json::from_str(&summary_text)?;
        if !curriculum_finished(&summary) {
            eprintln!("skipping {}: not finished ({})", spec.dir_name(), summary.stop_reason);
            continue;
        }
        check_overrides(&run_dir, &spec_overrides(spec, &sweep))?;
        let cfg = crate::config::RunConfig::load(Some(&run_dir.join("config.toml")), &[])?;
        let snaps = read_snapshots(&run_dir)?.len() as u64;
        let bar = ProgressBar::new(snaps).with_style(ProgressStyle::with_template("  evaluating {msg} {bar:30} {pos}/{len} snapshots").expect("template"));
        bar.set_message(spec.dir_name());
        let points = evaluate_run(&run_dir, &cfg, &sweep, &bar)?;
        bar.finish_and_clear();
        plot_curves(&out.join(format!("curves-{}.png", spec.dir_name())), &curves_title(spec, &points), &points, &order, cfg.learner.curriculum.steps_per_target)?;
        results.push((spec.clone(), points, summary));
    }
    write_matrix(&out.join("matrix.csv"), &results, &order)?;
    write_table(&out.join("table.md"), &results, &order, &base, &sweep, started.elapsed().as_secs_f64())?;
    let runs: Vec<(RunSpec, Vec<Point>)> = results.iter().map(|(s, p, _)| (s.clone(), p.clone())).collect();
    plot_as(&out.join("as.png"), &runs, &order)?;
    eprintln!("experiment done in {:.0} s: {}/table.md, matrix.csv, as.png, curves-*.png", started.elapsed().as_secs_f64(), out.display());
    print!("{}", std::fs::read_to_string(out.join("table.md"))?);
    Ok(())
}

fn target_name(t: u32) -> String {
    opr_actor::objnav::TARGETS.get(t as usize).map(|s| s.to_string()).unwrap_or_else(|| format!("target {t}"))
}

fn write_matrix(path: &Path, results: &[(RunSpec, Vec<Point>, Summary)], order: &[u32]) -> Result<()> {
    let mut s = String::from("method,memory,seed,stage,stage_target,point,env_steps,eval_target,episodes,success,spl,mean_length,stage_end,policy\n");
    for (spec, points, _) in results {
        for p in points {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{:.4},{:.4},{:.2},{},{}",
                spec.method.name(),
                spec.memory.map(|m| m.to_string()).unwrap_or_default(),
                spec.seed,
                p.snap.stage,
                target_name(order[p.snap.stage]),
                p.snap.point,
                p.snap.env_steps,
                target_name(p.result.target),
                p.result.episodes,
                p.result.success,
                p.result.spl,
                p.result.mean_length,
                p.last as u8,
                p.result.policy.name()
            );
        }
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// Mean over seeds of a per-run quantity, by label (in sweep order).
fn by_label<T>(results: &[(RunSpec, Vec<Point>, Summary)], f: impl Fn(&[Point], &Summary) -> T) -> Vec<(String, Vec<T>)> {
    let mut out: Vec<(String, Vec<T>)> = Vec::new();
    for (spec, points, summary) in results {
        let v = f(points, summary);
        match out.iter_mut().find(|(l, _)| *l == spec.label()) {
            Some((_, vs)) => vs.push(v),
            None => out.push((spec.label(), vec![v])),
        }
    }
    out
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let v: Vec<f64> = xs.collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn fmt(x: Option<f64>) -> String {
    x.map(|v| format!("{v:.3}")).unwrap_or_else(|| "–".into())
}

/// The mean over seeds, with "± std" (n − 1) when there are several.
fn fmt_seeds(xs: impl Iterator<Item = f64>) -> String {
    let v: Vec<f64> = xs.collect();
    match v.len() {
        0 => "–".into(),
        1 => format!("{:.3}", v[0]),
        _ => {
            let (m, sd) = crate::compare::mean_std(&v);
            format!("{m:.3} ± {sd:.3}")
        }
    }
}

/// A stage's target counts as learned when its stage-end success is at least this.
const LEARNED_IN_STAGE: f64 = 0.8;

/// How many targets reached `LEARNED_IN_STAGE` at the end of their own stage (the diagonal).
fn learned_in_stage(m: &[Vec<Option<EvalResult>>]) -> usize {
    (0..m.len()).filter(|&st| m[st][st].is_some_and(|r| r.success >= LEARNED_IN_STAGE)).count()
}

fn write_table(path: &Path, results: &[(RunSpec, Vec<Point>, Summary)], order: &[u32], base: &crate::config::RunConfig, sweep: &Sweep, wall_s: f64) -> Result<()> {
    let cur = &base.learner.curriculum;
    let mut s = String::new();
    let _ = writeln!(s, "# Target-incremental objnav: average success (AS) after each stage\n");
    let _ = writeln!(
        s,
        "World `{}`, {} agents, {} env steps per target, replay ratio {} ({} episodes per off-policy update), {} collected episodes per target (OPR), {} evaluation: {} episodes per target at each stage's end (≤ {} steps), seeds {:?}. Training: {:.0} s over all runs; this invocation (training what was missing, evaluating what was not cached; 2 cores): {:.0} s.\n",
        base.run.world, base.run.agents, cur.steps_per_target, cur.replay_ratio, cur.replay_batch, cur.collect_episodes, sweep.eval_policy.name(), sweep.eval_episodes, sweep.eval_max_steps, sweep.seeds, results.iter().map(|r| r.2.wall_s).sum::<f64>(), wall_s
    );
    let _ = write!(s, "| method |");
    for &t in order {
        let _ = write!(s, " {} |", target_name(t));
    }
    let _ = writeln!(s, " final SPL | mean forgetting | learned in stage (≥ {LEARNED_IN_STAGE}), per seed | train wall s |");
    let _ = writeln!(s, "|---|{}---|---|---|---|", "---|".repeat(order.len()));
    let rows = by_label(results, |points, summary| {
        let m = success_matrix(points, order);
        let last = order.len() - 1;
        let spl = mean(m[last].iter().flatten().map(|r| r.spl));
        let forgetting = mean((0..last).filter_map(|i| {
            let best = (i..=last).filter_map(|st| m[st][i].map(|r| r.success)).fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.max(x))))?;
            Some(best - m[last][i]?.success)
        }));
        (average_success(&m), spl, forgetting, summary.wall_s, learned_in_stage(&m))
    });
    for (label, runs) in &rows {
        let _ = write!(s, "| {label} |");
        for st in 0..order.len() {
            let _ = write!(s, " {} |", fmt_seeds(runs.iter().filter_map(|r| r.0[st])));
        }
        let learned: Vec<String> = runs.iter().map(|r| format!("{}/{}", r.4, order.len())).collect();
        let _ = writeln!(s, " {} | {} | {} | {:.0} |", fmt_seeds(runs.iter().filter_map(|r| r.1)), fmt_seeds(runs.iter().filter_map(|r| r.2)), learned.join(", "), mean(runs.iter().map(|r| r.3)).unwrap_or(0.0));
    }
    let _ = writeln!(s, "\nColumn *T*: AS over the targets learned up to and including *T*, mean ± std (n − 1) over seeds where there are several. Forgetting: best success of a target at any stage minus its final success, averaged over all but the last target. Learned in stage: the targets whose success at the end of their own stage was at least {LEARNED_IN_STAGE}.\n");
    for (spec, points, _) in results {
        let m = success_matrix(points, order);
        let _ = writeln!(s, "## Success matrix: {} (seed {})\n", spec.label(), spec.seed);
        let _ = write!(s, "| after stage |");
        for &t in order {
            let _ = write!(s, " {} |", target_name(t));
        }
        let _ = writeln!(s, "\n|---|{}", "---|".repeat(order.len()));
        for (st, row) in m.iter().enumerate() {
            let _ = write!(s, "| {} |", target_name(order[st]));
            for cell in row {
                let _ = write!(s, " {} |", fmt(cell.map(|r| r.success)));
            }
            let _ = writeln!(s);
        }
        let _ = writeln!(s);
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

use crate::plot::{FONT, PALETTE};

/// Success per target over env steps; the stage of each target shaded in its colour.
fn plot_curves(path: &Path, title: &str, points: &[Point], order: &[u32], steps_per_target: u64) -> Result<()> {
    crate::plot::register_font()?;
    let total = (steps_per_target * order.len() as u64).max(1) as f64 / 1e6;
    let root = BitMapBackend::new(path, (1100, 440)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root).caption(title, (FONT, 20)).margin(14).x_label_area_size(40).y_label_area_size(55).build_cartesian_2d(0.0..total, 0.0..1.02)?;
    chart.configure_mesh().x_desc("env steps (millions); shaded: the target being trained").y_desc(format!("{} success", policy_of(points).name())).label_style((FONT, 13)).axis_desc_style((FONT, 14)).draw()?;
    let stage_len = steps_per_target as f64 / 1e6;
    for st in 0..order.len() {
        let c = PALETTE[st % PALETTE.len()];
        chart.draw_series(std::iter::once(Rectangle::new([(st as f64 * stage_len, 0.0), ((st + 1) as f64 * stage_len, 1.02)], c.mix(0.12).filled())))?;
    }
    for (i, &t) in order.iter().enumerate() {
        let mut line: Vec<(f64, f64)> = points.iter().filter(|p| p.result.target == t).map(|p| (p.snap.env_steps as f64 / 1e6, p.result.success)).collect();
        line.sort_by(|a, b| a.0.total_cmp(&b.0));
        let c = PALETTE[i % PALETTE.len()];
        chart.draw_series(LineSeries::new(line.iter().copied(), c.stroke_width(2)))?.label(target_name(t)).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
    }
    chart.configure_series_labels().position(SeriesLabelPosition::UpperRight).label_font((FONT, 13)).background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

/// AS against stage, one line per run label (mean over its seeds, a ± std band where several), in
/// sweep order. The legend sits lower left: AS starts high (the first target learned) and falls, if
/// at all, later.
fn plot_as(path: &Path, runs: &[(RunSpec, Vec<Point>)], order: &[u32]) -> Result<()> {
    crate::plot::register_font()?;
    let root = BitMapBackend::new(path, (760, 460)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = order.len() as f64;
    let mut chart = ChartBuilder::on(&root).caption("Average success over the learned targets", (FONT, 20)).margin(14).x_label_area_size(45).y_label_area_size(55).build_cartesian_2d(-0.2..(n - 0.8), 0.0..1.02)?;
    let names: Vec<String> = order.iter().map(|&t| target_name(t)).collect();
    chart
        .configure_mesh()
        .x_labels(order.len())
        .x_label_formatter(&|x| names.get(x.round() as usize).filter(|_| (x - x.round()).abs() < 0.01).cloned().unwrap_or_default())
        .x_desc("after the stage of target")
        .y_desc(format!("AS ({} success, mean over targets so far)", runs.first().map_or(EvalPolicy::default(), |(_, p)| policy_of(p)).name()))
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 14))
        .draw()?;
    let mut labels: Vec<String> = Vec::new();
    for (spec, _) in runs {
        if !labels.contains(&spec.label()) {
            labels.push(spec.label());
        }
    }
    for (i, label) in labels.iter().enumerate() {
        let per_seed: Vec<Vec<Option<f64>>> = runs.iter().filter(|(s, _)| s.label() == *label).map(|(_, points)| average_success(&success_matrix(points, order))).collect();
        let c = PALETTE[i % PALETTE.len()];
        // Mean and std (n − 1; 0 for one seed) over seeds at each stage.
        let stats: Vec<(f64, f64, f64)> = (0..order.len())
            .filter_map(|st| {
                let v: Vec<f64> = per_seed.iter().filter_map(|r| r[st]).collect();
                (!v.is_empty()).then(|| {
                    let (m, sd) = crate::compare::mean_std(&v);
                    (st as f64, m, sd)
                })
            })
            .collect();
        if per_seed.len() > 1 {
            let band: Vec<(f64, f64)> = stats.iter().map(|&(x, m, sd)| (x, (m + sd).min(1.02))).chain(stats.iter().rev().map(|&(x, m, sd)| (x, (m - sd).max(0.0)))).collect();
            chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.15).filled())))?;
        }
        let line: Vec<(f64, f64)> = stats.iter().map(|&(x, m, _)| (x, m)).collect();
        let legend = if per_seed.len() > 1 { format!("{label} (mean ± std, {} seeds)", per_seed.len()) } else { label.clone() };
        chart.draw_series(LineSeries::new(line.iter().copied(), c.stroke_width(3)))?.label(legend).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
        chart.draw_series(line.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
    }
    chart.configure_series_labels().position(SeriesLabelPosition::LowerLeft).label_font((FONT, 13)).background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

/// Redraws a sweep's plots from its `matrix.csv` alone (no runs, no evaluation): `opr plot DIR`.
/// The stage length is read off the data (the latest stage-end snapshot of the first stage).
pub fn replot(dir: &Path) -> Result<Vec<PathBuf>> {
    let path = dir.join("matrix.csv");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let target_id = |name: &str| -> Result<u32> {
        opr_actor::objnav::TARGETS.iter().position(|t| *t == name).map(|i| i as u32).or_else(|| name.strip_prefix("target ").and_then(|n| n.parse().ok())).with_context(|| format!("{}: unknown target {name:?}", path.display()))
    };
    let mut runs: Vec<(RunSpec, Vec<Point>)> = Vec::new();
    let mut order: Vec<u32> = Vec::new();
    for line in text.lines().skip(1).filter(|l| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split(',').collect();
        // 13 fields: a sweep of a build before `policy` (its evaluation was greedy).
        anyhow::ensure!(f.len() == 13 || f.len() == 14, "{}: bad line {line:?}", path.display());
        let bad = || format!("{}: bad line {line:?}", path.display());
        let spec = RunSpec { method: parse_method(f[0])?, memory: if f[1].is_empty() { None } else { Some(f[1].parse().with_context(bad)?) }, seed: f[2].parse().with_context(bad)? };
        let stage: usize = f[3].parse().with_context(bad)?;
        let stage_target = target_id(f[4])?;
        if order.len() <= stage {
            order.resize(stage + 1, u32::MAX);
        }
        order[stage] = stage_target;
        let snap = SnapshotEntry { stage, target: stage_target, point: f[5].parse().with_context(bad)?, env_steps: f[6].parse().with_context(bad)?, stage_steps: 0, file: String::new() };
        let result = EvalResult { target: target_id(f[7])?, episodes: f[8].parse().with_context(bad)?, success: f[9].parse().with_context(bad)?, spl: f[10].parse().with_context(bad)?, mean_length: f[11].parse().with_context(bad)?, mean_reward: 0.0, ended_unsuccessful: f64::NAN, timed_out: f64::NAN, ended_unsuccessful_speed: None, timed_out_distance: None, long_episodes: 0, long_success: 0.0, long_spl: 0.0, policy: f.get(13).map_or(Ok(EvalPolicy::Greedy), |v| v.parse()).map_err(anyhow::Error::msg).with_context(bad)? };
        let point = Point { snap, result, last: f[12] == "1" };
        match runs.iter_mut().find(|(s, _)| s.dir_name() == spec.dir_name()) {
            Some((_, points)) => points.push(point),
            None => runs.push((spec, vec![point])),
        }
    }
    anyhow::ensure!(!runs.is_empty() && !order.contains(&u32::MAX), "{}: no complete stages", path.display());
    let steps_per_target = runs.iter().flat_map(|(_, ps)| ps.iter().filter(|p| p.snap.stage == 0 && p.last).map(|p| p.snap.env_steps)).max().unwrap_or(1);
    let mut written = Vec::new();
    for (spec, points) in &runs {
        let file = dir.join(format!("curves-{}.png", spec.dir_name()));
        plot_curves(&file, &curves_title(spec, points), points, &order, steps_per_target)?;
        written.push(file);
    }
    plot_as(&dir.join("as.png"), &runs, &order)?;
    written.push(dir.join("as.png"));
    Ok(written)
}

fn curves_title(spec: &RunSpec, points: &[Point]) -> String {
    format!("{}, seed {}: {} success per target over training", spec.label(), spec.seed, policy_of(points).name())
}

/// How a run's points were evaluated (one sweep evaluates all alike).
fn policy_of(points: &[Point]) -> EvalPolicy {
    points.first().map_or(EvalPolicy::default(), |p| p.result.policy)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_target_counts_as_learned_by_its_own_stage_end_and_seeds_show_their_spread() {
        let r = |success| Some(EvalResult { success, ..Default::default() });
        // Stage 0 learned its target (0.9); stage 1 did not (0.5), though a later stage reached 0.95 on
        // it; stage 2's own point is missing: one of three counts.
        let m = vec![vec![r(0.9), None, None], vec![r(1.0), r(0.5), None], vec![r(0.8), r(0.95), None]];
        assert_eq!(learned_in_stage(&m), 1);
        let m = vec![vec![r(0.8), None], vec![r(0.1), r(0.79)]];
        assert_eq!(learned_in_stage(&m), 1, "exactly the threshold counts, just below does not");
        assert_eq!(fmt_seeds([0.5].into_iter()), "0.500");
        assert_eq!(fmt_seeds([0.8, 1.0].into_iter()), "0.900 ± 0.141");
        assert_eq!(fmt_seeds(std::iter::empty()), "–");
    }

    #[test]
    fn the_eval_cache_keeps_how_each_result_was_evaluated_and_reads_older_rows_as_greedy() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("eval.csv");
        let r = |target, policy| EvalResult { target, episodes: 50, success: 0.96, spl: 0.5, mean_length: 21.5, mean_reward: 0.2, policy, ..Default::default() };
        let mut cache = EvalCache::new();
        cache.insert(("stage-00-04.safetensors".into(), 0), r(0, EvalPolicy::Sampled));
        cache.insert(("stage-01-04.safetensors".into(), 9), EvalResult { ended_unsuccessful_speed: Some(1.0 / 3.0), timed_out_distance: Some(0.7), ..r(9, EvalPolicy::Greedy) });
        write_eval_cache(&path, &cache).unwrap();
        assert_eq!(read_eval_cache(&path).unwrap(), cache);
        // A row of a build before `policy` (and one before `mean_reward`): greedy, as it was.
        std::fs::write(&path, "file,target,episodes,success,spl,mean_length,mean_reward\na,0,50,0.5,0.25,80,0.01\nb,9,16,0.5,0.25,80\n").unwrap();
        let old = read_eval_cache(&path).unwrap();
        assert!(old.values().all(|r| r.policy == EvalPolicy::Greedy) && old.len() == 2, "{old:?}");
        std::fs::write(&path, "file,target,episodes,success,spl,mean_length,mean_reward,policy\na,0,50,0.5,0.25,80,0.01,argmax\n").unwrap();
        let err = read_eval_cache(&path).unwrap_err();
        assert!(format!("{err:#}").contains("greedy or sampled"), "{err:#}");
    }
}
