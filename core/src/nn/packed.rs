//! The packed-qkv attention of training (`attention::qkv_attention`) on the CPU in f32: one
//! task per (sample, head), on slices.
//!
//! Built from tensor ops inside the custom op, this attention spent most of its time
//! outside its matrix products: at the tiny-sim training step a fifth of the step went to
//! the split into heads and back (permutes, copies, a stack), gathers and scatter-adds
//! through candle's index ops, and the zero-filled buffers of a dozen small matmuls per
//! run. Here a task gathers its head's q, k and v rows once (rotating q and k on the way),
//! runs the mask's runs in tiles of query rows with the GEMMs writing into (or accumulating
//! onto) the task's own buffers, and the results are interleaved back into `[B, N, width]`
//! (`[B, N, 3 x width]` for the gradient) in one pass. The runs are
//! `attention::Attention`'s: a run computes only the keys its mask row lets it see.

use rayon::prelude::*;

use crate::nn::attention::{Keys, Run};
use crate::nn::gemm::{Mat, Threads::One, gemm_into};
use crate::nn::rope::rotate_row;
use crate::nn::simd::{lane_dot, wide};
use crate::nn::softmax::row_in_place;

/// Query rows per tile: a tile's scores `[TILE, keys]` stay at 2 MB for the paper's
/// 3,856-token sequence, where a whole run's would be up to 59 MB.
const TILE: usize = 128;

/// The shapes and tables one call reads: `qkv` `[b, n, 3 * heads * d]`, RoPE `cos`, `sin`
/// `[n, d / 2]`, the mask's runs, and the additive mask `[n, n]` where a run reads it.
pub(crate) struct Packed<'a> {
    pub b: usize,
    pub n: usize,
    pub heads: usize,
    pub d: usize,
    pub cos: &'a [f32],
    pub sin: &'a [f32],
    pub runs: &'a [Run],
    pub mask: Option<&'a [f32]>,
    pub scale: f32,
}

/// One head's rotated queries and keys and its values, each `[n, d]`.
struct Head {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
}

/// The keys and values a run sees: all of the head's, or its visible rows gathered.
struct RunKeys<'h> {
    k: std::borrow::Cow<'h, [f32]>,
    v: std::borrow::Cow<'h, [f32]>,
    n: usize,
}

