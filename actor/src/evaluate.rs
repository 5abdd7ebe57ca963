//! Greedy evaluation: a policy's success rate and SPL on one target, over fixed-seed episodes.
//! Used by `opr experiment` on the learner's snapshots; in-process, no transport.

use crate::pool::Policy;
use crate::world::{decode_obs, mix_seed, WorldName};
use serde::Serialize;

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct EvalResult {
    pub target: u32,
    pub episodes: usize,
    /// Share of episodes that ended in success.
    pub success: f64,
    /// Success weighted by (shortest path / max(path, shortest path)), averaged over episodes.
    pub spl: f64,
    pub mean_length: f64,
}

/// Runs `episodes` greedy episodes ([`Policy::greedy`]: argmax π, or argmax Q for a value-based
/// learner's policy) of `policy` on `target`, at most `max_steps` steps
/// each, up to 32 in lockstep. Episode k starts from seed `mix_seed(seed, k)`, so every policy
/// evaluated with one seed meets the same start states. O(episodes · steps · network).
pub fn evaluate_greedy(world: &WorldName, policy: &Policy, target: u32, episodes: usize, max_steps: usize, seed: u64) -> candle_core::Result<EvalResult> {
    let lanes = episodes.clamp(1, 32);
    let mut worlds = world.build_many(lanes);
    let spec = worlds[0].spec();
    let (ob, o, n) = (spec.obs_bytes(), spec.obs_len, spec.num_actions);
    let mut wire = vec![0u8; lanes * ob];
    let mut obs = vec![0f32; lanes * o];
    // Per lane: the steps of the episode it runs (None: idle).
    let mut running: Vec<Option<usize>> = vec![None; lanes];
    let mut next = 0usize;
    let (mut done, mut successes, mut spl_sum, mut len_sum) = (0usize, 0usize, 0.0f64, 0usize);
    let start = |w: &mut Box<dyn crate::world::World>, k: usize| {
        w.set_episode_limit(max_steps);
        w.reset(mix_seed(seed, 0xe7a1_0000 ^ k as u64), target);
    };
    for (lane, w) in worlds.iter_mut().enumerate() {
        start(w, next);
        running[lane] = Some(0);
        next += 1;
    }
    let targets = vec![target; lanes];
    while done < episodes {
        for (lane, w) in worlds.iter().enumerate() {
            w.observe(&mut wire[lane * ob..(lane + 1) * ob]);
            decode_obs(spec.obs_dtype, &wire[lane * ob..(lane + 1) * ob], &mut obs[lane * o..(lane + 1) * o]);
        }
        let (pi, q) = policy.act(&obs, &targets)?;
        for lane in 0..lanes {
            let Some(steps) = running[lane] else { continue };
            let action = policy.greedy(&pi[lane * n..(lane + 1) * n], &q[lane * n..(lane + 1) * n]) as u8;
            let out = worlds[lane].step(action);
            let steps = steps + 1;
            if out.ended() || steps >= max_steps {
                let info = worlds[lane].episode_info();
                done += 1;
                len_sum += steps;
                if info.success {
                    successes += 1;
                    let shortest = info.shortest_path.unwrap_or(info.path_length) as f64;
                    spl_sum += if shortest <= 0.0 { 1.0 } else { shortest / (info.path_length as f64).max(shortest) };
                }
                if next < episodes {
                    start(&mut worlds[lane], next);
                    running[lane] = Some(0);
                    next += 1;
                } else {
                    running[lane] = None;
                }
            } else {
                running[lane] = Some(steps);
            }
        }
    }
    let e = episodes.max(1) as f64;
    Ok(EvalResult { target, episodes, success: successes as f64 / e, spl: spl_sum / e, mean_length: len_sum as f64 / e })
}

#[cfg(test)]
mod tests {
    use super::*;
    use opr_policy::net::{Model, NetConfig};

    #[test]
    fn a_policy_that_always_says_done_succeeds_only_where_it_starts_in_reach() {
        // Bias the policy head to Done: every episode is one step long, and succeeds only when
        // the start pose already sees the target — rare, so success is low but the count is exact.
        let world: crate::world::WorldName = "objnav:0".parse().unwrap();
        let net = NetConfig::new(&world.spec(), 8);
        let model = Model::new(net, 1).unwrap();
        let mut w = model.flat_params().unwrap();
        let vars = model.sorted_vars();
        let mut at = 0;
        for (name, v) in &vars {
            if name == "policy.bias" {
                w[at + 5] = 50.0;
            }
            at += v.elem_count();
        }
        model.load_flat(&w).unwrap();
        let policy = Policy::new(model);
        let r = evaluate_greedy(&world, &policy, 9, 40, 200, 7).unwrap();
        assert_eq!(r.episodes, 40);
        assert!((r.mean_length - 1.0).abs() < 1e-9, "{r:?}");
        assert!(r.success < 0.5, "{r:?}");
        let again = evaluate_greedy(&world, &policy, 9, 40, 200, 7).unwrap();
        assert_eq!(r, again, "fixed seeds give the same result");
    }
}
