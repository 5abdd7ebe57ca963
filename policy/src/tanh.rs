//! tanh for the torso, as a rational function the compiler vectorises. candle's tanh calls libm's
//! `tanhf` once per value (through `expm1f`): 18 % of an objnav A2C update (`perf`, `opr bench
//! learner`), for two [rows, hidden] layers. This one is Eigen's `ptanh_float` (a 13/6 odd/even
//! polynomial ratio, clamped where tanh is ±1 in f32): within a few f32 ulps of tanh (tested).

use crate::sparse::f32_values;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

/// tanh(x), with its gradient.
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Tanh)
}

struct Tanh;

/// g · (1 − y²) for the gradient g of y = tanh(x): one pass instead of three tensor ops.
struct TanhGrad;

/// Eigen's coefficients (`generic_fast_tanh_float`).
const CLAMP: f32 = 7.905_311;
const ALPHA: [f32; 7] = [4.893_524_6e-3, 6.372_619_3e-4, 1.485_722_4e-5, 5.122_297e-8, -8.604_671_5e-11, 2.000_187_9e-13, -2.760_768_5e-16];
const BETA: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347e-4, 1.198_258_4e-6];

#[inline(always)]
fn tanh_one(v: f32) -> f32 {
    // `clamp` keeps NaN a NaN. No early return: both sides are computed and selected, which
    // vectorises.
    let x = v.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = ALPHA[6];
    for a in ALPHA[..6].iter().rev() {
        p = p * x2 + a;
    }
    let q = ((BETA[3] * x2 + BETA[2]) * x2 + BETA[1]) * x2 + BETA[0];
    // Tiny inputs: x itself (the ratio loses relative precision there).
    if v.abs() < 4e-4 { v } else { x * p / q }
}

/// tanh of every value of `xs`, in place; inlined, so it runs in its caller's instruction set.
#[inline(always)]
pub(crate) fn tanh_in_place(xs: &mut [f32]) {
    for v in xs.iter_mut() {
        *v = tanh_one(*v);
    }
}

fn tanh_slice(xs: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(xs) {
        *o = tanh_one(v);
    }
}

/// [`tanh_slice`] compiled for AVX2 + FMA (8 lanes); gemm picks them at run time too.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tanh_slice_avx2(xs: &[f32], out: &mut [f32]) {
    tanh_slice(xs, out)
}

fn tanh_fastest(xs: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0; xs.len()];
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA, checked just above.
        unsafe { tanh_slice_avx2(xs, &mut out) };
        return out;
    }
    tanh_slice(xs, &mut out);
    out
}

impl CustomOp1 for Tanh {
    fn name(&self) -> &'static str {
        "tanh-rational"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let xs = f32_values(s, l, self.name())?;
        Ok((CpuStorage::F32(tanh_fastest(xs)), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op2_no_bwd(&y.contiguous()?, &TanhGrad)?))
    }
}

impl CustomOp2 for TanhGrad {
    fn name(&self) -> &'static str {
        "tanh-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (g, y) = (f32_values(s1, l1, self.name())?, f32_values(s2, l2, self.name())?);
        if g.len() != y.len() {
            bail!("{}: {} gradient values against {} outputs", self.name(), g.len(), y.len());
        }
        Ok((CpuStorage::F32(g.iter().zip(y).map(|(&g, &y)| g * (1.0 - y * y)).collect()), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn it_is_within_a_few_ulps_of_tanh_everywhere() {
        let mut worst = 0.0f64;
        for k in -2_000_000..=2_000_000 {
            let v = k as f32 * 1e-5 * (1.0 + (k as f32).abs() * 1e-6);
            let exact = (v as f64).tanh();
            let err = (tanh_one(v) as f64 - exact).abs() / exact.abs().max(1e-30);
            worst = worst.max(err);
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        assert_eq!(tanh_one(50.0), 1.0);
        assert_eq!(tanh_one(-50.0), -1.0);
        assert!(tanh_one(f32::NAN).is_nan());
        assert_eq!(tanh_one(0.0), 0.0);
    }

    #[test]
    fn the_op_and_its_gradient_equal_candles_tanh() {
        let dev = Device::Cpu;
        let vals: Vec<f32> = (0..999).map(|k| (k as f32 - 499.0) * 0.021).collect();
        let x = Var::from_vec(vals.clone(), (27, 37), &dev).unwrap();
        let weights = Tensor::from_vec((0..999).map(|k| (k % 7) as f32 - 3.0).collect::<Vec<f32>>(), (27, 37), &dev).unwrap();
        let run = |y: Tensor| {
            let g = (&y * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            (y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), g.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap())
        };
        // Where tanh saturates (beyond the clamp) this gradient is 0 and candle's about 1e-6.
        let (y_ref, g_ref) = run(x.as_tensor().tanh().unwrap());
        let (y, g) = run(tanh(x.as_tensor()).unwrap());
        for (a, b) in y_ref.iter().zip(&y).chain(g_ref.iter().zip(&g)) {
            assert!((a - b).abs() < 2e-6 * (1.0 + a.abs()), "{a} against {b}");
        }
        // A transposed (strided) input is taken too.
        let t = tanh(&x.as_tensor().t().unwrap()).unwrap().t().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(t, y);
    }
}
