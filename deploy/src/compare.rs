//! `opr experiment <sweep>.toml` with a `[comparison]` section: algorithms × seeds of one run
//! config, seed 001's Table I. Every run is an `opr up` child process; its final weights (the
//! learner's last checkpoint) are evaluated (greedily, unless `eval_policy` says sampled) on the same fixed-seed episodes, beside a
//! uniformly random policy on those episodes. Writes `results.csv` (a row per run and one for the
//! random policy), `table.md`
//! (the paper's four columns, and completed as mean ± std over seeds) and `curves.png` (training
//! completion and return over env steps, mean ± 0.5 σ over seeds, like the paper's Fig. 3).
//!
//! A run whose `summary.json` says it ended by its budget (or solved) is not trained again, and
//! evaluations are cached in `<run>/eval.csv`, so an interrupted comparison continues.

use crate::experiment::{read_eval_cache, train_run, write_eval_cache, ExperimentArgs};
use crate::plot::{register_font, FONT, PALETTE};
use anyhow::{bail, Context, Result};
use opr_actor::evaluate::{evaluate_policy, evaluate_random, EvalPolicy, EvalResult};
use opr_learner::algorithm::AlgorithmKind;
use opr_learner::net::Model;
use opr_learner::worker::Summary;
use plotters::prelude::*;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Every run is evaluated on the episodes of this seed, so all algorithms meet the same maps.
const EVAL_SEED: u64 = 0x7ab1e_1;
/// Points of the learning curves' common env-step grid.
const CURVE_POINTS: usize = 50;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComparisonFile {
    comparison: Comparison,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Comparison {
    /// The run config every run starts from (relative to the sweep file).
    base: PathBuf,
    /// `learner.algorithm` values, in table order.
    algorithms: Vec<AlgorithmKind>,
    #[serde(default = "default_seeds")]
    seeds: Vec<u64>,
    /// Evaluation episodes of each run's final weights (and of the random policy).
    #[serde(default = "default_eval")]
    eval_episodes: usize,
    /// How evaluation picks actions: "greedy" (default, as seed 001 evaluates: argmax π, argmax
    /// Q for DQN) or "sampled" (from π; DQN's ε is 0 at evaluation, so it stays greedy).
    #[serde(default)]
    eval_policy: EvalPolicy,
    /// Step limit of an evaluation episode.
    #[serde(default = "default_eval_steps")]
    eval_max_steps: usize,
    /// A seed counts as reliable when its evaluation completes at least this share (the paper's
    /// 10 of 100 episodes).
    #[serde(default = "default_reliable")]
    reliable_completed: f64,
    /// Overrides for every run (`key=value`, as with --set).
    #[serde(default)]
    set: Vec<String>,
    /// Overrides for one algorithm's runs, after `set`: `dqn = ["learner.dqn.replay_ratio=2"]`.
    #[serde(default)]
    per_algorithm: BTreeMap<String, Vec<String>>,
}

fn default_seeds() -> Vec<u64> {
    vec![1]
}
fn default_eval() -> usize {
    100
}
fn default_eval_steps() -> usize {
    500
}
fn default_reliable() -> f64 {
    0.1
}

/// One run: an algorithm with a seed.
#[derive(Clone, Copy, Debug)]
pub struct Run {
    algorithm: AlgorithmKind,
    seed: u64,
}

impl Run {
    fn dir_name(&self) -> String {
        format!("{}-s{}", self.algorithm.name(), self.seed)
    }
    fn overrides(&self, c: &Comparison) -> Vec<String> {
        let mut o = c.set.clone();
        o.extend(c.per_algorithm.get(self.algorithm.name()).into_iter().flatten().cloned());
        o.push(format!("learner.algorithm={:?}", self.algorithm.name()));
        o.push(format!("run.seed={}", self.seed));
        o
    }
}

/// Whether `path` is a comparison (a `[comparison]` section) rather than a curriculum sweep.
pub fn is_comparison(path: &Path) -> Result<bool> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read sweep {}", path.display()))?;
    let table: toml::Table = text.parse().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(table.contains_key("comparison"))
}

