//! The forward pass of a network without memory for an actor's few rows, on plain slices. An
//! actor steps 16 agents at a time: candle's forward is a dozen tensor ops (each allocating, with
//! its own dispatch) over a [16, ·] batch, which costs more than the arithmetic in a small network
//! (CartPole's 64 × 64 MLP). [`Inference`] holds the same weights as the [`ActorCritic`] it was
//! taken from, the wide layers transposed once (each input's weights one contiguous row, so an
//! output row is a sum of weight rows, over the non-zero inputs only in the first layer), and is
//! taken again whenever those weights change. Its results equal candle's forward up to the order
//! of the sums (tested within 1e-5).

use crate::dense::Linear;
use crate::net::ActorCritic;
use crate::sparse::SparseRows;
use candle_core::Result;

/// Outputs summed at a time: 64 f32 are 8 AVX2 registers, so a block's sums stay in registers
/// while the inputs stream in (as in [`crate::sparse`]).
const BLOCK: usize = 64;

/// Layers of fewer outputs (the heads) take a dot product per output instead.
const DOTS_BELOW: usize = 16;

/// One linear layer as an actor's forward pass reads it.
struct Layer {
    inputs: usize,
    outputs: usize,
    /// `weights` is [inputs, outputs] (input i's weights are row i): the first layer, read by
    /// its non-zero inputs, and a wide one. Otherwise [outputs, inputs], candle's layout.
    transposed: bool,
    weights: Vec<f32>,
    /// [outputs] (zeros when the layer has none).
    bias: Vec<f32>,
}

impl Layer {
    fn of(layer: &Linear, first: bool) -> Result<Self> {
        let (outputs, inputs) = layer.weight().dims2()?;
        let mut weights: Vec<f32> = layer.weight().flatten_all()?.to_vec1()?;
        let transposed = first || outputs >= DOTS_BELOW;
        if transposed {
            weights = (0..inputs * outputs).map(|k| weights[(k % outputs) * inputs + k / outputs]).collect();
        }
        let bias = match layer.bias() {
            Some(b) => b.to_vec1()?,
            None => vec![0.0; outputs],
        };
        Ok(Self { inputs, outputs, transposed, weights, bias })
    }

    /// `out` = bias + Σ value · (input index's weights) over the (index, value) pairs, a block of
    /// outputs at a time (a transposed layer's).
    #[inline(always)]
    fn sums(&self, entries: impl Iterator<Item = (usize, f32)> + Clone, out: &mut [f32]) {
        let n = self.outputs;
        let mut c = 0;
        while c + BLOCK <= n {
            let mut acc: [f32; BLOCK] = self.bias[c..c + BLOCK].try_into().expect("BLOCK values");
            for (i, v) in entries.clone() {
                let w: &[f32; BLOCK] = self.weights[i * n + c..][..BLOCK].try_into().expect("BLOCK values");
                for (a, &w) in acc.iter_mut().zip(w) {
                    *a += v * w;
                }
            }
            out[c..c + BLOCK].copy_from_slice(&acc);
            c += BLOCK;
        }
        if c < n {
            let rest = &mut out[c..n];
            rest.copy_from_slice(&self.bias[c..n]);
            for (i, v) in entries {
                for (a, &w) in rest.iter_mut().zip(&self.weights[i * n + c..(i + 1) * n]) {
                    *a += v * w;
                }
            }
        }
    }

    /// `out` = bias + W·x for a dense `x`: a transposed layer by [`Layer::sums`], another by a
    /// dot product per output.
    #[inline(always)]
    fn forward(&self, x: &[f32], out: &mut [f32]) {
        if self.transposed {
            return self.sums(x.iter().copied().enumerate(), out);
        }
        for (o, (w, b)) in out.iter_mut().zip(self.weights.chunks_exact(self.inputs).zip(&self.bias)) {
            *o = b + dot(w, x);
        }
    }
}

