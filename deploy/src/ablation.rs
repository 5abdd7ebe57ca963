//! `opr experiment <sweep>.toml` with an `[ablation]` section: variants of one run config × seeds,
//! each run's final weights evaluated on held-out worlds (HiNL's Table 2: success, SPL, and both
//! on the episodes of at least 5 steps). Every run is an `opr up` child process. Writes
//! `results.csv` (a row per run), `table.md` (per variant mean ± std over seeds, its difference to
//! the first variant, every run) and `curves.png` (training success and return over env steps,
//! mean ± 0.5 σ over seeds).
//!
//! A run that spent its budget is not trained again, and evaluations are cached in
//! `<run>/eval.csv`, so an interrupted ablation continues.

use crate::compare::{finished, mean_std, plot_seed_curves, read_curve, train_and_collect};
use crate::experiment::{check_overrides, read_eval_cache, train_run, write_eval_cache, ExperimentArgs};
use anyhow::{bail, Context, Result};
use opr_actor::evaluate::{evaluate_policy, evaluate_random, EvalPolicy, EvalResult, LONG_EPISODE_STEPS};
use opr_actor::world::WorldName;
use opr_learner::net::Model;
use opr_learner::worker::Summary;
use serde::Deserialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Every run is evaluated on the episodes of this seed, so all variants meet the same episodes.
const EVAL_SEED: u64 = 0x4a11_7e57;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AblationFile {
    ablation: Ablation,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Ablation {
    /// The run config every run starts from (relative to the sweep file).
    base: PathBuf,
    /// In table order; the first is the baseline the others are compared with.
    variants: Vec<Variant>,
    seeds: Vec<u64>,
    /// Where the final weights are evaluated: held-out scenes (`objnav:20-29:…`).
    eval_world: WorldName,
    /// Evaluated too, to show what generalises: the training world (`run.world`) if true.
    #[serde(default = "yes")]
    eval_training_world: bool,
    #[serde(default = "default_eval")]
    eval_episodes: usize,
    #[serde(default = "default_eval_steps")]
    eval_max_steps: usize,
    /// How evaluation picks actions: "sampled" (default: π as trained) or "greedy".
    #[serde(default = "sampled")]
    eval_policy: EvalPolicy,
    /// Overrides for every run (`key=value`, as with --set), before each variant's own.
    #[serde(default)]
    set: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Variant {
    /// As the table shows it ("HaSE + HbSR").
    name: String,
    /// Its overrides, after `ablation.set`.
    #[serde(default)]
    set: Vec<String>,
}

fn yes() -> bool {
    true
}
fn sampled() -> EvalPolicy {
    EvalPolicy::Sampled
}
fn default_eval() -> usize {
    500
}
fn default_eval_steps() -> usize {
    200
}

/// One run: a variant (its index) with a seed.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Run {
    variant: usize,
    seed: u64,
}

impl Variant {
    /// The variant's name with only letters, digits and '-' (its runs' folder names).
    fn slug(&self) -> String {
        let s: String = self.name.to_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
        s.split('-').filter(|p| !p.is_empty()).collect::<Vec<_>>().join("-")
    }
}

impl Run {
    fn dir_name(&self, a: &Ablation) -> String {
        format!("{}-s{}", a.variants[self.variant].slug(), self.seed)
    }
    fn overrides(&self, a: &Ablation) -> Vec<String> {
        let mut o = a.set.clone();
        o.extend(a.variants[self.variant].set.iter().cloned());
        o.push(format!("run.seed={}", self.seed));
        o
    }
}

/// Whether `path` is an ablation (an `[ablation]` section).
pub fn is_ablation(path: &Path) -> Result<bool> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read sweep {}", path.display()))?;
    let table: toml::Table = text.parse().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(table.contains_key("ablation"))
}

