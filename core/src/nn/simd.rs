//! The fused CPU kernels compiled for the widest vector instructions the machine has.
//!
//! The workspace builds for baseline x86-64, so the kernels' loops (adaLN, RoPE, GELU, the
//! bias add, the attention softmax) were vectorised with 128-bit SSE only: in the paper
//! preset's inference profile they ran at a quarter of the AVX-512 width of the machine, and
//! libm's `fmaf` stood in for every `mul_add`. [`wide`] runs a kernel inside a function
//! compiled with AVX-512 (x86-64-v4) or AVX2 + FMA (x86-64-v3), chosen once at run time
//! through `pulp` (the SIMD dispatch layer under the `gemm` crate candle already uses), so one
//! binary still runs on any x86-64. The closure and the functions it calls must be
//! `#[inline(always)]`: only code inlined into the dispatching function is compiled for its
//! instruction set (a closure LLVM leaves out of line runs at the baseline width).
//!
//! Results do not depend on the width: Rust neither reassociates float sums nor contracts
//! `a * b + c` into an FMA, and the reductions here keep a fixed number of lanes, so the
//! kernels give the same bits under SSE, AVX2 and AVX-512 (tested).

use std::sync::LazyLock;

/// Independent accumulators of [`lane_sum`] and [`lane_max`]: LLVM keeps them in vector
/// registers (a plain f32 fold is one sequential dependency chain without fast-math).
const LANES: usize = 16;

#[derive(Debug, Clone, Copy)]
enum Level {
    #[cfg(target_arch = "x86_64")]
    V4(pulp::x86::V4),
    #[cfg(target_arch = "x86_64")]
    V3(pulp::x86::V3),
    Baseline,
}

static LEVEL: LazyLock<Level> = LazyLock::new(detect);

fn detect() -> Level {
    if std::env::var_os("MODAR_SIMD").is_some_and(|v| v == "baseline") {
        return Level::Baseline;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if let Some(s) = pulp::x86::V4::try_new() {
            return Level::V4(s);
        }
        if let Some(s) = pulp::x86::V3::try_new() {
            return Level::V3(s);
        }
    }
    Level::Baseline
}

/// The instruction set the kernels run with: "x86-64-v4 (AVX-512)", "x86-64-v3 (AVX2)" or
/// "baseline" (`MODAR_SIMD=baseline` forces the last, for comparisons).
pub fn level() -> &'static str {
    match *LEVEL {
        #[cfg(target_arch = "x86_64")]
        Level::V4(_) => "x86-64-v4 (AVX-512)",
        #[cfg(target_arch = "x86_64")]
        Level::V3(_) => "x86-64-v3 (AVX2)",
        Level::Baseline => "baseline",
    }
}

/// Runs `f` compiled for the widest vector instructions detected; `f` and what it calls
/// must be `#[inline(always)]` (`wide(#[inline(always)] || kernel(..))`).
#[inline(always)]
pub(crate) fn wide<R>(f: impl FnOnce() -> R) -> R {
    match *LEVEL {
        #[cfg(target_arch = "x86_64")]
        Level::V4(s) => s.vectorize(f),
        #[cfg(target_arch = "x86_64")]
        Level::V3(s) => s.vectorize(f),
        Level::Baseline => f(),
    }
}

/// Sum of `x` over [`LANES`] accumulators (the same bits whatever the vector width).
#[inline(always)]
pub(crate) fn lane_sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    chunks.remainder().iter().sum::<f32>() + acc.iter().sum::<f32>()
}

/// Sum of `f(x_i)` over [`LANES`] accumulators.
#[inline(always)]
pub(crate) fn lane_sum_map(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    chunks.remainder().iter().map(|&v| f(v)).sum::<f32>() + acc.iter().sum::<f32>()
}

/// Dot product of `a` and `b` (the shorter length) over [`LANES`] accumulators.
#[inline(always)]
pub(crate) fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; LANES];
    for (ca, cb) in a.chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
        for ((acc, x), y) in acc.iter_mut().zip(ca).zip(cb) {
            *acc += x * y;
        }
    }
    let tail = n - n % LANES;
    let rest: f32 = a[tail..].iter().zip(&b[tail..]).map(|(x, y)| x * y).sum();
    rest + acc.iter().sum::<f32>()
}

/// Maximum of `x` over [`LANES`] accumulators (-inf when empty).
#[inline(always)]
pub(crate) fn lane_max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    let tail = chunks.remainder().iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
    acc.iter().fold(tail, |a, &v| a.max(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[inline(always)]
    fn kernel(x: &[f32]) -> [f32; 4] {
        [
            lane_sum(x),
            lane_max(x),
            lane_sum_map(x, |v| crate::nn::fastmath::exp(v * 0.01)),
            lane_dot(x, &x[x.len() / 3..]),
        ]
    }

    #[test]
    fn wide_kernels_give_the_bits_of_the_baseline_build() {
        for n in [0, 1, 15, 16, 17, 384, 1_001] {
            let x: Vec<f32> = (0..n).map(|i| ((i * 7919) % 1000) as f32 * 0.37 - 180.0).collect();
            let ours = wide(
                #[inline(always)]
                || kernel(&x),
            );
            let baseline = kernel(&x);
            assert_eq!(ours.map(f32::to_bits), baseline.map(f32::to_bits), "n {n}");
            let exact: f64 = x.iter().map(|&v| v as f64).sum();
            assert!((ours[0] as f64 - exact).abs() <= 1e-3 * (1.0 + exact.abs()), "n {n}: {} vs {exact}", ours[0]);
            assert_eq!(ours[1], x.iter().copied().fold(f32::NEG_INFINITY, f32::max));
            let dot: f64 = x.iter().zip(&x[n / 3..]).map(|(a, b)| *a as f64 * *b as f64).sum();
            assert!((ours[3] as f64 - dot).abs() <= 1e-4 * (1.0 + dot.abs()), "n {n}: {} vs {dot}", ours[3]);
        }
        assert!(!level().is_empty());
    }
}
