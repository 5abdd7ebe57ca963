//! A resumed run is the same run: for every method, a learner stopped after k updates and resumed
//! from its checkpoint by a fresh process ends with the same weights, Adam state, average network,
//! EWC penalty, counters, episode window and replay requests as one that never stopped.

use opr_learner::a2c::RolloutBatch;
use opr_learner::acer::StoredEpisodeBatch;
use opr_learner::algorithm::AlgorithmKind;
use opr_learner::curriculum::{CurriculumConfig, Method};
use opr_learner::learner::{Learner, Progress, ReplaySource, StagePhase};
use opr_learner::metrics::EpisodeTracker;
use opr_learner::net::NetConfig;
use opr_learner::worker::LearnerConfig;
use opr_proto::traj::{Expect, ObsDtype, TrajKind, TrajShape, TrajView, TrajWriter, FLAG_DONE, FLAG_SUCCESS};
use opr_proto::AlignedBuf;
use rand::{Rng, SeedableRng};
use std::path::Path;

const SEED: u64 = 7;
/// 3 targets × 3 updates of 2 agents × 4 steps (budget 24 steps per target).
const UPDATES: usize = 9;

fn net() -> NetConfig {
    NetConfig::mlp(3, 2, 3, 8)
}

fn config(method: Method, trust_region: bool) -> LearnerConfig {
    let mut curriculum = CurriculumConfig {
        targets: vec![2, 0, 1],
        steps_per_target: 24,
        method,
        replay_ratio: 2.0,
        replay_batch: 2,
        collect_episodes: 5,
        snapshots_per_target: 2,
        ewc_lambda: 50.0,
        ewc_states: 6,
        ..Default::default()
    };
    curriculum.acer.trust_region = trust_region;
    LearnerConfig { hidden: 8, rollouts_per_update: 2, solve_return: 0.0, solve_window: 4, checkpoint_every: 0, curriculum, ..Default::default() }
}