/// Σ a·b in 8 lanes (which vectorise), then the lanes added.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let rest: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            lanes[k] += x[k] * y[k];
        }
    }
    lanes.iter().sum::<f32>() + rest
}

/// π and Q of an [`ActorCritic`] without memory, for a few rows at a time.
pub struct Inference {
    fc1: Layer,
    fc2: Layer,
    policy: Layer,
    q: Layer,
    /// The critic's own fc1 and fc2 (`learner.critic_torso = "separate"`).
    critic: Option<(Layer, Layer)>,
    /// A dueling head's V (`learner.dqn.dueling`).
    q_value: Option<Layer>,
}

impl Inference {
    /// The network's weights as they are now; `None` for a network with memory (its state
    /// update stays candle's).
    pub fn of(net: &ActorCritic) -> Result<Option<Self>> {
        let Some(l) = net.dense_layers() else { return Ok(None) };
        let critic = match l.critic {
            Some((c1, c2)) => Some((Layer::of(c1, true)?, Layer::of(c2, false)?)),
            None => None,
        };
        let q_value = l.q_value.map(|v| Layer::of(v, false)).transpose()?;
        Ok(Some(Self { fc1: Layer::of(l.fc1, true)?, fc2: Layer::of(l.fc2, false)?, policy: Layer::of(l.policy, false)?, q: Layer::of(l.q, false)?, critic, q_value }))
    }

