//! # opr-bridge — one host's topics to the other hosts (DESIGN.md §6)
//!
//! Inside a host everything stays on iceoryx2 shared memory. A bridge per host carries exactly the
//! topics that must cross hosts over Eclipse Zenoh, under key expressions `opr/<run>/<topic>`:
//!
//! | topic      | direction                    | zenoh QoS                                   |
//! |------------|------------------------------|---------------------------------------------|
//! | `traj`     | actor host → main, batched   | reliable, `CongestionControl::Block`        |
//! | `episodes` | actor host → main, batched   | reliable, `Block`                           |
//! | `status`   | actor host → main            | `Drop` (the next one follows in a second)   |
//! | `params`   | main → actor hosts           | `Drop`: latest wins                         |
//! | `control`  | main → actor hosts           | reliable, `Block`                           |
//! | `credits`  | main → actor hosts           | reliable, `Block`                           |
//!
//! Every message from the network is validated like a local one before it is republished, and
//! counted by reason when rejected. Trajectories travel in batches (`batch`): what an actor host's
//! processes queued since the bridge's last send goes as one zenoh message. Hosts announce themselves with liveliness tokens
//! `opr/<run>/hosts/<name>`.

pub mod config;
pub mod measure;
pub mod netns;
#[cfg(feature = "zenoh")]
pub mod batch;
#[cfg(feature = "zenoh")]
pub mod bridge;
#[cfg(feature = "zenoh")]
pub mod tools;

pub use config::{ClusterConfig, HostEntry, Mode};