/// Reads a comparison file and checks it: the base config and every run's config must load.
/// Returns the comparison, its text, the base config and the runs.
pub fn load(path: &Path) -> Result<(Comparison, String, crate::config::RunConfig, Vec<Run>)> {
    let (file, text, dir) = crate::experiment::read_sweep_file::<ComparisonFile>(path)?;
    let c = file.comparison;
    if c.algorithms.is_empty() || c.seeds.is_empty() {
        bail!("{}: comparison.algorithms and comparison.seeds must not be empty", path.display());
    }
    // As the first run reads it: `set` may hold keys only some algorithms take (a DQN sweep's
    // `learner.dqn.dueling`), which the base's own algorithm would refuse.
    let first = Run { algorithm: c.algorithms[0], seed: c.seeds[0] };
    let base = crate::config::RunConfig::load(Some(&dir.join(&c.base)), &first.overrides(&c))?;
    if let Some(name) = c.per_algorithm.keys().find(|k| !c.algorithms.iter().any(|a| a.name() == k.as_str())) {
        bail!("{}: comparison.per_algorithm.{name} names no algorithm of comparison.algorithms ({})", path.display(), c.algorithms.iter().map(|a| a.name()).collect::<Vec<_>>().join(", "));
    }
    let mut seen = std::collections::HashSet::new();
    anyhow::ensure!(c.algorithms.iter().all(|a| seen.insert(a.name())), "{}: an algorithm appears twice in comparison.algorithms", path.display());
    let mut seen = std::collections::HashSet::new();
    anyhow::ensure!(c.seeds.iter().all(|s| seen.insert(*s)), "{}: a seed appears twice in comparison.seeds", path.display());
    anyhow::ensure!(c.eval_episodes >= 1 && c.eval_max_steps >= 1, "{}: comparison.eval_episodes and eval_max_steps must be at least 1", path.display());
    anyhow::ensure!((0.0..=1.0).contains(&c.reliable_completed), "{}: comparison.reliable_completed is a share, 0..=1", path.display());
    let runs: Vec<Run> = c.algorithms.iter().flat_map(|&algorithm| c.seeds.iter().map(move |&seed| Run { algorithm, seed })).collect();
    for r in &runs {
        crate::config::RunConfig::load(Some(&dir.join(&c.base)), &r.overrides(&c)).with_context(|| format!("{}: run {}", path.display(), r.dir_name()))?;
    }
    Ok((c, text, base, runs))
}

/// What one finished run gave.
struct Outcome {
    run: Run,
    summary: Summary,
    eval: EvalResult,
    /// (env steps, training completion of the last episodes, their mean return), as logged.
    curve: Vec<(f64, f64, f64)>,
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    let (c, text, base, runs) = load(&args.sweep)?;
    let dir = args.sweep.parent().map(Path::to_path_buf).unwrap_or_default();
    let out = crate::experiment::output_folder(args, &base, &text)?;
    let started = std::time::Instant::now();
    let random = evaluate_random(&base.run.world, 0, c.eval_episodes, c.eval_max_steps, EVAL_SEED)?;

    let (outcomes, failed) = train_and_collect(args, &out, &runs, Run::dir_name, |run, run_dir| train_run(&dir.join(&c.base), &run.overrides(&c), run_dir, finished), |run, run_dir| outcome(run, run_dir, &c))?;
    let wall_s = started.elapsed().as_secs_f64();
    write_results(&out.join("results.csv"), &outcomes, &random)?;
    write_table(&out.join("table.md"), &outcomes, &failed, &c, &base, &random, wall_s)?;
    let groups: Vec<(String, Vec<&[(f64, f64, f64)]>)> = by_algorithm(&outcomes, &c).into_iter().map(|(a, os)| (a.name().to_uppercase(), os.iter().map(|o| o.curve.as_slice()).collect())).collect();
    let title = format!("{}: {} agents, seeds {:?} (mean ± 0.5 σ over seeds)", base.run.world, base.run.agents, c.seeds);
    plot_seed_curves(&out.join("curves.png"), &title, "completed (share of the last training episodes)", &groups)?;
    eprintln!("comparison done in {wall_s:.0} s: {}/table.md, results.csv, curves.png", out.display());
    print!("{}", std::fs::read_to_string(out.join("table.md"))?);
    if !failed.is_empty() {
        bail!("{} of {} runs failed (listed in table.md):{}", failed.len(), runs.len(), failed.iter().map(|f| format!("\n  {f}")).collect::<String>());
    }
    Ok(())
}

