//! act-model: the ACT network (Action Chunking with Transformers) in burn 0.22, matching LeRobot's
//! `modeling_act.py` layer for layer and name for name.
//!
//! - [`config::ActConfig`]: LeRobot's config fields and defaults.
//! - [`backbone`]: ResNet-18 to layer4 with frozen batch norm; [`cpu_trunk`]: the same for
//!   inference on our own NHWC convolution ([`winograd`] for the 3x3 stride-1 ones).
//! - [`position`]: the VAE encoder's sinusoid table and the 2-D sine embedding.
//! - [`transformer`]: DETR-style encoder/decoder layers (position into queries and keys only);
//!   [`cpu_linear`]: their linear layers for inference on the CPU.
//! - [`cvae`]: the CVAE encoder (training only).
//! - For training on the CPU, burn backend extensions with their own backward: [`cpu_conv`],
//!   the backbone's convolutions and their gradients (im2col + gemm, Winograd for 3x3 stride 1);
//!   the transformer's [`linear`] layers, [`attention`] core and [`layer_norm`]s; [`dropout`],
//!   masks hashed from a counter in parallel and applied as they are hashed.
//! - [`act::Act`]: the whole network; [`loss::act_loss`]: masked L1 + KL.
//! - [`normalize`]: LeRobot's feature normalization, for training and the runtime alike.
//! - [`weights`]: `model.safetensors` in LeRobot's names, both ways.

pub mod act;
pub mod attention;
pub mod backbone;
pub mod config;
pub mod cpu_conv;
pub mod cpu_linear;
pub mod cpu_trunk;
pub mod cvae;
pub mod dropout;
pub mod layer_norm;
pub mod linear;
pub mod loss;
pub mod normalize;
pub mod position;
pub mod transformer;
pub mod weights;
pub mod winograd;

pub use act::{Act, ActInput, ActOutput};
pub use config::{ActConfig, ActFeatures, Activation, Preset};

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("config: {0}")]
    Config(String),
    #[error("input: {0}")]
    Input(String),
    #[error("weights: {0}")]
    Weights(String),
}

/// The process's peak resident set (VmHWM), in MB.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(|l| l.to_string())
        })
        .and_then(|l| {
            l.split_whitespace()
                .nth(1)
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// The compute device by name: `cpu` (burn Flex) or `wgpu` (when built with the `wgpu` feature).
/// Every binary's `--device` goes through here.
pub fn device(name: &str) -> Result<burn::tensor::Device, ModelError> {
    match name {
        "cpu" => Ok(burn::tensor::Device::flex()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(burn::tensor::Device::wgpu(
            burn::tensor::DeviceKind::DefaultDevice,
        )),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => Err(ModelError::Config(
            "this binary was built without the `wgpu` feature (cargo build --features wgpu)".into(),
        )),
        other => Err(ModelError::Config(format!(
            "device `{other}`: expected cpu or wgpu"
        ))),
    }
}

/// Runs `f` on a worker thread of rayon's pool (the global one, or the current one), the caller
/// waiting once for the whole of it.
///
/// Called from outside the pool, every parallel op (burn-flex's, the gemm crate's, ours) is
/// injected into the pool and its caller parked on a latch until a worker has finished it: a
/// sleep and a wake-up per op, hundreds per training step. From a worker the op's jobs go on that
/// worker's own queue and it works on them itself.
pub fn on_rayon_worker<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    rayon::join(f, || ()).0
}

#[cfg(test)]
mod tests {
    #[test]
    fn on_rayon_worker_runs_on_a_pool_thread_and_returns() {
        assert_eq!(rayon::current_thread_index(), None);
        let (index, sum) = super::on_rayon_worker(|| {
            use rayon::prelude::*;
            let sum: u64 = (0..1000u64).into_par_iter().sum();
            (rayon::current_thread_index(), sum)
        });
        assert!(index.is_some());
        assert_eq!(sum, 499_500);
        // Already on a worker: runs in place.
        let nested = super::on_rayon_worker(|| {
            let outer = rayon::current_thread_index();
            (outer, super::on_rayon_worker(rayon::current_thread_index))
        });
        assert_eq!(nested.0, nested.1);
    }
}
