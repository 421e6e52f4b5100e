//! Times one transformer encoder layer for training (forward, backward) at the VAE encoder's
//! shape: `cargo run -p act-model --example time_encoder_layer -- [BATCH] [TOKENS] [ITERS]`.
use std::time::Instant;

use act_model::Preset;
use act_model::transformer::EncoderLayer;
use burn::tensor::{Device, Distribution, Tensor};

fn main() {
    let arg = |i: usize, d: usize| {
        std::env::args()
            .nth(i)
            .and_then(|a| a.parse().ok())
            .unwrap_or(d)
    };
    let (b, s, iters) = (arg(1, 8), arg(2, 102), arg(3, 15));
    act_model::runtime::on_rayon_worker(|| run(b, s, iters));
}

fn run(b: usize, s: usize, iters: usize) {
    let device = Device::flex().autodiff();
    let (c, _, _) = Preset::StateOnly.config();
    let layer = EncoderLayer::new(&c, &device);
    let d = c.dim_model;
    let x = Tensor::<3>::random([b, s, d], Distribution::Normal(0.0, 1.0), &device).require_grad();
    let pos = Tensor::<3>::random([b, s, d], Distribution::Normal(0.0, 1.0), &device);
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    for _ in 0..iters {
        let t = Instant::now();
        let y = layer.forward(x.clone(), Some(&pos), None);
        let _ = y.clone().slice([0..1, 0..1, 0..1]).into_data();
        let f = t.elapsed();
        let g = y.sum().backward();
        let _ = layer
            .ff
            .linear1
            .weight
            .val()
            .grad(&g)
            .map(|t| t.slice([0..1, 0..1]).into_data());
        fwd.push(f.as_secs_f64() * 1e3);
        bwd.push((t.elapsed() - f).as_secs_f64() * 1e3);
    }
    for (name, v) in [("forward", &mut fwd), ("backward", &mut bwd)] {
        v.sort_by(f64::total_cmp);
        println!(
            "{b}x{s} {name}: median {:.2} ms, min {:.2}",
            v[v.len() / 2],
            v[0]
        );
    }
}