/// Reads an ablation file and checks it: every run's config must load, and the evaluation world
/// must fit the network of every run. Returns the ablation, its text, the base config and the runs.
pub(crate) fn load(path: &Path) -> Result<(Ablation, String, crate::config::RunConfig, Vec<Run>)> {
    let (file, text, dir) = crate::experiment::read_sweep_file::<AblationFile>(path)?;
    let a = file.ablation;
    let base = crate::config::RunConfig::load(Some(&dir.join(&a.base)), &a.set)?;
    anyhow::ensure!(!a.variants.is_empty() && !a.seeds.is_empty(), "{}: ablation.variants and ablation.seeds must not be empty", path.display());
    anyhow::ensure!(a.eval_episodes >= 1 && a.eval_max_steps >= 1, "{}: ablation.eval_episodes and eval_max_steps must be at least 1", path.display());
    let mut seen = std::collections::HashSet::new();
    if let Some(v) = a.variants.iter().find(|v| v.slug().is_empty() || !seen.insert(v.slug())) {
        bail!("{}: variant {:?}: every variant needs a name of its own (letters or digits; its runs' folders are named after it)", path.display(), v.name);
    }
    let mut seen = std::collections::HashSet::new();
    anyhow::ensure!(a.seeds.iter().all(|s| seen.insert(*s)), "{}: a seed appears twice in ablation.seeds", path.display());
    // Seed by seed, so an ablation stopped part way has every variant with as many seeds as it can.
    let runs: Vec<Run> = a.seeds.iter().flat_map(|&seed| (0..a.variants.len()).map(move |variant| Run { variant, seed })).collect();
    for r in &runs {
        let cfg = crate::config::RunConfig::load(Some(&dir.join(&a.base)), &r.overrides(&a)).with_context(|| format!("{}: run {}", path.display(), r.dir_name(&a)))?;
        anyhow::ensure!(
            a.eval_world.spec().obs == cfg.run.world.spec().obs,
            "{}: ablation.eval_world {} has other observations or actions than run {}'s world {}: a network trained on one cannot be evaluated on the other",
            path.display(),
            a.eval_world,
            r.dir_name(&a),
            cfg.run.world
        );
    }
    Ok((a, text, base, runs))
}

/// What one finished run gave.
struct Outcome {
    run: Run,
    summary: Summary,
    held_out: EvalResult,
    training: Option<EvalResult>,
    curve: Vec<(f64, f64, f64)>,
}

pub fn run(args: &ExperimentArgs) -> Result<()> {
    let (a, text, base, runs) = load(&args.sweep)?;
    let dir = args.sweep.parent().map(Path::to_path_buf).unwrap_or_default();
    let out = crate::experiment::output_folder(args, &base, &text)?;
    let started = std::time::Instant::now();
    let random = evaluate_random(&a.eval_world, 0, a.eval_episodes, a.eval_max_steps, EVAL_SEED)?;
    let name = |run: &Run| run.dir_name(&a);
    // A finished folder is checked against its variant's overrides (`check_overrides`).
    let train = |run: &Run, run_dir: &Path| train_run(&dir.join(&a.base), &run.overrides(&a), run_dir, finished);
    let (outcomes, failed) = train_and_collect(args, &out, &runs, name, train, |run, run_dir| outcome(run, run_dir, &a))?;
    let wall_s = started.elapsed().as_secs_f64();
    write_results(&out.join("results.csv"), &outcomes, &a)?;
    write_table(&out.join("table.md"), &outcomes, &failed, &a, &base, &random, wall_s)?;
    // A variant with fewer finished seeds than the sweep's says how many its curve is.
    let label = |v: usize, n: usize| if n < a.seeds.len() { format!("{} ({n} of {} seeds)", a.variants[v].name, a.seeds.len()) } else { a.variants[v].name.clone() };
    let groups: Vec<(String, Vec<&[(f64, f64, f64)]>)> = by_variant(&outcomes, &a).into_iter().map(|(v, os)| (label(v, os.len()), os.iter().map(|o| o.curve.as_slice()).collect())).collect();
    let title = format!("{}: {} agents, seeds {:?} (mean ± 0.5 σ over seeds)", base.run.world, base.run.agents, a.seeds);
    plot_seed_curves(&out.join("curves.png"), &title, "success (share of the last training episodes)", &groups)?;
    eprintln!("ablation done in {wall_s:.0} s: {}/table.md, results.csv, curves.png", out.display());
    print!("{}", std::fs::read_to_string(out.join("table.md"))?);
    if !failed.is_empty() {
        bail!("{} of {} runs failed (listed in table.md):{}", failed.len(), runs.len(), failed.iter().map(|f| format!("\n  {f}")).collect::<String>());
    }
    Ok(())
}

