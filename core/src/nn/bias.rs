//! The bias add of a linear layer as one op with a hand-written backward.
//!
//! `x.broadcast_add(&bias)` is differentiable in candle, but its backward reduces the
//! upstream gradient over every row through candle's generic strided reduction, and every
//! linear layer of every training step pays it (with the gradient accumulation's zeros and
//! copies). Here the input's gradient is the upstream gradient itself and the bias's is a
//! column sum in one cache-friendly pass.
//!
//! [`linear`] goes one step further in training: the whole `x W^T + b` as one op whose
//! GEMM writes onto the bias rows, so the graph holds no separate product tensor (one
//! output-sized tensor per linear layer that the backward pass kept alive for nothing).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::nn::cpu::{F32s, f32_slice};
use crate::nn::gemm::{Mat, Threads, gemm_into, product};

/// `x + bias` over the last dim: x `[rows, out]`, bias `[out]`. Differentiable in both.
/// Fused on the CPU in f32, `composed::add_bias` elsewhere.
pub fn add_bias(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if !crate::nn::composed::fused(x) {
        return Ok(crate::nn::composed::add_bias(x, bias)?);
    }
    Ok(x.contiguous()?.apply_op2(&bias.contiguous()?, AddBias)?)
}

/// Rows summed per parallel task in the bias gradient.
const ROWS_PER_TASK: usize = 256;

struct AddBias;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "modar-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, bias) = (f32_slice("add_bias", s1, l1)?, f32_slice("add_bias", s2, l2)?);
        let out_dim = bias.len();
        if l2.shape().rank() != 1 || l1.shape().dims().last() != Some(&out_dim) {
            candle_core::bail!("add_bias: x {:?} does not end in the bias's {:?}", l1.shape(), l2.shape());
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(out_dim * ROWS_PER_TASK).zip(x.par_chunks(out_dim * ROWS_PER_TASK)).for_each(|(o, xs)| {
            crate::nn::simd::wide(
                #[inline(always)]
                || {
                    for (orow, xrow) in o.chunks_exact_mut(out_dim).zip(xs.chunks_exact(out_dim)) {
                        for ((o, x), b) in orow.iter_mut().zip(xrow).zip(bias) {
                            *o = x + b;
                        }
                    }
                },
            )
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let sum = column_sum(self.name(), &grad, bias.dim(0)?)?;
        Ok((Some(grad), Some(sum)))
    }
}

/// The column sums `[out]` of a contiguous `[rows, out]` gradient, accumulated in f64.
fn column_sum(op: &str, grad: &Tensor, out_dim: usize) -> candle_core::Result<Tensor> {
    let g = F32s::of(op, grad)?;
    let partial: Vec<Vec<f64>> = g
        .slice()?
        .par_chunks(out_dim * ROWS_PER_TASK)
        .map(|rows| {
            let mut acc = vec![0f64; out_dim];
            for row in rows.chunks_exact(out_dim) {
                for (a, v) in acc.iter_mut().zip(row) {
                    *a += *v as f64;
                }
            }
            acc
        })
        .collect();
    let mut sum = vec![0f32; out_dim];
    for (i, s) in sum.iter_mut().enumerate() {
        *s = partial.iter().map(|p| p[i]).sum::<f64>() as f32;
    }
    Tensor::from_vec(sum, out_dim, grad.device())
}

/// `x W^T + b`: x `[rows, in]`, W `[out, in]`, b `[out]`, differentiable in all three, on
/// the CPU in f32 (`add_bias` over candle's matmul elsewhere).
pub fn linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if !crate::nn::composed::fused(x) || !crate::nn::composed::fused(weight) {
        return add_bias(&x.matmul(&weight.t()?)?, bias);
    }
    Ok(x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, Affine { gelu: false })?)
}

