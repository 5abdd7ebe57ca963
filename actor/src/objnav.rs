//! objnav — the object-goal world of seeds 000 and 004 (AI2-THOR's rules) on rapier3d.
//!
//! A furnished kitchen on a 0.25 m grid (y up, the floor is the xz plane). The agent is a cylinder of
//! radius 0.2 m with a camera at 1.5 m. Actions: MoveAhead (to the neighbouring grid cell the agent
//! faces — 0.25 m, or 0.25·√2 m on a diagonal heading — and not at all if the agent's cylinder would
//! collide there or half way), RotateLeft / RotateRight (45°), LookUp / LookDown (30°, horizon clamped
//! to [−30°, 60°], positive looks down as in AI2-THOR), Done. The sensor is a semantic-depth camera:
//! a grid of rays over a 90° horizontal field of view (square pixels), per ray the distance along the
//! ray quantised to u8 over 0–5 m (255 = nothing within 5 m) and the class id of what it hit.
//! Reward +5 on success, −0.01 per step; Done ends the episode and succeeds iff a ray of the
//! camera hits an instance of the target class within the success distance (1.0 m; 1.5 m in HiNL).
//! Optionally (`wrong_done_cost`) an unsuccessful Done costs more than its step, and
//! (`progress_reward`) each action is paid for the actions of approach it made, Habitat's
//! distance reward measured in actions, and (`done_novelty`) a failed Done in a cell where the
//! agent has not tried one for this target is paid a bonus.
//!
//! A world may span several scenes (one drawn per episode: training on some, evaluating on
//! held-out ones, as HiNL does) and draw its target per episode, naming it in the observation.
//!
//! The scene is static within an episode, so the camera image is a function of the pose: it is ray
//! cast on first use of each pose and kept (a pose is a cell, one of 8 headings and 4 horizons).

use crate::world::{EpisodeInfo, ObsSpec, StepOutcome, World, WorldSpec};
use nalgebra::{Unit, Vector3};
use opr_proto::traj::ObsDtype;
use rand::{rngs::StdRng, Rng, SeedableRng};
use rapier3d::prelude::{ColliderBuilder, Cylinder, PhysicsWorld, QueryFilter, Ray};
use std::collections::VecDeque;
use std::sync::{Arc, OnceLock};

/// The ten OPR targets in the paper's order; target id = index.
pub const TARGETS: [&str; 10] = ["AlarmClock", "Book", "Bowl", "CoffeeMachine", "Kettle", "Plate", "Pan", "Toaster", "Pot", "Fridge"];

/// Semantic classes on the wire. Targets are `TARGET_CLASS0 + target id`.
pub mod class {
    pub const NOTHING: u8 = 0;
    pub const FLOOR: u8 = 1;
    pub const WALL: u8 = 2;
    pub const COUNTER: u8 = 3;
    pub const TABLE: u8 = 4;
    pub const SHELF: u8 = 5;
    pub const STOVE: u8 = 6;
    pub const TARGET_CLASS0: u8 = 10;
    /// Class ids in use: 0..COUNT.
    pub const COUNT: usize = TARGET_CLASS0 as usize + super::TARGETS.len();
}

pub const GRID: f32 = 0.25;
/// Most scenes one world may span (each built on first use; a scene's rendered views can take
/// ~17 MB once every pose has been seen).
pub const MAX_SCENES: u64 = 1000;
pub const AGENT_RADIUS: f32 = 0.2;
pub const CAMERA_HEIGHT: f32 = 1.5;
pub const MAX_DEPTH: f32 = 5.0;
/// Horizons in degrees, index 0..4 (positive looks down).
pub const HORIZONS: [f32; 4] = [-30.0, 0.0, 30.0, 60.0];
const HORIZON0: usize = 1;
pub const HEADINGS: usize = 8;

#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Action {
    MoveAhead = 0,
    RotateLeft = 1,
    RotateRight = 2,
    LookUp = 3,
    LookDown = 4,
    Done = 5,
}

impl Action {
    pub const ALL: [Action; 6] = [Self::MoveAhead, Self::RotateLeft, Self::RotateRight, Self::LookUp, Self::LookDown, Self::Done];
    pub fn from_u8(a: u8) -> Self {
        Self::ALL.get(a as usize).copied().unwrap_or(Self::MoveAhead)
    }
}

