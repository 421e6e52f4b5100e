//! Times one 3x3 stride-1 convolution at each of ResNet-18's stage shapes for a 480x640 image
//! (64 channels at 120x160 down to 512 at 15x20), by Winograd F(2x2, 3x3) and F(4x4, 3x3)
//! ([`act_model::cpu::winograd`], what the CPU trunk picks between), beside burn Flex's conv2d on the
//! same weights: best of 15, all cores.
//!
//!     cargo run -p act-model --example time_conv3x3

use std::time::Instant;

use act_model::cpu::winograd::{Conv, Tile, Weights};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2dConfig;
use burn::tensor::{Device, Tensor, TensorData};

fn best_ms(mut f: impl FnMut()) -> f64 {
    f();
    (0..15)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::MAX, f64::min)
}

fn main() -> anyhow::Result<()> {
    let device = Device::flex();
    for (c, h, w) in [(64, 120, 160), (128, 60, 80), (256, 30, 40), (512, 15, 20)] {
        let conv = Conv2dConfig::new([c, c], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let weight = conv
            .weight
            .val()
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let bias = vec![0.1f32; c];
        let x: Vec<f32> = (0..h * w * c).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut out = vec![0f32; h * w * c];
        let mut times = Vec::new();
        for tile in [Tile::F2, Tile::F4] {
            let u = Weights::new(&weight, c, c, tile);
            let run = Conv {
                images: 1,
                h,
                w,
                cin: c,
                cout: c,
                weights: &u,
                bias: &bias,
                relu: true,
            };
            times.push(best_ms(|| run.run(&x, Some(&x), &mut out)));
        }
        let xb = Tensor::<4>::from_data(TensorData::new(x.clone(), [1, h, w, c]), &device)
            .permute([0, 3, 1, 2]);
        let burn_ms = best_ms(|| {
            let _ = conv.forward(xb.clone()).into_data();
        });
        println!(
            "{c} channels at {h}x{w}: F(2x2,3x3) {:.2} ms, F(4x4,3x3) {:.2} ms, burn Flex conv2d {burn_ms:.2} ms",
            times[0], times[1]
        );
    }
    Ok(())
}
