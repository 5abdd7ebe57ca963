//! The first layer over a mostly-zero input. objnav's pooled camera cells hold a depth and at most
//! four class counts out of 1 + classes values each (objnav: at most 5 of 21), so most of the
//! ≈ 2000 inputs are zero.
//! candle's dense matmul multiplies every zero, and its backward also forms the input's gradient,
//! which nothing reads: three dense [rows, inputs] × [inputs, hidden] products per update, most of
//! an objnav update's work. A learner's batch is therefore built as [`SparseRows`] (the non-zero
//! values only: no dense [rows, 2033] buffer to write and scan), and these two ops touch only them.

use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape};
use std::sync::Arc;

/// x·Wᵀ for rows x [rows, n] (mostly zeros) and weights W [h, n] → [rows, h]. Its backward gives
/// W's gradient: x is data, never a variable.
pub struct SparseInputMatmul {
    x: Arc<SparseRows>,
}

impl SparseInputMatmul {
    pub fn new(x: Arc<SparseRows>) -> Self {
        Self { x }
    }
}

/// gᵀ·x for g [rows, h] and x [rows, n] (mostly zeros) → [h, n]: the gradient of W above.
struct SparseWeightGrad {
    x: Arc<SparseRows>,
}

/// The values of a contiguous f32 CPU tensor, for the custom ops of this crate (`op` names the op
/// in the error).
pub(crate) fn f32_values<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else { bail!("{op}: f32 tensors only") };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{op}: contiguous tensors only"),
    }
}

/// [`f32_values`] of a matrix, with its rows and columns.
fn f32_rows<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<(&'a [f32], usize, usize)> {
    let (rows, cols) = l.shape().dims2()?;
    Ok((f32_values(s, l, op)?, rows, cols))
}

/// [r, c] row-major → [c, r] row-major.
fn transpose(m: &[f32], r: usize, c: usize) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { transpose_avx2(m, r, c) };
    }
    transpose_any(m, r, c)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn transpose_avx2(m: &[f32], r: usize, c: usize) -> Vec<f32> {
    transpose_any(m, r, c)
}

/// In 8 × 8 tiles of fixed size (registers, no bounds checks): a plain double loop writes every
/// value to another cache line (a [128, 2016] weight is 1 MB, L2's size on this machine).
#[inline(always)]
fn transpose_any(m: &[f32], r: usize, c: usize) -> Vec<f32> {
    const TILE: usize = 8;
    assert_eq!(m.len(), r * c, "a [{r}, {c}] matrix");
    // Not zeroed first (a 1 MB memset per forward pass): every value is written below.
    let mut t: Vec<f32> = Vec::with_capacity(r * c);
    let out = t.spare_capacity_mut();
    let (r_tiles, c_tiles) = (r / TILE * TILE, c / TILE * TILE);
    for i0 in (0..r_tiles).step_by(TILE) {
        for j0 in (0..c_tiles).step_by(TILE) {
            let tile: [[f32; TILE]; TILE] = std::array::from_fn(|a| m[(i0 + a) * c + j0..][..TILE].try_into().expect("TILE values"));
            for b in 0..TILE {
                for (o, row) in out[(j0 + b) * r + i0..][..TILE].iter_mut().zip(&tile) {
                    o.write(row[b]);
                }
            }
        }
    }
    // What the tiles left: the last columns of every row, and the last rows.
    for i in 0..r {
        for j in if i < r_tiles { c_tiles } else { 0 }..c {
            out[j * r + i].write(m[i * c + j]);
        }
    }
    // SAFETY: the tiles cover rows < r_tiles × columns < c_tiles and the loop above every other
    // (row, column), so all r·c values are initialised.
    unsafe { t.set_len(r * c) };
    t
}

/// The non-zero values of a matrix in groups: group g holds `index[starts[g]..starts[g + 1]]`
/// with their `value`s. By row (CSR: groups are rows, indices columns) or by column (CSC).
#[derive(Clone, Debug, PartialEq)]
struct NonZeros {
    starts: Vec<usize>,
    index: Vec<u32>,
    value: Vec<f32>,
}

/// Rows of `width` values, mostly zeros, as their non-zero values (columns ascending).
#[derive(Clone, Debug, PartialEq)]
pub struct SparseRows {
    width: usize,
    by_row: NonZeros,
}

impl SparseRows {
    /// No rows yet; room for `rows` rows of `values` non-zero values in all.
    pub fn with_capacity(width: usize, rows: usize, values: usize) -> Self {
        let mut starts = Vec::with_capacity(rows + 1);
        starts.push(0);
        Self { width, by_row: NonZeros { starts, index: Vec::with_capacity(values), value: Vec::with_capacity(values) } }
    }

    /// The rows of dense `x` [rows, width].
    pub fn from_dense(x: &[f32], width: usize) -> Self {
        let mut rows = Self::with_capacity(width, x.len() / width.max(1), x.len() / 4);
        for row in x.chunks_exact(width) {
            for (i, &v) in row.iter().enumerate() {
                rows.put(i, v);
            }
            rows.end_row();
        }
        rows
    }