/// World parameters (units: metres, steps).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjNavParams {
    /// Which scene: the layout follows from it. With `scenes` > 1, the first of them.
    pub scene: u64,
    /// Scenes `scene..scene + scenes`, one drawn per episode (1: `scene` alone).
    pub scenes: u64,
    /// Draw the target every episode (uniformly over the ten) and end the observation with its
    /// id, instead of taking the target the learner names.
    pub random_target: bool,
    /// Re-place the small objects on their furniture every episode (else fixed per scene).
    pub randomize_objects: bool,
    pub cols: usize,
    pub rows: usize,
    /// Done succeeds when the target is hit by a ray within this distance (1.0; HiNL: 1.5).
    pub success_distance: f32,
    /// Episode limit in training (running out is a failure); 200 in evaluation.
    pub max_steps: usize,
    /// What an unsuccessful Done costs besides its step (0: the papers' reward). At 0, ending early
    /// by a failed Done beats walking on at −0.01 a step while a new target is not found, so a
    /// stage can learn to stop instead of to search; above 1 (−0.01 a step for ever at γ = 0.99,
    /// as the learners bootstrap a time-out) walking on is worth more.
    pub wrong_done_cost: f32,
    /// Paid per action of approach: how many actions nearer the nearest success pose an action
    /// brought the agent (the BFS of `Scene::action_distances`; −1 for one away, so a detour pays
    /// nothing in sum). 0: the papers' reward. Habitat's ObjectNav pays the change in geodesic
    /// metres; actions count turning and looking too, which the last metre of an approach needs.
    /// It tells a stage where the new target is before any Done has found it.
    pub progress_reward: f32,
    /// Paid for an unsuccessful Done in a grid cell where this agent has not tried a Done for this
    /// target before (count-based exploration aimed at the Done: a target is found only by a Done
    /// at it, and a stage that has not found it learns either to stop early or never to stop).
    /// 0: the papers' reward.
    pub done_novelty: f32,
}

impl Default for ObjNavParams {
    fn default() -> Self {
        Self { scene: 0, scenes: 1, random_target: false, randomize_objects: false, cols: 32, rows: 12, success_distance: 1.0, max_steps: 100, wrong_done_cost: 0.0, progress_reward: 0.0, done_novelty: 0.0 }
    }
}

/// A grid pose: cell, heading (×45°, 0 faces +z, increasing turns left) and horizon index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct GridPose {
    pub i: usize,
    pub j: usize,
    pub heading: usize,
    pub horizon: usize,
}

const MOVES: [(i32, i32); 8] = [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)];

/// An axis-aligned box of the scene: centre, half extents, class.
#[derive(Clone, Copy, Debug)]
pub struct SceneBox {
    pub center: Vector3<f32>,
    pub half: Vector3<f32>,
    pub class: u8,
}

/// A rendered pose: the camera image and which targets Done would succeed on.
struct View {
    obs: Box<[u8]>,
    success_mask: u16,
}

/// A built scene: colliders, the free cells, and lazily the views and shortest-path tables.
pub struct Scene {
    pub params: ObjNavParams,
    pub nx: usize,
    pub nz: usize,
    pub boxes: Vec<SceneBox>,
    world: PhysicsWorld,
    free: Vec<bool>,
    /// Cells reachable from the largest free region (start cells are drawn from these).
    pub start_cells: Vec<usize>,
    views: Vec<OnceLock<View>>,
    /// Per target: actions from each pose to the nearest success pose (u16::MAX: unreachable).
    action_dist: Vec<OnceLock<Vec<u16>>>,
    /// Per target: metres of movement from each cell to the nearest success cell (∞: unreachable).
    geo_dist: Vec<OnceLock<Vec<f32>>>,
}

fn v3(v: Vector3<f32>) -> rapier3d::math::Vector {
    rapier3d::math::Vector::new(v.x, v.y, v.z)
}

impl Scene {
    /// Builds the scene of `params.scene`; `object_seed` places the small objects.
    pub fn build(params: ObjNavParams, object_seed: u64) -> Self {
        let (nx, nz) = room_cells(params.scene);
        Self::from_boxes(params, nx, nz, layout(params.scene, object_seed))
    }

    /// A scene of `nx × nz` cells made of the given boxes (hand-made scenes for tests and tools).
    pub fn from_boxes(params: ObjNavParams, nx: usize, nz: usize, boxes: Vec<SceneBox>) -> Self {
        let mut world = PhysicsWorld::new();
        for b in &boxes {
            world.insert_collider(ColliderBuilder::cuboid(b.half.x, b.half.y, b.half.z).translation(v3(b.center)).user_data(b.class as u128), None);
        }
        // The broad phase takes the colliders in on a step (nothing moves: there are no bodies).
        world.step();
        let mut scene = Self {
            params,
            nx,
            nz,
            boxes,
            world,
            free: Vec::new(),
            start_cells: Vec::new(),
            views: Vec::new(),
            action_dist: (0..TARGETS.len()).map(|_| OnceLock::new()).collect(),
            geo_dist: (0..TARGETS.len()).map(|_| OnceLock::new()).collect(),
        };
        scene.free = (0..nx * nz).map(|c| scene.cylinder_free(scene.cell_center(c))).collect();
        scene.views = (0..nx * nz * HEADINGS * HORIZONS.len()).map(|_| OnceLock::new()).collect();
        scene.start_cells = scene.largest_region();
        scene
    }

