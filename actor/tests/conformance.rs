//! One conformance suite for every world: determinism, observation shapes and ranges, reset after
//! the end of an episode, and no panic on any action sequence.

use opr_actor::world::{make_world, World};
use opr_proto::traj::ObsDtype;
use proptest::prelude::*;

const WORLDS: [&str; 5] = ["cartpole", "pointgoal", "objnav", "recall", "objnav:0-4:anytarget"];

fn obs_of(w: &dyn World) -> Vec<u8> {
    let mut o = vec![0u8; w.spec().obs_bytes()];
    w.observe(&mut o);
    o
}

/// Runs an episode of `actions` (cycled) from `seed`; returns observations and rewards.
fn trace(name: &str, seed: u64, actions: &[u8], steps: usize) -> (Vec<Vec<u8>>, Vec<f32>) {
    let mut w = make_world(name).unwrap();
    w.reset(seed, 0);
    let (mut obs, mut rewards) = (vec![obs_of(w.as_ref())], Vec::new());
    for t in 0..steps {
        let out = w.step(actions[t % actions.len()]);
        rewards.push(out.reward);
        obs.push(obs_of(w.as_ref()));
        if out.ended() {
            break;
        }
    }
    (obs, rewards)
}

fn check_obs_range(name: &str, w: &dyn World) {
    let spec = w.spec();
    let o = obs_of(w);
    assert_eq!(o.len(), spec.obs_len * spec.obs_dtype.size(), "{name}");
    if spec.obs_dtype == ObsDtype::F32 {
        let f: &[f32] = bytemuck::cast_slice(&o);
        assert!(f.iter().all(|x| x.is_finite()), "{name}: non-finite observation");
        if name == "pointgoal" {
            assert!(f[..2].iter().map(|x| x * x).sum::<f32>().sqrt() <= 5.0 + 1e-4, "goal vector exceeds d_max");
            assert!(f[4..].iter().all(|&b| b == 0.0 || b == 1.0), "lattice is binary");
        }
    }
}

#[test]
fn same_seed_same_episode_and_other_seed_differs() {
    for name in WORLDS {
        let actions = [0u8, 1, 0, 2, 1, 0, 3];
        let a = trace(name, 11, &actions, 60);
        let b = trace(name, 11, &actions, 60);
        assert_eq!(a, b, "{name} is not deterministic");
        // Other seeds start elsewhere (recall has only two starts: one of a few seeds differs).
        assert!((12..20).any(|s| trace(name, s, &actions, 60).0[0] != a.0[0]), "{name}: seeds 12..20 all start as 11 does");
    }
}

#[test]
fn observations_have_the_spec_shape_and_range() {
    for name in WORLDS {
        let mut w = make_world(name).unwrap();
        let spec = w.spec();
        assert!(spec.num_actions >= 2 && spec.obs_len > 0, "{name}");
        for seed in 0..5 {
            w.reset(seed, 0);
            check_obs_range(name, w.as_ref());
            for t in 0..30 {
                let out = w.step((t % spec.num_actions) as u8);
                check_obs_range(name, w.as_ref());
                if out.ended() {
                    break;
                }
            }
        }
    }
}

#[test]
fn reset_after_the_end_starts_a_fresh_episode() {
    for name in WORLDS {
        let mut w = make_world(name).unwrap();
        let n = w.spec().num_actions as u8;
        w.reset(3, 0);
        let mut ended = false;
        for t in 0..w.spec().max_steps + 1 {
            if w.step((t as u8 * 7 + 1) % n).ended() {
                ended = true;
                break;
            }
        }
        assert!(ended, "{name}: an episode did not end within max_steps");
        w.reset(4, 0);
        let out = w.step(0);
        assert!(out.reward.is_finite(), "{name}");
        let fresh = trace(name, 4, &[0], 1);
        assert_eq!(fresh.1[0], out.reward, "{name}: reset after an episode differs from a fresh world");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
    #[test]
    fn no_panic_on_any_action_sequence(world in 0usize..3, seed in any::<u64>(), target in 0u32..10, actions in proptest::collection::vec(any::<u8>(), 1..300)) {
        let name = WORLDS[world];
        let mut w = make_world(name).unwrap();
        let target = target % w.spec().num_targets as u32;
        w.reset(seed, target);
        for a in actions {
            let out = w.step(a);
            prop_assert!(out.reward.is_finite());
            check_obs_range(name, w.as_ref());
            if out.ended() {
                w.reset(seed.wrapping_add(1), target);
            }
        }
    }
}
