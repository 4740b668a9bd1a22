//! Memory-lean scaled dot-product attention with a hand-written backward pass.
//!
//! Built from basic candle ops, attention keeps every `[B, heads, N, N]` intermediate
//! (scores, masked scores, shifted, exp, probabilities) alive for the backward pass: about
//! 2 GB per block for the paper's 3,856-token training sequence. This op keeps only q, k, v
//! and the output; its backward recomputes the probabilities chunk by chunk (the
//! FlashAttention recipe, at tensor granularity). candle's own `sdpa` has no backward.

use candle_core::{CpuStorage, CustomOp3, D, Device, InplaceOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::Result;

/// Upper bound on the bytes of one chunk's `[chunk, N, N]` probability tensor.
const CHUNK_BYTES: usize = 64 << 20;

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
    let p = op.probs(&q.detach().reshape((b * h, nq, d))?, &k.detach().reshape((b * h, nk, d))?)?;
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

impl Attention {
    /// Rows of `[B*heads]` per chunk so a chunk's `[c, N, N]` stays under `chunk_bytes`.
    fn chunk(&self, bh: usize, n: usize) -> usize {
        (self.chunk_bytes / (n * n * 4).max(1)).clamp(1, bh.max(1))
    }

    /// softmax(q k^T * scale + mask) v of q `[B, heads, Nq, d]`, k and v `[B, heads, Nk, d]`,
    /// chunk by chunk over `B * heads`; contiguous `[B, heads, Nq, d]`.
    fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
        let shape = q.shape().clone();
        let (q, k, v) = (flat3(q)?, flat3(k)?, flat3(v)?);
        let (bh, n, _) = q.dims3()?;
        let c = self.chunk(bh, n.max(k.dim(1)?));
        let mut outs = Vec::with_capacity(bh.div_ceil(c));
        for start in (0..bh).step_by(c) {
            let len = c.min(bh - start);
            let (qc, kc, vc) = (q.narrow(0, start, len)?, k.narrow(0, start, len)?, v.narrow(0, start, len)?);
            outs.push(self.probs(&qc, &kc)?.matmul(&vc)?);
        }
        Tensor::cat(&outs, 0)?.reshape(shape)
    }

    /// Probabilities `[c, Nq, Nk]` of a chunk of q `[c, Nq, d]`, k `[c, Nk, d]`.
    /// On the CPU in f32, scale, mask and softmax are one pass (`nn::softmax`).
    fn probs(&self, q: &Tensor, k: &Tensor) -> candle_core::Result<Tensor> {
        if crate::nn::composed::fused(q) {
            let s = q.matmul(&k.t()?)?;
            let mask = self.mask.as_ref().map(|m| m.to_dtype(candle_core::DType::F32)).transpose()?;
            crate::nn::softmax::masked_softmax_in_place(&s, mask.as_ref(), self.scale as f32)?;
            return Ok(s);
        }
        let s = (q * self.scale)?.matmul(&k.t()?)?;
        let s = match &self.mask {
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
        let (q_shape, k_shape) = (q.dims().to_vec(), k.dims().to_vec());
        let (q, k, v) = (flat3(&q.detach())?, flat3(&k.detach())?, flat3(&v.detach())?);
        let (o, go) = (flat3(&out.detach())?, flat3(&grad_out.detach().contiguous()?)?);
        let (bh, n, _) = q.dims3()?;
        let c = self.chunk(bh, n.max(k.dim(1)?));
        let (mut dq, mut dk, mut dv) = (Vec::new(), Vec::new(), Vec::new());
        for start in (0..bh).step_by(c) {
            let len = c.min(bh - start);
            let sl = |t: &Tensor| t.narrow(0, start, len);
            let (qc, kc, vc, oc, gc) = (sl(&q)?, sl(&k)?, sl(&v)?, sl(&o)?, sl(&go)?);
            let p = self.probs(&qc, &kc)?;
            dv.push(p.t()?.matmul(&gc)?);
            let dp = gc.matmul(&vc.t()?)?;
            let delta = (&gc * &oc)?.sum_keepdim(D::Minus1)?;
            let ds = if crate::nn::composed::fused(&dp) {
                // One pass over the [c, Nq, Nk] block, in dP's buffer, where the tensor
                // expression makes three and allocates three blocks of that size.
                dp.inplace_op3(&p, &delta, &SoftmaxBackward { scale: self.scale as f32 })?;
                dp
            } else {
                ((p * dp.broadcast_sub(&delta)?)? * self.scale)?
            };
            dq.push(ds.matmul(&kc)?);
            dk.push(ds.t()?.matmul(&qc)?);
        }
        // dq has q's shape; dk and dv have the keys' (more keys than queries under a prefix).
        let join = |parts: Vec<Tensor>, shape: &[usize]| Tensor::cat(&parts, 0)?.reshape(shape);
        Ok((Some(join(dq, &q_shape)?), Some(join(dk, &k_shape)?), Some(join(dv, &k_shape)?)))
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
            assert!(max_diff(&ours, &theirs) < 1e-5, "{rows} rows per chunk");
            let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &w).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, x) in [("q", &q), ("k", &k), ("v", &v)] {
                let d = max_diff(g1.get(x).unwrap(), g2.get(x).unwrap());
                assert!(d < 1e-4, "d{name} differs by {d} with {rows} rows per chunk");
            }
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
