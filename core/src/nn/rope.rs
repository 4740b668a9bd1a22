//! Axial rotary position embeddings over (time, row, col) for visual tokens and over time
//! for action tokens (the paper's §3.2 "Modality tokenization").
//!
//! A head's channels are taken as interleaved pairs; the first `split[0]/2` pairs rotate
//! with time, the next `split[1]/2` with the patch row and the last `split[2]/2` with the
//! column. Time is in control steps (observation 0, futures 8 and 16, action step h at h);
//! action tokens sit at row = col = 0, so only their time channels rotate.

use candle_core::{CpuStorage, CustomOp1, Device, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::nn::cpu::{F32s, f32_slice};

/// A token position: (time in control steps, patch row, patch col).
pub type Position = [f32; 3];

/// Precomputed cos/sin tables for a sequence of positions: each `[N, head_dim / 2]`.
#[derive(Debug, Clone)]
pub struct RopeTables {
    pub cos: Tensor,
    pub sin: Tensor,
}

impl RopeTables {
    pub fn new(positions: &[Position], split: [usize; 3], theta: f64, device: &Device) -> Result<Self> {
        let half: usize = split.iter().sum::<usize>() / 2;
        let mut cos = Vec::with_capacity(positions.len() * half);
        let mut sin = Vec::with_capacity(positions.len() * half);
        for pos in positions {
            for (axis, &channels) in split.iter().enumerate() {
                for i in 0..channels / 2 {
                    let inv_freq = theta.powf(-(2.0 * i as f64) / channels as f64);
                    let angle = pos[axis] as f64 * inv_freq;
                    cos.push(angle.cos() as f32);
                    sin.push(angle.sin() as f32);
                }
            }
        }
        let n = positions.len();
        Ok(Self { cos: Tensor::from_vec(cos, (n, half), device)?, sin: Tensor::from_vec(sin, (n, half), device)? })
    }

    /// Tables for the concatenation of several sequences.
    pub fn cat(parts: &[&RopeTables]) -> Result<Self> {
        let cos: Vec<&Tensor> = parts.iter().map(|p| &p.cos).collect();
        let sin: Vec<&Tensor> = parts.iter().map(|p| &p.sin).collect();
        Ok(Self { cos: Tensor::cat(&cos, 0)?, sin: Tensor::cat(&sin, 0)? })
    }

    /// Rotates `x` `[B, heads, N, head_dim]` (differentiable): one pass forward, and
    /// backward the inverse rotation of the upstream gradient, instead of the dozen
    /// full-size ops (and the narrows' zero-padded gradients) of the op-by-op version.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, n, d) = x.dims4()?;
        let (tn, half) = self.cos.dims2()?;
        if tn != n || 2 * half != d {
            return Err(crate::error::ModarError::Shape {
                name: "rope input".into(),
                got: x.dims().to_vec(),
                expected: format!("[B, heads, {tn}, {}]", 2 * half),
            });
        }
        if !crate::nn::composed::fused(x) {
            return Ok(crate::nn::composed::rotate_pairs(x, &self.cos, &self.sin)?);
        }
        let op = Rotate { cos: self.cos.contiguous()?, sin: self.sin.contiguous()?, n, half, inverse: false };
        Ok(x.contiguous()?.apply_op1(op)?)
    }
}

/// One token's `[2 * half]` channels rotated in place, pair by pair (`inverse`: by the
/// opposite angles, the rotation's transpose).
#[inline(always)]
pub(crate) fn rotate_row(row: &mut [f32], cos: &[f32], sin: &[f32], inverse: bool) {
    let sign = if inverse { -1.0 } else { 1.0 };
    for ((p, c), s) in row.chunks_exact_mut(2).zip(cos).zip(sin) {
        let s = sign * s;
        let (x0, x1) = (p[0], p[1]);
        p[0] = x0 * c - x1 * s;
        p[1] = x0 * s + x1 * c;
    }
}

/// Rotation of interleaved pairs by the tables' angles (or by their negatives).
struct Rotate {
    /// `[N, half]`, contiguous (read in place)
    cos: Tensor,
    sin: Tensor,
    n: usize,
    half: usize,
    inverse: bool,
}

