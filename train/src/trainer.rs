//! The training loop: batches from act-data's loader, the ACT forward pass and loss, torch's AdamW
//! with the global-norm clip, metrics, validation, checkpoints, resume.
//!
//! Exact resume rests on three things: the data order of step `s` is a function of (seed, epoch,
//! batch) ([`act_data::batch::epoch_order`]); the backend RNG (dropout, the VAE's noise) is reseeded
//! from (seed, step) before every step; and the optimizer state is saved under parameter paths.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use act_data::LeRobotDataset;
use act_data::batch::{BatchLoader, EpochIter, LoaderConfig};
use act_data::cache::FrameCache;
use act_data::chunk::ChunkConfig;
use act_data::sample::{FrameSource, NoFrames};
use act_model::loss::act_loss;
use act_model::{Act, ActConfig};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::TrainError;
use crate::checkpoint::{self, CheckpointParts, RNG_SCHEME, TrainingState};
use crate::config::{DeviceKind, TrainConfig};
use crate::inputs::PolicyFeatures;
use crate::metrics::{self, MetricsLog, Record};
use crate::optim::{AdamW, AdamWConfig, clip_coefficient, global_grad_norm};
use crate::schedule;

#[derive(Debug, Default, Clone)]
pub struct RunOptions {
    /// A checkpoint to continue from (its directory, or a run directory).
    pub resume: Option<PathBuf>,
    /// Set (e.g. by Ctrl-C) to stop after the current step with a checkpoint.
    pub stop: Option<Arc<AtomicBool>>,
    /// Show the progress bar (stderr).
    pub progress: bool,
    /// Write the gradients of this step (1 = the first), before clipping, under LeRobot's
    /// parameter names to `grads-step-N.safetensors` in the run directory: for comparing devices
    /// or builds.
    pub dump_grads: Option<u64>,
    /// Stop after this step (with a checkpoint), as if the run were interrupted there: the
    /// schedule still spans `training.steps`, so a run trained in segments (`--until`, then
    /// `--resume`) is the uninterrupted run.
    pub until: Option<u64>,
}

#[derive(Debug, Clone)]
pub struct Outcome {
    pub run_dir: PathBuf,
    pub last_checkpoint: PathBuf,
    pub steps_done: u64,
    /// `training.steps`: more than `steps_done` when the run stopped early (`until`, Ctrl-C).
    pub steps_total: u64,
    /// The mean training loss over the last logged interval.
    pub last_loss: f64,
    pub interrupted: bool,
}

/// Warns once when the KL (LeRobot's `kld_loss`, nats) has stayed outside the guide's band for a
/// tenth of the run (at least 100 steps) after the warmup: the doctor's `kl`, seen while there
/// is still time to change kl_weight.
#[derive(Default)]
struct KlWatch {
    outside_since: Option<u64>,
    warned: bool,
}

impl KlWatch {
    fn observe(&mut self, step: u64, kl: f64, warmup: u64, steps: u64) {
        let [lo, hi] = crate::doctor::KL_BAND;
        if self.warned || step <= warmup {
            return;
        }
        if (lo..=hi).contains(&kl) {
            self.outside_since = None;
            return;
        }
        let since = *self.outside_since.get_or_insert(step);
        if step - since >= (steps / 10).max(100) {
            tracing::warn!("{}", crate::doctor::kl_drift_message(kl, since, step));
            self.warned = true;
        }
    }
}

/// The run's device: Flex on the CPU, or wgpu when built with the `wgpu` feature.
pub fn device(kind: DeviceKind) -> Result<Device, TrainError> {
    Ok(act_model::runtime::device(match kind {
        DeviceKind::Cpu => "cpu",
        DeviceKind::Wgpu => "wgpu",
    })?)
}

/// Reads every float parameter once, so that lazily initialized ones take their values now.
struct Materialize;

impl ModuleVisitor for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// Mixed into the seed of validation passes, so they draw other noise than training steps.
const VAL_SEED: u64 = 0x0056_414C;

