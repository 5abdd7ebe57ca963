//! `opr render`: an objnav scene and one episode's path drawn top-down to PNG, with the camera's
//! rays at a chosen step.

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use opr_actor::objnav::{class, Action, ObjNav, ObjNavParams, GRID, TARGETS};
use opr_actor::world::World;
use plotters::prelude::*;
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Driver {
    /// The shortest-path oracle.
    Oracle,
    /// Uniformly random actions.
    Random,
}

#[derive(Args)]
pub struct RenderArgs {
    /// Scene number.
    #[arg(long, default_value_t = 0)]
    scene: u64,
    /// Target name (AlarmClock, Book, …) or id 0–9.
    #[arg(long, default_value = "Kettle")]
    target: String,
    /// Episode seed (start cell and heading).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Who acts.
    #[arg(long, value_enum, default_value_t = Driver::Oracle)]
    driver: Driver,
    /// Draw the camera's rays at this step (default: the last).
    #[arg(long)]
    step: Option<usize>,
    /// Output PNG.
    #[arg(long, short, default_value = "objnav.png")]
    out: PathBuf,
    /// Pixels per metre.
    #[arg(long, default_value_t = 100)]
    scale: u32,
}

fn class_color(c: u8) -> RGBColor {
    match c {
        class::WALL => RGBColor(60, 60, 60),
        class::COUNTER => RGBColor(190, 160, 120),
        class::TABLE => RGBColor(150, 100, 60),
        class::SHELF => RGBColor(120, 90, 160),
        class::STOVE => RGBColor(90, 90, 90),
        c if c >= class::TARGET_CLASS0 => RGBColor(220, 40, 40),
        _ => RGBColor(230, 230, 230),
    }
}

