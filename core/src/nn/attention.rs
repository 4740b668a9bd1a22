//! Memory-lean scaled dot-product attention with a hand-written backward pass.
//!
//! Built from basic candle ops, attention keeps every `[B, heads, N, N]` intermediate
//! (scores, masked scores, shifted, exp, probabilities) alive for the backward pass: about
//! 2 GB per block for the paper's 3,856-token training sequence. This op keeps only q, k, v
//! and the output; its backward recomputes the probabilities chunk by chunk (the
//! FlashAttention recipe, at tensor granularity). candle's own `sdpa` has no backward.
//!
//! Block-causal masks are mostly masked: the paper's training sequence lets 40 % of its
//! (query, key) pairs attend. On the CPU in f32 the op reads the mask once (cached per mask
//! tensor) into runs of query rows that share one mask row, and computes each run against
//! only the keys it may see (gathered), so the masked 60 % of every score GEMM, softmax and
//! gradient GEMM is never computed. This is exact: a masked key's probability in the dense
//! computation is exactly 0 (below the softmax's cut-off), and it contributes nothing to
//! any gradient.

use std::sync::{Arc, LazyLock, Mutex};

use candle_core::{CpuStorage, CustomOp3, D, DType, Device, InplaceOp3, Layout, Shape, Tensor, TensorId};
use rayon::prelude::*;

use crate::error::Result;
use crate::nn::cpu::F32s;
use crate::nn::rope::RopeTables;

/// Upper bound on the bytes of one chunk's `[chunk, N, N]` probability tensor.
const CHUNK_BYTES: usize = 64 << 20;
/// Mask values at or below this are skipped keys (`model::sequence::MASKED` is -1e9): with
/// at least one visible key in the row, such a logit is far below the softmax cut-off, so
/// its probability is exactly 0 in the dense computation too.
const SKIPPED: f32 = -1e8;
/// Below this many query rows per run on average, runs are too short for their GEMMs to pay
/// (a causal mask gives one row per run) and the op computes the dense masked product.
const MIN_RUN: usize = 16;

/// softmax(q k^T * scale + mask) v over `[B, heads, N, d]` tensors; `mask` is additive `[N, N]`.
/// On the CPU the op needs f32; another dtype there (bf16) runs the same chunks as plain
/// candle ops (differentiated by candle, without the memory-lean backward).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let d = q.dim(D::Minus1)?;
    let op = Attention { scale: 1.0 / (d as f64).sqrt(), mask: mask.cloned(), chunk_bytes: CHUNK_BYTES };
    if q.device().is_cpu() && q.dtype() != candle_core::DType::F32 {
        return Ok(op.forward(&q.contiguous()?, &k.contiguous()?, &v.contiguous()?)?);
    }
    Ok(q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)?)
}

/// The attention probabilities `[B, heads, Nq, Nk]` (for inspection; not differentiable).
pub fn probabilities(q: &Tensor, k: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let (b, h, nq, d) = q.dims4()?;
    let nk = k.dim(2)?;
    let op = Attention { scale: 1.0 / (d as f64).sqrt(), mask: mask.cloned(), chunk_bytes: CHUNK_BYTES };
    let p = op.probs(&q.detach().reshape((b * h, nq, d))?, &k.detach().reshape((b * h, nk, d))?, mask)?;
    Ok(p.reshape((b, h, nq, nk))?)
}

struct Attention {
    scale: f64,
    mask: Option<Tensor>,
    /// Upper bound on one chunk's probabilities (CHUNK_BYTES; tests use less to chunk
    /// small inputs).
    chunk_bytes: usize,
}

fn as_tensor(s: &CpuStorage, l: &Layout) -> candle_core::Result<Tensor> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((start, end)) => Tensor::from_slice(&data[start..end], l.shape(), &Device::Cpu),
        None => candle_core::bail!("attention expects contiguous inputs"),
    }
}

/// A run of consecutive query rows that share one mask row, and the keys that row sees.
#[derive(Debug)]
pub(crate) struct Run {
    pub start: usize,
    pub len: usize,
    pub keys: Keys,
}

#[derive(Debug)]
pub(crate) enum Keys {
    /// Every key, with nothing added to the scores.
    All,
    /// Only these keys (as a u32 index tensor, and as indices), with nothing added; every
    /// other key is skipped.
    Some(Tensor, Vec<usize>),
    /// Every key, with the mask's rows added (values other than 0 and skipped, or a row
    /// that sees nothing, which the softmax makes uniform).
    Masked,
}