/// Trains each run in `out/runs/<name>` (unless `--no-train`; `train` skips a finished one) and
/// collects what `outcome` makes of its folder (None: not trained to its end). A run that fails is
/// listed, not fatal: the other runs of the table still count; none finished is an error.
pub(crate) fn train_and_collect<R, O>(
    args: &ExperimentArgs,
    out: &Path,
    runs: &[R],
    name: impl Fn(&R) -> String,
    train: impl Fn(&R, &Path) -> Result<()>,
    outcome: impl Fn(&R, &Path) -> Result<Option<O>>,
) -> Result<(Vec<O>, Vec<String>)> {
    let started = std::time::Instant::now();
    let (mut outcomes, mut failed) = (Vec::new(), Vec::new());
    for (i, run) in runs.iter().enumerate() {
        let run_dir = out.join("runs").join(name(run));
        if !args.no_train {
            eprintln!("[{}/{}] training {} ({:.0} s so far)", i + 1, runs.len(), name(run), started.elapsed().as_secs_f64());
            if let Err(e) = train(run, &run_dir) {
                eprintln!("  {e:#}");
                failed.push(format!("{}: {e:#}", name(run)));
                continue;
            }
        }
        match outcome(run, &run_dir) {
            Ok(Some(o)) => outcomes.push(o),
            Ok(None) => eprintln!("skipping {}: not trained to its end", name(run)),
            Err(e) => failed.push(format!("{}: {e:#}", name(run))),
        }
    }
    anyhow::ensure!(!outcomes.is_empty(), "no run of {} has finished: nothing to tabulate{}", args.sweep.display(), failed.iter().map(|f| format!("\n  {f}")).collect::<String>());
    Ok((outcomes, failed))
}

/// A run is done when it spent its budget (or solved the task).
pub(crate) fn finished(s: &Summary) -> bool {
    s.solved || s.stop_reason.starts_with("step budget")
}

/// A finished run, evaluated (None: not trained to its end).
fn outcome(run: &Run, run_dir: &Path, c: &Comparison) -> Result<Option<Outcome>> {
    let Ok(summary_text) = std::fs::read_to_string(run_dir.join("summary.json")) else { return Ok(None) };
    let summary: Summary = serde_json::from_str(&summary_text).with_context(|| format!("{}/summary.json", run_dir.display()))?;
    if !finished(&summary) {
        return Ok(None);
    }
    crate::experiment::check_overrides(run_dir, &run.overrides(c))?;
    eprintln!("  evaluating {} on {} episodes", run.dir_name(), c.eval_episodes);
    let eval = evaluate_final(run_dir, c)?;
    let curve = read_curve(&run_dir.join("metrics.csv"))?;
    Ok(Some(Outcome { run: *run, summary, eval, curve }))
}

