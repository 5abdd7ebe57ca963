//! The target-incremental curriculum (DESIGN.md §3): targets trained one after another, each for a
//! budget of env steps and never revisited on-policy, and the method that keeps the earlier ones.
//!
//! * `opr` — after each on-policy update, k ~ Poisson(r) off-policy ACER + CLEAR updates on
//!   episodes of *earlier* targets from the replay server; at the end of a target the actors run the
//!   trained policy and the server keeps the best m/n per target (optimal retention). `online`:
//!   optimal retention runs during training instead, with no collection phase.
//! * `none` — plain sequential A3C.
//! * `ewc`, `ewc_online` — a Fisher penalty, no replay.
//! * `gdm` — one reservoir over all experience (episodes stored during training), replayed
//!   uniformly, current target included; `fifo` — the same with first-in-first-out memory.

use opr_proto::ConfigError;
use crate::acer::AcerConfig;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    None,
    Opr,
    Ewc,
    EwcOnline,
    Gdm,
    Fifo,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Opr => "opr",
            Self::Ewc => "ewc",
            Self::EwcOnline => "ewc_online",
            Self::Gdm => "gdm",
            Self::Fifo => "fifo",
        }
    }

    /// Off-policy updates on replayed episodes.
    pub fn replays(self) -> bool {
        matches!(self, Self::Opr | Self::Gdm | Self::Fifo)
    }

    /// The replay server's retention this method needs (`replay.retention`), if it uses replay.
    pub fn retention(self) -> Option<&'static str> {
        match self {
            Self::Opr => Some("optimal"),
            Self::Gdm => Some("reservoir"),
            Self::Fifo => Some("fifo"),
            _ => None,
        }
    }

    /// Actors send their training episodes to the replay server.
    pub fn stores_during_training(self, online: bool) -> bool {
        match self {
            Self::Gdm | Self::Fifo => true,
            Self::Opr => online,
            _ => false,
        }
    }

    /// A collection phase with the trained policy ends each target.
    pub fn collects(self, online: bool) -> bool {
        self == Self::Opr && !online
    }

    /// Targets the off-policy updates of stage `stage` sample from (bit per target id): the earlier
    /// targets for OPR, every target so far for the single-memory baselines.
    pub fn replay_mask(self, order: &[u32], stage: usize) -> u64 {
        let upto = match self {
            Self::Opr => stage,
            Self::Gdm | Self::Fifo => stage + 1,
            _ => 0,
        };
        order[..upto.min(order.len())].iter().fold(0u64, |m, &t| m | 1u64 << t)
    }

    pub fn ewc_online(self) -> Option<bool> {
        match self {
            Self::Ewc => Some(false),
            Self::EwcOnline => Some(true),
            _ => None,
        }
    }
}

/// The `[learner.curriculum]` section.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CurriculumConfig {
    /// Target ids in training order (objnav: 0 AlarmClock, 1 Book, 2 Bowl, 3 CoffeeMachine,
    /// 4 Kettle, 5 Plate, 6 Pan, 7 Toaster, 8 Pot, 9 Fridge). Empty: no curriculum — one target (0),
    /// stopped by `max_env_steps` or `solve_return`.
    pub targets: Vec<u32>,
    /// On-policy env steps per target.
    pub steps_per_target: u64,
    pub method: Method,
    /// OPR only: optimal retention during training instead of a collection phase.
    pub online: bool,
    /// Replay ratio r: off-policy updates per on-policy update ~ Poisson(r).
    pub replay_ratio: f64,
    /// Episodes per off-policy update.
    pub replay_batch: u32,
    /// The first env steps of every stage after the first in which the on-policy update trains
    /// the critic alone. The critic carried over from the last target expects its returns (+5
    /// within ~20 steps), so a new target's first updates see every action as far worse than
    /// expected, a Done (which ends the episode at once) worst of all; without the warm-up a stage
    /// can learn never to choose Done before it finds its target. 0: off. A2C and ACER only.
    pub critic_warmup_steps: u64,
    /// Episodes the trained policy runs at the end of each target (OPR's collection).
    pub collect_episodes: u64,
    /// Give up waiting for the collection after this long (the stage still ends).
    pub collect_timeout_s: f64,
    /// Weight snapshots per target for the success-over-training curves (the last is the stage's end).
    pub snapshots_per_target: u32,
    /// EWC: penalty weight λ.
    pub ewc_lambda: f64,
    /// Online EWC: decay γ of the accumulated Fisher.
    pub ewc_gamma: f64,
    /// EWC: states of the finished target the Fisher is estimated on.
    pub ewc_states: usize,
    /// Off-policy update hyperparameters.
    pub acer: AcerConfig,
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        Self {
            targets: Vec::new(),
            steps_per_target: 300_000,
            method: Method::Opr,
            online: false,
            replay_ratio: 2.0,
            replay_batch: 16,
            critic_warmup_steps: 0,
            collect_episodes: 1000,
            collect_timeout_s: 120.0,
            snapshots_per_target: 4,
            ewc_lambda: 1000.0,
            ewc_gamma: 0.9,
            ewc_states: 512,
            acer: AcerConfig::default(),
        }
    }
}