    pub fn cell(&self, i: usize, j: usize) -> usize {
        j * self.nx + i
    }

    pub fn cell_center(&self, c: usize) -> Vector3<f32> {
        Vector3::new((c % self.nx) as f32 * GRID + GRID / 2.0, 0.0, (c / self.nx) as f32 * GRID + GRID / 2.0)
    }

    pub fn is_free(&self, i: usize, j: usize) -> bool {
        i < self.nx && j < self.nz && self.free[self.cell(i, j)]
    }

    /// Whether the agent's cylinder (floor to 1.8 m) standing at `p` touches nothing. rapier shape query.
    fn cylinder_free(&self, p: Vector3<f32>) -> bool {
        let shape = Cylinder::new(0.9, AGENT_RADIUS);
        let pose = rapier3d::math::Pose::translation(p.x, 0.91, p.z);
        let q = self.world.query_pipeline_with_filter(QueryFilter::default());
        let hit = q.intersect_shape(pose, &shape).next().is_some();
        !hit
    }

    /// The cell MoveAhead reaches from (i, j) facing `heading`, or None when blocked.
    pub fn move_target(&self, i: usize, j: usize, heading: usize) -> Option<(usize, usize)> {
        let (di, dj) = MOVES[heading];
        let (ni, nj) = (i as i32 + di, j as i32 + dj);
        if ni < 0 || nj < 0 || !self.is_free(ni as usize, nj as usize) {
            return None;
        }
        // Half way (a diagonal squeezing past a corner) must be free too.
        let a = self.cell_center(self.cell(i, j));
        let b = self.cell_center(self.cell(ni as usize, nj as usize));
        if di != 0 && dj != 0 && !self.cylinder_free((a + b) / 2.0) {
            return None;
        }
        Some((ni as usize, nj as usize))
    }

    fn largest_region(&self) -> Vec<usize> {
        let mut seen = vec![false; self.free.len()];
        let mut best = Vec::new();
        for c in 0..self.free.len() {
            if !self.free[c] || seen[c] {
                continue;
            }
            let mut region = vec![c];
            seen[c] = true;
            let mut k = 0;
            while k < region.len() {
                let cc = region[k];
                k += 1;
                for h in 0..HEADINGS {
                    if let Some((ni, nj)) = self.move_target(cc % self.nx, cc / self.nx, h) {
                        let n = self.cell(ni, nj);
                        if !seen[n] {
                            seen[n] = true;
                            region.push(n);
                        }
                    }
                }
            }
            if region.len() > best.len() {
                best = region;
            }
        }
        best.sort_unstable();
        best
    }

    pub fn pose_index(&self, p: GridPose) -> usize {
        ((self.cell(p.i, p.j) * HEADINGS) + p.heading) * HORIZONS.len() + p.horizon
    }

