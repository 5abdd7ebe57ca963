//! objnav's rules: collisions, exact pose changes, Done's success condition, reachability of every
//! target in every scene, and an oracle that succeeds.

use opr_actor::objnav::{class, cuboid, Action, GridPose, ObjNav, ObjNavParams, Scene, HEADINGS, TARGETS};
use opr_actor::world::World;
use std::sync::Arc;

fn world(scene: u64) -> ObjNav {
    ObjNav::new(ObjNavParams { scene, ..Default::default() })
}

#[test]
fn move_ahead_into_a_wall_leaves_the_pose_unchanged() {
    let mut w = world(0);
    let s = w.scene().clone();
    // A free cell of the first free row (j = 1: row 0 is within the agent's radius of the wall),
    // facing the wall at z = 0 (heading 4 faces −z).
    assert!((0..s.nx).all(|i| !s.is_free(i, 0)));
    let i = (0..s.nx).find(|&i| s.is_free(i, 1)).expect("a free cell along the front wall");
    let p = GridPose { i, j: 1, heading: 4, horizon: 1 };
    w.set_pose(p);
    w.step(Action::MoveAhead as u8);
    assert_eq!(w.pose(), p);
    // Facing into the room it moves one cell.
    w.set_pose(GridPose { heading: 0, ..p });
    w.step(Action::MoveAhead as u8);
    assert_eq!((w.pose().i, w.pose().j), (i, 2));
}

#[test]
fn rotations_and_looks_change_the_pose_exactly() {
    let mut w = world(1);
    let s = w.scene().clone();
    let c = s.start_cells[0];
    let p = GridPose { i: c % s.nx, j: c / s.nx, heading: 0, horizon: 1 };
    w.set_pose(p);
    w.step(Action::RotateLeft as u8);
    assert_eq!(w.pose(), GridPose { heading: 1, ..p });
    w.step(Action::RotateRight as u8);
    w.step(Action::RotateRight as u8);
    assert_eq!(w.pose(), GridPose { heading: HEADINGS - 1, ..p });
    w.set_pose(p);
    w.step(Action::LookUp as u8);
    assert_eq!(w.pose().horizon, 0);
    w.step(Action::LookUp as u8); // clamped at −30°
    assert_eq!(w.pose().horizon, 0);
    for _ in 0..5 {
        w.step(Action::LookDown as u8);
    }
    assert_eq!(w.pose().horizon, 3); // clamped at 60°
}

/// A 3 m × 3 m room with one target (a Kettle, id 4) at the given distance in front of the agent
/// (at cell (5, 2), facing it), optionally behind a thin wall.
fn kettle_room(params: ObjNavParams, distance: f32, occluded: bool) -> ObjNav {
    let mut boxes = vec![cuboid([-1.0, -0.1, -1.0], [4.0, 0.0, 4.0], class::FLOOR)];
    // Agent at cell (5, 2) → (1.375, 0.625); the kettle at camera height, straight ahead in +z.
    let (x, z) = (1.375, 0.625 + distance);
    boxes.push(cuboid([x - 0.1, 1.4, z], [x + 0.1, 1.6, z + 0.2], class::TARGET_CLASS0 + 4));
    if occluded {
        boxes.push(cuboid([0.5, 0.0, z - 0.12], [2.25, 2.0, z - 0.1], class::WALL));
    }
    let scene = Arc::new(Scene::from_boxes(params, 12, 12, boxes));
    let mut w = ObjNav::with_scene(scene);
    w.reset(1, 4);
    w.set_pose(GridPose { i: 5, j: 2, heading: 0, horizon: 1 });
    w
}

fn done_in_front(distance: f32, occluded: bool) -> bool {
    let mut w = kettle_room(ObjNavParams::default(), distance, occluded);
    let out = w.step(Action::Done as u8);
    assert!(out.terminal, "Done always ends the episode");
    w.episode_info().success
}

#[test]
fn done_succeeds_only_for_a_visible_target_within_the_threshold() {
    assert!(done_in_front(0.6, false), "visible at 0.6 m");
    assert!(!done_in_front(1.6, false), "too far at 1.6 m");
    assert!(!done_in_front(0.6, true), "occluded by a wall");
}

