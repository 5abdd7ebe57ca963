//! `opr experiment <sweep>.toml`: runs methods × memory sizes × seeds of a curriculum config,
//! evaluates every weight snapshot greedily on every learned target, and writes the success matrix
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
use opr_actor::evaluate::{evaluate_greedy, EvalResult};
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
    /// Sweep file (TOML with an [experiment] section).
    sweep: PathBuf,
    /// Output folder (default: <runs_dir of the base config>/<sweep file name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Only evaluate and tabulate runs that exist; train nothing.
    #[arg(long)]
    no_train: bool,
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
    /// Greedy episodes per target at the end of each stage (the matrix).
    #[serde(default = "default_eval")]
    eval_episodes: usize,
    /// Greedy episodes per target at the other snapshots (the curves).
    #[serde(default = "default_curve")]
    curve_episodes: usize,
    /// Step limit of an evaluation episode.
    #[serde(default = "default_eval_steps")]
    eval_max_steps: usize,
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
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}: no snapshots (did the run finish?)", path.display()))?;
    text.lines().filter(|l| !l.trim().is_empty()).map(|l| serde_json::from_str(l).with_context(|| format!("{}: bad line {l:?}", path.display()))).collect()
}

/// Evaluates every snapshot of a run on every target learned by then (cached in eval.csv).
fn evaluate_run(run_dir: &Path, cfg: &crate::config::RunConfig, sweep: &Sweep, bar: &ProgressBar) -> Result<Vec<Point>> {
    let snaps = read_snapshots(run_dir)?;
    let order = &cfg.learner.curriculum.targets;
    let per_stage = cfg.learner.curriculum.snapshots_per_target;
    let cache_path = run_dir.join("eval.csv");
    let mut cache: BTreeMap<(String, u32), EvalResult> = BTreeMap::new();
    if let Ok(text) = std::fs::read_to_string(&cache_path) {
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            if f.len() == 6 {
                let r = EvalResult { target: f[1].parse()?, episodes: f[2].parse()?, success: f[3].parse()?, spl: f[4].parse()?, mean_length: f[5].parse()? };
                cache.insert((f[0].to_string(), r.target), r);
            }
        }
    }
    let model = Model::new(cfg.net(), 0)?;
    let mut policy = Policy::new(model);
    // A value-based learner's greedy policy is argmax Q.
    if cfg.learner.algorithm == opr_learner::algorithm::AlgorithmKind::Dqn {
        policy.behaviour = opr_proto::params::Behaviour::EpsilonGreedy(0.0);
    }
    let mut points = Vec::new();
    for snap in snaps {
        let last = snap.point == per_stage;
        let episodes = if last { sweep.eval_episodes } else { sweep.curve_episodes };
        let mut loaded = false;
        for &target in &order[..=snap.stage.min(order.len() - 1)] {
            let key = (snap.file.clone(), target);
            let result = match cache.get(&key).filter(|r| r.episodes == episodes) {
                Some(r) => *r,
                None => {
                    if !loaded {
                        load_snapshot(&run_dir.join("snapshots").join(&snap.file), &policy.model)?;
                        policy.version = snap.env_steps;
                        loaded = true;
                    }
                    let r = evaluate_greedy(&cfg.run.world, &policy, target, episodes, sweep.eval_max_steps, 0x5eed ^ cfg.run.seed)?;
                    cache.insert(key, r);
                    r
                }
            };
            points.push(Point { snap: snap.clone(), result, last });
        }
        bar.inc(1);
    }
    let mut out = String::from("file,target,episodes,success,spl,mean_length\n");
    for ((file, _), r) in &cache {
        let _ = writeln!(out, "{file},{},{},{},{},{}", r.target, r.episodes, r.success, r.spl, r.mean_length);
    }
    std::fs::write(&cache_path, out).with_context(|| format!("writing {}", cache_path.display()))?;
    Ok(points)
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