    /// Unit ray directions of the camera at `heading`/`horizon`, row-major from the top-left.
    pub fn ray_dirs(&self, heading: usize, horizon: usize) -> Vec<Vector3<f32>> {
        let (cols, rows) = (self.params.cols, self.params.rows);
        let yaw = heading as f32 * std::f32::consts::FRAC_PI_4;
        let pitch = HORIZONS[horizon].to_radians();
        let fwd = Vector3::new(yaw.sin(), 0.0, yaw.cos());
        let left = Vector3::new(yaw.cos(), 0.0, -yaw.sin());
        let up = Vector3::y();
        let (fwd, up) = (fwd * pitch.cos() - up * pitch.sin(), up * pitch.cos() + fwd * pitch.sin());
        let tan_h = std::f32::consts::FRAC_PI_4.tan();
        let tan_v = tan_h * rows as f32 / cols as f32;
        let mut dirs = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            let y = (1.0 - 2.0 * (r as f32 + 0.5) / rows as f32) * tan_v;
            for c in 0..cols {
                let x = (2.0 * (c as f32 + 0.5) / cols as f32 - 1.0) * tan_h;
                dirs.push(Unit::new_normalize(fwd - left * x + up * y).into_inner());
            }
        }
        dirs
    }

    fn render(&self, p: GridPose) -> View {
        let n = self.params.cols * self.params.rows;
        let mut obs = vec![0u8; 2 * n].into_boxed_slice();
        let mut success_mask = 0u16;
        let c = self.cell_center(self.cell(p.i, p.j));
        let origin = v3(Vector3::new(c.x, CAMERA_HEIGHT, c.z));
        let q = self.world.query_pipeline_with_filter(QueryFilter::default());
        for (k, d) in self.ray_dirs(p.heading, p.horizon).into_iter().enumerate() {
            let ray = Ray::new(origin, v3(d));
            let (depth, cls) = match q.cast_ray(&ray, MAX_DEPTH, true) {
                Some((h, toi)) => {
                    let cls = self.world.colliders[h].user_data as u8;
                    if cls >= class::TARGET_CLASS0 && toi <= self.params.success_distance {
                        success_mask |= 1 << (cls - class::TARGET_CLASS0);
                    }
                    ((toi / MAX_DEPTH * 255.0).round().min(255.0) as u8, cls)
                }
                None => (255, class::NOTHING),
            };
            obs[k] = depth;
            obs[n + k] = cls;
        }
        View { obs, success_mask }
    }

    fn view(&self, p: GridPose) -> &View {
        self.views[self.pose_index(p)].get_or_init(|| self.render(p))
    }

    /// The camera image at `p`: depth u8 [rows×cols] then class u8 [rows×cols].
    pub fn observation(&self, p: GridPose) -> &[u8] {
        &self.view(p).obs
    }

    /// Whether Done at `p` succeeds for `target`.
    pub fn success_at(&self, p: GridPose, target: usize) -> bool {
        self.view(p).success_mask >> target & 1 == 1
    }

    /// Poses where Done succeeds for `target`. Only cells within the success distance (horizontally)
    /// of an instance can qualify, so only those are rendered.
    pub fn success_poses(&self, target: usize) -> Vec<GridPose> {
        let cls = class::TARGET_CLASS0 + target as u8;
        let reach = self.params.success_distance + GRID;
        let mut out = Vec::new();
        for c in 0..self.free.len() {
            if !self.free[c] {
                continue;
            }
            let p = self.cell_center(c);
            let near = self.boxes.iter().filter(|b| b.class == cls).any(|b| {
                let dx = ((p.x - b.center.x).abs() - b.half.x).max(0.0);
                let dz = ((p.z - b.center.z).abs() - b.half.z).max(0.0);
                (dx * dx + dz * dz).sqrt() <= reach
            });
            if !near {
                continue;
            }
            for heading in 0..HEADINGS {
                for horizon in 0..HORIZONS.len() {
                    let g = GridPose { i: c % self.nx, j: c / self.nx, heading, horizon };
                    if self.success_at(g, target) {
                        out.push(g);
                    }
                }
            }
        }
        out
    }

    /// The pose an action leads to (Done leaves it unchanged).
    pub fn apply(&self, p: GridPose, a: Action) -> GridPose {
        match a {
            Action::MoveAhead => match self.move_target(p.i, p.j, p.heading) {
                Some((i, j)) => GridPose { i, j, ..p },
                None => p,
            },
            Action::RotateLeft => GridPose { heading: (p.heading + 1) % HEADINGS, ..p },
            Action::RotateRight => GridPose { heading: (p.heading + HEADINGS - 1) % HEADINGS, ..p },
            Action::LookUp => GridPose { horizon: p.horizon.saturating_sub(1), ..p },
            Action::LookDown => GridPose { horizon: (p.horizon + 1).min(HORIZONS.len() - 1), ..p },
            Action::Done => p,
        }
    }

    fn pose_of(&self, idx: usize) -> GridPose {
        let horizon = idx % HORIZONS.len();
        let heading = idx / HORIZONS.len() % HEADINGS;
        let c = idx / HORIZONS.len() / HEADINGS;
        GridPose { i: c % self.nx, j: c / self.nx, heading, horizon }
    }

    /// Actions (Done excluded) from every pose to the nearest success pose of `target`: a BFS
    /// backwards from the success poses. O(poses).
    pub fn action_distances(&self, target: usize) -> &[u16] {
        self.action_dist[target].get_or_init(|| {
            let n = self.views.len();
            // Reverse edges: for every pose and action, who leads here.
            let mut preds: Vec<Vec<u32>> = vec![Vec::new(); n];
            for idx in 0..n {
                let p = self.pose_of(idx);
                if !self.free[self.cell(p.i, p.j)] {
                    continue;
                }
                for a in &Action::ALL[..5] {
                    let q = self.apply(p, *a);
                    preds[self.pose_index(q)].push(idx as u32);
                }
            }
            let mut dist = vec![u16::MAX; n];
            let mut queue = VecDeque::new();
            for g in self.success_poses(target) {
                let k = self.pose_index(g);
                dist[k] = 0;
                queue.push_back(k);
            }
            while let Some(k) = queue.pop_front() {
                for &pk in &preds[k] {
                    if dist[pk as usize] == u16::MAX {
                        dist[pk as usize] = dist[k] + 1;
                        queue.push_back(pk as usize);
                    }
                }
            }
            dist
        })
    }

    /// Metres of movement from every cell to the nearest cell with a success pose (Dijkstra over
    /// the 8-connected free cells). O(cells log cells).
    pub fn geodesic_distances(&self, target: usize) -> &[f32] {
        self.geo_dist[target].get_or_init(|| {
            let mut dist = vec![f32::INFINITY; self.free.len()];
            let mut heap = std::collections::BinaryHeap::new();
            for g in self.success_poses(target) {
                let c = self.cell(g.i, g.j);
                if dist[c] > 0.0 {
                    dist[c] = 0.0;
                    heap.push(std::cmp::Reverse((0f32.to_bits(), c)));
                }
            }
            // Non-negative f32s order like their bit patterns.
            while let Some(std::cmp::Reverse((d_bits, c))) = heap.pop() {
                let d = f32::from_bits(d_bits);
                if d > dist[c] {
                    continue;
                }
                for h in 0..HEADINGS {
                    // Moves are symmetric on the grid: reaching c from n costs what c → n costs.
                    if let Some((ni, nj)) = self.move_target(c % self.nx, c / self.nx, h) {
                        let n = self.cell(ni, nj);
                        let nd = d + if h % 2 == 1 { GRID * std::f32::consts::SQRT_2 } else { GRID };
                        if nd < dist[n] {
                            dist[n] = nd;
                            heap.push(std::cmp::Reverse((nd.to_bits(), n)));
                        }
                    }
                }
            }
            dist
        })
    }

    /// The action an oracle takes at `p` towards `target` (Done when Done succeeds).
    pub fn oracle_action(&self, p: GridPose, target: usize) -> Action {
        if self.success_at(p, target) {
            return Action::Done;
        }
        let dist = self.action_distances(target);
        let mut best = (u16::MAX, Action::RotateLeft);
        for a in &Action::ALL[..5] {
            let d = dist[self.pose_index(self.apply(p, *a))];
            if d < best.0 {
                best = (d, *a);
            }
        }
        best.1
    }
}