#[test]
fn a_wrong_done_costs_what_the_world_says_and_a_successful_one_pays_as_ever() {
    let costly = ObjNavParams { wrong_done_cost: 0.75, ..Default::default() };
    for (params, cost) in [(ObjNavParams::default(), 0.0), (costly, 0.75)] {
        let mut far = kettle_room(params, 1.6, false);
        let out = far.step(Action::Done as u8);
        assert!(out.terminal && !far.episode_info().success, "a failed Done ends the episode");
        assert!((out.reward - (-0.01 - cost)).abs() < 1e-6, "step and cost {cost}: {}", out.reward);
        let mut near = kettle_room(params, 0.6, false);
        let out = near.step(Action::Done as u8);
        assert!(out.terminal && near.episode_info().success);
        assert!((out.reward - 4.99).abs() < 1e-6, "success pays +5 whatever the cost: {}", out.reward);
    }
}

/// `:donenovelty`: the first failed Done of an agent in a cell, per target, is paid the bonus,
/// across its episodes; a second there is not, another cell or another target is again, and a
/// successful Done pays +5 alone.
#[test]
fn a_failed_done_in_a_cell_new_to_the_agent_and_target_is_paid_the_bonus_once() {
    let mut w = kettle_room(ObjNavParams { done_novelty: 0.5, ..Default::default() }, 1.6, false);
    let done_at = |w: &mut ObjNav, target: u32, i: usize| {
        w.reset(1, target);
        w.set_pose(GridPose { i, j: 2, heading: 0, horizon: 1 });
        let out = w.step(Action::Done as u8);
        assert!(out.terminal && !w.episode_info().success);
        out.reward
    };
    let close = |a: f32, b: f32| (a - b).abs() < 1e-6;
    assert!(close(done_at(&mut w, 4, 5), 0.49), "new cell");
    assert!(close(done_at(&mut w, 4, 5), -0.01), "the same cell, a later episode");
    assert!(close(done_at(&mut w, 4, 6), 0.49), "another cell");
    assert!(close(done_at(&mut w, 3, 5), 0.49), "another target, the same cell");
    let mut near = kettle_room(ObjNavParams { done_novelty: 0.5, ..Default::default() }, 0.6, false);
    let out = near.step(Action::Done as u8);
    assert!(near.episode_info().success && close(out.reward, 4.99), "success pays +5 alone: {}", out.reward);
    let mut plain = kettle_room(ObjNavParams::default(), 1.6, false);
    assert!(close(done_at(&mut plain, 4, 5), -0.01), "0: the papers' reward");
}

#[test]
fn the_progress_reward_pays_each_action_of_approach_and_a_detour_nothing() {
    let k = 0.05;
    let mut w = ObjNav::new(ObjNavParams { scene: 1, progress_reward: k, ..Default::default() });
    for (ep, target) in [(3u64, 0usize), (4, 4), (5, 9)] {
        w.reset(ep, target as u32);
        let s = w.scene().clone();
        let start = s.action_distances(target)[s.pose_index(w.pose())];
        assert!(start > 0 && start != u16::MAX, "episode {ep}: a reachable start");
        // A turn there and back: one action away, one nearer (or the reverse); in sum only the steps.
        let there = w.step(Action::RotateLeft as u8).reward;
        let back = w.step(Action::RotateRight as u8).reward;
        assert!((there + back + 0.02).abs() < 1e-6, "a detour pays nothing: {there} + {back}");
        // The oracle nears the goal by one action a step, then Done succeeds.
        let mut steps = 0;
        loop {
            let a = s.oracle_action(w.pose(), target);
            let out = w.step(a as u8);
            steps += 1;
            if a == Action::Done {
                assert!(out.terminal && w.episode_info().success);
                assert!((out.reward - 4.99).abs() < 1e-6, "Done leaves the pose: no progress on it");
                break;
            }
            assert!((out.reward - (k - 0.01)).abs() < 1e-6, "step {steps} of the oracle: {}", out.reward);
        }
        assert_eq!(steps, start as usize + 1, "episode {ep}: the oracle takes the shortest path");
    }
    let mut plain = ObjNav::new(ObjNavParams { scene: 1, ..Default::default() });
    plain.reset(3, 0);
    let a = plain.scene().oracle_action(plain.pose(), 0);
    assert!((plain.step(a as u8).reward + 0.01).abs() < 1e-6, "without the option the papers' reward");
}