/// A finished run, evaluated (None: not trained to its end).
fn outcome(run: &Run, run_dir: &Path, a: &Ablation) -> Result<Option<Outcome>> {
    let Ok(summary_text) = std::fs::read_to_string(run_dir.join("summary.json")) else { return Ok(None) };
    let summary: Summary = serde_json::from_str(&summary_text).with_context(|| format!("{}/summary.json", run_dir.display()))?;
    if !finished(&summary) {
        return Ok(None);
    }
    check_overrides(run_dir, &run.overrides(a))?;
    let cfg = crate::config::RunConfig::load(Some(&run_dir.join("config.toml")), &[])?;
    eprintln!("  evaluating {} on {} episodes of {}", run.dir_name(a), a.eval_episodes, a.eval_world);
    let held_out = evaluate_final(run_dir, &cfg, &a.eval_world, a)?;
    let training = if a.eval_training_world { Some(evaluate_final(run_dir, &cfg, &cfg.run.world, a)?) } else { None };
    let curve = read_curve(&run_dir.join("metrics.csv"))?;
    Ok(Some(Outcome { run: *run, summary, held_out, training, curve }))
}

/// The run's final weights on `world`; cached in the run's `eval.csv` by checkpoint, world, step
/// limit and policy.
fn evaluate_final(run_dir: &Path, cfg: &crate::config::RunConfig, world: &WorldName, a: &Ablation) -> Result<EvalResult> {
    let model = Model::new(cfg.net(), 0)?;
    let meta = opr_learner::checkpoint::load_weights(run_dir, &model)?.with_context(|| format!("{}: no checkpoint (did the run finish?)", run_dir.display()))?;
    let cache_path = run_dir.join("eval.csv");
    let mut cache = read_eval_cache(&cache_path)?;
    let key = (format!("{}@{}@{}", meta.tensors, world.slug(), a.eval_max_steps), 0);
    if let Some(r) = cache.get(&key).filter(|r| r.episodes == a.eval_episodes && r.policy == a.eval_policy) {
        return Ok(*r);
    }
    let policy = crate::experiment::evaluated_policy(model, cfg.learner.algorithm);
    let r = evaluate_policy(world, &policy, a.eval_policy, 0, a.eval_episodes, a.eval_max_steps, EVAL_SEED)?;
    cache.insert(key, r);
    write_eval_cache(&cache_path, &cache)?;
    Ok(r)
}

/// The outcomes of each variant (by index), in sweep order; variants without one left out.
fn by_variant<'a>(outcomes: &'a [Outcome], a: &Ablation) -> Vec<(usize, Vec<&'a Outcome>)> {
    (0..a.variants.len()).map(|v| (v, outcomes.iter().filter(|o| o.run.variant == v).collect::<Vec<_>>())).filter(|(_, os)| !os.is_empty()).collect()
}

