//! What every CPU kernel shares: a Flex tensor's values as a slice, changed in place where no
//! other tensor holds them, a Flex tensor from values, the pointer parallel tasks write
//! disjoint outputs through, and a parallel matrix transpose. The kernels import this module and
//! [`super::gemm`], never each other both ways.

use burn::backend::TensorMetadata;
use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Shape, TensorData};
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::isa::{Isa, isa};

/// A Flex tensor's values, contiguous (a copy only when they are not).
pub(crate) fn f32s(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(
            t.to_contiguous()
                .into_data()
                .try_into_vec::<f32>()
                .expect("the CPU kernels are only called on f32 tensors"),
        ),
    }
}

/// `t`'s values changed by `apply`: in its own buffer when no other tensor holds it (a copy of
/// a large gradient costs tens of ms), else in a copy.
pub(crate) fn in_place(mut t: FlexTensor, apply: impl FnOnce(&mut [f32])) -> FlexTensor {
    if let (Some((start, end)), DType::F32) = (t.layout().contiguous_offsets(), t.dtype())
        && let Some(storage) = t.try_storage_mut::<f32>()
    {
        apply(&mut storage[start..end]);
        return t;
    }
    let mut v = f32s(&t).into_owned();
    apply(&mut v);
    FlexTensor::from_data(TensorData::new(v, t.shape()))
}

/// Whether [`in_place`] would change `t` in its own buffer (no other tensor holds it).
pub(crate) fn owns_buffer(t: &mut FlexTensor) -> bool {
    t.layout().contiguous_offsets().is_some()
        && t.dtype() == DType::F32
        && t.try_storage_mut::<f32>().is_some()
}