pub fn run(a: RenderArgs) -> Result<()> {
    let target = a.target.parse::<usize>().ok().or_else(|| TARGETS.iter().position(|t| t.eq_ignore_ascii_case(&a.target))).with_context(|| format!("unknown target {:?}; one of {TARGETS:?}", a.target))?;
    anyhow::ensure!(target < TARGETS.len(), "target id {target} is outside 0..{}", TARGETS.len());
    let mut w = ObjNav::new(ObjNavParams { scene: a.scene, ..Default::default() });
    w.set_max_steps(200);
    w.reset(a.seed, target as u32);
    let scene = w.scene().clone();
    let mut poses = vec![w.pose()];
    let mut rng = a.seed;
    loop {
        let act = match a.driver {
            Driver::Oracle => scene.oracle_action(w.pose(), target),
            Driver::Random => {
                rng = opr_actor::world::mix_seed(rng, 1);
                Action::from_u8((rng % 6) as u8)
            }
        };
        let out = w.step(act as u8);
        poses.push(w.pose());
        if out.ended() {
            break;
        }
    }
    let info = w.episode_info();
    let ray_step = a.step.unwrap_or(poses.len() - 1).min(poses.len() - 1);

    crate::plot::register_font()?;
    let (w_m, h_m) = (scene.nx as f32 * GRID, scene.nz as f32 * GRID);
    let s = a.scale as f32;
    // Room for the title, the axes and the legend beside the room.
    let (wpx, hpx) = ((w_m * s) as u32 + 330, (h_m * s) as u32 + 110);
    {
        let root = BitMapBackend::new(&a.out, (wpx, hpx)).into_drawing_area();
        root.fill(&WHITE)?;
        let title = format!("objnav scene {}, target {}: {:?} driver, {} steps, {}", a.scene, TARGETS[target], a.driver, poses.len() - 1, if info.success { "success" } else { "no success" });
        // Top-down: x to the right, z downwards (the z axis runs from h_m at the bottom edge to 0).
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (crate::plot::FONT, 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            // Beyond the room on the right: space for the legend.
            .build_cartesian_2d(0f32..w_m + 260.0 / s, h_m..0f32)?;
        chart.configure_mesh().disable_mesh().x_desc("x (m)").y_desc("z (m)").label_style((crate::plot::FONT, 12)).axis_desc_style((crate::plot::FONT, 13)).draw()?;
        let mut boxes = scene.boxes.clone();
        boxes.retain(|b| b.class != class::FLOOR);
        // Low furniture first, so what stands on it is drawn on top.
        boxes.sort_by(|p, q| (p.center.y + p.half.y).total_cmp(&(q.center.y + q.half.y)));
        let the_target = class::TARGET_CLASS0 + target as u8;
        for b in &boxes {
            let (lo, hi) = (b.center - b.half, b.center + b.half);
            let color = if b.class == the_target { RGBColor(40, 180, 40) } else { class_color(b.class) };
            chart.draw_series(std::iter::once(Rectangle::new([(lo.x, lo.z), (hi.x, hi.z)], color.filled())))?;
        }
        // Rays of the chosen step: from the camera to what each ray of the middle row hits.
        let p = poses[ray_step];
        let c = scene.cell_center(scene.cell(p.i, p.j));
        let obs = scene.observation(p);
        let (cols, rows) = (scene.params.cols, scene.params.rows);
        let dirs = scene.ray_dirs(p.heading, p.horizon);
        let (ray_target, ray_other) = (RGBColor(255, 120, 0), RGBColor(80, 140, 255));
        for col in 0..cols {
            let k = rows / 2 * cols + col;
            let dist = obs[k] as f32 / 255.0 * opr_actor::objnav::MAX_DEPTH;
            let end = c + dirs[k] * dist;
            let color = if obs[cols * rows + k] == the_target { ray_target } else { ray_other };
            chart.draw_series(std::iter::once(PathElement::new(vec![(c.x, c.z), (end.x, end.z)], color.stroke_width(1))))?;
        }
        let path: Vec<(f32, f32)> = poses.iter().map(|p| {
            let c = scene.cell_center(scene.cell(p.i, p.j));
            (c.x, c.z)
        }).collect();
        chart.draw_series(std::iter::once(PathElement::new(path.clone(), BLACK.stroke_width(3))))?;
        chart.draw_series(std::iter::once(Circle::new(path[0], 6, BLUE.filled())))?;
        let end_colour = if info.success { GREEN } else { RED };
        chart.draw_series(std::iter::once(Circle::new(*path.last().expect("a path has a start"), 6, end_colour.filled())))?;
        // The legend: one entry per thing drawn (empty series carry the labels).
        let swatch = |c: RGBColor| move |(x, y): (i32, i32)| Rectangle::new([(x, y - 6), (x + 16, y + 6)], c.filled());
        let entries: Vec<(String, RGBColor, bool)> = vec![
            (format!("target: {}", TARGETS[target]), RGBColor(40, 180, 40), false),
            ("other objects".into(), class_color(class::TARGET_CLASS0), false),
            ("wall".into(), class_color(class::WALL), false),
            ("counter".into(), class_color(class::COUNTER), false),
            ("table".into(), class_color(class::TABLE), false),
            ("shelf".into(), class_color(class::SHELF), false),
            ("stove".into(), class_color(class::STOVE), false),
            (format!("rays at step {ray_step}: hit the target"), ray_target, true),
            ("rays: hit something else".into(), ray_other, true),
            ("path (cell centres)".into(), BLACK, true),
            ("start".into(), BLUE, false),
            (if info.success { "end: success" } else { "end: no success" }.into(), end_colour, false),
        ];
        for (label, colour, is_line) in entries {
            let series = chart.draw_series(std::iter::empty::<Circle<(f32, f32), i32>>())?.label(label);
            if is_line {
                series.legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2)));
            } else {
                series.legend(swatch(colour));
            }
        }
        chart.configure_series_labels().position(SeriesLabelPosition::UpperRight).label_font((crate::plot::FONT, 13)).background_style(WHITE).border_style(BLACK).draw()?;
        root.present()?;
    }
    println!(
        "{}: scene {} target {} ({:?}): {} steps, success {}, path {:.2} m, shortest {:.2} m; rays at step {ray_step}",
        a.out.display(),
        a.scene,
        TARGETS[target],
        a.driver,
        poses.len() - 1,
        info.success,
        info.path_length,
        info.shortest_path.unwrap_or(f32::NAN)
    );
    Ok(())
}
