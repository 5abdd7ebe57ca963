//! ACKTR (Wu et al. 2017): A2C's losses, stepped by K-FAC's natural gradient for every linear layer
//! with a KL-limited step size. Per layer, Kronecker factors A = E[ā āᵀ] of its input (with a 1 for
//! the bias) and G = E[g gᵀ] of the back-propagated gradient at its output are running averages;
//! their damped inverses are refreshed every `inverse_every` updates; the step is
//! Δ = G⁻¹ ∇ A⁻¹ per layer, scaled by min(1, √(δ / (η² Σ ⟨Δ, ∇⟩))) so the KL of one update stays
//! near δ, with momentum. The output gradients come from zero "taps" added to each layer's
//! pre-activation (their gradient is ∂L/∂s) of ACKTR's sampled Fisher loss: −log π(a) of the
//! actions the actors drew from π, plus the critic's squared distance to itself plus unit Gaussian
//! noise (a second backward pass; the noise is seeded by the update count, so a resumed run draws
//! the same).

use crate::a2c::{Adam, A2c, RolloutBatch, UpdateStats};
use crate::algorithm::{Algorithm, AlgorithmKind, LossGuard, Penalty};
use crate::checkpoint::{CheckpointMeta, CheckpointTensors};
use crate::error::LearnerError;
use crate::net::Model;
use candle_core::{Tensor, Var};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// `[learner.acktr]`; γ, the value weight and the entropy weight are `learner.a2c`'s.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcktrConfig {
    /// η, the step size before the KL limit.
    pub lr: f64,
    /// δ: the most KL (under the K-FAC model) one update may move the policy.
    pub kl_clip: f64,
    /// λ, Tikhonov damping of the factors (split between A and G by the trace ratio π).
    pub damping: f64,
    /// Weight of the old factors in the running averages.
    pub stats_decay: f64,
    /// Updates between refreshes of the factors' inverses.
    pub inverse_every: u64,
    pub momentum: f64,
}

impl Default for AcktrConfig {
    fn default() -> Self {
        Self { lr: 0.25, kl_clip: 0.01, damping: 0.01, stats_decay: 0.95, inverse_every: 10, momentum: 0.9 }
    }
}

/// One layer's K-FAC state: factors, their damped inverses, the momentum of its step.
struct LayerState {
    /// As `opr_policy::net::ActorCritic::tapped_layers` names it (checkpoint keys).
    name: &'static str,
    weight: Var,
    bias: Var,
    a: DMatrix<f32>,
    g: DMatrix<f32>,
    a_inv: DMatrix<f32>,
    g_inv: DMatrix<f32>,
    /// [out, in + 1]: the weight's step and, in the last column, the bias's.
    velocity: DMatrix<f32>,
}

pub struct Acktr {
    /// A2C's losses and hyperparameters (its Adam is not stepped).
    a2c: A2c,
    config: AcktrConfig,
    layers: Vec<LayerState>,
    /// Updates taken (the inverses' refresh clock; checkpointed).
    updates: u64,
    /// `learner.lr_schedule`'s factor on `config.lr`.
    lr_factor: f64,
}

fn dims(v: &Var) -> (usize, usize) {
    let d = v.dims();
    (d[0], d.get(1).copied().unwrap_or(1))
}

/// A row-major [rows, cols] tensor as a matrix.
fn matrix(t: &Tensor) -> candle_core::Result<DMatrix<f32>> {
    let (r, c) = t.dims2()?;
    Ok(DMatrix::from_row_slice(r, c, &t.flatten_all()?.to_vec1::<f32>()?))
}

/// The inverse of a symmetric positive definite `m + damping·I` (Cholesky), or the inverse of the
/// damping alone where `m` is not positive definite enough.
fn damped_inverse(m: &DMatrix<f32>, damping: f32) -> DMatrix<f32> {
    let n = m.nrows();
    let d = m + DMatrix::<f32>::identity(n, n) * damping;
    d.cholesky().map(|c| c.inverse()).unwrap_or_else(|| DMatrix::<f32>::identity(n, n) / damping)
}

/// K-FAC's natural gradient of one layer: G⁻¹ ∇ A⁻¹.
pub fn natural_gradient(grad: &DMatrix<f32>, a_inv: &DMatrix<f32>, g_inv: &DMatrix<f32>) -> DMatrix<f32> {
    g_inv * grad * a_inv
}

/// The KL limit's scale of a step η·Δ: min(1, √(δ / (η² Σ ⟨Δ, ∇⟩))).
pub fn kl_scale(lr: f64, kl_clip: f64, v_f_v: f64) -> f64 {
    if v_f_v <= 0.0 { 1.0 } else { (kl_clip / (lr * lr * v_f_v)).sqrt().min(1.0) }
}

