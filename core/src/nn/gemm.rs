//! Matrix products on f32 slices with explicit strides: the `gemm` crate's kernels (what
//! candle's CPU matmul calls), without a tensor around them.
//!
//! The custom ops' kernels call these where candle's matmul would cost a graph-free
//! tensor per product, a transposed view's stride checks and, above all, a zero-filled
//! output buffer that the product then overwrites: at the tiny-sim training step that
//! zero-filling was ~10 % of the step's time. [`product`] writes into fresh, unfilled
//! memory; [`gemm_into`] into (or onto) a slice the caller owns.
//!
//! With the `mkl` feature the same calls go to Intel MKL's `sgemm` (every operand that
//! has a unit stride in one direction, which is all of this crate's), as candle's own
//! matmul does under that feature; without it, the fused ops would bypass the library the
//! feature was built for.

/// A row-major view of a matrix inside a slice: element `(r, c)` is `data[r * rs + c * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// A dense row-major matrix whose rows are `cols` apart.
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        Self { data, rs: cols, cs: 1 }
    }

    /// The transpose of a dense row-major matrix of `cols` columns.
    pub fn transposed(data: &'a [f32], cols: usize) -> Self {
        Self { data, rs: 1, cs: cols }
    }

    /// Whether every element of an `r x c` matrix lies inside the slice.
    fn holds(&self, r: usize, c: usize) -> bool {
        r == 0 || c == 0 || (r - 1) * self.rs + (c - 1) * self.cs < self.data.len()
    }
}

/// How many threads a product may use: one (inside a task that is itself parallel), or
/// candle's thread count.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Threads {
    One,
    Pool,
}

impl Threads {
    fn parallelism(self) -> gemm::Parallelism {
        let threads = match self {
            Threads::One => 1,
            Threads::Pool => candle_core::utils::get_num_threads(),
        };
        if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None }
    }
}

/// `dst = lhs rhs` (or `dst += lhs rhs` with `accumulate`) for `lhs` `m x k`, `rhs` `k x n`,
/// into rows of `dst` that are `dst_rs` apart (unit column stride).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_into(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    lhs: Mat,
    rhs: Mat,
    accumulate: bool,
    threads: Threads,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * dst_rs + n <= dst.len(), "gemm_into: dst too short");
    if k == 0 {
        if !accumulate {
            (0..m).for_each(|r| dst[r * dst_rs..r * dst_rs + n].fill(0.0));
        }
        return;
    }
    // SAFETY: dst holds every element written (asserted above) and is borrowed mutably.
    #[allow(unsafe_code)]
    unsafe {
        raw(m, n, k, dst.as_mut_ptr(), dst_rs, lhs, rhs, accumulate, threads)
    };
}

/// `lhs rhs` as a fresh dense `m x n` buffer, never filled before the product writes it.
pub(crate) fn product(m: usize, n: usize, k: usize, lhs: Mat, rhs: Mat, threads: Threads) -> Vec<f32> {
    if k == 0 || m == 0 || n == 0 {
        return vec![0.0; m * n];
    }
    let mut dst = Vec::<f32>::with_capacity(m * n);
    // SAFETY: the GEMM writes all m * n elements of the dense destination (rows n apart,
    // no element read: `accumulate` is false) before the length covers them.
    #[allow(unsafe_code)]
    unsafe {
        raw(m, n, k, dst.spare_capacity_mut().as_mut_ptr().cast::<f32>(), n, lhs, rhs, false, threads);
        dst.set_len(m * n);
    }
    dst
}

/// The GEMM call itself. Safety: `dst` must be valid for writes (and, with `accumulate`,
/// reads) of every `r * dst_rs + c` for `r < m`, `c < n`, and alias neither input; the
/// inputs' bounds are checked here.
#[allow(clippy::too_many_arguments, unsafe_code)]
unsafe fn raw(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    lhs: Mat,
    rhs: Mat,
    accumulate: bool,
    threads: Threads,
) {
    assert!(lhs.holds(m, k), "gemm: lhs too short for {m} x {k}");
    assert!(rhs.holds(k, n), "gemm: rhs too short for {k} x {n}");
    #[cfg(feature = "mkl")]
    // SAFETY: as for the gemm crate's call below; `mkl::sgemm` checks its own layouts.
    if unsafe { mkl::sgemm(m, n, k, dst, dst_rs, lhs, rhs, accumulate, threads) } {
        return;
    }
    // SAFETY: the asserts bound every element read from lhs and rhs by their slices; the
    // caller vouches for dst.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            threads.parallelism(),
        )
    }
}