/// Room size in cells for a scene (5–7 m × 4–6 m).
fn room_cells(scene: u64) -> (usize, usize) {
    let mut rng = StdRng::seed_from_u64(scene.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x0b1);
    (rng.random_range(20..=28), rng.random_range(16..=24))
}

/// A box from its min and max corners.
pub fn cuboid(min: [f32; 3], max: [f32; 3], class: u8) -> SceneBox {
    let (lo, hi) = (Vector3::from(min), Vector3::from(max));
    SceneBox { center: (lo + hi) / 2.0, half: (hi - lo) / 2.0, class }
}

/// Sizes (x, y, z in metres) of the targets.
const TARGET_SIZE: [[f32; 3]; 10] = [
    [0.12, 0.10, 0.08], // AlarmClock
    [0.20, 0.25, 0.05], // Book (standing)
    [0.16, 0.07, 0.16], // Bowl
    [0.25, 0.35, 0.30], // CoffeeMachine
    [0.20, 0.25, 0.20], // Kettle
    [0.26, 0.03, 0.26], // Plate
    [0.30, 0.06, 0.30], // Pan
    [0.26, 0.20, 0.16], // Toaster
    [0.26, 0.20, 0.26], // Pot
    [0.80, 1.80, 0.70], // Fridge
];

/// A surface small objects stand on: x/z extent and height.
#[derive(Clone, Copy)]
struct Surface {
    x: (f32, f32),
    z: (f32, f32),
    y: f32,
}

