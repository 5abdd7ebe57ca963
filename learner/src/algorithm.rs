//! One learning algorithm behind one trait. The learner core ([`crate::learner::Learner`]) owns
//! the network, the curriculum, EWC, the counters and the random stream, and asks its algorithm
//! for updates; an algorithm owns its optimiser and whatever else it needs between updates (the
//! trust region's average network, a target network, …) and saves that into the core's
//! checkpoints. Adding an algorithm is one file implementing [`Algorithm`]; the loop is untouched.

use crate::a2c::{Adam, RolloutBatch, UpdateStats};
use crate::acer::{AcerStats, StoredEpisodeBatch};
use crate::checkpoint::{CheckpointMeta, CheckpointTensors};
use crate::error::LearnerError;
use crate::net::Model;
use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// What an algorithm that learns from replayed transitions asks of the replay per update.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TransitionPlan {
    /// Windows of consecutive transitions per gradient step.
    pub windows: u32,
    /// Transitions per window (n-step Q-learning's n; 1: single transitions).
    pub window: u32,
    /// Gradient steps this update.
    pub steps: u32,
}

/// Which algorithm a run trains with (`learner.algorithm`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AlgorithmKind {
    /// On-policy advantage actor-critic (A3C's update, synchronous), nothing replayed.
    A2c,
    /// A2C on fresh rollouts plus ACER (Retrace, CLEAR's cloning terms, optional trust region) on
    /// replayed episodes: OPR's learner.
    #[default]
    Acer,
    /// Proximal policy optimisation: the clipped surrogate over epochs of minibatches, GAE
    /// (`learner.ppo`), nothing replayed.
    Ppo,
    /// Q-learning on transitions the replay server keeps (`replay.transitions`), ε-greedy actors
    /// (`learner.dqn`).
    Dqn,
    /// A2C's losses stepped by K-FAC's natural gradient with a KL-limited step (`learner.acktr`).
    Acktr,
}

impl AlgorithmKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::A2c => "a2c",
            Self::Acer => "acer",
            Self::Ppo => "ppo",
            Self::Dqn => "dqn",
            Self::Acktr => "acktr",
        }
    }

    /// Whether it learns from replayed episodes (a curriculum method that replays needs one that does).
    pub fn replays(self) -> bool {
        self == Self::Acer
    }
}

/// Checks a loss before the step it would drive (the core's non-finite guard): an error stops the
/// update before that step (an algorithm of several steps per update may have taken earlier ones;
/// the core then publishes and checkpoints nothing more).
pub type LossGuard<'a> = dyn Fn(&str, f32) -> Result<(), LearnerError> + 'a;

/// EWC's penalty at the current weights, checked finite (None: no EWC or no anchor yet). A
/// function, not a value: an algorithm that steps several times per update takes it at each step.
pub type Penalty<'a> = dyn Fn() -> Result<Option<Tensor>, LearnerError> + 'a;

pub trait Algorithm: Send {
    fn kind(&self) -> AlgorithmKind;

    /// One update on a batch of fresh rollouts; `penalty` (EWC's) is added to the loss of each step.
    fn on_policy(&mut self, model: &Model, batch: &RolloutBatch, penalty: &Penalty, guard: &LossGuard) -> Result<UpdateStats, LearnerError>;

    /// One update on replayed episodes (an algorithm that does not replay refuses).
    fn off_policy(&mut self, _model: &Model, _episodes: &[StoredEpisodeBatch], _guard: &LossGuard) -> Result<AcerStats, LearnerError> {
        Err(LearnerError::Usage(format!("{} does not learn from replayed episodes", self.kind().name())))
    }

    /// Where it learns from replayed transitions instead of fresh rollouts (DQN): what it asks of
    /// the replay for an update that received `fresh` env steps while the replay holds `stored()`
    /// transitions (no gradient steps while it fills; asked only by an algorithm that replays).
    /// None: it learns from rollouts.
    fn transition_plan(&self, _fresh: usize, _stored: &mut dyn FnMut() -> u64) -> Option<TransitionPlan> {
        None
    }

    /// One gradient step on replayed transitions (a batch of rollouts of `window` steps each: for
    /// single transitions rows s and s′).
    fn transition_update(&mut self, _model: &Model, _batch: &RolloutBatch, _penalty: &Penalty, _guard: &LossGuard) -> Result<UpdateStats, LearnerError> {
        Err(LearnerError::Usage(format!("{} does not learn from replayed transitions", self.kind().name())))
    }

    /// How the actors choose actions after `env_steps` (sent with every snapshot).
    fn behaviour(&self, _env_steps: u64) -> opr_proto::params::Behaviour {
        opr_proto::params::Behaviour::SamplePolicy
    }

    /// Multiplies its configured learning rate by `factor` from the next step on (the core's
    /// `learner.lr_schedule`; the factor follows from the counters, so it is not checkpointed).
    fn set_lr_factor(&mut self, factor: f64);

    /// While `on`, its on-policy updates train the critic alone (the curriculum's critic warm-up at
    /// a target switch). Only A2C and ACER do; the config refuses a warm-up with the others.
    fn set_critic_only(&mut self, _on: bool) {}

    /// The optimiser (its moments are part of every checkpoint).
    fn optimiser(&self) -> &Adam;

    /// ACER's trust-region average network, where there is one.
    fn average(&self) -> Option<&Model> {
        None
    }

    /// Adds its state beyond the network's weights to a checkpoint being written.
    fn save(&self, tensors: &mut HashMap<String, Tensor>, meta: &mut CheckpointMeta);

    /// Restores that state from a checkpoint; `model` already holds the checkpoint's weights.
    fn load(&mut self, tensors: &CheckpointTensors, meta: &CheckpointMeta, model: &Model) -> Result<(), LearnerError>;
}

/// A fresh algorithm of `kind` for `model`.
pub fn make(kind: AlgorithmKind, model: &Model, config: &crate::config::LearnerConfig, seed: u64) -> Result<Box<dyn Algorithm>, LearnerError> {
    let a2c = crate::a2c::A2c::new(model, config.a2c)?;
    Ok(match kind {
        AlgorithmKind::A2c => Box::new(a2c),
        AlgorithmKind::Acer => Box::new(crate::acer::Acer::new(a2c, config.curriculum.acer, model.net.config, seed)?),
        AlgorithmKind::Ppo => {
            let mut a2c = a2c;
            if config.ppo.lr > 0.0 {
                (a2c.config.lr, a2c.opt.lr) = (config.ppo.lr, config.ppo.lr);
            }
            Box::new(crate::ppo::Ppo::new(a2c, config.ppo, seed))
        }
        AlgorithmKind::Dqn => Box::new(crate::dqn::Dqn::new(a2c, config.dqn, model, config.env_step_budget(), seed)?),
        AlgorithmKind::Acktr => Box::new(crate::acktr::Acktr::new(a2c, config.acktr, model)?),
    })
}

/// `set_lr_factor` and `optimiser` for an algorithm that trains through the Adam of its `a2c`
/// field (ACER, PPO, DQN): the one place that delegation is written.
macro_rules! optimiser_of_its_a2c {
    () => {
        fn set_lr_factor(&mut self, factor: f64) {
            self.a2c.set_lr_factor(factor);
        }

        fn optimiser(&self) -> &$crate::a2c::Adam {
            &self.a2c.opt
        }
    };
}
pub(crate) use optimiser_of_its_a2c;
