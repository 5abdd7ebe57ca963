//! Evaluation: a policy's success rate and SPL on one target, over fixed-seed episodes, its
//! actions greedy or sampled ([`EvalPolicy`]). Used by `opr experiment` and `opr serial` on the
//! learner's snapshots and final weights; in-process, no transport.

use crate::pool::{sample, Policy};
use crate::world::{decode_obs, mix_seed, WorldName};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// How an evaluation picks each action.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalPolicy {
    /// The most likely action: argmax π, or argmax Q for a value-based learner.
    #[default]
    Greedy,
    /// Drawn from [`Policy::behaviour_probs`] (π; for a value-based learner ε-greedy on Q, and
    /// evaluation sets ε = 0, so argmax Q), from a fixed seed: the policy as it was trained. A memoryless policy in a partially observed world can need
    /// its randomness (Singh, Jaakkola & Jordan 1994): on objnav its argmax loops where the
    /// camera image does not change (a blocked MoveAhead is chosen again and again) while
    /// sampling walks on.
    Sampled,
}

impl EvalPolicy {
    pub fn name(self) -> &'static str {
        match self {
            Self::Greedy => "greedy",
            Self::Sampled => "sampled",
        }
    }
}

impl std::str::FromStr for EvalPolicy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "greedy" => Ok(Self::Greedy),
            "sampled" => Ok(Self::Sampled),
            _ => Err(format!("unknown evaluation policy {s:?} (greedy or sampled)")),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct EvalResult {
    pub target: u32,
    pub episodes: usize,
    /// Share of episodes that ended in success.
    pub success: f64,
    /// Success weighted by (shortest path / max(path, shortest path)), averaged over episodes.
    pub spl: f64,
    pub mean_length: f64,
    /// Reward per step over all the episodes' steps (seed 001's "average score").
    pub mean_reward: f64,
    /// Share of episodes the world ended without success: a crash on pointgoal, a Done out of
    /// reach on objnav, a wrong answer on recall, a pole down on CartPole.
    pub ended_unsuccessful: f64,
    /// Share of episodes stopped at the step limit (the world's or the evaluation's).
    pub timed_out: f64,
    /// Where the failures ended, where the world knows (`EpisodeInfo::end_distance` and
    /// `end_speed`): the mean speed of the episodes the world ended unsuccessfully (pointgoal: at
    /// the crash), and the mean distance to the goal of those stopped at the limit (near it: a
    /// policy hovering short of it; far: one held off by an obstacle). None where none failed so.
    pub ended_unsuccessful_speed: Option<f64>,
    pub timed_out_distance: Option<f64>,
    /// The episodes whose shortest successful episode takes at least [`LONG_EPISODE_STEPS`]
    /// steps (HiNL's "L > 5"; 0 where the world does not know), and success and SPL over them.
    pub long_episodes: usize,
    pub long_success: f64,
    pub long_spl: f64,
    /// How the actions were picked (the random baseline's: `Sampled`, uniformly).
    pub policy: EvalPolicy,
}

/// HiNL's "L > 5": episodes that need at least this many steps (Done included).
pub const LONG_EPISODE_STEPS: u32 = 5;

/// A mean of the values given (None: none given).
#[derive(Default)]
struct Mean(f64, usize);

impl Mean {
    fn add(&mut self, x: Option<f32>) {
        if let Some(x) = x {
            (self.0, self.1) = (self.0 + x as f64, self.1 + 1);
        }
    }
    fn get(&self) -> Option<f64> {
        (self.1 > 0).then(|| self.0 / self.1 as f64)
    }
}