/// The furniture of a scene and the targets on it. Furniture edges lie on the 0.25 m grid.
fn layout(scene: u64, object_seed: u64) -> Vec<SceneBox> {
    use class::*;
    let (nx, nz) = room_cells(scene);
    let (w, d) = (nx as f32 * GRID, nz as f32 * GRID);
    let mut rng = StdRng::seed_from_u64(scene.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ 0x5ce);
    let mut b = vec![
        cuboid([-1.0, -0.1, -1.0], [w + 1.0, 0.0, d + 1.0], FLOOR),
        cuboid([-0.1, 0.0, -0.1], [0.0, 2.5, d + 0.1], WALL),
        cuboid([w, 0.0, -0.1], [w + 0.1, 2.5, d + 0.1], WALL),
        cuboid([-0.1, 0.0, -0.1], [w + 0.1, 2.5, 0.0], WALL),
        cuboid([-0.1, 0.0, d], [w + 0.1, 2.5, d + 0.1], WALL),
    ];
    // Counter along the back wall (z = d), 0.5 m deep, 0.9 m high, with the stove in its run.
    let counter_len = GRID * rng.random_range(12..=16) as f32;
    let cx0 = GRID * rng.random_range(0..=((nx as f32 * GRID - counter_len - 1.0) / GRID) as i32).max(0) as f32;
    let stove_at = cx0 + GRID * rng.random_range(2..=((counter_len / GRID) as i32 - 5)) as f32;
    b.push(cuboid([cx0, 0.0, d - 0.5], [stove_at, 0.9, d], COUNTER));
    b.push(cuboid([stove_at, 0.0, d - 0.5], [stove_at + 0.75, 0.9, d], STOVE));
    b.push(cuboid([stove_at + 0.75, 0.0, d - 0.5], [cx0 + counter_len, 0.9, d], COUNTER));
    // Fridge in the corner at the counter's free end, against the back wall.
    let fridge_x = if cx0 >= 1.0 { cx0 - 0.8 } else { cx0 + counter_len };
    let fs = TARGET_SIZE[9];
    b.push(cuboid([fridge_x, 0.0, d - fs[2]], [fridge_x + fs[0], fs[1], d], TARGET_CLASS0 + 9));
    // Shelf against the left wall (x = 0): 0.35 m deep, boards at 0.8, 1.2, 1.6 m.
    let shelf_z0 = GRID * rng.random_range(2..=((nz as i32) - 12).max(2)) as f32;
    let shelf_len = 1.0;
    for y in [0.8f32, 1.2, 1.6] {
        b.push(cuboid([0.0, y - 0.03, shelf_z0], [0.35, y, shelf_z0 + shelf_len], SHELF));
    }
    b.push(cuboid([0.0, 0.0, shelf_z0 - 0.03], [0.35, 1.9, shelf_z0], SHELF));
    b.push(cuboid([0.0, 0.0, shelf_z0 + shelf_len], [0.35, 1.9, shelf_z0 + shelf_len + 0.03], SHELF));
    // Table in the middle: 1.25 × 0.75, 0.75 m high, at least 1 m from every wall.
    let tx = GRID * rng.random_range(8..=(nx as i32 - 12)) as f32;
    let tz = GRID * rng.random_range(5..=(nz as i32 - 12).max(5)) as f32;
    b.push(cuboid([tx, 0.7, tz], [tx + 1.25, 0.75, tz + 0.75], TABLE));
    for (lx, lz) in [(tx, tz), (tx + 1.2, tz), (tx, tz + 0.7), (tx + 1.2, tz + 0.7)] {
        b.push(cuboid([lx, 0.0, lz], [lx + 0.05, 0.7, lz + 0.05], TABLE));
    }

    // Top surfaces (x and z extents, height) the small objects stand on.
    let counter_surfaces = [
        Surface { x: (cx0 + 0.05, stove_at - 0.05), z: (d - 0.48, d - 0.02), y: 0.9 },
        Surface { x: (stove_at + 0.8, cx0 + counter_len - 0.05), z: (d - 0.48, d - 0.02), y: 0.9 },
    ];
    let stove = Surface { x: (stove_at + 0.03, stove_at + 0.72), z: (d - 0.48, d - 0.02), y: 0.9 };
    let table = Surface { x: (tx + 0.05, tx + 1.2), z: (tz + 0.05, tz + 0.7), y: 0.75 };
    let shelves = [0.8f32, 1.2, 1.6].map(|y| Surface { x: (0.02, 0.33), z: (shelf_z0 + 0.05, shelf_z0 + shelf_len - 0.05), y });
    // Where each small target may stand (object placement draws among these).
    let homes: [Vec<Surface>; 9] = [
        shelves.to_vec(),                  // AlarmClock
        shelves.to_vec(),                  // Book
        vec![table],                       // Bowl
        counter_surfaces.to_vec(),         // CoffeeMachine
        counter_surfaces.to_vec(),         // Kettle
        vec![table],                       // Plate
        vec![stove],                       // Pan
        counter_surfaces.to_vec(),         // Toaster
        vec![stove],                       // Pot
    ];
    let mut orng = StdRng::seed_from_u64(object_seed ^ scene.rotate_left(17));
    let mut placed: Vec<SceneBox> = Vec::new();
    for (t, surfaces) in homes.iter().enumerate() {
        let size = TARGET_SIZE[t];
        // Rejection sampling for a spot that overlaps no other object; the last try is kept anyway,
        // so every target is always in the scene.
        let half = Vector3::from(size) / 2.0;
        for attempt in 0..200 {
            let s = surfaces[orng.random_range(0..surfaces.len())];
            let draw = |rng: &mut StdRng, (lo, hi): (f32, f32), h: f32| if hi - lo > 2.0 * h { rng.random_range(lo + h..hi - h) } else { (lo + hi) / 2.0 };
            let c = Vector3::new(draw(&mut orng, s.x, half.x), s.y + half.y, draw(&mut orng, s.z, half.z));
            let clash = placed.iter().any(|o| (o.center - c).abs().iter().zip((o.half + half).iter()).all(|(d, h)| d < h));
            if !clash || attempt == 199 {
                placed.push(SceneBox { center: c, half, class: TARGET_CLASS0 + t as u8 });
                break;
            }
        }
    }
    b.extend(placed);
    b
}

