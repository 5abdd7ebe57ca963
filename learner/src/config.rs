//! The `[learner]` section of a run config and the range check of every numeric key in it.
//!
//! Messages name the key and a value that works (the default), e.g.
//! "key `learner.a2c.lr`: NaN is not a number; use e.g. 0.004".

use opr_proto::ConfigError;
use crate::a2c::A2cConfig;
use crate::algorithm::AlgorithmKind;
use crate::acktr::AcktrConfig;
use crate::dqn::DqnConfig;
use crate::ppo::PpoConfig;
use crate::acer::AcerConfig;
use crate::curriculum::CurriculumConfig;
use crate::net::{CriticTorso, HaseConfig, Memory};
use serde::{Deserialize, Serialize};

/// The `[learner]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Width of the network's torso layers.
    pub hidden: usize,
    /// What the network remembers between steps: `none` (two dense layers), `gru` (a GRU cell
    /// whose state travels with each chunk) or `hase` (HiNL's History-aware State Estimation,
    /// set by `[learner.hase]`); recurrent ones train with `a2c` and `acer` only.
    pub memory: Memory,
    /// HaSE's τ and temporal embedding (with `memory = "hase"`).
    pub hase: HaseConfig,
    /// What the Q head reads: `shared` (the policy's torso) or `separate` (two layers of its
    /// own, as Stable Baselines' MlpPolicy gives π and V; networks without memory only).
    pub critic_torso: CriticTorso,
    /// Agent-rollouts (of t_max steps) per gradient step: 32 = one rollout of each of A3C's 32 agents.
    /// 0 (the default) means `run.agents`: the launcher resolves it to the agent count before any
    /// process reads the config, so the learner never sees 0.
    pub rollouts_per_update: usize,
    /// Stop after this many environment steps have been trained on.
    pub max_env_steps: u64,
    /// Stop early once the mean return over the last `solve_window` episodes reaches this (0: never).
    pub solve_return: f64,
    pub solve_window: usize,
    /// Write a checkpoint every this many updates (and at stop); 0 = only at stop.
    pub checkpoint_every: u64,
    /// A metrics row after this many env steps at most (besides one a second), so a fast run's
    /// learning curve has points.
    pub metrics_every_steps: u64,
    /// The algorithm (`acer`: A2C on fresh rollouts plus ACER on replayed episodes, OPR's; `a2c`:
    /// on-policy only).
    pub algorithm: AlgorithmKind,
    /// On-policy update hyperparameters (PPO's learning rate, γ, value weight and clip too).
    pub a2c: A2cConfig,
    /// PPO's own (with `algorithm = "ppo"`).
    pub ppo: PpoConfig,
    /// DQN's own (with `algorithm = "dqn"`).
    pub dqn: DqnConfig,
    /// ACKTR's own (with `algorithm = "acktr"`).
    pub acktr: AcktrConfig,
    /// Targets one after another, and the method that keeps the earlier ones.
    pub curriculum: CurriculumConfig,
    /// How the learning rate changes over training: `constant`, or `linear` from the configured
    /// rate to 0 at the end of the step budget (of each target's stage in a curriculum), as
    /// OpenAI baselines' A2C, ACKTR and PPO anneal it: late updates then refine rather than jump;
    /// `linear_on_policy` anneals the on-policy update alone, replayed updates keep the full rate.
    pub lr_schedule: LrSchedule,
}

/// `learner.lr_schedule`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    #[default]
    Constant,
    Linear,
    /// The on-policy update's rate falls as `linear`'s; the updates on replayed episodes (OPR's,
    /// ACER's) keep the full rate. In a curriculum a stage's A3C then settles once its target is
    /// learned (at a constant rate a learned stage can come apart), while replay goes on repairing
    /// what the new target's updates did to the earlier ones (with `linear` it fades with them).
    #[serde(rename = "linear_on_policy")]
    LinearOnPolicy,
}

