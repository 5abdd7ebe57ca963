//! The learner's core (DESIGN.md §7): network, optimiser, the trust region's average network, EWC,
//! the curriculum position, the episode window and the counters — everything an update depends on,
//! and no bus. The process shell ([`crate::worker`]) moves messages between the bus and this core;
//! tests drive it directly with an in-memory [`ReplaySource`].
//!
//! Random state: each on-policy update draws its Poisson count of off-policy updates, the replay
//! sample seeds and EWC's action samples from a generator seeded by (run seed, update number). The
//! update counter is in every checkpoint, so a resumed run continues the same stream exactly with
//! no generator to serialise (rand's `StdRng` has no stable serialised form).

use crate::a2c::{Adam, RolloutBatch, UpdateStats};
use crate::algorithm::{Algorithm, TransitionPlan};
use crate::acer::{AcerStats, StoredEpisodeBatch};
use crate::checkpoint::{self, CheckpointMeta, CheckpointTensors};
use crate::config::LearnerConfig;
use crate::error::LearnerError;
use crate::ewc::Ewc;
use crate::metrics::EpisodeTracker;
use crate::net::{Model, NetConfig};
use crate::snapshot::SnapshotEntry;
use opr_proto::traj::TrajView;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Where off-policy updates get their episodes: the replay server in the process, a list in tests.
pub trait ReplaySource {
    /// Up to `count` stored episodes of the targets in `mask` (a bit per target id), drawn with
    /// `seed`; empty when there are none or the store does not answer.
    fn sample(&mut self, mask: u64, count: u32, seed: u64) -> Vec<StoredEpisodeBatch>;
    /// Episodes offered to the store's table of `target` so far (None: unknown).
    fn offered(&mut self, _target: u32) -> Option<u64> {
        None
    }
    /// Transitions the store holds now (None: unknown, or it does not answer).
    fn stored_transitions(&mut self) -> Option<u64> {
        None
    }
    /// `count` windows of `window` consecutive transitions of one agent, of the targets in `mask`,
    /// as rollouts of `window` steps (for single transitions rows s and s′); None when none are
    /// stored or the store does not answer.
    fn sample_transitions(&mut self, _mask: u64, _count: u32, _window: u32, _seed: u64) -> Option<RolloutBatch> {
        None
    }
}

/// EWC's penalty at `model`'s current weights, checked finite, as the function an algorithm calls
/// before each of its steps.
fn ewc_penalty<'a>(ewc: &'a Option<Ewc>, model: &'a Model, lr: f64, update: u64) -> impl Fn() -> Result<Option<candle_core::Tensor>, LearnerError> + 'a {
    move || {
        let Some(p) = ewc.as_ref().map(|e| e.penalty(model)).transpose()?.flatten() else { return Ok(None) };
        check_finite(lr, "EWC penalty", p.to_scalar::<f32>()?, update)?;
        Ok(Some(p))
    }
}

/// Where the learner is in the current target's stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StagePhase {
    #[default]
    Training,
    /// The target's budget is spent (EWC has consolidated it); the actors run the trained policy
    /// until the replay server has been offered `collect_episodes` more of it than `offered0`.
    Collecting { offered0: u64 },
    /// The curriculum's last stage is done.
    Finished,
}

/// Counters and the curriculum position (checkpointed).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub policy_version: u64,
    pub env_steps: u64,
    pub updates: u64,
    #[serde(default)]
    pub off_policy_updates: u64,
    #[serde(default)]
    pub stage: usize,
    /// On-policy env steps of the current stage.
    #[serde(default)]
    pub stage_steps: u64,
    #[serde(default)]
    pub phase: StagePhase,
    /// Σ over updates of the batch's mean policy lag, and the number of updates summed.
    #[serde(default)]
    pub lag_sum: f64,
    #[serde(default)]
    pub lag_n: u64,
    /// Per host (index in `cluster.hosts`): Σ policy lag over its rollouts, and their number. A list,
    /// not a map: the checkpoint is JSON, whose object keys are strings.
    #[serde(default)]
    pub lag_by_host: Vec<(u32, f64, u64)>,
}

impl Progress {
    pub fn mean_policy_lag(&self) -> f64 {
        if self.lag_n > 0 {
            self.lag_sum / self.lag_n as f64
        } else {
            0.0
        }
    }

    /// Mean policy lag (updates) of each host's rollouts: the network's share of staleness shows
    /// as the difference between hosts.
    pub fn policy_lag_by_host(&self) -> std::collections::BTreeMap<u32, f64> {
        self.lag_by_host.iter().map(|&(h, sum, n)| (h, sum / n.max(1) as f64)).collect()
    }
}

/// Where a stage's budget or its collection leads (the core turns it into [`Event`]s).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum StageEnd {
    /// Collect episodes of `target` with the trained policy, then call [`Learner::end_of_stage`].
    Collect { target: u32 },
    /// Train the target of the next stage.
    Train { stage: usize, target: u32 },
    /// The curriculum is done.
    Done,
}

