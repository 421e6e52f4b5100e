//! Times a training step's share of the ResNet-18 trunk: forward on the autodiff device, then
//! backward from the sum of layer4, at a batch of images (Flex, all cores):
//!
//!     cargo run -p act-model --example time_backbone_train -- 8 96 128
//!
//! PyTorch's counterpart: `tests/interop/time_torchvision_backbone.py 96 128 2 --train 8`.

use std::time::Instant;

use act_model::backbone::ResNet18;
use burn::tensor::{Device, Tensor};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (b, h, w) = (
        *args.first().unwrap_or(&8),
        *args.get(1).unwrap_or(&96),
        *args.get(2).unwrap_or(&128),
    );
    // On a rayon worker, as act-train runs its steps (act_model::runtime::on_rayon_worker).
    let (fwd, bwd) = act_model::runtime::on_rayon_worker(|| steps(b, h, w));
    let med = |mut v: Vec<f64>| {
        v.remove(0);
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "trunk {b}x3x{h}x{w}: forward {:.1} ms, backward {:.1} ms (medians of 5)",
        med(fwd),
        med(bwd)
    );
}

/// Six forward and backward passes; their times in ms.
fn steps(b: usize, h: usize, w: usize) -> (Vec<f64>, Vec<f64>) {
    let device = Device::flex().autodiff();
    let net = ResNet18::new(&device);
    let x: Tensor<4> = Tensor::ones([b, 3, h, w], &device);
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    for _ in 0..6 {
        let s = Instant::now();
        let y = net.forward(x.clone());
        let y = y.sum();
        let _ = y.clone().into_data();
        fwd.push(s.elapsed().as_secs_f64() * 1e3);
        let s = Instant::now();
        let g = y.backward();
        drop(g);
        bwd.push(s.elapsed().as_secs_f64() * 1e3);
    }
    (fwd, bwd)
}