/// The runs of the last few masks seen (a training step builds one mask and every block's
/// forward and backward reads it).
type Runs = Arc<Vec<Run>>;
static RUNS: LazyLock<Mutex<Vec<(TensorId, Runs)>>> = LazyLock::new(|| Mutex::new(Vec::new()));
const CACHED_MASKS: usize = 4;

/// The runs of an additive `[nq, nk]` mask; one masked run where runs would be too short.
fn runs_of(mask: &[f32], nq: usize, nk: usize, device: &Device) -> candle_core::Result<Vec<Run>> {
    let dense = || vec![Run { start: 0, len: nq, keys: Keys::Masked }];
    if nk == 0 || mask.len() != nq * nk {
        return Ok(dense());
    }
    let row = |i: usize| &mask[i * nk..(i + 1) * nk];
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    let mut bounds = Vec::new();
    let mut start = 0;
    while start < nq {
        let mut end = start + 1;
        while end < nq && same(row(end), row(start)) {
            end += 1;
        }
        bounds.push((start, end - start));
        start = end;
    }
    if bounds.len() * MIN_RUN > nq {
        return Ok(dense());
    }
    bounds
        .into_iter()
        .map(|(start, len)| {
            let r = row(start);
            let mut visible = Vec::new();
            let mut other = false;
            for (j, &v) in r.iter().enumerate() {
                if v == 0.0 {
                    visible.push(j as u32);
                } else if v > SKIPPED || v.is_nan() {
                    other = true;
                }
            }
            let keys = if other || visible.is_empty() {
                Keys::Masked
            } else if visible.len() == nk {
                Keys::All
            } else {
                let n = visible.len();
                let list = visible.iter().map(|&j| j as usize).collect();
                Keys::Some(Tensor::from_vec(visible, n, device)?, list)
            };
            Ok(Run { start, len, keys })
        })
        .collect()
}

impl Attention {
    /// Rows of `[B*heads]` per chunk so a chunk's `[c, N, N]` stays under `chunk_bytes`.
    fn chunk(&self, bh: usize, n: usize) -> usize {
        (self.chunk_bytes / (n * n * 4).max(1)).clamp(1, bh.max(1))
    }

    /// The runs of query rows to compute (`nq` queries over `nk` keys): from the mask on
    /// the CPU in f32, else (and without a mask) one run of every row.
    fn runs(&self, q: &Tensor, nq: usize, nk: usize) -> candle_core::Result<Runs> {
        self.runs_for(crate::nn::composed::fused(q), q.device(), nq, nk)
    }

    /// [`Attention::runs`] for queries on `device`, `cpu_f32` when they are f32 on the CPU.
    fn runs_for(&self, cpu_f32: bool, device: &Device, nq: usize, nk: usize) -> candle_core::Result<Runs> {
        let whole = |keys| Ok(Arc::new(vec![Run { start: 0, len: nq, keys }]));
        let Some(mask) = &self.mask else { return whole(Keys::All) };
        if !cpu_f32 || mask.dtype() != DType::F32 || mask.dims() != [nq, nk] {
            return whole(Keys::Masked);
        }
        let mut cache = RUNS.lock().map_err(|_| candle_core::Error::Msg("attention: runs cache poisoned".into()))?;
        if let Some((_, runs)) = cache.iter().find(|(id, _)| *id == mask.id()) {
            return Ok(runs.clone());
        }
        let m = mask.contiguous()?;
        let runs = Arc::new(runs_of(crate::nn::cpu::F32s::of("attention", &m)?.slice()?, nq, nk, device)?);
        if cache.len() >= CACHED_MASKS {
            cache.remove(0);
        }
        cache.push((mask.id(), runs.clone()));
        Ok(runs)
    }

    /// A run's keys and values out of a chunk's `[c, Nk, d]`, and the mask rows it adds.
    fn run_inputs(&self, run: &Run, k: &Tensor, v: &Tensor) -> candle_core::Result<(Tensor, Tensor, Option<Tensor>)> {
        Ok(match &run.keys {
            Keys::All => (k.clone(), v.clone(), None),
            Keys::Some(idx, _) => (k.index_select(idx, 1)?, v.index_select(idx, 1)?, None),
            Keys::Masked => {
                let rows = |m: &Tensor| match run.start == 0 && m.dim(0).ok() == Some(run.len) {
                    true => Ok(m.clone()),
                    false => m.narrow(0, run.start, run.len),
                };
                (k.clone(), v.clone(), self.mask.as_ref().map(rows).transpose()?)
            }
        })
    }