/// What the process shell must do after an update or a stage's end, in the order given: the
/// core decides, the shell only moves it onto the bus or the disk.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// Publish these weights (all finite), with the policy version and how actors act.
    Params { version: u64, behaviour: opr_proto::params::Behaviour, weights: Vec<f32> },
    /// Tell the actors to train on or collect `target` of curriculum stage `stage`; `store`: send
    /// finished episodes to the replay server.
    Control { phase: opr_proto::control::Phase, stage: usize, target: u32, store: bool },
    /// Write this snapshot of the current weights.
    Snapshot(SnapshotEntry),
    /// Write a checkpoint now (every `checkpoint_every` updates).
    Checkpoint,
    /// The run is over, for this reason.
    Finished(Finish),
}

/// The result of one on-policy update (and the off-policy updates after it).
#[derive(Clone, Debug)]
pub struct UpdateOutcome {
    pub stats: UpdateStats,
    /// The last off-policy update's losses, if there was one.
    pub acer: Option<AcerStats>,
    pub off_policy_updates: u32,
    /// What the shell does now.
    pub events: Vec<Event>,
}

impl UpdateOutcome {
    /// Whether this update ended a curriculum stage's training (the actors are told a new phase,
    /// or the curriculum is done).
    pub fn stage_ended(&self) -> bool {
        self.events.iter().any(|e| matches!(e, Event::Control { .. } | Event::Finished(Finish::CurriculumDone { .. })))
    }
}

/// Why the run is over (its `Display` is `summary.json`'s `stop_reason`).
#[derive(Clone, Debug, PartialEq)]
pub enum Finish {
    /// The mean return of the last `window` episodes reached `learner.solve_return`.
    Solved { mean_return: f64, window: usize },
    /// `learner.max_env_steps` trained on.
    BudgetSpent { env_steps: u64 },
    /// The curriculum's last stage is done.
    CurriculumDone { targets: usize },
}

impl Finish {
    pub fn solved(&self) -> bool {
        matches!(self, Self::Solved { .. })
    }
}

impl std::fmt::Display for Finish {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Solved { mean_return, window } => write!(f, "solved: mean return {mean_return:.1} over the last {window} episodes"),
            Self::BudgetSpent { env_steps } => write!(f, "step budget of {env_steps} env steps spent"),
            Self::CurriculumDone { targets } => write!(f, "curriculum of {targets} targets done"),
        }
    }
}

pub struct Learner {
    net: NetConfig,
    config: LearnerConfig,
    seed: u64,
    order: Vec<u32>,
    model: Model,
    algorithm: Box<dyn Algorithm>,
    ewc: Option<Ewc>,
    tracker: EpisodeTracker,
    progress: Progress,
}

/// A non-finite loss or weight fails the update, naming what and the key most likely to blame.
fn check_finite(lr: f64, what: &str, value: f32, update: u64) -> Result<(), LearnerError> {
    if value.is_finite() {
        return Ok(());
    }
    Err(LearnerError::NonFinite(format!("non-finite {what} ({value}) at update {update}: not published or checkpointed; lower learner.a2c.lr (now {lr}) or check the config")))
}

const RNG_SALT: u64 = 0x01ea_24e2;

fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

impl Learner {
    /// A fresh learner (weights from `seed`). Refuses a config [`LearnerConfig::validate`] refuses
    /// and an unresolved `rollouts_per_update` of 0.
    pub fn new(net: NetConfig, config: LearnerConfig, seed: u64) -> Result<Self, LearnerError> {
        config.validate().map_err(|e| LearnerError::Config(e.to_string()))?;
        if config.rollouts_per_update == 0 {
            return Err(LearnerError::Config("key `learner.rollouts_per_update`: 0 (= run.agents) must be resolved to the agent count by the launcher".into()));
        }
        let cur = &config.curriculum;
        let order = if cur.enabled() { cur.targets.clone() } else { vec![0] };
        let model = Model::new(net, seed)?;
        // Same seed, same weights: an average network starts at the network.
        let algorithm = crate::algorithm::make(config.algorithm, &model, &config, seed)?;
        let ewc = cur.method.ewc_online().map(|online| Ewc::new(cur.ewc_lambda, online.then_some(cur.ewc_gamma)));
        let tracker = EpisodeTracker::new(config.solve_window.max(1));
        Ok(Self { net, config, seed, order, model, algorithm, ewc, tracker, progress: Progress::default() })
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.config
    }
    pub fn net(&self) -> &NetConfig {
        &self.net
    }
    pub fn model(&self) -> &Model {
        &self.model
    }
    pub fn algorithm(&self) -> &dyn Algorithm {
        self.algorithm.as_ref()
    }
    pub fn adam(&self) -> &Adam {
        self.algorithm.optimiser()
    }
    pub fn average(&self) -> Option<&Model> {
        self.algorithm.average()
    }
    pub fn ewc_anchors(&self) -> usize {
        self.ewc.as_ref().map_or(0, Ewc::anchors)
    }
    pub fn progress(&self) -> &Progress {
        &self.progress
    }
    pub fn tracker(&self) -> &EpisodeTracker {
        &self.tracker
    }