/// `x W^T + b` of row-major slices: x `[rows, k]` (`xs`), W `[out, k]`, b `[out]`.
fn affine(
    op: &str,
    x: &[f32],
    xs: &Shape,
    w: &[f32],
    ws: &Shape,
    b: &[f32],
    bs: &Shape,
) -> candle_core::Result<(Vec<f32>, Shape)> {
    let (Ok((rows, k)), Ok((out, wk))) = (xs.dims2(), ws.dims2()) else {
        candle_core::bail!("{op}: x {:?} and weight {:?} must be matrices", xs, ws)
    };
    if wk != k || b.len() != out || bs.rank() != 1 {
        candle_core::bail!("{op}: x {:?}, weight {:?}, bias {:?} do not fit", xs, ws, bs);
    }
    // The bias in every row (no zero-fill first), then the product accumulated onto it.
    let mut dst = Vec::with_capacity(rows * out);
    (0..rows).for_each(|_| dst.extend_from_slice(b));
    gemm_into(rows, out, k, &mut dst, out, Mat::rows(x, k), Mat::transposed(w, k), true, Threads::Pool);
    Ok((dst, Shape::from((rows, out))))
}

/// `x W^T + b` as one op, or `gelu(x) W^T + b` with `gelu` (fc2 reading fc1's
/// pre-activation; the activation is recomputed in the backward rather than kept).
struct Affine {
    gelu: bool,
}