/// Scenes of fixed layout by index, each built on first use and shared by a process's agents.
pub type SceneSet = Arc<[OnceLock<Arc<Scene>>]>;

/// The objnav world: a scene (shared by the agents of a process when the layout is fixed) and a pose.
pub struct ObjNav {
    params: ObjNavParams,
    scene: Arc<Scene>,
    /// The fixed-layout scenes an episode draws from, each built on first use (empty: one
    /// scene, or objects re-placed, where each episode builds its own).
    scene_set: SceneSet,
    /// Steps of the shortest successful episode from the start (None: the target is unreachable).
    shortest_steps: Option<u32>,
    pose: GridPose,
    target: usize,
    steps: usize,
    done: bool,
    success: bool,
    path_length: f32,
    shortest: f32,
    last_action: u8,
    /// (target, cell) of every unsuccessful Done this agent has made, across its episodes
    /// (`done_novelty`).
    dones_tried: std::collections::HashSet<(usize, usize)>,
}

impl ObjNav {
    pub fn new(params: ObjNavParams) -> Self {
        Self::with_scenes(params, params.fixed_scenes())
    }

    /// A world drawing its episodes' scenes from `set` (made by [`ObjNavParams::fixed_scenes`];
    /// the agents of a process share it, so each scene is built and each view rendered once).
    pub fn with_scenes(params: ObjNavParams, set: SceneSet) -> Self {
        let scene = match set.first() {
            Some(first) => first.get_or_init(|| Arc::new(Scene::build(params, 0))).clone(),
            None => Arc::new(Scene::build(params, 0)),
        };
        Self { params, scene_set: set, ..Self::with_scene(scene) }
    }

    /// A world on an existing scene (agents of one process share it; views render once).
    pub fn with_scene(scene: Arc<Scene>) -> Self {
        let start = scene.start_cells[0];
        let pose = GridPose { i: start % scene.nx, j: start / scene.nx, heading: 0, horizon: HORIZON0 };
        Self { params: scene.params, scene, scene_set: Arc::from(Vec::new()), shortest_steps: None, pose, target: 0, steps: 0, done: false, success: false, path_length: 0.0, shortest: 0.0, last_action: Action::ALL.len() as u8, dones_tried: Default::default() }
    }

    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }
    /// The grid cell the agent stands in.
    fn cell(&self) -> usize {
        self.pose.j * self.scene.nx + self.pose.i
    }
    pub fn pose(&self) -> GridPose {
        self.pose
    }
    pub fn set_pose(&mut self, p: GridPose) {
        self.pose = p;
    }
    pub fn target(&self) -> usize {
        self.target
    }
    /// Sets the episode limit (200 for evaluation).
    pub fn set_max_steps(&mut self, n: usize) {
        self.params.max_steps = n;
    }

    /// Actions nearer the target's nearest success pose at `next` than now (0 where either pose
    /// cannot reach one).
    fn approach(&self, next: GridPose) -> f32 {
        let dist = self.scene.action_distances(self.target);
        match (dist[self.scene.pose_index(self.pose)], dist[self.scene.pose_index(next)]) {
            (from, to) if from != u16::MAX && to != u16::MAX => from as f32 - to as f32,
            _ => 0.0,
        }
    }
}

impl ObjNavParams {
    /// The slots of the scenes of a fixed layout, each built on first use (empty when objects
    /// are re-placed every episode: each episode builds its own).
    pub fn fixed_scenes(&self) -> SceneSet {
        if self.randomize_objects {
            return Arc::from(Vec::new());
        }
        (0..self.scenes).map(|_| OnceLock::new()).collect()
    }