    /// softmax(q k^T * scale + mask) v of q `[B, heads, Nq, d]`, k and v `[B, heads, Nk, d]`,
    /// chunk by chunk over `B * heads` and run by run over the queries; contiguous
    /// `[B, heads, Nq, d]`.
    fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
        let shape = q.shape().clone();
        let (q, k, v) = (flat3(q)?, flat3(k)?, flat3(v)?);
        let (bh, nq, _) = q.dims3()?;
        let nk = k.dim(1)?;
        let runs = self.runs(&q, nq, nk)?;
        let c = self.chunk(bh, nq.max(nk));
        let mut outs = Vec::with_capacity(bh.div_ceil(c));
        for start in (0..bh).step_by(c) {
            let len = c.min(bh - start);
            let (qc, kc, vc) = (q.narrow(0, start, len)?, k.narrow(0, start, len)?, v.narrow(0, start, len)?);
            let mut parts = Vec::with_capacity(runs.len());
            for run in runs.iter() {
                let qr = qc.narrow(1, run.start, run.len)?.contiguous()?;
                let (kr, vr, mr) = self.run_inputs(run, &kc, &vc)?;
                parts.push(self.probs(&qr, &kr, mr.as_ref())?.matmul(&vr)?);
            }
            outs.push(if parts.len() == 1 { parts.remove(0) } else { Tensor::cat(&parts, 1)? });
        }
        Tensor::cat(&outs, 0)?.reshape(shape)
    }

    /// Probabilities `[c, Nq, Nk]` of a chunk of q `[c, Nq, d]`, k `[c, Nk, d]` under the
    /// additive `mask` `[Nq, Nk]`. On the CPU in f32, scale, mask and softmax are one pass
    /// (`nn::softmax`).
    fn probs(&self, q: &Tensor, k: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        if crate::nn::composed::fused(q) {
            let s = q.matmul(&k.t()?)?;
            let mask = mask.map(|m| m.to_dtype(candle_core::DType::F32)).transpose()?;
            crate::nn::softmax::masked_softmax_in_place(&s, mask.as_ref(), self.scale as f32)?;
            return Ok(s);
        }
        let s = (q * self.scale)?.matmul(&k.t()?)?;
        let s = match mask {
            Some(m) => s.broadcast_add(&m.to_dtype(s.dtype())?)?,
            None => s,
        };
        candle_nn::ops::softmax_last_dim(&s)
    }
}

fn flat3(t: &Tensor) -> candle_core::Result<Tensor> {
    let (b, h, n, d) = t.dims4()?;
    t.reshape((b * h, n, d))
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "modar-attention"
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
        let out = self.forward(&as_tensor(s1, l1)?, &as_tensor(s2, l2)?, &as_tensor(s3, l3)?)?;
        let shape = out.shape().clone();
        Ok((CpuStorage::F32(out.flatten_all()?.to_vec1::<f32>()?), shape))
    }

    /// The same computation on the GPU: the storages wrapped as tensors, candle's CUDA ops
    /// inside, so the memory-lean backward holds there too.
    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
        s3: &candle_core::CudaStorage,
        l3: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use candle_core::backend::BackendStorage;
        use candle_core::{Storage, op::BackpropOp};
        let wrap = |s: &candle_core::CudaStorage, l: &Layout| -> candle_core::Result<Tensor> {
            let Some((start, end)) = l.contiguous_offsets() else {
                candle_core::bail!("attention expects contiguous inputs")
            };
            let whole = Tensor::from_storage(Storage::Cuda(s.try_clone(l)?), end, BackpropOp::none(), false);
            whole.narrow(0, start, end - start)?.reshape(l.shape())
        };
        let out = self.forward(&wrap(s1, l1)?, &wrap(s2, l2)?, &wrap(s3, l3)?)?.copy()?;
        let shape = out.shape().clone();
        let (storage, layout) = out.storage_and_layout();
        match &*storage {
            Storage::Cuda(c) if layout.start_offset() == 0 => Ok((c.try_clone(layout)?, shape)),
            _ => candle_core::bail!("attention: the CUDA result is not a fresh CUDA buffer"),
        }
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        out: &Tensor,
        grad_out: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dq, dk, dv) = self.backward(q, k, v, out, grad_out)?;
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

