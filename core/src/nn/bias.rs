//! The bias add of a linear layer as one op with a hand-written backward.
//!
//! `x.broadcast_add(&bias)` is differentiable in candle, but its backward reduces the
//! upstream gradient over every row through candle's generic strided reduction, and every
//! linear layer of every training step pays it (with the gradient accumulation's zeros and
//! copies). Here the input's gradient is the upstream gradient itself and the bias's is a
//! column sum in one cache-friendly pass.

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::nn::cpu::{F32s, f32_slice};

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
        let out_dim = bias.dim(0)?;
        let grad = grad.contiguous()?;
        let g = F32s::of(self.name(), &grad)?;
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
        Ok((Some(grad.clone()), Some(Tensor::from_vec(sum, out_dim, bias.device())?)))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_broadcast_add_and_its_gradients() {
        for (rows, out) in [(7, 13), (1, 5), (1000, 384), (3, 1536)] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (rows, out), &Device::Cpu).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, out, &Device::Cpu).unwrap()).unwrap();
            let w = Tensor::randn(0f32, 1.0, (rows, out), &Device::Cpu).unwrap();
            let ours = add_bias(&x, &b).unwrap();
            let theirs = crate::nn::composed::add_bias(&x, &b).unwrap();
            let diff = |a: &Tensor, r: &Tensor| {
                let d = (a - r).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                d / r.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-6)
            };
            assert!(diff(&ours, &theirs) < 1e-6);
            let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &b] {
                assert!(diff(g1.get(v).unwrap(), g2.get(v).unwrap()) < 1e-4, "({rows}, {out})");
            }
        }
    }

    #[test]
    fn a_bias_of_the_wrong_size_is_an_error() {
        let x = Tensor::zeros((2, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(add_bias(&x, &b).unwrap_err().to_string().contains("does not end in"));
    }
}