/// Intel MKL's column-major `sgemm`, reached by computing `dst^T = rhs^T lhs^T`: a
/// row-major `dst` is its transpose stored column-major with leading dimension `dst_rs`.
#[cfg(feature = "mkl")]
#[allow(unsafe_code)]
mod mkl {
    use super::{Mat, Threads};
    use std::ffi::{c_char, c_float, c_int};

    unsafe extern "C" {
        #[allow(clippy::too_many_arguments)]
        fn sgemm_(
            transa: *const c_char,
            transb: *const c_char,
            m: *const c_int,
            n: *const c_int,
            k: *const c_int,
            alpha: *const c_float,
            a: *const c_float,
            lda: *const c_int,
            b: *const c_float,
            ldb: *const c_int,
            beta: *const c_float,
            c: *mut c_float,
            ldc: *const c_int,
        );
        fn MKL_Set_Num_Threads_Local(threads: c_int) -> c_int;
    }

    /// `x^T` (for `x` an `r x c` view) as a BLAS operand: its transpose flag and leading
    /// dimension, or `None` when neither stride is 1.
    fn transposed_operand(x: Mat, r: usize, c: usize) -> Option<(u8, usize)> {
        if x.cs == 1 && (r <= 1 || x.rs >= c) {
            // x row-major: x^T is column-major as stored.
            Some((b'N', if r <= 1 { c.max(1) } else { x.rs }))
        } else if x.rs == 1 && (c <= 1 || x.cs >= r) {
            // x column-major: x^T is the transpose of what is stored.
            Some((b'T', if c <= 1 { r.max(1) } else { x.cs }))
        } else {
            None
        }
    }

