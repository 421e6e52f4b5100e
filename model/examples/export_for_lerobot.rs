//! Writes a randomly initialized act-rs ACT (one 64x64 camera + joint state, small dims) in
//! LeRobot's names, with an input batch and the actions act-rs predicts for it, so
//! tests/interop/check_saved_model.py can load it into LeRobot's ACTPolicy and compare.
//!
//!     cargo run -p act-model --example export_for_lerobot -- /tmp/act-export

use std::collections::HashMap;
use std::path::PathBuf;

use act_model::{Act, ActConfig, ActFeatures, ActInput};
use burn::tensor::{Device, Distribution, Tensor};
use safetensors::tensor::TensorView;

fn main() -> anyhow::Result<()> {
    let out = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "/tmp/act-export".into()),
    );
    std::fs::create_dir_all(&out)?;
    let device = Device::flex();
    let features = ActFeatures {
        state_dim: Some(4),
        env_state_dim: None,
        cameras: vec!["observation.images.top".into()],
        action_dim: 4,
    };
    let mut cfg = ActConfig::new(features);
    (
        cfg.chunk_size,
        cfg.n_action_steps,
        cfg.dim_model,
        cfg.n_heads,
        cfg.dim_feedforward,
    ) = (6, 6, 16, 2, 32);
    (
        cfg.n_encoder_layers,
        cfg.n_vae_encoder_layers,
        cfg.latent_dim,
        cfg.dropout,
    ) = (2, 2, 4, 0.0);
    let model = Act::new(&cfg, &device)?;
    model.save_lerobot(&out.join("model.safetensors"))?;
    std::fs::write(out.join("config.json"), serde_json::to_string_pretty(&cfg)?)?;
    let state: Tensor<2> = Tensor::random([2, 4], Distribution::Normal(0.0, 1.0), &device);
    let image: Tensor<4> = Tensor::random([2, 3, 64, 64], Distribution::Normal(0.0, 1.0), &device);
    let input = ActInput {
        state: Some(state.clone()),
        env_state: None,
        images: vec![image.clone()],
        action: None,
        action_is_pad: None,
    };
    let actions = model.forward(&input, false, None)?.actions;
    let blob = |t: Vec<f32>| t.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let tensors = [
        (
            "observation.state",
            vec![2, 4],
            blob(state.into_data().try_into_vec::<f32>()?),
        ),
        (
            "observation.images.top",
            vec![2, 3, 64, 64],
            blob(image.into_data().try_into_vec::<f32>()?),
        ),
        (
            "actions",
            vec![2, 6, 4],
            blob(actions.into_data().try_into_vec::<f32>()?),
        ),
    ];
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(k, s, b)| {
            Ok((
                k.to_string(),
                TensorView::new(safetensors::Dtype::F32, s.clone(), b)?,
            ))
        })
        .collect::<anyhow::Result<_>>()?;
    std::fs::write(
        out.join("io.safetensors"),
        safetensors::serialize(views, None::<HashMap<String, String>>)?,
    )?;
    println!("wrote {}", out.display());
    Ok(())
}
