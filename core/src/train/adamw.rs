//! The optimizer's arithmetic per variable: the gradient's squared norm, AdamW's moments
//! and weight update, and the EMA, updating the tensors in place.
//!
//! Written op by op with candle's tensor arithmetic, one step of a variable is fourteen
//! elementwise passes, each into a freshly allocated tensor of the variable's size (for
//! the paper preset's 35.75M parameters, about 2 GB written per step before the model
//! computes anything). On the CPU in f32 the same arithmetic runs here as four in-place
//! passes (the two moments, the weight, the EMA) and the squared norm as a read-only sum,
//! none of them allocating. Each pass evaluates exactly the expressions of the op-by-op
//! version, in the same order and precision (candle's `x * c` is `x * c + 0` in f32), so
//! both give the same bits; [`step_reference`] is that version, kept for other devices
//! and as the tests' reference.

use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Tensor, Var};
use rayon::prelude::*;

use crate::error::Result;
use crate::nn::cpu::{F32s, f32_slice, f32_slice_mut};

/// Elements per parallel task (below this a pass runs on the calling thread).
const CHUNK: usize = 1 << 15;

/// One AdamW step's constants (shared by every variable of the step).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Hyper {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub lr: f64,
    /// Bias corrections `1 / (1 - beta^n)`.
    pub scale_m: f64,
    pub scale_v: f64,
    /// Global-norm clipping factor (1 = none).
    pub clip: f64,
}

/// Sum of the squares of `g`'s values, as the step's global norm needs.
pub(crate) fn sum_squares(g: &Tensor) -> Result<f64> {
    if !crate::nn::composed::fused(g) {
        return Ok(g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?);
    }
    let g = g.contiguous()?;
    let held = F32s::of("sum_squares", &g)?;
    let x = held.slice()?;
    let chunk_sum = |c: &[f32]| c.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>();
    Ok(if x.len() <= CHUNK { chunk_sum(x) } else { x.par_chunks(CHUNK).map(chunk_sum).sum() })
}

/// One variable's AdamW step: its moments `m`, `v` and the weights `theta` (decayed by
/// `wd`) from the gradient `g`. In place and fused on the CPU in f32, [`step_reference`]
/// elsewhere. `m` and `v` must own their storage (no other tensor shares it): the fused
/// path writes into it.
pub(crate) fn step(theta: &Var, m: &mut Tensor, v: &mut Tensor, g: &Tensor, wd: f64, h: &Hyper) -> Result<()> {
    let fusable = [theta.as_tensor(), &*m, &*v, g].iter().all(|t| crate::nn::composed::fused(t));
    if !fusable || ![theta.as_tensor(), &*m, &*v].iter().all(|t| t.is_contiguous()) {
        return step_reference(theta, m, v, g, wd, h);
    }
    let g = g.contiguous()?;
    m.inplace_op2(&g, &Moment { beta: h.beta1, clip: h.clip, square: false })?;
    v.inplace_op2(&g, &Moment { beta: h.beta2, clip: h.clip, square: true })?;
    theta.as_tensor().inplace_op3(&*m, &*v, &Weight { h: *h, wd })?;
    Ok(())
}

/// The EMA copy `e` towards the weights `theta` with decay `d`, in place and fused on the
/// CPU in f32.
pub(crate) fn ema(e: &Var, theta: &Var, d: f64) -> Result<()> {
    let (et, tt) = (e.as_tensor(), theta.as_tensor());
    if crate::nn::composed::fused(et) && et.is_contiguous() && crate::nn::composed::fused(tt) {
        Ok(et.inplace_op2(&tt.contiguous()?, &Ema { d })?)
    } else {
        ema_reference(e, theta, d)
    }
}

/// [`step`] written with candle's tensor arithmetic (new tensors for `m`, `v`, copied into
/// the variables).
pub(crate) fn step_reference(
    theta: &Var,
    m: &mut Tensor,
    v: &mut Tensor,
    g: &Tensor,
    wd: f64,
    h: &Hyper,
) -> Result<()> {
    let gi = if h.clip < 1.0 { (g * h.clip)? } else { g.clone() };
    let next_m = ((&*m * h.beta1)? + (&gi * (1.0 - h.beta1))?)?;
    let next_v = ((&*v * h.beta2)? + (gi.sqr()? * (1.0 - h.beta2))?)?;
    let update = ((&next_m * h.scale_m)? / ((&next_v * h.scale_v)?.sqrt()? + h.eps)?)?;
    let next = ((theta.as_tensor() * (1.0 - h.lr * wd))? - (update * h.lr)?)?;
    theta.set(&next)?;
    *m = next_m;
    *v = next_v;
    Ok(())
}

fn ema_reference(e: &Var, theta: &Var, d: f64) -> Result<()> {
    let next = ((e.as_tensor() * d)? + (theta.as_tensor() * (1.0 - d))?)?;
    e.set(&next)?;
    Ok(())
}