/// Update `i`'s chunk: 2 agents × 4 steps, episodes of 5 steps that run across chunks, behaviour
/// policy versions lagging by 0–2.
fn chunk(i: usize, target: u32, version: u64) -> AlignedBuf {
    let shape = TrajShape { agents: 2, steps: 4, obs_len: 3, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
    let mut buf = AlignedBuf::zeroed(shape.total_len());
    let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
    w.set_meta(target, 0, version.saturating_sub(i as u64 % 3));
    w.set_agent_ids(&[0, 1]);
    let obs = |g: usize, a: usize| {
        let x = (g * 7 + a * 3) as f32;
        [(x * 0.37).sin(), (x * 0.11).cos(), a as f32 - 0.5]
    };
    for t in 0..4 {
        for a in 0..2 {
            let g = i * 4 + t + a;
            let flags = if g % 5 == 4 { FLAG_DONE | if g % 10 == 4 { FLAG_SUCCESS } else { 0 } } else { 0 };
            let mu = if g.is_multiple_of(2) { [0.6, 0.4] } else { [0.3, 0.7] };
            let reward = if g % 5 == 4 { 1.0 } else { -0.1 * (g % 3) as f32 };
            // Numbered from the first episode id, as an actor numbers them.
            w.set_step(t, a, (g / 5) as u32 + opr_proto::traj::FIRST_EPISODE_ID, &obs(g, a), (g % 2) as u8, reward, flags, &mu, &[0.1, -0.2]);
        }
    }
    for a in 0..2 {
        w.set_bootstrap_obs(a, &obs(i * 4 + 4 + a, a));
    }
    buf
}

/// Stored episodes of every target, sampled with the request's seed; records each request.
struct MemoryReplay {
    episodes: Vec<StoredEpisodeBatch>,
    requests: Vec<(u64, u32, u64)>,
}

impl MemoryReplay {
    fn new() -> Self {
        let episode = |target: u32, k: usize| {
            let t_n = 2 + k;
            StoredEpisodeBatch {
                obs: (0..(t_n + 1) * 3).map(|j| ((j + k) as f32 * 0.23 + target as f32).sin()).collect(),
                target,
                actions: (0..t_n).map(|t| ((t + k) % 2) as u32).collect(),
                rewards: (0..t_n).map(|t| if t + 1 == t_n { 1.0 } else { 0.0 }).collect(),
                mu: (0..t_n).flat_map(|t| if (t + k).is_multiple_of(2) { [0.7, 0.3] } else { [0.45, 0.55] }).collect(),
                q_stored: (0..t_n * 2).map(|j| j as f32 * 0.05).collect(),
                terminal: k.is_multiple_of(2),
            }
        };
        Self { episodes: (0..3).flat_map(|target| (0..3).map(move |k| episode(target, k))).collect(), requests: Vec::new() }
    }
}

impl ReplaySource for MemoryReplay {
    fn sample(&mut self, mask: u64, count: u32, seed: u64) -> Vec<StoredEpisodeBatch> {
        self.requests.push((mask, count, seed));
        let pool: Vec<&StoredEpisodeBatch> = self.episodes.iter().filter(|e| mask & 1 << e.target != 0).collect();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        (0..count).filter(|_| !pool.is_empty()).map(|_| pool[rng.random_range(0..pool.len())].clone()).collect()
    }

    fn offered(&mut self, target: u32) -> Option<u64> {
        Some(10 * target as u64 + 3)
    }

    /// Windows of transitions drawn from the request's seed (a third of the steps terminal).
    fn sample_transitions(&mut self, mask: u64, count: u32, window: u32, seed: u64) -> Option<RolloutBatch> {
        self.requests.push((mask, count, seed));
        let (mut rng, n, w) = (rand::rngs::StdRng::seed_from_u64(seed), count as usize, window as usize);
        Some(RolloutBatch {
            steps: w,
            obs_len: 3,
            rollouts: n,
            obs: (0..n * (w + 1) * 3).map(|_| rng.random_range(-1.0..1.0)).collect(),
            targets: vec![mask.trailing_zeros(); n],
            actions: (0..n * w).map(|_| rng.random_range(0..2)).collect(),
            rewards: (0..n * w).map(|_| rng.random_range(-1.0..1.0)).collect(),
            flags: (0..n * w).map(|i| if i % 3 == 0 { FLAG_DONE } else { 0 }).collect(),
            mu_taken: vec![0.5; n * w],
            policy_versions: vec![0; n],
            hosts: vec![0; n],
            ..Default::default()
        })
    }
}

/// Feeds updates `from..to` the way the process loop does (a finished collection ends the stage).
/// Returns EWC's penalty (as bits) after each update.
fn drive(learner: &mut Learner, replay: &mut MemoryReplay, from: usize, to: usize) -> Vec<Option<u32>> {
    let mut penalties = Vec::new();
    for i in from..to {
        if matches!(learner.progress().phase, StagePhase::Collecting { .. }) {
            learner.end_of_stage().unwrap();
        }
        let buf = chunk(i, learner.target(), learner.progress().policy_version);
        let view = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
        assert!(learner.accepts(view.header.target_id), "update {i}: {:?}", learner.progress());
        learner.observe_episodes(&view);
        let mut batch = RolloutBatch::default();
        batch.push_chunk(&view).unwrap();
        learner.on_policy_update(&batch, replay).unwrap();
        penalties.push(learner.ewc_penalty().unwrap().map(f32::to_bits));
    }
    penalties
}

/// Everything that must match, floats as bits.
#[derive(Debug, PartialEq)]
struct State {
    weights: Vec<u32>,
    adam_moments: Vec<Vec<u32>>,
    adam_t: u64,
    average: Option<Vec<u32>>,
    ewc_anchors: usize,
    ewc_penalty: Option<u32>,
    progress: Progress,
    tracker: EpisodeTracker,
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn state(l: &Learner) -> State {
    State {
        weights: bits(&l.model().flat_params().unwrap()),
        adam_moments: l.adam().state.iter().flat_map(|(_, _, m, v)| [bits(m), bits(v)]).collect(),
        adam_t: l.adam().t,
        average: l.average().map(|a| bits(&a.flat_params().unwrap())),
        ewc_anchors: l.ewc_anchors(),
        ewc_penalty: l.ewc_penalty().unwrap().map(f32::to_bits),
        progress: l.progress().clone(),
        tracker: l.tracker().clone(),
    }
}

fn finish(learner: &mut Learner) {
    if matches!(learner.progress().phase, StagePhase::Collecting { .. }) {
        learner.end_of_stage().unwrap();
    }
    assert_eq!(learner.progress().phase, StagePhase::Finished);
    assert_eq!(learner.finished().unwrap(), opr_learner::learner::Finish::CurriculumDone { targets: 3 });
    assert_eq!(learner.finished().unwrap().to_string(), "curriculum of 3 targets done");
}

/// Uninterrupted vs. stopped after `k` updates and resumed by a fresh learner.
fn resumed_equals_uninterrupted(cfg: &LearnerConfig, k: usize) -> State {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, method, trust_region) = (cfg.clone(), cfg.curriculum.method, cfg.curriculum.acer.trust_region);
    let mut whole = Learner::new(cfg.net_for(net()), cfg.clone(), SEED).unwrap();
    let mut replay = MemoryReplay::new();
    drive(&mut whole, &mut replay, 0, k);
    whole.save_checkpoint(dir.path(), 1.5).unwrap();
    let requests_before = replay.requests.len();
    let penalties = drive(&mut whole, &mut replay, k, UPDATES);
    finish(&mut whole);

    let mut resumed = Learner::new(cfg.net_for(net()), cfg, SEED).unwrap();
    let meta = resumed.load_checkpoint(dir.path()).unwrap().expect("a checkpoint");
    assert_eq!(meta.progress.updates, k as u64);
    let mut replay2 = MemoryReplay::new();
    let penalties2 = drive(&mut resumed, &mut replay2, k, UPDATES);
    finish(&mut resumed);

    let label = format!("{} with {} (trust region {trust_region}) resumed after {k} updates", method.name(), cfg_algorithm(&whole));
    assert_eq!(replay2.requests, replay.requests[requests_before..], "{label}: replay requests differ");
    assert_eq!(penalties2, penalties, "{label}: EWC penalties differ");
    if method.ewc_online().is_some() && k < 7 {
        assert!(penalties.iter().any(|p| p.is_some_and(|b| f32::from_bits(b) > 0.0)), "{label}: the penalty never bit: {penalties:?}");
    }
    let (a, b) = (state(&whole), state(&resumed));
    assert_eq!(a, b, "{label}");
    a
}

fn cfg_algorithm(l: &Learner) -> &'static str {
    l.algorithm().kind().name()
}

