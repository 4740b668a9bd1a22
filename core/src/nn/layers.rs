//! Transformer building blocks: adaLN-Zero DiT block, final layer, timestep embedder.
//!
//! Layer norm, RoPE and attention are our custom ops (`adaln`, `rope`, `attention`):
//! candle's fused `layer_norm`, `rotary_emb` and `sdpa` have no backward pass, so
//! gradients would silently stop (docs/architecture.md, "Decisions where we departed from
//! the obvious").

use candle_core::{D, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::error::Result;
use crate::nn::adaln::{TokenSegments, gated_residual, ln_modulate};
use crate::nn::rope::RopeTables;

/// y = x W^T + b over the last dim of any-rank x.
///
/// Unlike `candle_nn::Linear`, which broadcasts W over the batch and runs one small GEMM
/// per sample, this folds all leading dims into the rows of a single GEMM — several times
/// faster for `[B, N, in]` inputs on the CPU.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`
    weight: Tensor,
    /// `[out]`
    bias: Tensor,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Tensor) -> Self {
        Self { weight, bias }
    }

    /// Initialised with `init` weights and zero bias.
    pub fn with_init(in_dim: usize, out_dim: usize, init: Init, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
        let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    /// Computes in x's dtype: f32 weights meet bf16 activations as a bf16 copy (mixed
    /// precision; the gradient flows back to the f32 weights through the cast).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, crate::nn::bias::linear)
    }

    /// `gelu(x) W^T + b`, the activation inside the op (`nn::bias::gelu_linear`).
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, crate::nn::bias::gelu_linear)
    }

    /// `op(x as [rows, in], W, b)` with x's leading dims folded into rows and unfolded after.
    fn apply(&self, x: &Tensor, op: impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim.max(1);
        let (weight, bias) = (self.weight.to_dtype(x.dtype())?, self.bias.to_dtype(x.dtype())?);
        let y = op(&x.reshape((rows, in_dim))?, &weight, &bias)?;
        let mut out_dims = dims.to_vec();
        let last = out_dims.len() - 1;
        out_dims[last] = self.weight.dim(0)?;
        Ok(y.reshape(out_dims)?)
    }
}

/// A linear layer with Xavier-uniform weights and zero bias (the DiT initialisation).
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = (6.0 / (in_dim + out_dim) as f64).sqrt();
    Linear::with_init(in_dim, out_dim, Init::Uniform { lo: -bound, up: bound }, vb)
}

/// A zero-initialised linear layer (adaLN-Zero modulation and output heads).
pub fn zero_linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    Linear::with_init(in_dim, out_dim, Init::Const(0.0), vb)
}

/// Per-segment conditioning.
///
/// adaLN is evaluated once per (sample, segment) — every token of a segment shares its
/// stream's flow time, proprio and task — and the fused adaLN ops read each token's
/// segment row in place (`nn::adaln::TokenSegments`), so the modulation is never expanded
/// to the tokens.
#[derive(Debug, Clone)]
pub struct SegmentCond {
    /// SiLU(c): `[B, S, cond_dim]`.
    pub silu_c: Tensor,
    /// The segment of each token, or `None` when S = 1.
    pub segments: Option<TokenSegments>,
}

impl SegmentCond {
    /// Applies a modulation layer per segment and splits it into `parts`, each `[B, S,
    /// out / parts]` (contiguous, so the split's backward runs over segments, not tokens).
    fn per_segment(&self, ada: &Linear, parts: usize) -> Result<Vec<Tensor>> {
        let m = ada.forward(&self.silu_c)?;
        Ok(m.chunk(parts, D::Minus1)?.into_iter().map(|c| c.contiguous()).collect::<candle_core::Result<_>>()?)
    }
}

/// A DiT block: adaLN-Zero modulated self-attention (with axial RoPE) and MLP.
#[derive(Debug, Clone)]
pub struct Block {
    qkv: Linear,
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
    ada: Linear,
    heads: usize,
}

