//! # opr-policy — the network both sides run (DESIGN.md §3)
//!
//! Actors run it forward to act (batched over their agents); the learner trains it. Neither
//! needs the other: the actor links this crate, not the learner.

pub mod dense;
pub mod infer;
pub mod net;
pub mod sparse;
pub mod tanh;

pub use net::{Model, NetConfig};