impl Attention {
    /// The gradients of q, k and v `[B, heads, N, d]` from the output `out` and its
    /// gradient `grad_out`: chunk by chunk and run by run, recomputing the probabilities.
    fn backward(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        out: &Tensor,
        grad_out: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let (q_shape, k_shape) = (q.dims().to_vec(), k.dims().to_vec());
        let (q, k, v) = (flat3(&q.detach())?, flat3(&k.detach())?, flat3(&v.detach())?);
        let (o, go) = (flat3(&out.detach())?, flat3(&grad_out.detach().contiguous()?)?);
        let (bh, nq, _) = q.dims3()?;
        let nk = k.dim(1)?;
        let runs = self.runs(&q, nq, nk)?;
        let c = self.chunk(bh, nq.max(nk));
        let (mut dq, mut dk, mut dv) = (Vec::new(), Vec::new(), Vec::new());
        for start in (0..bh).step_by(c) {
            let len = c.min(bh - start);
            let sl = |t: &Tensor| t.narrow(0, start, len);
            let (qc, kc, vc, oc, gc) = (sl(&q)?, sl(&k)?, sl(&v)?, sl(&o)?, sl(&go)?);
            let delta = (&gc * &oc)?.sum_keepdim(D::Minus1)?;
            let (mut dq_parts, mut dkc, mut dvc): (Vec<Tensor>, Option<Tensor>, Option<Tensor>) =
                (Vec::with_capacity(runs.len()), None, None);
            for run in runs.iter() {
                let rows = |t: &Tensor| t.narrow(1, run.start, run.len)?.contiguous();
                let (qr, gr, dr) = (rows(&qc)?, rows(&gc)?, rows(&delta)?);
                let (kr, vr, mr) = self.run_inputs(run, &kc, &vc)?;
                let p = self.probs(&qr, &kr, mr.as_ref())?;
                let dvr = p.t()?.matmul(&gr)?;
                let dp = gr.matmul(&vr.t()?)?;
                let ds = if crate::nn::composed::fused(&dp) {
                    // One pass over the [c, Nq, Nk] block, in dP's buffer, where the tensor
                    // expression makes three and allocates three blocks of that size.
                    dp.inplace_op3(&p, &dr, &SoftmaxBackward { scale: self.scale as f32 })?;
                    dp
                } else {
                    ((p * dp.broadcast_sub(&dr)?)? * self.scale)?
                };
                dq_parts.push(ds.matmul(&kr)?);
                let dkr = ds.t()?.matmul(&qr)?;
                // The keys' gradients gather every run's share (a run saw all keys, or some).
                let add = |acc: Option<Tensor>, part: Tensor| -> candle_core::Result<Option<Tensor>> {
                    Ok(Some(match (&run.keys, acc) {
                        (Keys::Some(idx, _), acc) => {
                            let base = match acc {
                                Some(a) => a,
                                None => Tensor::zeros(kc.shape(), kc.dtype(), kc.device())?,
                            };
                            base.index_add(idx, &part, 1)?
                        }
                        (_, Some(a)) => (a + part)?,
                        (_, None) => part,
                    }))
                };
                dkc = add(dkc, dkr)?;
                dvc = add(dvc, dvr)?;
            }
            dq.push(if dq_parts.len() == 1 { dq_parts.remove(0) } else { Tensor::cat(&dq_parts, 1)? });
            let none = || candle_core::Error::Msg("attention: no query rows".into());
            dk.push(dkc.ok_or_else(none)?);
            dv.push(dvc.ok_or_else(none)?);
        }
        // dq has q's shape; dk and dv have the keys' (more keys than queries under a prefix).
        let join = |parts: Vec<Tensor>, shape: &[usize]| Tensor::cat(&parts, 0)?.reshape(shape);
        Ok((join(dq, &q_shape)?, join(dk, &k_shape)?, join(dv, &k_shape)?))
    }
}

/// Attention straight from a packed projection `qkv` `[B, N, 3 * width]` (q, k, v each
/// `heads x head_dim`, RoPE on q and k) to `[B, N, width]`, differentiable in `qkv`, on the
/// CPU in f32. In training this replaces a dozen graph nodes per block (the split into
/// heads, three copies, two rotations, the transpose back), each of which candle's
/// backward pass kept alive and answered with a full-size zero-filled gradient; this op
/// keeps only `qkv` and its output, and its backward recomputes the rotated heads.
pub fn qkv_attention(qkv: &Tensor, heads: usize, rope: &RopeTables, mask: Option<&Tensor>) -> Result<Tensor> {
    let (_, _, w3) = qkv.dims3()?;
    if w3 % (3 * heads.max(1)) != 0 {
        return Err(crate::error::ModarError::Shape {
            name: "packed qkv".into(),
            got: qkv.dims().to_vec(),
            expected: format!("[B, N, 3 x {heads} heads x head_dim]"),
        });
    }
    let d = w3 / 3 / heads;
    let attn = Attention { scale: 1.0 / (d as f64).sqrt(), mask: mask.cloned(), chunk_bytes: CHUNK_BYTES };
    Ok(qkv.contiguous()?.apply_op1(QkvAttention { heads, rope: rope.clone(), attn })?)
}

