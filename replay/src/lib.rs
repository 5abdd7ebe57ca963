//! # opr-replay — the replay server
//!
//! [`store::EpisodeStore`] is a [`store::Table`] per target under one [`store::Retention`] policy and
//! a total budget split m/n over the targets seen; [`server`] is the process around it (the only
//! module here that knows iceoryx2).

pub mod episode_record;
mod log_thread;
pub mod persist;
pub mod server;
pub mod store;
pub mod transitions;
