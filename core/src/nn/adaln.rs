//! adaLN as fused ops with hand-written backward passes: layer norm (no affine) followed
//! by the modulation `(1 + scale) * n + shift`, and the gated residual `x + gate * y`
//! (the DiT block of the paper's §3.2 "Shared world-action backbone").
//!
//! Written from candle ops, layer norm + modulate is ten tensor ops forward and about
//! twenty backward, each allocating a full-size temporary; in a tiny-preset training step
//! those passes, not the GEMMs, were most of the time. Here each is one pass over the rows
//! forward and one backward. Both are checked against the op-by-op versions (values and
//! every gradient) in the tests below.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::nn::cpu::{F32s, f32_slice};
use crate::nn::simd::{lane_dot, lane_sum, lane_sum_map, wide};

/// Variance epsilon of the layer norm.
pub const LN_EPS: f32 = 1e-6;

/// Which modulation row each token of x `[B, N, D]` takes: a segment index per token,
/// shared by every sample. A sequence of S segments then carries its adaLN modulation as
/// `[B, S, D]`, never expanded to `[B, N, D]` (the expansion was six full-size tensors per
/// block kept for the backward pass, and an index-add over them in it).
#[derive(Debug, Clone)]
pub struct TokenSegments {
    /// `[N]` u32: the segment of each token (for the op-by-op path on other devices).
    pub tensor: Tensor,
    of_token: Arc<[u32]>,
    /// Per segment, its tokens as (first, count) runs.
    runs: Arc<[Vec<(usize, usize)>]>,
}

impl TokenSegments {
    /// `of_token[n]` is token n's segment; segments are numbered from 0 without gaps.
    pub fn new(of_token: Vec<u32>, device: &Device) -> Result<Self> {
        let count = of_token.iter().map(|&s| s as usize + 1).max().unwrap_or(0);
        let mut runs = vec![Vec::new(); count];
        let mut t = 0;
        while t < of_token.len() {
            let seg = of_token[t];
            let start = t;
            while t < of_token.len() && of_token[t] == seg {
                t += 1;
            }
            runs[seg as usize].push((start, t - start));
        }
        let n = of_token.len();
        let tensor = Tensor::from_vec(of_token.clone(), n, device)?;
        Ok(Self { tensor, of_token: of_token.into(), runs: runs.into() })
    }

    /// The number of segments.
    pub fn count(&self) -> usize {
        self.runs.len()
    }

    /// A per-segment modulation `[B, S, D]` expanded to the tokens: `[B, N, D]`.
    pub fn expand(&self, m: &Tensor) -> candle_core::Result<Tensor> {
        m.contiguous()?.index_select(&self.tensor, 1)
    }
}

/// `layer_norm(x) * (1 + scale) + shift` over the last dim: x `[B, N, D]`, shift and scale
/// `[B, N, D]`, `[B, 1, D]` (one modulation for every token) or, with `segments`, `[B, S,
/// D]` (one per segment). Differentiable in all three. Fused on the CPU in f32,
/// `composed::ln_modulate` elsewhere.
pub fn ln_modulate(x: &Tensor, shift: &Tensor, scale: &Tensor, segments: Option<&TokenSegments>) -> Result<Tensor> {
    if !crate::nn::composed::fused(x) {
        return Ok(match segments {
            Some(s) => crate::nn::composed::ln_modulate(x, &s.expand(shift)?, &s.expand(scale)?)?,
            None => crate::nn::composed::ln_modulate(x, shift, scale)?,
        });
    }
    let (x, shift, scale) = (x.contiguous()?, shift.contiguous()?, scale.contiguous()?);
    Ok(x.apply_op3(&shift, &scale, LnModulate { segments: segments.cloned() })?)
}

/// `x + gate * y`: x and y `[B, N, D]`, gate `[B, N, D]`, `[B, 1, D]` or, with `segments`,
/// `[B, S, D]`. Differentiable. Fused on the CPU in f32, `composed::gated_residual` elsewhere.
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor, segments: Option<&TokenSegments>) -> Result<Tensor> {
    if !crate::nn::composed::fused(x) {
        return Ok(match segments {
            Some(s) => crate::nn::composed::gated_residual(x, y, &s.expand(gate)?)?,
            None => crate::nn::composed::gated_residual(x, y, gate)?,
        });
    }
    let (x, y, gate) = (x.contiguous()?, y.contiguous()?, gate.contiguous()?);
    Ok(x.apply_op3(&y, &gate, GatedResidual { segments: segments.cloned() })?)
}