impl CustomOp1 for Rotate {
    fn name(&self) -> &'static str {
        "modar-rope"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice("rope", s, l)?;
        let (cos, sin) = (F32s::of("rope", &self.cos)?, F32s::of("rope", &self.sin)?);
        let (cos, sin) = (cos.slice()?, sin.slice()?);
        let (n, half) = (self.n, self.half);
        let mut out = x.to_vec();
        out.par_chunks_mut(2 * half).enumerate().for_each(|(r, o)| {
            let t = (r % n) * half;
            crate::nn::simd::wide(
                #[inline(always)]
                || rotate_row(o, &cos[t..t + half], &sin[t..t + half], self.inverse),
            )
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        // A rotation's transpose is the rotation by the opposite angle.
        let inverse =
            Rotate { cos: self.cos.clone(), sin: self.sin.clone(), n: self.n, half: self.half, inverse: !self.inverse };
        Ok(Some(grad.contiguous()?.apply_op1(inverse)?))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn dot(a: &Tensor, b: &Tensor) -> f32 {
        (a * b).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn attention_logits_depend_only_on_relative_position() {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (1, 1, 1, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (1, 1, 1, 8), &dev).unwrap();
        let logit = |pq: Position, pk: Position| {
            let tq = RopeTables::new(&[pq], [2, 2, 4], 1e4, &dev).unwrap();
            let tk = RopeTables::new(&[pk], [2, 2, 4], 1e4, &dev).unwrap();
            dot(&tq.apply(&q).unwrap(), &tk.apply(&k).unwrap())
        };
        let a = logit([3.0, 1.0, 2.0], [1.0, 0.0, 5.0]);
        let b = logit([10.0, 4.0, 0.0], [8.0, 3.0, 3.0]);
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        let c = logit([10.0, 4.0, 0.0], [8.0, 3.0, 4.0]);
        assert!((a - c).abs() > 1e-4, "col offset must matter");
    }

    #[test]
    fn rotation_preserves_norm_and_zero_position_is_identity() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 4, 8), &dev).unwrap();
        let pos: Vec<Position> = (0..4).map(|i| [i as f32, 2.0, 7.0]).collect();
        let y = RopeTables::new(&pos, [4, 2, 2], 1e4, &dev).unwrap().apply(&x).unwrap();
        assert!((dot(&x, &x) - dot(&y, &y)).abs() < 1e-3);
        let zero = RopeTables::new(&[[0.0; 3]; 4], [4, 2, 2], 1e4, &dev).unwrap().apply(&x).unwrap();
        let d = (zero - &x).unwrap();
        assert!(dot(&d, &d) < 1e-10);
    }

    /// The rotation from basic candle ops (the definition, and the fallback of other
    /// devices and dtypes).
    fn reference(t: &RopeTables, x: &Tensor) -> Tensor {
        crate::nn::composed::rotate_pairs(x, &t.cos, &t.sin).unwrap()
    }

    #[test]
    fn the_fused_rotation_matches_the_op_by_op_version_and_its_gradient() {
        let dev = Device::Cpu;
        // Odd sizes, and the paper's head (64 channels split 16/24/24) over many tokens.
        for ((b, h, n), split) in [((2, 3, 7), [2, 2, 4]), ((1, 6, 300), [16, 24, 24])] {
            let d: usize = split.iter().sum();
            let pos: Vec<Position> = (0..n).map(|i| [(i % 17) as f32, (i % 5) as f32, (i / 5 % 7) as f32]).collect();
            let t = RopeTables::new(&pos, split, 1e4, &dev).unwrap();
            let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap()).unwrap();
            let w = Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap();
            let (ours, theirs) = (t.apply(&x).unwrap(), reference(&t, &x));
            let diff = |a: &Tensor, r: &Tensor| {
                let d = (a - r).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                d / r.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
            };
            assert!(diff(&ours, &theirs) < 1e-5);
            let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(diff(g1.get(&x).unwrap(), g2.get(&x).unwrap()) < 1e-4);
        }
        let t = RopeTables::new(&[[0.0; 3]; 3], [2, 2, 4], 1e4, &dev).unwrap();
        let wrong = Tensor::zeros((1, 1, 4, 8), candle_core::DType::F32, &dev).unwrap();
        assert!(t.apply(&wrong).is_err(), "4 tokens against tables of 3");
    }
}