#[test]
fn every_target_is_reachable_and_visible_in_every_scene() {
    // The training scenes of deploy/hinl.toml begin at 0, its held-out ones are 20–29.
    for scene in (0..8).chain(20..30) {
        let s = Scene::build(ObjNavParams { scene, ..Default::default() }, 0);
        for (t, name) in TARGETS.iter().enumerate() {
            let goals = s.success_poses(t);
            assert!(!goals.is_empty(), "scene {scene}: {name} cannot be seen from any free pose");
            let dist = s.action_distances(t);
            let reachable = s.start_cells.iter().filter(|&&c| (0..HEADINGS).all(|h| dist[(c * HEADINGS + h) * 4 + 1] != u16::MAX)).count();
            assert!(reachable * 10 >= s.start_cells.len() * 9, "scene {scene}: {name} reachable from only {reachable}/{} start cells", s.start_cells.len());
        }
    }
}

#[test]
fn a_shortest_path_oracle_succeeds_for_every_target() {
    for scene in 0..3 {
        let mut w = world(scene);
        w.set_max_steps(200);
        for t in 0..TARGETS.len() {
            let (mut ok, n) = (0u64, 40u64);
            for ep in 0..n {
                w.reset(1000 * scene + 10 * t as u64 + ep, t as u32);
                let s = w.scene().clone();
                loop {
                    let a = s.oracle_action(w.pose(), t);
                    if w.step(a as u8).ended() {
                        break;
                    }
                }
                let info = w.episode_info();
                ok += info.success as u64;
                // SPL's shortest path is a lower bound of the path taken.
                assert!(info.path_length + 1e-4 >= info.shortest_path.unwrap(), "{info:?}");
            }
            assert!(ok * 100 >= n * 99, "scene {scene} target {}: oracle succeeded {ok}/{n}", TARGETS[t]);
        }
    }
}

#[test]
fn a_world_over_several_scenes_draws_a_scene_and_a_target_per_episode_and_names_the_target() {
    use opr_actor::world::WorldName;
    for name in ["objnav:20-29:random:anytarget:reach=1.5", "objnav:20-29:anytarget"] {
        let WorldName::ObjNav(p) = name.parse().unwrap() else { panic!("{name} is objnav") };
        let mut w = ObjNav::new(p);
        w.set_max_steps(200);
        let spec = w.spec();
        assert!(spec.obs.target_in_obs && spec.obs.obs_len == 2 * p.cols * p.rows + 2);
        let mut obs = vec![0u8; spec.obs.obs_len];
        let (mut rooms, mut targets, mut ok, n) = (std::collections::HashSet::new(), [0u32; 10], 0u32, 200u32);
        for ep in 0..n {
            // The target asked for (3) is not used: the world draws its own.
            w.reset(ep as u64, 3);
            let t = w.target();
            targets[t] += 1;
            let s = w.scene().clone();
            rooms.insert(s.params.scene);
            assert!((20..30).contains(&s.params.scene), "{name}: scene {} outside 20–29", s.params.scene);
            w.observe(&mut obs);
            assert_eq!(obs[obs.len() - 1] as usize, t, "the observation ends with the target");
            assert_eq!(obs[obs.len() - 2], Action::ALL.len() as u8, "then the previous action (none yet)");
            let mut steps = 0;
            loop {
                steps += 1;
                if w.step(s.oracle_action(w.pose(), t) as u8).ended() {
                    break;
                }
            }
            let info = w.episode_info();
            if info.success {
                ok += 1;
                assert_eq!(Some(steps), info.shortest_steps, "{name}: the oracle takes the shortest episode");
            }
        }
        assert!(rooms.len() >= 8, "{name}: 200 episodes met only scenes {rooms:?}");
        assert!(targets.iter().all(|&c| c >= 8), "{name}: targets drawn {targets:?}");
        assert!(ok * 100 >= n * 99, "{name}: the oracle succeeded {ok}/{n}");
    }
}