/// How the modulation's rows map to the rows of x.
#[derive(Debug, Clone)]
enum Rows {
    /// `[B, N, D]`
    PerToken,
    /// `[B, 1, D]`
    PerSample,
    /// `[B, S, D]`
    Segments(TokenSegments),
}

/// Rows of `[B, N, D]` and which modulation row each takes.
#[derive(Debug, Clone)]
struct Dims {
    b: usize,
    n: usize,
    d: usize,
    rows: Rows,
}

impl Dims {
    fn of(op: &str, x: &Shape, m: &[&Shape], segments: Option<&TokenSegments>) -> candle_core::Result<Self> {
        let Ok((b, n, d)) = x.dims3() else { candle_core::bail!("{op}: x must be [B, N, D], got {x:?}") };
        let rows = match segments {
            Some(s) if s.of_token.len() != n => {
                candle_core::bail!("{op}: x has {n} tokens but the segment map {}", s.of_token.len())
            }
            Some(s) => Rows::Segments(s.clone()),
            None if m[0].dims() == [b, n, d] => Rows::PerToken,
            None => Rows::PerSample,
        };
        let dims = Self { b, n, d, rows };
        let expected = dims.m_shape();
        for s in m {
            if s.dims3().ok() != Some(expected) {
                let allowed = match segments {
                    Some(_) => format!("[{b}, {}, {d}] (one row per segment)", expected.1),
                    None => format!("[{b}, {n}, {d}] or [{b}, 1, {d}]"),
                };
                candle_core::bail!("{op}: x is {x:?}, so modulations must be {allowed}, got {s:?}");
            }
        }
        Ok(dims)
    }

    /// Offset of row `r`'s modulation.
    fn m_row(&self, r: usize) -> usize {
        match &self.rows {
            Rows::PerToken => r * self.d,
            Rows::PerSample => (r / self.n) * self.d,
            Rows::Segments(s) => ((r / self.n) * s.count() + s.of_token[r % self.n] as usize) * self.d,
        }
    }

    fn m_shape(&self) -> (usize, usize, usize) {
        let m = match &self.rows {
            Rows::PerToken => self.n,
            Rows::PerSample => 1,
            Rows::Segments(s) => s.count(),
        };
        (self.b, m, self.d)
    }
}

/// Mean and 1 / sqrt(var + eps) of one row (two passes: exact enough at any offset), the
/// sums over vector lanes.
#[inline(always)]
fn moments(row: &[f32]) -> (f32, f32) {
    let d = row.len() as f32;
    let mean = lane_sum(row) / d;
    let var = lane_sum_map(row, |v| (v - mean) * (v - mean)) / d;
    (mean, 1.0 / (var + LN_EPS).sqrt())
}

/// One row of the forward: `o = (x - mean) * inv * (1 + scale) + shift`.
#[inline(always)]
fn ln_modulate_row(x: &[f32], shift: &[f32], scale: &[f32], o: &mut [f32]) {
    let (mean, inv) = moments(x);
    for (o, ((x, sh), sc)) in o.iter_mut().zip(x.iter().zip(shift).zip(scale)) {
        *o = (x - mean) * inv * (1.0 + sc) + sh;
    }
}

/// One row of the backward. With n = (x - mean) * inv and dn = g (1 + scale):
/// dx = inv (dn - mean(dn) - n mean(dn n)), dscale = g n (dshift = g is the caller's).
#[inline(always)]
fn ln_modulate_row_grad(x: &[f32], g: &[f32], scale: &[f32], dx: &mut [f32], dscale: &mut [f32]) {
    let d = x.len() as f32;
    let (mean, inv) = moments(x);
    // dx holds dn and dscale holds n until the last pass.
    for (((dn, n), (x, g)), sc) in dx.iter_mut().zip(dscale.iter_mut()).zip(x.iter().zip(g)).zip(scale) {
        *n = (x - mean) * inv;
        *dn = g * (1.0 + sc);
    }
    let mean_dn = lane_sum(dx) / d;
    let mean_dn_n = lane_dot(dx, dscale) / d;
    for ((dx, n), g) in dx.iter_mut().zip(dscale.iter_mut()).zip(g) {
        let dn = *dx;
        *dx = inv * (dn - mean_dn - *n * mean_dn_n);
        *n *= g;
    }
}