fn every_stop_point(method: Method, trust_region: bool) -> State {
    every_stop_point_of(&config(method, trust_region))
}

fn every_stop_point_of(cfg: &LearnerConfig) -> State {
    // 3: the update that spends the first target's budget (EWC consolidates; OPR starts collecting);
    // 5: inside the second target; 9: the last update (OPR stopped while collecting the last target).
    let end = [3, 5, 9].map(|k| resumed_equals_uninterrupted(cfg, k));
    assert!(end.windows(2).all(|w| w[0] == w[1]));
    let [s, ..] = end;
    assert_eq!(s.progress.updates, UPDATES as u64);
    assert_eq!(s.progress.env_steps, 72);
    assert!(s.progress.lag_sum > 0.0, "the batches lag: {:?}", s.progress);
    assert!(s.tracker.episodes > 0);
    s
}

#[test]
fn resume_none() {
    let s = every_stop_point(Method::None, false);
    assert_eq!((s.progress.off_policy_updates, s.ewc_anchors, s.ewc_penalty), (0, 0, None));
}

#[test]
fn resume_a2c_alone_which_trains_as_the_acer_learner_does_when_nothing_is_replayed() {
    let cfg = LearnerConfig { algorithm: AlgorithmKind::A2c, ..config(Method::None, false) };
    let a2c = every_stop_point_of(&cfg);
    assert_eq!(a2c, every_stop_point(Method::None, false));
    // An algorithm that does not replay is refused a method that does, naming the key.
    let e = Learner::new(net(), LearnerConfig { algorithm: AlgorithmKind::A2c, ..config(Method::Opr, false) }, SEED).err().unwrap().to_string();
    assert!(e.contains("learner.algorithm") && e.contains("opr"), "{e}");
}