/// candle's `x * mul + add` in f32 (its `affine`, which `tensor * f64` and `tensor + f64`
/// use).
#[inline(always)]
fn affine(x: f32, mul: f32, add: f32) -> f32 {
    x * mul + add
}

fn same_len(op: &str, d: &[f32], s: &[f32]) -> candle_core::Result<()> {
    if d.len() != s.len() {
        candle_core::bail!("{op}: {} values against {}", d.len(), s.len());
    }
    Ok(())
}

/// `f(dst, src)` over matching chunks of contiguous f32 storages, in parallel.
fn zip_in_place(
    op: &str,
    dst: &mut CpuStorage,
    dst_l: &Layout,
    src: (&CpuStorage, &Layout),
    f: impl Fn(&mut [f32], &[f32]) + Sync,
) -> candle_core::Result<()> {
    let s = f32_slice(op, src.0, src.1)?;
    let d = f32_slice_mut(op, dst, dst_l)?;
    same_len(op, d, s)?;
    if d.len() <= CHUNK {
        f(d, s);
    } else {
        d.par_chunks_mut(CHUNK).zip(s.par_chunks(CHUNK)).for_each(|(d, s)| f(d, s));
    }
    Ok(())
}

/// `f(dst, a, b)` over matching chunks of contiguous f32 storages, in parallel.
fn zip3_in_place(
    op: &str,
    dst: &mut CpuStorage,
    dst_l: &Layout,
    srcs: [(&CpuStorage, &Layout); 2],
    f: impl Fn(&mut [f32], &[f32], &[f32]) + Sync,
) -> candle_core::Result<()> {
    let a = f32_slice(op, srcs[0].0, srcs[0].1)?;
    let b = f32_slice(op, srcs[1].0, srcs[1].1)?;
    let d = f32_slice_mut(op, dst, dst_l)?;
    same_len(op, d, a)?;
    same_len(op, d, b)?;
    if d.len() <= CHUNK {
        f(d, a, b);
    } else {
        d.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK)).zip(b.par_chunks(CHUNK)).for_each(|((d, a), b)| f(d, a, b));
    }
    Ok(())
}

/// A moment in place: `m = m * beta + g' * (1 - beta)` (first) or `v = v * beta + g'^2 * (1 -
/// beta)` (second), `g' = g * clip` when clipping.
struct Moment {
    beta: f64,
    clip: f64,
    square: bool,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "modar-adamw-moment"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        src: &CpuStorage,
        src_l: &Layout,
    ) -> candle_core::Result<()> {
        let (beta, rest, clip) = (self.beta as f32, (1.0 - self.beta) as f32, self.clip as f32);
        let (clipped, square) = (self.clip < 1.0, self.square);
        zip_in_place(self.name(), dst, dst_l, (src, src_l), |d, g| {
            crate::nn::simd::wide(
                #[inline(always)]
                || {
                    for (d, &g) in d.iter_mut().zip(g) {
                        let g = if clipped { affine(g, clip, 0.0) } else { g };
                        let g = if square { g * g } else { g };
                        *d = affine(*d, beta, 0.0) + affine(g, rest, 0.0);
                    }
                },
            )
        })
    }
}

/// The weight in place: `theta = theta * (1 - lr wd) - lr * (m scale_m) / (sqrt(v scale_v) + eps)`.
struct Weight {
    h: Hyper,
    wd: f64,
}

impl InplaceOp3 for Weight {
    fn name(&self) -> &'static str {
        "modar-adamw-weight"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        m: &CpuStorage,
        m_l: &Layout,
        v: &CpuStorage,
        v_l: &Layout,
    ) -> candle_core::Result<()> {
        let h = &self.h;
        let keep = (1.0 - h.lr * self.wd) as f32;
        let (lr, sm, sv, eps) = (h.lr as f32, h.scale_m as f32, h.scale_v as f32, h.eps as f32);
        zip3_in_place(self.name(), dst, dst_l, [(m, m_l), (v, v_l)], |d, m, v| {
            crate::nn::simd::wide(
                #[inline(always)]
                || {
                    for ((d, &m), &v) in d.iter_mut().zip(m).zip(v) {
                        let update = affine(m, sm, 0.0) / (affine(affine(v, sv, 0.0).sqrt(), 1.0, eps));
                        *d = affine(*d, keep, 0.0) - affine(update, lr, 0.0);
                    }
                },
            )
        })
    }
}

/// The EMA in place: `e = e * d + theta * (1 - d)`.
struct Ema {
    d: f64,
}

