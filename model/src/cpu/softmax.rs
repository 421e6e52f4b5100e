//! The attention's softmax over one row of scores: scaled by `1 / √d_k`, padded keys set to
//! `min_float`, then burn's `exp(x - max) / Σ exp(x - max)`.
//!
//! At AVX2 and above the row runs 8 lanes at a time with a polynomial `exp` (Cephes' `expf`:
//! `2^n · (1 + r + r² · P(r))`, P of degree 5 on `r` in `[-ln 2 / 2, ln 2 / 2]`, within 2 ulp of
//! the exact value); the scalar path calls the standard library's `exp`. The two differ in the
//! last bits only, and the sum's order differs, so results depend on the instruction set as the
//! matrix kernels' already do.

use super::isa::{Isa, isa};

/// One row of scores into softmax weights, in place.
pub(crate) fn row(row: &mut [f32], scale: f32, pad: &[f32], min_float: f32) {
    assert_eq!(row.len(), pad.len(), "softmax: a pad flag per score");
    #[cfg(target_arch = "x86_64")]
    if isa() >= Isa::Avx2 {
        // SAFETY: the CPU has AVX2 and FMA (`isa` detected them).
        return unsafe { avx2::row(row, scale, pad, min_float) };
    }
    row_scalar(row, scale, pad, min_float)
}

