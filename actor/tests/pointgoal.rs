//! pointgoal: eq. 5/6 by hand at chosen states, eq. 4's dynamics, and a hand-written controller
//! that reaches the goal in most maps.

use nalgebra::Vector2;
use opr_actor::pointgoal::{shaped_reward, PointGoal, PointGoalParams, ACTIONS};
use opr_actor::world::World;

/// Eq. 5/6 as the paper prints them (the default scales eq. 5 and adds progress shaping).
fn as_printed() -> PointGoalParams {
    PointGoalParams { shaping_scale: 1.0, progress_scale: 0.0, ..PointGoalParams::default() }
}

fn obstacle_free_world() -> PointGoal {
    obstacle_free_world_with(as_printed())
}

fn obstacle_free_world_with(params: PointGoalParams) -> PointGoal {
    let mut w = PointGoal::new(params);
    // Find a seed whose map leaves (5, 5)±2 m free of obstacles.
    for seed in 0..1000 {
        w.reset(seed, 0);
        let clear = (0..=8).all(|k| {
            let p = Vector2::new(3.0 + 0.5 * k as f32, 5.0);
            !w.crashes_at(p)
        });
        if clear {
            return w;
        }
    }
    panic!("no open map")
}

#[test]
fn rewards_equal_eq5_and_eq6_by_hand() {
    // f(d, v) = −d²/100 − min(3v² − 80, 0)(d² + 1)/(3d² + 1) − 80
    assert_eq!(shaped_reward(0.0, 0.0), -0.0 / 100.0 + 80.0 * 1.0 / 1.0 - 80.0);
    let (d, v) = (2.0f32, 1.0f32);
    let by_hand = -4.0 / 100.0 - (3.0 - 80.0) * 5.0 / 13.0 - 80.0;
    assert!((shaped_reward(d, v) - by_hand).abs() < 1e-4);
    // fast (3v² ≥ 80): the speed term vanishes
    assert!((shaped_reward(3.0, 6.0) - (-9.0 / 100.0 - 80.0)).abs() < 1e-4);

    let mut w = obstacle_free_world();
    w.set_state(Vector2::new(5.0, 5.0), Vector2::new(1.0, 0.0), Vector2::new(7.0, 5.0));
    assert!((w.reward_now() - by_hand).abs() < 1e-4, "eq. 5 case");
    w.set_state(Vector2::new(5.0, 5.0), Vector2::new(0.3, 0.0), Vector2::new(5.2, 5.0));
    assert_eq!(w.reward_now(), 10.0, "goal: ‖d‖ < ε and ‖v‖ < ϵ");
    w.set_state(Vector2::new(5.0, 5.0), Vector2::new(0.6, 0.0), Vector2::new(5.2, 5.0));
    assert_ne!(w.reward_now(), 10.0, "too fast for the goal");
    w.set_state(Vector2::new(0.1, 5.0), Vector2::zeros(), Vector2::new(5.2, 5.0));
    assert_eq!(w.reward_now(), -10.0, "crash: outside the map");
    // `pointgoal:crash=<c>` sets what a crash costs, and nothing else.
    let mut harsh = obstacle_free_world_with(PointGoalParams { crash_penalty: 20.0, ..as_printed() });
    harsh.set_state(Vector2::new(0.1, 5.0), Vector2::zeros(), Vector2::new(5.2, 5.0));
    assert_eq!(harsh.reward_now(), -20.0, "crash with crash=20");
    harsh.set_state(Vector2::new(5.0, 5.0), Vector2::new(0.3, 0.0), Vector2::new(5.2, 5.0));
    assert_eq!(harsh.reward_now(), 10.0, "the goal unchanged");
}

#[test]
fn the_default_reward_scales_eq5_and_pays_for_approach() {
    let p = PointGoalParams::default();
    let mut w = obstacle_free_world_with(p);
    w.set_state(Vector2::new(5.0, 5.0), Vector2::new(1.0, 0.0), Vector2::new(7.0, 5.0));
    assert!((w.reward_now() - shaped_reward(2.0, 1.0) * p.shaping_scale).abs() < 1e-6);
    // One step towards the goal at 1 m/s: 0.1 m closer, so + progress_scale · 0.1 on top of eq. 5.
    let out = w.step(0);
    let d = (w.goal - w.pos).norm();
    let by_hand = shaped_reward(d, w.vel.norm()) * p.shaping_scale + p.progress_scale * (2.0 - d);
    assert!((out.reward - by_hand).abs() < 1e-5, "{} vs {by_hand}", out.reward);
    assert!(out.reward > 0.0, "approaching pays more than the scaled eq. 5 costs");
    // A 50-step path far from the goal costs less than a crash.
    assert!(50.0 * -shaped_reward(5.0, 0.0) * p.shaping_scale < 10.0);
}