impl InplaceOp2 for Ema {
    fn name(&self) -> &'static str {
        "modar-ema"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        src: &CpuStorage,
        src_l: &Layout,
    ) -> candle_core::Result<()> {
        let (d, rest) = (self.d as f32, (1.0 - self.d) as f32);
        zip_in_place(self.name(), dst, dst_l, (src, src_l), |e, t| {
            crate::nn::simd::wide(
                #[inline(always)]
                || {
                    for (e, &t) in e.iter_mut().zip(t) {
                        *e = affine(*e, d, 0.0) + affine(t, rest, 0.0);
                    }
                },
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;

    fn values(n: usize, salt: u32) -> Vec<f32> {
        // Deterministic values of both signs and several magnitudes, zeros included.
        (0..n as u32)
            .map(|i| {
                let k = i.wrapping_mul(2_654_435_761).wrapping_add(salt.wrapping_mul(40_503)) % 10_007;
                if k % 97 == 0 { 0.0 } else { (k as f32 - 5_003.0) * 1e-3 * (1.0 + (k % 5) as f32) }
            })
            .collect()
    }

    fn tensor(dims: &[usize], salt: u32) -> Tensor {
        let n = dims.iter().product();
        Tensor::from_vec(values(n, salt), dims, &Device::Cpu).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
    }

    /// Three steps of the fused update against the op-by-op one from the same state: the
    /// weights, both moments and the EMA agree to the bit, with and without clipping and
    /// weight decay, on shapes below and above one parallel chunk, and with a transposed
    /// (non-contiguous) gradient.
    #[test]
    fn fused_step_gives_the_bits_of_the_op_by_op_step() {
        for dims in [vec![3], vec![7, 13], vec![CHUNK + 1_001], vec![96, 700]] {
            for (clip, wd) in [(1.0, 0.0), (0.37, 0.1)] {
                let theta =
                    [Var::from_tensor(&tensor(&dims, 1)).unwrap(), Var::from_tensor(&tensor(&dims, 1)).unwrap()];
                let ema = [Var::from_tensor(&tensor(&dims, 2)).unwrap(), Var::from_tensor(&tensor(&dims, 2)).unwrap()];
                let mut m = [theta[0].zeros_like().unwrap(), theta[1].zeros_like().unwrap()];
                let mut v = [theta[0].zeros_like().unwrap(), theta[1].zeros_like().unwrap()];
                for n in 1..=3i32 {
                    let g = if dims.len() == 2 && n == 2 {
                        tensor(&[dims[1], dims[0]], 10 + n as u32).t().unwrap()
                    } else {
                        tensor(&dims, 10 + n as u32)
                    };
                    let h = Hyper {
                        beta1: 0.9,
                        beta2: 0.95,
                        eps: 1e-8,
                        lr: 3e-3,
                        scale_m: 1.0 / (1.0 - 0.9f64.powi(n)),
                        scale_v: 1.0 / (1.0 - 0.95f64.powi(n)),
                        clip,
                    };
                    let d = 0.5 + 0.1 * n as f64;
                    let [m0, m1] = &mut m;
                    let [v0, v1] = &mut v;
                    step(&theta[0], m0, v0, &g, wd, &h).unwrap();
                    self::ema(&ema[0], &theta[0], d).unwrap();
                    step_reference(&theta[1], m1, v1, &g, wd, &h).unwrap();
                    ema_reference(&ema[1], &theta[1], d).unwrap();
                    let what = format!("{dims:?} clip {clip} wd {wd} step {n}");
                    assert_eq!(bits(theta[0].as_tensor()), bits(theta[1].as_tensor()), "weights, {what}");
                    assert_eq!(bits(&m[0]), bits(&m[1]), "first moment, {what}");
                    assert_eq!(bits(&v[0]), bits(&v[1]), "second moment, {what}");
                    assert_eq!(bits(ema[0].as_tensor()), bits(ema[1].as_tensor()), "EMA, {what}");
                }
                // The step moved the weights (a no-op update would pass the comparison).
                assert_ne!(bits(theta[0].as_tensor()), bits(&tensor(&dims, 1)));
            }
        }
    }

    #[test]
    fn squared_norm_matches_the_tensor_sum() {
        for dims in [vec![1], vec![5, 9], vec![CHUNK * 3 + 17]] {
            let g = tensor(&dims, 4);
            let ours = sum_squares(&g).unwrap();
            let theirs = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64;
            let exact: f64 = values(dims.iter().product(), 4).iter().map(|&x| x as f64 * x as f64).sum();
            assert!((ours - exact).abs() <= 1e-12 * exact, "{dims:?}: {ours} against {exact}");
            assert!((ours - theirs).abs() <= 1e-5 * exact, "{dims:?}: {ours} against candle's {theirs}");
        }
        let t = tensor(&[40, 30], 6).t().unwrap();
        let exact = tensor(&[40, 30], 6).sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((sum_squares(&t).unwrap() - exact).abs() <= 1e-5 * exact);
    }
}