/// The gradient of a modulation from its per-token values `v` `[B, N, D]`: as is (per
/// token), summed over the tokens (per sample) or over each segment's tokens.
fn reduce_tokens(v: &[f32], dims: &Dims, dev: &Device) -> candle_core::Result<Tensor> {
    let (b, n, d) = (dims.b, dims.n, dims.d);
    match &dims.rows {
        Rows::PerToken => Tensor::from_slice(v, (b, n, d), dev),
        Rows::PerSample | Rows::Segments(_) => {
            // Per sample: one segment, every token in one run.
            let whole = [vec![(0, n)]];
            let runs: &[Vec<(usize, usize)>] = match &dims.rows {
                Rows::Segments(s) => &s.runs,
                _ => &whole,
            };
            let count = runs.len();
            let mut out = vec![0f32; b * count * d];
            out.par_chunks_mut(d.max(1)).enumerate().for_each(|(slot, o)| {
                let (bi, seg) = (slot / count, slot % count);
                for &(start, len) in &runs[seg] {
                    for t in start..start + len {
                        let row = &v[(bi * n + t) * d..(bi * n + t + 1) * d];
                        wide(
                            #[inline(always)]
                            || o.iter_mut().zip(row).for_each(|(o, r)| *o += r),
                        )
                    }
                }
            });
            Tensor::from_vec(out, (b, count, d), dev)
        }
    }
}

struct LnModulate {
    segments: Option<TokenSegments>,
}

