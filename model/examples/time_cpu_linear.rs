//! Times the inference linear (`act_model::cpu::streamed`: streamed up to 16 rows, our kernel on
//! the packed weights above) at the feed-forward's shapes, by default the encoder's 3 rows
//! (state-only) and 14 (one 96x128 camera); other row counts as arguments (the decoder's 100,
//! the encoder's 302 at 480x640). Through one layer over and over (its weights in cache) and
//! through 40 distinct layers in turn (262 MB, read from memory as at inference), best of 5,
//! all cores.
//!
//!     cargo run -p act-model --example time_cpu_linear -- [ROWS ...]

use std::time::Instant;

use act_model::cpu::streamed::CpuLinear;
use burn::nn::LinearConfig;
use burn::tensor::{Device, Distribution, Tensor};

fn main() {
    let device = Device::flex();
    let mut row_counts: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    if row_counts.is_empty() {
        row_counts = vec![3, 14];
    }
    for (k, n) in [(512, 3200), (3200, 512)] {
        let layers: Vec<_> = (0..40)
            .map(|_| {
                let l = LinearConfig::new(k, n).init(&device);
                let p = CpuLinear::new(&l).expect("packing a linear");
                (l, p)
            })
            .collect();
        for &rows in &row_counts {
            let x = Tensor::<3>::random([1, rows, k], Distribution::Normal(0.0, 1.0), &device);
            let mut best = [f64::MAX; 2];
            for _ in 0..5 {
                for (b, set) in best.iter_mut().zip([&layers[..1], &layers[..]]) {
                    let t = Instant::now();
                    for _ in 0..40 / set.len() {
                        for (l, p) in set {
                            let _ = p.forward(l, x.clone()).into_data();
                        }
                    }
                    *b = b.min(t.elapsed().as_secs_f64() / 40.0);
                }
            }
            let gbs = |s: f64| (k * n * 4) as f64 / s / 1e9;
            let gflops = |s: f64| (2 * rows * k * n) as f64 / s / 1e9;
            println!(
                "{rows} x {k} x {n}: one layer {:.3} ms ({:.1} GB/s of weights, {:.0} GFLOP/s), 40 layers {:.3} ms each ({:.1} GB/s, {:.0} GFLOP/s)",
                best[0] * 1e3,
                gbs(best[0]),
                gflops(best[0]),
                best[1] * 1e3,
                gbs(best[1]),
                gflops(best[1])
            );
        }
    }
}
