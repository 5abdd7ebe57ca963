//! DQN's replay: the actors' rollout chunks kept whole in a FIFO ring bounded in steps, sampled
//! uniformly over the stored steps. A sample is written as one chunk of n steps per window of n
//! consecutive transitions of one agent — for n = 1 agent i's two observations are s and s′ — so
//! it is validated and read like any chunk (n-step Q-learning unrolls it as A2C does a rollout).

use opr_proto::traj::{Expect, TrajKind, TrajShape, TrajView, TrajWriter, FLAG_DONE, FLAG_TRUNCATED};
use opr_proto::AlignedBuf;
use rand::Rng;
use std::collections::VecDeque;

/// Stored chunks, oldest first, holding at most `capacity` steps (transitions).
pub struct TransitionTable {
    chunks: VecDeque<StoredChunk>,
    /// Chunks evicted so far: chunk number n is `chunks[n - evicted]`.
    evicted: u64,
    /// Per target: its kept chunks, oldest first (the oldest chunk of all is its target's oldest).
    targets: std::collections::BTreeMap<u32, TargetChunks>,
    steps: usize,
    capacity: usize,
    /// Transitions ever stored (evicted ones included).
    pub inserted: u64,
}

/// One target's kept chunks: (its steps stored before the chunk, chunk number, steps).
#[derive(Default)]
struct TargetChunks {
    chunks: VecDeque<(u64, u64, usize)>,
    inserted: u64,
}

struct StoredChunk {
    bytes: AlignedBuf,
    target: u32,
    steps: usize,
}

impl StoredChunk {
    fn view(&self) -> TrajView<'_> {
        TrajView::parse_layout(self.bytes.as_bytes(), &Expect::any()).expect("validated when stored")
    }
}

/// Why a sample could not be written.
#[derive(Debug, PartialEq, Eq, thiserror::Error)]
pub enum TransitionError {
    #[error("no stored transition of the targets asked for")]
    Empty,
    #[error("chunks of different shapes are stored ({0:?} and {1:?}); a run's actors share one")]
    MixedShapes(TrajShape, TrajShape),
    #[error("windows of {window} transitions asked of chunks of {steps} steps (learner.dqn.n_step must not exceed actor.t_max)")]
    WindowTooLong { window: usize, steps: usize },
}

