//! # opr-actor — worlds, lockstep agents, batched inference, trajectory publishing
//!
//! A [`world::World`] is one seeded simulator. An [`pool::AgentPool`] steps A of them in lockstep
//! with one batched forward pass of a [`pool::Policy`] per step and writes each rollout in place into a
//! trajectory chunk. [`worker`] is the actor process: it picks up parameters and control at rollout
//! boundaries, loans chunks from shared memory, and sends finished episodes to the replay server.
//! [`evaluate`] runs greedy episodes of a policy for the success matrix.

pub mod cartpole;
pub mod evaluate;
pub mod gym;
pub mod objnav;
pub mod pointgoal;
pub mod recall;
pub mod pool;
pub mod worker;
pub mod world;