    /// A process resumed from its checkpoint lost the chunks trained on after it: the episodes
    /// then in progress are not counted (their returns would lack those chunks).
    pub fn lost_chunks_since_checkpoint(&mut self) {
        self.tracker = std::mem::replace(&mut self.tracker, EpisodeTracker::new(1)).resumed();
    }
    /// Target ids in training order (`[0]` without a curriculum).
    pub fn order(&self) -> &[u32] {
        &self.order
    }
    /// How the actors choose actions now (the algorithm's, e.g. DQN's current ε).
    pub fn behaviour(&self) -> opr_proto::params::Behaviour {
        self.algorithm.behaviour(self.progress.env_steps)
    }
    /// The target of the current stage.
    pub fn target(&self) -> u32 {
        self.order[self.progress.stage]
    }
    pub fn training(&self) -> bool {
        self.progress.phase == StagePhase::Training
    }
    fn curriculum(&self) -> bool {
        self.config.curriculum.enabled()
    }
    /// Stages finished (trained, collected, snapshotted).
    pub fn stages_done(&self) -> usize {
        self.progress.stage + (self.progress.phase == StagePhase::Finished) as usize
    }

    /// EWC's penalty at the current weights (None: no EWC or no anchor yet).
    pub fn ewc_penalty(&self) -> Result<Option<f32>, LearnerError> {
        let Some(ewc) = &self.ewc else { return Ok(None) };
        Ok(ewc.penalty(&self.model)?.map(|p| p.to_scalar::<f32>()).transpose()?)
    }

    /// Whether a chunk of `target` is trained on now (chunks of a finished target still in flight
    /// at the switch, or sent while collecting, are not).
    pub fn accepts(&self, target: u32) -> bool {
        self.training() && target == self.target()
    }

    /// Follows the episodes of a chunk that [`Learner::accepts`] (for the solve condition and metrics).
    pub fn observe_episodes(&mut self, view: &TrajView) {
        self.tracker.observe(view);
    }

    /// One on-policy update on `batch`, then k ~ Poisson(r) off-policy updates on episodes from
    /// `replay`; at the end of the stage's budget EWC consolidates and the stage moves on (or
    /// collects). A non-finite loss or weight fails with [`LearnerError::NonFinite`] before the
    /// counters move.
    pub fn on_policy_update(&mut self, batch: &RolloutBatch, replay: &mut dyn ReplaySource) -> Result<UpdateOutcome, LearnerError> {
        if !self.training() {
            return Err(LearnerError::Usage(format!("on_policy_update while {:?}", self.progress.phase)));
        }
        if batch.samples() == 0 {
            return Err(LearnerError::Usage("on_policy_update on an empty batch".into()));
        }
        let update = self.progress.updates + 1;
        let mut rng = StdRng::seed_from_u64(splitmix64(self.seed ^ RNG_SALT) ^ splitmix64(update));
        self.algorithm.set_lr_factor(self.lr_factor());
        // A store that cannot say how full it is: the env steps trained on stand in.
        let env_steps = self.progress.env_steps;
        let plan = self.algorithm.transition_plan(batch.samples(), &mut || replay.stored_transitions().unwrap_or(env_steps));
        let stats = match plan {
            Some(plan) => self.transition_steps(plan, &mut rng, replay, update)?,
            None => self.on_policy_step(batch, update)?,
        };
        let (acer, off_policy_updates) = self.off_policy_steps(&mut rng, replay, update)?;
        let weights = self.model.flat_params()?;
        self.check_weights(&weights, update)?;
        let steps_before = self.progress.stage_steps;
        self.count(batch);
        let mut events = vec![Event::Params { version: self.progress.policy_version, behaviour: self.behaviour(), weights }];
        // The snapshot before the checkpoint: a kill between them resumes from a checkpoint
        // before the snapshot's point, which writes it again (a checkpoint past a point never
        // written would skip it for good).
        events.extend(self.snapshot_due(steps_before).map(Event::Snapshot));
        let every = self.config.checkpoint_every;
        if every > 0 && self.progress.updates % every == 0 {
            events.push(Event::Checkpoint);
        }
        if self.budget_spent() {
            let end = self.finish_training(batch, &mut rng, replay)?;
            events.extend(self.stage_events(end));
        } else if let Some(f) = self.finished() {
            events.push(Event::Finished(f));
        }
        Ok(UpdateOutcome { stats, acer, off_policy_updates, events })
    }