/// Runs `episodes` episodes of `policy` on `target`, its actions picked as `how` says
/// ([`Policy::greedy`], or drawn from [`Policy::behaviour_probs`] with a generator seeded from
/// `seed`), at most `max_steps` steps each, up to 32 in lockstep. Episode k starts from seed
/// `mix_seed(seed, k)`, so every policy evaluated with one seed meets the same start states; the
/// result is the same on every call. O(episodes · steps · network).
pub fn evaluate_policy(world: &WorldName, policy: &Policy, how: EvalPolicy, target: u32, episodes: usize, max_steps: usize, seed: u64) -> candle_core::Result<EvalResult> {
    let n = world.spec().obs.num_actions;
    let mut rng = rand::rngs::StdRng::seed_from_u64(mix_seed(seed, 0x5a3d));
    let mut probs = vec![0f32; n];
    let mut state = Vec::new();
    let r = evaluate(world, target, episodes, max_steps, seed, &mut |obs, targets, fresh, actions| {
        // A recurrent policy's state: per lane, zeroed where the lane's episode starts.
        state.resize(fresh.len() * policy.state_len(), 0.0);
        for (lane, _) in fresh.iter().enumerate().filter(|(_, &f)| f) {
            state[lane * policy.state_len()..(lane + 1) * policy.state_len()].fill(0.0);
        }
        let (pi, q) = policy.act(obs, targets, &mut state)?;
        for (lane, a) in actions.iter_mut().enumerate() {
            let (pi, q) = (&pi[lane * n..(lane + 1) * n], &q[lane * n..(lane + 1) * n]);
            *a = match how {
                EvalPolicy::Greedy => policy.greedy(pi, q) as u8,
                EvalPolicy::Sampled => sample(&mut rng, policy.behaviour_probs(pi, q, &mut probs)),
            };
        }
        Ok(())
    })?;
    Ok(EvalResult { policy: how, ..r })
}

/// The same episodes as [`evaluate_policy`] with uniformly random actions: the baseline a learned
/// policy must beat.
pub fn evaluate_random(world: &WorldName, target: u32, episodes: usize, max_steps: usize, seed: u64) -> candle_core::Result<EvalResult> {
    use rand::{Rng, SeedableRng};
    let n = world.spec().obs.num_actions;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    evaluate(world, target, episodes, max_steps, seed, &mut |_, _, _, actions| {
        actions.iter_mut().for_each(|a| *a = rng.random_range(0..n) as u8);
        Ok(())
    })
}

/// Chooses every lane's action from the lanes' observations, targets, and whether each lane's
/// episode starts at this step.
type ChooseActions<'a> = dyn FnMut(&[f32], &[u32], &[bool], &mut [u8]) -> candle_core::Result<()> + 'a;

