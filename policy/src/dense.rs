//! A linear layer computed as one gemm from the bias rows, whose bias gradient is a plain column
//! sum. candle's `broadcast_add` of the bias is differentiated as a reduction over the broadcast
//! rows through its generic strided reducer, a few ns per value: 27 % of a CartPole A2C update
//! (`perf`, `opr bench learner`). The layer's variables and initialisation stay candle_nn's
//! (`linear`), so checkpoints and params keep their names and values.

use crate::sparse::f32_values;
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;

/// y = x·Wᵀ + b.
#[derive(Clone, Debug)]
pub struct Linear(candle_nn::Linear);

/// candle_nn's `linear(in, out, vb)`: the same variables, the same initialisation.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear(candle_nn::linear(in_dim, out_dim, vb)?))
}

impl Linear {
    pub fn weight(&self) -> &Tensor {
        self.0.weight()
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.0.bias()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match (x.dims().len(), self.0.bias()) {
            // A single row (EWC's Fisher, one agent's step) keeps candle's product: with the fused
            // op a resumed EWC run's penalties left the uninterrupted run's in their last bits
            // (learner/tests/resume.rs), though the op's values and gradients agree with candle's
            // and repeat bit for bit here; the cause is not found. Batches of 2 rows or more pass.
            (2, Some(b)) if x.dim(0)? > 1 => x.contiguous()?.apply_op3(&self.0.weight().contiguous()?, &b.contiguous()?, Affine),
            (2, Some(b)) => add_bias(&x.matmul(&self.0.weight().t()?)?, b),
            _ => self.0.forward(x),
        }
    }
}

/// x [rows, in] · Wᵀ [in, out] + b [out] as one gemm that starts from the bias rows: candle's
/// matmul and then a bias op wrote a zeroed product and a copy of it (a fifth of a CartPole
/// update, `perf`). Its gradients are candle's matmuls and the bias's column sums.
struct Affine;

impl candle_core::CustomOp3 for Affine {
    fn name(&self) -> &'static str {
        "affine"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let ((rows, k), (n, k2)) = (l1.shape().dims2()?, l2.shape().dims2()?);
        let (x, w, b) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?, f32_values(s3, l3, self.name())?);
        if k != k2 || b.len() != n {
            bail!("{}: rows of {k} against a weight [{n}, {k2}] and a bias of {}", self.name(), b.len());
        }
        let mut y: Vec<f32> = Vec::with_capacity(rows * n);
        for _ in 0..rows {
            y.extend_from_slice(b);
        }
        if rows > 0 && n > 0 && k > 0 {
            let threads = candle_core::utils::get_num_threads();
            let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
            // SAFETY: y is [rows, n], x [rows, k] and w [n, k], all contiguous (f32_values), with
            // the strides given: y row-major, x row-major, Wᵀ's (kk, j) at w[j·k + kk].
            unsafe {
                gemm::gemm(rows, n, k, y.as_mut_ptr(), 1, n as isize, true, x.as_ptr(), 1, k as isize, w.as_ptr(), k as isize, 1, 1.0f32, 1.0f32, false, false, false, parallelism);
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((rows, n))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        Ok((Some(grad.matmul(w)?), Some(grad.t()?.matmul(x)?), Some(grad.apply_op1_no_bwd(&ColumnSums)?)))
    }
}

/// y [rows, h] + b [h] on every row; its backward gives b the column sums of the gradient.
pub fn add_bias(y: &Tensor, b: &Tensor) -> Result<Tensor> {
    y.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
}

struct AddBias;

/// The column sums of g [rows, h]: the bias's gradient.
struct ColumnSums;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "add-bias"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (rows, h) = l1.shape().dims2()?;
        let (y, b) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        if b.len() != h {
            bail!("{}: a bias of {} against rows of {h}", self.name(), b.len());
        }
        let mut out = y.to_vec();
        for row in out.chunks_exact_mut(h.max(1)) {
            for (o, &b) in row.iter_mut().zip(b) {
                *o += b;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((rows, h))))
    }

    fn bwd(&self, _y: &Tensor, _b: &Tensor, _out: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.clone()), Some(grad.contiguous()?.apply_op1_no_bwd(&ColumnSums)?)))
    }
}

impl candle_core::CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, h) = l.shape().dims2()?;
        let g = f32_values(s, l, self.name())?;
        let mut sums = vec![0.0f32; h];
        for row in g.chunks_exact(h.max(1)) {
            for (s, &v) in sums.iter_mut().zip(row) {
                *s += v;
            }
        }
        Ok((CpuStorage::F32(sums), Shape::from(h)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    #[test]
    fn the_layer_and_its_gradients_equal_candles() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let ours = linear(5, 3, vb.pp("l")).unwrap();
        let theirs = candle_nn::Linear::new(ours.weight().clone(), ours.bias().cloned());
        let x = Var::from_vec((0..35).map(|k| (k as f32 * 0.37).sin()).collect::<Vec<f32>>(), (7, 5), &dev).unwrap();
        let r = Tensor::from_vec((0..21).map(|k| (k % 5) as f32 - 2.0).collect::<Vec<f32>>(), (7, 3), &dev).unwrap();
        let run = |y: Tensor| {
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let flat = |t: &Tensor| g.get(t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let vars = varmap.all_vars();
            let params: Vec<Vec<f32>> = vars.iter().map(|v| flat(v.as_tensor())).collect();
            (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), flat(x.as_tensor()), params)
        };
        let (y_a, gx_a, gp_a) = run(ours.forward(x.as_tensor()).unwrap());
        let (y_b, gx_b, gp_b) = run(theirs.forward(x.as_tensor()).unwrap());
        let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-5 * (1.0 + a.abs()));
        assert!(close(&y_a, &y_b) && close(&gx_a, &gx_b), "outputs or input gradients differ");
        assert_eq!(gp_a.len(), 2);
        for (a, b) in gp_a.iter().zip(&gp_b) {
            assert!(close(a, b), "{a:?} against {b:?}");
        }
        assert!(gp_a.iter().all(|g| g.iter().any(|&v| v != 0.0)));
    }
}