    /// After the collection of a trained target: on to the next stage, or done (the events say).
    pub fn end_of_stage(&mut self) -> Result<Vec<Event>, LearnerError> {
        match self.progress.phase {
            StagePhase::Collecting { .. } => {
                let end = self.advance();
                Ok(self.stage_events(end))
            }
            other => Err(LearnerError::Usage(format!("end_of_stage while {other:?}"))),
        }
    }

    /// What the shell does before the first update of a fresh or resumed run: publish the weights
    /// and send the actors to the phase the core is in (or say the run is over).
    pub fn start_events(&self) -> Result<Vec<Event>, LearnerError> {
        use opr_proto::control::Phase;
        let p = &self.progress;
        let mut events = vec![Event::Params { version: p.policy_version, behaviour: self.behaviour(), weights: self.model.flat_params()? }];
        let (stage, target) = (p.stage, self.target());
        match p.phase {
            StagePhase::Training => events.push(Event::Control { phase: Phase::Train, stage, target, store: self.stores_in_training() }),
            StagePhase::Collecting { .. } => events.push(Event::Control { phase: Phase::Collect, stage, target, store: true }),
            StagePhase::Finished => {}
        }
        events.extend(self.finished().map(Event::Finished));
        Ok(events)
    }

    /// Whether actors send finished episodes to the replay server while training.
    fn stores_in_training(&self) -> bool {
        let cur = &self.config.curriculum;
        !cur.enabled() || cur.method.stores_during_training(cur.online)
    }

    /// What the actors are told when a stage's training or collection ends.
    fn stage_events(&self, end: StageEnd) -> Vec<Event> {
        use opr_proto::control::Phase;
        let stage = self.progress.stage;
        match end {
            StageEnd::Collect { target } => vec![Event::Control { phase: Phase::Collect, stage, target, store: true }],
            StageEnd::Train { stage, target } => vec![Event::Control { phase: Phase::Train, stage, target, store: self.stores_in_training() }],
            StageEnd::Done => self.finished().map(Event::Finished).into_iter().collect(),
        }
    }

    /// The stop condition: the curriculum's last stage done, or (without a curriculum) solved or
    /// the step budget spent.
    pub fn finished(&self) -> Option<Finish> {
        if self.curriculum() {
            let done = self.progress.phase == StagePhase::Finished;
            return done.then(|| Finish::CurriculumDone { targets: self.order.len() });
        }
        let cfg = &self.config;
        let (mean_return, _, _) = self.tracker.means();
        if reaches_solve_return(cfg.solve_return, self.tracker.full(), mean_return) {
            return Some(Finish::Solved { mean_return, window: cfg.solve_window });
        }
        (self.progress.env_steps >= cfg.max_env_steps).then(|| Finish::BudgetSpent { env_steps: cfg.max_env_steps })
    }

    /// `learner.lr_schedule`'s factor now: over the step budget, or the stage's in a curriculum.
    fn lr_factor(&self) -> f64 {
        let (done, total) = self.schedule_position();
        self.config.lr_schedule.factor(done, total)
    }

    /// The factor of the updates on replayed episodes now.
    fn replay_lr_factor(&self) -> f64 {
        let (done, total) = self.schedule_position();
        self.config.lr_schedule.replay_factor(done, total)
    }

    /// (env steps done, budget) that the schedule runs over.
    fn schedule_position(&self) -> (u64, u64) {
        let (cfg, p) = (&self.config, &self.progress);
        if self.curriculum() { (p.stage_steps, cfg.curriculum.steps_per_target) } else { (p.env_steps, cfg.max_env_steps) }
    }

    fn on_policy_step(&mut self, batch: &RolloutBatch, update: u64) -> Result<UpdateStats, LearnerError> {
        self.algorithm.set_critic_only(self.critic_warming_up());
        let (lr, ewc, model) = (self.config.a2c.lr, &self.ewc, &self.model);
        let penalty = ewc_penalty(ewc, model, lr, update);
        let guard = |what: &str, value: f32| check_finite(lr, what, value, update);
        self.algorithm.on_policy(model, batch, &penalty, &guard)
    }

    /// Whether this stage's on-policy updates still train the critic alone
    /// (`learner.curriculum.critic_warmup_steps`; the first stage's critic has no earlier target's
    /// returns to unlearn).
    fn critic_warming_up(&self) -> bool {
        let p = &self.progress;
        self.curriculum() && p.stage > 0 && p.stage_steps < self.config.curriculum.critic_warmup_steps
    }