/// The rows of a batch's forward pass that are steps (each rollout's last row is its bootstrap state).
fn step_rows(batch: &RolloutBatch, dev: &candle_core::Device) -> candle_core::Result<Tensor> {
    let t_n = batch.steps;
    let rows: Vec<u32> = (0..batch.rollouts).flat_map(|b| (0..t_n).map(move |t| (b * (t_n + 1) + t) as u32)).collect();
    let n = rows.len();
    Tensor::from_vec(rows, n, dev)
}

impl Acktr {
    pub fn new(a2c: A2c, config: AcktrConfig, model: &Model) -> Result<Self, LearnerError> {
        let vars: HashMap<String, Var> = model.sorted_vars().into_iter().collect();
        let var = |name: String| vars.get(&name).cloned().ok_or_else(|| LearnerError::Usage(format!("ACKTR: the network has no variable {name}")));
        let tapped = model.net.tapped_layers();
        if let Some(name) = vars.keys().find(|v| !tapped.iter().any(|l| v.strip_prefix(l).is_some_and(|rest| rest == ".weight" || rest == ".bias"))) {
            return Err(LearnerError::Usage(format!("ACKTR: variable {name} is in no layer K-FAC preconditions, so it would never be stepped")));
        }
        let layers = model
            .net
            .tapped_layers()
            .into_iter()
            .map(|l| {
                let (weight, bias) = (var(format!("{l}.weight"))?, var(format!("{l}.bias"))?);
                let (out, inp) = dims(&weight);
                let eye = |n| DMatrix::<f32>::identity(n, n);
                Ok(LayerState { name: l, weight, bias, a: eye(inp + 1), g: eye(out), a_inv: eye(inp + 1), g_inv: eye(out), velocity: DMatrix::zeros(out, inp + 1) })
            })
            .collect::<Result<Vec<_>, LearnerError>>()?;
        Ok(Self { a2c, config, layers, updates: 0, lr_factor: 1.0 })
    }

    /// Folds this batch's factors into the running averages: `inputs[l]` [rows, in], `out_grads[l]`
    /// [rows, out] = ∂L/∂s (of the mean loss, so scaled by the rows to per-row gradients).
    fn accumulate(&mut self, inputs: &[Tensor], out_grads: &[Tensor]) -> candle_core::Result<()> {
        let decay = self.config.stats_decay as f32;
        for ((layer, x), g) in self.layers.iter_mut().zip(inputs).zip(out_grads) {
            let rows = x.dims2()?.0;
            let x = matrix(&Tensor::cat(&[x, &Tensor::ones((rows, 1), candle_core::DType::F32, x.device())?], 1)?)?;
            let g = matrix(g)? * rows as f32;
            let (a_new, g_new) = (x.transpose() * &x / rows as f32, g.transpose() * &g / rows as f32);
            layer.a = &layer.a * decay + a_new * (1.0 - decay);
            layer.g = &layer.g * decay + g_new * (1.0 - decay);
        }
        Ok(())
    }

