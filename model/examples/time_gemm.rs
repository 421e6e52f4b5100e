//! Times the transformer's training products (batch 8: 816 rows of the VAE encoder) through
//! act-model's gemm entry, at the instruction set `ACT_RS_MAX_ISA` allows, with our kernels and
//! the gemm crate's alternating; prints the fastest of 15 of each and GFLOP/s per shape.
//! `ACT_RS_MAX_ISA=avx2 cargo run -p act-model --example time_gemm -- [THREADS]`
use std::time::Instant;

use act_model::cpu::gemm::gemm_slice;

fn main() {
    let threads: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(2);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("a thread pool");
    act_model::runtime::on_rayon_worker(run);
}

fn run() {
    println!(
        "isa {}, {} threads",
        act_model::cpu::isa::isa(),
        rayon::current_num_threads()
    );
    // (name, m, n, k, lhs transposed, rhs transposed): y = x·W, dx = g·Wᵀ, dW = xᵀ·g.
    let shapes = [
        ("ff1 y = x W", 816, 3200, 512, false, false),
        ("ff2 y = h W", 816, 512, 3200, false, false),
        ("ff1 dx = g W^T", 816, 512, 3200, false, true),
        ("ff1 dW = x^T g", 512, 3200, 816, true, false),
        ("ff2 dW = h^T g", 3200, 512, 816, true, false),
        ("proj y = x W", 816, 512, 512, false, false),
        ("proj dW = x^T g", 512, 512, 816, true, false),
        ("in cache", 96, 256, 256, false, false),
        ("in cache k=1024", 96, 256, 1024, false, false),
    ];
    for (name, m, n, k, ta, tb) in shapes {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 97) as f32 / 97.0 - 0.5).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 89) as f32 / 89.0 - 0.5).collect();
        let mut c = vec![0f32; m * n];
        let lhs = if ta { (&a[..], m, 1) } else { (&a[..], 1, k) };
        let rhs = if tb { (&b[..], k, 1) } else { (&b[..], 1, n) };
        // Ours and the gemm crate's alternating, the fastest of each.
        let mut best = [f64::INFINITY; 2];
        for _ in 0..if m * n * k < 1 << 26 { 200 } else { 15 } {
            for (kernels, best) in best.iter_mut().enumerate() {
                act_model::cpu::gemm::use_crate_kernels(kernels == 1);
                let t = Instant::now();
                gemm_slice([m, n, k], (&mut c, n, false), lhs, rhs, true);
                *best = best.min(t.elapsed().as_secs_f64());
            }
        }
        let gflops = |s: f64| 2.0 * (m * n * k) as f64 / s / 1e9;
        println!(
            "{name:<18} {m:>5}x{n:>5}x{k:>5}  ours {:7.2} ms {:6.1} GFLOP/s  gemm crate {:7.2} ms {:6.1} GFLOP/s",
            best[0] * 1e3,
            gflops(best[0]),
            best[1] * 1e3,
            gflops(best[1])
        );
    }
}