/// The run's final weights, evaluated as `eval_policy` says; cached in `eval.csv`.
fn evaluate_final(run_dir: &Path, c: &Comparison) -> Result<EvalResult> {
    let cfg = crate::config::RunConfig::load(Some(&run_dir.join("config.toml")), &[])?;
    let model = Model::new(cfg.net(), 0)?;
    let meta = opr_learner::checkpoint::load_weights(run_dir, &model)?.with_context(|| format!("{}: no checkpoint (did the run finish?)", run_dir.display()))?;
    let cache_path = run_dir.join("eval.csv");
    let mut cache = read_eval_cache(&cache_path)?;
    // The step limit is part of what was evaluated (the episodes' seed is EVAL_SEED, fixed); `+ends`:
    // with where the failures ended (a row of an older build is evaluated again).
    let key = (format!("{}@{}+ends", meta.tensors, c.eval_max_steps), 0);
    if let Some(r) = cache.get(&key).filter(|r| r.episodes == c.eval_episodes && r.policy == c.eval_policy && !r.timed_out.is_nan()) {
        return Ok(*r);
    }
    let policy = crate::experiment::evaluated_policy(model, cfg.learner.algorithm);
    let r = evaluate_policy(&cfg.run.world, &policy, c.eval_policy, 0, c.eval_episodes, c.eval_max_steps, EVAL_SEED)?;
    cache.insert(key, r);
    write_eval_cache(&cache_path, &cache)?;
    Ok(r)
}

/// env_steps, success and mean_return of the rows of a run's metrics.csv (from its first finished
/// episode on: before it, both read 0).
pub(crate) fn read_curve(path: &Path) -> Result<Vec<(f64, f64, f64)>> {
    let rows = crate::plot::read_columns(path, &["env_steps", "success", "mean_return", "episodes"])?;
    Ok(rows.into_iter().filter(|r| r[3] > 0.0).map(|r| (r[0], r[1], r[2])).collect())
}

/// Mean and sample standard deviation (n − 1; 0 for one value).
pub(crate) fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let m = xs.iter().sum::<f64>() / n;
    (m, (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt())
}

/// Training seconds per million env steps.
fn s_per_1m(s: &Summary) -> f64 {
    s.wall_s * 1e6 / s.env_steps.max(1) as f64
}

/// The outcomes of one algorithm, in sweep order.
fn by_algorithm<'a>(outcomes: &'a [Outcome], c: &Comparison) -> Vec<(AlgorithmKind, Vec<&'a Outcome>)> {
    c.algorithms.iter().map(|&a| (a, outcomes.iter().filter(|o| o.run.algorithm == a).collect::<Vec<_>>())).filter(|(_, os)| !os.is_empty()).collect()
}