    /// ACKTR's sampled Fisher loss over the batch's steps: −mean log π(a_t) (the actions were drawn
    /// from the behaviour policy, ≈ π) − mean (c − sg(c + ε))², ε ~ N(0, 1), with c the critic's
    /// estimate (`learner.a2c.critic`: Q(s,a) or V(s)).
    fn fisher_loss(&self, (log_pi, pi, q): &(Tensor, Tensor, Tensor), batch: &RolloutBatch) -> candle_core::Result<Tensor> {
        let (dev, rows) = (log_pi.device(), step_rows(batch, log_pi.device())?);
        let n = rows.dims1()?;
        let actions = Tensor::from_slice(&batch.actions, (n, 1), dev)?;
        let log_pi_a = log_pi.index_select(&rows, 0)?.gather(&actions, 1)?.squeeze(1)?;
        let (pi, q) = (pi.index_select(&rows, 0)?, q.index_select(&rows, 0)?);
        let c = self.a2c.config.critic.estimate(&pi, &q, q.gather(&actions, 1)?.squeeze(1)?)?;
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0xf15e ^ self.updates);
        let noise: Vec<f32> = (0..n).map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng)).collect();
        let sample = (c.detach() + Tensor::from_vec(noise, n, dev)?)?;
        log_pi_a.mean_all()?.neg()? - (c - sample)?.sqr()?.mean_all()?
    }

    /// Damped inverses with the damping split by π = √((tr A / dim A) / (tr G / dim G)).
    fn refresh_inverses(&mut self) {
        let root = (self.config.damping as f32).sqrt();
        for l in &mut self.layers {
            let (ta, tg) = (l.a.trace() / l.a.nrows() as f32, l.g.trace() / l.g.nrows() as f32);
            let pi = if ta > 0.0 && tg > 0.0 { (ta / tg).sqrt() } else { 1.0 };
            l.a_inv = damped_inverse(&l.a, pi * root);
            l.g_inv = damped_inverse(&l.g, root / pi);
        }
    }

    /// The KL-limited natural-gradient step with momentum, from each layer's gradient.
    fn step(&mut self, grads: &candle_core::backprop::GradStore) -> candle_core::Result<f32> {
        let mut nat = Vec::with_capacity(self.layers.len());
        let (mut v_f_v, mut sq) = (0.0f64, 0.0f64);
        for l in &self.layers {
            let (out, inp) = dims(&l.weight);
            let (Some(gw), Some(gb)) = (grads.get(l.weight.as_tensor()), grads.get(l.bias.as_tensor())) else {
                nat.push(None);
                continue;
            };
            let mut grad = DMatrix::<f32>::zeros(out, inp + 1);
            grad.view_mut((0, 0), (out, inp)).copy_from(&matrix(gw)?);
            grad.set_column(inp, &nalgebra::DVector::from_vec(gb.to_vec1::<f32>()?));
            let delta = natural_gradient(&grad, &l.a_inv, &l.g_inv);
            v_f_v += grad.dot(&delta) as f64;
            sq += grad.norm_squared() as f64;
            nat.push(Some(delta));
        }
        // As baselines' K-FAC, the KL limit is taken at the scheduled rate.
        let lr = self.config.lr * self.lr_factor;
        let scale = kl_scale(lr, self.config.kl_clip, v_f_v) as f32;
        let (lr, momentum) = (lr as f32, self.config.momentum as f32);
        for (l, delta) in self.layers.iter_mut().zip(nat) {
            let Some(delta) = delta else { continue };
            // As baselines' ACKTR: a momentum optimiser of step η(1 − μ) on the scaled natural gradient.
            l.velocity = &l.velocity * momentum + delta * (lr * (1.0 - momentum) * scale);
            let (out, inp) = dims(&l.weight);
            let w = matrix(l.weight.as_tensor())? - l.velocity.view((0, 0), (out, inp));
            let b = nalgebra::DVector::from_vec(l.bias.to_vec1::<f32>()?) - l.velocity.column(inp);
            l.weight.set(&Tensor::from_vec(w.transpose().as_slice().to_vec(), (out, inp), l.weight.device())?)?;
            l.bias.set(&Tensor::from_vec(b.as_slice().to_vec(), out, l.bias.device())?)?;
        }
        Ok(sq.sqrt() as f32)
    }
}

impl Algorithm for Acktr {
    fn kind(&self) -> AlgorithmKind {
        AlgorithmKind::Acktr
    }

    fn on_policy(&mut self, model: &Model, batch: &RolloutBatch, penalty: &Penalty, guard: &LossGuard) -> Result<UpdateStats, LearnerError> {
        let penalty = penalty()?;
        let (mut taps, mut inputs, mut outputs) = (Vec::new(), Vec::new(), None);
        let (loss, mut stats) = self.a2c.loss_with(model, batch, |x| {
            let (heads, layer_inputs, layer_taps) = model.net.forward_tapped(x)?;
            (inputs, taps, outputs) = (layer_inputs, layer_taps, Some((heads.log_pi.clone(), heads.pi.clone(), heads.q.clone())));
            Ok(heads)
        })?;
        guard("on-policy loss", stats.loss)?;
        let outputs = outputs.expect("the loss ran the forward pass");
        let fisher = self.fisher_loss(&outputs, batch)?;
        let log_pi = &outputs.0;
        let fisher_grads = fisher.backward()?;
        // The factors of the rows the Fisher loss averages over: the steps, not the bootstrap rows.
        let rows = step_rows(batch, log_pi.device())?;
        let out_grads: Vec<Tensor> = taps.iter().map(|t| fisher_grads.get(t.as_tensor()).cloned().unwrap_or_else(|| t.as_tensor().zeros_like().expect("zeros"))).collect::<Vec<_>>();
        let pick = |ts: &[Tensor]| ts.iter().map(|t| t.index_select(&rows, 0)).collect::<candle_core::Result<Vec<_>>>();
        self.accumulate(&pick(&inputs)?, &pick(&out_grads)?)?;
        let total = match penalty {
            Some(p) => (&loss + p)?,
            None => loss,
        };
        let grads = total.backward()?;
        if self.updates % self.config.inverse_every == 0 {
            self.refresh_inverses();
        }
        self.updates += 1;
        stats.grad_norm = self.step(&grads)?;
        self.a2c.track_floors(&stats);
        Ok(stats)
    }