impl Block {
    pub fn new(width: usize, heads: usize, cond_dim: usize, mlp_ratio: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            qkv: linear(width, 3 * width, vb.pp("qkv"))?,
            proj: linear(width, width, vb.pp("proj"))?,
            fc1: linear(width, mlp_ratio * width, vb.pp("fc1"))?,
            fc2: linear(mlp_ratio * width, width, vb.pp("fc2"))?,
            ada: zero_linear(cond_dim, 6 * width, vb.pp("ada"))?,
            heads,
        })
    }

    /// x `[B, N, width]`; `mask` additive `[N, N]` (0 or -inf-like) or None for full attention.
    pub fn forward(&self, x: &Tensor, cond: &SegmentCond, rope: &RopeTables, mask: Option<&Tensor>) -> Result<Tensor> {
        let tracked = x.track_op() || self.qkv.weight.track_op();
        if tracked && crate::nn::composed::fused(x) {
            // Training on the CPU: attention straight from the packed projection (one
            // graph node where the split into heads made a dozen, see `qkv_attention`).
            let attend =
                |y: &Tensor| crate::nn::attention::qkv_attention(&self.qkv.forward(y)?, self.heads, rope, mask);
            return self.residual_stream(x, cond, attend);
        }
        Ok(self.forward_with_prefix(x, cond, rope, mask, None, None)?.0)
    }

    /// The block around its attention: `attend` maps the modulated input `[B, N, width]`
    /// to the attention output (before the projection) of the same shape.
    fn residual_stream(
        &self,
        x: &Tensor,
        cond: &SegmentCond,
        attend: impl FnOnce(&Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let m = cond.per_segment(&self.ada, 6)?;
        let (shift1, scale1, gate1, shift2, scale2, gate2) = (&m[0], &m[1], &m[2], &m[3], &m[4], &m[5]);
        let segs = cond.segments.as_ref();
        let y = ln_modulate(x, shift1, scale1, segs)?;
        let x = gated_residual(x, &self.proj.forward(&attend(&y)?)?, gate1, segs)?;
        let y = ln_modulate(&x, shift2, scale2, segs)?;
        let mlp = self.fc2.forward_gelu(&self.fc1.forward(&y)?)?;
        gated_residual(&x, &mlp, gate2, segs)
    }

    /// As [`Block::forward`], with the keys and values of earlier tokens prepended
    /// (`prefix`: post-RoPE k, v `[B, heads, P, head_dim]`), so only x's tokens are
    /// computed. `mask` is then `[N, P + N]`. Returns the output and x's own post-RoPE
    /// k, v (to extend a cache). With `weights`, pushes the head-averaged attention
    /// probabilities `[B, N, P + N]`.
    pub fn forward_with_prefix(
        &self,
        x: &Tensor,
        cond: &SegmentCond,
        rope: &RopeTables,
        mask: Option<&Tensor>,
        prefix: Option<(&Tensor, &Tensor)>,
        weights: Option<&mut Vec<Tensor>>,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let mut kv = None;
        let out = self.residual_stream(x, cond, |y| {
            let (a, k, v) = self.attention(y, rope, mask, prefix, weights)?;
            kv = Some((k, v));
            Ok(a)
        })?;
        let (k, v) = kv.ok_or_else(|| crate::error::ModarError::Batch("block: attention did not run".into()))?;
        Ok((out, k, v))
    }

    fn attention(
        &self,
        y: &Tensor,
        rope: &RopeTables,
        mask: Option<&Tensor>,
        prefix: Option<(&Tensor, &Tensor)>,
        weights: Option<&mut Vec<Tensor>>,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, n, width) = y.dims3()?;
        let head_dim = width / self.heads;
        let qkv = self.qkv.forward(y)?.reshape((b, n, 3, self.heads, head_dim))?.permute((2, 0, 3, 1, 4))?;
        let q = rope.apply(&qkv.get(0)?.contiguous()?)?;
        let k = rope.apply(&qkv.get(1)?.contiguous()?)?;
        let v = qkv.get(2)?.contiguous()?;
        // Keys and values in order: the cached prefix (if any), then these tokens'.
        let parts: Vec<(&Tensor, &Tensor)> = prefix.into_iter().chain([(&k, &v)]).collect();
        // The cached prefix is read in place (no concatenation) by the tiled inference
        // kernel, which also averages the probabilities over heads when inspection asks;
        // with gradients this is the differentiable attention op.
        let (a, p) = crate::nn::tiled::attention_and_weights(&q, &parts, mask, weights.is_some())?;
        if let (Some(w), Some(p)) = (weights, p) {
            w.push(p);
        }
        Ok((a.transpose(1, 2)?.reshape((b, n, width))?, k, v))
    }
}

/// The DiT final layer: layer norm, adaLN shift/scale, linear to the token dim; zero init.
#[derive(Debug, Clone)]
pub struct FinalLayer {
    ada: Linear,
    out: Linear,
}

impl FinalLayer {
    pub fn new(width: usize, cond_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            ada: zero_linear(cond_dim, 2 * width, vb.pp("ada"))?,
            out: zero_linear(width, out_dim, vb.pp("out"))?,
        })
    }

    pub fn forward(&self, x: &Tensor, cond: &SegmentCond) -> Result<Tensor> {
        let m = cond.per_segment(&self.ada, 2)?;
        self.out.forward(&ln_modulate(x, &m[0], &m[1], cond.segments.as_ref())?)
    }
}

/// Sinusoidal embedding of 1000 * tau followed by an MLP (the DiT timestep embedder).
#[derive(Debug, Clone)]
pub struct TimestepEmbedder {
    fc1: Linear,
    fc2: Linear,
    freqs: usize,
}

impl TimestepEmbedder {
    pub const FREQUENCIES: usize = 256;

    pub fn new(width: usize, vb: VarBuilder) -> Result<Self> {
        let freqs = Self::FREQUENCIES;
        let init = Init::Randn { mean: 0.0, stdev: 0.02 };
        let fc1 = Linear::with_init(freqs, width, init, vb.pp("fc1"))?;
        let fc2 = Linear::with_init(width, width, init, vb.pp("fc2"))?;
        Ok(Self { fc1, fc2, freqs })
    }

    /// tau `[..]` in [0, 1] -> `[.., width]`.
    pub fn forward(&self, tau: &Tensor) -> Result<Tensor> {
        let half = self.freqs / 2;
        let freqs: Vec<f32> = (0..half).map(|i| (-(1e4f64.ln()) * i as f64 / half as f64).exp() as f32).collect();
        let freqs = Tensor::from_vec(freqs, half, tau.device())?;
        let angle = (tau.unsqueeze(D::Minus1)? * 1000.0)?.broadcast_mul(&freqs)?;
        let emb = Tensor::cat(&[angle.cos()?, angle.sin()?], D::Minus1)?;
        self.fc2.forward(&self.fc1.forward(&emb)?.silu()?)
    }
}