impl TransitionTable {
    pub fn new(capacity: usize) -> Self {
        Self { chunks: VecDeque::new(), evicted: 0, targets: Default::default(), steps: 0, capacity, inserted: 0 }
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Keeps a validated chunk (copied), evicting the oldest while over capacity. O(chunk).
    pub fn push(&mut self, chunk: &TrajView) {
        let steps = chunk.shape.agents * chunk.shape.steps;
        let (target, number) = (chunk.header.target_id, self.evicted + self.chunks.len() as u64);
        self.chunks.push_back(StoredChunk { bytes: AlignedBuf::from_bytes(chunk.bytes()), target, steps });
        let t = self.targets.entry(target).or_default();
        t.chunks.push_back((t.inserted, number, steps));
        t.inserted += steps as u64;
        self.steps += steps;
        self.inserted += steps as u64;
        while self.steps > self.capacity && self.chunks.len() > 1 {
            let old = self.chunks.pop_front().expect("non-empty");
            self.evicted += 1;
            self.steps -= old.steps;
            if let Some(t) = self.targets.get_mut(&old.target) {
                t.chunks.pop_front();
            }
        }
    }

    /// The reply's shape for `count` windows of `window` transitions (None: nothing stored).
    pub fn sample_shape(&self, count: usize, window: usize) -> Option<TrajShape> {
        let s = self.chunks.front()?.view().shape;
        // Transitions carry no recurrent state (DQN trains no recurrent network).
        Some(TrajShape { agents: count, steps: window, state_len: 0, ..s })
    }

    /// Writes `count` windows of `window` consecutive transitions of one agent, of the target in
    /// `mask` (one bit; a request of several is refused by its validation), into `buf` (exactly
    /// `sample_shape(count, window).total_len()` bytes): each window's chunk by its step count,
    /// then its first step uniformly among those a window of the chunk can start at, and an agent.
    /// Row `window` of an agent is the observation after its last step; when that step is a
    /// time-out it is the next episode's first observation, so s′ = s stands in (the learner
    /// bootstraps from s, as A2C does there; within a window a time-out's own row serves).
    /// O(count · window · obs).
    pub fn sample_into(&self, mask: u64, count: usize, window: usize, rng: &mut impl Rng, buf: &mut [u8]) -> Result<(), TransitionError> {
        let shape = self.sample_shape(count, window).ok_or(TransitionError::Empty)?;
        let mut w = TrajWriter::new(buf, TrajKind::Chunk, shape).expect("buffer sized by sample_shape");
        let mut ids = Vec::with_capacity(count);
        let mut target = None;
        for i in 0..count {
            let c = self.pick(mask, rng).ok_or(TransitionError::Empty)?;
            let v = c.view();
            if (v.shape.obs_len, v.shape.obs_dtype, v.shape.num_actions) != (shape.obs_len, shape.obs_dtype, shape.num_actions) {
                return Err(TransitionError::MixedShapes(shape, v.shape));
            }
            let (a_n, n) = (v.shape.agents, v.shape.num_actions);
            if v.shape.steps < window {
                return Err(TransitionError::WindowTooLong { window, steps: v.shape.steps });
            }
            let (t0, a) = (rng.random_range(0..=v.shape.steps - window), rng.random_range(0..a_n));
            let ob = shape.obs_len * shape.obs_dtype.size();
            let obs = |row: usize| &v.obs_bytes()[row * ob..(row + 1) * ob];
            for t in 0..window {
                let j = (t0 + t) * a_n + a;
                w.set_step(t, i, v.episode_ids()[j], obs(j), v.actions()[j], v.rewards()[j], v.flags()[j], &v.mu()[j * n..(j + 1) * n], &v.q()[j * n..(j + 1) * n]);
            }
            // The window's last step.
            let j = (t0 + window - 1) * a_n + a;
            let flags = v.flags()[j];
            let next = if flags & FLAG_TRUNCATED != 0 && flags & FLAG_DONE == 0 { j } else { j + a_n };
            w.set_bootstrap_obs(i, obs(next));
            ids.push(v.agent_ids()[a]);
            target.get_or_insert(v.header.target_id);
        }
        w.set_agent_ids(&ids);
        w.set_meta(target.unwrap_or(0), 0, 0);
        Ok(())
    }

    /// A chunk of the target in `mask` (one bit), chosen with probability ∝ its steps: one of that
    /// target's stored steps drawn uniformly, its chunk found by binary search. O(log chunks).
    fn pick(&self, mask: u64, rng: &mut impl Rng) -> Option<&StoredChunk> {
        let t = self.targets.get(&mask.trailing_zeros())?;
        let &(first, _, _) = t.chunks.front()?;
        let step = rng.random_range(first..t.inserted);
        let i = t.chunks.partition_point(|&(start, _, steps)| start + steps as u64 <= step);
        self.chunks.get((t.chunks[i].1 - self.evicted) as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opr_proto::traj::{ObsDtype, FLAG_DONE};
    use rand::{rngs::StdRng, SeedableRng};

    /// A chunk of 2 agents × 3 steps whose observation at (t, a) is [k, t, a] (f32), reward k·10 + t,
    /// action a; step 1 of agent 0 is a time-out, step 2 of agent 1 a terminal step.
    fn chunk(k: u32, target: u32) -> AlignedBuf {
        let shape = TrajShape { agents: 2, steps: 3, obs_len: 3, obs_dtype: ObsDtype::F32, num_actions: 2, state_len: 0 };
        let mut buf = AlignedBuf::zeroed(shape.total_len());
        let mut w = TrajWriter::new(buf.as_mut_bytes(), TrajKind::Chunk, shape).unwrap();
        w.set_meta(target, 0, 0);
        w.set_agent_ids(&[100 + k, 200 + k]);
        for t in 0..3 {
            for a in 0..2 {
                let flags = match (t, a) {
                    (1, 0) => FLAG_TRUNCATED,
                    (2, 1) => FLAG_DONE,
                    _ => 0,
                };
                w.set_step(t, a, 1, &[k as f32, t as f32, a as f32], a as u8, (k * 10 + t as u32) as f32, flags, &[0.5, 0.5], &[0.0, 0.0]);
            }
        }
        for a in 0..2 {
            w.set_bootstrap_obs(a, &[k as f32, 3.0, a as f32]);
        }
        buf
    }

    fn push(t: &mut TransitionTable, k: u32, target: u32) {
        let b = chunk(k, target);
        t.push(&TrajView::parse(b.as_bytes(), &Expect::any()).unwrap());
    }

    fn sample(t: &TransitionTable, mask: u64, count: usize, seed: u64) -> Result<AlignedBuf, TransitionError> {
        sample_windows(t, mask, count, 1, seed)
    }

    fn sample_windows(t: &TransitionTable, mask: u64, count: usize, window: usize, seed: u64) -> Result<AlignedBuf, TransitionError> {
        let shape = t.sample_shape(count, window).ok_or(TransitionError::Empty)?;
        let mut buf = AlignedBuf::zeroed(shape.total_len());
        t.sample_into(mask, count, window, &mut StdRng::seed_from_u64(seed), buf.as_mut_bytes())?;
        Ok(buf)
    }

    #[test]
    fn a_sampled_transition_is_a_stored_step_with_its_next_observation() {
        let mut t = TransitionTable::new(1000);
        assert_eq!(sample(&t, 1, 4, 1).unwrap_err(), TransitionError::Empty);
        for k in 0..3 {
            push(&mut t, k, 0);
        }
        let buf = sample(&t, 1, 256, 7).unwrap();
        let v = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
        assert_eq!((v.shape.agents, v.shape.steps), (256, 1));
        let obs = v.obs_f32();
        let (mut timeouts, mut terminals) = (0, 0);
        for i in 0..256 {
            let (s, s2) = (&obs[i * 3..i * 3 + 3], &obs[(256 + i) * 3..(256 + i) * 3 + 3]);
            let (k, step, a) = (s[0], s[1], s[2]);
            assert_eq!(v.actions()[i] as f32, a);
            assert_eq!(v.rewards()[i], k * 10.0 + step);
            assert_eq!(v.agent_ids()[i], if a == 0.0 { 100 } else { 200 } + k as u32);
            if v.flags()[i] == FLAG_TRUNCATED {
                // A time-out's next observation is the next episode's: s′ = s stands in.
                assert_eq!((step, a), (1.0, 0.0));
                assert_eq!(s2, s);
                timeouts += 1;
            } else {
                terminals += (v.flags()[i] == FLAG_DONE) as usize;
                assert_eq!(s2, &[k, step + 1.0, a][..]);
            }
        }
        // 18 stored steps, one time-out and one terminal in each chunk: about 256/6 of each.
        assert!((20..70).contains(&timeouts) && (20..70).contains(&terminals), "{timeouts} {terminals}");
    }

    #[test]
    fn the_oldest_chunks_go_first_and_sampling_is_uniform_over_what_is_kept() {
        let mut t = TransitionTable::new(12);
        for k in 0..5 {
            push(&mut t, k, 0);
        }
        // 6 steps a chunk, at most 12 kept: chunks 3 and 4.
        assert_eq!((t.steps(), t.inserted), (12, 30));
        let buf = sample(&t, 1, 4000, 3).unwrap();
        let v = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
        let from_3 = (0..4000).filter(|&i| v.obs_f32()[i * 3] == 3.0).count();
        assert!(v.obs_f32().chunks(3).take(4000).all(|o| o[0] == 3.0 || o[0] == 4.0));
        assert!((1800..2200).contains(&from_3), "{from_3}");
    }

    #[test]
    fn a_target_of_one_chunk_among_many_is_still_sampled_and_eviction_keeps_each_targets_index() {
        let mut t = TransitionTable::new(60);
        for k in 0..40 {
            push(&mut t, k, if k == 37 { 3 } else { 0 });
        }
        // 10 chunks of 6 steps kept (30..39): one of target 3 among nine of target 0.
        let v3 = sample(&t, 1 << 3, 50, 1).unwrap();
        assert!(TrajView::parse(v3.as_bytes(), &Expect::any()).unwrap().obs_f32().chunks(3).take(50).all(|o| o[0] == 37.0));
        let v0 = sample(&t, 1, 500, 2).unwrap();
        assert!(TrajView::parse(v0.as_bytes(), &Expect::any()).unwrap().obs_f32().chunks(3).take(500).all(|o| (30.0..40.0).contains(&o[0]) && o[0] != 37.0));
        for k in 40..60 {
            push(&mut t, k, 0);
        }
        assert_eq!(sample(&t, 1 << 3, 5, 3).unwrap_err(), TransitionError::Empty, "target 3's only chunk was evicted");
    }

    #[test]
    fn only_the_targets_asked_for_are_sampled() {
        let mut t = TransitionTable::new(1000);
        push(&mut t, 1, 0);
        push(&mut t, 2, 3);
        let buf = sample(&t, 1 << 3, 100, 5).unwrap();
        let v = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
        assert_eq!(v.header.target_id, 3);
        assert!(v.obs_f32().chunks(3).take(100).all(|o| o[0] == 2.0));
        assert_eq!(sample(&t, 1 << 5, 10, 5).unwrap_err(), TransitionError::Empty);
    }

    #[test]
    fn a_window_is_consecutive_steps_of_one_agent_with_the_observation_after_its_last() {
        let mut t = TransitionTable::new(1000);
        for k in 0..3 {
            push(&mut t, k, 0);
        }
        let buf = sample_windows(&t, 1, 300, 2, 9).unwrap();
        let v = TrajView::parse(buf.as_bytes(), &Expect::any()).unwrap();
        assert_eq!((v.shape.agents, v.shape.steps), (300, 2));
        let obs = v.obs_f32();
        let row = |t: usize, i: usize| &obs[(t * 300 + i) * 3..(t * 300 + i) * 3 + 3];
        let mut starts = [0usize; 3];
        for i in 0..300 {
            let (k, first, a) = (row(0, i)[0], row(0, i)[1], row(0, i)[2]);
            // The same chunk and agent, steps first and first + 1 of the stored three.
            assert_eq!(row(1, i), &[k, first + 1.0, a][..]);
            assert_eq!(v.rewards()[300 + i], k * 10.0 + first + 1.0);
            starts[first as usize] += 1;
            let last_flags = v.flags()[300 + i];
            // After the last step: the stored next row, or s itself after a time-out.
            let after = if last_flags == FLAG_TRUNCATED { row(1, i).to_vec() } else { vec![k, first + 2.0, a] };
            assert_eq!(row(2, i), &after[..]);
        }
        // A window of 2 in 3 steps starts at step 0 or 1, never 2.
        assert!(starts[2] == 0 && starts[0] > 100 && starts[1] > 100, "{starts:?}");
        assert_eq!(sample_windows(&t, 1, 4, 4, 1).unwrap_err(), TransitionError::WindowTooLong { window: 4, steps: 3 });
    }
}