/// An objnav world that logs its place at every reset and step (true: a reset).
struct Logged {
    inner: ObjNav,
    log: Arc<std::sync::Mutex<Vec<(bool, u64)>>>,
}

impl World for Logged {
    fn spec(&self) -> opr_actor::world::WorldSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64, target: u32) {
        self.inner.reset(seed, target);
        self.log.lock().unwrap().push((true, self.inner.place().unwrap()));
    }
    fn step(&mut self, action: u8) -> opr_actor::world::StepOutcome {
        let out = self.inner.step(action);
        self.log.lock().unwrap().push((false, self.inner.place().unwrap()));
        out
    }
    fn observe(&self, out: &mut [u8]) {
        self.inner.observe(out)
    }
    fn episode_info(&self) -> opr_actor::world::EpisodeInfo {
        self.inner.episode_info()
    }
    fn place(&self) -> Option<u64> {
        self.inner.place()
    }
}

#[test]
fn a_step_is_flagged_new_place_exactly_when_its_cell_is_new_to_the_episode() {
    use opr_actor::pool::{AgentPool, Policy};
    use opr_learner::net::{Model, NetConfig};
    use opr_proto::traj::{Expect, TrajKind, TrajView, TrajWriter, FLAG_DONE, FLAG_NEW_PLACE, FLAG_TRUNCATED};
    let log = Arc::new(std::sync::Mutex::new(Vec::new()));
    let worlds: Vec<Box<dyn World>> = vec![Box::new(Logged { inner: world(0), log: log.clone() })];
    let mut pool = AgentPool::new(Box::new(worlds), vec![0], 5, 2).unwrap();
    let spec = pool.spec();
    let policy = Policy::new(Model::new(NetConfig::new(&spec, 16), 5).unwrap());
    let shape = pool.chunk_shape(300, 0);
    let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
    let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
    pool.rollout(&policy, &mut w, 0).unwrap();
    let view = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
    let flags = view.flags();
    // The log's steps in order are the chunk's; each reset starts a new set of visited cells.
    let mut visited = std::collections::HashSet::new();
    let (mut t, mut new_places, mut episodes) = (0, 0, 0);
    for &(reset, place) in log.lock().unwrap().iter() {
        if reset {
            visited.clear();
            visited.insert(place);
            episodes += 1;
            continue;
        }
        let expect_new = visited.insert(place);
        assert_eq!(flags[t] & FLAG_NEW_PLACE != 0, expect_new, "step {t}");
        new_places += expect_new as usize;
        t += 1;
    }
    assert_eq!(t, 300);
    assert!(episodes > 2 && new_places > 10, "{episodes} episodes, {new_places} new places: the check saw too little");
    assert!(flags.iter().any(|f| f & (FLAG_DONE | FLAG_TRUNCATED) != 0));
    // Episodes sent to the replay server carry the same flags.
    let eps = pool.take_finished();
    assert!(eps.iter().flat_map(|e| &e.flags).any(|f| f & FLAG_NEW_PLACE != 0));
}

#[test]
fn worlds_without_places_never_flag_a_new_place() {
    use opr_actor::pool::{AgentPool, Policy};
    use opr_learner::net::{Model, NetConfig};
    use opr_proto::traj::{Expect, TrajKind, TrajView, TrajWriter, FLAG_NEW_PLACE};
    let worlds = opr_actor::world::make_worlds("cartpole", 2).unwrap();
    let mut pool = AgentPool::new(Box::new(worlds), vec![0, 1], 5, 0).unwrap();
    let policy = Policy::new(Model::new(NetConfig::new(&pool.spec(), 16), 5).unwrap());
    let shape = pool.chunk_shape(50, 0);
    let mut buf = opr_proto::AlignedBuf::zeroed(shape.total_len());
    let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
    pool.rollout(&policy, &mut w, 0).unwrap();
    let view = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
    assert!(view.flags().iter().all(|f| f & FLAG_NEW_PLACE == 0));
}
