//! The one wrapper of the gemm crate: every matrix product of the CPU kernels (convolutions,
//! Winograd's per-point products, the transformer's linears and attention) goes through here.
//!
//! The gemm crate takes raw pointers with column and row strides, so a transpose is a swap of
//! strides; these functions take the operands as (slice, column stride, row stride), check that
//! the strides stay inside the slices, and choose how the product is split across rayon's
//! threads.

use rayon::prelude::*;

use super::base::SharedOut;

pub(crate) use ::gemm::Parallelism;

/// `(dst +)= lhs[m, k] · rhs[k, n]` into the `m x n` floats at `dst` (row-major, rows `dst.1`
/// apart), the operands given by (slice, column stride, row stride); on rayon's threads when
/// `parallel`, else on this one.
///
/// # Safety
/// `dst` must be valid for writes of those floats, and for reads too when `read_dst`. Without
/// `read_dst` every one of them is written and none is read (also for `k = 0`: zeros), so they
/// may be uninitialized.
pub(crate) unsafe fn gemm_into(
    [m, n, k]: [usize; 3],
    (dst, dst_rs): (*mut f32, usize),
    read_dst: bool,
    lhs: (&[f32], usize, usize),
    rhs: (&[f32], usize, usize),
    parallel: bool,
) {
    let span = |rows: usize, cols: usize, cs: usize, rs: usize| {
        (rows.max(1) - 1) * rs + (cols.max(1) - 1) * cs + 1
    };
    assert!(lhs.0.len() >= span(m, k, lhs.1, lhs.2));
    assert!(rhs.0.len() >= span(k, n, rhs.1, rhs.2));
    let threads = rayon::current_num_threads().max(1);
    if parallel && threads > 1 && n >= SPLIT_MIN_COLUMNS * threads && m <= n {
        // Column blocks (multiples of 16 floats), one single-threaded gemm each: every thread
        // packs only its block of rhs, and all of lhs, so only where lhs is the smaller
        // operand (m <= n: inference's few hundred rows; not training's thousands of rows
        // into 512 columns). The gemm crate's own split measured 5-35% slower on the
        // transformer's inference shapes alone (100 or 302 rows by 512 or 3200), and whole
        // chunks 3-6% slower (medians of 19, alternating in one process).
        let block = n.div_ceil(threads).next_multiple_of(16);
        let out = SharedOut(dst);
        (0..n.div_ceil(block)).into_par_iter().for_each(|b| {
            let (c0, c1) = (b * block, ((b + 1) * block).min(n));
            // SAFETY: columns c0..c1 of dst, lhs and rhs's columns from c0 (inside the asserted
            // span); each task writes its own columns of dst.
            unsafe {
                gemm_call(
                    [m, c1 - c0, k],
                    ({ out }.0.add(c0), dst_rs),
                    read_dst,
                    lhs,
                    (rhs.0.as_ptr().add(c0 * rhs.1), rhs.1, rhs.2),
                    Parallelism::None,
                );
            }
        });
        return;
    }
    let parallelism = if parallel {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    // SAFETY: the asserts keep the operands' indices inside their slices; dst as the caller
    // promises.
    unsafe {
        gemm_call(
            [m, n, k],
            (dst, dst_rs),
            read_dst,
            lhs,
            (rhs.0.as_ptr(), rhs.1, rhs.2),
            parallelism,
        );
    }
}

/// Products at least this many columns wide per thread are split by columns across the
/// threads ([`gemm_into`]).
const SPLIT_MIN_COLUMNS: usize = 128;

/// The gemm crate's call, `lhs` from a slice and `rhs` from a pointer, with the parallelism
/// given (the CPU trunk picks its own per im2col tile).
///
/// # Safety
/// As [`gemm_into`], with `rhs` valid for the reads its strides make.
pub(crate) unsafe fn gemm_call(
    [m, n, k]: [usize; 3],
    (dst, dst_rs): (*mut f32, usize),
    read_dst: bool,
    lhs: (&[f32], usize, usize),
    rhs: (*const f32, usize, usize),
    parallelism: gemm::Parallelism,
) {
    // SAFETY: as the caller promises.
    unsafe {
        ::gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            read_dst,
            lhs.0.as_ptr(),
            lhs.1 as isize,
            lhs.2 as isize,
            rhs.0,
            rhs.1 as isize,
            rhs.2 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]`, dst row-major with row stride `dst.1` (added to when
/// `dst.2`), the operands given by (slice, column stride, row stride) so a transpose is a swap of
/// strides; on rayon's threads when `parallel`, else on this one.
pub(crate) fn gemm_slice(
    [m, n, k]: [usize; 3],
    dst: (&mut [f32], usize, bool),
    lhs: (&[f32], usize, usize),
    rhs: (&[f32], usize, usize),
    parallel: bool,
) {
    assert!(dst.0.len() >= (m.max(1) - 1) * dst.1 + n);
    // SAFETY: the assert keeps the m x n block (rows dst.1 apart) inside the slice, which is
    // initialized, so it may be read too; gemm_into checks the operands.
    unsafe {
        gemm_into(
            [m, n, k],
            (dst.0.as_mut_ptr(), dst.1),
            dst.2,
            lhs,
            rhs,
            parallel,
        );
    }
}
