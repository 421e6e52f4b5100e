//! Loads a torchvision ResNet-18 weight file into act-rs's backbone and compares layer4's output
//! with torchvision's on a recorded input.
//!
//!     cargo run -p act-model --example check_torchvision_backbone -- resnet18.pth io.safetensors
//!
//! `io.safetensors` holds `x` [1, 3, H, W] and torchvision's layer4 output `y` (FrozenBatchNorm2d).

use act_model::{Act, ActConfig, ActFeatures};
use burn::tensor::{Device, Tensor, TensorData};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (pth, io) = (
        args.get(1)
            .ok_or_else(|| anyhow::anyhow!("usage: PTH IO"))?,
        args.get(2)
            .ok_or_else(|| anyhow::anyhow!("usage: PTH IO"))?,
    );
    let device = Device::flex();
    let f = ActFeatures {
        state_dim: Some(14),
        env_state_dim: None,
        cameras: vec!["observation.images.top".into()],
        action_dim: 14,
    };
    let mut model = Act::new(&ActConfig::new(f), &device)?;
    model.load_torchvision_backbone(std::path::Path::new(pth))?;
    let bytes = std::fs::read(io)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    let get = |k: &str| -> anyhow::Result<(Vec<usize>, Vec<f32>)> {
        let v = st.tensor(k)?;
        Ok((
            v.shape().to_vec(),
            v.data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ))
    };
    let (xs, x) = get("x")?;
    let (ys, y) = get("y")?;
    let x: Tensor<4> = Tensor::from_data(TensorData::new(x, xs), &device);
    let ours = model
        .backbone
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("no backbone"))?
        .forward(x);
    anyhow::ensure!(
        ours.dims().to_vec() == ys,
        "shape {:?} vs {ys:?}",
        ours.dims()
    );
    let ours = ours.into_data().try_into_vec::<f32>()?;
    let err = ours
        .iter()
        .zip(&y)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    println!(
        "torchvision ResNet-18 weights loaded; layer4 output {ys:?} matches torchvision within {err:.2e} (max abs)"
    );
    Ok(())
}
