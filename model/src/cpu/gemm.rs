//! The one entry of every matrix product of the CPU kernels (convolutions, Winograd's per-point
//! products, the transformer's linears and attention): at AVX2 our own kernel
//! ([`super::sgemm`]) for products of at least [`super::sgemm::MIN_ROWS`] rows, otherwise the
//! gemm crate's kernels of the instruction set [`super::isa::isa`] allows (the crate's own
//! dispatch cannot be capped, so its per-ISA kernels are called here).
//!
//! Operands are (slice, column stride, row stride), so a transpose is a swap of strides; these
//! functions check that the strides stay inside the slices, and choose how the product is split
//! across rayon's threads.

use rayon::prelude::*;

use super::base::SharedOut;
use super::isa::{Isa, isa};
use super::sgemm::{self, Operand, Rhs};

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
    let args = (
        m,
        n,
        k,
        dst,
        dst_rs as isize,
        read_dst,
        lhs.0.as_ptr(),
        lhs.1 as isize,
        lhs.2 as isize,
        rhs.0,
        rhs.1 as isize,
        rhs.2 as isize,
        parallelism,
    );
    // SAFETY: as the caller promises; each kernel runs only where `isa` (at most what the CPU
    // has) allows it.
    unsafe {
        match (isa(), crate_kernels()) {
            (isa, false) if sgemm::supports(isa) && m >= sgemm::MIN_ROWS => sgemm::sgemm(
                isa,
                [m, n, k],
                (dst, dst_rs),
                read_dst,
                Operand {
                    ptr: lhs.0.as_ptr(),
                    cs: lhs.1,
                    rs: lhs.2,
                },
                Rhs::Strided(Operand {
                    ptr: rhs.0,
                    cs: rhs.1,
                    rs: rhs.2,
                }),
                match parallelism {
                    Parallelism::None => 1,
                    Parallelism::Rayon(0) => rayon::current_num_threads(),
                    Parallelism::Rayon(n) => n,
                },
            ),
            // The gemm crate's own choice: its AVX-512 kernels on this CPU.
            (Isa::Avx512, _) => crate_dispatch(args),
            #[cfg(target_arch = "x86_64")]
            (Isa::Avx2, _) => avx2_gemm(args),
            _ => portable_gemm(args),
        }
    }
}

/// Whether [`gemm_slivers`] runs here: our AVX2 kernel, not the gemm crate's.
pub(crate) fn slivers_run() -> bool {
    sgemm::supports(isa()) && !crate_kernels()
}

/// `dst[m x n] (+)= lhs[m x k] · W` for weights `W` (`k x n`) packed once in 16-column slivers
/// of all `k` steps each, zeros past the last column (`super::streamed::Panels`), on our AVX2
/// kernel at any row count: nothing to pack per call, so a tile of a few rows does not repack
/// the whole weight matrix. Only where [`slivers_run`].
///
/// # Safety
/// As [`gemm_call`]'s for `dst`.
pub(crate) unsafe fn gemm_slivers(
    m: usize,
    (dst, dst_rs): (*mut f32, usize),
    read_dst: bool,
    lhs: (&[f32], usize, usize),
    (slivers, [k, n]): (&[f32], [usize; 2]),
    parallelism: Parallelism,
) {
    assert!(
        slivers_run(),
        "packed product: our kernel does not run here"
    );
    assert!(
        slivers.len() >= n.div_ceil(sgemm::NR) * k * sgemm::NR,
        "packed product: {} floats of slivers for {k} x {n}",
        slivers.len()
    );
    let span = (m.max(1) - 1) * lhs.2 + (k.max(1) - 1) * lhs.1 + 1;
    assert!(
        lhs.0.len() >= span,
        "packed product: {} inputs for {m} x {k}",
        lhs.0.len()
    );
    // SAFETY: the asserts keep lhs inside its slice, and our kernel on a CPU that runs it; the
    // slivers hold every column of W, zero-padded to whole slivers; dst as the caller promises.
    unsafe {
        sgemm::sgemm(
            isa(),
            [m, n, k],
            (dst, dst_rs),
            read_dst,
            Operand {
                ptr: lhs.0.as_ptr(),
                cs: lhs.1,
                rs: lhs.2,
            },
            Rhs::Slivers {
                ptr: slivers.as_ptr(),
                k,
            },
            match parallelism {
                Parallelism::None => 1,
                Parallelism::Rayon(0) => rayon::current_num_threads(),
                Parallelism::Rayon(t) => t,
            },
        );
    }
}