impl Packed<'_> {
    fn width(&self) -> usize {
        self.heads * self.d
    }

    /// Head `h` of sample `b` out of `qkv`, q and k rotated.
    fn head(&self, qkv: &[f32], b: usize, h: usize) -> Head {
        let (stride, w) = (3 * self.width(), self.width());
        let (mut q, mut k) = (self.rows_of(qkv, stride, b, h * self.d), self.rows_of(qkv, stride, b, w + h * self.d));
        self.rotate(&mut q, false);
        self.rotate(&mut k, false);
        Head { q, k, v: self.rows_of(qkv, stride, b, 2 * w + h * self.d) }
    }

    /// The `[n, d]` block at column `col` of sample `b`'s rows (`stride` apart) in `x`.
    fn rows_of(&self, x: &[f32], stride: usize, b: usize, col: usize) -> Vec<f32> {
        let (n, d) = (self.n, self.d);
        let mut out = Vec::with_capacity(n * d);
        for t in 0..n {
            let at = (b * n + t) * stride + col;
            out.extend_from_slice(&x[at..at + d]);
        }
        out
    }

    /// Every token's `[d]` row of `x` `[n, d]` rotated by its RoPE angles (`inverse`: back).
    fn rotate(&self, x: &mut [f32], inverse: bool) {
        let half = self.d / 2;
        wide(
            #[inline(always)]
            || {
                for (t, row) in x.chunks_exact_mut(self.d.max(1)).enumerate() {
                    let (cos, sin) = (&self.cos[t * half..(t + 1) * half], &self.sin[t * half..(t + 1) * half]);
                    rotate_row(row, cos, sin, inverse);
                }
            },
        )
    }

    fn keys<'h>(&self, run: &Run, head: &'h Head) -> RunKeys<'h> {
        use std::borrow::Cow;
        let d = self.d;
        match &run.keys {
            Keys::Some(_, list) => {
                let gather = |x: &[f32]| {
                    let mut out = Vec::with_capacity(list.len() * d);
                    list.iter().for_each(|&j| out.extend_from_slice(&x[j * d..(j + 1) * d]));
                    out
                };
                RunKeys { k: Cow::Owned(gather(&head.k)), v: Cow::Owned(gather(&head.v)), n: list.len() }
            }
            Keys::All | Keys::Masked => RunKeys { k: Cow::Borrowed(&head.k), v: Cow::Borrowed(&head.v), n: self.n },
        }
    }

    /// The probabilities `[rows, keys.n]` of query rows `q0..q0 + rows` (inside `run`), into
    /// `s`: scores, scale, the mask's rows where the run reads them, softmax.
    fn probabilities(&self, q: &[f32], keys: &RunKeys, run: &Run, q0: usize, rows: usize, s: &mut [f32]) {
        let (d, nk) = (self.d, keys.n);
        gemm_into(rows, nk, d, s, nk, Mat::rows(&q[q0 * d..], d), Mat::transposed(&keys.k, d), false, One);
        let mask = match run.keys {
            Keys::Masked => self.mask.map(|m| &m[q0 * self.n..(q0 + rows) * self.n]),
            Keys::All | Keys::Some(..) => None,
        };
        wide(
            #[inline(always)]
            || {
                for (r, row) in s.chunks_exact_mut(nk).enumerate() {
                    row_in_place(row, mask.map(|m| &m[r * nk..(r + 1) * nk]), self.scale);
                }
            },
        );
    }

    /// The tiles of a run: `(first query row, rows)`.
    fn tiles(run: &Run) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..run.len).step_by(TILE).map(move |r0| (run.start + r0, TILE.min(run.len - r0)))
    }

    fn head_forward(&self, qkv: &[f32], b: usize, h: usize) -> Vec<f32> {
        let (n, d) = (self.n, self.d);
        let head = self.head(qkv, b, h);
        let mut out = vec![0f32; n * d];
        let mut s = Vec::new();
        for run in self.runs {
            let keys = self.keys(run, &head);
            for (q0, rows) in Self::tiles(run) {
                s.resize(rows * keys.n, 0.0);
                self.probabilities(&head.q, &keys, run, q0, rows, &mut s);
                gemm_into(
                    rows,
                    d,
                    keys.n,
                    &mut out[q0 * d..],
                    d,
                    Mat::rows(&s, keys.n),
                    Mat::rows(&keys.v, d),
                    false,
                    One,
                );
            }
        }
        out
    }

    /// softmax(q k^T * scale + mask) v per head, `[b, n, width]`.
    pub fn forward(&self, qkv: &[f32]) -> Vec<f32> {
        let heads: Vec<[Vec<f32>; 1]> = (0..self.b * self.heads)
            .into_par_iter()
            .map(|i| [self.head_forward(qkv, i / self.heads, i % self.heads)])
            .collect();
        self.interleave(&heads)
    }

    /// Per-(sample, head) blocks of `P` parts, each `[n, d]`, as `[b, n, P x width]`: a
    /// token's row holds part 0 of every head, then part 1, ...
    fn interleave<const P: usize>(&self, heads: &[[Vec<f32>; P]]) -> Vec<f32> {
        let (n, d) = (self.n, self.d);
        let mut out = Vec::with_capacity(self.b * n * P * self.width());
        for b in 0..self.b {
            for t in 0..n {
                for part in 0..P {
                    for head in &heads[b * self.heads..(b + 1) * self.heads] {
                        out.extend_from_slice(&head[part][t * d..(t + 1) * d]);
                    }
                }
            }
        }
        out
    }

    /// The gradients of head `h`'s rotated-back q, k and v, each `[n, d]`.
    fn head_backward(&self, qkv: &[f32], out: &[f32], grad: &[f32], b: usize, h: usize) -> [Vec<f32>; 3] {
        let (n, d) = (self.n, self.d);
        let head = self.head(qkv, b, h);
        let (w, col) = (self.width(), h * self.d);
        let (go, o) = (self.rows_of(grad, w, b, col), self.rows_of(out, w, b, col));
        let delta: Vec<f32> = go.chunks_exact(d).zip(o.chunks_exact(d)).map(|(g, o)| lane_dot(g, o)).collect();
        drop(o);
        let (mut dq, mut dk, mut dv) = (vec![0f32; n * d], vec![0f32; n * d], vec![0f32; n * d]);
        let (mut p, mut ds) = (Vec::new(), Vec::new());
        for run in self.runs {
            let keys = self.keys(run, &head);
            let nk = keys.n;
            // A run over gathered keys accumulates its key gradients apart, then adds them
            // to the gathered rows.
            let gathered = matches!(run.keys, Keys::Some(..));
            let (mut dk_run, mut dv_run) =
                if gathered { (vec![0f32; nk * d], vec![0f32; nk * d]) } else { (Vec::new(), Vec::new()) };
            for (q0, rows) in Self::tiles(run) {
                let (qt, gt) = (Mat::rows(&head.q[q0 * d..], d), Mat::rows(&go[q0 * d..], d));
                p.resize(rows * nk, 0.0);
                ds.resize(rows * nk, 0.0);
                self.probabilities(&head.q, &keys, run, q0, rows, &mut p);
                let dv_dst = if gathered { &mut dv_run } else { &mut dv };
                gemm_into(nk, d, rows, dv_dst, d, Mat::transposed(&p, nk), gt, true, One);
                gemm_into(rows, nk, d, &mut ds, nk, gt, Mat::transposed(&keys.v, d), false, One);
                // dS = P (dP - delta) scale, over dP.
                wide(
                    #[inline(always)]
                    || {
                        for ((dsr, pr), &dl) in
                            ds.chunks_exact_mut(nk).zip(p.chunks_exact(nk)).zip(&delta[q0..q0 + rows])
                        {
                            for (x, &pv) in dsr.iter_mut().zip(pr) {
                                *x = (pv * (*x - dl)) * self.scale;
                            }
                        }
                    },
                );
                gemm_into(rows, d, nk, &mut dq[q0 * d..], d, Mat::rows(&ds, nk), Mat::rows(&keys.k, d), false, One);
                let dk_dst = if gathered { &mut dk_run } else { &mut dk };
                gemm_into(nk, d, rows, dk_dst, d, Mat::transposed(&ds, nk), qt, true, One);
            }
            if let Keys::Some(_, list) = &run.keys {
                for (j, &key) in list.iter().enumerate() {
                    let (dst_k, dst_v) = (&mut dk[key * d..(key + 1) * d], &mut dv[key * d..(key + 1) * d]);
                    dst_k.iter_mut().zip(&dk_run[j * d..(j + 1) * d]).for_each(|(a, x)| *a += x);
                    dst_v.iter_mut().zip(&dv_run[j * d..(j + 1) * d]).for_each(|(a, x)| *a += x);
                }
            }
        }
        // A rotation's transpose is the rotation by the opposite angle.
        self.rotate(&mut dq, true);
        self.rotate(&mut dk, true);
        [dq, dk, dv]
    }

    /// The gradient of `qkv` `[b, n, 3 * width]` from the output `out` and its gradient
    /// `grad` (both `[b, n, width]`), the probabilities recomputed.
    pub fn backward(&self, qkv: &[f32], out: &[f32], grad: &[f32]) -> Vec<f32> {
        let heads: Vec<[Vec<f32>; 3]> = (0..self.b * self.heads)
            .into_par_iter()
            .map(|i| self.head_backward(qkv, out, grad, i / self.heads, i % self.heads))
            .collect();
        self.interleave(&heads)
    }
}
