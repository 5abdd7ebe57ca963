//! pointgoal — seed 001 on rapier2d: reach a goal point at low speed in a rectangular map with
//! 3 random axis-aligned rectangles, start, goal and obstacles re-drawn every episode.
//!
//! Dynamics, eq. 4: p ← p + vΔt, v ← v + (F·a − k·v)Δt with k = F/v_max, a ∈ {+x, −x, +y, −y}.
//! Observation: the clipped goal vector (eq. 3) d·d_max / max(d_max, ‖d‖), the velocity, and a radial
//! collision lattice (1 where a lattice point lies inside an obstacle or outside the map).
//! Reward, eq. 6: −10 on a crash (ends the episode), +10 when ‖d‖ < ε and ‖v‖ < ϵ (ends it), else
//! eq. 5: f = −‖d‖²/100 − min(3‖v‖² − 80, 0)·(‖d‖² + 1)/(3‖d‖² + 1) − 80, times `shaping_scale`;
//! plus `progress_scale` per metre of approach; all times `reward_scale`.
//!
//! The paper leaves the constants open; the choices are the fields of [`PointGoalParams`]. Its
//! eq. 5 as printed makes a crash the best outcome (see `shaping_scale`), which its own curves
//! (a plateau near −3 per step, completion from −1.5) contradict: the default scales it.
//! `pointgoal:shaping=1:progress=0` is eq. 5/6 as printed.

use crate::world::{EpisodeInfo, ObsSpec, StepOutcome, World, WorldSpec};
use nalgebra::Vector2;
use opr_proto::traj::ObsDtype;
use rand::{rngs::StdRng, Rng, SeedableRng};
use rapier2d::prelude::{Ball, ColliderBuilder, PhysicsWorld, QueryFilter};

/// The constants eq. 3–6 leave open (units: metres, seconds).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointGoalParams {
    /// Map size (x, y): 10 m × 10 m.
    pub map: [f32; 2],
    /// Obstacle side lengths are uniform in this range: 1–3 m.
    pub obstacle_side: (f32, f32),
    /// Agent disc radius for crashes: 0.25 m.
    pub agent_radius: f32,
    /// Δt = 0.1 s.
    pub dt: f32,
    /// F = 2 m/s² (acceleration per unit action).
    pub force: f32,
    /// v_max = 2 m/s, so k = F/v_max = 1 s⁻¹.
    pub v_max: f32,
    /// d_max = 5 m: the goal vector is clipped to this length.
    pub d_max: f32,
    /// ε = 0.5 m: goal distance.
    pub goal_distance: f32,
    /// ϵ = 0.5 m/s: goal speed.
    pub goal_speed: f32,
    /// Collision lattice rings: 3, at radii `lattice_spacing`, 2×, … `lattice_rings`× that.
    pub lattice_rings: usize,
    /// The first ring's radius and the distance between rings: 0.5 m (rings at 0.5/1.0/1.5 m).
    pub lattice_spacing: f32,
    /// Evenly spaced points on each ring, the first at +x: 8.
    pub lattice_points: usize,
    /// Start and goal at least this far apart: 3 m.
    pub min_start_goal: f32,
    /// Episode limit T = 500 steps (50 s).
    pub max_steps: usize,
    /// Multiplies eq. 5, the shaped reward of every step that neither crashes nor succeeds:
    /// 1/400. Eq. 5 as printed costs about −53 a step away from the goal against −10 for a
    /// crash, so ending the episode on the nearest wall is optimal (32 A2C agents learn exactly
    /// that, 28-step episodes, no goal ever); scaled, a 50-step path costs ≈ 7 < the crash's 10.
    pub shaping_scale: f32,
    /// Shaping by approach: + this × (‖d‖ before − ‖d‖ after) every step, per metre: 3. Within
    /// an episode it is potential-based (Ng et al. 1999, Φ = −this·‖d‖), but the episode ends
    /// wherever it crashes, so its total, this × (‖d₀‖ − ‖d_end‖), pays a crash near the goal
    /// more than one far away: not strictly policy-invariant. Eq. 5 barely changes beyond 2 m
    /// from the goal, so without it exploration rarely finds the goal in 1 M steps.
    pub progress_scale: f32,
    /// What a crash costs (eq. 6: 10; `pointgoal:crash=<c>`).
    pub crash_penalty: f32,
    /// Multiplies every reward (1.0 with `shaping_scale` 1.0 = eq. 5/6 exactly).
    pub reward_scale: f32,
    /// Observe the goal vector in units of `d_max` and the velocity in units of `v_max` (both
    /// then within ±1, like the lattice's 0/1) instead of metres and m/s.
    pub normalised_obs: bool,
}