struct QkvAttention {
    heads: usize,
    rope: RopeTables,
    attn: Attention,
}

impl QkvAttention {
    /// Runs the slice kernels of `nn::packed` on a contiguous f32 `qkv` `[B, N, 3 x width]`.
    fn packed<R>(&self, shape: &Shape, f: impl FnOnce(&crate::nn::packed::Packed) -> R) -> candle_core::Result<R> {
        let (b, n, w3) = shape.dims3()?;
        let (heads, d) = (self.heads, w3 / 3 / self.heads.max(1));
        if heads == 0 || w3 != 3 * heads * d {
            candle_core::bail!("qkv attention: {w3} channels are not 3 x {heads} heads x head_dim");
        }
        let (tn, half) = self.rope.cos.dims2()?;
        if tn != n || 2 * half != d {
            candle_core::bail!(
                "qkv attention: {n} tokens of {heads} heads x {d} against RoPE tables of {tn} x {half} pairs"
            );
        }
        let runs = self.attn.runs_for(true, &Device::Cpu, n, n)?;
        let name = candle_core::CustomOp1::name(self);
        let mask = match (&self.attn.mask, runs.iter().any(|r| matches!(r.keys, Keys::Masked))) {
            (Some(m), true) => Some(m.to_dtype(DType::F32)?.contiguous()?),
            _ => None,
        };
        let mask_values = mask.as_ref().map(|m| F32s::of(name, m)).transpose()?;
        let mask = mask_values.as_ref().map(|m| m.slice()).transpose()?;
        if mask.is_some_and(|m| m.len() != n * n) {
            candle_core::bail!(
                "qkv attention: the mask must be [{n}, {n}], got {:?}",
                self.attn.mask.as_ref().map(|m| m.dims())
            );
        }
        let (cos, sin) = (self.rope.cos.contiguous()?, self.rope.sin.contiguous()?);
        let (cos, sin) = (F32s::of(name, &cos)?, F32s::of(name, &sin)?);
        let op = crate::nn::packed::Packed {
            b,
            n,
            heads,
            d,
            cos: cos.slice()?,
            sin: sin.slice()?,
            runs: &runs,
            mask,
            scale: self.attn.scale as f32,
        };
        Ok(f(&op))
    }
}

impl candle_core::CustomOp1 for QkvAttention {
    fn name(&self) -> &'static str {
        "modar-qkv-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, n, w3) = l.shape().dims3()?;
        let values = crate::nn::cpu::f32_slice(self.name(), s, l)?;
        let out = self.packed(l.shape(), |op| op.forward(values))?;
        Ok((CpuStorage::F32(out), Shape::from((b, n, w3 / 3))))
    }

    fn bwd(&self, qkv: &Tensor, out: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let name = self.name();
        let (qkv, out, grad) = (qkv.detach().contiguous()?, out.detach().contiguous()?, grad.detach().contiguous()?);
        let (q, o, g) = (F32s::of(name, &qkv)?, F32s::of(name, &out)?, F32s::of(name, &grad)?);
        let (q, o, g) = (q.slice()?, o.slice()?, g.slice()?);
        let d = self.packed(qkv.shape(), |op| op.backward(q, o, g))?;
        Ok(Some(Tensor::from_vec(d, qkv.shape(), qkv.device())?))
    }
}

/// The softmax backward through the scores, `dS = P * (dP - delta) * scale` per row (delta
/// the row's `sum(dO * O)`), written over dP: the same operations in the same order as the
/// tensor expression, so the same values.
struct SoftmaxBackward {
    scale: f32,
}

