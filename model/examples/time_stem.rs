//! Times the backbone's stem in training (conv1, its frozen batch norm, ReLU and the max pool)
//! as one op (`act_model::cpu::stem`) and as the separate ops, alternating in one process,
//! forward and backward (to the weight gradient) at a batch of images (Flex, all cores):
//!
//!     cargo run -p act-model --example time_stem -- 8 480 640

use std::time::Instant;

use act_model::backbone::ResNet18;
use act_model::cpu::conv::{Epilogue, conv2d_bn};
use act_model::cpu::stem::stem;
use burn::tensor::{Device, Distribution, Tensor};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (b, h, w) = (
        *args.first().unwrap_or(&8),
        *args.get(1).unwrap_or(&480),
        *args.get(2).unwrap_or(&640),
    );
    // On a rayon worker, as act-train runs its steps.
    let times = act_model::runtime::on_rayon_worker(|| rounds(b, h, w, 7));
    let med = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    for (name, (fwd, bwd)) in ["separate ops", "one op"].iter().zip(times) {
        println!(
            "stem {b}x3x{h}x{w}, {name}: forward {:.1} ms, backward {:.1} ms (medians of 7)",
            med(fwd),
            med(bwd)
        );
    }
}

/// `n` rounds of the separate ops then the one op; each one's forward and backward times in ms.
fn rounds(b: usize, h: usize, w: usize, n: usize) -> [(Vec<f64>, Vec<f64>); 2] {
    let device = Device::flex().autodiff();
    let net = ResNet18::new(&device);
    let x: Tensor<4> = Tensor::random([b, 3, h, w], Distribution::Default, &device);
    let values = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().expect("f32 values");
    let (scale, shift) = net.bn1.scale_shift();
    let epilogue = Epilogue {
        scale: values(scale),
        shift: values(shift),
        relu: true,
    };
    let mut times: [(Vec<f64>, Vec<f64>); 2] = Default::default();
    for _ in 0..=n {
        for (fused, (fwd, bwd)) in times.iter_mut().enumerate() {
            let start = Instant::now();
            let y = if fused == 1 {
                stem(&net.conv1, &net.maxpool, &x, epilogue.clone()).expect("the Flex device")
            } else {
                net.maxpool
                    .forward(conv2d_bn(&net.conv1, 3, x.clone(), None, epilogue.clone()))
            };
            let y = y.sum();
            let _ = y.clone().into_data();
            fwd.push(start.elapsed().as_secs_f64() * 1e3);
            let start = Instant::now();
            let grads = y.backward();
            let _ = net.conv1.weight.grad(&grads).map(|g| g.into_data());
            bwd.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    // The first round warms up.
    times.map(|(f, b)| (f[1..].to_vec(), b[1..].to_vec()))
}
