//! Times the ResNet-18 trunk alone, and the whole network, on one image (Flex, all cores), as
//! trained, with the batch norms folded, and prepared for inference (our CPU trunk):
//!
//!     cargo run -p act-model --example time_backbone -- 480 640

use std::time::Instant;

use act_model::{Act, ActConfig, ActFeatures, ActInput};
use burn::tensor::{Device, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (h, w) = (*args.first().unwrap_or(&480), *args.get(1).unwrap_or(&640));
    let device = Device::flex();
    let f = ActFeatures {
        state_dim: Some(14),
        env_state_dim: None,
        cameras: vec!["observation.images.top".into()],
        action_dim: 14,
    };
    let mut model = Act::new(&ActConfig::new(f), &device)?;
    let x: Tensor<4> = Tensor::ones([1, 3, h, w], &device);
    let input = ActInput {
        state: Some(Tensor::zeros([1, 14], &device)),
        env_state: None,
        images: vec![x.clone()],
        action: None,
        action_is_pad: None,
    };
    let median = |f: &mut dyn FnMut()| {
        f();
        let mut t: Vec<f64> = (0..7)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        t.sort_by(f64::total_cmp);
        t[3]
    };
    let sync = |t: Tensor<3>| {
        let _ = t.into_data();
    };
    let bb = median(&mut || {
        let _ = model
            .backbone
            .as_ref()
            .map(|b| b.forward(x.clone()).into_data());
    });
    let full = median(&mut || {
        sync(
            model
                .forward(&input, false, None)
                .map(|o| o.actions)
                .unwrap_or_else(|_| Tensor::zeros([1, 1, 1], &device)),
        )
    });
    model.fold_batch_norm();
    let bb_f = median(&mut || {
        let _ = model
            .backbone
            .as_ref()
            .map(|b| b.forward(x.clone()).into_data());
    });
    let full_f = median(&mut || {
        sync(
            model
                .forward(&input, false, None)
                .map(|o| o.actions)
                .unwrap_or_else(|_| Tensor::zeros([1, 1, 1], &device)),
        )
    });
    model.prepare_inference()?;
    let bb_cpu = median(&mut || {
        let _ = model
            .cpu_trunk
            .as_ref()
            .map(|t| t.forward(x.clone(), &device).map(|(f, _)| f.into_data()));
    });
    let full_cpu = median(&mut || {
        sync(
            model
                .forward(&input, false, None)
                .map(|o| o.actions)
                .unwrap_or_else(|_| Tensor::zeros([1, 1, 1], &device)),
        )
    });
    println!(
        "{h}x{w}: backbone {bb:.1} ms, whole network {full:.1} ms; batch norm folded: backbone {bb_f:.1} ms, whole {full_f:.1} ms; prepared (own CPU trunk, with the projection): trunk {bb_cpu:.1} ms, whole {full_cpu:.1} ms (medians of 7)"
    );
    Ok(())
}
