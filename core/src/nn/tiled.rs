//! Inference attention as one CPU pass per (sample, head, query tile), over keys and values
//! held in parts: the KV cache's prefix and the new tokens, read where they lie.
//!
//! Sampling with the cache attends each phase's tokens to everything before them. Built
//! from tensor ops that meant, per block and Euler step: concatenating the whole cached
//! prefix with the new keys and values (a copy of the cache), a `[heads, queries, keys]`
//! score tensor, a second one of probabilities, and two batched matmuls over them. Here a
//! task takes `TILE` (128) query rows of one head: their scores against every part land in one
//! `[TILE, keys]` scratch block (reused across tasks), the masked softmax runs on it in
//! place, and the output rows accumulate `P_part V_part` part by part. Nothing of size
//! `[heads, queries, keys]` and no copy of the cache is made.
//!
//! Forward only (sampling records no graph); training keeps `nn::attention`, whose
//! backward recomputes probabilities. The GEMMs are the `gemm` crate's (candle's CPU matmul
//! backend), called on slices with explicit strides.

use candle_core::{D, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::nn::gemm::{Mat, Threads::One, gemm_into};
use crate::nn::softmax::row_in_place;

/// Query rows per task. Each task packs its keys and values for the GEMMs again, so fewer,
/// larger tiles pack less: measured on the paper inference, 32 rows were 4-7 % slower than
/// 64, 128 or 256 (all within 1 % of each other); 128 keeps the `[TILE, keys]` scratch at
/// 2 MB for the paper's 4,000-key phases and still gives every core tasks.
const TILE: usize = 128;

/// softmax(q k^T / sqrt(d) + mask) v for q `[B, heads, Nq, d]` over keys/values given as
/// parts `[B, heads, N_i, d]` in order (the concatenation along dim 2 is the key axis);
/// `mask` additive `[Nq, sum N_i]`. f32 CPU tensors that need no gradient take the tiled
/// kernel; anything else concatenates and runs `nn::attention::attention`.
pub fn attention_over_parts(q: &Tensor, parts: &[(&Tensor, &Tensor)], mask: Option<&Tensor>) -> Result<Tensor> {
    Ok(attention_and_weights(q, parts, mask, false)?.0)
}

/// As [`attention_over_parts`], and with `weights` also the head-averaged attention
/// probabilities `[B, Nq, sum N_i]` in f32 (what inspection draws). The tiled kernel keeps
/// each tile's probabilities where the softmax left them and averages them over heads in
/// one pass, instead of recomputing the scores and reducing `[B, heads, Nq, Nk]` with
/// tensor ops (which cost 12 % of a paper-preset inference at the default of one
/// attention capture per phase).
pub fn attention_and_weights(
    q: &Tensor,
    parts: &[(&Tensor, &Tensor)],
    mask: Option<&Tensor>,
    weights: bool,
) -> Result<(Tensor, Option<Tensor>)> {
    let tracked = q.track_op() || parts.iter().any(|(k, v)| k.track_op() || v.track_op());
    if !crate::nn::composed::fused(q) || tracked || parts.is_empty() {
        let (k, v) = concat(parts)?;
        let w = if weights {
            let p = crate::nn::attention::probabilities(q, &k, mask)?;
            Some(p.to_dtype(candle_core::DType::F32)?.mean(1)?)
        } else {
            None
        };
        return Ok((crate::nn::attention::attention(q, &k, &v, mask)?, w));
    }
    let (b, h, nq, d) = q.dims4()?;
    let mut keys = 0;
    for (k, v) in parts {
        let (kb, kh, n, kd) = k.dims4()?;
        if (kb, kh, kd) != (b, h, d) || v.dims4()? != (kb, kh, n, kd) {
            return Err(crate::error::ModarError::Batch(format!(
                "attention: q is {:?}, a key/value part is {:?}/{:?}",
                q.dims(),
                k.dims(),
                v.dims()
            )));
        }
        keys += n;
    }
    if let Some(m) = mask
        && m.dims() != [nq, keys]
    {
        return Err(crate::error::ModarError::Batch(format!(
            "attention: mask {:?} does not match {nq} queries x {keys} keys",
            m.dims()
        )));
    }
    let q = q.contiguous()?;
    let parts: Vec<(Tensor, Tensor)> =
        parts.iter().map(|(k, v)| Ok((k.contiguous()?, v.contiguous()?))).collect::<candle_core::Result<_>>()?;
    let mask = mask.map(|m| m.to_dtype(candle_core::DType::F32)?.contiguous()).transpose()?;
    let out = {
        let qv = crate::nn::cpu::F32s::of("attention", &q)?;
        let kv: Vec<_> = parts
            .iter()
            .map(|(k, v)| Ok((crate::nn::cpu::F32s::of("attention", k)?, crate::nn::cpu::F32s::of("attention", v)?)))
            .collect::<candle_core::Result<_>>()?;
        let mv = mask.as_ref().map(|m| crate::nn::cpu::F32s::of("attention", m)).transpose()?;
        let slices: Vec<(&[f32], &[f32], usize)> = kv
            .iter()
            .zip(&parts)
            .map(|((k, v), (kt, _))| Ok((k.slice()?, v.slice()?, kt.dim(2)?)))
            .collect::<candle_core::Result<_>>()?;
        let mask = mv.as_ref().map(|m| m.slice()).transpose()?;
        run(qv.slice()?, &slices, mask, Shape { bh: b * h, nq, keys, d }, weights)
    };
    let w = match out.1 {
        Some(p) => Some(Tensor::from_vec(head_mean(&p, b, h, nq * keys), (b, nq, keys), q.device())?),
        None => None,
    };
    Ok((Tensor::from_vec(out.0, (b, h, nq, d), q.device())?, w))
}

/// The mean over heads of probabilities `[b, h, n]` (n = queries x keys): `[b, n]`, in
/// parallel over row blocks, adding the heads in order.
fn head_mean(p: &[f32], b: usize, h: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; b * n];
    const BLOCK: usize = 1 << 14;
    let inv = 1.0 / h as f32;
    out.par_chunks_mut(n.max(1)).enumerate().for_each(|(bb, row)| {
        row.par_chunks_mut(BLOCK).enumerate().for_each(|(c, o)| {
            let at = c * BLOCK;
            for hh in 0..h {
                let src = &p[(bb * h + hh) * n + at..(bb * h + hh) * n + at + o.len()];
                for (d, &v) in o.iter_mut().zip(src) {
                    *d += v;
                }
            }
            for d in o.iter_mut() {
                *d *= inv;
            }
        });
    });
    out
}

