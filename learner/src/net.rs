//! The network: a shared torso with a policy head π(a|s) and a Q head Q(s,·); V(s) = Σ_a π(a|s) Q(s,a).
//!
//! Parameters have stable names (`torso.fc1`, `policy`, `q`, …) and travel as one flat f32 vector in
//! name order, so the actor's inference copy and the learner's training copy load the same weights.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{linear, Linear, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

/// Architecture of the actor-critic network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// Observation features per step (after decoding u8 to f32).
    pub obs_len: usize,
    pub num_actions: usize,
    /// With more than one target, a one-hot target id is appended to the input.
    pub num_targets: usize,
    /// Width of the two torso layers.
    pub hidden: usize,
}

impl NetConfig {
    pub fn input_len(&self) -> usize {
        self.obs_len + if self.num_targets > 1 { self.num_targets } else { 0 }
    }

    /// Identifies the architecture on the params topic (FNV-1a of the dimensions).
    pub fn arch_hash(&self) -> u32 {
        let mut h: u32 = 0x811c_9dc5;
        for v in [self.obs_len, self.num_actions, self.num_targets, self.hidden] {
            for b in (v as u64).to_le_bytes() {
                h = (h ^ b as u32).wrapping_mul(0x0100_0193);
            }
        }
        h
    }
}

/// Outputs of one forward pass over a batch of B states.
pub struct Heads {
    /// [B, N] log π(·|s).
    pub log_pi: Tensor,
    /// [B, N] π(·|s).
    pub pi: Tensor,
    /// [B, N] Q(s,·).
    pub q: Tensor,
}

impl Heads {
    /// [B] V(s) = Σ_a π(a|s) Q(s,a).
    pub fn value(&self) -> Result<Tensor> {
        (&self.pi * &self.q)?.sum(D::Minus1)
    }
}

pub struct ActorCritic {
    pub config: NetConfig,
    fc1: Linear,
    fc2: Linear,
    policy: Linear,
    q: Linear,
}

impl ActorCritic {
    pub fn new(config: NetConfig, vb: VarBuilder) -> Result<Self> {
        let h = config.hidden;
        Ok(Self {
            config,
            fc1: linear(config.input_len(), h, vb.pp("torso.fc1"))?,
            fc2: linear(h, h, vb.pp("torso.fc2"))?,
            policy: linear(h, config.num_actions, vb.pp("policy"))?,
            q: linear(h, config.num_actions, vb.pp("q"))?,
        })
    }

    /// `x`: [B, input_len].
    pub fn forward(&self, x: &Tensor) -> Result<Heads> {
        let h = self.fc1.forward(x)?.tanh()?;
        let h = self.fc2.forward(&h)?.tanh()?;
        let logits = self.policy.forward(&h)?;
        let log_pi = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let pi = log_pi.exp()?;
        let q = self.q.forward(&h)?;
        Ok(Heads { log_pi, pi, q })
    }
}

/// A network with its variables, on the CPU.
pub struct Model {
    pub varmap: VarMap,
    pub net: ActorCritic,
    pub device: Device,
}

impl Model {
    /// Fresh weights. `seed` makes the initialisation reproducible.
    pub fn new(config: NetConfig, seed: u64) -> Result<Self> {
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let net = ActorCritic::new(config, vb)?;
        let model = Self { varmap, net, device };
        // candle's CPU initialisers cannot be seeded: draw the weights from our own generator so
        // two processes with one seed agree (uniform ±1/√fan_in, biases 0).
        let n = model.num_params();
        let mut state = seed ^ 0x9e37_79b9_7f4a_7c15;
        let mut flat = model.flat_params()?;
        let names = model.sorted_vars();
        let mut at = 0;
        for (_, var) in names {
            let shape = var.dims().to_vec();
            let count: usize = shape.iter().product();
            let fan_in = if shape.len() == 2 { shape[1] } else { shape[0] };
            let bound = if shape.len() == 2 { (1.0 / fan_in as f64).sqrt() as f32 } else { 0.0 };
            for w in &mut flat[at..at + count] {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let u = ((state >> 40) as f32) / ((1u64 << 24) as f32);
                *w = (2.0 * u - 1.0) * bound;
            }
            at += count;
        }
        debug_assert_eq!(at, n);
        model.load_flat(&flat)?;
        Ok(model)
    }

    /// The variables by name, in name order.
    pub fn sorted_vars(&self) -> Vec<(String, candle_core::Var)> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut vars: Vec<(String, candle_core::Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    pub fn num_params(&self) -> usize {
        self.sorted_vars().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// All weights in name order. O(params).
    pub fn flat_params(&self) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(self.num_params());
        for (_, v) in self.sorted_vars() {
            out.extend(v.as_tensor().flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Loads weights written by [`Model::flat_params`] of the same architecture.
    pub fn load_flat(&self, flat: &[f32]) -> Result<()> {
        let mut at = 0;
        for (name, v) in self.sorted_vars() {
            let n = v.elem_count();
            if at + n > flat.len() {
                candle_core::bail!("flat parameters too short at {name}: {} < {}", flat.len(), at + n);
            }
            v.set(&Tensor::from_slice(&flat[at..at + n], v.dims(), &self.device)?)?;
            at += n;
        }
        if at != flat.len() {
            candle_core::bail!("flat parameters too long: {} > {at}", flat.len());
        }
        Ok(())
    }

    /// Builds the network input [B, input_len] from f32 observations and target ids.
    pub fn input(&self, obs: &[f32], targets: &[u32]) -> Result<Tensor> {
        let c = self.net.config;
        let b = targets.len();
        if c.num_targets <= 1 {
            return Tensor::from_slice(obs, (b, c.obs_len), &self.device);
        }
        let mut x = Vec::with_capacity(b * c.input_len());
        for (row, &t) in obs.chunks_exact(c.obs_len).zip(targets) {
            x.extend_from_slice(row);
            x.extend((0..c.num_targets).map(|i| if i == t as usize { 1.0 } else { 0.0 }));
        }
        Tensor::from_vec(x, (b, c.input_len()), &self.device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> NetConfig {
        NetConfig { obs_len: 4, num_actions: 2, num_targets: 1, hidden: 8 }
    }

    #[test]
    fn flat_roundtrip_and_same_seed_same_weights() {
        let a = Model::new(cfg(), 3).unwrap();
        let b = Model::new(cfg(), 3).unwrap();
        let c = Model::new(cfg(), 4).unwrap();
        assert_eq!(a.flat_params().unwrap(), b.flat_params().unwrap());
        assert_ne!(a.flat_params().unwrap(), c.flat_params().unwrap());
        c.load_flat(&a.flat_params().unwrap()).unwrap();
        assert_eq!(a.flat_params().unwrap(), c.flat_params().unwrap());
        assert!(a.load_flat(&[0.0; 3]).is_err());
    }

    #[test]
    fn policy_is_a_distribution() {
        let m = Model::new(cfg(), 1).unwrap();
        let x = m.input(&[0.1, -0.2, 0.3, 0.0, 1.0, 1.0, 1.0, 1.0], &[0, 0]).unwrap();
        let h = m.net.forward(&x).unwrap();
        for row in h.pi.to_vec2::<f32>().unwrap() {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
        assert_eq!(h.value().unwrap().dims(), &[2]);
    }
}