/// A row per run, then the uniformly random policy's on the same episodes (algorithm `random`).
fn write_results(path: &Path, outcomes: &[Outcome], random: &EvalResult) -> Result<()> {
    let mut s = String::from("algorithm,seed,env_steps,train_wall_s,s_per_1m_steps,completed,avg_score,spl,mean_length,eval_episodes,ended_unsuccessful,timed_out,ended_unsuccessful_speed,timed_out_distance\n");
    let opt = |x| crate::experiment::optional(x, Some(3));
    let r = random;
    let _ = writeln!(s, "random,,0,0,0,{:.4},{:.4},{:.4},{:.1},{},{:.4},{:.4},{},{}", r.success, r.mean_reward, r.spl, r.mean_length, r.episodes, r.ended_unsuccessful, r.timed_out, opt(r.ended_unsuccessful_speed), opt(r.timed_out_distance));
    for o in outcomes {
        let e = &o.eval;
        let per_m = s_per_1m(&o.summary);
        let _ = writeln!(s, "{},{},{},{:.1},{:.1},{:.4},{:.4},{:.4},{:.1},{},{:.4},{:.4},{},{}", o.run.algorithm.name(), o.run.seed, o.summary.env_steps, o.summary.wall_s, per_m, e.success, e.mean_reward, e.spl, e.mean_length, e.episodes, e.ended_unsuccessful, e.timed_out, opt(e.ended_unsuccessful_speed), opt(e.timed_out_distance));
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

fn write_table(path: &Path, outcomes: &[Outcome], failed: &[String], c: &Comparison, base: &crate::config::RunConfig, random: &EvalResult, wall_s: f64) -> Result<()> {
    let mut s = String::new();
    let _ = writeln!(s, "# Algorithms on `{}`: seed 001's Table I\n", base.run.world);
    let _ = writeln!(
        s,
        "{} agents, {} env steps per run, seeds {:?}. Each run's final weights are evaluated ({}) on the same {} episodes (≤ {} steps); a uniformly random policy completes {:.0} % of them (average score {:.3}). Reliability: share of seeds completing ≥ {:.0} % of the evaluation episodes. Average score: reward per evaluation step. Std: over seeds (n − 1). Wall clock (training + evaluation, this machine): {:.0} s.\n",
        base.run.agents, base.learner.max_env_steps, c.seeds, c.eval_policy.name(), c.eval_episodes, c.eval_max_steps, random.success * 100.0, random.mean_reward, c.reliable_completed * 100.0, wall_s
    );
    let _ = writeln!(s, "| algorithm | reliability | time per 1 M steps (s) | avg. score (best seed) | completed (best seed) | completed, mean ± std over seeds | failed: ended / timed out (mean) |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for (algorithm, os) in by_algorithm(outcomes, c) {
        let completed: Vec<f64> = os.iter().map(|o| o.eval.success).collect();
        let reliable = completed.iter().filter(|&&x| x >= c.reliable_completed).count();
        let per_m: Vec<f64> = os.iter().map(|o| s_per_1m(&o.summary)).collect();
        // Ties go to the higher score, then to the first seed.
        let best = os.iter().rev().max_by(|a, b| a.eval.success.total_cmp(&b.eval.success).then(a.eval.mean_reward.total_cmp(&b.eval.mean_reward))).expect("one run at least");
        let (m, sd) = mean_std(&completed);
        let ended = mean_std(&os.iter().map(|o| o.eval.ended_unsuccessful).collect::<Vec<_>>()).0;
        let timed_out = mean_std(&os.iter().map(|o| o.eval.timed_out).collect::<Vec<_>>()).0;
        let _ = writeln!(
            s,
            "| {} | {:.0} % ({reliable}/{}) | {:.1} | {:.3} (seed {}) | {:.0} % | {:.1} ± {:.1} % | {:.1} % / {:.1} % |",
            algorithm.name().to_uppercase(),
            100.0 * reliable as f64 / os.len() as f64,
            os.len(),
            mean_std(&per_m).0,
            best.eval.mean_reward,
            best.run.seed,
            best.eval.success * 100.0,
            m * 100.0,
            sd * 100.0,
            ended * 100.0,
            timed_out * 100.0
        );
    }
    let _ = writeln!(s, "\nThe paper (one GPU box, its reward): DQN 100 % / 3380 s / −1.156 / 85 %, A2C 100 % / 2450 s / −0.957 / 88 %, ACER 40 % / 2859 s / −0.990 / 87 %, ACKTR 100 % / 2097 s / −1.190 / 86 %. Average scores are not comparable: this world scales eq. 5 and pays for approach (see `actor/src/pointgoal.rs`).\n");
    if !failed.is_empty() {
        let _ = writeln!(s, "**Failed runs** (left out of the table above):\n");
        for f in failed {
            let _ = writeln!(s, "* {f}");
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s, "Failed: share of evaluation episodes the world ended without success (on pointgoal a crash) / stopped at the step limit. In the table below, where the world says: the mean speed at those ends, and the mean distance to the goal where the limit stopped them.\n");
    let _ = writeln!(s, "## Every run\n\n| algorithm | seed | env steps | train s | completed | avg. score | SPL | mean length | ended unsuccessful (speed) | timed out (distance to goal) |\n|---|---|---|---|---|---|---|---|---|---|");
    let or_dash = |x: Option<f64>, unit: &str| x.map_or("–".to_string(), |x| format!("{x:.2} {unit}"));
    for o in outcomes {
        let e = &o.eval;
        let (speed, distance) = (or_dash(e.ended_unsuccessful_speed, "m/s"), or_dash(e.timed_out_distance, "m"));
        let _ = writeln!(s, "| {} | {} | {} | {:.1} | {:.0} % | {:.3} | {:.3} | {:.1} | {:.0} % ({speed}) | {:.0} % ({distance}) |", o.run.algorithm.name(), o.run.seed, o.summary.env_steps, o.summary.wall_s, e.success * 100.0, e.mean_reward, e.spl, e.mean_length, e.ended_unsuccessful * 100.0, e.timed_out * 100.0);
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// Per grid point: mean and std over seeds of (completion, return), each run's value being its
/// last logged row at or before the point (None before its first row).
fn curve_stats(curves: &[&[(f64, f64, f64)]], grid: &[f64]) -> Vec<Option<((f64, f64), (f64, f64))>> {
    grid.iter()
        .map(|&x| {
            let at: Vec<(f64, f64)> = curves.iter().filter_map(|c| c.iter().rev().find(|p| p.0 <= x).map(|p| (p.1, p.2))).collect();
            (!at.is_empty()).then(|| (mean_std(&at.iter().map(|p| p.0).collect::<Vec<_>>()), mean_std(&at.iter().map(|p| p.1).collect::<Vec<_>>())))
        })
        .collect()
}

/// Two panels, training success (`success_label`) and mean return over env steps: per group (a
/// label and its seeds' curves of (env steps, success, return)) its mean over seeds and a
/// ±0.5 σ band.
pub(crate) fn plot_seed_curves(path: &Path, title: &str, success_label: &str, curves: &[(String, Vec<&[(f64, f64, f64)]>)]) -> Result<()> {
    register_font()?;
    let max_x = curves.iter().flat_map(|(_, cs)| cs.iter().filter_map(|c| c.last().map(|p| p.0))).fold(1.0, f64::max);
    let grid: Vec<f64> = (0..=CURVE_POINTS).map(|i| max_x * i as f64 / CURVE_POINTS as f64).collect();
    let groups: Vec<(&str, Vec<Option<((f64, f64), (f64, f64))>>)> = curves.iter().map(|(label, cs)| (label.as_str(), curve_stats(cs, &grid))).collect();
    let returns = groups.iter().flat_map(|(_, st)| st.iter().flatten().flat_map(|(_, (m, sd))| [m - sd / 2.0, m + sd / 2.0]));
    let (lo, hi) = returns.fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let (lo, hi) = if lo < hi { (lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)) } else { (lo - 1.0, lo + 1.0) };

    let root = BitMapBackend::new(path, (1280, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, (FONT, 22))?;
    let panels = root.split_evenly((1, 2));
    let panel_specs = [(success_label, 0.0, 1.02, 0usize), ("mean return of the last training episodes", lo, hi, 1)];
    for (area, &(y_desc, y0, y1, which)) in panels.iter().zip(&panel_specs) {
        let mut chart = ChartBuilder::on(area).margin(12).x_label_area_size(40).y_label_area_size(60).build_cartesian_2d(0.0..max_x / 1e6, y0..y1)?;
        chart.configure_mesh().x_desc("env steps (millions)").y_desc(y_desc).label_style((FONT, 14)).axis_desc_style((FONT, 15)).draw()?;
        for (i, (label, stats)) in groups.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let pick = |st: &((f64, f64), (f64, f64))| if which == 0 { st.0 } else { st.1 };
            let pts: Vec<(f64, f64, f64)> = grid.iter().zip(stats).filter_map(|(&x, st)| st.as_ref().map(|st| (x / 1e6, pick(st).0, pick(st).1))).collect();
            let band: Vec<(f64, f64)> = pts.iter().map(|&(x, m, sd)| (x, m + sd / 2.0)).chain(pts.iter().rev().map(|&(x, m, sd)| (x, m - sd / 2.0))).collect();
            chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.18).filled())))?;
            let line = chart.draw_series(LineSeries::new(pts.iter().map(|&(x, m, _)| (x, m)), colour.stroke_width(2)))?;
            if which == 0 {
                line.label(label.to_string()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            }
        }
        if which == 0 {
            chart.configure_series_labels().position(SeriesLabelPosition::UpperLeft).label_font((FONT, 15)).background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
        }
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(algorithm: AlgorithmKind, seed: u64, curve: Vec<(f64, f64, f64)>) -> Outcome {
        let summary: Summary = serde_json::from_value(serde_json::json!({
            "run_id": "r", "solved": false, "mean_return_last20": 0.0, "mean_length_last20": 0.0, "success_last20": 0.0,
            "env_steps": 1000, "updates": 1, "episodes": 1, "wall_s": 1.0, "frames_per_s": 1.0, "mean_policy_lag": 0.0,
            "rejected": 0, "stop_reason": "step budget of 1000 env steps spent", "stages_done": 0, "off_policy_updates": 0
        }))
        .unwrap();
        Outcome { run: Run { algorithm, seed }, summary, eval: EvalResult::default(), curve }
    }

    #[test]
    fn curves_average_the_seeds_last_rows_at_each_grid_point() {
        let a = outcome(AlgorithmKind::A2c, 1, vec![(100.0, 0.2, -4.0), (200.0, 0.6, 2.0)]);
        let b = outcome(AlgorithmKind::A2c, 2, vec![(150.0, 0.4, 0.0)]);
        let st = curve_stats(&[&a.curve, &b.curve], &[50.0, 120.0, 160.0, 250.0]);
        assert!(st[0].is_none(), "before any row");
        assert_eq!(st[1], Some(((0.2, 0.0), (-4.0, 0.0))), "only seed 1 has logged");
        let ((m, sd), (r, _)) = st[2].unwrap();
        assert!((m - 0.3).abs() < 1e-12 && (sd - 0.02f64.sqrt()).abs() < 1e-12 && (r + 2.0).abs() < 1e-12, "{:?}", st[2]);
        assert!((st[3].unwrap().0 .0 - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_comparison_names_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("pointgoal.toml");
        let write = |body: &str| {
            let p = dir.path().join("c.toml");
            std::fs::write(&p, format!("[comparison]\nbase = {:?}\n{body}", base.display().to_string())).unwrap();
            p
        };
        let e = format!("{:#}", load(&write("algorithms = [\"a2c\"]\nper_algorithm = { dqn = [] }")).unwrap_err());
        assert!(e.contains("per_algorithm.dqn"), "{e}");
        let e = format!("{:#}", load(&write("algorithms = [\"a2c\", \"a2c\"]")).unwrap_err());
        assert!(e.contains("twice"), "{e}");
        let e = format!("{:#}", load(&write("algorithms = [\"sarsa\"]")).unwrap_err());
        assert!(e.contains("sarsa"), "{e}");
        let e = format!("{:#}", load(&write("algorithms = [\"a2c\"]\nset = [\"learner.a2c.lr=-1\"]")).unwrap_err());
        assert!(e.contains("learner.a2c.lr"), "{e}");
        let (_, _, _, runs) = load(&write("algorithms = [\"a2c\", \"dqn\"]\nseeds = [3, 4]\nper_algorithm = { dqn = [\"replay.transitions=100000\"] }")).unwrap();
        assert_eq!(runs.iter().map(Run::dir_name).collect::<Vec<_>>(), ["a2c-s3", "a2c-s4", "dqn-s3", "dqn-s4"]);
        // A key of the sweep's algorithm in `set`, which the base's A2C alone would refuse.
        let (_, _, base, _) = load(&write("algorithms = [\"dqn\"]\nset = [\"learner.dqn.dueling=true\", \"replay.transitions=100000\"]")).unwrap();
        assert!(base.learner.dqn.dueling);
        // The project's own sweeps load (the full one starts with DQN, its transitions in per_algorithm).
        for sweep in ["pointgoal-table1.toml", "pointgoal-table1-short.toml"] {
            load(&Path::new(env!("CARGO_MANIFEST_DIR")).join(sweep)).unwrap_or_else(|e| panic!("{sweep}: {e:#}"));
        }
    }
}

