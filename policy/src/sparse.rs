//! The first layer over a mostly-zero input. objnav's pooled camera cells hold a depth and at most
//! four class counts out of 1 + classes values each (objnav: at most 5 of 21), so most of the
//! ≈ 2000 inputs are zero.
//! candle's dense matmul multiplies every zero, and its backward also forms the input's gradient,
//! which nothing reads: three dense [rows, inputs] × [inputs, hidden] products per update, most of
//! an objnav update's work. These two ops touch only the non-zero inputs.

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

/// x·Wᵀ for data x [rows, n] (mostly zeros) and weights W [h, n] → [rows, h]. Its backward gives
/// W's gradient only: x is an input, never a variable, so no gradient is formed for it.
pub struct SparseInputMatmul;

/// gᵀ·x for g [rows, h] and x [rows, n] (mostly zeros) → [h, n]: the gradient of W above.
struct SparseWeightGrad;

fn f32_rows<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<(&'a [f32], usize, usize)> {
    let CpuStorage::F32(data) = s else { bail!("{op}: f32 tensors only") };
    let (rows, cols) = l.shape().dims2()?;
    match l.contiguous_offsets() {
        Some((start, end)) => Ok((&data[start..end], rows, cols)),
        None => bail!("{op}: contiguous tensors only"),
    }
}

/// [r, c] row-major → [c, r] row-major.
fn transpose(m: &[f32], r: usize, c: usize) -> Vec<f32> {
    let mut t = vec![0.0; r * c];
    for (i, row) in m.chunks_exact(c).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            t[j * r + i] = v;
        }
    }
    t
}

/// For every non-zero x[b, i] of x [rows, n]: out[b] += x[b, i] · table[i] (`by_input`: the
/// forward product, table [n, h]), or out[i] += x[b, i] · table[b] (the weight gradient, table
/// [rows, h]). Rows of `table` and `out` are h wide, so each non-zero input is one axpy.
#[inline(always)]
fn accumulate(x: &[f32], n: usize, table: &[f32], out: &mut [f32], h: usize, by_input: bool) {
    for (b, row) in x.chunks_exact(n).enumerate() {
        // The non-zero columns as bits, 64 inputs at a time, without a branch per input: a test
        // per input mispredicts often at objnav's density (at most 5 of a cell's 21 values non-zero).
        for (word, chunk) in row.chunks(64).enumerate() {
            let mut bits = chunk.iter().enumerate().fold(0u64, |bits, (j, &v)| bits | ((v != 0.0) as u64) << j);
            while bits != 0 {
                let i = word * 64 + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                let (from, to) = if by_input { (i, b) } else { (b, i) };
                for (o, &t) in out[to * h..][..h].iter_mut().zip(&table[from * h..][..h]) {
                    *o += row[i] * t;
                }
            }
        }
    }
}

/// [`accumulate`] compiled for AVX2 (8 lanes, against SSE2's 4), which every x86-64 CPU of the
/// last decade has; the dense product it replaces (gemm) picks AVX2 at run time too.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn accumulate_avx2(x: &[f32], n: usize, table: &[f32], out: &mut [f32], h: usize, by_input: bool) {
    accumulate(x, n, table, out, h, by_input)
}

fn accumulate_fastest(x: &[f32], n: usize, table: &[f32], out: &mut [f32], h: usize, by_input: bool) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { accumulate_avx2(x, n, table, out, h, by_input) };
    }
    accumulate(x, n, table, out, h, by_input)
}

impl CustomOp2 for SparseInputMatmul {
    fn name(&self) -> &'static str {
        "sparse-input-matmul"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, rows, n) = f32_rows(s1, l1, self.name())?;
        let (w, h, wn) = f32_rows(s2, l2, self.name())?;
        if wn != n {
            bail!("{}: {n} inputs against a weight of {wn} columns", self.name());
        }
        // One contiguous row of h weights per input, so each non-zero input is one axpy.
        let wt = transpose(w, h, n);
        let mut y = vec![0.0; rows * h];
        accumulate_fastest(x, n, &wt, &mut y, h, true);
        Ok((CpuStorage::F32(y), Shape::from((rows, h))))
    }

    fn bwd(&self, x: &Tensor, _w: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dw = grad.contiguous()?.apply_op2_no_bwd(&x.contiguous()?, &SparseWeightGrad)?;
        Ok((None, Some(dw)))
    }
}

impl CustomOp2 for SparseWeightGrad {
    fn name(&self) -> &'static str {
        "sparse-weight-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (g, rows, h) = f32_rows(s1, l1, self.name())?;
        let (x, x_rows, n) = f32_rows(s2, l2, self.name())?;
        if x_rows != rows {
            bail!("{}: {rows} gradient rows against {x_rows} input rows", self.name());
        }
        // dWᵀ[i] += x[b, i] · g[b]: accumulated by input, then turned into W's [h, n].
        let mut dwt = vec![0.0; n * h];
        accumulate_fastest(x, n, g, &mut dwt, h, false);
        Ok((CpuStorage::F32(transpose(&dwt, n, h)), Shape::from((h, n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn the_sparse_product_and_its_weight_gradient_equal_the_dense_ones() {
        let dev = Device::Cpu;
        let (rows, n, h) = (9, 70, 6);
        let mut state = 7u64;
        let mut draw = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 40) as f32) / ((1u64 << 24) as f32) * 2.0 - 1.0
        };
        // Mostly zeros, as in objnav's camera cells; one row all zeros.
        let x: Vec<f32> = (0..rows * n).map(|k| if k < n { 0.0 } else { let u = draw(); if u.abs() < 0.2 { 5.0 * u } else { 0.0 } }).collect();
        assert!(x.iter().any(|&v| v != 0.0));
        let x = Tensor::from_vec(x, (rows, n), &dev).unwrap();
        let w = Var::from_vec((0..h * n).map(|_| draw()).collect::<Vec<f32>>(), (h, n), &dev).unwrap();
        let r = Tensor::from_vec((0..rows * h).map(|_| draw()).collect::<Vec<f32>>(), (rows, h), &dev).unwrap();
        let run = |y: Tensor| {
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), g.get(w.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap())
        };
        let (y_dense, dw_dense) = run(x.matmul(&w.as_tensor().t().unwrap()).unwrap());
        let (y_sparse, dw_sparse) = run(x.apply_op2(w.as_tensor(), SparseInputMatmul).unwrap());
        for (a, b) in y_dense.iter().zip(&y_sparse).chain(dw_dense.iter().zip(&dw_sparse)) {
            assert!((a - b).abs() < 1e-5 * (1.0 + a.abs()), "{a} against {b}");
        }
        assert!(dw_sparse.iter().any(|&v| v != 0.0));
    }
}