fn concat(parts: &[(&Tensor, &Tensor)]) -> Result<(Tensor, Tensor)> {
    let ks: Vec<&Tensor> = parts.iter().map(|p| p.0).collect();
    let vs: Vec<&Tensor> = parts.iter().map(|p| p.1).collect();
    Ok((Tensor::cat(&ks, D::Minus2)?, Tensor::cat(&vs, D::Minus2)?))
}

#[derive(Debug, Clone, Copy)]
struct Shape {
    bh: usize,
    nq: usize,
    keys: usize,
    d: usize,
}

/// One task of [`run`]: head row, first query, its output rows and (when kept) its rows of
/// probabilities.
type Task<'a> = (usize, usize, &'a mut [f32], Option<&'a mut [f32]>);

/// The kernel over flat slices: q `[bh, nq, d]`, parts (k, v `[bh, n, d]`, n), mask
/// `[nq, keys]`; returns `[bh, nq, d]`, and with `keep` the probabilities `[bh, nq, keys]`.
fn run(
    q: &[f32],
    parts: &[(&[f32], &[f32], usize)],
    mask: Option<&[f32]>,
    s: Shape,
    keep: bool,
) -> (Vec<f32>, Option<Vec<f32>>) {
    let Shape { bh, nq, keys, d } = s;
    let scale = 1.0 / (d as f32).sqrt();
    let mut out = vec![0f32; bh * nq * d];
    // Kept probabilities: each task's tile is its scratch block.
    let mut probs = if keep { vec![0f32; bh * nq * keys] } else { Vec::new() };
    if nq == 0 || d == 0 {
        return (out, keep.then_some(probs));
    }
    // Tasks: (head row, first query) with their disjoint output rows (and probability rows).
    let mut tasks: Vec<Task> = Vec::with_capacity(bh * nq.div_ceil(TILE));
    let mut kept_heads = probs.chunks_mut((nq * keys).max(1));
    for (i, head) in out.chunks_mut(nq * d).enumerate() {
        let mut kept_rows = if keep { kept_heads.next().map(|p| p.chunks_mut((TILE * keys).max(1))) } else { None };
        for (t, rows) in head.chunks_mut(TILE * d).enumerate() {
            tasks.push((i, t * TILE, rows, kept_rows.as_mut().and_then(Iterator::next)));
        }
    }
    tasks.into_par_iter().for_each_init(Vec::new, |scratch: &mut Vec<f32>, (i, r0, o, kept)| {
        let rows = o.len() / d;
        let sc = match kept {
            Some(p) => p,
            None => {
                scratch.resize(rows * keys, 0.0);
                &mut scratch[..rows * keys]
            }
        };
        let qt = &q[(i * nq + r0) * d..(i * nq + r0 + rows) * d];
        // Scores against every part, side by side in the scratch block.
        let mut col = 0;
        for &(k, _, n) in parts {
            if n > 0 {
                let kh = &k[i * n * d..(i + 1) * n * d];
                // K^T: element (dim c, key j) is kh[j * d + c].
                gemm_into(rows, n, d, &mut sc[col..], keys, Mat::rows(qt, d), Mat::transposed(kh, d), false, One);
            }
            col += n;
        }
        crate::nn::simd::wide(
            #[inline(always)]
            || {
                for (r, srow) in sc.chunks_exact_mut(keys).enumerate() {
                    row_in_place(srow, mask.map(|m| &m[(r0 + r) * keys..(r0 + r + 1) * keys]), scale);
                }
            },
        );
        // Output rows: sum over parts of P_part V_part.
        let (mut col, mut written) = (0, false);
        for &(_, v, n) in parts {
            if n > 0 {
                let vh = &v[i * n * d..(i + 1) * n * d];
                let p = Mat { data: &sc[col..], rs: keys, cs: 1 };
                gemm_into(rows, d, n, o, d, p, Mat::rows(vh, d), written, One);
                written = true;
            }
            col += n;
        }
    });
    (out, keep.then_some(probs))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    fn randn(shape: (usize, usize, usize, usize)) -> Tensor {
        Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap()
    }

    /// Random q `[b, h, nq, d]` and key/value parts of the given lengths.
    fn case(b: usize, h: usize, nq: usize, lens: &[usize], d: usize) -> (Tensor, Vec<(Tensor, Tensor)>) {
        (randn((b, h, nq, d)), lens.iter().map(|&n| (randn((b, h, n, d)), randn((b, h, n, d)))).collect())
    }

    /// A block-causal-like mask: query r sees keys up to `prefix + r + 2`.
    fn mask(nq: usize, keys: usize) -> Tensor {
        let prefix = keys - nq;
        let m: Vec<f32> = (0..nq * keys).map(|i| if i % keys > prefix + i / keys + 2 { -1e9 } else { 0.0 }).collect();
        Tensor::from_vec(m, (nq, keys), &Device::Cpu).unwrap()
    }

    #[test]
    fn parts_match_the_concatenated_attention_on_odd_shapes() {
        // Queries in one partial tile, exactly one, and over several (TILE is 128); parts of
        // odd lengths, an empty one, a single one.
        for (b, h, nq, lens, d) in [
            (1, 1, 1, vec![1], 4),
            (2, 3, 7, vec![5, 7], 8),
            (1, 2, 33, vec![0, 40, 33], 16),
            (1, 1, TILE, vec![TILE], 8),
            (1, 2, 2 * TILE + 3, vec![300, 2 * TILE + 3], 64),
        ] {
            let (q, parts) = case(b, h, nq, &lens, d);
            let refs: Vec<(&Tensor, &Tensor)> = parts.iter().map(|(k, v)| (k, v)).collect();
            let keys: usize = lens.iter().sum();
            let (k, v) = concat(&refs).unwrap();
            let m = mask(nq, keys);
            for mk in [None, Some(&m)] {
                let ours = attention_over_parts(&q, &refs, mk).unwrap();
                let theirs = crate::nn::attention::attention(&q, &k, &v, mk).unwrap();
                let diff = max_diff(&ours, &theirs);
                assert!(diff < 1e-5, "{b}x{h}x{nq} over {lens:?}, mask {}: {diff}", mk.is_some());
            }
        }
    }

    #[test]
    fn kept_weights_are_the_head_mean_of_the_probabilities_and_leave_the_output_alone() {
        for (b, h, nq, lens, d) in [
            (1, 1, 1, vec![1], 4),
            (2, 3, 7, vec![5, 7], 8),
            (1, 2, 33, vec![0, 40, 33], 16),
            (2, 6, TILE + 5, vec![200, TILE + 5], 32),
        ] {
            let (q, parts) = case(b, h, nq, &lens, d);
            let refs: Vec<(&Tensor, &Tensor)> = parts.iter().map(|(k, v)| (k, v)).collect();
            let keys: usize = lens.iter().sum();
            let (k, _) = concat(&refs).unwrap();
            let m = mask(nq, keys);
            for mk in [None, Some(&m)] {
                let (out, w) = attention_and_weights(&q, &refs, mk, true).unwrap();
                let w = w.unwrap();
                assert_eq!(w.dims(), [b, nq, keys]);
                let theirs = crate::nn::attention::probabilities(&q, &k, mk).unwrap().mean(1).unwrap();
                let diff = max_diff(&w, &theirs);
                assert!(diff < 1e-6, "{b}x{h}x{nq} over {lens:?}, mask {}: weights off by {diff}", mk.is_some());
                // Rows are distributions; masked keys get nothing.
                let sums = w.sum(2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "row sums {sums:?}");
                if mk.is_some() {
                    let wv = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    let mv = m.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    for (i, &x) in wv.iter().enumerate() {
                        assert!(mv[i % (nq * keys)] == 0.0 || x == 0.0, "a masked key has weight {x}");
                    }
                }
                // Keeping the weights changes nothing in the output, bit for bit.
                let plain = attention_over_parts(&q, &refs, mk).unwrap();
                assert_eq!(max_diff(&out, &plain), 0.0);
            }
        }
        // The differentiable path gives the same weights.
        let q = Var::from_tensor(&randn((1, 2, 5, 8))).unwrap();
        let (k1, v1) = (randn((1, 2, 9, 8)), randn((1, 2, 9, 8)));
        let (_, tracked) = attention_and_weights(&q, &[(&k1, &v1)], None, true).unwrap();
        let (_, fused) = attention_and_weights(q.as_tensor(), &[(&k1, &v1)], None, true).unwrap();
        assert!(max_diff(&tracked.unwrap(), &fused.unwrap()) < 1e-6);
    }

    #[test]
    fn tracked_inputs_take_the_differentiable_op_and_bad_shapes_are_errors() {
        let q = Var::from_tensor(&randn((1, 2, 5, 8))).unwrap();
        let (k1, v1, k2, v2) = (randn((1, 2, 3, 8)), randn((1, 2, 3, 8)), randn((1, 2, 5, 8)), randn((1, 2, 5, 8)));
        let out = attention_over_parts(&q, &[(&k1, &v1), (&k2, &v2)], None).unwrap();
        let grads = out.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&q).is_some(), "the gradient reaches q");
        let wrong = randn((1, 2, 4, 7));
        assert!(attention_over_parts(q.as_tensor(), &[(&wrong, &wrong)], None).is_err());
        let bad_mask = Tensor::zeros((5, 9), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(attention_over_parts(q.as_tensor(), &[(&k1, &v1), (&k2, &v2)], Some(&bad_mask)).is_err());
    }
}