    fn set_lr_factor(&mut self, factor: f64) {
        self.lr_factor = factor;
    }

    fn optimiser(&self) -> &Adam {
        &self.a2c.opt
    }

    fn save(&self, tensors: &mut HashMap<String, Tensor>, meta: &mut CheckpointMeta) {
        self.a2c.save(tensors, meta);
        let t = |m: &DMatrix<f32>| Tensor::from_vec(m.transpose().as_slice().to_vec(), (m.nrows(), m.ncols()), &candle_core::Device::Cpu).expect("a matrix fits");
        for l in &self.layers {
            let name = l.name;
            for (part, m) in [("a", &l.a), ("g", &l.g), ("a_inv", &l.a_inv), ("g_inv", &l.g_inv), ("velocity", &l.velocity)] {
                tensors.insert(format!("kfac.{name}.{part}"), t(m));
            }
        }
        tensors.insert("kfac.updates".into(), Tensor::from_vec(vec![self.updates as f32], 1, &candle_core::Device::Cpu).expect("a scalar"));
    }

    fn load(&mut self, tensors: &CheckpointTensors, meta: &CheckpointMeta, model: &Model) -> Result<(), LearnerError> {
        self.a2c.load(tensors, meta, model)?;
        for l in &mut self.layers {
            let name = l.name;
            for (part, m) in [("a", &mut l.a), ("g", &mut l.g), ("a_inv", &mut l.a_inv), ("g_inv", &mut l.g_inv), ("velocity", &mut l.velocity)] {
                let t = tensors.get(&format!("kfac.{name}.{part}"), &[m.nrows(), m.ncols()])?;
                *m = matrix(&t)?;
            }
        }
        self.updates = tensors.get("kfac.updates", &[1])?.to_vec1::<f32>()?[0] as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_network_with_a_layer_kfac_does_not_precondition_is_refused_by_name() {
        let config = crate::config::LearnerConfig::default();
        let ok = Model::new(crate::net::NetConfig { critic_torso: crate::net::CriticTorso::Separate, ..crate::net::NetConfig::mlp(3, 2, 1, 4) }, 1).unwrap();
        assert!(crate::algorithm::make(crate::algorithm::AlgorithmKind::Acktr, &ok, &config, 1).is_ok());
        let dueling = Model::new(crate::net::NetConfig { dueling: true, ..crate::net::NetConfig::mlp(3, 2, 1, 4) }, 1).unwrap();
        let e = crate::algorithm::make(crate::algorithm::AlgorithmKind::Acktr, &dueling, &config, 1).err().expect("refused").to_string();
        assert!(e.contains("q_value"), "{e}");
    }

    #[test]
    fn a_kfac_preconditioned_gradient_by_hand() {
        // One layer, 1 output, input [x, 1]: A = [[2, 1], [1, 1]], G = [[4]], ∇ = [[1, 1]].
        let a_inv = DMatrix::from_row_slice(2, 2, &[2.0f32, 1.0, 1.0, 1.0]).try_inverse().unwrap();
        let g_inv = DMatrix::from_row_slice(1, 1, &[0.25f32]);
        let grad = DMatrix::from_row_slice(1, 2, &[1.0f32, 1.0]);
        // A⁻¹ = [[1, −1], [−1, 2]]: ∇A⁻¹ = [0, 1]; times G⁻¹ = 1/4.
        let d = natural_gradient(&grad, &a_inv, &g_inv);
        assert!((d[(0, 0)] - 0.0).abs() < 1e-6 && (d[(0, 1)] - 0.25).abs() < 1e-6, "{d}");
        // ⟨Δ, ∇⟩ = 0.25: at η = 1, δ = 0.01 the step is scaled by √(0.01 / 0.25) = 0.2.
        assert!((kl_scale(1.0, 0.01, grad.dot(&d) as f64) - 0.2).abs() < 1e-6);
        assert_eq!(kl_scale(0.1, 0.01, 0.25), 1.0);
    }

    #[test]
    fn a_damped_inverse_inverts_and_survives_a_singular_factor() {
        let m = DMatrix::from_row_slice(2, 2, &[3.0f32, 1.0, 1.0, 2.0]);
        let inv = damped_inverse(&m, 0.0);
        assert!(((&m * &inv) - DMatrix::<f32>::identity(2, 2)).norm() < 1e-5);
        let singular = DMatrix::from_row_slice(2, 2, &[-1.0f32, 0.0, 0.0, 0.0]);
        assert!(damped_inverse(&singular, 0.5).iter().all(|x| x.is_finite()));
    }
}
