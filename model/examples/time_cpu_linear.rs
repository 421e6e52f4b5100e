//! Times the streamed few-row linear (`act_model::cpu::streamed`) at the encoder's shapes: 3 rows
//! (state-only) and 14 (one 96x128 camera), through one layer over and over (its weights in
//! cache) and through 40 distinct layers in turn (262 MB, read from memory as at inference),
//! best of 5, all cores.
//!
//!     cargo run -p act-model --example time_cpu_linear

use std::time::Instant;

use act_model::cpu::streamed::CpuLinear;
use burn::nn::LinearConfig;
use burn::tensor::{Device, Distribution, Tensor};

fn main() {
    let device = Device::flex();
    for (k, n) in [(512, 3200), (3200, 512)] {
        let layers: Vec<_> = (0..40)
            .map(|_| {
                let l = LinearConfig::new(k, n).init(&device);
                let p = CpuLinear::new(&l).expect("packing a linear");
                (l, p)
            })
            .collect();
        for rows in [3, 14] {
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
            println!(
                "{rows} x {k} x {n}: one layer {:.3} ms ({:.1} GB/s of weights), 40 layers {:.3} ms each ({:.1} GB/s)",
                best[0] * 1e3,
                gbs(best[0]),
                best[1] * 1e3,
                gbs(best[1])
            );
        }
    }
}
