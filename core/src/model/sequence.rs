//! Assembling a token sequence from segments: concatenated tokens, per-segment
//! condition, RoPE tables and the formulation's attention mask (the paper's §3.2
//! "Block-causal modality generation": one pass supervises every stage through context
//! and prediction copies under a block-causal mask).

use candle_core::{DType, Tensor};

use crate::error::Result;
use crate::formulation::{Formulation, Role, token_mask};
use crate::model::Wam;
use crate::nn::adaln::TokenSegments;
use crate::nn::layers::SegmentCond;
use crate::nn::rope::RopeTables;
use crate::stream::Modality;

/// Additive mask value for "may not attend" (finite so gradients never see inf * 0).
pub const MASKED: f32 = -1e9;

/// One contiguous run of tokens that share a role and a flow time.
#[derive(Debug, Clone)]
pub struct Segment<'a> {
    pub role: Role,
    /// Embedded tokens `[B, L, D]`.
    pub tokens: Tensor,
    /// Flow time of the segment per sample `[B]` (1 = clean).
    pub tau: Tensor,
    pub rope: &'a RopeTables,
}

/// A sequence ready for the trunk.
#[derive(Debug, Clone)]
pub struct Sequence {
    /// `[B, N, D]`
    pub x: Tensor,
    pub cond: SegmentCond,
    pub rope: RopeTables,
    /// Additive `[N, N]` mask, or None when every token may see every other.
    pub mask: Option<Tensor>,
    /// (role, first token, token count) per segment.
    pub spans: Vec<(Role, usize, usize)>,
}

impl Sequence {
    /// Concatenates `segments`; `base` `[B, D]` is the sample condition (proprio + task).
    pub fn assemble(
        model: &Wam,
        base: &Tensor,
        segments: &[Segment],
        formulation: Formulation,
        order: &[Modality],
    ) -> Result<Self> {
        let device = model.device();
        let lens: Vec<usize> = segments.iter().map(|s| s.tokens.dim(1)).collect::<candle_core::Result<_>>()?;
        let toks: Vec<&Tensor> = segments.iter().map(|s| &s.tokens).collect();
        let x = Tensor::cat(&toks, 1)?;
        let taus: Vec<Tensor> = segments.iter().map(|s| s.tau.unsqueeze(1)).collect::<candle_core::Result<_>>()?;
        let silu_c = model.condition(base, &Tensor::cat(&taus, 1)?)?;
        let token_segments = if segments.len() > 1 {
            let idx: Vec<u32> = lens.iter().enumerate().flat_map(|(i, &l)| std::iter::repeat_n(i as u32, l)).collect();
            Some(TokenSegments::new(idx, device)?)
        } else {
            None
        };
        let ropes: Vec<&RopeTables> = segments.iter().map(|s| s.rope).collect();
        let rope = RopeTables::cat(&ropes)?;
        let roles: Vec<Role> = segments.iter().map(|s| s.role).collect();
        let keyed: Vec<(Role, usize)> = roles.iter().copied().zip(lens.iter().copied()).collect();
        let mask = attention_mask(model, formulation, order, &keyed, &keyed)?;
        let mut spans = Vec::with_capacity(segments.len());
        let mut start = 0;
        for (role, len) in roles.into_iter().zip(lens) {
            spans.push((role, start, len));
            start += len;
        }
        Ok(Self { x, cond: SegmentCond { silu_c, segments: token_segments }, rope, mask, spans })
    }

    /// Index of the segment with `role`.
    pub fn segment(&self, role: Role) -> Option<usize> {
        self.spans.iter().position(|s| s.0 == role)
    }
}

/// The additive mask `[Nq, Nk]` for query segments attending to key segments
/// (each given as (role, tokens)), or None when nothing is masked.
pub fn attention_mask(
    model: &Wam,
    formulation: Formulation,
    order: &[Modality],
    queries: &[(Role, usize)],
    keys: &[(Role, usize)],
) -> Result<Option<Tensor>> {
    let seg_mask: Vec<Vec<bool>> =
        queries.iter().map(|q| keys.iter().map(|k| formulation.visible(q.0, k.0, order)).collect()).collect();
    if seg_mask.iter().flatten().all(|&v| v) {
        return Ok(None);
    }
    let q_lens: Vec<usize> = queries.iter().map(|q| q.1).collect();
    let k_lens: Vec<usize> = keys.iter().map(|k| k.1).collect();
    let (nq, nk) = (q_lens.iter().sum::<usize>(), k_lens.iter().sum::<usize>());
    let values: Vec<f32> =
        token_mask(&seg_mask, &q_lens, &k_lens).into_iter().map(|v| if v { 0.0 } else { MASKED }).collect();
    Ok(Some(Tensor::from_vec(values, (nq, nk), model.device())?.to_dtype(DType::F32)?))
}
