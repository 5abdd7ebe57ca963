//! What every plot shares: the colours, and a font that plotters draws text with.

use plotters::style::{FontStyle, RGBColor};

pub const PALETTE: [RGBColor; 10] = [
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

/// The family name plots ask for.
pub const FONT: &str = "sans-serif";

/// Registers DejaVu Sans (embedded in the binary) as [`FONT`], once; call before drawing text.
pub fn register_font() -> anyhow::Result<()> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE.get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok());
    anyhow::ensure!(ok, "the embedded DejaVu Sans font did not load");
    Ok(())
}

/// The named numeric columns of a CSV file with a header (metrics.csv), row by row. A missing
/// column or a value that is not a number is an error naming the file, except on the last line,
/// which a live or killed writer may have left half-written: it is left out.
pub fn read_columns(path: &std::path::Path, names: &[&str]) -> anyhow::Result<Vec<Vec<f64>>> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().with_context(|| format!("{} is empty", path.display()))?.split(',').collect();
    let cols = names.iter().map(|n| header.iter().position(|h| h == n).with_context(|| format!("{}: no column {n}", path.display()))).collect::<anyhow::Result<Vec<usize>>>()?;
    let lines: Vec<&str> = lines.filter(|l| !l.trim().is_empty()).collect();
    let mut rows = Vec::with_capacity(lines.len());
    for (k, l) in lines.iter().enumerate() {
        let f: Vec<&str> = l.split(',').collect();
        // More fields than the header names: a newer build appended columns to an older run's
        // file (a resumed run keeps the header it was started with); the named ones still read.
        let row: Option<Vec<f64>> = (f.len() >= header.len()).then(|| cols.iter().map(|&i| f[i].parse::<f64>().ok()).collect()).flatten();
        match row {
            Some(r) => rows.push(r),
            None if k + 1 == lines.len() => {}
            None => anyhow::bail!("{}: bad line {l:?}", path.display()),
        }
    }
    Ok(rows)
}

/// `curves.png` of a run folder from its `metrics.csv`: mean return and success of the last
/// episodes, trained frames/s and policy lag, over env steps; a curriculum's stages shaded.
/// Returns the file written.
pub fn run_curves(run_dir: &std::path::Path) -> anyhow::Result<std::path::PathBuf> {
    use plotters::prelude::*;
    register_font()?;
    let cfg = crate::config::RunConfig::load(Some(&run_dir.join("config.toml")), &[])?;
    let all = read_columns(&run_dir.join("metrics.csv"), &["env_steps", "mean_return", "success", "frames_per_s", "policy_lag", "stage", "target", "episodes"])?;
    // From the first finished episode on (before it the means read 0), and forward in env steps
    // only (a restarted learner resumes from its checkpoint and logs some steps again).
    let mut rows: Vec<Vec<f64>> = Vec::new();
    for r in all.into_iter().filter(|r| r[7] > 0.0) {
        if rows.last().is_none_or(|last| r[0] > last[0]) {
            rows.push(r);
        }
    }
    anyhow::ensure!(!rows.is_empty(), "{}: no episode has finished yet", run_dir.join("metrics.csv").display());
    let x_max = rows.last().map_or(1.0, |r| r[0] / 1e6).max(1e-6);
    // Stages: (first env step, last env step, stage, target) of each run of equal `stage` values.
    let mut stages: Vec<(f64, f64, u32, u32)> = Vec::new();
    for r in &rows {
        let (x, stage, target) = (r[0] / 1e6, r[5] as u32, r[6] as u32);
        match stages.last_mut() {
            Some(s) if s.2 == stage => s.1 = x,
            last => {
                let x0 = last.map_or(0.0, |s| s.1);
                stages.push((x0, x, stage, target));
            }
        }
    }
    let path = run_dir.join("curves.png");
    let root = BitMapBackend::new(&path, (1280, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let target_name = |t: u32| match cfg.run.world {
        opr_actor::world::WorldName::ObjNav(_) => opr_actor::objnav::TARGETS.get(t as usize).map_or_else(|| format!("target {t}"), |n| n.to_string()),
        _ => format!("target {t}"),
    };
    let run_id = run_dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let title = format!("run {run_id}: {}, {}, {} agents", cfg.run.world, cfg.learner.algorithm.name(), cfg.run.agents);
    let root = root.titled(&title, (FONT, 22))?;
    let panels = root.split_evenly((2, 2));
    let specs: [(&str, &str, usize); 4] = [
        ("mean return", "mean return of the last episodes", 1),
        ("success", "success share of the last episodes", 2),
        ("trained frames/s", "env steps trained per second", 3),
        ("policy lag", "policy lag (updates)", 4),
    ];
    for (area, &(label, y_desc, col)) in panels.iter().zip(&specs) {
        let ys = rows.iter().map(|r| r[col]);
        let (lo, hi) = ys.fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let (lo, hi) = match (col, hi - lo.min(0.0)) {
            (2, _) => (0.0, 1.02),
            (_, span) if span > 0.0 => (lo.min(0.0) - 0.05 * span, hi + 0.05 * span),
            _ => (lo - 1.0, hi + 1.0),
        };
        let decimals = if hi - lo > 50.0 { 0 } else { 2 };
        let mut chart = ChartBuilder::on(area).margin(12).x_label_area_size(40).y_label_area_size(70).build_cartesian_2d(0.0..x_max, lo..hi)?;
        chart
            .configure_mesh()
            .x_desc("env steps (millions)")
            .y_desc(y_desc)
            .y_label_formatter(&|v| format!("{v:.decimals$}"))
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .draw()?;
        if stages.len() > 1 {
            for &(x0, x1, stage, target) in &stages {
                let c = PALETTE[stage as usize % PALETTE.len()];
                let shade = chart.draw_series(std::iter::once(Rectangle::new([(x0, lo), (x1, hi)], c.mix(0.12).filled())))?;
                if col == 1 {
                    shade.label(format!("stage {stage}: {}", target_name(target))).legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 18, y + 5)], c.mix(0.4).filled()));
                }
            }
        }
        let colour = RGBColor(20, 20, 20);
        chart.draw_series(LineSeries::new(rows.iter().map(|r| (r[0] / 1e6, r[col])), colour.stroke_width(2)))?.label(label).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2)));
        chart.configure_series_labels().position(SeriesLabelPosition::LowerRight).label_font((FONT, 13)).background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
    }
    root.present()?;
    Ok(run_dir.join("curves.png"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn columns_read_by_name_also_from_rows_a_newer_build_appended_to() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.csv");
        // An older run's header, a row of its build, a row of a newer build (one more column), and
        // a torn last line (a process killed mid-write).
        std::fs::write(&path, "wall_s,env_steps,entropy\n1.0,100,0.5\n2.0,200,0.4,0.02\n3.0,3").unwrap();
        assert_eq!(super::read_columns(&path, &["env_steps", "entropy"]).unwrap(), vec![vec![100.0, 0.5], vec![200.0, 0.4]]);
        std::fs::write(&path, "wall_s,env_steps,entropy\n1.0,100\n2.0,200,0.4\n").unwrap();
        assert!(super::read_columns(&path, &["env_steps"]).unwrap_err().to_string().contains("bad line"));
        assert!(super::read_columns(&path, &["nope"]).unwrap_err().to_string().contains("no column nope"));
    }
}