impl LrSchedule {
    /// The factor on the configured learning rate of an on-policy update after `done` of `total`
    /// env steps.
    pub fn factor(self, done: u64, total: u64) -> f64 {
        match self {
            Self::Constant => 1.0,
            Self::Linear | Self::LinearOnPolicy => 1.0 - done.min(total) as f64 / total.max(1) as f64,
        }
    }

    /// The factor of an update on replayed episodes at the same point.
    pub fn replay_factor(self, done: u64, total: u64) -> f64 {
        match self {
            Self::LinearOnPolicy => 1.0,
            other => other.factor(done, total),
        }
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self { hidden: 64, memory: Memory::None, hase: HaseConfig::default(), critic_torso: CriticTorso::Shared, rollouts_per_update: 0, max_env_steps: 3_000_000, solve_return: 475.0, solve_window: 20, checkpoint_every: 200, metrics_every_steps: 20_000, algorithm: AlgorithmKind::default(), a2c: A2cConfig::default(), ppo: PpoConfig::default(), dqn: DqnConfig::default(), acktr: AcktrConfig::default(), curriculum: Default::default(), lr_schedule: LrSchedule::Constant }
    }
}

/// Widest torso accepted: two hidden × hidden layers of 16384 are already 1 GiB of f32.
pub const MAX_HIDDEN: usize = 16_384;
/// Largest Adam learning rate accepted: a step of more than 1 per weight diverges on these networks.
pub const MAX_LR: f64 = 1.0;

impl LearnerConfig {
    /// The env steps the whole run trains on: every stage's budget in a curriculum, else
    /// `max_env_steps` (DQN's ε schedule spans a share of it).
    pub fn env_step_budget(&self) -> u64 {
        let cur = &self.curriculum;
        if cur.enabled() { cur.steps_per_target.saturating_mul(cur.targets.len() as u64) } else { self.max_env_steps }
    }