/// splitmix64: well-spread per-step seeds from (seed, step).
pub fn step_seed(seed: u64, step: u64) -> u64 {
    let mut z =
        (seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Episodes for training and validation: `val_fraction` of them (at least one when the fraction
/// is above zero and there are two or more), drawn with the seed.
pub fn split_episodes(n: usize, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut ids: Vec<usize> = (0..n).collect();
    let k = if val_fraction > 0.0 && n > 1 {
        ((n as f64 * val_fraction).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    ids.shuffle(&mut rng);
    let mut val = ids[..k].to_vec();
    let mut train = ids[k..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
}

fn frames_of(ds: &LeRobotDataset, episodes: &[usize]) -> Vec<usize> {
    episodes
        .iter()
        .flat_map(|&e| {
            let ep = &ds.episodes[e];
            ep.dataset_from_index..ep.dataset_to_index
        })
        .collect()
}

/// Running sums over one logging interval.
#[derive(Default)]
struct Interval {
    steps: u64,
    loss: f64,
    l1: f64,
    kld: f64,
    grad_norm: f64,
    wait_s: f64,
    started: Option<Instant>,
}

struct Run {
    cfg: TrainConfig,
    act_cfg: ActConfig,
    features: PolicyFeatures,
    device: Device,
    train: BatchLoader,
    val: Option<BatchLoader>,
    state: TrainingState,
    ckpt_root: PathBuf,
}

/// Trains as `cfg` says (or continues the checkpoint in `opts.resume`, whose own configuration
/// `cfg` must be).
pub fn train(cfg: &TrainConfig, opts: &RunOptions) -> Result<Outcome, TrainError> {
    if cfg.device.threads > 0 {
        // Flex runs on rayon's global pool; this only fails when the pool already exists.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.device.threads)
            .build_global();
    }
    // The step's hundreds of parallel ops start from a pool worker, not from this thread.
    act_model::runtime::on_rayon_worker(|| train_on_worker(cfg, opts))
}

fn train_on_worker(cfg: &TrainConfig, opts: &RunOptions) -> Result<Outcome, TrainError> {
    let t = &cfg.training;
    let run_dir = cfg.output.dir.clone();
    let ckpt_root = run_dir.join("checkpoints");
    let resume = opts
        .resume
        .as_deref()
        .map(checkpoint::resolve)
        .transpose()?;
    if resume.is_none() && ckpt_root.join("last").exists() {
        return Err(TrainError::Invalid(format!(
            "{}: holds a run already; continue it with --resume {} or choose another output.dir",
            run_dir.display(),
            run_dir.display()
        )));
    }
    std::fs::create_dir_all(&run_dir).map_err(|e| TrainError::io(&run_dir, e))?;

    let ds = Arc::new(LeRobotDataset::open(&cfg.dataset.path)?);
    let norm_map = cfg.normalization_mapping().map_err(TrainError::Invalid)?;
    let features = PolicyFeatures::from_dataset(&ds, &cfg.dataset, &norm_map)?;
    let act_cfg = cfg
        .act_config(features.act.clone())
        .map_err(TrainError::Invalid)?;
    let (train_eps, val_eps) = split_episodes(ds.episodes.len(), cfg.dataset.val_fraction, t.seed);
    let frames: Arc<dyn FrameSource + Send> = if features.cameras.is_empty() {
        Arc::new(NoFrames)
    } else {
        let root = cfg
            .dataset
            .cache_dir
            .clone()
            .unwrap_or_else(act_data::cache::default_root);
        let keys: Vec<String> = features.cameras.iter().map(|(k, _)| k.clone()).collect();
        let size = cfg.dataset.image_size.map(|[h, w]| (h, w));
        Arc::new(FrameCache::open_or_build(&ds, &root, &keys, size)?)
    };
    let chunk = ChunkConfig {
        chunk_size: act_cfg.chunk_size,
        n_obs_steps: 1,
    };
    let train_idx = frames_of(&ds, &train_eps);
    if train_idx.len() < t.batch_size {
        return Err(TrainError::Invalid(format!(
            "{}: {} training frames, fewer than one batch of {}",
            ds.root.display(),
            train_idx.len(),
            t.batch_size
        )));
    }
    let loader_cfg = LoaderConfig {
        batch_size: t.batch_size,
        shuffle: true,
        seed: t.seed,
        num_workers: t.num_workers.max(1),
        prefetch: 2,
        drop_last: true,
    };
    let train = BatchLoader::new(ds.clone(), frames.clone(), train_idx, chunk, loader_cfg)?;
    let val = if val_eps.is_empty() {
        None
    } else {
        let c = LoaderConfig {
            shuffle: false,
            drop_last: false,
            ..loader_cfg
        };
        Some(BatchLoader::new(
            ds.clone(),
            frames,
            frames_of(&ds, &val_eps),
            chunk,
            c,
        )?)
    };
    let state = TrainingState {
        step: 0,
        seed: t.seed,
        train_episodes: train_eps,
        batches_per_epoch: train.batches_per_epoch(),
        rng: RNG_SCHEME.into(),
    };
    let run = Run {
        cfg: cfg.clone(),
        act_cfg,
        features,
        device: device(cfg.device.kind)?,
        train,
        val,
        state,
        ckpt_root,
    };
    run.go(resume.as_deref(), opts)
}

impl Run {
    fn go(mut self, resume: Option<&Path>, opts: &RunOptions) -> Result<Outcome, TrainError> {
        let t = self.cfg.training.clone();
        let ad = self.device.clone().autodiff();
        // The initial weights and every step's VAE noise come from the CPU's seeded generator
        // and move to the device, as PyTorch initializes on the CPU: one seed is one run on
        // every device. (The data order is the loader's seeded ChaCha stream on any device.)
        let cpu = Device::flex().autodiff();
        let on_cpu = self.device == Device::flex();
        cpu.seed(t.seed);
        let mut optim = AdamW::new(AdamWConfig {
            betas: t.betas,
            eps: t.eps,
            weight_decay: t.weight_decay,
        });
        let mut model = match resume {
            Some(ckpt) => {
                let saved = checkpoint::read_state(ckpt)?;
                if saved.train_episodes != self.state.train_episodes
                    || saved.batches_per_epoch != self.state.batches_per_epoch
                    || saved.seed != self.state.seed
                {
                    return Err(TrainError::State(format!(
                        "{}: the checkpoint was trained on episodes {:?} ({} batches an epoch, seed {}); this configuration gives {:?} ({}, seed {}): the data order would not continue",
                        ckpt.display(),
                        saved.train_episodes,
                        saved.batches_per_epoch,
                        saved.seed,
                        self.state.train_episodes,
                        self.state.batches_per_epoch,
                        self.state.seed
                    )));
                }
                let mut m = Act::new(&self.act_cfg, &ad)?;
                m.load_lerobot(&ckpt.join("model.safetensors"))?;
                optim.load(
                    &ckpt.join("training_state/optimizer.safetensors"),
                    saved.step,
                    &m,
                    &self.device,
                )?;
                self.state.step = saved.step;
                tracing::info!("resuming {} at step {}", ckpt.display(), saved.step);
                m
            }
            None => {
                let pretrained = self
                    .cfg
                    .pretrained_backbone()
                    .map_err(TrainError::Invalid)?;
                let m = Act::with_pretrained_backbone(&self.act_cfg, &cpu, pretrained.as_deref())?;
                // burn draws a parameter's initial values on its first use, on the device it is
                // on by then: draw them all now, on the CPU, in the module's order.
                m.visit(&mut Materialize);
                if on_cpu { m } else { m.fork(&ad) }
            }
        };
        let run_dir = self.cfg.output.dir.clone();
        let metrics_path = run_dir.join("metrics.jsonl");
        let mut log = MetricsLog::open(&metrics_path, resume.map(|_| self.state.step))?;
        act_data::error::write_atomic(
            &run_dir.join("train_config.toml"),
            self.cfg.to_toml()?.as_bytes(),
        )?;

        let bar = opts.progress.then(|| {
            let b = act_data::progress::bar(t.steps, "steps", "training");
            b.set_position(self.state.step);
            b.reset_eta();
            b
        });
        let bpe = self.state.batches_per_epoch as u64;
        let mut epoch_iter: Option<(u64, EpochIter)> = None;
        let mut iv = Interval::default();
        let mut last_ckpt: Option<PathBuf> = resume.map(Path::to_path_buf);
        let mut last_loss = f64::NAN;
        let mut kl_watch = KlWatch::default();
        let mut interrupted = false;
        let batch_size = t.batch_size as f64;
        let end = opts.until.map_or(t.steps, |u| u.min(t.steps));
        while self.state.step < end {
            let step = self.state.step;
            let epoch = step / bpe;
            iv.started.get_or_insert_with(Instant::now);
            let wait = Instant::now();
            if epoch_iter.as_ref().is_none_or(|(e, _)| *e != epoch) {
                epoch_iter = Some((epoch, self.train.epoch(epoch, (step % bpe) as usize)));
            }
            let batch = epoch_iter
                .as_mut()
                .and_then(|(_, it)| it.next())
                .ok_or_else(|| {
                    TrainError::Invalid(format!("epoch {epoch} ran out of batches"))
                })??;
            iv.wait_s += wait.elapsed().as_secs_f64();

            let seed = step_seed(t.seed, step);
            // On the CPU, the dropout masks follow from the same generator; burn's dropout on
            // another device draws from that device's, seeded alike.
            cpu.seed(seed);
            if !on_cpu {
                ad.seed(seed);
            }
            let input = self.features.to_input(batch, &ad)?;
            let (target, pad) = match (&input.action, &input.action_is_pad) {
                (Some(a), Some(p)) => (a.clone(), p.clone()),
                _ => return Err(TrainError::Invalid("the batch has no action chunk".into())),
            };
            let noise = self.latent_noise(target.dims()[0], &cpu, &ad);
            let out = model.forward(&input, true, noise)?;
            let loss = act_loss(
                target,
                out.actions,
                pad,
                out.latent.as_ref(),
                self.act_cfg.kl_weight,
            );
            let values = scalars(&loss)?;
            let (lv, l1, kld) = (values[0], values[1], values.get(2).copied());
            if !lv.is_finite() {
                return Err(TrainError::NonFinite {
                    step: step + 1,
                    value: lv,
                    last_checkpoint: last_ckpt,
                });
            }
            let mut grads = GradientsParams::from_grads(loss.loss.backward(), &model);
            if opts.dump_grads == Some(step + 1) {
                self.dump_grads(&model, &grads, step + 1)?;
            }
            let norm = global_grad_norm(&model, &mut grads)?;
            if !norm.is_finite() {
                return Err(TrainError::NonFinite {
                    step: step + 1,
                    value: norm,
                    last_checkpoint: last_ckpt,
                });
            }
            let lr = schedule::rates(&t, step);
            model = optim.step(lr, model, grads, clip_coefficient(norm, t.grad_clip_norm));
            self.state.step += 1;
            let done = self.state.step;
            iv.steps += 1;
            iv.loss += lv;
            iv.l1 += l1;
            iv.kld += kld.unwrap_or(0.0);
            iv.grad_norm += norm;
            if let Some(b) = &bar {
                b.set_position(done);
                b.set_message(format!("loss {lv:.4}"));
            }
            if done.is_multiple_of(t.log_freq) || done == end {
                let secs = iv.started.map_or(0.0, |s| s.elapsed().as_secs_f64());
                let n = iv.steps as f64;
                last_loss = iv.loss / n;
                if kld.is_some() {
                    kl_watch.observe(done, iv.kld / n, t.warmup_steps, t.steps);
                }
                log.write(&Record {
                    step: done,
                    split: "train".into(),
                    loss: last_loss,
                    l1: iv.l1 / n,
                    kld: kld.map(|_| iv.kld / n),
                    grad_norm: Some(iv.grad_norm / n),
                    lr: Some(lr.lr),
                    lr_backbone: Some(lr.lr_backbone),
                    samples_per_s: Some(n * batch_size / secs.max(1e-9)),
                    data_wait: Some(iv.wait_s / secs.max(1e-9)),
                    epoch: Some(epoch),
                })?;
                iv = Interval::default();
            }
            let val_due = t.val_freq > 0 && (done.is_multiple_of(t.val_freq) || done == t.steps);
            if val_due && let Some(r) = self.validate(&model, done)? {
                if let Some(b) = &bar {
                    b.println(format!("step {done}: val loss {:.4}", r.loss));
                }
                log.write(&r)?;
            }
            let stop = opts.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst));
            let periodic = t.save_freq > 0 && done.is_multiple_of(t.save_freq);
            if periodic || stop || done == end {
                let dir = self.save(&model, &optim)?;
                if let Some(b) = &bar {
                    b.println(format!("step {done}: checkpoint {}", dir.display()));
                }
                last_ckpt = Some(dir);
            }
            if stop {
                interrupted = true;
                break;
            }
        }
        if let Some(b) = bar {
            b.finish_and_clear();
        }
        let last_checkpoint = match last_ckpt {
            Some(p) => p,
            // Asked for no more steps than the checkpoint had: it is the last one.
            None => self.save(&model, &optim)?,
        };
        let records = metrics::read(&metrics_path)?;
        if !records.is_empty() {
            metrics::plot_loss(
                &records,
                &run_dir.join("loss.png"),
                &format!("ACT training: {}", self.cfg.dataset.path.display()),
            )?;
        }
        Ok(Outcome {
            run_dir,
            last_checkpoint,
            steps_done: self.state.step,
            steps_total: t.steps,
            last_loss,
            interrupted,
        })
    }

    fn save(&self, model: &Act, optim: &AdamW) -> Result<PathBuf, TrainError> {
        let valid = model.valid();
        let dir = checkpoint::save(
            &self.ckpt_root,
            &CheckpointParts {
                model: &valid,
                config: &self.act_cfg,
                features: &self.features,
                train: &self.cfg,
                optim,
                state: &self.state,
            },
        )?;
        checkpoint::prune(&self.ckpt_root, self.cfg.output.keep_checkpoints)?;
        Ok(dir)
    }

    /// The VAE's `[batch, latent_dim]` standard normal noise, drawn on the CPU (`cpu`, seeded
    /// by the caller) and moved to `device`; `None` without a VAE.
    fn latent_noise(&self, batch: usize, cpu: &Device, device: &Device) -> Option<Tensor<2>> {
        self.act_cfg.use_vae.then(|| {
            let eps = Tensor::random(
                [batch, self.act_cfg.latent_dim],
                Distribution::Normal(0.0, 1.0),
                cpu,
            );
            if cpu.clone().inner() == device.clone().inner() {
                eps
            } else {
                eps.to_device(device)
            }
        })
    }

    /// Writes `grads` under LeRobot's parameter names (the buffers, which have none, as zeros).
    fn dump_grads(
        &self,
        model: &Act,
        grads: &GradientsParams,
        step: u64,
    ) -> Result<(), TrainError> {
        struct ToGrads<'a>(&'a GradientsParams);
        impl ModuleMapper for ToGrads<'_> {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let g = self
                    .0
                    .get::<D>(p.id)
                    .unwrap_or_else(|| p.val().zeros_like());
                Param::initialized(p.id, g.to_device(&Device::flex()))
            }
        }
        let g = model.valid().map(&mut ToGrads(grads));
        let path = self
            .cfg
            .output
            .dir
            .join(format!("grads-step-{step}.safetensors"));
        act_model::weights::write_safetensors_f32(&path, &g.lerobot_state_dict(), None)?;
        Ok(())
    }

    /// The loss on held-out episodes, as the original ACT validates: the VAE encoder on, dropout
    /// off, the latent noise seeded.
    fn validate(&self, model: &Act, step: u64) -> Result<Option<Record>, TrainError> {
        let Some(val) = &self.val else {
            return Ok(None);
        };
        let model = model.valid();
        let (mut n, mut loss, mut l1, mut kld) = (0usize, 0.0, 0.0, 0.0);
        for (i, batch) in val
            .epoch(0, 0)
            .take(self.cfg.training.val_batches.max(1))
            .enumerate()
        {
            let cpu = Device::flex();
            cpu.seed(step_seed(self.cfg.training.seed ^ VAL_SEED, i as u64));
            let input = self.features.to_input(batch?, &self.device)?;
            let (Some(target), Some(pad)) = (input.action.clone(), input.action_is_pad.clone())
            else {
                continue;
            };
            let noise = self.latent_noise(target.dims()[0], &cpu, &self.device);
            let out = model.forward(&input, true, noise)?;
            let l = act_loss(
                target,
                out.actions,
                pad,
                out.latent.as_ref(),
                self.act_cfg.kl_weight,
            );
            let v = scalars(&l)?;
            loss += v[0];
            l1 += v[1];
            kld += v.get(2).copied().unwrap_or(0.0);
            n += 1;
        }
        if n == 0 {
            return Ok(None);
        }
        let k = n as f64;
        Ok(Some(Record {
            step,
            split: "val".into(),
            loss: loss / k,
            l1: l1 / k,
            kld: self.act_cfg.use_vae.then_some(kld / k),
            grad_norm: None,
            lr: None,
            lr_backbone: None,
            samples_per_s: None,
            data_wait: None,
            epoch: None,
        }))
    }
}

/// [loss, l1, kld?] read back in one transfer; an error when the device failed computing them.
fn scalars(l: &act_model::loss::ActLoss) -> Result<Vec<f64>, TrainError> {
    let mut parts = vec![l.loss.clone(), l.l1.clone()];
    if let Some(k) = &l.kld {
        parts.push(k.clone());
    }
    let data = Tensor::cat(parts, 0)
        .try_into_data()
        .map_err(|e| TrainError::Device(format!("reading the loss: {e:?}")))?;
    data.convert::<f64>()
        .try_to_vec::<f64>()
        .map_err(|e| TrainError::Device(format!("reading the loss: {e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_split_is_seeded_disjoint_and_complete() {
        let (t, v) = split_episodes(10, 0.2, 1000);
        assert_eq!((t.len(), v.len()), (8, 2));
        let mut all: Vec<usize> = t.iter().chain(&v).copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
        assert_eq!(split_episodes(10, 0.2, 1000), (t, v));
        assert_ne!(
            split_episodes(10, 0.2, 1).1,
            split_episodes(10, 0.2, 1000).1
        );
        // At least one held out when asked for any; never all of them.
        assert_eq!(split_episodes(3, 0.01, 0).1.len(), 1);
        assert_eq!(split_episodes(2, 0.9, 0).0.len(), 1);
        assert_eq!(split_episodes(5, 0.0, 0).1.len(), 0);
    }

    #[test]
    fn step_seeds_differ_by_step_and_seed() {
        let s: std::collections::BTreeSet<u64> = (0..1000).map(|i| step_seed(1000, i)).collect();
        assert_eq!(s.len(), 1000);
        assert_ne!(step_seed(1, 5), step_seed(2, 5));
    }
}

#[cfg(test)]
mod kl_watch_tests {
    use super::KlWatch;

    /// Outside the band for a tenth of the run after warmup: one warning; back inside resets the
    /// count; the warmup is not judged.
    #[test]
    fn the_kl_warning_waits_for_a_tenth_of_the_run() {
        let mut w = KlWatch::default();
        for step in (10..=100).step_by(10) {
            w.observe(step, 0.01, 100, 2000);
        }
        assert_eq!(w.outside_since, None, "the warmup is not judged");
        for step in (110..=250).step_by(10) {
            w.observe(step, 0.01, 100, 2000);
        }
        assert!(!w.warned, "140 steps of 2000 is under a tenth");
        w.observe(260, 1.0, 100, 2000);
        assert_eq!(w.outside_since, None);
        for step in (270..=470).step_by(10) {
            w.observe(step, 9.0, 100, 2000);
        }
        assert!(w.warned && w.outside_since == Some(270));
    }
}
