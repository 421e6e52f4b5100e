//! The wgpu backend (Mesa's software Vulkan where there is no GPU) against the CPU backend:
//! a LeRobot checkpoint's rollout, and a two-camera network's actions, within 1e-3.
//! Runs with `cargo test -p act-infer --features wgpu --test integration wgpu::` (fusion on), and
//! with `BURN_FUSION_MAX_EXPLORATIONS=0` set, fusion off.
#![cfg(feature = "wgpu-backend")]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_infer::{Observation, Policy};
use act_model::weights::read_safetensors_f32;
use act_model::{Act, ActConfig, ActFeatures, ActInput};
use burn::tensor::{Device, DeviceKind, Distribution, Tensor};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn wgpu() -> Device {
    Device::wgpu(DeviceKind::DefaultDevice)
}

fn values(t: Tensor<3>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

#[test]
fn checkpoint_rollout_matches_lerobot_on_wgpu() {
    let dir = fixtures().join("policy_state");
    let f = read_safetensors_f32(&dir.join("rollout.safetensors")).unwrap();
    let mut p = Policy::load(&dir, &wgpu()).unwrap();
    let (shape, want) = &f["queue.actions"];
    let mut worst = 0f32;
    for t in 0..shape[0] {
        let obs = Observation {
            state: Some(f[&format!("obs.{t}.observation.state")].1.clone()),
            env_state: Some(
                f[&format!("obs.{t}.observation.environment_state")]
                    .1
                    .clone(),
            ),
            images: BTreeMap::new(),
        };
        let a = p.select_action(&obs).unwrap();
        worst = a
            .iter()
            .zip(&want[t * shape[1]..(t + 1) * shape[1]])
            .map(|(x, y)| (x - y).abs())
            .fold(worst, f32::max);
    }
    assert!(
        worst <= 1e-3,
        "wgpu rollout differs from LeRobot by {worst}"
    );
}

#[test]
fn vision_network_matches_the_cpu_backend() {
    let tmp = tempfile::tempdir().unwrap();
    let cpu = Device::flex();
    let f = ActFeatures {
        state_dim: Some(14),
        env_state_dim: None,
        cameras: vec![
            "observation.images.top".into(),
            "observation.images.wrist".into(),
        ],
        action_dim: 14,
    };
    let mut cfg = ActConfig::new(f);
    cfg.chunk_size = 10;
    cfg.n_action_steps = 10;
    cfg.dim_model = 64;
    cfg.dim_feedforward = 128;
    cfg.n_encoder_layers = 2;
    let model = Act::new(&cfg, &cpu).unwrap();
    let path = tmp.path().join("model.safetensors");
    model.save_lerobot(&path).unwrap();
    let mut gpu_model = Act::new(&cfg, &wgpu()).unwrap();
    gpu_model.load_lerobot(&path).unwrap();
    let state: Tensor<2> = Tensor::random([2, 14], Distribution::Normal(0.0, 1.0), &cpu);
    let imgs: Vec<Tensor<4>> = (0..2)
        .map(|_| Tensor::random([2, 3, 64, 80], Distribution::Normal(0.0, 1.0), &cpu))
        .collect();
    let to = |t: Tensor<2>, d: &Device| Tensor::<2>::from_data(t.into_data(), d);
    let to4 = |t: &Tensor<4>, d: &Device| Tensor::<4>::from_data(t.clone().into_data(), d);
    let input = |d: &Device| ActInput {
        state: Some(to(state.clone(), d)),
        env_state: None,
        images: imgs.iter().map(|i| to4(i, d)).collect(),
        action: None,
        action_is_pad: None,
    };
    let a = values(model.forward(&input(&cpu), false, None).unwrap().actions);
    let g = values(
        gpu_model
            .forward(&input(&wgpu()), false, None)
            .unwrap()
            .actions,
    );
    let worst = a
        .iter()
        .zip(&g)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(worst <= 1e-3, "wgpu differs from Flex by {worst}");
}