    /// Checks the range of every numeric key (curriculum targets only against the protocol's
    /// limit; [`LearnerConfig::validate_for_world`] also checks them against the world's targets).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let d = Self::default();
        count("learner.hidden", self.hidden, 1, MAX_HIDDEN)?;
        count("learner.max_env_steps", self.max_env_steps, 1, u64::MAX)?;
        count("learner.metrics_every_steps", self.metrics_every_steps, 1, u64::MAX)?;
        finite("learner.solve_return", self.solve_return, d.solve_return)?;
        count("learner.solve_window", self.solve_window, 1, 1_000_000)?;
        validate_a2c(&self.a2c)?;
        validate_ppo(&self.ppo)?;
        validate_dqn(&self.dqn)?;
        validate_acktr(&self.acktr)?;
        let method = self.curriculum.method;
        if self.memory != Memory::None {
            if self.critic_torso == CriticTorso::Separate {
                return Err(ConfigError::new("learner.critic_torso", "a separate critic torso is built for networks without memory in this version; use learner.critic_torso = \"shared\" with a recurrent memory".to_string()));
            }
            if !matches!(self.algorithm, AlgorithmKind::A2c | AlgorithmKind::Acer) {
                return Err(ConfigError::new("learner.memory", format!("a recurrent network trains with \"a2c\" or \"acer\" in this version, not {}; use learner.memory = \"none\" with it", self.algorithm.name())));
            }
            if self.memory == Memory::Hase {
                count("learner.hase.tau", self.hase.tau, 1, opr_policy::net::MAX_HASE_TAU)?;
            }
            // The state's size follows from the memory settings and the width alone.
            let state_len = self.net_for(opr_policy::net::NetConfig::mlp(1, 1, 1, self.hidden)).state_len();
            if state_len > opr_proto::MAX_STATE_LEN {
                let hase = if self.memory == Memory::Hase { format!(" (HaSE keeps learner.hase.tau = {} states and a step count)", self.hase.tau) } else { String::new() };
                return Err(ConfigError::new("learner.hidden", format!("{} makes a recurrent state of {state_len} floats per agent{hase}, more than a chunk can carry ({}); use a narrower torso", self.hidden, opr_proto::MAX_STATE_LEN)));
            }
            if method.ewc_online().is_some() {
                return Err(ConfigError::new("learner.memory", format!("method {} (a Fisher penalty over single steps) does not run a recurrent network; use learner.memory = \"none\" or another method", method.name())));
            }
        }
        if self.critic_torso == CriticTorso::Separate && self.algorithm == AlgorithmKind::Dqn {
            return Err(ConfigError::new("learner.critic_torso", "DQN trains the Q head alone, so a policy torso beside a separate critic's would never learn; use learner.critic_torso = \"shared\" with DQN".to_string()));
        }
        if self.a2c.action_floor > 0.0 && matches!(self.algorithm, AlgorithmKind::Dqn | AlgorithmKind::Ppo) {
            return Err(ConfigError::new("learner.a2c.action_floor", format!("the action floor is A2C's on-policy loss (A2C, ACER, ACKTR), not {}'s; use 0 with it", self.algorithm.name())));
        }
        if self.curriculum.critic_warmup_steps > 0 && !matches!(self.algorithm, AlgorithmKind::A2c | AlgorithmKind::Acer) {
            return Err(ConfigError::new("learner.curriculum.critic_warmup_steps", format!("a critic-only warm-up is A2C's and ACER's on-policy update, not {}'s; use 0 with it", self.algorithm.name())));
        }
        if self.dqn.dueling && self.algorithm != AlgorithmKind::Dqn {
            return Err(ConfigError::new("learner.dqn.dueling", format!("a dueling Q head is DQN's (the other algorithms' updates do not train its value output); use learner.algorithm = \"dqn\" or dueling = false, not {}", self.algorithm.name())));
        }
        if self.a2c.hbsr_coef > 0.0 && self.memory == Memory::None {
            return Err(ConfigError::new("learner.a2c.hbsr_coef", "HbSR regularises the correlation of navigation states, and a network without memory has none; set learner.memory = \"gru\" or \"hase\", or hbsr_coef = 0".to_string()));
        }
        if self.curriculum.replays_episodes() && !self.algorithm.replays() {
            let other = if self.curriculum.enabled() { "\"none\" / \"ewc\"" } else { "\"opr\" (the default; without curriculum targets it replays nothing)" };
            return Err(ConfigError::new("learner.algorithm", format!("{} learns from fresh rollouts only, and method {} replays stored episodes; use algorithm \"acer\" or method {other}", self.algorithm.name(), method.name())));
        }
        self.curriculum.validate(opr_proto::MAX_TARGETS)
    }

    /// `base` (a world's network) with this section's memory settings.
    pub fn net_for(&self, base: opr_policy::net::NetConfig) -> opr_policy::net::NetConfig {
        opr_policy::net::NetConfig { memory: self.memory, hase: self.hase, critic_torso: self.critic_torso, dueling: self.dqn.dueling, ..base }
    }

    /// [`LearnerConfig::validate`], and every curriculum target exists in a world of `num_targets`.
    pub fn validate_for_world(&self, num_targets: usize) -> Result<(), ConfigError> {
        self.validate()?;
        self.curriculum.validate(num_targets)
    }
}

fn validate_a2c(c: &A2cConfig) -> Result<(), ConfigError> {
    let d = A2cConfig::default();
    in_range("learner.a2c.lr", c.lr, Open(0.0), Closed(MAX_LR), d.lr)?;
    in_range("learner.a2c.gamma", c.gamma, Open(0.0), Closed(1.0), d.gamma)?;
    non_negative("learner.a2c.entropy_coef", c.entropy_coef, d.entropy_coef)?;
    non_negative("learner.a2c.entropy_floor", c.entropy_floor, d.entropy_floor)?;
    non_negative("learner.a2c.entropy_floor_rate", c.entropy_floor_rate, d.entropy_floor_rate)?;
    in_range("learner.a2c.action_floor", c.action_floor, Closed(0.0), Closed(0.5), d.action_floor)?;
    non_negative("learner.a2c.action_floor_rate", c.action_floor_rate, d.action_floor_rate)?;
    non_negative("learner.a2c.value_coef", c.value_coef, d.value_coef)?;
    in_range("learner.a2c.novelty_bonus", c.novelty_bonus, Closed(0.0), Closed(10.0), d.novelty_bonus)?;
    non_negative("learner.a2c.hbsr_coef", c.hbsr_coef, d.hbsr_coef)?;
    count("learner.a2c.hbsr_gap", c.hbsr_gap, 0, 1_000_000)?;
    in_range("learner.a2c.gae_lambda", c.gae_lambda, Closed(0.0), Closed(1.0), d.gae_lambda)?;
    positive("learner.a2c.max_grad_norm", c.max_grad_norm, d.max_grad_norm)
}

