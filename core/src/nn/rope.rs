//! Axial rotary position embeddings over (time, row, col) for visual tokens and over time
//! for action tokens (the paper's §3.2 "Modality tokenization").
//!
//! A head's channels are taken as interleaved pairs; the first `split[0]/2` pairs rotate
//! with time, the next `split[1]/2` with the patch row and the last `split[2]/2` with the
//! column. Time is in control steps (observation 0, futures 8 and 16, action step h at h);
//! action tokens sit at row = col = 0, so only their time channels rotate.

use candle_core::{Device, Tensor};

use crate::error::Result;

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

    /// Rotates `x` `[B, heads, N, head_dim]`: a differentiable composition of basic ops
    /// under autograd, candle's fused interleaved kernel (no backward) outside it.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        if !x.track_op() && x.is_contiguous() {
            return Ok(candle_nn::rotary_emb::rope_i(x, &self.cos, &self.sin)?);
        }
        let (b, h, n, d) = x.dims4()?;
        let pairs = x.reshape((b, h, n, d / 2, 2))?;
        let x0 = pairs.narrow(4, 0, 1)?.squeeze(4)?;
        let x1 = pairs.narrow(4, 1, 1)?.squeeze(4)?;
        let (cos, sin) = (&self.cos, &self.sin);
        let r0 = (x0.broadcast_mul(cos)? - x1.broadcast_mul(sin)?)?;
        let r1 = (x0.broadcast_mul(sin)? + x1.broadcast_mul(cos)?)?;
        Ok(Tensor::stack(&[r0, r1], 4)?.reshape((b, h, n, d))?)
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
}
