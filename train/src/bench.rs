//! `act-train bench`: the time of one training step (forward with the VAE, masked L1 + KL loss,
//! backward, global-norm clip, AdamW) at a given batch size, on random inputs, with peak RSS; the
//! same step tests/interop/bench_lerobot_train.py times in PyTorch LeRobot.

use std::time::Instant;

use act_model::loss::act_loss;
use act_model::{Act, ActConfig, ActInput};
use burn::optim::GradientsParams;
use burn::tensor::{Bool, Device, Distribution, Tensor};
use serde::Serialize;

use act_model::cpu::profile::{self, Profile, Snapshot};

use crate::TrainError;
use crate::optim::{AdamW, AdamWConfig, GroupLr, clip_coefficient, global_grad_norm};

#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    pub config: String,
    pub batch_size: usize,
    pub steps: usize,
    pub threads: usize,
    pub first_step_ms: f64,
    pub step_median_ms: f64,
    pub step_min_ms: f64,
    pub step_p90_ms: f64,
    pub samples_per_s: f64,
    /// Medians of the step's phases: forward with the loss, backward, clipping with the update
    /// (the CPU runs eagerly, so each phase is done when its call returns; on a GPU the device is
    /// synchronized at each phase's end, so a phase is timed when its work is done, not queued).
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub optimizer_ms: f64,
    pub peak_rss_mb: f64,
    pub device: String,
    /// The instruction set the CPU kernels ran (`ACT_RS_MAX_ISA` caps it).
    pub isa: String,
    /// With `--profile`: the mean step by op group (CPU only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub profile: Option<Profile>,
    /// On wgpu: the adapter (name, graphics API, driver) and whether kernels are fused.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adapter: Option<act_model::runtime::Adapter>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<bool>,
}

fn random_input(c: &ActConfig, cams: &[(String, [usize; 3])], b: usize, d: &Device) -> ActInput {
    let f = &c.features;
    let n = |shape: [usize; 2]| Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), d);
    // The last fifth of every chunk padded, as near an episode's end.
    let pad: Vec<bool> = (0..b * c.chunk_size)
        .map(|i| i % c.chunk_size >= c.chunk_size * 4 / 5)
        .collect();
    ActInput {
        state: f.state_dim.map(|s| n([b, s])),
        env_state: f.env_state_dim.map(|e| n([b, e])),
        images: cams
            .iter()
            .map(|(_, [ch, h, w])| {
                Tensor::random([b, *ch, *h, *w], Distribution::Normal(0.0, 1.0), d)
            })
            .collect(),
        action: Some(Tensor::random(
            [b, c.chunk_size, f.action_dim],
            Distribution::Normal(0.0, 1.0),
            d,
        )),
        action_is_pad: Some(Tensor::<2, Bool>::from_data(
            burn::tensor::TensorData::new(pad, [b, c.chunk_size]),
            d,
        )),
    }
}

/// What to time: `steps` training steps (after one untimed first step) of `config` at
/// `batch_size`.
pub struct BenchSpec<'a> {
    pub config: &'a ActConfig,
    pub cameras: &'a [(String, [usize; 3])],
    pub name: &'a str,
    pub batch_size: usize,
    pub steps: usize,
    /// Also time the op groups ([`act_model::cpu::profile`]; CPU only).
    pub profile: bool,
}

/// Times the steps of `spec` on `device`.
pub fn run(spec: &BenchSpec, device: &Device) -> Result<TrainBench, TrainError> {
    // As in training: the step's parallel ops start from a pool worker.
    act_model::runtime::on_rayon_worker(|| run_on_worker(spec, device))
}

