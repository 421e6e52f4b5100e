//! Times the weight gradient's gemm of each kind of backbone convolution three ways on the gemm
//! crate (2 threads here, batch 8 at 96x128): `dW[Cout, K] = dY · col^T` split by the crate,
//! its transpose `dW^T[K, Cout] = col · dY^T` split by the crate, and the transpose with the
//! pixel axis cut into one chunk per thread (`cpu::conv`'s choice for 64 and 128 channels):
//!
//!     cargo run -p act-model --example time_weight_grad

use std::time::Instant;

use rayon::prelude::*;

/// `dst(m, n) = lhs(m, k) · rhs(k, n)`, each operand given as (slice, column stride, row stride).
fn gemm(
    [m, n, k]: [usize; 3],
    dst: (&mut [f32], usize, usize),
    lhs: (&[f32], usize, usize),
    rhs: (&[f32], usize, usize),
    parallelism: gemm::Parallelism,
) {
    let span =
        |rows: usize, cols: usize, cs: usize, rs: usize| (rows - 1) * rs + (cols - 1) * cs + 1;
    assert!(dst.0.len() >= span(m, n, dst.1, dst.2));
    assert!(lhs.0.len() >= span(m, k, lhs.1, lhs.2));
    assert!(rhs.0.len() >= span(k, n, rhs.1, rhs.2));
    // SAFETY: the asserts keep every index the strides reach inside the slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.0.as_mut_ptr(),
            dst.1 as isize,
            dst.2 as isize,
            false,
            lhs.0.as_ptr(),
            lhs.1 as isize,
            lhs.2 as isize,
            rhs.0.as_ptr(),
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

/// Median of 21 runs, in ms.
fn median(mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..21)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[10]
}

fn main() {
    let threads = rayon::current_num_threads();
    let all = gemm::Parallelism::Rayon(threads);
    // (layer, Cout, K = Cin·k·k, N = 8 images · output pixels) at 96x128.
    for (name, cout, k, n) in [
        ("stem 7x7/2", 64, 147, 8 * 48 * 64),
        ("layer1 3x3", 64, 576, 8 * 24 * 32),
        ("layer2 3x3", 128, 1152, 8 * 12 * 16),
        ("layer3 3x3", 256, 2304, 8 * 6 * 8),
        ("layer4 3x3", 512, 4608, 8 * 3 * 4),
    ] {
        let col: Vec<f32> = (0..k * n).map(|i| (i * 7919 % 1000) as f32 / 1e3).collect();
        let dy: Vec<f32> = (0..cout * n)
            .map(|i| (i * 104_729 % 1000) as f32 / 1e3)
            .collect();
        let mut dw = vec![0f32; cout * k];
        let a = median(|| {
            gemm(
                [cout, k, n],
                (&mut dw, 1, k),
                (&dy, 1, n),
                (&col, n, 1),
                all,
            )
        });
        let b = median(|| {
            gemm(
                [k, cout, n],
                (&mut dw, 1, cout),
                (&col, 1, n),
                (&dy, n, 1),
                all,
            )
        });
        let per = n.div_ceil(threads);
        let mut parts = vec![0f32; threads * k * cout];
        let c = median(|| {
            parts
                .par_chunks_mut(k * cout)
                .enumerate()
                .for_each(|(t, part)| {
                    let (p0, p1) = (t * per, ((t + 1) * per).min(n));
                    let (lhs, rhs) = ((&col[p0..], 1, n), (&dy[p0..], n, 1));
                    gemm(
                        [k, cout, p1 - p0],
                        (part, 1, cout),
                        lhs,
                        rhs,
                        gemm::Parallelism::None,
                    );
                });
            for (i, v) in dw.iter_mut().enumerate() {
                *v = (0..threads).map(|t| parts[t * k * cout + i]).sum();
            }
        });
        let gf = 2.0 * (cout * k * n) as f64 / 1e6;
        println!(
            "{name}: Cout {cout}, K {k}, N {n}: dY·col^T {a:.2} ms ({:.0} GF/s), col·dY^T {b:.2} ms ({:.0}), split by pixels {c:.2} ms ({:.0})",
            gf / a,
            gf / b,
            gf / c
        );
    }
}