fn run_training(spec: &RunSpec, sweep_dir: &Path, sweep: &Sweep, run_dir: &Path) -> Result<()> {
    if let Ok(text) = std::fs::read_to_string(run_dir.join("summary.json")) {
        if serde_json::from_str::<Summary>(&text).is_ok_and(|s| s.stop_reason.starts_with("curriculum")) {
            return Ok(());
        }
    }
    if run_dir.exists() {
        // An interrupted run: start it again from the beginning.
        std::fs::remove_dir_all(run_dir).with_context(|| format!("removing the unfinished run {}", run_dir.display()))?;
    }
    let exe = std::env::current_exe().context("finding the opr binary")?;
    let mut cmd = std::process::Command::new(exe);
    cmd.arg("up").arg(sweep_dir.join(&sweep.base)).arg("--run-dir").arg(run_dir).arg("--quiet");
    for s in sweep.set.iter().cloned().chain(spec.overrides()) {
        cmd.arg("--set").arg(s);
    }
    let log_path = run_dir.with_extension("log");
    std::fs::create_dir_all(run_dir.parent().expect("runs folder"))?;
    let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let status = cmd.stdout(log.try_clone()?).stderr(log).status().context("starting opr up")?;
    if !status.success() {
        bail!("run {} failed ({status}); its log is {}", spec.dir_name(), log_path.display());
    }
    Ok(())
}

/// Reads a sweep file and checks it: its base config and every run's config must load.
/// Returns the sweep, its text, the base config and the runs.
pub fn load_sweep(path: &Path) -> Result<(Sweep, String, crate::config::RunConfig, Vec<RunSpec>)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read sweep {}", path.display()))?;
    let file: SweepFile = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let sweep = file.experiment;
    let sweep_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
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
    let (sweep, text, base, runs) = load_sweep(&args.sweep)?;
    let sweep_dir = args.sweep.parent().map(Path::to_path_buf).unwrap_or_default();
    let name = args.sweep.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "experiment".into());
    let out = args.out.clone().unwrap_or_else(|| base.run.runs_dir.join(&name));
    std::fs::create_dir_all(out.join("runs")).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("sweep.toml"), &text)?;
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
        let cfg = crate::config::RunConfig::load(Some(&run_dir.join("config.toml")), &[])?;
        let snaps = read_snapshots(&run_dir)?.len() as u64;
        let bar = ProgressBar::new(snaps).with_style(ProgressStyle::with_template("  evaluating {msg} {bar:30} {pos}/{len} snapshots").expect("template"));
        bar.set_message(spec.dir_name());
        let points = evaluate_run(&run_dir, &cfg, &sweep, &bar)?;
        bar.finish_and_clear();
        plot_curves(&out.join(format!("curves-{}.png", spec.dir_name())), &points, &order, cfg.learner.curriculum.steps_per_target)?;
        results.push((spec.clone(), points, summary));
    }
    write_matrix(&out.join("matrix.csv"), &results, &order)?;
    write_table(&out.join("table.md"), &results, &order, &base, &sweep, started.elapsed().as_secs_f64())?;
    plot_as(&out.join("as.png"), &results, &order)?;
    eprintln!("experiment done in {:.0} s: {}/table.md, matrix.csv, as.png, curves-*.png", started.elapsed().as_secs_f64(), out.display());
    print!("{}", std::fs::read_to_string(out.join("table.md"))?);
    Ok(())
}

fn target_name(t: u32) -> String {
    opr_actor::objnav::TARGETS.get(t as usize).map(|s| s.to_string()).unwrap_or_else(|| format!("target {t}"))
}