    /// Safety: as `super::raw`. Returns false (having done nothing) for a layout BLAS
    /// cannot describe or dimensions past `c_int`.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn sgemm(
        m: usize,
        n: usize,
        k: usize,
        dst: *mut f32,
        dst_rs: usize,
        lhs: Mat,
        rhs: Mat,
        accumulate: bool,
        threads: Threads,
    ) -> bool {
        let (Some((ta, lda)), Some((tb, ldb))) = (transposed_operand(rhs, k, n), transposed_operand(lhs, m, k)) else {
            return false;
        };
        let fits = |v: usize| c_int::try_from(v).is_ok();
        if ![m, n, k, lda, ldb, dst_rs].into_iter().all(fits) || (m > 1 && dst_rs < n) {
            return false;
        }
        let (lda, ldb, ldc) = (lda as c_int, ldb as c_int, dst_rs.max(n) as c_int);
        let (alpha, beta) = (1.0f32, if accumulate { 1.0f32 } else { 0.0 });
        let (ta, tb) = (ta as c_char, tb as c_char);
        // One MKL thread per call, several calls on rayon's threads (blocks of dst's rows):
        // on this project's AMD machine MKL's own OpenMP team scaled 1.7x on 2 cores where
        // row blocks scale as the gemm crate does, and it would compete with rayon's threads.
        let threads = match threads {
            Threads::One => 1,
            Threads::Pool => candle_core::utils::get_num_threads(),
        };
        let blocks = if m >= 2 * MIN_ROWS_PER_BLOCK { threads.min(m / MIN_ROWS_PER_BLOCK).max(1) } else { 1 };
        let per = m.div_ceil(blocks);
        let dst_at = dst as usize;
        let block = |b: usize| {
            let r0 = b * per;
            if r0 >= m {
                return;
            }
            let (rows, n, k) = (per.min(m - r0) as c_int, n as c_int, k as c_int);
            // SAFETY: the operands' extents were checked by the caller (`Mat::holds`), and
            // rows r0.. of lhs start at r0 * rs; the blocks write disjoint rows of dst; with
            // beta = 0 BLAS never reads dst, so unfilled memory is fine.
            unsafe {
                let (a, c) = (lhs.data.as_ptr().add(r0 * lhs.rs), (dst_at as *mut f32).add(r0 * dst_rs));
                let before = MKL_Set_Num_Threads_Local(1);
                sgemm_(&ta, &tb, &n, &rows, &k, &alpha, rhs.data.as_ptr(), &lda, a, &ldb, &beta, c, &ldc);
                MKL_Set_Num_Threads_Local(before);
            }
        };
        if blocks == 1 {
            block(0);
        } else {
            use rayon::prelude::*;
            (0..blocks).into_par_iter().for_each(block);
        }
        true
    }

    /// Rows of dst below which a product is not split across threads.
    const MIN_ROWS_PER_BLOCK: usize = 16;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: Mat, b: Mat) -> Vec<f32> {
        let mut out = vec![0.0; m * n];
        for r in 0..m {
            for c in 0..n {
                out[r * n + c] = (0..k).map(|j| a.data[r * a.rs + j * a.cs] * b.data[j * b.rs + c * b.cs]).sum();
            }
        }
        out
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + y.abs()))
    }

    #[test]
    fn strided_and_transposed_products_match_the_definition() {
        let (m, n, k) = (7, 5, 9);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 13 % 7) as f32 - 3.0) / 2.0).collect();
        // a as m x k, and a read as the transpose of a k x m matrix.
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let want = naive(m, n, k, Mat::rows(&a, k), Mat::rows(&b, n));
        assert!(close(&product(m, n, k, Mat::rows(&a, k), Mat::rows(&b, n), Threads::One), &want));
        assert!(close(&product(m, n, k, Mat::transposed(&at, m), Mat::rows(&b, n), Threads::Pool), &want));
        // Into every other row of a wider buffer, then accumulated a second time.
        let mut dst = vec![7.0; (2 * m - 1) * (n + 3)];
        gemm_into(m, n, k, &mut dst, 2 * (n + 3), Mat::rows(&a, k), Mat::rows(&b, n), false, Threads::One);
        gemm_into(m, n, k, &mut dst, 2 * (n + 3), Mat::rows(&a, k), Mat::rows(&b, n), true, Threads::One);
        for r in 0..m {
            let row = &dst[2 * r * (n + 3)..2 * r * (n + 3) + n];
            let twice: Vec<f32> = want[r * n..(r + 1) * n].iter().map(|x| 2.0 * x).collect();
            assert!(close(row, &twice), "row {r}");
            assert!(dst[2 * r * (n + 3) + n..2 * r * (n + 3) + n + 3].iter().all(|&x| x == 7.0), "past row {r}");
        }
        // A row times a matrix, a matrix times a column, and a view with no unit stride
        // (every other element of `a`: BLAS cannot describe it, the gemm crate can).
        let row = naive(1, n, k, Mat::rows(&a, k), Mat::rows(&b, n));
        assert!(close(&product(1, n, k, Mat::rows(&a, k), Mat::rows(&b, n), Threads::One), &row));
        let col = naive(m, 1, k, Mat::rows(&a, k), Mat { data: &b, rs: n, cs: 1 });
        assert!(close(&product(m, 1, k, Mat::rows(&a, k), Mat { data: &b, rs: n, cs: 1 }, Threads::One), &col));
        let (m2, k2) = (3, 4);
        let every_other = Mat { data: &a, rs: 2 * k2 + 1, cs: 2 };
        let want2 = naive(m2, n, k2, every_other, Mat::rows(&b, n));
        assert!(close(&product(m2, n, k2, every_other, Mat::rows(&b, n), Threads::Pool), &want2));
        // Enough rows to split across threads (the MKL build's row blocks), lhs transposed,
        // accumulated onto every other row of a buffer.
        let (m3, k3) = (45, 9);
        let a3: Vec<f32> = (0..m3 * k3).map(|i| ((i * 29 % 13) as f32 - 6.0) / 4.0).collect();
        let want3 = naive(m3, n, k3, Mat::transposed(&a3, m3), Mat::rows(&b, n));
        let mut dst3 = vec![1.0; 2 * m3 * n];
        gemm_into(m3, n, k3, &mut dst3, 2 * n, Mat::transposed(&a3, m3), Mat::rows(&b, n), true, Threads::Pool);
        for r in 0..m3 {
            let plus_one: Vec<f32> = want3[r * n..(r + 1) * n].iter().map(|x| x + 1.0).collect();
            assert!(close(&dst3[2 * r * n..2 * r * n + n], &plus_one), "row {r}");
            assert!(dst3[2 * r * n + n..2 * (r + 1) * n].iter().all(|&x| x == 1.0), "past row {r}");
        }
        // An empty inner dimension is a zero product.
        assert_eq!(product(2, 3, 0, Mat::rows(&[], 0), Mat::rows(&[], 3), Threads::One), vec![0.0; 6]);
    }

    #[test]
    #[should_panic(expected = "rhs too short")]
    fn an_input_shorter_than_its_shape_is_refused() {
        let a = [1.0f32; 6];
        let _ = product(2, 3, 3, Mat::rows(&a, 3), Mat::rows(&a[..5], 3), Threads::One);
    }
}
