//! A pool of A agents stepped in lockstep: one batched forward pass per step for all of them.
//!
//! A rollout is written straight into a caller's buffer (for the actor process: a loaned
//! shared-memory sample) through a [`TrajWriter`]; finished episodes are kept per agent and handed
//! out as [`FinishedEpisode`]s for the replay server.

use crate::world::{decode_obs, mix_seed, StepOutcome, WorldError, WorldSpec, Worlds};
use candle_core::{Result, Tensor};
use opr_policy::infer::Inference;
use opr_policy::net::{argmax, Model};
use opr_proto::params::Behaviour;
use opr_proto::traj::{TrajKind, TrajShape, TrajWriter, FLAG_DONE, FLAG_NEW_PLACE, FLAG_SUCCESS, FLAG_TRUNCATED, LATER_LIFE_IDS};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::collections::HashSet;

/// The life an actor process starts into, from its supervisor's start value
/// ([`opr_proto::status::ACTOR_LIFE_ENV`]: set unless this is a run's first start) and its restart
/// count: `None` for the first process of a run's first start, whose episodes stay as the run seed
/// gives them.
pub fn later_life(start: Option<u64>, restarts: u64) -> Option<u64> {
    (start.is_some() || restarts > 0).then(|| mix_seed(start.unwrap_or(0), restarts))
}

/// A finished episode, structure-of-arrays like its wire layout (1 agent × len steps).
#[derive(Clone, Debug, Default)]
pub struct FinishedEpisode {
    pub agent_id: u32,
    pub episode_id: u32,
    pub target_id: u32,
    pub policy_version: u64,
    /// len+1 observations (the last is the state after the final step).
    pub obs: Vec<u8>,
    pub actions: Vec<u8>,
    pub rewards: Vec<f32>,
    pub flags: Vec<u8>,
    pub mu: Vec<f32>,
    pub q: Vec<f32>,
    pub episode_return: f32,
    pub path_length: f32,
    pub success: bool,
}

impl FinishedEpisode {
    pub fn len(&self) -> usize {
        self.actions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn shape(&self, spec: &WorldSpec) -> TrajShape {
        TrajShape { agents: 1, steps: self.len(), obs_len: spec.obs_len, obs_dtype: spec.obs_dtype, num_actions: spec.num_actions, state_len: 0 }
    }

    /// Writes the episode message into `buf` (exactly `shape().total_len()` bytes).
    pub fn write(&self, spec: &WorldSpec, actor_id: u32, buf: &mut [u8]) -> std::result::Result<(), opr_proto::Reject> {
        let mut w = TrajWriter::new(buf, TrajKind::Episode, self.shape(spec))?;
        w.set_meta(self.target_id, actor_id, self.policy_version);
        w.set_episode_summary(self.episode_return, self.path_length, self.success);
        w.set_agent_ids(&[self.agent_id]);
        let ids = vec![self.episode_id; self.len()];
        w.set_sections(&ids, &self.obs, &self.actions, &self.rewards, &self.flags, &self.mu, &self.q);
        Ok(())
    }

    fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.rewards.clear();
        self.flags.clear();
        self.mu.clear();
        self.q.clear();
        self.episode_return = 0.0;
    }
}

/// Batched inference: π(·|s) and Q(s,·) for all agents at once, and how actions are chosen from
/// them (the learner says so with each snapshot).
pub struct Policy {
    model: Model,
    /// The model's weights laid out for a few rows at a time (none with memory), taken again
    /// whenever they change, which is only through [`Policy::load_flat`] and [`Policy::update`].
    fast: Option<Inference>,
    pub version: u64,
    pub behaviour: Behaviour,
}

