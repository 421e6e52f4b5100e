//! Times a transformer feed-forward block's linears for training (forward and backward) through
//! burn's Linear and through act-model's fused `linear`: `cargo run -p act-model --example
//! time_linear -- [ROWS]` (default 816 = batch 8 x the VAE encoder's 102 tokens).
use std::time::Instant;

use act_model::cpu::linear::{linear, linear_relu};
use burn::nn::LinearConfig;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Distribution, Tensor};

fn main() {
    let rows: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(816);
    act_model::runtime::on_rayon_worker(|| run(rows));
}

fn run(rows: usize) {
    let device = Device::flex().autodiff();
    let l1 = LinearConfig::new(512, 3200).init(&device);
    let l2 = LinearConfig::new(3200, 512).init(&device);
    let x =
        Tensor::<3>::random([1, rows, 512], Distribution::Normal(0.0, 1.0), &device).require_grad();
    for fused in [false, true, false, true] {
        let mut fwd = Vec::new();
        let mut bwd = Vec::new();
        for _ in 0..15 {
            let t = Instant::now();
            let y = if fused {
                linear(&l2, linear_relu(&l1, x.clone()))
            } else {
                l2.forward(relu(l1.forward(x.clone())))
            };
            let _ = y.clone().slice([0..1, 0..1, 0..1]).into_data();
            let f = t.elapsed();
            let g = y.sum().backward();
            let _ = l1
                .weight
                .val()
                .grad(&g)
                .map(|t| t.slice([0..1, 0..1]).into_data());
            fwd.push(f.as_secs_f64() * 1e3);
            bwd.push((t.elapsed() - f).as_secs_f64() * 1e3);
        }
        let med = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            (v[v.len() / 2], v[0])
        };
        let (fm, fmin) = med(&mut fwd);
        let (bm, bmin) = med(&mut bwd);
        println!(
            "{:>6} rows {rows}: forward {fm:.2} ms (min {fmin:.2}), backward {bm:.2} ms (min {bmin:.2})",
            if fused { "fused" } else { "burn" }
        );
    }
}