fn run_on_worker(spec: &BenchSpec, device: &Device) -> Result<TrainBench, TrainError> {
    let &BenchSpec {
        config,
        cameras,
        name,
        batch_size,
        steps,
        profile: profiled,
    } = spec;
    let ad = device.clone().autodiff();
    let on_cpu = device.clone().inner() == Device::flex();
    if profiled && !on_cpu {
        return Err(TrainError::Invalid(
            "--profile times the CPU kernels: use --device cpu".into(),
        ));
    }
    // Measured before the steps, while the cores are otherwise idle.
    let peak = profiled
        .then(|| {
            profile::peak_gflops(
                act_model::cpu::isa::isa(),
                rayon::current_num_threads(),
                300,
            )
        })
        .flatten();
    profile::set_enabled(profiled);
    let mut groups = [Snapshot::default(); 2];
    let sync = || -> Result<(), TrainError> {
        if !on_cpu {
            ad.sync()
                .map_err(|e| TrainError::Device(format!("in a training step: {e:?}")))?;
        }
        Ok(())
    };
    ad.seed(0);
    let mut model = Act::new(config, &ad)?;
    let mut optim = AdamW::new(AdamWConfig {
        betas: [0.9, 0.999],
        eps: 1e-8,
        weight_decay: 1e-4,
    });
    let lr = GroupLr {
        lr: 1e-5,
        lr_backbone: 1e-5,
    };
    let mut times = Vec::with_capacity(steps + 1);
    let mut phases = [(); 3].map(|_| Vec::with_capacity(steps + 1));
    for _ in 0..=steps {
        let input = random_input(config, cameras, batch_size, &ad);
        sync()?;
        let snap0 = profile::snapshot();
        let t = Instant::now();
        let out = model.forward(&input, true, None)?;
        let (Some(target), Some(pad)) = (input.action.clone(), input.action_is_pad.clone()) else {
            return Err(TrainError::Invalid("bench input without actions".into()));
        };
        let loss = act_loss(
            target,
            out.actions,
            pad,
            out.latent.as_ref(),
            config.kl_weight,
        );
        sync()?;
        let forward_end = t.elapsed();
        let snap1 = profile::snapshot();
        let mut grads = GradientsParams::from_grads(loss.loss.backward(), &model);
        sync()?;
        let backward_end = t.elapsed();
        let snap2 = profile::snapshot();
        // The first step's (untimed) groups are left out, as its time is.
        if !times.is_empty() {
            groups[0] = groups[0].plus(&snap1.since(&snap0));
            groups[1] = groups[1].plus(&snap2.since(&snap1));
        }
        let norm = global_grad_norm(&model, &mut grads)?;
        model = optim.step(lr, model, grads, clip_coefficient(norm, 10.0));
        // The step is done when the weights are.
        sync()?;
        let end = t.elapsed();
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        times.push(ms(end));
        phases[0].push(ms(forward_end));
        phases[1].push(ms(backward_end - forward_end));
        phases[2].push(ms(end - backward_end));
    }
    profile::set_enabled(false);
    for v in &mut phases {
        v.remove(0);
    }
    let profile = profiled.then(|| {
        let means = phases
            .each_ref()
            .map(|v| v.iter().sum::<f64>() / v.len() as f64);
        Profile::new(&groups[0].per(steps), &groups[1].per(steps), means, peak)
    });
    let [forward_ms, backward_ms, optimizer_ms] = phases.map(|mut v| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    });
    let first = times.remove(0);
    times.sort_by(f64::total_cmp);
    let q = |p: f64| times[((times.len() - 1) as f64 * p).round() as usize];
    let median = q(0.5);
    Ok(TrainBench {
        config: name.to_string(),
        batch_size,
        steps,
        threads: rayon::current_num_threads(),
        first_step_ms: first,
        step_median_ms: median,
        step_min_ms: q(0.0),
        step_p90_ms: q(0.9),
        samples_per_s: batch_size as f64 * 1e3 / median,
        forward_ms,
        backward_ms,
        optimizer_ms,
        peak_rss_mb: act_model::runtime::peak_rss_mb(),
        device: format!("{device:?}"),
        isa: act_model::cpu::isa::isa().name().to_string(),
        profile,
        adapter: (!on_cpu)
            .then(act_model::runtime::default_wgpu_adapter)
            .flatten(),
        fusion: (!on_cpu).then(act_model::runtime::fusion),
    })
}

impl TrainBench {
    /// The human-readable report: the step's times, the adapter on a GPU, the profile's table.
    pub fn summary(&self) -> String {
        let mut s = format!(
            "{}: batch {}, {} threads, {}: training step median {:.0} ms (min {:.0}, p90 {:.0}; forward {:.0}, backward {:.0}, optimizer {:.0}), first {:.0} ms, {:.1} samples/s, peak RSS {:.0} MB\n",
            self.config,
            self.batch_size,
            self.threads,
            self.isa,
            self.step_median_ms,
            self.step_min_ms,
            self.step_p90_ms,
            self.forward_ms,
            self.backward_ms,
            self.optimizer_ms,
            self.first_step_ms,
            self.samples_per_s,
            self.peak_rss_mb
        );
        if let Some(a) = &self.adapter {
            s += &format!("  on {}\n", a.summary(self.fusion));
        }
        if let Some(p) = &self.profile {
            s += &p.table();
        }
        s
    }
}