    /// π(·|s) and Q(s,·) of every row of `x`, each [rows × actions] row-major into `pi` and `q`.
    pub fn forward(&self, x: &SparseRows, pi: &mut Vec<f32>, q: &mut Vec<f32>) -> Result<()> {
        if x.width() != self.fc1.inputs {
            candle_core::bail!("rows of {} inputs for a network of {}", x.width(), self.fc1.inputs);
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA, checked just above.
            unsafe { self.forward_avx2(x, pi, q) };
            return Ok(());
        }
        self.forward_any(x, pi, q);
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_avx2(&self, x: &SparseRows, pi: &mut Vec<f32>, q: &mut Vec<f32>) {
        self.forward_any(x, pi, q)
    }

    #[inline(always)]
    fn forward_any(&self, x: &SparseRows, pi: &mut Vec<f32>, q: &mut Vec<f32>) {
        let n = self.policy.outputs;
        let (mut h1, mut h2) = (vec![0.0; self.fc1.outputs], vec![0.0; self.fc2.outputs]);
        let (mut g1, mut g2) = match &self.critic {
            Some((c1, c2)) => (vec![0.0; c1.outputs], vec![0.0; c2.outputs]),
            None => (Vec::new(), Vec::new()),
        };
        pi.resize(x.rows() * n, 0.0);
        q.resize(x.rows() * n, 0.0);
        for r in 0..x.rows() {
            // The first layer's input is mostly zeros for a camera: its non-zero values only.
            self.fc1.sums(x.row(r), &mut h1);
            crate::tanh::tanh_in_place(&mut h1);
            self.fc2.forward(&h1, &mut h2);
            crate::tanh::tanh_in_place(&mut h2);
            let logits = &mut pi[r * n..(r + 1) * n];
            self.policy.forward(&h2, logits);
            softmax_in_place(logits);
            let critic_features = match &self.critic {
                None => &h2,
                Some((c1, c2)) => {
                    c1.sums(x.row(r), &mut g1);
                    crate::tanh::tanh_in_place(&mut g1);
                    c2.forward(&g1, &mut g2);
                    crate::tanh::tanh_in_place(&mut g2);
                    &g2
                }
            };
            let q_row = &mut q[r * n..(r + 1) * n];
            self.q.forward(critic_features, q_row);
            if let Some(v) = &self.q_value {
                let mut value = [0.0f32];
                v.forward(critic_features, &mut value);
                let mean = q_row.iter().sum::<f32>() / n as f32;
                q_row.iter_mut().for_each(|a| *a += value[0] - mean);
            }
        }
    }
}

/// exp(log_softmax(x)), as candle's `log_softmax` then `exp` compute it.
#[inline(always)]
fn softmax_in_place(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let log_sum = x.iter().map(|v| (v - max).exp()).sum::<f32>().ln();
    for v in x.iter_mut() {
        *v = (*v - max - log_sum).exp();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::{CriticTorso, HaseConfig, Memory, Model, NetConfig};

    /// Observations of `rows` agents: a camera's depth bytes and class ids where the network has
    /// one, then varied plain values.
    fn observations(c: &NetConfig, rows: usize) -> Vec<f32> {
        let rays = c.camera_cols * c.camera_rows;
        (0..rows * c.obs_len)
            .map(|k| {
                let (row, at) = (k / c.obs_len, k % c.obs_len);
                let byte = if at < rays { (at * 7 + row * 31) % 256 } else if at < 2 * rays { (at / 5 + row) % 23 } else { (row * 13 + at * 5) % 7 };
                if rays > 0 { byte as f32 / 255.0 } else { byte as f32 / 3.0 - 1.0 }
            })
            .collect()
    }

    /// CartPole's, pointgoal's and objnav's shapes of network (then with a critic torso of its
    /// own, a dueling Q head, both): [`Inference`] against candle's forward on the same 16 rows, and again after
    /// new weights.
    #[test]
    fn inference_equals_the_candle_forward() {
        let objnav = NetConfig { obs_len: 32 * 12 * 2 + 1, num_actions: 6, num_targets: 10, hidden: 128, camera_cols: 32, camera_rows: 12, camera_classes: 20, prev_action: true, target_in_obs: false, memory: Memory::None, hase: HaseConfig::default(), critic_torso: CriticTorso::Shared, dueling: false };
        let separate = |c: NetConfig| NetConfig { critic_torso: CriticTorso::Separate, ..c };
        let dueling = |c: NetConfig| NetConfig { dueling: true, ..c };
        let nets = [NetConfig::mlp(4, 2, 1, 64), NetConfig::mlp(28, 4, 3, 64), NetConfig::mlp(5, 3, 2, 12), objnav, separate(NetConfig::mlp(28, 4, 3, 64)), separate(objnav), dueling(NetConfig::mlp(28, 4, 3, 64)), dueling(separate(objnav))];
        for (k, net) in nets.into_iter().enumerate() {
            let model = Model::new(net, 3 + k as u64).unwrap();
            let obs = observations(&net, 16);
            let targets: Vec<u32> = (0..16).map(|r| r % net.num_targets as u32).collect();
            for round in 0..2 {
                if round == 1 {
                    let w: Vec<f32> = model.flat_params().unwrap().iter().enumerate().map(|(i, w)| w + 0.01 * ((i % 7) as f32 - 3.0)).collect();
                    model.load_flat(&w).unwrap();
                }
                let fast = Inference::of(&model.net).unwrap().expect("no memory");
                let (mut pi, mut q) = (Vec::new(), Vec::new());
                fast.forward(&model.encode(&obs, &targets).unwrap(), &mut pi, &mut q).unwrap();
                let heads = model.net.forward(&model.input(&obs, &targets).unwrap()).unwrap();
                let (want_pi, want_q): (Vec<f32>, Vec<f32>) = (heads.pi.flatten_all().unwrap().to_vec1().unwrap(), heads.q.flatten_all().unwrap().to_vec1().unwrap());
                for (got, want) in [(&pi, &want_pi), (&q, &want_q)] {
                    assert_eq!(got.len(), want.len());
                    for (g, w) in got.iter().zip(want.iter()) {
                        assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "net {k} round {round}: {g} against {w}");
                    }
                }
            }
        }
        let gru = NetConfig { memory: Memory::Gru, ..NetConfig::mlp(4, 2, 1, 8) };
        assert!(Inference::of(&Model::new(gru, 1).unwrap().net).unwrap().is_none(), "a network with memory keeps candle's step");
    }
}