    /// Appends value `v` at `column` to the row being built (columns ascending; zeros skipped).
    #[inline]
    pub fn put(&mut self, column: usize, v: f32) {
        debug_assert!(column < self.width, "column {column} of {}", self.width);
        debug_assert!(self.by_row.index.len() == *self.by_row.starts.last().expect("a start") || (*self.by_row.index.last().expect("a value") as usize) < column, "columns ascending");
        if v != 0.0 {
            self.by_row.index.push(column as u32);
            self.by_row.value.push(v);
        }
    }

    /// Ends the row built by [`SparseRows::put`].
    pub fn end_row(&mut self) {
        self.by_row.starts.push(self.by_row.index.len());
    }

    pub fn rows(&self) -> usize {
        self.by_row.starts.len() - 1
    }

    /// Row `r`'s non-zero values as (column, value), columns ascending.
    #[inline]
    pub fn row(&self, r: usize) -> impl Iterator<Item = (usize, f32)> + Clone + '_ {
        let span = self.by_row.starts[r]..self.by_row.starts[r + 1];
        self.by_row.index[span.clone()].iter().map(|&i| i as usize).zip(self.by_row.value[span].iter().copied())
    }

    pub fn width(&self) -> usize {
        self.width
    }

    /// The rows written out, zeros included: [rows, width] row-major.
    pub fn to_dense(&self) -> Vec<f32> {
        let mut x = vec![0.0; self.rows() * self.width];
        for (row, span) in x.chunks_exact_mut(self.width).zip(self.by_row.starts.windows(2)) {
            for (&i, &v) in self.by_row.index[span[0]..span[1]].iter().zip(&self.by_row.value[span[0]..span[1]]) {
                row[i as usize] = v;
            }
        }
        x
    }
}

impl NonZeros {
    /// The same values by column (rows ascending within a column): a counting sort of `self`
    /// taken by row, over `n` columns.
    fn by_column(&self, n: usize) -> Self {
        let mut starts = vec![0usize; n + 1];
        for &i in &self.index {
            starts[i as usize + 1] += 1;
        }
        for i in 0..n {
            starts[i + 1] += starts[i];
        }
        let mut next = starts[..n].to_vec();
        let (mut index, mut value) = (vec![0u32; self.index.len()], vec![0.0f32; self.index.len()]);
        for (b, span) in self.starts.windows(2).enumerate() {
            for k in span[0]..span[1] {
                let at = &mut next[self.index[k] as usize];
                (index[*at], value[*at]) = (b as u32, self.value[k]);
                *at += 1;
            }
        }
        Self { starts, index, value }
    }
}

/// Columns of `out` summed at a time: 64 f32 are 8 AVX2 registers, so a group's sum stays in
/// registers while its entries stream in, and `out` is written once.
const BLOCK: usize = 64;

/// Where [`gather_sums`] puts group g's sum: row g of an [groups, h] output, or column g of an
/// [h, groups] one.
#[derive(Clone, Copy)]
enum SumsAs {
    Rows,
    Columns,
}

/// For every group g of `nz`: Σ value · table[index] (rows of `table` h wide) into `out`, laid out
/// as `layout` says. The forward product is x by row over Wᵀ [n, h] into [rows, h]; W's gradient
/// x by column over g [rows, h] into [h, n] (a column's 64-value block goes to 64 lines, which
/// the next 15 columns fill: no [n, h] buffer and transpose).
#[inline(always)]
fn gather_sums(nz: &NonZeros, table: &[f32], h: usize, out: &mut [f32], layout: SumsAs) {
    let groups = nz.starts.len() - 1;
    let mut store = |g: usize, c: usize, sums: &[f32]| match layout {
        SumsAs::Rows => out[g * h + c..][..sums.len()].copy_from_slice(sums),
        SumsAs::Columns => {
            for (j, &v) in sums.iter().enumerate() {
                out[(c + j) * groups + g] = v;
            }
        }
    };
    for (g, span) in nz.starts.windows(2).enumerate() {
        let entries = || nz.index[span[0]..span[1]].iter().zip(&nz.value[span[0]..span[1]]);
        let mut c = 0;
        while c + BLOCK <= h {
            let mut acc = [0.0f32; BLOCK];
            for (&i, &v) in entries() {
                let t: &[f32; BLOCK] = table[i as usize * h + c..][..BLOCK].try_into().expect("BLOCK values");
                for (a, &t) in acc.iter_mut().zip(t) {
                    *a += v * t;
                }
            }
            store(g, c, &acc);
            c += BLOCK;
        }
        if c < h {
            let mut rest = [0.0f32; BLOCK];
            let rest = &mut rest[..h - c];
            for (&i, &v) in entries() {
                for (a, &t) in rest.iter_mut().zip(&table[i as usize * h + c..][..h - c]) {
                    *a += v * t;
                }
            }
            store(g, c, rest);
        }
    }
}