impl CustomOp3 for Affine {
    fn name(&self) -> &'static str {
        if self.gelu { "modar-gelu-linear" } else { "modar-linear" }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (x, w, b) = (f32_slice(op, s1, l1)?, f32_slice(op, s2, l2)?, f32_slice(op, s3, l3)?);
        let h;
        let x = if self.gelu {
            h = crate::nn::gelu::gelu_values(x);
            &h[..]
        } else {
            x
        };
        let (dst, shape) = affine(op, x, l1.shape(), w, l2.shape(), b, l3.shape())?;
        Ok((CpuStorage::F32(dst), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = self.name();
        let grad = grad.contiguous()?;
        let db = column_sum(op, &grad, bias.dim(0)?)?;
        let (Ok((rows, k)), Ok((out, _))) = (x.dims2(), weight.dims2()) else {
            candle_core::bail!("{op}: x {:?} and weight {:?} must be matrices", x.dims(), weight.dims())
        };
        let (g, w, xv) = (F32s::of(op, &grad)?, F32s::of(op, weight)?, F32s::of(op, x)?);
        let (g, w) = (g.slice()?, w.slice()?);
        // dx = grad W and dW = grad^T x (or grad^T gelu(z)), straight into fresh buffers.
        let dx = || product(rows, k, out, Mat::rows(g, out), Mat::rows(w, k), Threads::Pool);
        let dw = |input: &[f32]| product(out, k, rows, Mat::transposed(g, out), Mat::rows(input, k), Threads::Pool);
        let tensor = |v: Vec<f32>, shape: &Shape| Tensor::from_vec(v, shape, x.device());
        if !self.gelu {
            let dw = tensor(dw(xv.slice()?), weight.shape())?;
            return Ok((Some(tensor(dx(), x.shape())?), Some(dw), Some(db)));
        }
        let zv = xv.slice()?;
        let dw = tensor(dw(&crate::nn::gelu::gelu_values(zv)), weight.shape())?;
        let mut dz = dx();
        crate::nn::gelu::gelu_grad_in_place(zv, &mut dz);
        Ok((Some(tensor(dz, x.shape())?), Some(dw), Some(db)))
    }
}

/// `gelu(z) W^T + b`: z `[rows, in]` (the previous layer's pre-activation), W `[out, in]`,
/// b `[out]`; differentiable in all three. The activation `gelu(z)` is a temporary of the
/// forward pass and recomputed (one elementwise pass) in the backward, so training keeps
/// only `z` where a separate GELU node kept `z` and `gelu(z)` alive (the MLP's widest
/// tensors). Fused on the CPU in f32; elsewhere GELU then [`linear`].
pub fn gelu_linear(z: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if !crate::nn::composed::fused(z) || !crate::nn::composed::fused(weight) {
        return linear(&crate::nn::gelu::gelu(z)?, weight, bias);
    }
    Ok(z.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, Affine { gelu: true })?)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Largest difference relative to the reference's largest magnitude.
    fn rel(a: &Tensor, r: &Tensor) -> f32 {
        let d = (a - r).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        d / r.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-6)
    }

    /// `ours` against `theirs`: values within `tol`, and the gradient of every named
    /// variable under the upstream gradient `up` within 1e-4 relative.
    fn check(ours: Tensor, theirs: Tensor, up: &Tensor, vars: &[(&str, &Var)], tol: f32, label: &str) {
        assert!(rel(&ours, &theirs) < tol, "forward {label}: {}", rel(&ours, &theirs));
        let g1 = (ours * up).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * up).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in vars {
            let (a, r) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
            assert_eq!(a.dims(), r.dims(), "{name}");
            assert!(rel(a, r) < 1e-4, "d{name} {label}: {}", rel(a, r));
        }
    }

    #[test]
    fn matches_broadcast_add_and_its_gradients() {
        for (rows, out) in [(7, 13), (1, 5), (1000, 384), (3, 1536)] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (rows, out), &Device::Cpu).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, out, &Device::Cpu).unwrap()).unwrap();
            let w = Tensor::randn(0f32, 1.0, (rows, out), &Device::Cpu).unwrap();
            let ours = add_bias(&x, &b).unwrap();
            let theirs = crate::nn::composed::add_bias(&x, &b).unwrap();
            check(ours, theirs, &w, &[("x", &x), ("bias", &b)], 1e-6, &format!("({rows}, {out})"));
        }
    }

    #[test]
    fn the_fused_linear_matches_matmul_plus_bias_and_its_gradients() {
        let dev = Device::Cpu;
        let v = |shape: (usize, usize)| Var::from_tensor(&Tensor::randn(0f32, 1.0, shape, &dev).unwrap()).unwrap();
        // Odd shapes, one row, and the paper's fc1 (384 -> 1536) over many rows.
        for (rows, k, out) in [(7, 5, 13), (1, 9, 3), (600, 384, 1536)] {
            let (x, w) = (v((rows, k)), v((out, k)));
            let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, out, &dev).unwrap()).unwrap();
            let up = Tensor::randn(0f32, 1.0, (rows, out), &dev).unwrap();
            let ours = linear(&x, &w, &b).unwrap();
            let theirs = x.matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
            let vars = [("x", &x), ("weight", &w), ("bias", &b)];
            check(ours, theirs, &up, &vars, 1e-5, &format!("({rows}, {k}, {out})"));
        }
        let x = Tensor::zeros((2, 4), candle_core::DType::F32, &dev).unwrap();
        let w = Tensor::zeros((3, 5), candle_core::DType::F32, &dev).unwrap();
        let b = Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap();
        assert!(linear(&x, &w, &b).unwrap_err().to_string().contains("do not fit"));
    }

    #[test]
    fn gelu_then_linear_matches_the_separate_ops_and_their_gradients() {
        let dev = Device::Cpu;
        let v = |shape: (usize, usize), s: f64| {
            Var::from_tensor(&(Tensor::randn(0f32, 1.0, shape, &dev).unwrap() * s).unwrap()).unwrap()
        };
        for (rows, k, out) in [(7, 5, 13), (300, 1536, 384)] {
            let (z, w, b) = (v((rows, k), 2.0), v((out, k), 0.1), v((1, out), 1.0));
            let b = Var::from_tensor(&b.as_tensor().flatten_all().unwrap()).unwrap();
            let up = Tensor::randn(0f32, 1.0, (rows, out), &dev).unwrap();
            let ours = gelu_linear(&z, &w, &b).unwrap();
            let h = crate::nn::composed::gelu(&z).unwrap();
            let theirs = h.matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
            let vars = [("z", &z), ("weight", &w), ("bias", &b)];
            check(ours, theirs, &up, &vars, 1e-5, &format!("({rows}, {k}, {out})"));
        }
    }

    #[test]
    fn a_bias_of_the_wrong_size_is_an_error() {
        let x = Tensor::zeros((2, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(add_bias(&x, &b).unwrap_err().to_string().contains("does not end in"));
    }
}