/// The `[learner.acktr]` keys.
fn validate_acktr(c: &AcktrConfig) -> Result<(), ConfigError> {
    let d = AcktrConfig::default();
    in_range("learner.acktr.lr", c.lr, Open(0.0), Closed(MAX_LR), d.lr)?;
    positive("learner.acktr.kl_clip", c.kl_clip, d.kl_clip)?;
    positive("learner.acktr.damping", c.damping, d.damping)?;
    in_range("learner.acktr.stats_decay", c.stats_decay, Closed(0.0), Open(1.0), d.stats_decay)?;
    count("learner.acktr.inverse_every", c.inverse_every, 1, 1_000_000)?;
    in_range("learner.acktr.momentum", c.momentum, Closed(0.0), Open(1.0), d.momentum)
}

/// The `[learner.dqn]` keys.
fn validate_dqn(c: &DqnConfig) -> Result<(), ConfigError> {
    let d = DqnConfig::default();
    count("learner.dqn.batch_size", c.batch_size, 1, opr_proto::sample::SampleRequest::MAX_COUNT)?;
    count("learner.dqn.n_step", c.n_step, 1, opr_proto::sample::SampleRequest::MAX_WINDOW)?;
    count("learner.dqn.large_batch", c.large_batch, 1, 64)?;
    // A gradient step's windows are one sample request: at most MAX_COUNT transitions in all.
    let per_step = c.batch_size.div_ceil(c.n_step) * c.n_step * c.large_batch;
    if per_step > opr_proto::sample::SampleRequest::MAX_COUNT {
        return Err(ConfigError::new("learner.dqn.batch_size", format!("{} rounds up to {per_step} transitions in windows of learner.dqn.n_step = {} (times learner.dqn.large_batch = {}), more than the {} of one sample request", c.batch_size, c.n_step, c.large_batch, opr_proto::sample::SampleRequest::MAX_COUNT)));
    }
    positive("learner.dqn.replay_ratio", c.replay_ratio, d.replay_ratio)?;
    in_range("learner.dqn.epsilon_start", c.epsilon_start, Closed(0.0), Closed(1.0), d.epsilon_start)?;
    in_range("learner.dqn.epsilon_end", c.epsilon_end, Closed(0.0), Closed(1.0), d.epsilon_end)?;
    in_range("learner.dqn.epsilon_fraction", c.epsilon_fraction, Open(0.0), Closed(1.0), d.epsilon_fraction)
}

/// The `[learner.ppo]` keys.
fn validate_ppo(c: &PpoConfig) -> Result<(), ConfigError> {
    let d = PpoConfig::default();
    in_range("learner.ppo.clip", c.clip, Open(0.0), Open(1.0), d.clip)?;
    in_range("learner.ppo.gae_lambda", c.gae_lambda, Closed(0.0), Closed(1.0), d.gae_lambda)?;
    count("learner.ppo.epochs", c.epochs, 1, 100)?;
    count("learner.ppo.minibatches", c.minibatches, 1, 4096)?;
    non_negative("learner.ppo.entropy_coef", c.entropy_coef, d.entropy_coef)?;
    in_range("learner.ppo.lr", c.lr, Closed(0.0), Closed(MAX_LR), d.lr)
}

