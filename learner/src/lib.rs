//! # opr-learner — the algorithms and the learner process
//!
//! The network it trains is `opr_policy`'s (re-exported as [`net`]: actors link that crate, not
//! this one); [`a2c::A2c`] is the on-policy update over a [`a2c::RolloutBatch`] decoded from trajectory chunks;
//! [`acer`] is the off-policy half of OPR, [`ewc`] a baseline, [`curriculum`] the target schedule;
//! [`learner::Learner`] is the core that holds all training state and [`checkpoint`] saves it;
//! [`worker`] is the process shell that receives chunks over iceoryx2, hands them to the core,
//! publishes parameters and metrics, and stops the run when the core says so.

pub mod a2c;
pub mod acktr;
pub mod acer;
pub mod algorithm;
pub mod checkpoint;
pub mod config;
pub mod curriculum;
pub mod dqn;
pub mod error;
pub mod ewc;
pub mod learner;
pub mod metrics;
pub mod ppo;
pub use opr_policy::net;
pub mod snapshot;
pub mod worker;