fn write_matrix(path: &Path, results: &[(RunSpec, Vec<Point>, Summary)], order: &[u32]) -> Result<()> {
    let mut s = String::from("method,memory,seed,stage,stage_target,point,env_steps,eval_target,episodes,success,spl,mean_length,stage_end\n");
    for (spec, points, _) in results {
        for p in points {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{:.4},{:.4},{:.2},{}",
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
                p.last as u8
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

fn write_table(path: &Path, results: &[(RunSpec, Vec<Point>, Summary)], order: &[u32], base: &crate::config::RunConfig, sweep: &Sweep, wall_s: f64) -> Result<()> {
    let cur = &base.learner.curriculum;
    let mut s = String::new();
    let _ = writeln!(s, "# Target-incremental objnav: average success (AS) after each stage\n");
    let _ = writeln!(
        s,
        "World `{}`, {} agents, {} env steps per target, replay ratio {} ({} episodes per off-policy update), {} collected episodes per target (OPR), greedy evaluation: {} episodes per target at each stage's end (≤ {} steps), seeds {:?}. Wall clock for this table (training + evaluation, 2 cores): {:.0} s.\n",
        base.run.world, base.run.agents, cur.steps_per_target, cur.replay_ratio, cur.replay_batch, cur.collect_episodes, sweep.eval_episodes, sweep.eval_max_steps, sweep.seeds, wall_s
    );
    let _ = write!(s, "| method |");
    for &t in order {
        let _ = write!(s, " {} |", target_name(t));
    }
    let _ = writeln!(s, " final SPL | mean forgetting | train wall s |");
    let _ = writeln!(s, "|---|{}---|---|---|", "---|".repeat(order.len()));
    let rows = by_label(results, |points, summary| {
        let m = success_matrix(points, order);
        let last = order.len() - 1;
        let spl = mean(m[last].iter().flatten().map(|r| r.spl));
        let forgetting = mean((0..last).filter_map(|i| {
            let best = (i..=last).filter_map(|st| m[st][i].map(|r| r.success)).fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.max(x))))?;
            Some(best - m[last][i]?.success)
        }));
        (average_success(&m), spl, forgetting, summary.wall_s)
    });
    for (label, runs) in &rows {
        let _ = write!(s, "| {label} |");
        for st in 0..order.len() {
            let _ = write!(s, " {} |", fmt(mean(runs.iter().filter_map(|r| r.0[st]))));
        }
        let _ = writeln!(s, " {} | {} | {:.0} |", fmt(mean(runs.iter().filter_map(|r| r.1))), fmt(mean(runs.iter().filter_map(|r| r.2))), mean(runs.iter().map(|r| r.3)).unwrap_or(0.0));
    }
    let _ = writeln!(s, "\nColumn *T*: AS over the targets learned up to and including *T*. Forgetting: best success of a target at any stage minus its final success, averaged over all but the last target.\n");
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
    let _ = writeln!(s, "Plot colours (curves-*.png, as.png): {}.", PALETTE_NAMES.join(", "));
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
const PALETTE_NAMES: [&str; 10] = ["blue", "orange", "green", "red", "purple", "brown", "pink", "grey", "olive", "cyan"];

/// Success per target over env steps; the stage of each target shaded in its colour. The build has
/// no font stack, so there is no text: colours follow the target order (listed in table.md).
fn plot_curves(path: &Path, points: &[Point], order: &[u32], steps_per_target: u64) -> Result<()> {
    let total = (steps_per_target * order.len() as u64).max(1) as f64;
    let root = BitMapBackend::new(path, (1000, 360)).into_drawing_area();
    root.fill(&WHITE)?;
    let area = root.margin(20, 20, 20, 20);
    let mut chart = ChartBuilder::on(&area).build_cartesian_2d(0.0..total, 0.0..1.02)?;
    for st in 0..order.len() {
        let c = PALETTE[st % PALETTE.len()];
        let (x0, x1) = (st as f64 * steps_per_target as f64, (st + 1) as f64 * steps_per_target as f64);
        chart.draw_series(std::iter::once(Rectangle::new([(x0, 0.0), (x1, 1.02)], c.mix(0.12).filled())))?;
    }
    for y in [0.25, 0.5, 0.75, 1.0] {
        chart.draw_series(LineSeries::new([(0.0, y), (total, y)], RGBColor(220, 220, 220)))?;
    }
    for (i, &t) in order.iter().enumerate() {
        let mut line: Vec<(f64, f64)> = points.iter().filter(|p| p.result.target == t).map(|p| (p.snap.env_steps as f64, p.result.success)).collect();
        line.sort_by(|a, b| a.0.total_cmp(&b.0));
        let c = PALETTE[i % PALETTE.len()];
        chart.draw_series(LineSeries::new(line.iter().copied(), c.stroke_width(2)))?;
        chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
    }
    root.present()?;
    Ok(())
}

/// AS against stage, one line per run label (colours in sweep order).
fn plot_as(path: &Path, results: &[(RunSpec, Vec<Point>, Summary)], order: &[u32]) -> Result<()> {
    let root = BitMapBackend::new(path, (640, 400)).into_drawing_area();
    root.fill(&WHITE)?;
    let area = root.margin(20, 20, 20, 20);
    let mut chart = ChartBuilder::on(&area).build_cartesian_2d(-0.2..(order.len() as f64 - 0.8), 0.0..1.02)?;
    for y in [0.25, 0.5, 0.75, 1.0] {
        chart.draw_series(LineSeries::new([(-0.2, y), (order.len() as f64, y)], RGBColor(220, 220, 220)))?;
    }
    let rows = by_label(results, |points, _| average_success(&success_matrix(points, order)));
    for (i, (_, runs)) in rows.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        let line: Vec<(f64, f64)> = (0..order.len()).filter_map(|st| mean(runs.iter().filter_map(|r| r[st])).map(|v| (st as f64, v))).collect();
        chart.draw_series(LineSeries::new(line.iter().copied(), c.stroke_width(3)))?;
        chart.draw_series(line.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
    }
    root.present()?;
    Ok(())
}
