//! # opr-learner — the network and the algorithms
//!
//! [`net::Model`] holds an [`net::ActorCritic`] (torso → policy and Q heads) and its variables;
//! [`a2c::A2c`] is the on-policy update over a [`a2c::RolloutBatch`] decoded from trajectory chunks;
//! [`acer`] is the off-policy half of OPR, [`ewc`] a baseline, [`curriculum`] the target schedule;
//! [`worker`] is the process shell that receives chunks over iceoryx2, updates, publishes parameters
//! and metrics, and decides when the run is done.

pub mod a2c;
pub mod acer;
pub mod checkpoint;
pub mod curriculum;
pub mod ewc;
pub mod metrics;
pub mod net;
pub mod worker;