#[test]
fn resume_the_floors_weights() {
    // Floors no batch of two actions meets: an entropy floor above ln 2 ≈ 0.69, and an action floor
    // of 0.5, which the less likely action is below at (almost) every update. Each λ grows
    // throughout, so a resumed learner that lost one would weigh its term differently.
    let base = config(Method::None, false);
    let floors = [
        opr_learner::a2c::A2cConfig { entropy_floor: 1.0, entropy_floor_rate: 0.5, ..base.a2c },
        opr_learner::a2c::A2cConfig { action_floor: 0.5, action_floor_rate: 0.5, ..base.a2c },
    ];
    let plain = every_stop_point_of(&LearnerConfig { algorithm: AlgorithmKind::A2c, ..base.clone() });
    for a2c in floors {
        let floored = every_stop_point_of(&LearnerConfig { algorithm: AlgorithmKind::A2c, a2c, ..base.clone() });
        assert_ne!(floored, plain, "the floor changed the updates: {a2c:?}");
    }
}

#[test]
fn resume_ppo() {
    // Epochs of shuffled minibatches: the shuffle follows the optimiser's step count.
    let s = every_stop_point_of(&LearnerConfig { algorithm: AlgorithmKind::Ppo, ..config(Method::None, false) });
    assert_eq!(s.adam_t, UPDATES as u64 * 4 * 2, "4 epochs × 2 minibatches (of 1 rollout) per update");
}

#[test]
fn resume_dqn_with_its_target_network_and_epsilon() {
    // 8 fresh steps an update, 4 transitions a gradient step, ratio 1: 2 steps an update; the target
    // network refreshed every 7 steps, so every stop point resumes between two refreshes (the TD
    // targets then come from the restored target network).
    let dqn = opr_learner::dqn::DqnConfig { batch_size: 4, replay_ratio: 1.0, target_update_every: 7, learning_starts: 0, ..Default::default() };
    let cfg = LearnerConfig { algorithm: AlgorithmKind::Dqn, dqn, ..config(Method::None, false) };
    let s = every_stop_point_of(&cfg);
    assert_eq!(s.adam_t, UPDATES as u64 * 2);
    // ε follows the env steps trained on (checkpointed): from 1.0 at the start to 0.05 once half
    // of the 72-step budget is spent.
    assert_eq!(Learner::new(net(), cfg.clone(), SEED).unwrap().behaviour(), opr_proto::params::Behaviour::EpsilonGreedy(1.0));
    let mut l = Learner::new(net(), cfg, SEED).unwrap();
    drive(&mut l, &mut MemoryReplay::new(), 0, 5);
    assert!(matches!(l.behaviour(), opr_proto::params::Behaviour::EpsilonGreedy(e) if (e - 0.05).abs() < 1e-6), "{:?}", l.behaviour());
}

#[test]
fn resume_dqn_with_a_dueling_head() {
    let dqn = opr_learner::dqn::DqnConfig { batch_size: 4, replay_ratio: 1.0, target_update_every: 7, learning_starts: 0, dueling: true, ..Default::default() };
    let s = every_stop_point_of(&LearnerConfig { algorithm: AlgorithmKind::Dqn, dqn, ..config(Method::None, false) });
    let plain = Learner::new(net(), config(Method::None, false), SEED).unwrap().model().flat_params().unwrap().len();
    assert_eq!(s.weights.len(), plain + 8 + 1, "q_value's weights and bias, restored with the rest");
}