    /// The plan's gradient steps on its windows of replayed transitions each, of the current target
    /// (the last step's statistics; zeros while the replay fills or has nothing yet).
    fn transition_steps(&mut self, plan: TransitionPlan, rng: &mut StdRng, replay: &mut dyn ReplaySource, update: u64) -> Result<UpdateStats, LearnerError> {
        let mut last = UpdateStats::default();
        let (lr, ewc, model) = (self.config.a2c.lr, &self.ewc, &self.model);
        let penalty = ewc_penalty(ewc, model, lr, update);
        let guard = |what: &str, value: f32| check_finite(lr, what, value, update);
        let mask = 1u64 << self.order[self.progress.stage];
        for _ in 0..plan.steps {
            let Some(batch) = replay.sample_transitions(mask, plan.windows, plan.window, rng.random()) else { break };
            last = self.algorithm.transition_update(model, &batch, &penalty, &guard)?;
        }
        Ok(last)
    }

    /// OPR's off-policy half on episodes of the targets the method replays. Without a curriculum
    /// the order is `[0]`: `gdm` and `fifo` replay that one target's stored episodes (ACER as a
    /// single-task algorithm), the other methods nothing.
    fn off_policy_steps(&mut self, rng: &mut StdRng, replay: &mut dyn ReplaySource, update: u64) -> Result<(Option<AcerStats>, u32), LearnerError> {
        let cur = &self.config.curriculum;
        let mask = cur.method.replay_mask(&self.order, self.progress.stage);
        let (mut last, mut done) = (None, 0u32);
        if mask == 0 {
            return Ok((last, done));
        }
        self.algorithm.set_lr_factor(self.replay_lr_factor());
        for _ in 0..crate::acer::poisson(rng, cur.replay_ratio) {
            let eps = replay.sample(mask, cur.replay_batch, rng.random());
            if eps.is_empty() {
                break;
            }
            let lr = self.config.a2c.lr;
            let guard = |what: &str, value: f32| check_finite(lr, what, value, update);
            let stats = self.algorithm.off_policy(&self.model, &eps, &guard)?;
            self.progress.off_policy_updates += 1;
            (last, done) = (Some(stats), done + 1);
        }
        Ok((last, done))
    }

    fn check_finite(&self, what: &str, value: f32, update: u64) -> Result<(), LearnerError> {
        check_finite(self.config.a2c.lr, what, value, update)
    }

    fn check_weights(&self, weights: &[f32], update: u64) -> Result<(), LearnerError> {
        let Some(i) = weights.iter().position(|w| !w.is_finite()) else { return Ok(()) };
        let mut at = 0;
        let name = self.model.sorted_vars().into_iter().find(|(_, v)| {
            at += v.elem_count();
            i < at
        });
        let name = name.map_or_else(String::new, |(n, _)| n);
        self.check_finite(&format!("weights (`{name}`)"), weights[i], update)
    }

    fn count(&mut self, batch: &RolloutBatch) {
        let p = &mut self.progress;
        let mut lag = 0.0;
        for (&v, &host) in batch.policy_versions.iter().zip(&batch.hosts) {
            let l = (p.policy_version - v.min(p.policy_version)) as f64;
            lag += l;
            match p.lag_by_host.iter_mut().find(|e| e.0 == host) {
                Some(e) => (e.1, e.2) = (e.1 + l, e.2 + 1),
                None => p.lag_by_host.push((host, l, 1)),
            }
        }
        p.lag_sum += lag / batch.rollouts as f64;
        p.lag_n += 1;
        let n = batch.samples() as u64;
        p.env_steps += n;
        p.stage_steps += n;
        p.updates += 1;
        p.policy_version += 1;
    }

    /// Snapshot point k of K falls at k/K of the stage's budget (K: `snapshots_per_target`).
    fn snapshot_point(&self, stage_steps: u64) -> u32 {
        let cur = &self.config.curriculum;
        (stage_steps.min(cur.steps_per_target) as u128 * cur.snapshots_per_target as u128 / cur.steps_per_target.max(1) as u128) as u32
    }

    fn snapshot_due(&self, steps_before: u64) -> Option<SnapshotEntry> {
        if !self.curriculum() {
            return None;
        }
        let (p, point) = (&self.progress, self.snapshot_point(self.progress.stage_steps));
        (point > self.snapshot_point(steps_before)).then(|| SnapshotEntry {
            stage: p.stage,
            target: self.target(),
            point,
            env_steps: p.env_steps,
            stage_steps: p.stage_steps,
            file: SnapshotEntry::file_name(p.stage, point),
        })
    }

    fn budget_spent(&self) -> bool {
        self.curriculum() && self.progress.stage_steps >= self.config.curriculum.steps_per_target
    }

    /// The target's budget is spent: consolidate (EWC), then collect or move on.
    fn finish_training(&mut self, batch: &RolloutBatch, rng: &mut StdRng, replay: &mut dyn ReplaySource) -> Result<StageEnd, LearnerError> {
        self.consolidate(batch, rng)?;
        let cur = &self.config.curriculum;
        if !cur.method.collects(cur.online) {
            return Ok(self.advance());
        }
        let target = self.target();
        let offered0 = replay.offered(target).unwrap_or(0);
        self.progress.phase = StagePhase::Collecting { offered0 };
        Ok(StageEnd::Collect { target })
    }

