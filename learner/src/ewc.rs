//! Elastic weight consolidation (Kirkpatrick et al.), a baseline of the curriculum.
//!
//! At the end of a target, the diagonal Fisher information is estimated from ∇log π(a|s) with
//! a ~ π(·|s) on that target's states (per state, squared); the penalty is λ/2·Σ F(θ − θ*)².
//! Offline EWC keeps one (F, θ*) anchor per finished target; online EWC (Schwarz et al.) keeps one,
//! F ← γ·F + F_new and θ* ← θ.

use crate::net::Model;
use candle_core::{Result, Tensor, Var};
use rand::Rng;

/// Diagonal Fisher and the weights it was taken at, per variable in name order.
struct Anchor {
    fisher: Vec<Tensor>,
    theta: Vec<Tensor>,
}

pub struct Ewc {
    pub lambda: f64,
    /// Online EWC with this decay γ; `None`: offline (an anchor per target).
    pub online_gamma: Option<f64>,
    anchors: Vec<Anchor>,
}

impl Ewc {
    pub fn new(lambda: f64, online_gamma: Option<f64>) -> Self {
        Self { lambda, online_gamma, anchors: Vec::new() }
    }

    pub fn anchors(&self) -> usize {
        self.anchors.len()
    }

    /// The anchors as named tensors for a checkpoint: `ewc.<k>.fisher.<var>`, `ewc.<k>.theta.<var>`
    /// (`var_names` in name order, as [`Model::sorted_vars`]).
    pub fn to_tensors(&self, var_names: &[String]) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (k, a) in self.anchors.iter().enumerate() {
            for ((name, f), th) in var_names.iter().zip(&a.fisher).zip(&a.theta) {
                out.push((format!("ewc.{k}.fisher.{name}"), f.clone()));
                out.push((format!("ewc.{k}.theta.{name}"), th.clone()));
            }
        }
        out
    }

    /// Replaces the anchors with `count` read by `get(key, variable name)` (keys as
    /// [`Ewc::to_tensors`] writes them).
    pub fn load_tensors<E>(&mut self, count: usize, var_names: &[String], mut get: impl FnMut(&str, &str) -> std::result::Result<Tensor, E>) -> std::result::Result<(), E> {
        let mut anchors = Vec::with_capacity(count);
        for k in 0..count {
            let (mut fisher, mut theta) = (Vec::new(), Vec::new());
            for name in var_names {
                fisher.push(get(&format!("ewc.{k}.fisher.{name}"), name)?);
                theta.push(get(&format!("ewc.{k}.theta.{name}"), name)?);
            }
            anchors.push(Anchor { fisher, theta });
        }
        self.anchors = anchors;
        Ok(())
    }

    /// Estimates the Fisher on `states` (decoded observations, one row each, with their targets)
    /// and adds it as an anchor at the current weights. Returns the mean Fisher value. O(states · net).
    pub fn consolidate(&mut self, model: &Model, obs: &[f32], targets: &[u32], rng: &mut impl Rng) -> Result<f64> {
        let vars: Vec<Var> = model.sorted_vars().into_iter().map(|(_, v)| v).collect();
        let mut fisher: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().zeros_like()).collect::<Result<_>>()?;
        let o = model.net.config.obs_len;
        let n = targets.len().max(1);
        for (row, &t) in obs.chunks_exact(o).zip(targets) {
            let heads = model.net.forward(&model.input(row, &[t])?)?;
            let pi: Vec<f32> = heads.pi.flatten_all()?.to_vec1()?;
            let u: f32 = rng.random();
            let mut acc = 0.0;
            let a = pi.iter().position(|&p| {
                acc += p;
                u < acc
            });
            let a = a.unwrap_or(pi.len() - 1);
            let grads = heads.log_pi.flatten_all()?.get(a)?.backward()?;
            for (f, v) in fisher.iter_mut().zip(&vars) {
                if let Some(g) = grads.get(v.as_tensor()) {
                    *f = (&*f + g.sqr()?)?;
                }
            }
        }
        let fisher: Vec<Tensor> = fisher.into_iter().map(|f| f / n as f64).collect::<Result<_>>()?;
        let count: usize = fisher.iter().map(|f| f.elem_count()).sum();
        let mut total = 0.0f64;
        for f in &fisher {
            total += f.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let theta: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().detach().copy()).collect::<Result<_>>()?;
        match (self.online_gamma, self.anchors.first_mut()) {
            (Some(gamma), Some(old)) => {
                old.fisher = old.fisher.iter().zip(&fisher).map(|(o, f)| (o * gamma)? + f).collect::<Result<_>>()?;
                old.theta = theta;
            }
            _ => self.anchors.push(Anchor { fisher, theta }),
        }
        Ok(total / count.max(1) as f64)
    }

    /// λ/2·Σ_anchors Σ F(θ − θ*)² as a differentiable scalar, or `None` before the first anchor.
    pub fn penalty(&self, model: &Model) -> Result<Option<Tensor>> {
        if self.anchors.is_empty() {
            return Ok(None);
        }
        let vars: Vec<Var> = model.sorted_vars().into_iter().map(|(_, v)| v).collect();
        let mut sum: Option<Tensor> = None;
        for anchor in &self.anchors {
            for ((v, f), th) in vars.iter().zip(&anchor.fisher).zip(&anchor.theta) {
                let term = (f * (v.as_tensor() - th)?.sqr()?)?.sum_all()?;
                sum = Some(match sum {
                    Some(s) => (s + term)?,
                    None => term,
                });
            }
        }
        sum.map(|s| s * (self.lambda / 2.0)).transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::NetConfig;
    use rand::SeedableRng;

    #[test]
    fn penalty_is_zero_at_the_anchor_and_grows_away_from_it() {
        let model = Model::new(NetConfig::mlp(3, 2, 1, 4), 1).unwrap();
        let mut ewc = Ewc::new(10.0, None);
        assert!(ewc.penalty(&model).unwrap().is_none());
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mean_f = ewc.consolidate(&model, &[0.1, 0.2, 0.3, -0.3, 0.0, 1.0], &[0, 0], &mut rng).unwrap();
        assert!(mean_f > 0.0);
        let p0 = ewc.penalty(&model).unwrap().unwrap().to_scalar::<f32>().unwrap();
        assert!(p0.abs() < 1e-9);
        let mut w = model.flat_params().unwrap();
        for x in &mut w {
            *x += 0.1;
        }
        model.load_flat(&w).unwrap();
        let p1 = ewc.penalty(&model).unwrap().unwrap().to_scalar::<f32>().unwrap();
        // Σ F·0.01 · λ/2 with F's mean known: p1 = 5 · 0.01 · Σ F.
        let expected = 5.0 * 0.01 * mean_f * model.num_params() as f64;
        assert!((p1 as f64 - expected).abs() < 1e-4 * expected.max(1.0), "{p1} vs {expected}");
        // Online: a second consolidation keeps one anchor.
        let mut online = Ewc::new(1.0, Some(0.9));
        online.consolidate(&model, &[0.1, 0.2, 0.3], &[0], &mut rng).unwrap();
        online.consolidate(&model, &[0.1, 0.2, 0.3], &[0], &mut rng).unwrap();
        assert_eq!(online.anchors(), 1);
        ewc.consolidate(&model, &[0.1, 0.2, 0.3], &[0], &mut rng).unwrap();
        assert_eq!(ewc.anchors(), 2);
    }
}
