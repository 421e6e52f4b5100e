//! The process around the network: the compute device by name, running on rayon's pool, and
//! the peak memory the benchmarks report.

use crate::ModelError;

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
        #[cfg(feature = "wgpu-backend")]
        "wgpu" => Ok(burn::tensor::Device::wgpu(
            burn::tensor::DeviceKind::DefaultDevice,
        )),
        #[cfg(not(feature = "wgpu-backend"))]
        "wgpu" => Err(ModelError::Config(
            "this binary was built without the `wgpu` feature (cargo build --features wgpu)".into(),
        )),
        other => Err(ModelError::Config(format!(
            "device `{other}`: expected cpu or wgpu"
        ))),
    }
}

/// One graphics adapter wgpu finds on this machine.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Adapter {
    pub name: String,
    /// The graphics API: Vulkan, Metal, Dx12, Gl.
    pub backend: String,
    /// DiscreteGpu, IntegratedGpu, VirtualGpu, Cpu (a software rasterizer such as lavapipe).
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
}

impl Adapter {
    /// `NAME (API, DRIVER), fusion on|off`: how the benches name the device they ran on.
    pub fn summary(&self, fusion: Option<bool>) -> String {
        let fusion = if fusion == Some(true) { "on" } else { "off" };
        format!(
            "{} ({}, {}), fusion {fusion}",
            self.name, self.backend, self.driver
        )
    }
}

/// The adapters wgpu finds, on every graphics API it was built with. burn's default wgpu device
/// takes the first API that has a real GPU (else the first with a software one), and there the
/// first adapter of the kind asked for. Empty without the `wgpu` feature.
pub fn wgpu_adapters() -> Vec<Adapter> {
    #[cfg(feature = "wgpu-backend")]
    {
        let backends = wgpu::Backends::all();
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        futures_lite::future::block_on(instance.enumerate_adapters(backends))
            .iter()
            .map(|a| {
                let i = a.get_info();
                Adapter {
                    name: i.name,
                    backend: format!("{:?}", i.backend),
                    device_type: format!("{:?}", i.device_type),
                    driver: i.driver,
                    driver_info: i.driver_info,
                }
            })
            .collect()
    }
    #[cfg(not(feature = "wgpu-backend"))]
    Vec::new()
}

/// The adapter burn's default wgpu device comes up on, by the rule [`wgpu_adapters`] gives.
pub fn default_wgpu_adapter() -> Option<Adapter> {
    let all = wgpu_adapters();
    all.iter()
        .find(|a| a.device_type != "Cpu")
        .or_else(|| all.first())
        .cloned()
}

/// Whether the wgpu backend fuses kernels: built with `fusion`, and not turned off at run time by
/// burn's configuration. `BURN_FUSION_MAX_EXPLORATIONS=0` (or `max_explorations = 0` in a
/// `burn.toml`) caps burn's fusion search at none, so every op runs as its own kernel, as in a
/// build without `fusion`.
pub fn fusion() -> bool {
    cfg!(feature = "fusion")
        && burn::runtime_config().fusion().beam_search.max_explorations != Some(0)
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