#[test]
fn resume_acktr_with_its_kronecker_factors_inverses_and_momentum() {
    // Inverses refreshed every 4 updates: the stop points 3, 5 and 9 resume between refreshes, so
    // the steps after them use the restored inverses (and factors, and momentum).
    let acktr = opr_learner::acktr::AcktrConfig { inverse_every: 4, ..Default::default() };
    let s = every_stop_point_of(&LearnerConfig { algorithm: AlgorithmKind::Acktr, acktr, ..config(Method::None, false) });
    assert_eq!(s.adam_t, 0, "ACKTR steps by K-FAC, not Adam");
}

#[test]
fn resume_acktr_with_a_critic_torso_of_its_own() {
    // Six preconditioned layers (critic.fc1 and critic.fc2 besides the four), each layer's factors
    // under its own name in the checkpoint.
    let acktr = opr_learner::acktr::AcktrConfig { inverse_every: 4, ..Default::default() };
    let cfg = LearnerConfig { algorithm: AlgorithmKind::Acktr, acktr, critic_torso: opr_learner::net::CriticTorso::Separate, ..config(Method::None, false) };
    let s = every_stop_point_of(&cfg);
    let shared = Learner::new(net(), config(Method::None, false), SEED).unwrap().model().flat_params().unwrap().len();
    // critic.fc1 (3 inputs + 3 targets one-hot → 8) and critic.fc2 (8 → 8), with their biases.
    assert_eq!(s.weights.len(), shared + (6 * 8 + 8) + (8 * 8 + 8));
}

#[test]
fn a_checkpoint_of_another_algorithm_is_refused_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = LearnerConfig { algorithm: AlgorithmKind::Ppo, ..config(Method::None, false) };
    let mut l = Learner::new(net(), cfg, SEED).unwrap();
    drive(&mut l, &mut MemoryReplay::new(), 0, 1);
    l.save_checkpoint(dir.path(), 0.0).unwrap();
    let e = Learner::new(net(), config(Method::None, false), SEED).unwrap().load_checkpoint(dir.path()).err().unwrap().to_string();
    assert!(e.contains("\"ppo\"") && e.contains("\"acer\"") && e.contains("learner.algorithm"), "{e}");
}

#[test]
fn resume_opr() {
    let s = every_stop_point(Method::Opr, false);
    assert!(s.progress.off_policy_updates > 0);
    assert!(s.average.is_none());
}

#[test]
fn resume_opr_with_the_trust_region() {
    let s = every_stop_point(Method::Opr, true);
    assert!(s.progress.off_policy_updates > 0);
    assert!(s.average.as_ref().is_some_and(|a| *a != s.weights), "the average lags the weights");
}

#[test]
fn resume_ewc() {
    let s = every_stop_point(Method::Ewc, false);
    assert_eq!(s.ewc_anchors, 3);
    assert!(f32::from_bits(s.ewc_penalty.unwrap()) > 0.0);
}

#[test]
fn resume_ewc_online() {
    let s = every_stop_point(Method::EwcOnline, false);
    assert_eq!(s.ewc_anchors, 1);
    // The last consolidation moved θ* to the final weights.
    assert_eq!(s.ewc_penalty, Some(0.0f32.to_bits()));
}

#[test]
fn resume_gdm() {
    assert!(every_stop_point(Method::Gdm, false).progress.off_policy_updates > 0);
}

#[test]
fn resume_fifo() {
    assert!(every_stop_point(Method::Fifo, false).progress.off_policy_updates > 0);
}

#[test]
fn a_stop_while_collecting_resumes_the_collection_without_training_again() {
    let dir = tempfile::tempdir().unwrap();
    let mut l = Learner::new(net(), config(Method::Opr, false), SEED).unwrap();
    drive(&mut l, &mut MemoryReplay::new(), 0, 3);
    assert_eq!(l.progress().phase, StagePhase::Collecting { offered0: 23 });
    l.save_checkpoint(dir.path(), 0.0).unwrap();
    let mut resumed = Learner::new(net(), config(Method::Opr, false), SEED).unwrap();
    resumed.load_checkpoint(dir.path()).unwrap().unwrap();
    assert!(!resumed.training() && !resumed.accepts(2), "a collecting learner trains on nothing");
    assert!(resumed.on_policy_update(&RolloutBatch::default(), &mut MemoryReplay::new()).is_err());
    resumed.end_of_stage().unwrap();
    assert_eq!((resumed.progress().stage, resumed.target(), resumed.training()), (1, 0, true));
}