/// [`gemm_slivers`] where it runs, else [`gemm_call`] on `w`, the same `k x n` weights
/// row-major as the slivers.
///
/// # Safety
/// As [`gemm_call`]'s for `dst`.
pub(crate) unsafe fn gemm_packed(
    m: usize,
    dst: (*mut f32, usize),
    read_dst: bool,
    lhs: (&[f32], usize, usize),
    (w, slivers, [k, n]): (&[f32], &[f32], [usize; 2]),
    parallelism: Parallelism,
) {
    assert_eq!(w.len(), k * n, "packed product: weights of {k} x {n}");
    // SAFETY: as the caller promises; w is k x n row-major.
    unsafe {
        if slivers_run() {
            gemm_slivers(m, dst, read_dst, lhs, (slivers, [k, n]), parallelism);
        } else {
            gemm_call(
                [m, n, k],
                dst,
                read_dst,
                lhs,
                (w.as_ptr(), 1, n),
                parallelism,
            );
        }
    }
}

/// 0: not read yet, 1: ours, 2: the gemm crate's.
static KERNELS: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// Whether the gemm crate's kernels run instead of [`sgemm`]'s: `ACT_RS_GEMM=crate`, or
/// [`use_crate_kernels`] (to compare the two).
fn crate_kernels() -> bool {
    use std::sync::atomic::Ordering::Relaxed;
    match KERNELS.load(Relaxed) {
        0 => {
            let from_env = std::env::var("ACT_RS_GEMM").is_ok_and(|v| v == "crate");
            KERNELS.store(if from_env { 2 } else { 1 }, Relaxed);
            from_env
        }
        k => k == 2,
    }
}

/// Runs every later product on the gemm crate's kernels (`true`) or ours (`false`), to compare
/// them in one process.
pub fn use_crate_kernels(on: bool) {
    KERNELS.store(if on { 2 } else { 1 }, std::sync::atomic::Ordering::Relaxed);
}

/// A product as the gemm crate takes it, row-major dst (column stride 1), alpha = beta = 1:
/// `(m, n, k, dst, dst_rs, read_dst, lhs, lhs_cs, lhs_rs, rhs, rhs_cs, rhs_rs, parallelism)`.
type GemmArgs = (
    usize,
    usize,
    usize,
    *mut f32,
    isize,
    bool,
    *const f32,
    isize,
    isize,
    *const f32,
    isize,
    isize,
    Parallelism,
);

/// The gemm crate's own dispatch (its widest kernels on this CPU).
unsafe fn crate_dispatch((m, n, k, dst, rs, read, l, lcs, lrs, r, rcs, rrs, par): GemmArgs) {
    // SAFETY: as the caller of gemm_call promises.
    unsafe {
        ::gemm::gemm(
            m, n, k, dst, 1, rs, read, l, lcs, lrs, r, rcs, rrs, 1.0, 1.0, false, false, false, par,
        )
    }
}

/// One of the gemm crate's per-ISA kernel sets, called as its own dispatch would (which its
/// dispatch passes over when the CPU has a wider one).
macro_rules! crate_kernels_of {
    ($(#[$attr:meta])* $name:ident, $($module:ident)::+, $lanes:literal, $simd:expr) => {
        $(#[$attr])*
        unsafe fn $name((m, n, k, dst, rs, read, l, lcs, lrs, r, rcs, rrs, par): GemmArgs) {
            use $($module)::+::{H_M, H_N, H_UKR, MR_DIV_N, NR, UKR};
            const N: usize = $lanes;
            // SAFETY: as the caller of gemm_call promises; `$simd` exists only where the CPU
            // runs the kernels.
            unsafe {
                gemm_common::gemm::gemm_basic_generic::<
                    _,
                    f32,
                    N,
                    { MR_DIV_N * N },
                    NR,
                    MR_DIV_N,
                    H_M,
                    H_N,
                >(
                    $simd, m, n, k, dst, 1, rs, read, l, lcs, lrs, r, rcs, rrs, 1.0, 1.0, false,
                    false, false, |a, b, c| a * b + c, &UKR, &H_UKR, false, par,
                )
            }
        }
    };
}

crate_kernels_of!(
    /// The gemm crate's AVX2 + FMA kernels (8 lanes, 16x6 register tiles).
    #[cfg(target_arch = "x86_64")]
    avx2_gemm,
    gemm_f32::microkernel::fma::f32,
    8,
    match <gemm_common::simd::V3 as gemm_common::simd::MixedSimd<f32, f32, f32, f32>>::try_new() {
        Some(simd) => simd,
        None => unreachable!("isa() reports AVX2 and FMA only where the CPU has them"),
    }
);

crate_kernels_of!(
    /// The gemm crate's portable kernel (what it runs on a CPU without AVX2).
    portable_gemm,
    gemm_f32::microkernel::scalar::f32,
    1,
    gemm_common::simd::Scalar
);

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]`, dst row-major with row stride `dst.1` (added to when
/// `dst.2`), the operands given by (slice, column stride, row stride) so a transpose is a swap of
/// strides; on rayon's threads when `parallel`, else on this one.
pub fn gemm_slice(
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