/// The `[learner.curriculum.acer]` keys.
pub(crate) fn validate_acer(c: &AcerConfig) -> Result<(), ConfigError> {
    let d = AcerConfig::default();
    let key = |k: &str| format!("learner.curriculum.acer.{k}");
    in_range(&key("gamma"), c.gamma, Open(0.0), Closed(1.0), d.gamma)?;
    positive(&key("truncation"), c.truncation, d.truncation)?;
    non_negative(&key("entropy_coef"), c.entropy_coef, d.entropy_coef)?;
    non_negative(&key("q_coef"), c.q_coef, d.q_coef)?;
    non_negative(&key("kl_coef"), c.kl_coef, d.kl_coef)?;
    non_negative(&key("value_clone_coef"), c.value_clone_coef, d.value_clone_coef)?;
    positive(&key("trust_delta"), c.trust_delta, d.trust_delta)?;
    in_range(&key("trust_alpha"), c.trust_alpha, Closed(0.0), Closed(1.0), d.trust_alpha)
}

/// One end of an accepted range.
#[derive(Clone, Copy)]
pub(crate) enum End {
    Open(f64),
    Closed(f64),
}
pub(crate) use End::{Closed, Open};

/// `value` is a number within (or at, for `Closed`) `lo` and `hi`.
pub(crate) fn in_range<T: Number>(key: &str, value: T, lo: End, hi: End, example: T) -> Result<(), ConfigError> {
    finite(key, value, example)?;
    let value_f64: f64 = value.into();
    let above = match lo {
        Open(l) => value_f64 > l,
        Closed(l) => value_f64 >= l,
    };
    let below = match hi {
        Open(h) => value_f64 < h,
        Closed(h) => value_f64 <= h,
    };
    if above && below {
        return Ok(());
    }
    let (l, lb) = match lo {
        Open(l) => (l, '('),
        Closed(l) => (l, '['),
    };
    let (h, hb) = match hi {
        Open(h) => (h, ')'),
        Closed(h) => (h, ']'),
    };
    let range = if h == f64::INFINITY { format!("{lb}{l}, ∞)") } else { format!("{lb}{l}, {h}{hb}") };
    Err(ConfigError::new(key, format!("{value} is outside {range}; use e.g. {example}")))
}

/// f32 or f64 (printed as written, so an f32 0.99 reads 0.99).
pub(crate) trait Number: Copy + Into<f64> + std::fmt::Display {}
impl Number for f32 {}
impl Number for f64 {}

pub(crate) fn finite<T: Number>(key: &str, value: T, example: T) -> Result<(), ConfigError> {
    let v: f64 = value.into();
    if v.is_nan() {
        return Err(ConfigError::new(key, format!("NaN is not a number; use e.g. {example}")));
    }
    if !v.is_finite() {
        return Err(ConfigError::new(key, format!("{value} is not finite; use e.g. {example}")));
    }
    Ok(())
}

pub(crate) fn positive<T: Number>(key: &str, value: T, example: T) -> Result<(), ConfigError> {
    in_range(key, value, Open(0.0), Open(f64::INFINITY), example)
}

pub(crate) fn non_negative<T: Number>(key: &str, value: T, example: T) -> Result<(), ConfigError> {
    in_range(key, value, Closed(0.0), Open(f64::INFINITY), example)
}