    /// The spec of a world with these parameters (camera depths and classes, previous action,
    /// and the target where the world draws it).
    pub fn spec(&self) -> WorldSpec {
        let obs = ObsSpec {
            obs_len: 2 * self.cols * self.rows + 1 + self.random_target as usize,
            obs_dtype: ObsDtype::U8,
            num_actions: Action::ALL.len(),
            num_targets: TARGETS.len(),
            camera_cols: self.cols,
            camera_rows: self.rows,
            camera_classes: class::COUNT,
            prev_action: true,
            target_in_obs: self.random_target,
        };
        WorldSpec { obs, max_steps: self.max_steps }
    }
}

impl World for ObjNav {
    fn spec(&self) -> WorldSpec {
        self.params.spec()
    }

    fn reset(&mut self, seed: u64, target: u32) {
        let mut rng = StdRng::seed_from_u64(seed);
        // Draws only where there is a choice, so a one-scene world's episodes stay as they were.
        let k = if self.params.scenes > 1 { rng.random_range(0..self.params.scenes) } else { 0 };
        if self.params.randomize_objects {
            self.scene = Arc::new(Scene::build(ObjNavParams { scene: self.params.scene + k, ..self.params }, rng.random()));
        } else if let Some(slot) = self.scene_set.get(k as usize) {
            self.scene = slot.get_or_init(|| Arc::new(Scene::build(ObjNavParams { scene: self.params.scene + k, ..self.params }, 0))).clone();
        }
        let target = if self.params.random_target { rng.random_range(0..TARGETS.len() as u32) } else { target };
        self.target = (target as usize).min(TARGETS.len() - 1);
        let geo = self.scene.geodesic_distances(self.target);
        // Start on a free cell from which the target can be reached, not already at the goal.
        let candidates: Vec<usize> = self.scene.start_cells.iter().copied().filter(|&c| geo[c].is_finite() && geo[c] > 0.0).collect();
        let pool = if candidates.is_empty() { &self.scene.start_cells } else { &candidates };
        let c = pool[rng.random_range(0..pool.len())];
        self.pose = GridPose { i: c % self.scene.nx, j: c / self.scene.nx, heading: rng.random_range(0..HEADINGS), horizon: HORIZON0 };
        self.shortest = geo[c];
        let actions = self.scene.action_distances(self.target)[self.scene.pose_index(self.pose)];
        self.shortest_steps = (actions != u16::MAX).then_some(actions as u32 + 1);
        self.steps = 0;
        self.done = false;
        self.success = false;
        self.path_length = 0.0;
        self.last_action = Action::ALL.len() as u8;
    }

    fn step(&mut self, action: u8) -> StepOutcome {
        let a = Action::from_u8(action);
        self.last_action = a as u8;
        self.steps += 1;
        let mut reward = -0.01;
        if a == Action::Done {
            self.done = true;
            self.success = self.scene.success_at(self.pose, self.target);
            reward += if self.success { 5.0 } else { -self.params.wrong_done_cost };
            if !self.success && self.params.done_novelty != 0.0 && self.dones_tried.insert((self.target, self.cell())) {
                reward += self.params.done_novelty;
            }
        } else {
            let next = self.scene.apply(self.pose, a);
            if (next.i, next.j) != (self.pose.i, self.pose.j) {
                self.path_length += if next.heading % 2 == 1 { GRID * std::f32::consts::SQRT_2 } else { GRID };
            }
            if self.params.progress_reward != 0.0 {
                reward += self.params.progress_reward * self.approach(next);
            }
            self.pose = next;
        }
        let truncated = !self.done && self.steps >= self.params.max_steps;
        StepOutcome { reward, terminal: self.done, truncated }
    }

    /// The camera image, then the previous action (6 = none yet): an agent knows what it just did,
    /// and a Done-less policy needs it to tell a blocked MoveAhead from a free one. With
    /// `random_target`, the target id last.
    fn observe(&self, out: &mut [u8]) {
        let rays = 2 * self.params.cols * self.params.rows;
        out[..rays].copy_from_slice(self.scene.observation(self.pose));
        out[rays] = self.last_action;
        if self.params.random_target {
            out[rays + 1] = self.target as u8;
        }
    }

    fn set_episode_limit(&mut self, steps: usize) {
        self.params.max_steps = steps;
    }

    /// The grid cell: turning and looking are not new places, so only moving explores.
    fn place(&self) -> Option<u64> {
        Some(self.cell() as u64)
    }

    fn episode_info(&self) -> EpisodeInfo {
        EpisodeInfo { success: self.success, path_length: self.path_length, shortest_path: Some(self.shortest), shortest_steps: self.shortest_steps, end_distance: None, end_speed: None }
    }
}