fn row_scalar(row: &mut [f32], scale: f32, pad: &[f32], min_float: f32) {
    let mut max = f32::NEG_INFINITY;
    for (x, pad) in row.iter_mut().zip(pad) {
        *x = if *pad > 0.5 { min_float } else { *x / scale };
        max = max.max(*x);
    }
    let mut sum = 0f32;
    for x in row.iter_mut() {
        *x = (*x - max).exp();
        sum += *x;
    }
    for x in row.iter_mut() {
        *x /= sum;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// Below this `exp` is under f32's smallest normal: the result is 0 (the standard library
    /// would give a subnormal, which no weight of a softmax row with its maximum at 1 notices).
    const EXP_LO: f32 = -87.336_55;
    /// Arguments above this are clamped to it, so that `2^n` stays finite (never in a softmax,
    /// where every argument is at most 0).
    const EXP_HI: f32 = 88.0;
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 in two parts, so that `x - n·ln 2` is exact for the n that occur.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const P: [f32; 6] = [
        1.987_569_1e-4,
        1.398_2e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ];

    /// `exp` of 8 lanes.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn exp(x: __m256) -> __m256 {
        let under = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(EXP_LO));
        // Clamped with x second, where max and min return it if it is NaN: NaN stays NaN.
        let x = _mm256_min_ps(
            _mm256_set1_ps(EXP_HI),
            _mm256_max_ps(_mm256_set1_ps(EXP_LO), x),
        );
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(LOG2E)),
        );
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let mut y = _mm256_set1_ps(P[0]);
        for p in &P[1..] {
            y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(*p));
        }
        let r2 = _mm256_mul_ps(r, r);
        let y = _mm256_add_ps(_mm256_fmadd_ps(y, r2, r), _mm256_set1_ps(1.0));
        // 2^n from the exponent bits; n is in [-126, 127] after the clamp.
        let pow2n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(n),
            _mm256_set1_epi32(127),
        )));
        _mm256_andnot_ps(under, _mm256_mul_ps(y, pow2n))
    }

    /// Horizontal reduction of 8 lanes with `f`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn reduce(v: __m256, f: impl Fn(__m128, __m128) -> __m128) -> f32 {
        let v = f(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let v = f(v, _mm_movehl_ps(v, v));
        _mm_cvtss_f32(f(v, _mm_shuffle_ps::<1>(v, v)))
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn row(row: &mut [f32], scale: f32, pad: &[f32], min_float: f32) {
        let n8 = row.len() / 8 * 8;
        let (scale_v, min_v, half) = (
            _mm256_set1_ps(scale),
            _mm256_set1_ps(min_float),
            _mm256_set1_ps(0.5),
        );
        let mut max_v = _mm256_set1_ps(f32::NEG_INFINITY);
        for (x, p) in row[..n8].chunks_exact_mut(8).zip(pad.chunks_exact(8)) {
            // SAFETY: 8 floats each.
            unsafe {
                let v = _mm256_div_ps(_mm256_loadu_ps(x.as_ptr()), scale_v);
                let padded = _mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_loadu_ps(p.as_ptr()), half);
                let v = _mm256_blendv_ps(v, min_v, padded);
                _mm256_storeu_ps(x.as_mut_ptr(), v);
                max_v = _mm256_max_ps(max_v, v);
            }
        }
        let mut max = reduce(max_v, |a, b| _mm_max_ps(a, b));
        for (x, pad) in row[n8..].iter_mut().zip(&pad[n8..]) {
            *x = if *pad > 0.5 { min_float } else { *x / scale };
            max = max.max(*x);
        }
        let max_v = _mm256_set1_ps(max);
        let mut sum_v = _mm256_setzero_ps();
        for x in row[..n8].chunks_exact_mut(8) {
            // SAFETY: 8 floats.
            unsafe {
                let e = exp(_mm256_sub_ps(_mm256_loadu_ps(x.as_ptr()), max_v));
                _mm256_storeu_ps(x.as_mut_ptr(), e);
                sum_v = _mm256_add_ps(sum_v, e);
            }
        }
        let mut sum = reduce(sum_v, |a, b| _mm_add_ps(a, b));
        let rest = row.len() - n8;
        if rest > 0 {
            let mut tail = [0f32; 8];
            tail[..rest].copy_from_slice(&row[n8..]);
            // SAFETY: 8 floats; the lanes past the row's end are not used.
            unsafe {
                let e = exp(_mm256_sub_ps(_mm256_loadu_ps(tail.as_ptr()), max_v));
                _mm256_storeu_ps(tail.as_mut_ptr(), e);
            }
            for (x, e) in row[n8..].iter_mut().zip(&tail) {
                *x = *e;
                sum += *e;
            }
        }
        let sum_v = _mm256_set1_ps(sum);
        for x in row[..n8].chunks_exact_mut(8) {
            // SAFETY: 8 floats.
            unsafe {
                let v = _mm256_div_ps(_mm256_loadu_ps(x.as_ptr()), sum_v);
                _mm256_storeu_ps(x.as_mut_ptr(), v);
            }
        }
        for x in &mut row[n8..] {
            *x /= sum;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vector `exp` within 2 ulp of f64's over the range a softmax feeds it, 0 below f32's
    /// normals.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_exp_is_within_two_ulp() {
        use std::arch::x86_64::*;
        if !(std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma"))
        {
            return;
        }
        let mut worst = 0f64;
        let xs: Vec<f32> = (0..=200_000)
            .map(|i| -87.0 + 87.0 * i as f32 / 200_000.0)
            .chain([0.0, -1e-30, 1.0, 10.0, 88.0])
            .collect();
        for x in xs.chunks(8) {
            let mut lanes = [0f32; 8];
            lanes[..x.len()].copy_from_slice(x);
            let mut out = [0f32; 8];
            // SAFETY: AVX2 and FMA detected above; 8 floats each.
            unsafe {
                _mm256_storeu_ps(out.as_mut_ptr(), avx2::exp(_mm256_loadu_ps(lanes.as_ptr())))
            };
            for (&x, &y) in x.iter().zip(&out) {
                let exact = (x as f64).exp();
                let ulp = (exact as f32).to_bits().abs_diff(y.to_bits());
                worst = worst.max(ulp as f64);
                assert!(ulp <= 2, "exp({x}) = {y}, exact {exact}: {ulp} ulp");
            }
        }
        let mut lanes = [
            -88.0f32,
            -100.0,
            -1e9,
            f32::NEG_INFINITY,
            -87.5,
            0.0,
            0.0,
            0.0,
        ];
        // SAFETY: as above.
        unsafe {
            _mm256_storeu_ps(
                lanes.as_mut_ptr(),
                avx2::exp(_mm256_loadu_ps(lanes.as_ptr())),
            )
        };
        assert_eq!(&lanes[..5], &[0.0; 5]);
        assert!(worst <= 2.0);
    }

    /// Every instruction set's row against an f64 softmax: rows with padded keys, lengths that
    /// are and are not multiples of 8, the maximum anywhere.
    #[test]
    fn rows_match_f64() {
        for len in [1usize, 7, 8, 9, 102, 302] {
            let scores: Vec<f32> = (0..len)
                .map(|i| ((i * 7919 % 101) as f32 - 50.0) * 0.37)
                .collect();
            let pad: Vec<f32> = (0..len)
                .map(|i| if i % 5 == 3 { 1.0 } else { 0.0 })
                .collect();
            let (scale, min_float) = (8f32, -3.402_823_5e38f32);
            let x: Vec<f64> = scores
                .iter()
                .zip(&pad)
                .map(|(&s, &p)| {
                    if p > 0.5 {
                        f64::NEG_INFINITY
                    } else {
                        (s / scale) as f64
                    }
                })
                .collect();
            let max = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = x.iter().map(|v| (v - max).exp()).sum();
            let mut got = scores.clone();
            row(&mut got, scale, &pad, min_float);
            let mut scalar = scores.clone();
            row_scalar(&mut scalar, scale, &pad, min_float);
            // A NaN score makes the whole row NaN on every path, as in burn.
            let mut nan = scores.clone();
            nan[len / 2] = f32::NAN;
            let mut nan_scalar = nan.clone();
            row(&mut nan, scale, &vec![0.0; len], min_float);
            row_scalar(&mut nan_scalar, scale, &vec![0.0; len], min_float);
            assert!(
                nan.iter().chain(&nan_scalar).all(|v| v.is_nan()),
                "len {len}: {nan:?}"
            );
            for (i, (&g, &s)) in got.iter().zip(&scalar).enumerate() {
                let want = if x[i].is_finite() {
                    (x[i] - max).exp() / sum
                } else {
                    0.0
                };
                assert!(
                    (g as f64 - want).abs() <= 1e-6 * want.max(1e-30) + 1e-12,
                    "len {len} [{i}]: {g} vs {want}"
                );
                assert!(
                    (s as f64 - want).abs() <= 1e-6 * want.max(1e-30) + 1e-12,
                    "len {len} [{i}]: scalar {s} vs {want}"
                );
            }
        }
    }
}