    /// EWC's anchor of the finished target, on `ewc_states` states of its last batch.
    fn consolidate(&mut self, batch: &RolloutBatch, rng: &mut StdRng) -> Result<(), LearnerError> {
        let target = self.target();
        let Some(ewc) = self.ewc.as_mut() else { return Ok(()) };
        let o = self.net.obs_len;
        let rows = batch.obs.len() / o;
        let take = self.config.curriculum.ewc_states.clamp(1, rows.max(1));
        let obs: Vec<f32> = (0..take).map(|k| k * rows / take).flat_map(|r| batch.obs[r * o..(r + 1) * o].iter().copied()).collect();
        let mean_f = ewc.consolidate(&self.model, &obs, &vec![target; take], rng)?;
        tracing::info!("EWC: Fisher of target {target} on {take} states, mean {mean_f:.3e}");
        Ok(())
    }

    fn advance(&mut self) -> StageEnd {
        let p = &mut self.progress;
        if p.stage + 1 >= self.order.len() {
            p.phase = StagePhase::Finished;
            return StageEnd::Done;
        }
        p.stage += 1;
        p.stage_steps = 0;
        p.phase = StagePhase::Training;
        self.tracker.reset_window();
        StageEnd::Train { stage: p.stage, target: self.order[p.stage] }
    }

    fn var_names(&self) -> Vec<String> {
        self.model.sorted_vars().into_iter().map(|(n, _)| n).collect()
    }

    /// Writes everything that influences later updates and counters (see [`crate::checkpoint`]);
    /// `wall_s`: the run's training time so far.
    pub fn save_checkpoint(&self, run_dir: &Path, wall_s: f64) -> Result<(), LearnerError> {
        let mut tensors = std::collections::HashMap::new();
        if let Some(ewc) = &self.ewc {
            tensors.extend(ewc.to_tensors(&self.var_names()));
        }
        let mut meta = CheckpointMeta {
            tensors: String::new(),
            progress: self.progress.clone(),
            episodes: self.tracker.episodes,
            adam_t: 0,
            target: self.target(),
            arch_hash: self.net.arch_hash(),
            wall_s,
            average: false,
            ewc_anchors: self.ewc_anchors(),
            tracker: Some(self.tracker.clone()),
            algorithm: self.algorithm.kind().name().into(),
            entropy_extra: 0.0,
            action_floor_extra: 0.0,
        };
        self.algorithm.save(&mut tensors, &mut meta);
        Ok(checkpoint::save(run_dir, &tensors, meta)?)
    }

    /// Continues from `run_dir`'s checkpoint (None: there is none; nothing changes). A learner
    /// built with the same net, config and seed then updates exactly as the one that wrote it.
    pub fn load_checkpoint(&mut self, run_dir: &Path) -> Result<Option<CheckpointMeta>, LearnerError> {
        let Some((meta, tensors)) = checkpoint::read(run_dir, &self.net, &self.model.device)? else { return Ok(None) };
        if meta.progress.stage >= self.order.len() {
            let what = format!("stage {}, but the curriculum has {} targets", meta.progress.stage, self.order.len());
            return Err(checkpoint::CheckpointError::Mismatch { path: run_dir.join("checkpoint.json"), what }.into());
        }
        let ours = self.algorithm.kind().name();
        if !meta.algorithm.is_empty() && meta.algorithm != ours {
            let what = format!("a checkpoint of learner.algorithm {:?}, and this run's is {ours:?}: resume with the algorithm that wrote it, or start the run afresh", meta.algorithm);
            return Err(checkpoint::CheckpointError::Mismatch { path: run_dir.join("checkpoint.json"), what }.into());
        }
        let ewc = self.loaded_ewc(&tensors, &meta)?;
        self.algorithm.load(&tensors, &meta, &self.model)?;
        self.ewc = ewc;
        self.progress = meta.progress.clone();
        let window = self.config.solve_window.max(1);
        self.tracker = match &meta.tracker {
            Some(t) => t.clone().with_window(window),
            None => {
                let mut fresh = EpisodeTracker::new(window);
                fresh.episodes = meta.episodes;
                fresh
            }
        };
        if meta.target != self.target() {
            tracing::warn!("the checkpoint trained target {} at stage {}; this config's stage {} is target {}", meta.target, meta.progress.stage, meta.progress.stage, self.target());
        }
        Ok(Some(meta))
    }

    /// Consolidations behind a checkpoint at `p`: one per stage whose budget was spent.
    fn anchors_needed(&self, p: &Progress) -> usize {
        let consolidated = if self.curriculum() { p.stage + (p.phase != StagePhase::Training) as usize } else { 0 };
        match self.ewc.as_ref().and_then(|e| e.online_gamma) {
            Some(_) => consolidated.min(1),
            None => consolidated,
        }
    }