fn evaluate(world: &WorldName, target: u32, episodes: usize, max_steps: usize, seed: u64, choose: &mut ChooseActions) -> candle_core::Result<EvalResult> {
    let lanes = episodes.clamp(1, 32);
    let world_err = |e: crate::world::WorldError| candle_core::Error::Msg(e.to_string());
    let mut worlds = world.open(lanes).map_err(world_err)?;
    worlds.set_episode_limit(max_steps);
    let spec = worlds.spec();
    let (ob, o) = (spec.obs_bytes(), spec.obs_len);
    let mut wire = vec![0u8; lanes * ob];
    let mut obs = vec![0f32; lanes * o];
    let mut actions = vec![0u8; lanes];
    let mut outcomes = vec![crate::world::StepOutcome::default(); lanes];
    // Per lane: the steps of the episode it runs (None: idle, not counted).
    let mut running: Vec<Option<usize>> = vec![None; lanes];
    let mut fresh = vec![true; lanes];
    let episode_seed = |k: usize| mix_seed(seed, 0xe7a1_0000 ^ k as u64);
    let mut next = 0usize;
    let (mut done, mut successes, mut spl_sum, mut len_sum, mut reward_sum) = (0usize, 0usize, 0.0f64, 0usize, 0.0f64);
    let (mut ended_unsuccessful, mut timed_out) = (0usize, 0usize);
    // Sums and counts of the failures' end speeds and distances, where the world gives them.
    let (mut speed_at_end, mut distance_at_timeout) = (Mean::default(), Mean::default());
    let (mut long, mut long_successes, mut long_spl_sum) = (0usize, 0usize, 0.0f64);
    for (lane, run) in running.iter_mut().enumerate() {
        worlds.reset(lane, episode_seed(next), target).map_err(world_err)?;
        *run = Some(0);
        next += 1;
    }
    let targets = vec![target; lanes];
    while done < episodes {
        for lane in 0..lanes {
            worlds.observe(lane, &mut wire[lane * ob..(lane + 1) * ob]);
            decode_obs(spec.obs_dtype, &wire[lane * ob..(lane + 1) * ob], &mut obs[lane * o..(lane + 1) * o]);
        }
        choose(&obs, &targets, &fresh, &mut actions)?;
        fresh.fill(false);
        // The first lane to end this step starts episode `next` (the others reset explicitly).
        let reset_seeds = vec![episode_seed(next); lanes];
        let active: Vec<bool> = running.iter().map(Option::is_some).collect();
        worlds.step_active(&actions, &reset_seeds, &active, &mut outcomes).map_err(world_err)?;
        for lane in 0..lanes {
            let out = outcomes[lane];
            let Some(steps) = running[lane] else { continue };
            reward_sum += out.reward as f64;
            let steps = steps + 1;
            if out.ended() || steps >= max_steps {
                let info = worlds.episode_info(lane);
                done += 1;
                len_sum += steps;
                if !info.success {
                    if out.terminal {
                        ended_unsuccessful += 1;
                        speed_at_end.add(info.end_speed);
                    } else {
                        timed_out += 1;
                        distance_at_timeout.add(info.end_distance);
                    }
                }
                let is_long = info.shortest_steps.is_some_and(|s| s >= LONG_EPISODE_STEPS);
                long += is_long as usize;
                if info.success {
                    successes += 1;
                    let shortest = info.shortest_path.unwrap_or(info.path_length) as f64;
                    let spl = if shortest <= 0.0 { 1.0 } else { shortest / (info.path_length as f64).max(shortest) };
                    spl_sum += spl;
                    if is_long {
                        long_successes += 1;
                        long_spl_sum += spl;
                    }
                }
                if next < episodes {
                    worlds.reset(lane, episode_seed(next), target).map_err(world_err)?;
                    running[lane] = Some(0);
                    fresh[lane] = true;
                    next += 1;
                } else {
                    running[lane] = None;
                }
            } else {
                running[lane] = Some(steps);
            }
        }
    }
    let (e, l) = (episodes.max(1) as f64, long.max(1) as f64);
    Ok(EvalResult {
        target,
        episodes,
        success: successes as f64 / e,
        spl: spl_sum / e,
        mean_length: len_sum as f64 / e,
        mean_reward: reward_sum / len_sum.max(1) as f64,
        ended_unsuccessful: ended_unsuccessful as f64 / e,
        timed_out: timed_out as f64 / e,
        ended_unsuccessful_speed: speed_at_end.get(),
        timed_out_distance: distance_at_timeout.get(),
        long_episodes: long,
        long_success: long_successes as f64 / l,
        long_spl: long_spl_sum / l,
        policy: EvalPolicy::Sampled,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use opr_policy::net::{Model, NetConfig};

    /// A model on objnav whose policy head's bias for each action is `bias[a]` (all weights of
    /// the policy layer otherwise as initialised: small next to these biases).
    fn biased_policy(world: &crate::world::WorldName, bias: [f32; 6]) -> Policy {
        let net = NetConfig::new(&world.spec(), 8);
        let model = Model::new(net, 1).unwrap();
        let mut w = model.flat_params().unwrap();
        let mut at = 0;
        for (name, v) in &model.sorted_vars() {
            if name == "policy.bias" {
                w[at..at + 6].copy_from_slice(&bias);
            }
            at += v.elem_count();
        }
        model.load_flat(&w).unwrap();
        Policy::new(model)
    }

    #[test]
    fn a_policy_that_always_says_done_succeeds_only_where_it_starts_in_reach() {
        // Bias the policy head to Done: every episode is one step long, and succeeds only when
        // the start pose already sees the target — rare, so success is low but the count is exact.
        let world: crate::world::WorldName = "objnav:0".parse().unwrap();
        let policy = biased_policy(&world, [0.0, 0.0, 0.0, 0.0, 0.0, 50.0]);
        for how in [EvalPolicy::Greedy, EvalPolicy::Sampled] {
            let r = evaluate_policy(&world, &policy, how, 9, 40, 200, 7).unwrap();
            assert_eq!((r.episodes, r.policy), (40, how));
            assert!((r.mean_length - 1.0).abs() < 1e-9, "{r:?}");
            assert!(r.success < 0.5, "{r:?}");
            // Every failure is a Done out of reach: the world ended it, no step limit was hit.
            assert_eq!(r.timed_out, 0.0, "{r:?}");
            assert!((r.ended_unsuccessful + r.success - 1.0).abs() < 1e-9, "{r:?}");
            let again = evaluate_policy(&world, &policy, how, 9, 40, 200, 7).unwrap();
            assert_eq!(r, again, "fixed seeds give the same result");
        }
    }

    #[test]
    fn a_greedy_policy_loops_where_the_same_policy_sampled_ends_its_episodes() {
        // MoveAhead most likely, Done one time in ~12: greedy walks into the first wall and pushes
        // against it until the step limit; sampled, it says Done within a few steps.
        let world: crate::world::WorldName = "objnav:0".parse().unwrap();
        let policy = biased_policy(&world, [3.0, 0.0, 0.0, 0.0, 0.0, 0.6]);
        let greedy = evaluate_policy(&world, &policy, EvalPolicy::Greedy, 0, 32, 200, 7).unwrap();
        assert_eq!((greedy.mean_length, greedy.success, greedy.timed_out, greedy.ended_unsuccessful), (200.0, 0.0, 1.0, 0.0), "{greedy:?}");
        assert_eq!(greedy.timed_out_distance, None, "objnav does not say where its episodes end");
        let sampled = evaluate_policy(&world, &policy, EvalPolicy::Sampled, 0, 32, 200, 7).unwrap();
        assert!(sampled.mean_length < 40.0, "{sampled:?}");
        assert_eq!(sampled, evaluate_policy(&world, &policy, EvalPolicy::Sampled, 0, 32, 200, 7).unwrap(), "one seed, one result");
        assert_ne!(sampled, evaluate_policy(&world, &policy, EvalPolicy::Sampled, 0, 32, 200, 8).unwrap(), "another seed, other draws");
        assert_eq!("sampled".parse::<EvalPolicy>(), Ok(EvalPolicy::Sampled));
        assert!("argmax".parse::<EvalPolicy>().unwrap_err().contains("greedy or sampled"));
    }

    #[test]
    fn random_actions_on_pointgoal_rarely_reach_the_goal_and_repeat_for_a_seed() {
        let world: crate::world::WorldName = "pointgoal".parse().unwrap();
        let r = evaluate_random(&world, 0, 64, 500, 3).unwrap();
        assert_eq!(r.episodes, 64);
        assert!(r.success <= 0.1, "{r:?}");
        assert!(r.mean_length > 2.0 && r.mean_reward < 0.0, "{r:?}");
        // Random accelerations crash long before 500 steps; cut at 3 steps, every episode times out.
        assert!(r.ended_unsuccessful > 0.8 && (r.ended_unsuccessful + r.timed_out + r.success - 1.0).abs() < 1e-9, "{r:?}");
        let cut = evaluate_random(&world, 0, 64, 3, 3).unwrap();
        assert_eq!((cut.success, cut.ended_unsuccessful, cut.timed_out), (0.0, 0.0, 1.0), "{cut:?}");
        // Where they failed: crashes at a speed below v_max; cut at 3 steps (≤ 0.12 m moved),
        // each stands about as far from its goal as it started (starts are ≥ 3 m from it).
        assert!(r.ended_unsuccessful_speed.is_some_and(|v| v > 0.0 && v <= 2.0), "{r:?}");
        assert!(cut.ended_unsuccessful_speed.is_none() && cut.timed_out_distance.is_some_and(|d| d > 2.85), "{cut:?}");
        assert_eq!(r, evaluate_random(&world, 0, 64, 500, 3).unwrap());
        assert_ne!(r, evaluate_random(&world, 0, 64, 500, 4).unwrap(), "another seed, other episodes");
    }
}
