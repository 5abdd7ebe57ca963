//! A whole run in one process and one thread: the actors' [`AgentPool`], the learner core
//! ([`Learner`]) and the replay server's [`EpisodeStore`], with no transport between them — the
//! same pieces the processes run, moved by a plain loop. Nothing is asynchronous, so a run is
//! determined by its config and seed on one kind of CPU (across kinds the float kernels may round
//! otherwise: the learning test's seed 2 kept AlarmClock on CI's machine and not on another
//! without the action floor), so its learning tests need margins that hold over many seeds.

use crate::config::RunConfig;
use anyhow::{Context, Result};
use opr_actor::evaluate::{evaluate_policy, EvalPolicy};
use opr_actor::pool::{AgentPool, Policy};
use opr_learner::a2c::RolloutBatch;
use opr_learner::acer::StoredEpisodeBatch;
use opr_learner::learner::{Event, Learner, ReplaySource, StagePhase};
use opr_learner::net::Model;
use opr_proto::traj::{TrajKind, TrajView, TrajWriter};
use opr_proto::AlignedBuf;
use opr_replay::store::EpisodeStore;
use opr_replay::transitions::TransitionTable;
use rand::SeedableRng;

/// The store as the core's replay source (the replay server's sampling, in process).
struct StoreReplay<'a> {
    store: &'a mut EpisodeStore,
    transitions: Option<&'a TransitionTable>,
}

impl ReplaySource for StoreReplay<'_> {
    fn sample(&mut self, mask: u64, count: u32, seed: u64) -> Vec<StoredEpisodeBatch> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let stored = self.store.sample(mask, count as usize, &mut rng);
        stored.iter().filter_map(|e| TrajView::parse(e.bytes.as_bytes(), &opr_proto::traj::Expect::any()).ok()).map(|v| StoredEpisodeBatch::from_view(&v)).collect()
    }

    fn offered(&mut self, target: u32) -> Option<u64> {
        self.store.tables.get(target as usize).map(|t| t.offered)
    }

    fn stored_transitions(&mut self) -> Option<u64> {
        self.transitions.map(|t| t.steps() as u64)
    }

    fn sample_transitions(&mut self, mask: u64, count: u32, window: u32, seed: u64) -> Option<RolloutBatch> {
        transition_batch(self.transitions?, mask, count, window, seed)
    }
}

/// `count` windows of `window` transitions of the target in `mask` sampled from `table` with
/// `seed`, as the learner reads the replay server's reply (a chunk of `window`-step rollouts);
/// None when none are stored.
pub fn transition_batch(table: &TransitionTable, mask: u64, count: u32, window: u32, seed: u64) -> Option<RolloutBatch> {
    let mut buf = AlignedBuf::zeroed(table.sample_shape(count as usize, window as usize)?.total_len());
    table.sample_into(mask, count as usize, window as usize, &mut rand::rngs::StdRng::seed_from_u64(seed), buf.as_mut_bytes()).ok()?;
    let mut batch = RolloutBatch::default();
    batch.push_chunk(&TrajView::parse(buf.as_bytes(), &opr_proto::traj::Expect::any()).ok()?).ok()?;
    Some(batch)
}

/// Greedy success of every target learned so far, measured when a stage's training ended.
#[derive(Clone, Debug, PartialEq)]
pub struct StageEval {
    pub stage: usize,
    /// (target, success in [0, 1]) in curriculum order.
    pub success: Vec<(u32, f64)>,
}

/// What a serial run measured.
#[derive(Clone, Debug)]
pub struct SerialOutcome {
    pub evals: Vec<StageEval>,
    pub env_steps: u64,
    pub off_policy_updates: u64,
    pub stop_reason: String,
}