impl CustomOp3 for LnModulate {
    fn name(&self) -> &'static str {
        "modar-ln-modulate"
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
        let dims = Dims::of(op, l1.shape(), &[l2.shape(), l3.shape()], self.segments.as_ref())?;
        let (x, shift, scale) = (f32_slice(op, s1, l1)?, f32_slice(op, s2, l2)?, f32_slice(op, s3, l3)?);
        let d = dims.d;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(d).zip(x.par_chunks(d)).enumerate().for_each(|(r, (o, xr))| {
            let m = dims.m_row(r);
            wide(
                #[inline(always)]
                || ln_modulate_row(xr, &shift[m..m + d], &scale[m..m + d], o),
            )
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        shift: &Tensor,
        scale: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = self.name();
        let dims = Dims::of(op, x.shape(), &[shift.shape(), scale.shape()], self.segments.as_ref())?;
        let grad = grad.contiguous()?;
        let (xv, sc, gv) = (F32s::of(op, x)?, F32s::of(op, scale)?, F32s::of(op, &grad)?);
        let (xv, sc, g) = (xv.slice()?, sc.slice()?, gv.slice()?);
        let d = dims.d;
        // Per row: n = (x - mean) * inv, dn = g (1 + scale);
        // dx = inv (dn - mean(dn) - n mean(dn n)), dshift = g, dscale = g n.
        let mut dx = vec![0f32; xv.len()];
        let mut dscale = vec![0f32; xv.len()];
        dx.par_chunks_mut(d).zip(dscale.par_chunks_mut(d)).enumerate().for_each(|(r, (dxr, dsr))| {
            let rows = (&xv[r * d..(r + 1) * d], &g[r * d..(r + 1) * d]);
            let m = dims.m_row(r);
            wide(
                #[inline(always)]
                || ln_modulate_row_grad(rows.0, rows.1, &sc[m..m + d], dxr, dsr),
            )
        });
        let dev = x.device();
        let dx = Tensor::from_vec(dx, x.shape(), dev)?;
        let dshift = match dims.rows {
            Rows::PerToken => grad.clone(),
            Rows::PerSample | Rows::Segments(_) => reduce_tokens(g, &dims, dev)?,
        };
        let dscale = reduce_tokens(&dscale, &dims, dev)?;
        debug_assert_eq!(dshift.dims3()?, dims.m_shape());
        Ok((Some(dx), Some(dshift), Some(dscale)))
    }
}

struct GatedResidual {
    segments: Option<TokenSegments>,
}

impl CustomOp3 for GatedResidual {
    fn name(&self) -> &'static str {
        "modar-gated-residual"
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
        if l1.shape() != l2.shape() {
            candle_core::bail!("{op}: x is {:?} but y is {:?}", l1.shape(), l2.shape());
        }
        let dims = Dims::of(op, l1.shape(), &[l3.shape()], self.segments.as_ref())?;
        let (x, y, gate) = (f32_slice(op, s1, l1)?, f32_slice(op, s2, l2)?, f32_slice(op, s3, l3)?);
        let d = dims.d;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(d).enumerate().for_each(|(r, o)| {
            let (xr, yr) = (&x[r * d..(r + 1) * d], &y[r * d..(r + 1) * d]);
            let m = dims.m_row(r);
            let gr = &gate[m..m + d];
            wide(
                #[inline(always)]
                || {
                    for (o, ((x, y), g)) in o.iter_mut().zip(xr.iter().zip(yr).zip(gr)) {
                        *o = x + g * y;
                    }
                },
            )
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let op = self.name();
        let dims = Dims::of(op, y.shape(), &[gate.shape()], self.segments.as_ref())?;
        let grad = grad.contiguous()?;
        let (yv, gv, g) = (F32s::of(op, y)?, F32s::of(op, gate)?, F32s::of(op, &grad)?);
        let (yv, gv, g) = (yv.slice()?, gv.slice()?, g.slice()?);
        let d = dims.d;
        let mut dy = vec![0f32; yv.len()];
        let mut dgate = vec![0f32; yv.len()];
        dy.par_chunks_mut(d).zip(dgate.par_chunks_mut(d)).enumerate().for_each(|(r, (dyr, dgr))| {
            let m = dims.m_row(r);
            let (gr, yr, gate) = (&g[r * d..(r + 1) * d], &yv[r * d..(r + 1) * d], &gv[m..m + d]);
            wide(
                #[inline(always)]
                || {
                    for (((dy, dg), (g, y)), gate) in
                        dyr.iter_mut().zip(dgr.iter_mut()).zip(gr.iter().zip(yr)).zip(gate)
                    {
                        *dy = g * gate;
                        *dg = g * y;
                    }
                },
            )
        });
        let dev = y.device();
        let dy = Tensor::from_vec(dy, y.shape(), dev)?;
        let dgate = reduce_tokens(&dgate, &dims, dev)?;
        Ok((Some(grad.clone()), Some(dy), Some(dgate)))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// layer_norm + modulate from candle ops (the definition).
    /// The fallback other devices and dtypes take (the op-by-op definition).
    fn ln_modulate_ref(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Tensor {
        crate::nn::composed::ln_modulate(x, shift, scale).unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let m = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-6);
        d / m
    }

    fn var(shape: (usize, usize, usize), std: f32, mean: f32) -> Var {
        Var::from_tensor(&(Tensor::randn(0f32, std, shape, &Device::Cpu).unwrap() + mean as f64).unwrap()).unwrap()
    }

    /// Forward and every gradient of `ours` and `reference` under a random upstream
    /// gradient, within 1e-4 relative.
    fn check(
        (b, n, d): (usize, usize, usize),
        per_token: bool,
        ours: impl Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
        reference: impl Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
        same_shape_second: bool,
    ) {
        let mn = if per_token { n } else { 1 };
        // An offset mean: the norm must not lose precision on it.
        let x = var((b, n, d), 2.0, 3.0);
        let second = if same_shape_second { var((b, n, d), 1.0, 0.0) } else { var((b, mn, d), 0.5, 0.1) };
        let third = var((b, mn, d), 0.5, -0.2);
        let w = Tensor::randn(0f32, 1.0, (b, n, d), &Device::Cpu).unwrap();
        let y1 = ours(&x, &second, &third);
        let y2 = reference(&x, &second, &third);
        assert!(max_rel(&y1, &y2) < 1e-4, "forward {}", max_rel(&y1, &y2));
        let g1 = (y1 * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (y2 * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [("x", &x), ("second", &second), ("third", &third)] {
            let (a, r) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            assert_eq!(a.dims(), r.dims(), "{name}");
            assert!(max_rel(a, r) < 1e-4, "grad {name} ({b},{n},{d}) per_token {per_token}: {}", max_rel(a, r));
        }
    }

    #[test]
    fn ln_modulate_matches_the_op_by_op_version_and_its_gradients() {
        // Odd shapes, per-token and per-sample modulation, and the paper's width.
        for (shape, per_token) in [((2, 7, 13), true), ((3, 5, 9), false), ((1, 40, 384), true), ((2, 17, 384), false)]
        {
            check(shape, per_token, |x, s, c| ln_modulate(x, s, c, None).unwrap(), ln_modulate_ref, false);
        }
    }

    #[test]
    fn gated_residual_matches_the_op_by_op_version_and_its_gradients() {
        let reference = |x: &Tensor, y: &Tensor, g: &Tensor| crate::nn::composed::gated_residual(x, y, g).unwrap();
        for (shape, per_token) in [((2, 7, 13), true), ((3, 5, 9), false), ((1, 40, 384), true), ((2, 17, 384), false)]
        {
            check(shape, per_token, |x, y, g| gated_residual(x, y, g, None).unwrap(), reference, true);
        }
    }

    /// Per-segment modulations against the op-by-op version on the expanded `[B, N, D]`
    /// modulation: the values and every gradient (the reference's flows back through the
    /// expansion's index-select). Segments of 3, 1, 5 and 4 tokens and a segment that
    /// returns later (its tokens in two runs).
    #[test]
    fn per_segment_modulation_matches_the_expanded_one_and_its_gradients() {
        let dev = Device::Cpu;
        let of_token: Vec<u32> = [0, 0, 0, 1, 2, 2, 2, 2, 2, 3, 3, 3, 3, 1, 1].to_vec();
        let n = of_token.len();
        let segs = TokenSegments::new(of_token, &dev).unwrap();
        assert_eq!(segs.count(), 4);
        for (b, d) in [(2, 13), (1, 384)] {
            let x = var((b, n, d), 2.0, 3.0);
            let y = var((b, n, d), 1.0, 0.0);
            let (m1, m2) = (var((b, 4, d), 0.5, 0.1), var((b, 4, d), 0.5, -0.2));
            let w = Tensor::randn(0f32, 1.0, (b, n, d), &dev).unwrap();
            let ours = ln_modulate(&x, &m1, &m2, Some(&segs)).unwrap();
            let (e1, e2) = (segs.expand(&m1).unwrap(), segs.expand(&m2).unwrap());
            let theirs = ln_modulate_ref(&x, &e1, &e2);
            assert!(max_rel(&ours, &theirs) < 1e-4, "ln_modulate forward {}", max_rel(&ours, &theirs));
            let ours_r = gated_residual(&ours, &y, &m2, Some(&segs)).unwrap();
            let theirs_r = crate::nn::composed::gated_residual(&theirs, &y, &e2).unwrap();
            assert!(max_rel(&ours_r, &theirs_r) < 1e-4, "gated_residual forward");
            let g1 = (ours_r * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs_r * &w).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("x", &x), ("y", &y), ("shift", &m1), ("scale and gate", &m2)] {
                let (a, r) = (g1.get(v).unwrap(), g2.get(v).unwrap());
                assert_eq!(a.dims(), r.dims(), "{name}");
                assert!(max_rel(a, r) < 1e-4, "grad {name} (b {b}, d {d}): {}", max_rel(a, r));
            }
        }
        // A map of the wrong length, or modulations of the wrong segment count, are errors.
        let x = Tensor::zeros((1, n + 1, 4), candle_core::DType::F32, &dev).unwrap();
        let m = Tensor::zeros((1, 4, 4), candle_core::DType::F32, &dev).unwrap();
        let e = ln_modulate(&x, &m, &m, Some(&segs)).unwrap_err().to_string();
        assert!(e.contains("segment map"), "{e}");
        let x = Tensor::zeros((1, n, 4), candle_core::DType::F32, &dev).unwrap();
        let m3 = Tensor::zeros((1, 3, 4), candle_core::DType::F32, &dev).unwrap();
        let e = gated_residual(&x, &x, &m3, Some(&segs)).unwrap_err().to_string();
        assert!(e.contains("[1, 4, 4]"), "{e}");
    }

    #[test]
    fn without_modulation_it_is_candles_layer_norm() {
        let x = Tensor::randn(0f32, 3.0, (2, 5, 16), &Device::Cpu).unwrap();
        let zeros = Tensor::zeros((2, 1, 16), candle_core::DType::F32, &Device::Cpu).unwrap();
        let ones = Tensor::ones(16, candle_core::DType::F32, &Device::Cpu).unwrap();
        let fused = candle_nn::ops::layer_norm(&x, &ones, &ones.zeros_like().unwrap(), LN_EPS).unwrap();
        assert!(max_rel(&ln_modulate(&x, &zeros, &zeros, None).unwrap(), &fused) < 1e-4);
    }

    #[test]
    fn mismatched_modulation_shapes_are_errors() {
        let x = Tensor::zeros((2, 3, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let bad = Tensor::zeros((2, 2, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let e = ln_modulate(&x, &bad, &bad, None).unwrap_err().to_string();
        assert!(e.contains("[2, 3, 4] or [2, 1, 4]"), "{e}");
        assert!(gated_residual(&x, &x, &bad, None).is_err());
    }
}