fn write_results(path: &Path, outcomes: &[Outcome], a: &Ablation) -> Result<()> {
    let mut s = String::from("variant,seed,env_steps,train_wall_s,success,spl,long_episodes,long_success,long_spl,mean_length,eval_episodes,train_world_success,train_world_spl\n");
    for o in outcomes {
        let e = &o.held_out;
        let (ts, tspl) = o.training.map_or((String::new(), String::new()), |t| (format!("{:.4}", t.success), format!("{:.4}", t.spl)));
        let _ = writeln!(s, "{},{},{},{:.1},{:.4},{:.4},{},{:.4},{:.4},{:.1},{},{ts},{tspl}", a.variants[o.run.variant].slug(), o.run.seed, o.summary.env_steps, o.summary.wall_s, e.success, e.spl, e.long_episodes, e.long_success, e.long_spl, e.mean_length, e.episodes);
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// "m ± sd" in percent over the seeds' values (the value alone for one seed: no spread to show).
fn pct(xs: &[f64]) -> String {
    let (m, sd) = mean_std(xs);
    if xs.len() < 2 {
        return format!("{:.1}", m * 100.0);
    }
    format!("{:.1} ± {:.1}", m * 100.0, sd * 100.0)
}

fn write_table(path: &Path, outcomes: &[Outcome], failed: &[String], a: &Ablation, base: &crate::config::RunConfig, random: &EvalResult, wall_s: f64) -> Result<()> {
    let mut s = String::new();
    let _ = writeln!(s, "# Ablation: trained on `{}`, evaluated on `{}`\n", base.run.world, a.eval_world);
    let _ = writeln!(
        s,
        "{} agents, {} env steps per run, seeds {:?}. Each run's final weights are evaluated ({}) on the same {} episodes of the held-out world (≤ {} steps); L ≥ {LONG_EPISODE_STEPS}: the episodes whose shortest successful episode takes at least {LONG_EPISODE_STEPS} steps ({} of them). A uniformly random policy succeeds in {:.1} % (SPL {:.1} %). Success and SPL in %, mean ± std over seeds (n − 1). Wall clock (training + evaluation, this machine): {:.0} s.\n",
        base.run.agents, base.learner.max_env_steps, a.seeds, a.eval_policy.name(), a.eval_episodes, a.eval_max_steps, random.long_episodes, random.success * 100.0, random.spl * 100.0, wall_s
    );
    let train_col = if a.eval_training_world { format!(" success on `{}` |", base.run.world) } else { String::new() };
    let _ = writeln!(s, "| variant | runs | success | SPL | success, L ≥ {LONG_EPISODE_STEPS} | SPL, L ≥ {LONG_EPISODE_STEPS} | Δ success | Δ SPL |{train_col}");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|{}", if a.eval_training_world { "---|" } else { "" });
    let groups = by_variant(outcomes, a);
    let mean_of = |os: &[&Outcome], f: fn(&EvalResult) -> f64| mean_std(&os.iter().map(|o| f(&o.held_out)).collect::<Vec<_>>()).0;
    let baseline = groups.first().filter(|(v, _)| *v == 0).map(|(_, os)| (mean_of(os, |e| e.success), mean_of(os, |e| e.spl)));
    for (v, os) in &groups {
        let col = |f: fn(&EvalResult) -> f64| pct(&os.iter().map(|o| f(&o.held_out)).collect::<Vec<_>>());
        let delta = match baseline {
            Some((bs, bspl)) if *v != 0 => format!("{:+.1} | {:+.1}", (mean_of(os, |e| e.success) - bs) * 100.0, (mean_of(os, |e| e.spl) - bspl) * 100.0),
            _ => "— | —".to_string(),
        };
        let train = if a.eval_training_world { format!(" {} |", pct(&os.iter().filter_map(|o| o.training.map(|t| t.success)).collect::<Vec<_>>())) } else { String::new() };
        let _ = writeln!(s, "| {} | {} | {} | {} | {} | {} | {delta} |{train}", a.variants[*v].name, os.len(), col(|e| e.success), col(|e| e.spl), col(|e| e.long_success), col(|e| e.long_spl));
    }
    let _ = writeln!(s, "\nΔ: the variant's mean minus the first variant's (percentage points). HiNL's Table 2 (iTHOR, CNN † / transformer ‡ features): HaSE +3.1 / +2.2 success, HbSR +4.4 / +4.7, the temporal embedding +1.6 (‡); its full model ‡ 80.1 % success / 49.8 % SPL.\n");
    if !failed.is_empty() {
        let _ = writeln!(s, "**Failed runs** (left out of the table above):\n");
        for f in failed {
            let _ = writeln!(s, "* {f}");
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s, "## Every run\n\n| variant | seed | env steps | train s | success | SPL | success, L ≥ {LONG_EPISODE_STEPS} | SPL, L ≥ {LONG_EPISODE_STEPS} | mean length |{}\n|---|---|---|---|---|---|---|---|---|{}", if a.eval_training_world { " training-world success |" } else { "" }, if a.eval_training_world { "---|" } else { "" });
    for o in outcomes {
        let e = &o.held_out;
        let train = o.training.map_or(String::new(), |t| format!(" {:.1} |", t.success * 100.0));
        let _ = writeln!(s, "| {} | {} | {} | {:.0} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |{train}", a.variants[o.run.variant].name, o.run.seed, o.summary.env_steps, o.summary.wall_s, e.success * 100.0, e.spl * 100.0, e.long_success * 100.0, e.long_spl * 100.0, e.mean_length);
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_variant_of_one_seed_shows_no_spread() {
        assert_eq!(pct(&[0.828]), "82.8");
        assert_eq!(pct(&[0.8, 0.9]), "85.0 ± 7.1");
    }

    #[test]
    fn an_ablation_names_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("hinl.toml");
        let write = |body: &str| {
            let p = dir.path().join("a.toml");
            std::fs::write(&p, format!("[ablation]\nbase = {:?}\nseeds = [1, 2]\n{body}", base.display().to_string())).unwrap();
            p
        };
        let held_out = "eval_world = \"objnav:20-29:anytarget:reach=1.5\"\n";
        let e = format!("{:#}", load(&write(&format!("{held_out}variants = [{{ name = \"GRU\" }}, {{ name = \"gru\" }}]"))).unwrap_err());
        assert!(e.contains("name of its own"), "{e}");
        let e = format!("{:#}", load(&write("eval_world = \"objnav:20-29\"\nvariants = [{ name = \"GRU\" }]")).unwrap_err());
        assert!(e.contains("eval_world") && e.contains("other observations"), "{e}");
        let e = format!("{:#}", load(&write(&format!("{held_out}variants = [{{ name = \"x\", set = [\"learner.hase.tau=0\"] }}]"))).unwrap_err());
        assert!(e.contains("learner.hase.tau"), "{e}");
        let (a, _, _, runs) = load(&write(&format!("{held_out}variants = [{{ name = \"GRU\" }}, {{ name = \"HaSE + HbSR\", set = [\"learner.memory=\\\"hase\\\"\"] }}]"))).unwrap();
        assert_eq!(runs.iter().map(|r| r.dir_name(&a)).collect::<Vec<_>>(), ["gru-s1", "hase-hbsr-s1", "gru-s2", "hase-hbsr-s2"]);
        // A run folder answers only for the overrides it was trained with (recorded beside it,
        // or inside it by an older build).
        std::fs::create_dir_all(dir.path().join("runs/hase-hbsr-s1")).unwrap();
        let run_dir = dir.path().join("runs").join(runs[0].dir_name(&a));
        check_overrides(&run_dir, &runs[0].overrides(&a)).unwrap();
        check_overrides(&run_dir, &runs[0].overrides(&a)).unwrap();
        let e = format!("{:#}", check_overrides(&run_dir, &runs[1].overrides(&a)).unwrap_err());
        assert!(e.contains("remove the folder") && e.contains("hase"), "{e}");
        let legacy = dir.path().join("runs").join(runs[1].dir_name(&a));
        std::fs::write(legacy.join("ablation-set.json"), serde_json::to_string(&runs[0].overrides(&a)).unwrap()).unwrap();
        assert!(check_overrides(&legacy, &runs[1].overrides(&a)).is_err());
    }
}