#[test]
fn dynamics_follow_eq4() {
    let mut w = obstacle_free_world();
    let p = w.params;
    w.set_state(Vector2::new(5.0, 5.0), Vector2::new(0.5, 0.0), Vector2::new(9.0, 9.0));
    let out = w.step(2); // +y
    let k = p.force / p.v_max;
    let v0 = Vector2::new(0.5f32, 0.0);
    let a = Vector2::from(ACTIONS[2]);
    assert!((w.pos - (Vector2::new(5.0, 5.0) + v0 * p.dt)).norm() < 1e-6);
    assert!((w.vel - (v0 + (a * p.force - v0 * k) * p.dt)).norm() < 1e-6);
    assert!(!out.terminal);
    // Full throttle converges to v_max.
    for _ in 0..400 {
        w.set_state(Vector2::new(5.0, 5.0), w.vel, Vector2::new(9.0, 9.0));
        w.step(0);
    }
    assert!((w.vel.x - p.v_max).abs() < 1e-3, "{}", w.vel.x);
}

/// Potential field: pull to the goal, damping near it, push away from occupied lattice points.
fn controller(obs: &[f32], lattice: &[Vector2<f32>]) -> u8 {
    let d = Vector2::new(obs[0], obs[1]);
    let v = Vector2::new(obs[2], obs[3]);
    let mut want = d.normalize() * d.norm().min(0.8) - v;
    for (bit, l) in obs[4..].iter().zip(lattice) {
        if *bit > 0.5 {
            want -= l.normalize() * (0.5 / l.norm_squared());
        }
    }
    (0..4).max_by(|&a, &b| Vector2::from(ACTIONS[a]).dot(&want).total_cmp(&Vector2::from(ACTIONS[b]).dot(&want))).unwrap() as u8
}

#[test]
fn a_hand_written_controller_reaches_the_goal_in_most_maps() {
    let p = PointGoalParams::default();
    let lattice = p.lattice_offsets();
    let mut w = PointGoal::new(p);
    let (mut reached, mut crashed, n) = (0u64, 0u64, 200u64);
    let mut obs = vec![0u8; w.spec().obs_bytes()];
    for seed in 0..n {
        w.reset(seed, 0);
        loop {
            w.observe(&mut obs);
            let out = w.step(controller(bytemuck::cast_slice(&obs), &lattice));
            if out.ended() {
                break;
            }
        }
        reached += w.episode_info().success as u64;
        crashed += (!w.episode_info().success && w.reward_now() == -10.0) as u64;
    }
    eprintln!("controller reached the goal in {reached}/{n} maps ({crashed} crashes)");
    // Measured: 140/200 with seeds 0..200. A potential field gets stuck behind some obstacles.
    assert!(reached * 10 >= n * 6, "only {reached}/{n}");
}

#[test]
fn normalised_observations_are_the_metric_ones_over_d_max_and_v_max_and_the_reward_scale_multiplies() {
    let mut metric = PointGoal::new(PointGoalParams::default());
    let mut scaled = PointGoal::new(PointGoalParams { normalised_obs: true, reward_scale: 0.1, ..PointGoalParams::default() });
    // One map for both (obstacles follow from the seed alone) with (1, 1)–(3, 1) free.
    let seed = (0..1000).find(|&s| {
        metric.reset(s, 0);
        (0..=4).all(|k| !metric.crashes_at(Vector2::new(1.0 + 0.5 * k as f32, 1.0)))
    });
    scaled.reset(seed.expect("an open map"), 0);
    // A goal 8 m away: the goal vector is clipped to d_max = 5 m.
    let (pos, vel, goal) = (Vector2::new(1.0, 1.0), Vector2::new(1.0, -0.5), Vector2::new(9.0, 1.0));
    metric.set_state(pos, vel, goal);
    scaled.set_state(pos, vel, goal);
    let (mut a, mut b) = (vec![0u8; metric.spec().obs_bytes()], vec![0u8; scaled.spec().obs_bytes()]);
    metric.observe(&mut a);
    scaled.observe(&mut b);
    let (a, b): (&[f32], &[f32]) = (bytemuck::cast_slice(&a), bytemuck::cast_slice(&b));
    assert_eq!(&a[..4], &[5.0, 0.0, 1.0, -0.5]);
    assert_eq!(&b[..4], &[1.0, 0.0, 0.5, -0.25]);
    assert_eq!(a[4..], b[4..], "the lattice is 0/1 either way");
    let (ra, rb) = (metric.step(0).reward, scaled.step(0).reward);
    assert!((rb - 0.1 * ra).abs() < 1e-6, "{ra} {rb}");
}