impl Policy {
    /// Version 0, sampling π until the learner's first snapshot says otherwise.
    pub fn new(model: Model) -> Self {
        // Taking the weights cannot fail for a CPU model; were it to, candle's forward serves.
        let fast = Inference::of(&model.net).ok().flatten();
        Self { model, fast, version: 0, behaviour: Behaviour::SamplePolicy }
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    /// New weights, flat in [`Model::flat_params`]' order.
    pub fn load_flat(&mut self, weights: &[f32]) -> Result<()> {
        self.update(|m| m.load_flat(weights))
    }

    /// Sets the weights through `set` (e.g. reading a snapshot into the model).
    pub fn update<E: From<candle_core::Error>>(&mut self, set: impl FnOnce(&Model) -> std::result::Result<(), E>) -> std::result::Result<(), E> {
        // Dropped first: a failed `set` leaves candle's forward, on whatever it left.
        self.fast = None;
        set(&self.model)?;
        self.fast = Inference::of(&self.model.net)?;
        Ok(())
    }

    /// The greedy action for one agent: argmax Q where actions are ε-greedy on Q, else argmax π.
    pub fn greedy(&self, pi: &[f32], q: &[f32]) -> usize {
        match self.behaviour {
            Behaviour::SamplePolicy => argmax(pi),
            Behaviour::EpsilonGreedy(_) => argmax(q),
        }
    }

    /// The distribution the actor samples from for one agent: π itself, or ε-greedy on Q
    /// (ε/N everywhere plus 1 − ε on the first greedy action), written into `out`.
    pub fn behaviour_probs<'a>(&self, pi: &'a [f32], q: &[f32], out: &'a mut [f32]) -> &'a [f32] {
        match self.behaviour {
            Behaviour::SamplePolicy => pi,
            Behaviour::EpsilonGreedy(eps) => {
                let greedy = argmax(q);
                out.fill(eps / q.len() as f32);
                out[greedy] += 1.0 - eps;
                out
            }
        }
    }

    /// The recurrent state's floats per agent (0 without memory).
    pub fn state_len(&self) -> usize {
        self.model.net.config.state_len()
    }

    /// Returns (π, Q), each [A × N] row-major. A recurrent policy reads each agent's state from
    /// `state` ([A × state_len]) and leaves the next one there; without memory it is empty.
    pub fn act(&self, obs: &[f32], targets: &[u32], state: &mut [f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        if let Some(fast) = &self.fast {
            let (mut pi, mut q) = (Vec::new(), Vec::new());
            fast.forward(&self.model.encode(obs, targets)?, &mut pi, &mut q)?;
            return Ok((pi, q));
        }
        let x = self.model.input(obs, targets)?;
        let heads = if self.model.net.is_recurrent() {
            let h = Tensor::from_slice(state, (targets.len(), self.state_len()), &self.model.device)?;
            let (heads, next) = self.model.net.step(&x, &h)?;
            state.copy_from_slice(&next.flatten_all()?.to_vec1::<f32>()?);
            heads
        } else {
            self.model.net.forward(&x)?
        };
        Ok((heads.pi.flatten_all()?.to_vec1()?, heads.q.flatten_all()?.to_vec1()?))
    }
}

/// Why a rollout stopped: the policy network failed, or the worlds did.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error("network: {0}")]
    Network(#[from] candle_core::Error),
    #[error(transparent)]
    World(#[from] WorldError),
    #[error("the chunk carries {chunk} recurrent state floats per agent, the policy {policy}")]
    StateSize { chunk: usize, policy: usize },
}

pub struct AgentPool {
    worlds: Box<dyn Worlds>,
    spec: WorldSpec,
    agent_ids: Vec<u32>,
    episode_ids: Vec<u32>,
    target: u32,
    seed: u64,
    rng: StdRng,
    obs_wire: Vec<u8>,
    obs_f32: Vec<f32>,
    current: Vec<FinishedEpisode>,
    finished: Vec<FinishedEpisode>,
    spare: Vec<FinishedEpisode>,
    /// Keep per-agent episode buffers for the replay server.
    pub record_episodes: bool,
    pub env_steps: u64,
    // One step's actions, behaviour probabilities, next-episode seeds and outcomes, for all agents.
    actions: Vec<u8>,
    probs: Vec<f32>,
    reset_seeds: Vec<u64>,
    outcomes: Vec<StepOutcome>,
    /// A recurrent policy's state per agent ([A × state_len]), zeroed as its episode starts.
    state: Vec<f32>,
    /// The places each agent's episode has been in (empty for worlds without places).
    visited: Vec<HashSet<u64>>,
}

impl AgentPool {
    /// `agent_ids` are the run-wide ids of this pool's agents; `seed` is the run seed.
    pub fn new(worlds: Box<dyn Worlds>, agent_ids: Vec<u32>, seed: u64, target: u32) -> std::result::Result<Self, WorldError> {
        let spec = worlds.spec();
        let n = worlds.len();
        let mut pool = Self {
            worlds,
            spec,
            // The first reset numbers each agent's first episode FIRST_EPISODE_ID.
            episode_ids: vec![opr_proto::traj::FIRST_EPISODE_ID - 1; n],
            target,
            seed,
            rng: StdRng::seed_from_u64(mix_seed(seed, 0xac7 ^ agent_ids[0] as u64)),
            obs_wire: vec![0; n * spec.obs_bytes()],
            obs_f32: vec![0.0; n * spec.obs_len],
            current: (0..n).map(|_| FinishedEpisode::default()).collect(),
            finished: Vec::new(),
            spare: Vec::new(),
            record_episodes: true,
            env_steps: 0,
            agent_ids,
            actions: vec![0; n],
            probs: vec![0.0; n * spec.num_actions],
            reset_seeds: vec![0; n],
            outcomes: vec![StepOutcome::default(); n],
            state: Vec::new(),
            visited: vec![HashSet::new(); n],
        };
        for a in 0..n {
            pool.reset_agent(a)?;
        }
        Ok(pool)
    }

    pub fn spec(&self) -> WorldSpec {
        self.spec
    }
    pub fn agents(&self) -> usize {
        self.agent_ids.len()
    }
    pub fn agent_ids(&self) -> &[u32] {
        &self.agent_ids
    }

    /// Switches target: every agent starts a new episode on it (the unfinished ones are dropped).
    pub fn set_target(&mut self, target: u32) -> std::result::Result<(), WorldError> {
        if target != self.target {
            self.target = target;
            for a in 0..self.agents() {
                self.current[a].clear();
                self.reset_agent(a)?;
            }
        }
        Ok(())
    }

    /// Starts this process's agents on a later life of the run (`life`: anything that tells this
    /// start from the run's earlier ones, see [`later_life`]): episodes and action draws from the
    /// run seed mixed with it, so a restarted or resumed actor does not replay its first life's
    /// start states; episode ids from a base of the life's own ([`LATER_LIFE_IDS`]: one of 2¹⁴,
    /// with at least 2³⁰ ids before they wrap), so no episode of this life is likely to take the
    /// id of one an earlier life left unfinished (the learner would join the two). Every agent
    /// starts a new episode (the unfinished ones are dropped).
    pub fn begin_life(&mut self, life: u64) -> std::result::Result<(), WorldError> {
        self.seed = mix_seed(self.seed, life);
        self.rng = StdRng::seed_from_u64(mix_seed(self.seed, 0xac7 ^ self.agent_ids[0] as u64));
        let base = LATER_LIFE_IDS | (mix_seed(life, 0x11fe) as u32 & 0x3fff_0000);
        for a in 0..self.agents() {
            self.episode_ids[a] = base + opr_proto::traj::FIRST_EPISODE_ID - 1;
            self.current[a].clear();
            self.reset_agent(a)?;
        }
        Ok(())
    }

    /// The seed of agent `a`'s episode after its current one.
    fn next_seed(&self, a: usize) -> u64 {
        mix_seed(mix_seed(self.seed, self.agent_ids[a] as u64), self.episode_ids[a].wrapping_add(1) as u64)
    }

    fn reset_agent(&mut self, a: usize) -> std::result::Result<(), WorldError> {
        let s = self.state.len() / self.agents();
        self.state[a * s..(a + 1) * s].fill(0.0);
        let seed = self.next_seed(a);
        self.episode_ids[a] = self.episode_ids[a].wrapping_add(1);
        self.worlds.reset(a, seed, self.target)?;
        let b = self.spec.obs_bytes();
        self.worlds.observe(a, &mut self.obs_wire[a * b..(a + 1) * b]);
        self.visited[a].clear();
        self.visited[a].extend(self.worlds.place(a));
        self.current[a].agent_id = self.agent_ids[a];
        self.current[a].episode_id = self.episode_ids[a];
        self.current[a].target_id = self.target;
        Ok(())
    }

    fn decode_all(&mut self) {
        let (b, o) = (self.spec.obs_bytes(), self.spec.obs_len);
        for a in 0..self.agents() {
            decode_obs(self.spec.obs_dtype, &self.obs_wire[a * b..(a + 1) * b], &mut self.obs_f32[a * o..(a + 1) * o]);
        }
    }

    /// The chunk shape of a rollout of `steps` by a policy with `state_len` recurrent floats per agent.
    pub fn chunk_shape(&self, steps: usize, state_len: usize) -> TrajShape {
        TrajShape { agents: self.agents(), steps, obs_len: self.spec.obs_len, obs_dtype: self.spec.obs_dtype, num_actions: self.spec.num_actions, state_len }
    }

    /// Runs `writer.shape().steps` lockstep steps, writing each into `writer`. Finished episodes
    /// collect in [`AgentPool::take_finished`].
    pub fn rollout(&mut self, policy: &Policy, writer: &mut TrajWriter, actor_id: u32) -> std::result::Result<(), RolloutError> {
        let (n_act, ob) = (self.spec.num_actions, self.spec.obs_bytes());
        let (steps, s) = (writer.shape().steps, policy.state_len());
        if writer.shape().state_len != s {
            return Err(RolloutError::StateSize { chunk: writer.shape().state_len, policy: s });
        }
        // The state each agent's episode is in travels with the chunk: the learner unrolls from it.
        self.state.resize(self.agents() * s, 0.0);
        writer.set_meta(self.target, actor_id, policy.version);
        writer.set_agent_ids(&self.agent_ids);
        for a in 0..self.agents() {
            writer.set_initial_state(a, &self.state[a * s..(a + 1) * s]);
        }
        let targets = vec![self.target; self.agents()];
        let mut greedy_mix = vec![0.0f32; n_act];
        for t in 0..steps {
            self.decode_all();
            let (pi, q) = policy.act(&self.obs_f32, &targets, &mut self.state)?;
            for a in 0..self.agents() {
                let probs = policy.behaviour_probs(&pi[a * n_act..(a + 1) * n_act], &q[a * n_act..(a + 1) * n_act], &mut greedy_mix);
                self.actions[a] = sample(&mut self.rng, probs);
                self.probs[a * n_act..(a + 1) * n_act].copy_from_slice(probs);
                self.reset_seeds[a] = self.next_seed(a);
            }
            self.worlds.step_all(&self.actions, &self.reset_seeds, &mut self.outcomes)?;
            for a in 0..self.agents() {
                let (action, out) = (self.actions[a], self.outcomes[a]);
                let probs = &self.probs[a * n_act..(a + 1) * n_act];
                let obs = &self.obs_wire[a * ob..(a + 1) * ob];
                let mut flags = if out.terminal { FLAG_DONE } else if out.truncated { FLAG_TRUNCATED } else { 0 };
                if out.ended() && self.worlds.episode_info(a).success {
                    flags |= FLAG_SUCCESS;
                }
                if self.worlds.place(a).is_some_and(|p| self.visited[a].insert(p)) {
                    flags |= FLAG_NEW_PLACE;
                }
                let qa = &q[a * n_act..(a + 1) * n_act];
                writer.set_step(t, a, self.episode_ids[a], obs, action, out.reward, flags, probs, qa);
                if self.record_episodes {
                    let ep = &mut self.current[a];
                    ep.obs.extend_from_slice(obs);
                    ep.actions.push(action);
                    ep.rewards.push(out.reward);
                    ep.flags.push(flags);
                    ep.mu.extend_from_slice(probs);
                    ep.q.extend_from_slice(qa);
                }
                self.current[a].episode_return += out.reward;
                self.worlds.observe(a, &mut self.obs_wire[a * ob..(a + 1) * ob]);
                if out.ended() {
                    self.finish_episode(a, policy.version)?;
                }
            }
            self.env_steps += self.agents() as u64;
        }
        for a in 0..self.agents() {
            writer.set_bootstrap_obs(a, &self.obs_wire[a * ob..(a + 1) * ob]);
        }
        Ok(())
    }

    fn finish_episode(&mut self, a: usize, version: u64) -> std::result::Result<(), WorldError> {
        let ob = self.spec.obs_bytes();
        let info = self.worlds.episode_info(a);
        let mut done = std::mem::replace(&mut self.current[a], self.spare.pop().unwrap_or_default());
        self.current[a].clear();
        done.obs.extend_from_slice(&self.obs_wire[a * ob..(a + 1) * ob]);
        done.policy_version = version;
        done.path_length = info.path_length;
        done.success = info.success;
        self.finished.push(done);
        self.reset_agent(a)
    }

    /// Episodes finished since the last call.
    pub fn take_finished(&mut self) -> Vec<FinishedEpisode> {
        std::mem::take(&mut self.finished)
    }

    /// Gives an episode's buffers back for reuse (no allocation per episode in steady state).
    pub fn recycle(&mut self, mut ep: FinishedEpisode) {
        ep.clear();
        self.spare.push(ep);
    }
}

/// Draws an action from a categorical distribution.
pub fn sample(rng: &mut StdRng, probs: &[f32]) -> u8 {
    let u: f32 = rng.random();
    let mut acc = 0.0;
    for (i, &p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i as u8;
        }
    }
    (probs.len() - 1) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pool(seed: u64) -> AgentPool {
        let world: crate::world::WorldName = "cartpole".parse().unwrap();
        AgentPool::new(world.open(3).unwrap(), vec![4, 5, 6], seed, 0).unwrap()
    }

    /// A later life (a restart, a resume) starts other episodes than the run's first life, under
    /// ids no first-life episode has; the same life gives the same episodes again.
    #[test]
    fn a_later_life_draws_other_episodes_under_ids_of_its_own() {
        assert_eq!(later_life(None, 0), None, "a run's first start keeps the run seed's episodes");
        let lives = [later_life(Some(7), 0), later_life(None, 1), later_life(Some(7), 1), later_life(Some(8), 0)].map(Option::unwrap);
        assert!(lives.iter().enumerate().all(|(i, a)| lives[i + 1..].iter().all(|b| a != b)), "{lives:?}");
        let first = pool(3);
        assert_eq!(first.obs_wire, pool(3).obs_wire);
        assert!(first.current.iter().all(|e| e.episode_id == opr_proto::traj::FIRST_EPISODE_ID));
        for life in lives {
            let mut later = pool(3);
            later.begin_life(life).unwrap();
            assert_ne!(later.obs_wire, first.obs_wire, "life {life}: the first life's start states again");
            let ids: Vec<u32> = later.current.iter().map(|e| e.episode_id).collect();
            assert!(ids.iter().all(|&id| id >= LATER_LIFE_IDS && id == ids[0] && opr_proto::traj::starts_a_life(id)), "{ids:?}");
            let mut again = pool(3);
            again.begin_life(life).unwrap();
            assert_eq!(again.obs_wire, later.obs_wire);
        }
    }
}