/// A Flex tensor of `values` in `shape`.
pub(crate) fn tensor(values: Vec<f32>, shape: impl Into<Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// A pointer that parallel tasks write disjoint elements through.
#[derive(Clone, Copy)]
pub(crate) struct SharedOut(pub(crate) *mut f32);
// SAFETY: only used where every task writes its own elements (see the users).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

/// `dst[c][r] = src[r][c]` for a `rows x cols` row-major `src`, in parallel over 64 x 64 tiles,
/// each by 8 x 8 blocks in AVX registers where the CPU has AVX2 (the edges one float at a
/// time). By blocks of destination rows only, a map with 64 channels was one block: the
/// NHWC-to-NCHW transposes around layer1's Winograd ran on one thread, 7.6 ms a call at 2 x
/// 480x640. One float at a time, the transposes around the Winograd convolutions took 191-275
/// ms of a 480x640 training step at batch 8 (AVX2, AMD EPYC Zen 5).
pub(crate) fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    const BLOCK: usize = 64;
    assert!(src.len() >= rows * cols && dst.len() >= rows * cols);
    let (rb, cb) = (rows.div_ceil(BLOCK), cols.div_ceil(BLOCK));
    let out = SharedOut(dst.as_mut_ptr());
    (0..rb * cb).into_par_iter().for_each(|t| {
        let (r0, c0) = ((t / cb) * BLOCK, (t % cb) * BLOCK);
        let (r1, c1) = ((r0 + BLOCK).min(rows), (c0 + BLOCK).min(cols));
        // The part of the tile in whole 8 x 8 blocks, where AVX2 runs.
        let (mut r8, mut c8) = (r0, c0);
        #[cfg(target_arch = "x86_64")]
        if isa() >= Isa::Avx2 {
            (r8, c8) = (r0 + (r1 - r0) / 8 * 8, c0 + (c1 - c0) / 8 * 8);
            // SAFETY: the CPU has AVX2; the blocks are inside src, and inside dst's tile, which
            // this task alone writes.
            unsafe { x86::transpose_blocks(src, [rows, cols], [r0, r8], [c0, c8], out) };
        }
        // The rest one float at a time: the columns past the blocks, then the rows below them.
        let rest = |cs: std::ops::Range<usize>, rs: std::ops::Range<usize>| {
            for c in cs {
                // SAFETY: this tile alone writes dst[c][rs], inside dst (cols rows of `rows`).
                let d = unsafe {
                    std::slice::from_raw_parts_mut({ out }.0.add(c * rows + rs.start), rs.len())
                };
                for (v, r) in d.iter_mut().zip(rs.clone()) {
                    *v = src[r * cols + c];
                }
            }
        };
        rest(c8..c1, r0..r1);
        rest(c0..c8, r8..r1);
    });
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use std::arch::x86_64::*;

    use super::SharedOut;

    /// [`super::transpose`]'s 8 x 8 blocks of rows `r0..r1` and columns `c0..c1` (multiples of
    /// 8 apart).
    ///
    /// # Safety
    /// The CPU runs AVX2; the rows and columns are inside `src` (`rows x cols`), and `dst`
    /// (`cols x rows`) is writable there.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn transpose_blocks(
        src: &[f32],
        [rows, cols]: [usize; 2],
        [r0, r1]: [usize; 2],
        [c0, c1]: [usize; 2],
        dst: SharedOut,
    ) {
        // SAFETY (whole body): reads inside src and writes inside dst, as the caller promises.
        unsafe {
            for c in (c0..c1).step_by(8) {
                for r in (r0..r1).step_by(8) {
                    let v: [__m256; 8] = std::array::from_fn(|i| {
                        _mm256_loadu_ps(src.as_ptr().add((r + i) * cols + c))
                    });
                    for (j, col) in transpose8(v).iter().enumerate() {
                        _mm256_storeu_ps(dst.0.add((c + j) * rows + r), *col);
                    }
                }
            }
        }
    }

    /// The columns of 8 rows of 8 floats.
    #[inline(always)]
    pub(crate) unsafe fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
        // SAFETY: register shuffles (the caller runs with AVX enabled).
        unsafe {
            // Pairs of rows interleaved, then quads, then the 128-bit halves swapped.
            let t0 = _mm256_unpacklo_ps(r[0], r[1]);
            let t1 = _mm256_unpackhi_ps(r[0], r[1]);
            let t2 = _mm256_unpacklo_ps(r[2], r[3]);
            let t3 = _mm256_unpackhi_ps(r[2], r[3]);
            let t4 = _mm256_unpacklo_ps(r[4], r[5]);
            let t5 = _mm256_unpackhi_ps(r[4], r[5]);
            let t6 = _mm256_unpacklo_ps(r[6], r[7]);
            let t7 = _mm256_unpackhi_ps(r[6], r[7]);
            let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
            let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
            let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
            let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
            let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
            let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
            let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
            let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
            [
                _mm256_permute2f128_ps::<0x20>(s0, s4),
                _mm256_permute2f128_ps::<0x20>(s1, s5),
                _mm256_permute2f128_ps::<0x20>(s2, s6),
                _mm256_permute2f128_ps::<0x20>(s3, s7),
                _mm256_permute2f128_ps::<0x31>(s0, s4),
                _mm256_permute2f128_ps::<0x31>(s1, s5),
                _mm256_permute2f128_ps::<0x31>(s2, s6),
                _mm256_permute2f128_ps::<0x31>(s3, s7),
            ]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every element in its place, for shapes with and without whole 8 x 8 blocks and tiles.
    #[test]
    fn transpose_moves_every_element() {
        for (rows, cols) in [
            (1, 5),
            (8, 8),
            (9, 17),
            (64, 64),
            (70, 131),
            (131, 70),
            (3, 200),
        ] {
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let mut dst = vec![-1f32; rows * cols];
            transpose(&src, rows, cols, &mut dst);
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(
                        dst[c * rows + r],
                        src[r * cols + c],
                        "{rows}x{cols} ({r}, {c})"
                    );
                }
            }
        }
    }
}