impl InplaceOp3 for SoftmaxBackward {
    fn name(&self) -> &'static str {
        "modar-softmax-backward"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        p: &CpuStorage,
        p_l: &Layout,
        delta: &CpuStorage,
        delta_l: &Layout,
    ) -> candle_core::Result<()> {
        let name = self.name();
        let (p, delta) = (crate::nn::cpu::f32_slice(name, p, p_l)?, crate::nn::cpu::f32_slice(name, delta, delta_l)?);
        let d = crate::nn::cpu::f32_slice_mut(name, dst, dst_l)?;
        let cols = d.len() / delta.len().max(1);
        if d.len() != p.len() || d.len() != cols * delta.len() {
            candle_core::bail!("{name}: {} gradients, {} probabilities, {} row sums", d.len(), p.len(), delta.len());
        }
        let scale = self.scale;
        d.par_chunks_mut(cols.max(1)).zip(p.par_chunks(cols.max(1))).zip(delta.par_iter()).for_each(|((d, p), &dl)| {
            crate::nn::simd::wide(
                #[inline(always)]
                || {
                    for (d, &p) in d.iter_mut().zip(p) {
                        *d = (p * (*d - dl)) * scale;
                    }
                },
            )
        });
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// The same attention from basic differentiable ops (candle-nn's composed softmax).
    fn reference(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Tensor {
        let d = q.dim(D::Minus1).unwrap();
        let s = (q.matmul(&k.t().unwrap()).unwrap() * (1.0 / (d as f64).sqrt())).unwrap();
        let s = match mask {
            Some(m) => s.broadcast_add(m).unwrap(),
            None => s,
        };
        candle_nn::ops::softmax(&s, D::Minus1).unwrap().matmul(v).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// `ours` against `theirs`: values within 1e-5, and the gradients of q, k and v under
    /// the upstream gradient `w` within 1e-4.
    fn check_qkv(ours: Tensor, theirs: Tensor, w: &Tensor, (q, k, v): (&Var, &Var, &Var), label: &str) {
        assert!(max_diff(&ours, &theirs) < 1e-5, "forward differs by {} ({label})", max_diff(&ours, &theirs));
        let g1 = (ours * w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, x) in [("q", q), ("k", k), ("v", v)] {
            let d = max_diff(g1.get(x).unwrap(), g2.get(x).unwrap());
            assert!(d < 1e-4, "d{name} differs by {d} ({label})");
        }
    }

    #[test]
    fn forward_and_gradients_match_the_op_by_op_reference() {
        let dev = Device::Cpu;
        let n = 7;
        let mask: Vec<f32> = (0..n * n).map(|i| if (i % n) > (i / n) + 2 { -1e9 } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, (n, n), &dev).unwrap();
        for m in [None, Some(&mask)] {
            let mk = |s| {
                Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, n, 8), &dev).unwrap().affine(s, 0.0).unwrap())
                    .unwrap()
            };
            let (q, k, v) = (mk(1.0), mk(1.0), mk(1.0));
            let w = Tensor::randn(0f32, 1.0, (2, 3, n, 8), &dev).unwrap();
            let ours = attention(&q, &k, &v, m).unwrap();
            let theirs = reference(&q, &k, &v, m);
            assert!(max_diff(&ours, &theirs) < 1e-5);
            let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, x) in [("q", &q), ("k", &k), ("v", &v)] {
                let (a, b) = (g1.get(x).unwrap(), g2.get(x).unwrap());
                let d = max_diff(a, b);
                assert!(d < 1e-4, "d{name} differs by {d}");
            }
        }
    }

    /// q, k, v `[b, h, n, d]` as variables, and an upper-triangular-ish mask.
    fn inputs(b: usize, h: usize, n: usize, d: usize) -> (Var, Var, Var, Tensor) {
        let dev = Device::Cpu;
        let mk = || Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap()).unwrap();
        let mask: Vec<f32> = (0..n * n).map(|i| if (i % n) > (i / n) + 2 { -1e9 } else { 0.0 }).collect();
        (mk(), mk(), mk(), Tensor::from_vec(mask, (n, n), &dev).unwrap())
    }

    #[test]
    fn more_keys_than_queries_give_gradients_of_the_keys_shape() {
        let dev = Device::Cpu;
        let mk = |n| Var::from_tensor(&Tensor::randn(0f32, 1.0, (1, 2, n, 8), &dev).unwrap()).unwrap();
        let (q, k, v) = (mk(5), mk(9), mk(9));
        let w = Tensor::randn(0f32, 1.0, (1, 2, 5, 8), &dev).unwrap();
        let g1 = (attention(&q, &k, &v, None).unwrap() * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (reference(&q, &k, &v, None) * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, x) in [("q", &q), ("k", &k), ("v", &v)] {
            let (a, b) = (g1.get(x).unwrap(), g2.get(x).unwrap());
            assert_eq!(a.dims(), x.dims(), "d{name}");
            assert!(max_diff(a, b) < 1e-4, "d{name} differs by {}", max_diff(a, b));
        }
    }

    #[test]
    fn chunking_does_not_change_the_result_or_the_gradients() {
        // batch x heads = 3 x 4 = 12 rows. A row's [7, 7] f32 probabilities take 196
        // bytes, so 1,000 bytes hold 5 rows (chunks of 5, 5 and 2), 1 byte forces one row
        // per chunk, and the default budget takes all 12 at once.
        let (b, h, n, d) = (3, 4, 7, 8);
        let (q, k, v, mask) = inputs(b, h, n, d);
        let w = Tensor::randn(0f32, 1.0, (b, h, n, d), &Device::Cpu).unwrap();
        for chunk_bytes in [1_000, 1, CHUNK_BYTES] {
            let op = Attention { scale: 1.0 / (d as f64).sqrt(), mask: Some(mask.clone()), chunk_bytes };
            let rows = op.chunk(b * h, n);
            assert_eq!(
                rows,
                match chunk_bytes {
                    1_000 => 5,
                    1 => 1,
                    _ => 12,
                }
            );
            let ours = q.as_tensor().apply_op3(k.as_tensor(), v.as_tensor(), op).unwrap();
            let theirs = reference(&q, &k, &v, Some(&mask));
            check_qkv(ours, theirs, &w, (&q, &k, &v), &format!("{rows} rows per chunk"));
        }
    }

    #[test]
    fn the_in_place_softmax_backward_equals_its_tensor_expression() {
        let dev = Device::Cpu;
        let (c, nq, nk) = (3, 5, 11);
        let p = candle_nn::ops::softmax_last_dim(&Tensor::randn(0f32, 1.0, (c, nq, nk), &dev).unwrap()).unwrap();
        let dp = Tensor::randn(0f32, 1.0, (c, nq, nk), &dev).unwrap();
        let delta = Tensor::randn(0f32, 1.0, (c, nq, 1), &dev).unwrap();
        let expected = ((&p * dp.broadcast_sub(&delta).unwrap()).unwrap() * 0.125).unwrap();
        let ours = dp.copy().unwrap();
        ours.inplace_op3(&p, &delta, &SoftmaxBackward { scale: 0.125 }).unwrap();
        assert_eq!(
            ours.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            expected.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        // A row sum per row or an error naming the op, never a silent misread.
        let bad = Tensor::zeros((c, nq + 1, 1), candle_core::DType::F32, &dev).unwrap();
        let err = dp.copy().unwrap().inplace_op3(&p, &bad, &SoftmaxBackward { scale: 0.125 }).unwrap_err();
        assert!(err.to_string().contains("modar-softmax-backward"), "{err}");
    }

    /// A segment-structured mask over `n` = 160 rows: runs of 64 and 32 rows that see some
    /// keys, a run that sees all, one that sees none (uniform, as dense), and one with a
    /// soft (not skipped) bias.
    fn segment_mask(n: usize) -> Tensor {
        let segment = |i: usize| [0, 64, 96, 120, 136, n].iter().rposition(|&b| b <= i).unwrap_or(0);
        let m: Vec<f32> = (0..n * n)
            .map(|i| {
                let (r, c) = (segment(i / n), segment(i % n));
                match r {
                    2 => 0.0,
                    3 => -1e9,
                    4 if c == 0 => -2.5,
                    4 => 0.0,
                    _ if c <= r => 0.0,
                    _ => -1e9,
                }
            })
            .collect();
        Tensor::from_vec(m, (n, n), &Device::Cpu).unwrap()
    }

    #[test]
    fn runs_of_a_segment_mask_skip_exactly_the_masked_keys() {
        let n = 160;
        let m = segment_mask(n).flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let runs = runs_of(&m, n, n, &Device::Cpu).unwrap();
        let summary: Vec<(usize, usize, String)> = runs
            .iter()
            .map(|r| {
                let keys = match &r.keys {
                    Keys::All => "all".to_string(),
                    Keys::Masked => "masked".to_string(),
                    Keys::Some(idx, list) => {
                        assert_eq!(
                            idx.to_vec1::<u32>().unwrap().iter().map(|&j| j as usize).collect::<Vec<_>>(),
                            *list
                        );
                        format!("{}", list.len())
                    }
                };
                (r.start, r.len, keys)
            })
            .collect();
        let expected = [(0, 64, "64"), (64, 32, "96"), (96, 24, "all"), (120, 16, "masked"), (136, 24, "masked")];
        assert_eq!(summary, expected.map(|(a, b, c)| (a, b, c.to_string())).to_vec());
        // A causal mask has one row per run: too short, so one dense masked run.
        let causal: Vec<f32> = (0..n * n).map(|i| if i % n > i / n { -1e9 } else { 0.0 }).collect();
        let runs = runs_of(&causal, n, n, &Device::Cpu).unwrap();
        assert!(runs.len() == 1 && matches!(runs[0].keys, Keys::Masked) && runs[0].len == n);
    }

    #[test]
    fn skipping_masked_keys_matches_the_dense_reference_forward_and_backward() {
        let (b, h, n, d) = (2, 3, 160, 8);
        let dev = Device::Cpu;
        let mask = segment_mask(n);
        let m = mask.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(runs_of(&m, n, n, &dev).unwrap().len(), 5, "the mask must take the skipping path");
        let mk = || Var::from_tensor(&(Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap() * 2.0).unwrap()).unwrap();
        let (q, k, v) = (mk(), mk(), mk());
        let w = Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap();
        // Whole chunks and one (sample, head) per chunk.
        for chunk_bytes in [CHUNK_BYTES, 1] {
            let op = Attention { scale: 1.0 / (d as f64).sqrt(), mask: Some(mask.clone()), chunk_bytes };
            let ours = q.as_tensor().apply_op3(k.as_tensor(), v.as_tensor(), op).unwrap();
            let theirs = reference(&q, &k, &v, Some(&mask));
            check_qkv(ours, theirs, &w, (&q, &k, &v), &format!("{chunk_bytes} bytes per chunk"));
        }
    }

    #[test]
    fn packed_qkv_attention_matches_the_split_rotated_version_and_its_gradient() {
        let dev = Device::Cpu;
        // Odd sizes (2 samples, 3 heads of 4), and a segment mask that takes the skipping path.
        let (b, n, h, hd) = (2, 160, 3, 4);
        let pos: Vec<crate::nn::rope::Position> =
            (0..n).map(|i| [(i % 11) as f32, (i % 3) as f32, (i / 3 % 5) as f32]).collect();
        let rope = RopeTables::new(&pos, [2, 0, 2], 1e4, &dev).unwrap();
        let mask = segment_mask(n);
        // A causal mask with a soft band: the dense masked path (one run, tiled), adding
        // values that are neither 0 nor skipped.
        let causal: Vec<f32> = (0..n * n)
            .map(|i| match (i / n, i % n) {
                (r, c) if c > r => -1e9,
                (r, c) if r - c < 3 => -0.5,
                _ => 0.0,
            })
            .collect();
        let causal = Tensor::from_vec(causal, (n, n), &dev).unwrap();
        let qkv = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, n, 3 * h * hd), &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1.0, (b, n, h * hd), &dev).unwrap();
        for m in [None, Some(&mask), Some(&causal)] {
            let ours = qkv_attention(&qkv, h, &rope, m).unwrap();
            let t = qkv.reshape((b, n, 3, h, hd)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
            let q = crate::nn::composed::rotate_pairs(&t.get(0).unwrap(), &rope.cos, &rope.sin).unwrap();
            let k = crate::nn::composed::rotate_pairs(&t.get(1).unwrap(), &rope.cos, &rope.sin).unwrap();
            let v = t.get(2).unwrap();
            let theirs = reference(&q, &k, &v, m).transpose(1, 2).unwrap().reshape((b, n, h * hd)).unwrap();
            assert!(max_diff(&ours, &theirs) < 1e-5, "forward differs by {}", max_diff(&ours, &theirs));
            let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let diff = max_diff(g1.get(&qkv).unwrap(), g2.get(&qkv).unwrap());
            assert!(diff < 1e-4, "dqkv differs by {diff} (mask {})", m.is_some());
        }
        let odd = Tensor::zeros((1, n, 10), candle_core::DType::F32, &dev).unwrap();
        assert!(qkv_attention(&odd, 3, &rope, None).is_err(), "10 channels are not 3 x 3 heads");
    }

    /// The paper's training sequence: 3,856 tokens (observation, context and prediction
    /// copies of tracks, DINO, depth, RGB, and the actions), 6 heads of 64. One [N, N]
    /// probability matrix is 59 MB, so the default budget computes one head at a time.
    #[test]
    fn a_paper_length_sequence_is_chunked_and_matches_the_reference() {
        let (b, h, n, d) = (1, 6, 3_856, 64);
        let dev = Device::Cpu;
        let mk = || Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap();
        let (q, k, v) = (mk(), mk(), mk());
        let mask: Vec<f32> = (0..n * n).map(|i| if (i % n) / 500 > (i / n) / 500 { -1e9 } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, (n, n), &dev).unwrap();
        let op = Attention { scale: 0.125, mask: Some(mask.clone()), chunk_bytes: CHUNK_BYTES };
        assert_eq!(op.chunk(b * h, n), 1);
        let ours = attention(&q, &k, &v, Some(&mask)).unwrap();
        let theirs = reference(&q, &k, &v, Some(&mask));
        let diff = max_diff(&ours, &theirs);
        assert!(diff < 1e-4, "{diff}");
    }
}