impl CurriculumConfig {
    pub fn enabled(&self) -> bool {
        !self.targets.is_empty()
    }

    /// Whether the learner replays stored episodes at all: a curriculum's replaying method, or,
    /// without one (the order is target 0 alone), `gdm` / `fifo`, which replay the target being
    /// learned (ACER with a replay of recent episodes).
    pub fn replays_episodes(&self) -> bool {
        if self.enabled() {
            self.method.replays()
        } else {
            self.method.replay_mask(&[0], 0) != 0
        }
    }

    /// Checks the section against the world's number of targets and the range of every numeric
    /// key (ACER's included); the message names the key.
    pub fn validate(&self, num_targets: usize) -> Result<(), ConfigError> {
        use crate::config::{count, in_range, non_negative, Closed};
        if let Some(&t) = self.targets.iter().find(|&&t| t as usize >= num_targets.min(opr_proto::MAX_TARGETS)) {
            return Err(ConfigError::new("learner.curriculum.targets", format!("target {t} does not exist (the world has {num_targets})")));
        }
        let mut seen = std::collections::HashSet::new();
        if let Some(t) = self.targets.iter().find(|t| !seen.insert(**t)) {
            return Err(ConfigError::new("learner.curriculum.targets", format!("target {t} appears twice (a target is never revisited)")));
        }
        if self.enabled() && self.steps_per_target == 0 {
            return Err(ConfigError::new("learner.curriculum.steps_per_target", "must be at least 1"));
        }
        if self.enabled() && self.critic_warmup_steps >= self.steps_per_target {
            return Err(ConfigError::new("learner.curriculum.critic_warmup_steps", format!("{} is the whole stage (steps_per_target {}): the policy would never train; use a few percent of it", self.critic_warmup_steps, self.steps_per_target)));
        }
        let d = Self::default();
        in_range("learner.curriculum.replay_ratio", self.replay_ratio, Closed(0.0), Closed(64.0), d.replay_ratio)?;
        count("learner.curriculum.replay_batch", self.replay_batch, 1, opr_proto::sample::SampleRequest::MAX_COUNT)?;
        non_negative("learner.curriculum.collect_timeout_s", self.collect_timeout_s, d.collect_timeout_s)?;
        count("learner.curriculum.snapshots_per_target", self.snapshots_per_target, 1, 1000)?;
        non_negative("learner.curriculum.ewc_lambda", self.ewc_lambda, d.ewc_lambda)?;
        in_range("learner.curriculum.ewc_gamma", self.ewc_gamma, Closed(0.0), Closed(1.0), d.ewc_gamma)?;
        count("learner.curriculum.ewc_states", self.ewc_states, 1, 1 << 20)?;
        crate::config::validate_acer(&self.acer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replay_masks_follow_the_method() {
        let order = [3u32, 0, 5];
        assert_eq!(Method::Opr.replay_mask(&order, 0), 0, "OPR replays nothing while learning the first target");
        assert_eq!(Method::Opr.replay_mask(&order, 2), 1 << 3 | 1 << 0);
        assert_eq!(Method::Gdm.replay_mask(&order, 0), 1 << 3);
        assert_eq!(Method::None.replay_mask(&order, 2), 0);
        assert!(Method::Opr.collects(false) && !Method::Opr.collects(true));
        assert!(Method::Opr.stores_during_training(true) && !Method::Opr.stores_during_training(false));
    }

    #[test]
    fn validation_names_the_key() {
        let c = CurriculumConfig { targets: vec![0, 1, 1], ..Default::default() };
        assert!(c.validate(10).unwrap_err().to_string().contains("appears twice"));
        let c = CurriculumConfig { targets: vec![12], ..Default::default() };
        assert!(c.validate(10).unwrap_err().to_string().contains("learner.curriculum.targets"));
        let warmup = |targets: Vec<u32>, critic_warmup_steps: u64| CurriculumConfig { targets, steps_per_target: 1000, critic_warmup_steps, ..Default::default() }.validate(10);
        assert!(warmup(vec![0, 1], 1000).unwrap_err().to_string().contains("learner.curriculum.critic_warmup_steps"));
        assert!(warmup(vec![0, 1], 999).is_ok());
        assert!(warmup(vec![], 5000).is_ok(), "without a curriculum there is no stage to compare with");
    }
}
