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

    let s = a.scale as f32;
    let (wpx, hpx) = ((scene.nx as f32 * GRID * s) as u32 + 20, (scene.nz as f32 * GRID * s) as u32 + 20);
    // Top-down: x to the right, z downwards on the image; 10 px margin.
    let px = |x: f32, z: f32| ((10.0 + x * s) as i32, (10.0 + z * s) as i32);
    {
        let root = BitMapBackend::new(&a.out, (wpx, hpx)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut boxes = scene.boxes.clone();
        boxes.retain(|b| b.class != class::FLOOR);
        // Low furniture first, so what stands on it is drawn on top.
        boxes.sort_by(|p, q| (p.center.y + p.half.y).total_cmp(&(q.center.y + q.half.y)));
        for b in &boxes {
            let (lo, hi) = (b.center - b.half, b.center + b.half);
            let mut color = class_color(b.class);
            if b.class == class::TARGET_CLASS0 + target as u8 {
                color = RGBColor(40, 180, 40);
            }
            root.draw(&Rectangle::new([px(lo.x, lo.z), px(hi.x, hi.z)], color.filled()))?;
        }
        // Rays of the chosen step: from the camera to what each ray of the middle row hits.
        let p = poses[ray_step];
        let c = scene.cell_center(scene.cell(p.i, p.j));
        let obs = scene.observation(p);
        let (cols, rows) = (scene.params.cols, scene.params.rows);
        let dirs = scene.ray_dirs(p.heading, p.horizon);
        for r in [rows / 2] {
            for col in 0..cols {
                let k = r * cols + col;
                let dist = obs[k] as f32 / 255.0 * opr_actor::objnav::MAX_DEPTH;
                let end = c + dirs[k] * dist;
                let color = if obs[cols * rows + k] >= class::TARGET_CLASS0 { RGBColor(255, 120, 0) } else { RGBColor(80, 140, 255) };
                root.draw(&PathElement::new(vec![px(c.x, c.z), px(end.x, end.z)], color.stroke_width(1)))?;
            }
        }
        let path: Vec<(i32, i32)> = poses.iter().map(|p| {
            let c = scene.cell_center(scene.cell(p.i, p.j));
            px(c.x, c.z)
        }).collect();
        root.draw(&PathElement::new(path.clone(), BLACK.stroke_width(3)))?;
        root.draw(&Circle::new(path[0], 6, BLUE.filled()))?;
        root.draw(&Circle::new(*path.last().expect("a path has a start"), 6, if info.success { GREEN.filled() } else { RED.filled() }))?;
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
