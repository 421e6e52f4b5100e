//! Times the inference linear (`act_model::cpu::streamed`: streamed up to 16 rows, our kernel on
//! the packed weights above) at the feed-forward's shapes, by default the encoder's 3 rows
//! (state-only) and 14 (one 96x128 camera); other row counts as arguments (the decoder's 100,
//! the encoder's 302 at 480x640), or whole shapes as `ROWSxD_INxD_OUT` (layer4's 3x3
//! convolutions at 96x128 are `12x4608x512`). Through one layer over and over (its weights in
//! cache) and through distinct layers in turn (at least 256 MB, read from memory as at
//! inference), best of 5, all cores.
//!
//!     cargo run -p act-model --example time_cpu_linear -- [ROWS | ROWSxD_INxD_OUT ...]

use std::time::Instant;

use act_model::cpu::streamed::CpuLinear;
use burn::nn::LinearConfig;
use burn::tensor::{Device, Distribution, Tensor};

/// The feed-forward's two linears at `rows` rows, as `(rows, d_in, d_out)`.
fn feed_forward(rows: usize) -> Vec<(usize, usize, usize)> {
    vec![(rows, 512, 3200), (rows, 3200, 512)]
}

/// `(rows, d_in, d_out)` from `R` (both feed-forward shapes) or `RxKxN`.
fn shapes(arg: &str) -> Option<Vec<(usize, usize, usize)>> {
    let parts: Option<Vec<usize>> = arg.split('x').map(|p| p.parse().ok()).collect();
    match parts?.as_slice() {
        [r] => Some(feed_forward(*r)),
        [r, k, n] => Some(vec![(*r, *k, *n)]),
        _ => None,
    }
}

fn main() {
    let device = Device::flex();
    let mut cases: Vec<(usize, usize, usize)> = Vec::new();
    for arg in std::env::args().skip(1) {
        match shapes(&arg) {
            Some(s) => cases.extend(s),
            None => {
                eprintln!("time_cpu_linear: {arg:?} is neither ROWS nor ROWSxD_INxD_OUT");
                std::process::exit(2);
            }
        }
    }
    if cases.is_empty() {
        cases = [3, 14].into_iter().flat_map(feed_forward).collect();
    }
    for (rows, k, n) in cases {
        // Enough distinct layers that their weights cannot sit in any cache.
        let count = (256_000_000 / (k * n * 4)).max(2);
        let layers: Vec<_> = (0..count)
            .map(|_| {
                let l = LinearConfig::new(k, n).init(&device);
                let p = CpuLinear::new(&l).expect("packing a linear");
                (l, p)
            })
            .collect();
        let x = Tensor::<3>::random([1, rows, k], Distribution::Normal(0.0, 1.0), &device);
        let mut best = [f64::MAX; 2];
        for _ in 0..5 {
            for (b, set) in best.iter_mut().zip([&layers[..1], &layers[..]]) {
                let t = Instant::now();
                let reps = count.div_ceil(set.len());
                for _ in 0..reps {
                    for (l, p) in set {
                        let _ = p.forward(l, x.clone()).into_data();
                    }
                }
                *b = b.min(t.elapsed().as_secs_f64() / (reps * set.len()) as f64);
            }
        }
        let gbs = |s: f64| (k * n * 4) as f64 / s / 1e9;
        let gflops = |s: f64| (2 * rows * k * n) as f64 / s / 1e9;
        println!(
            "{rows} x {k} x {n}: one layer {:.3} ms ({:.1} GB/s of weights, {:.0} GFLOP/s), {count} layers {:.3} ms each ({:.1} GB/s, {:.0} GFLOP/s)",
            best[0] * 1e3,
            gbs(best[0]),
            gflops(best[0]),
            best[1] * 1e3,
            gbs(best[1]),
            gflops(best[1])
        );
    }
}