impl Default for PointGoalParams {
    fn default() -> Self {
        Self {
            map: [10.0, 10.0],
            obstacle_side: (1.0, 3.0),
            agent_radius: 0.25,
            dt: 0.1,
            force: 2.0,
            v_max: 2.0,
            d_max: 5.0,
            goal_distance: 0.5,
            goal_speed: 0.5,
            lattice_rings: 3,
            lattice_spacing: 0.5,
            lattice_points: 8,
            min_start_goal: 3.0,
            max_steps: 500,
            shaping_scale: 0.0025,
            progress_scale: 3.0,
            crash_penalty: 10.0,
            reward_scale: 1.0,
            normalised_obs: false,
        }
    }
}

impl PointGoalParams {
    /// The collision lattice's points relative to the agent: `lattice_points` per ring, ring by ring.
    pub fn lattice_offsets(&self) -> Vec<Vector2<f32>> {
        let n = self.lattice_points;
        (1..=self.lattice_rings)
            .map(|ring| ring as f32 * self.lattice_spacing)
            .flat_map(|r| (0..n).map(move |k| {
                let a = k as f32 * std::f32::consts::TAU / n as f32;
                Vector2::new(r * a.cos(), r * a.sin())
            }))
            .collect()
    }
}

/// Accelerations of the 4 actions.
pub const ACTIONS: [[f32; 2]; 4] = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];

/// Eq. 5.
pub fn shaped_reward(d: f32, v: f32) -> f32 {
    -(d * d) / 100.0 - (3.0 * v * v - 80.0).min(0.0) * (d * d + 1.0) / (3.0 * d * d + 1.0) - 80.0
}

/// An obstacle: min and max corners.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub min: Vector2<f32>,
    pub max: Vector2<f32>,
}

impl Rect {
    fn contains(&self, p: Vector2<f32>) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
}

pub struct PointGoal {
    pub params: PointGoalParams,
    world: PhysicsWorld,
    pub obstacles: Vec<Rect>,
    pub pos: Vector2<f32>,
    pub vel: Vector2<f32>,
    pub goal: Vector2<f32>,
    lattice: Vec<Vector2<f32>>,
    steps: usize,
    crashed: bool,
    success: bool,
    path_length: f32,
    start_distance: f32,
    /// The speed the last step moved at (a crash's impact speed).
    last_speed: f32,
}

impl PointGoal {
    pub fn new(params: PointGoalParams) -> Self {
        let lattice = params.lattice_offsets();
        let mut w = Self {
            params,
            world: PhysicsWorld::new(),
            obstacles: Vec::new(),
            pos: Vector2::zeros(),
            vel: Vector2::zeros(),
            goal: Vector2::zeros(),
            lattice,
            last_speed: 0.0,
            steps: 0,
            crashed: false,
            success: false,
            path_length: 0.0,
            start_distance: 0.0,
        };
        w.reset(0, 0);
        w
    }

    fn outside_map(&self, p: Vector2<f32>, margin: f32) -> bool {
        p.x < margin || p.y < margin || p.x > self.params.map[0] - margin || p.y > self.params.map[1] - margin
    }

    /// Whether the agent's disc at `p` touches an obstacle or leaves the map (a rapier shape query).
    pub fn crashes_at(&self, p: Vector2<f32>) -> bool {
        if self.outside_map(p, self.params.agent_radius) {
            return true;
        }
        let ball = Ball::new(self.params.agent_radius);
        let pose = rapier2d::math::Pose::translation(p.x, p.y);
        let q = self.world.query_pipeline_with_filter(QueryFilter::default());
        let hit = q.intersect_shape(pose, &ball).next().is_some();
        hit
    }

    /// A lattice point is set inside an obstacle or outside the map. The obstacles are axis-aligned
    /// boxes, so the point test is plain geometry (rapier's point query gives the same answer).
    fn lattice_bit(&self, p: Vector2<f32>) -> bool {
        self.outside_map(p, 0.0) || self.obstacles.iter().any(|r| r.contains(p))
    }

    pub fn lattice_len(&self) -> usize {
        self.lattice.len()
    }

    fn goal_reached(&self) -> bool {
        (self.goal - self.pos).norm() < self.params.goal_distance && self.vel.norm() < self.params.goal_speed
    }

    /// Eq. 6 at the current state (crash first, then goal, then eq. 5), times the scale.
    pub fn reward_now(&self) -> f32 {
        let r = if self.crashed {
            -self.params.crash_penalty
        } else if self.goal_reached() {
            10.0
        } else {
            shaped_reward((self.goal - self.pos).norm(), self.vel.norm()) * self.params.shaping_scale
        };
        r * self.params.reward_scale
    }