/// Rewrites `checkpoint.json` through `edit` (an older learner's checkpoint lacks fields).
fn edit_meta(dir: &Path, edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>)) {
    let path = dir.join("checkpoint.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(v.as_object_mut().unwrap());
    std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
}

const NEW_FIELDS: [&str; 8] = ["off_policy_updates", "phase", "lag_sum", "lag_n", "average", "ewc_anchors", "tracker", "algorithm"];

#[test]
fn an_ewc_checkpoint_without_its_anchors_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut l = Learner::new(net(), config(Method::Ewc, false), SEED).unwrap();
    drive(&mut l, &mut MemoryReplay::new(), 0, 5);
    l.save_checkpoint(dir.path(), 0.0).unwrap();
    let tensor_file = dir.path().join("ckpt-0000000005.safetensors");
    assert!(tensor_file.exists());

    // A tensor missing from the file.
    let mut tensors = candle_core::safetensors::load(&tensor_file, &candle_core::Device::Cpu).unwrap();
    assert!(tensors.remove("ewc.0.fisher.policy.bias").is_some());
    candle_core::safetensors::save(&tensors, &tensor_file).unwrap();
    let e = Learner::new(net(), config(Method::Ewc, false), SEED).unwrap().load_checkpoint(dir.path()).expect_err("refused").to_string();
    assert!(e.contains("ckpt-0000000005.safetensors") && e.contains("ewc.0.fisher.policy.bias"), "{e}");

    // An older learner's checkpoint: no anchors at all.
    edit_meta(dir.path(), |m| NEW_FIELDS.iter().for_each(|k| drop(m.remove(*k))));
    let e = Learner::new(net(), config(Method::Ewc, false), SEED).unwrap().load_checkpoint(dir.path()).expect_err("refused").to_string();
    assert!(e.contains("ckpt-0000000005.safetensors") && e.contains("0 EWC anchors") && e.contains("needs 1"), "{e}");
}

#[test]
fn an_older_checkpoint_without_the_new_fields_loads_with_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let mut l = Learner::new(net(), config(Method::Opr, true), SEED).unwrap();
    drive(&mut l, &mut MemoryReplay::new(), 0, 2);
    l.save_checkpoint(dir.path(), 3.0).unwrap();
    let episodes = l.tracker().episodes;
    assert!(episodes > 0);
    edit_meta(dir.path(), |m| NEW_FIELDS.iter().for_each(|k| drop(m.remove(*k))));
    let mut old = Learner::new(net(), config(Method::Opr, true), SEED).unwrap();
    let meta = old.load_checkpoint(dir.path()).unwrap().unwrap();
    assert_eq!((meta.progress.updates, meta.progress.phase, meta.progress.off_policy_updates), (2, StagePhase::Training, 0));
    assert_eq!(old.model().flat_params().unwrap(), l.model().flat_params().unwrap());
    // No average in the file: it restarts at the weights; the episode count carries over.
    assert_eq!(old.average().unwrap().flat_params().unwrap(), l.model().flat_params().unwrap());
    assert_eq!(old.tracker().episodes, episodes);
}

#[test]
fn another_architecture_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    Learner::new(net(), config(Method::None, false), SEED).unwrap().save_checkpoint(dir.path(), 0.0).unwrap();
    let wider = NetConfig::mlp(3, 2, 3, 16);
    let e = Learner::new(wider, config(Method::None, false), SEED).unwrap().load_checkpoint(dir.path()).err().unwrap().to_string();
    assert!(e.contains("architecture"), "{e}");
    assert!(Learner::new(net(), config(Method::None, false), SEED).unwrap().load_checkpoint(&dir.path().join("nothing")).unwrap().is_none());
}
