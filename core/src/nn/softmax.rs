//! softmax(s * scale + mask) over the last dim as one CPU pass per row, with the
//! vectorisable exp of `nn::fastmath` (the attention probabilities).
//!
//! Built from candle ops this was a scale pass over q, a broadcast add of the mask (a
//! full-size temporary) and candle's softmax, whose libm `expf` is scalar: 25 % of the
//! paper preset's inference in the profile. Forward only: it is used where nothing
//! differentiates through it (inside the attention op's forward and its recomputing
//! backward, and for inspection); as an in-place op it records no gradient.

use candle_core::{CpuStorage, InplaceOp1, InplaceOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::nn::cpu::{f32_slice, f32_slice_mut};
use crate::nn::simd::{lane_max, lane_sum, wide};

/// Logits this far below the row's maximum get probability exactly 0 (as candle's softmax
/// gives masked entries). Without it a masked logit's e^-87 divided by the row sum is a
/// denormal, and the GEMMs that read the probabilities slow down many times over on
/// denormal operands (measured: the tiny-sim training step took twice as long). e^-60 is
/// 9e-27 of the row's largest term, far below f32 resolution.
const CUTOFF: f32 = -60.0;
/// Elements per parallel task, whole rows at a time.
const PAR_ELEMS: usize = 1 << 15;

/// softmax over the last dim of `scores * scale + mask`, written over `scores` (a freshly
/// computed score block: the probabilities need no second block of its size, which at the
/// paper's 3,856 tokens is 59 MB per head, allocated and page-cleared twice per block and
/// step). `scores` `[.., Nq, Nk]` and `mask` additive `[Nq, Nk]` (broadcast over the leading
/// dims), contiguous f32 CPU tensors.
pub(crate) fn masked_softmax_in_place(scores: &Tensor, mask: Option<&Tensor>, scale: f32) -> candle_core::Result<()> {
    match mask {
        Some(m) => scores.inplace_op2(&m.contiguous()?, &MaskedSoftmax { scale }),
        None => scores.inplace_op1(&MaskedSoftmax { scale }),
    }
}

struct MaskedSoftmax {
    scale: f32,
}

/// One row in place: `s = softmax(s * scale + mask)`.
#[inline(always)]
pub(crate) fn row_in_place(s: &mut [f32], mask: Option<&[f32]>, scale: f32) {
    match mask {
        Some(m) => s.iter_mut().zip(m).for_each(|(x, &m)| *x = *x * scale + m),
        None => s.iter_mut().for_each(|x| *x *= scale),
    }
    normalise(s);
}

/// Logits to probabilities in place: exp(x - max), cut off below [`CUTOFF`], over the sum.
#[inline(always)]
fn normalise(out: &mut [f32]) {
    let max = lane_max(out);
    out.iter_mut().for_each(|o| {
        let d = *o - max;
        *o = if d < CUTOFF { 0.0 } else { crate::nn::fastmath::exp(d) }
    });
    let inv = 1.0 / lane_sum(out);
    out.iter_mut().for_each(|o| *o *= inv);
}

impl MaskedSoftmax {
    fn run(&self, s: &mut [f32], shape: &Shape, mask: Option<(&[f32], &Shape)>) -> candle_core::Result<()> {
        let dims = shape.dims();
        let (nq, nk) = match dims {
            [.., nq, nk] => (*nq, *nk),
            _ => candle_core::bail!("masked softmax expects [.., Nq, Nk] scores, got {shape:?}"),
        };
        if let Some((_, ms)) = mask
            && ms.dims() != [nq, nk]
        {
            candle_core::bail!("masked softmax: mask {ms:?} does not match scores {shape:?}");
        }
        if nk == 0 {
            return Ok(());
        }
        let rows_per_task = (PAR_ELEMS / nk).max(1);
        s.par_chunks_mut(rows_per_task * nk).enumerate().for_each(|(t, x)| {
            wide(
                #[inline(always)]
                || {
                    for (r, x) in x.chunks_mut(nk).enumerate() {
                        let q = (t * rows_per_task + r) % nq;
                        row_in_place(x, mask.map(|(m, _)| &m[q * nk..(q + 1) * nk]), self.scale);
                    }
                },
            )
        });
        Ok(())
    }
}

impl InplaceOp1 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "modar-masked-softmax"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        self.run(f32_slice_mut("masked softmax", s, l)?, l.shape(), None)
    }
}

impl InplaceOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "modar-masked-softmax"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<()> {
        let m = f32_slice("masked softmax", s2, l2)?;
        self.run(f32_slice_mut("masked softmax", s1, l1)?, l1.shape(), Some((m, l2.shape())))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{D, Device};

    fn masked_softmax(s: &Tensor, mask: Option<&Tensor>, scale: f32) -> candle_core::Result<Tensor> {
        let out = s.copy()?;
        masked_softmax_in_place(&out, mask, scale)?;
        Ok(out)
    }

    fn reference(s: &Tensor, mask: Option<&Tensor>, scale: f64) -> Tensor {
        let s = (s * scale).unwrap();
        let s = match mask {
            Some(m) => s.broadcast_add(m).unwrap(),
            None => s,
        };
        candle_nn::ops::softmax(&s, D::Minus1).unwrap()
    }

    #[test]
    fn matches_candle_on_odd_shapes_with_and_without_a_mask() {
        let dev = Device::Cpu;
        // Row lengths below, at and above the reduction lanes, and a paper-length one;
        // several rows per parallel task and one row per task.
        for (lead, nq, nk) in [(1, 1, 1), (3, 5, 7), (2, 9, 16), (2, 4, 33), (6, 3, 3_856), (1, 40, 1_000)] {
            let s = (Tensor::randn(0f32, 1.0, (lead, nq, nk), &dev).unwrap() * 8.0).unwrap();
            let mask: Vec<f32> =
                (0..nq * nk).map(|i| if (i % nk) > (i / nk) * nk / nq.max(1) + 1 { -1e9 } else { 0.0 }).collect();
            let mask = Tensor::from_vec(mask, (nq, nk), &dev).unwrap();
            for m in [None, Some(&mask)] {
                let ours = masked_softmax(&s, m, 0.125).unwrap();
                let theirs = reference(&s, m, 0.125);
                let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(diff < 1e-6, "{lead}x{nq}x{nk} mask {}: {diff}", m.is_some());
                // Masked entries are exact zeros, never denormals (slow in the GEMMs after).
                let all = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(all.iter().all(|v| *v == 0.0 || v.is_normal()), "a denormal probability");
                let sums = ours.sum(D::Minus1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sums:?}");
            }
        }
    }

    #[test]
    fn a_fully_masked_row_is_uniform_and_a_wrong_mask_is_an_error() {
        let dev = Device::Cpu;
        let s = Tensor::new(&[[1f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &dev).unwrap();
        let mask = Tensor::new(&[[0f32, -1e9, 0.0], [-1e9, -1e9, -1e9]], &dev).unwrap();
        let p = masked_softmax(&s, Some(&mask), 1.0).unwrap().to_vec2::<f32>().unwrap();
        assert!(p[0][1] == 0.0 && (p[0][0] + p[0][2] - 1.0).abs() < 1e-6, "{p:?}");
        assert!(p[1].iter().all(|v| (v - 1.0 / 3.0).abs() < 1e-6), "{p:?}");
        let bad = Tensor::zeros((3, 3), candle_core::DType::F32, &dev).unwrap();
        assert!(masked_softmax(&s, Some(&bad), 1.0).is_err());
    }
}