    /// Places the agent (for tests and hand-made states).
    pub fn set_state(&mut self, pos: Vector2<f32>, vel: Vector2<f32>, goal: Vector2<f32>) {
        self.pos = pos;
        self.vel = vel;
        self.goal = goal;
        self.crashed = self.crashes_at(pos);
    }

    fn free_point(&self, rng: &mut StdRng) -> Vector2<f32> {
        let m = self.params.agent_radius + 0.05;
        for _ in 0..1000 {
            let p = Vector2::new(rng.random_range(m..self.params.map[0] - m), rng.random_range(m..self.params.map[1] - m));
            if !self.crashes_at(p) {
                return p;
            }
        }
        Vector2::new(m, m)
    }
}

impl PointGoalParams {
    /// The spec of a world with these parameters (velocity, goal vector, then the lattice).
    pub fn spec(&self) -> WorldSpec {
        let lattice = self.lattice_rings * self.lattice_points;
        let obs = ObsSpec { obs_len: 4 + lattice, obs_dtype: ObsDtype::F32, num_actions: 4, num_targets: 1, camera_cols: 0, camera_rows: 0, camera_classes: 0, prev_action: false, target_in_obs: false };
        WorldSpec { obs, max_steps: self.max_steps }
    }
}

impl World for PointGoal {
    fn spec(&self) -> WorldSpec {
        debug_assert_eq!(self.params.spec().obs_len, 4 + self.lattice.len());
        self.params.spec()
    }

    fn reset(&mut self, seed: u64, _target: u32) {
        let mut rng = StdRng::seed_from_u64(seed);
        let p = self.params;
        self.world = PhysicsWorld::new();
        self.obstacles.clear();
        for _ in 0..3 {
            let size = Vector2::new(rng.random_range(p.obstacle_side.0..p.obstacle_side.1), rng.random_range(p.obstacle_side.0..p.obstacle_side.1));
            let min = Vector2::new(rng.random_range(0.0..p.map[0] - size.x), rng.random_range(0.0..p.map[1] - size.y));
            let r = Rect { min, max: min + size };
            let c = (r.min + r.max) / 2.0;
            self.world.insert_collider(ColliderBuilder::cuboid(size.x / 2.0, size.y / 2.0).translation(rapier2d::math::Vector::new(c.x, c.y)), None);
            self.obstacles.push(r);
        }
        self.world.step();
        self.pos = self.free_point(&mut rng);
        self.goal = self.free_point(&mut rng);
        for _ in 0..100 {
            if (self.goal - self.pos).norm() >= p.min_start_goal {
                break;
            }
            self.goal = self.free_point(&mut rng);
        }
        self.vel = Vector2::zeros();
        self.steps = 0;
        self.crashed = false;
        self.success = false;
        self.path_length = 0.0;
        self.last_speed = 0.0;
        self.start_distance = (self.goal - self.pos).norm();
    }

    fn step(&mut self, action: u8) -> StepOutcome {
        let p = self.params;
        let a = Vector2::from(ACTIONS[(action as usize).min(3)]);
        let k = p.force / p.v_max;
        let old = self.pos;
        self.pos += self.vel * p.dt;
        self.last_speed = self.vel.norm();
        self.vel += (a * p.force - self.vel * k) * p.dt;
        self.path_length += (self.pos - old).norm();
        self.steps += 1;
        self.crashed = self.crashes_at(self.pos);
        self.success = !self.crashed && self.goal_reached();
        let progress = (self.goal - old).norm() - (self.goal - self.pos).norm();
        let reward = self.reward_now() + progress * p.progress_scale * p.reward_scale;
        let terminal = self.crashed || self.success;
        StepOutcome { reward, terminal, truncated: !terminal && self.steps >= p.max_steps }
    }

    fn observe(&self, out: &mut [u8]) {
        let out: &mut [f32] = bytemuck::cast_slice_mut(out);
        let d = self.goal - self.pos;
        let clipped = d * self.params.d_max / self.params.d_max.max(d.norm());
        let (gs, vs) = if self.params.normalised_obs { (1.0 / self.params.d_max, 1.0 / self.params.v_max) } else { (1.0, 1.0) };
        out[0] = clipped.x * gs;
        out[1] = clipped.y * gs;
        out[2] = self.vel.x * vs;
        out[3] = self.vel.y * vs;
        for (o, l) in out[4..].iter_mut().zip(&self.lattice) {
            *o = self.lattice_bit(self.pos + l) as u8 as f32;
        }
    }

    fn episode_info(&self) -> EpisodeInfo {
        EpisodeInfo { success: self.success, path_length: self.path_length, shortest_path: Some(self.start_distance), shortest_steps: None, end_distance: Some((self.goal - self.pos).norm()), end_speed: Some(self.last_speed) }
    }
}