    fn loaded_ewc(&self, tensors: &CheckpointTensors, meta: &CheckpointMeta) -> Result<Option<Ewc>, LearnerError> {
        let Some(fresh) = &self.ewc else { return Ok(None) };
        let need = self.anchors_needed(&meta.progress);
        if meta.ewc_anchors != need {
            let method = self.config.curriculum.method.name();
            return Err(tensors
                .mismatch(format!(
                    "{} EWC anchors, but method {method} at stage {} ({:?}) needs {need}: the checkpoint was written by an older learner or with another method, and resuming would restart the penalty; start the run afresh or resume with the method that wrote it",
                    meta.ewc_anchors, meta.progress.stage, meta.progress.phase
                ))
                .into());
        }
        let mut ewc = Ewc::new(fresh.lambda, fresh.online_gamma);
        let dims: std::collections::HashMap<String, Vec<usize>> = self.model.sorted_vars().into_iter().map(|(n, v)| (n, v.dims().to_vec())).collect();
        ewc.load_tensors(need, &self.var_names(), |key, var| tensors.get(key, &dims[var]))?;
        Ok(Some(ewc))
    }
}

/// `learner.solve_return` reached over a full window. 0 means never; any other value, negative
/// ones included (pointgoal's and objnav's returns can be), is a threshold.
fn reaches_solve_return(threshold: f64, window_full: bool, mean_return: f64) -> bool {
    threshold != 0.0 && window_full && mean_return >= threshold
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::curriculum::{CurriculumConfig, Method};

    #[test]
    fn a_negative_solve_return_is_a_threshold_and_only_zero_means_never() {
        assert!(reaches_solve_return(-0.5, true, -0.4));
        assert!(!reaches_solve_return(-0.5, true, -0.6));
        assert!(!reaches_solve_return(-0.5, false, -0.4), "the window must be full");
        assert!(reaches_solve_return(475.0, true, 475.0));
        assert!(!reaches_solve_return(0.0, true, 1e9), "0 is never");
    }

    struct NoReplay;
    impl ReplaySource for NoReplay {
        fn sample(&mut self, _: u64, _: u32, _: u64) -> Vec<StoredEpisodeBatch> {
            Vec::new()
        }
    }

    /// 2 rollouts × 4 steps of target `target`.
    fn batch(target: u32) -> RolloutBatch {
        RolloutBatch {
            steps: 4,
            obs_len: 2,
            rollouts: 2,
            obs: (0..20).map(|i| (i as f32 * 0.3).sin()).collect(),
            targets: vec![target; 2],
            actions: vec![0, 1, 1, 0, 1, 1, 0, 0],
            rewards: vec![0.0, 0.5, -0.1, 1.0, 0.0, 0.0, 0.2, 0.3],
            flags: vec![0; 8],
            mu_taken: vec![0.5; 8],
            policy_versions: vec![0; 2],
            hosts: vec![0; 2],
            ..Default::default()
        }
    }

    fn learner(snapshots_per_target: u32) -> Learner {
        let curriculum = CurriculumConfig { targets: vec![1, 0], steps_per_target: 24, snapshots_per_target, method: Method::None, ..Default::default() };
        let config = LearnerConfig { rollouts_per_update: 2, curriculum, ..Default::default() };
        Learner::new(NetConfig::mlp(2, 2, 2, 4), config, 3).unwrap()
    }

    #[test]
    fn a_linear_schedule_lowers_the_rate_over_each_stage_and_starts_the_next_stage_at_full_rate() {
        let mut l = learner(1);
        l.config.lr_schedule = crate::config::LrSchedule::Linear;
        l.algorithm.set_lr_factor(1.0);
        let base = l.config.a2c.lr;
        let mut rates = Vec::new();
        for _ in 0..4 {
            l.on_policy_update(&batch(l.target()), &mut NoReplay).unwrap();
            rates.push(l.algorithm.optimiser().lr / base);
        }
        // 8 env steps per update of a 24-step stage: each update's rate from the steps before it.
        let want = [1.0, 2.0 / 3.0, 1.0 / 3.0, 1.0];
        assert!(rates.iter().zip(want).all(|(r, w)| (r - w).abs() < 1e-12), "{rates:?}");
        assert_eq!(l.progress().stage, 1);
    }

    /// OPR in its second stage, a third of it done: `linear` sets both kinds of update to 2/3 of
    /// the rate, `linear_on_policy` the on-policy one alone (the replayed ones run at the full
    /// rate, which the optimiser holds after them).
    #[test]
    fn linear_on_policy_anneals_the_on_policy_update_alone() {
        struct OneEpisode;
        impl ReplaySource for OneEpisode {
            fn sample(&mut self, mask: u64, count: u32, _: u64) -> Vec<StoredEpisodeBatch> {
                let episode = StoredEpisodeBatch { obs: vec![0.1, -0.2, 0.3, 0.0, -0.1, 0.2], target: mask.trailing_zeros(), actions: vec![0, 1], rewards: vec![0.0, 1.0], mu: vec![0.5; 4], q_stored: vec![0.0; 4], terminal: true };
                vec![episode; count as usize]
            }
        }
        use crate::config::LrSchedule;
        for (schedule, replayed_at) in [(LrSchedule::Linear, 2.0 / 3.0), (LrSchedule::LinearOnPolicy, 1.0)] {
            let curriculum = CurriculumConfig { targets: vec![1, 0], steps_per_target: 24, method: Method::Opr, replay_ratio: 8.0, ..Default::default() };
            let config = LearnerConfig { rollouts_per_update: 2, curriculum, algorithm: crate::algorithm::AlgorithmKind::Acer, lr_schedule: schedule, ..Default::default() };
            let mut l = Learner::new(NetConfig::mlp(2, 2, 2, 4), config, 3).unwrap();
            (l.progress.stage, l.progress.stage_steps) = (1, 8);
            let base = l.config.a2c.lr;
            assert!((l.lr_factor() - 2.0 / 3.0).abs() < 1e-12, "{schedule:?}");
            let out = l.on_policy_update(&batch(l.target()), &mut OneEpisode).unwrap();
            assert!(out.off_policy_updates > 0, "{schedule:?}: nothing replayed");
            assert!((l.algorithm.optimiser().lr / base - replayed_at).abs() < 1e-12, "{schedule:?}: replayed at {}", l.algorithm.optimiser().lr / base);
        }
    }

    /// `critic_warmup_steps = 10` of 24-step stages, 8 env steps an update: the first stage's
    /// updates all train the policy; the second stage's first two (0 and 8 steps in) train the
    /// critic alone, and its policy head does not move in them.
    #[test]
    fn the_critic_warms_up_alone_at_the_start_of_every_stage_after_the_first() {
        let mut l = learner(1);
        l.config.curriculum.critic_warmup_steps = 10;
        let policy_head = |l: &Learner| {
            let vars = l.model.sorted_vars();
            vars.iter().find(|(name, _)| name == "policy.weight").unwrap().1.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let mut moved = Vec::new();
        for _ in 0..6 {
            let (stage, before) = (l.progress().stage, policy_head(&l));
            l.on_policy_update(&batch(l.target()), &mut NoReplay).unwrap();
            moved.push((stage, before != policy_head(&l)));
        }
        assert_eq!(moved, [(0, true), (0, true), (0, true), (1, false), (1, false), (1, true)]);
    }

    #[test]
    fn snapshots_fall_at_fractions_of_the_budget_and_the_last_at_its_end() {
        let mut l = learner(4);
        let (mut points, mut last) = (Vec::new(), Vec::new());
        for _ in 0..3 {
            let out = l.on_policy_update(&batch(l.target()), &mut NoReplay).unwrap();
            let snapshot = out.events.iter().find_map(|e| if let Event::Snapshot(s) = e { Some(s.clone()) } else { None });
            points.push(snapshot.map(|s| (s.stage, s.target, s.point, s.stage_steps, s.file)));
            last = out.events;
        }
        // The third update's events, in order: its weights, the stage's last snapshot, then the
        // actors sent on to the next stage's target.
        assert!(matches!(&last[..], [Event::Params { version: 3, .. }, Event::Snapshot(_), Event::Control { phase: opr_proto::control::Phase::Train, stage: 1, target: 0, .. }]), "{last:?}");
        // Budget 24 in four points (6, 12, 18, 24) and 8 steps per update: the third update crosses two.
        assert_eq!(points[0], Some((0, 1, 1, 8, "stage-00-01.safetensors".to_string())));
        assert_eq!(points[1].as_ref().map(|p| p.2), Some(2));
        assert_eq!(points[2].as_ref().map(|p| (p.2, p.3)), Some((4, 24)));
        assert_eq!((l.progress().stage, l.target(), l.progress().stage_steps), (1, 0, 0), "method none moves on without collecting");
    }

    #[test]
    fn non_finite_weights_name_their_variable_and_update() {
        let l = learner(1);
        let mut w = l.model().flat_params().unwrap();
        let last = w.len() - 1;
        w[last] = f32::NAN;
        let msg = l.check_weights(&w, 7).unwrap_err().to_string();
        // The last variable in name order is the second torso layer's weight matrix.
        assert!(msg.starts_with("non-finite weights (`torso.fc2.weight`) (NaN) at update 7"), "{msg}");
        assert!(l.check_weights(&l.model().flat_params().unwrap(), 7).is_ok());
    }
}