/// Runs `cfg` (resolved: agents, rollouts per update) to its end; after each stage's training,
/// `eval_episodes` episodes (actions picked as `how` says) of at most `eval_max_steps` on every
/// learned target.
pub fn run(cfg: &RunConfig, how: EvalPolicy, eval_episodes: usize, eval_max_steps: usize) -> Result<SerialOutcome> {
    let seed = cfg.run.seed;
    let net = cfg.net();
    let mut learner = Learner::new(net, cfg.learner.clone(), seed)?;
    let agents = cfg.run.agents;
    let mut pool = AgentPool::new(cfg.run.world.open(agents)?, (0..agents as u32).collect(), seed, learner.target())?;
    let spec = pool.spec();
    let mut policy = Policy::new(Model::new(net, seed)?);
    let mut store = EpisodeStore::new(cfg.replay.retention, cfg.replay.capacity, seed);
    let mut transitions = (cfg.replay.transitions > 0).then(|| TransitionTable::new(cfg.replay.transitions));
    policy.behaviour = learner.behaviour();
    let shape = pool.chunk_shape(cfg.actor.t_max, net.state_len());
    let mut chunk = AlignedBuf::zeroed(shape.total_len());
    let mut batch = RolloutBatch::default();
    let cur = &cfg.learner.curriculum;
    let store_in_training = !cur.enabled() || cur.method.stores_during_training(cur.online);
    let mut evals = Vec::new();
    // When the current collection began (its wall-clock limit is the process learner's).
    let mut collecting_since: Option<std::time::Instant> = None;
    while learner.finished().is_none() {
        let phase = learner.progress().phase;
        pool.set_target(learner.target())?;
        let mut w = TrajWriter::new(chunk.as_mut_bytes(), TrajKind::Chunk, shape)?;
        pool.rollout(&policy, &mut w, 0)?;
        offer_finished(&mut pool, &mut store, cfg.actor.send_episodes && (store_in_training || phase != StagePhase::Training))?;
        match phase {
            StagePhase::Training => {
                let view = TrajView::parse(chunk.as_bytes(), &spec.expect())?;
                learner.observe_episodes(&view);
                batch.push_chunk(&view)?;
                if let Some(t) = transitions.as_mut() {
                    t.push(&view);
                }
                if batch.rollouts < learner.config().rollouts_per_update {
                    continue;
                }
                let stage = learner.progress().stage;
                let outcome = learner.on_policy_update(&batch, &mut StoreReplay { store: &mut store, transitions: transitions.as_ref() })?;
                batch.clear();
                for event in &outcome.events {
                    if let Event::Params { version, behaviour, weights } = event {
                        policy.load_flat(weights)?;
                        (policy.version, policy.behaviour) = (*version, *behaviour);
                    }
                }
                if learner.progress().updates % 50 == 0 {
                    let (mean_return, _, success) = learner.tracker().means();
                    tracing::info!("{} env steps: mean return {mean_return:.1}, success {success:.2}, loss {:.4}, actors {:?}", learner.progress().env_steps, outcome.stats.loss, policy.behaviour);
                }
                if outcome.stage_ended() {
                    evals.push(evaluate(cfg, &learner.order()[..=stage], stage, &policy, how, eval_episodes, eval_max_steps)?);
                }
            }
            StagePhase::Collecting { offered0 } => {
                let since = *collecting_since.get_or_insert_with(std::time::Instant::now);
                let offered = store.tables[learner.target() as usize].offered;
                let timed_out = since.elapsed().as_secs_f64() >= cur.collect_timeout_s;
                if timed_out {
                    tracing::warn!("collection of target {} gave up after {} s with {} of {} episodes offered", learner.target(), cur.collect_timeout_s, offered - offered0, cur.collect_episodes);
                }
                if timed_out || offered >= offered0 + cur.collect_episodes {
                    learner.end_of_stage()?;
                    collecting_since = None;
                }
            }
            StagePhase::Finished => break,
        }
    }
    let p = learner.progress();
    let stop_reason = learner.finished().map(|f| f.to_string()).context("the run ended without a reason")?;
    Ok(SerialOutcome { evals, env_steps: p.env_steps, off_policy_updates: p.off_policy_updates, stop_reason })
}

/// Offers the pool's finished episodes to the store (when `send`), as actors send them to the
/// replay server.
fn offer_finished(pool: &mut AgentPool, store: &mut EpisodeStore, send: bool) -> Result<()> {
    let spec = pool.spec();
    for ep in pool.take_finished() {
        if send {
            let mut buf = AlignedBuf::zeroed(ep.shape(&spec).total_len());
            ep.write(&spec, 0, buf.as_mut_bytes())?;
            store.offer(&TrajView::parse(buf.as_bytes(), &spec.expect())?)?;
        }
        pool.recycle(ep);
    }
    Ok(())
}

fn evaluate(cfg: &RunConfig, learned: &[u32], stage: usize, policy: &Policy, how: EvalPolicy, episodes: usize, max_steps: usize) -> Result<StageEval> {
    let mut success = Vec::new();
    for &target in learned {
        let r = evaluate_policy(&cfg.run.world, policy, how, target, episodes, max_steps, 0x5eed ^ cfg.run.seed)?;
        success.push((target, r.success));
    }
    Ok(StageEval { stage, success })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped OPR config (`deploy/objnav-opr.toml`) on two targets, AlarmClock then Plate,
    /// 300 k steps each (as in `deploy/table1-short.toml`).
    fn two_targets(seed: u64) -> SerialOutcome {
        let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("objnav-opr.toml");
        let sets = [format!("run.seed={seed}"), "learner.curriculum.targets=[0, 5]".into(), "learner.curriculum.steps_per_target=300000".into()];
        let cfg = RunConfig::load(Some(&base), &sets).unwrap();
        run(&cfg, EvalPolicy::Sampled, 50, 200).unwrap()
    }

    /// Learns: some target reaches 0.5 success (sampled) by the end of its stage. Keeps: every target
    /// that did is, at the end of the run, within 0.2 of it. Seeds 1 and 2 (the shipped config's
    /// and the next), side by side on two threads. Over seeds 1–20 of this run with the shipped
    /// config, AlarmClock lost 0.060 ± 0.059, at most 0.16 (README, "Table I with memory").
    #[test]
    fn opr_through_the_core_in_one_process_learns_targets_and_keeps_them() {
        let t0 = std::time::Instant::now();
        let runs: Vec<SerialOutcome> = std::thread::scope(|s| [1, 2].map(|seed| s.spawn(move || two_targets(seed))).map(|h| h.join().unwrap()).into());
        for (seed, r) in [1, 2].iter().zip(&runs) {
            eprintln!("seed {seed}: {:?}, {} off-policy updates, {:?}", r.evals, r.off_policy_updates, t0.elapsed());
            assert_eq!(r.evals.len(), 2, "seed {seed}: {r:?}");
            assert!(r.off_policy_updates > 0, "seed {seed}: {r:?}");
            let at_stage_end: Vec<(u32, f64)> = r.evals.iter().map(|e| *e.success.last().unwrap()).collect();
            assert!(at_stage_end.iter().any(|&(_, s)| s >= 0.5), "seed {seed}: no target learned: {r:?}");
            let last = &r.evals.last().unwrap().success;
            for &(target, learned) in at_stage_end.iter().filter(|(_, s)| *s >= 0.5) {
                let now = last.iter().find(|(t, _)| *t == target).unwrap().1;
                assert!(now >= learned - 0.2, "seed {seed}: target {target} forgotten: {learned} → {now}");
            }
        }
    }
}
