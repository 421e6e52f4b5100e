//! `act-infer bench`: latency of one chunk prediction and of `select_action` per control tick, in
//! both execution modes, with first-call time and peak RSS. Benchmarks print medians; tests never
//! time anything. A chunk is timed until its actions are read back to the host, so on a GPU the
//! time is the device's work done, not queued.

use std::collections::BTreeMap;
use std::time::Instant;

use act_model::cpu::profile::{self, Profile};
use serde::Serialize;

use crate::InferError;
use crate::checkpoint::CameraShapes;
use crate::policy::{Image, Observation, Policy};

#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    pub median_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// The control rate this sustains: the worst tick must fit its period (`1000 / max_ms`).
    pub hz: f64,
}

/// The `p` quantile of ascending `sorted` (nearest rank), `sorted` not empty.
pub(crate) fn quantile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

impl Latency {
    fn from(mut ms: Vec<f64>) -> Self {
        ms.sort_by(f64::total_cmp);
        let q = |p: f64| quantile(&ms, p);
        Self {
            median_ms: q(0.5),
            p90_ms: q(0.9),
            p99_ms: q(0.99),
            max_ms: q(1.0),
            hz: 1000.0 / q(1.0),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub chunk: Latency,
    pub select_ensemble: Latency,
    pub select_queue: Latency,
    pub first_call_ms: f64,
    pub peak_rss_mb: f64,
    pub device: String,
    /// On wgpu: the adapter (name, graphics API, driver) and whether kernels are fused.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adapter: Option<act_model::runtime::Adapter>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<bool>,
    pub threads: usize,
    pub iters: usize,
    pub config: String,
    /// The instruction set the CPU kernels ran (`ACT_RS_MAX_ISA` caps it).
    pub isa: String,
    /// With `--profile`: the mean chunk by op group (CPU only), from a second series of chunks.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub profile: Option<Profile>,
}

pub use act_model::runtime::peak_rss_mb;

/// A fixed pseudo-random observation of the policy's shapes.
pub fn observation(policy: &Policy) -> Observation {
    let f = &policy.config.features;
    observation_of(f.state_dim, f.env_state_dim, policy.cameras(), None)
}

/// The same for given shapes, with the camera frames at `frame_size` (HxW) when given, else at
/// the cameras' own size.
pub fn observation_of(
    state_dim: Option<usize>,
    env_state_dim: Option<usize>,
    cameras: &CameraShapes,
    frame_size: Option<(usize, usize)>,
) -> Observation {
    let vec = |n: usize, k: usize| {
        (0..n)
            .map(|i| ((i * 31 + k) % 17) as f32 / 17.0 - 0.5)
            .collect()
    };
    let images: BTreeMap<String, Image> = cameras
        .iter()
        .map(|(k, [_, h, w])| {
            let (h, w) = frame_size.unwrap_or((*h, *w));
            let rgb = (0..h * w * 3).map(|i| ((i * 7) % 251) as u8).collect();
            (k.clone(), Image::rgb8(h, w, rgb))
        })
        .collect();
    Observation {
        state: state_dim.map(|n| vec(n, 1)),
        env_state: env_state_dim.map(|n| vec(n, 2)),
        images,
    }
}

/// Times `iters` chunks and control ticks of `policy`; with `profile` (CPU only), then `iters`
/// chunks more with the op-group timers on.
pub fn run(
    policy: &mut Policy,
    iters: usize,
    device: String,
    threads: usize,
    config: String,
    profile: bool,
) -> Result<BenchReport, InferError> {
    let obs = observation(policy);
    let t = Instant::now();
    policy.predict_chunk(&obs)?;
    let first_call_ms = t.elapsed().as_secs_f64() * 1e3;
    let time = |f: &mut dyn FnMut() -> Result<(), InferError>| -> Result<f64, InferError> {
        let t = Instant::now();
        f()?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    let mut chunk = Vec::with_capacity(iters);
    for _ in 0..iters {
        chunk.push(time(&mut || policy.predict_chunk(&obs).map(|_| ()))?);
    }
    let n_steps = policy.config.n_action_steps.max(1);
    policy.set_temporal_ensemble(Some(0.01));
    let mut ens = Vec::with_capacity(iters);
    for _ in 0..iters {
        ens.push(time(&mut || policy.select_action(&obs).map(|_| ()))?);
    }
    policy.set_temporal_ensemble(None);
    policy.set_n_action_steps(n_steps)?;
    // The queue predicts once every n_action_steps ticks: time enough ticks for `iters` predictions.
    let mut queue = Vec::with_capacity(iters * n_steps);
    for _ in 0..iters * n_steps {
        queue.push(time(&mut || policy.select_action(&obs).map(|_| ()))?);
    }
    // On a GPU the kernels timed here do not run: the caller refuses `profile` there.
    let profile = if profile {
        Some(profile_chunks(policy, &obs, iters)?)
    } else {
        None
    };
    Ok(BenchReport {
        profile,
        isa: act_model::cpu::isa::isa().name().to_string(),
        chunk: Latency::from(chunk),
        select_ensemble: Latency::from(ens),
        select_queue: Latency::from(queue),
        first_call_ms,
        peak_rss_mb: peak_rss_mb(),
        adapter: (device == "wgpu")
            .then(act_model::runtime::default_wgpu_adapter)
            .flatten(),
        fusion: (device == "wgpu").then(act_model::runtime::fusion),
        device,
        threads,
        iters,
        config,
    })
}

/// The mean of `iters` chunks by op group, the timers on.
fn profile_chunks(
    policy: &mut Policy,
    obs: &Observation,
    iters: usize,
) -> Result<Profile, InferError> {
    let peak = profile::peak_gflops(
        act_model::cpu::isa::isa(),
        rayon::current_num_threads(),
        300,
    );
    profile::set_enabled(true);
    let before = profile::snapshot();
    let t = Instant::now();
    let result = (0..iters).try_for_each(|_| policy.predict_chunk(obs).map(|_| ()));
    let ms = t.elapsed().as_secs_f64() * 1e3 / iters as f64;
    profile::set_enabled(false);
    result?;
    let groups = profile::snapshot().since(&before).per(iters);
    Ok(Profile::new(
        &groups,
        &profile::Snapshot::default(),
        [ms, 0.0, 0.0],
        peak,
    ))
}

impl BenchReport {
    /// The human-readable report.
    pub fn summary(&self) -> String {
        let mut s = format!(
            "{}: {} threads, {}, {} iterations\nfirst call        {:8.1} ms\n",
            self.config, self.threads, self.isa, self.iters, self.first_call_ms
        );
        for (n, l) in [
            ("chunk", &self.chunk),
            ("select (ensemble)", &self.select_ensemble),
            ("select (queue)", &self.select_queue),
        ] {
            s += &format!(
                "{n:<18}median {:8.2} ms  p90 {:8.2}  p99 {:8.2}  max {:8.2}  -> sustains {:7.1} Hz\n",
                l.median_ms, l.p90_ms, l.p99_ms, l.max_ms, l.hz
            );
        }
        s += &format!("peak RSS          {:8.0} MB\n", self.peak_rss_mb);
        if let Some(a) = &self.adapter {
            s += &format!("adapter           {}\n", a.summary(self.fusion));
        }
        if let Some(p) = &self.profile {
            s += &p.table();
        }
        s
    }
}