/// An integer key within `lo..=hi`.
pub(crate) fn count<T: PartialOrd + std::fmt::Display + Copy>(key: &str, value: T, lo: T, hi: T) -> Result<(), ConfigError> {
    if value < lo {
        return Err(ConfigError::new(key, format!("must be at least {lo}")));
    }
    if value > hi {
        return Err(ConfigError::new(key, format!("{value} is more than {hi}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(edit: impl FnOnce(&mut LearnerConfig)) -> String {
        let mut c = LearnerConfig::default();
        edit(&mut c);
        c.validate().expect_err("an invalid value passes").to_string()
    }

    #[test]
    fn the_linear_schedule_falls_from_one_to_zero_over_the_budget_and_stays_there() {
        let f = |done| LrSchedule::Linear.factor(done, 400);
        assert_eq!((f(0), f(100), f(200), f(400), f(900)), (1.0, 0.75, 0.5, 0.0, 0.0));
        assert_eq!(LrSchedule::Constant.factor(399, 400), 1.0);
        assert_eq!(LrSchedule::Linear.factor(0, 0), 1.0, "an empty budget divides by nothing");
        let c: LearnerConfig = serde_json::from_str(r#"{"lr_schedule": "linear"}"#).unwrap();
        assert_eq!(c.lr_schedule, LrSchedule::Linear);
        // Replayed updates fall with `linear`, keep the full rate with `linear_on_policy`.
        assert_eq!(LrSchedule::Linear.replay_factor(100, 400), 0.75);
        assert_eq!((LrSchedule::LinearOnPolicy.factor(100, 400), LrSchedule::LinearOnPolicy.replay_factor(100, 400)), (0.75, 1.0));
        assert_eq!(LrSchedule::Constant.replay_factor(100, 400), 1.0);
        let c: LearnerConfig = serde_json::from_str(r#"{"lr_schedule": "linear_on_policy"}"#).unwrap();
        assert_eq!(c.lr_schedule, LrSchedule::LinearOnPolicy);
        let e = serde_json::from_str::<LearnerConfig>(r#"{"lr_schedule": "cosine"}"#).unwrap_err().to_string();
        assert!(e.contains("cosine") && e.contains("constant") && e.contains("linear"), "{e}");
    }

    #[test]
    fn a_recurrent_network_is_refused_where_it_cannot_be_trained_or_carried() {
        let gru = |c: &mut LearnerConfig| c.memory = Memory::Gru;
        let mut ok = LearnerConfig { memory: Memory::Gru, algorithm: AlgorithmKind::A2c, ..Default::default() };
        ok.validate().unwrap();
        ok.algorithm = AlgorithmKind::Acer;
        ok.validate().unwrap();
        for kind in [AlgorithmKind::Ppo, AlgorithmKind::Dqn, AlgorithmKind::Acktr] {
            let e = err(|c| {
                gru(c);
                c.algorithm = kind;
            });
            assert!(e.contains("learner.memory") && e.contains(kind.name()), "{e}");
        }
        let e = err(|c| {
            gru(c);
            c.hidden = opr_proto::MAX_STATE_LEN + 1;
        });
        assert!(e.contains("learner.hidden"), "{e}");
        let e = err(|c| {
            gru(c);
            c.curriculum.method = crate::curriculum::Method::Ewc;
        });
        assert!(e.contains("learner.memory") && e.contains("ewc"), "{e}");
        // HaSE's state is τ states and a step count: a width a GRU may have can be too wide.
        let hase = |c: &mut LearnerConfig| c.memory = Memory::Hase;
        LearnerConfig { memory: Memory::Hase, hidden: 128, ..Default::default() }.validate().unwrap();
        let e = err(|c| {
            hase(c);
            c.hidden = 1024;
        });
        assert!(e.contains("learner.hidden") && e.contains("5121") && e.contains("tau = 5"), "{e}");
        let e = err(|c| {
            hase(c);
            c.hase.tau = 0;
        });
        assert!(e.contains("learner.hase.tau"), "{e}");
        // HbSR needs states to regularise.
        let e = err(|c| c.a2c.hbsr_coef = 1.0);
        assert!(e.contains("learner.a2c.hbsr_coef") && e.contains("learner.memory"), "{e}");
        LearnerConfig { memory: Memory::Gru, a2c: A2cConfig { hbsr_coef: 1.0, ..Default::default() }, ..Default::default() }.validate().unwrap();
        // A critic torso of its own is built beside two dense layers only.
        let e = err(|c| {
            gru(c);
            c.critic_torso = CriticTorso::Separate;
        });
        assert!(e.contains("learner.critic_torso") && e.contains("shared"), "{e}");
        LearnerConfig { critic_torso: CriticTorso::Separate, ..Default::default() }.validate().unwrap();
        let e = err(|c| {
            c.algorithm = AlgorithmKind::Dqn;
            c.critic_torso = CriticTorso::Separate;
        });
        assert!(e.contains("learner.critic_torso") && e.contains("DQN"), "{e}");
        // A dueling head is DQN's.
        let e = err(|c| c.dqn.dueling = true);
        assert!(e.contains("learner.dqn.dueling") && e.contains("acer"), "{e}");
        LearnerConfig { algorithm: AlgorithmKind::Dqn, dqn: crate::dqn::DqnConfig { dueling: true, ..Default::default() }, ..Default::default() }.validate().unwrap();
        // LaBER's large batch is one sample request too: 64 × 64 = 4096 transitions pass, 65 × 64 not.
        assert!(err(|c| c.dqn.large_batch = 0).contains("learner.dqn.large_batch"));
        LearnerConfig { dqn: crate::dqn::DqnConfig { large_batch: 64, ..Default::default() }, ..Default::default() }.validate().unwrap();
        let e = err(|c| (c.dqn.large_batch, c.dqn.batch_size) = (64, 65));
        assert!(e.contains("learner.dqn.large_batch = 64") && e.contains("4096"), "{e}");
    }

    #[test]
    fn the_defaults_pass_and_rollouts_per_update_0_means_the_agent_count() {
        let c = LearnerConfig::default();
        assert_eq!(c.rollouts_per_update, 0);
        c.validate().unwrap();
        LearnerConfig { curriculum: CurriculumConfig { targets: vec![0, 3], ..Default::default() }, ..c }.validate_for_world(4).unwrap();
    }

    #[test]
    fn values_that_cannot_train_are_refused_naming_the_key() {
        assert_eq!(err(|c| c.a2c.lr = f64::NAN), "key `learner.a2c.lr`: NaN is not a number; use e.g. 0.004");
        assert!(err(|c| c.a2c.lr = -1.0).starts_with("key `learner.a2c.lr`: -1 is outside (0, 1]"));
        assert!(err(|c| c.a2c.lr = 0.0).contains("learner.a2c.lr"));
        assert!(err(|c| c.a2c.lr = 2.0).contains("learner.a2c.lr"));
        assert!(err(|c| c.a2c.gamma = 2.0).starts_with("key `learner.a2c.gamma`: 2 is outside (0, 1]"));
        assert!(err(|c| c.a2c.gamma = 0.0).contains("learner.a2c.gamma"));
        type Edit = Box<dyn FnOnce(&mut LearnerConfig)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("learner.hidden", Box::new(|c| c.hidden = 0)),
            ("learner.hidden", Box::new(|c| c.hidden = MAX_HIDDEN + 1)),
            ("learner.max_env_steps", Box::new(|c| c.max_env_steps = 0)),
            ("learner.solve_return", Box::new(|c| c.solve_return = f64::INFINITY)),
            ("learner.solve_window", Box::new(|c| c.solve_window = 0)),
            ("learner.a2c.entropy_coef", Box::new(|c| c.a2c.entropy_coef = -0.1)),
            ("learner.a2c.value_coef", Box::new(|c| c.a2c.value_coef = f32::NAN)),
            ("learner.a2c.max_grad_norm", Box::new(|c| c.a2c.max_grad_norm = 0.0)),
            ("learner.curriculum.replay_ratio", Box::new(|c| c.curriculum.replay_ratio = f64::NAN)),
            ("learner.ppo.lr", Box::new(|c| c.ppo.lr = -1e-3)),
            ("learner.a2c.entropy_floor", Box::new(|c| c.a2c.entropy_floor = -0.1)),
            ("learner.a2c.action_floor", Box::new(|c| c.a2c.action_floor = 0.6)),
            ("learner.curriculum.replay_ratio", Box::new(|c| c.curriculum.replay_ratio = -1.0)),
            ("learner.curriculum.collect_timeout_s", Box::new(|c| c.curriculum.collect_timeout_s = -1.0)),
            ("learner.curriculum.ewc_lambda", Box::new(|c| c.curriculum.ewc_lambda = f64::NEG_INFINITY)),
            ("learner.curriculum.ewc_gamma", Box::new(|c| c.curriculum.ewc_gamma = 1.5)),
            ("learner.curriculum.ewc_states", Box::new(|c| c.curriculum.ewc_states = 0)),
            ("learner.curriculum.snapshots_per_target", Box::new(|c| c.curriculum.snapshots_per_target = 0)),
            ("learner.curriculum.replay_batch", Box::new(|c| c.curriculum.replay_batch = 0)),
            ("learner.curriculum.acer.gamma", Box::new(|c| c.curriculum.acer.gamma = 1.01)),
            ("learner.curriculum.acer.truncation", Box::new(|c| c.curriculum.acer.truncation = 0.0)),
            ("learner.curriculum.acer.q_coef", Box::new(|c| c.curriculum.acer.q_coef = -1.0)),
            ("learner.curriculum.acer.kl_coef", Box::new(|c| c.curriculum.acer.kl_coef = f32::NAN)),
            ("learner.curriculum.acer.value_clone_coef", Box::new(|c| c.curriculum.acer.value_clone_coef = f32::INFINITY)),
            ("learner.curriculum.acer.entropy_coef", Box::new(|c| c.curriculum.acer.entropy_coef = -1.0)),
            ("learner.curriculum.acer.trust_delta", Box::new(|c| c.curriculum.acer.trust_delta = 0.0)),
            ("learner.curriculum.acer.trust_alpha", Box::new(|c| c.curriculum.acer.trust_alpha = 1.5)),
        ];
        for (key, edit) in cases {
            let e = err(edit);
            assert!(e.starts_with(&format!("key `{key}`: ")), "{key}: {e}");
            assert!(e.contains("use e.g.") || e.contains("at least") || e.contains("more than") || e.contains("outside"), "{key}: {e}");
        }
        // The action floor is a term of A2C's loss: an algorithm without it refuses the key.
        for algorithm in [AlgorithmKind::Dqn, AlgorithmKind::Ppo] {
            let e = err(move |c: &mut LearnerConfig| {
                c.a2c.action_floor = 0.01;
                c.algorithm = algorithm;
            });
            assert!(e.starts_with("key `learner.a2c.action_floor`: ") && e.contains("use 0 with it"), "{e}");
        }
    }

    #[test]
    fn curriculum_targets_are_checked_against_the_world() {
        let c = LearnerConfig { curriculum: CurriculumConfig { targets: vec![0, 5], ..Default::default() }, ..Default::default() };
        c.validate().unwrap();
        assert!(c.validate_for_world(4).unwrap_err().to_string().contains("learner.curriculum.targets"));
        let enabled_without_budget = LearnerConfig { curriculum: CurriculumConfig { targets: vec![0], steps_per_target: 0, ..Default::default() }, ..Default::default() };
        assert!(enabled_without_budget.validate().unwrap_err().to_string().contains("learner.curriculum.steps_per_target"));
    }

    #[test]
    fn without_a_curriculum_only_gdm_and_fifo_replay_and_only_acer_may() {
        use crate::curriculum::Method;
        let with = |algorithm, method| LearnerConfig { algorithm, curriculum: CurriculumConfig { method, ..Default::default() }, ..Default::default() };
        for method in [Method::Opr, Method::None, Method::Ewc] {
            assert!(!with(AlgorithmKind::A2c, method).curriculum.replays_episodes(), "{method:?}");
            with(AlgorithmKind::A2c, method).validate().unwrap();
        }
        for method in [Method::Gdm, Method::Fifo] {
            assert!(with(AlgorithmKind::Acer, method).curriculum.replays_episodes(), "{method:?}");
            with(AlgorithmKind::Acer, method).validate().unwrap();
            let e = with(AlgorithmKind::A2c, method).validate().unwrap_err().to_string();
            assert!(e.contains("learner.algorithm") && e.contains("\"opr\""), "{e}");
        }
        assert_eq!(Method::Fifo.replay_mask(&[0], 0), 1, "target 0, the one being learned");
        assert_eq!(Method::Opr.replay_mask(&[0], 0), 0);
    }
}