/// [`gather_sums`] compiled for AVX2 (8 lanes, against SSE2's 4), which every x86-64 CPU of the
/// last decade has; the dense product it replaces (gemm) picks AVX2 at run time too.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn gather_sums_avx2(nz: &NonZeros, table: &[f32], h: usize, out: &mut [f32], layout: SumsAs) {
    gather_sums(nz, table, h, out, layout)
}

fn gather_sums_fastest(nz: &NonZeros, table: &[f32], h: usize, out: &mut [f32], layout: SumsAs) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { gather_sums_avx2(nz, table, h, out, layout) };
    }
    gather_sums(nz, table, h, out, layout)
}

impl CustomOp1 for SparseInputMatmul {
    fn name(&self) -> &'static str {
        "sparse-input-matmul"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (w, h, n) = f32_rows(s, l, self.name())?;
        if n != self.x.width {
            bail!("{}: rows of {} inputs against a weight of {n} columns", self.name(), self.x.width);
        }
        // One contiguous row of h weights per input, so each non-zero input adds one row.
        let wt = transpose(w, h, n);
        let rows = self.x.rows();
        let mut y = vec![0.0; rows * h];
        gather_sums_fastest(&self.x.by_row, &wt, h, &mut y, SumsAs::Rows);
        Ok((CpuStorage::F32(y), Shape::from((rows, h))))
    }

    fn bwd(&self, _w: &candle_core::Tensor, _y: &candle_core::Tensor, grad: &candle_core::Tensor) -> Result<Option<candle_core::Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&SparseWeightGrad { x: self.x.clone() })?))
    }
}

impl CustomOp1 for SparseWeightGrad {
    fn name(&self) -> &'static str {
        "sparse-weight-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (g, rows, h) = f32_rows(s, l, self.name())?;
        if rows != self.x.rows() {
            bail!("{}: {rows} gradient rows against {} input rows", self.name(), self.x.rows());
        }
        // dW[·, i] = Σ_b x[b, i] · g[b]: summed by input, written as W's column i.
        let n = self.x.width;
        let mut dw = vec![0.0; h * n];
        gather_sums_fastest(&self.x.by_row.by_column(n), g, h, &mut dw, SumsAs::Columns);
        Ok((CpuStorage::F32(dw), Shape::from((h, n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor, Var};

    #[test]
    fn the_sparse_product_and_its_weight_gradient_equal_the_dense_ones() {
        // 6: narrower than a block; 130: two blocks and a rest.
        for h in [6, 130] {
            sparse_equals_dense(h);
        }
    }

    #[test]
    fn transpose_moves_every_value_tiles_and_edges() {
        for (r, c) in [(1, 1), (8, 8), (9, 17), (16, 130), (3, 5)] {
            let m: Vec<f32> = (0..r * c).map(|k| k as f32).collect();
            let t = transpose(&m, r, c);
            for i in 0..r {
                for j in 0..c {
                    assert_eq!(t[j * r + i], m[i * c + j], "{r} × {c} at ({i}, {j})");
                }
            }
        }
    }

    fn sparse_equals_dense(h: usize) {
        let dev = Device::Cpu;
        let (rows, n) = (9, 70);
        let mut state = 7u64;
        let mut draw = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 40) as f32) / ((1u64 << 24) as f32) * 2.0 - 1.0
        };
        // Mostly zeros, as in objnav's camera cells; one row all zeros.
        let x: Vec<f32> = (0..rows * n).map(|k| if k < n { 0.0 } else { let u = draw(); if u.abs() < 0.2 { 5.0 * u } else { 0.0 } }).collect();
        assert!(x.iter().any(|&v| v != 0.0));
        let sparse = Arc::new(SparseRows::from_dense(&x, n));
        assert_eq!(sparse.to_dense(), x);
        let x = Tensor::from_vec(x, (rows, n), &dev).unwrap();
        let w = Var::from_vec((0..h * n).map(|_| draw()).collect::<Vec<f32>>(), (h, n), &dev).unwrap();
        let r = Tensor::from_vec((0..rows * h).map(|_| draw()).collect::<Vec<f32>>(), (rows, h), &dev).unwrap();
        let run = |y: Tensor| {
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), g.get(w.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap())
        };
        let (y_dense, dw_dense) = run(x.matmul(&w.as_tensor().t().unwrap()).unwrap());
        let (y_sparse, dw_sparse) = run(w.as_tensor().apply_op1(SparseInputMatmul::new(sparse)).unwrap());
        for (a, b) in y_dense.iter().zip(&y_sparse).chain(dw_dense.iter().zip(&dw_sparse)) {
            assert!((a - b).abs() < 1e-5 * (1.0 + a.abs()), "{a} against {b}");
        }
        assert!(dw_sparse.iter().any(|&v| v != 0.0));
    }
}
