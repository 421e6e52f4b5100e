//! Policy rollouts in the simulator: seeded episodes through act-infer's runtime (the action queue,
//! or temporal ensembling), success = maximum reward 4 (gym-aloha ends the episode there), the rate
//! of reaching each reward stage, returns, videos of the first episodes and a summary PNG.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use act_data::video::{Codec, encode_frames};
use act_infer::checkpoint::CameraShapes;
use act_infer::policy::Image as PolicyImage;
use act_infer::{Controller, Execution, Observation};
use plotters::prelude::*;
use serde::Serialize;

use crate::interval::{BoundaryJumps, JERKY_RATIO, wilson_ci95};

use crate::EvalError;
use crate::sim::{Mode, Obs, Quality, Reset, Sim, Task};

#[derive(Debug, Clone)]
pub struct RolloutConfig {
    pub task: Task,
    pub episodes: usize,
    /// Episode k uses seed + k.
    pub seed: u64,
    /// Temporal ensembling coefficient (one step per prediction); the action queue when None.
    pub ensemble: Option<f64>,
    /// Actions executed from each chunk with the queue (the checkpoint's n_action_steps when None).
    pub n_action_steps: Option<usize>,
    /// The ACT guide's blended re-query loop: (query_freq, temperature).
    pub blend: Option<(usize, f64)>,
    /// Steps per episode (LeRobot's ALOHA evaluation runs 400).
    pub max_steps: usize,
    /// Videos of the first `videos` episodes, from `video_camera` at `video_size`.
    pub videos: usize,
    pub video_camera: String,
    pub video_size: (usize, usize),
    pub quality: Quality,
    pub out: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub max_reward: f64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub success: bool,
    pub steps: usize,
    /// FNV-1a of the executed actions' f32 bits, in order: two runs that executed the same
    /// actions (in process, or through `act-infer serve`) have the same fingerprint.
    pub action_fingerprint: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct RolloutReport {
    pub success_rate: f64,
    /// The Wilson score interval of `success_rate` at 95%, `[lo, hi]`.
    pub success_ci95: [f64; 2],
    /// The share of episodes whose maximum reward reached 1, 2, 3, 4.
    pub stage_rates: [f64; 4],
    /// Each stage rate's Wilson interval at 95%.
    pub stage_ci95: [[f64; 2]; 4],
    /// The mean action change where a new chunk began over the mean elsewhere (null with
    /// temporal ensembling, which begins one every step). Above 3, execution is jerky at chunk
    /// boundaries.
    pub chunk_boundary_ratio: Option<f64>,
    /// What the run found wrong, in the ACT guide's terms (also logged).
    pub warnings: Vec<String>,
    pub mean_return: f64,
    pub episodes: Vec<EpisodeResult>,
    pub task: Task,
    pub ensemble: Option<f64>,
    pub n_action_steps: usize,
    /// How chunks became actions (the queue, ensembling, the guide's blend).
    pub execution: String,
    /// The policy server, when the policy ran behind one.
    pub server: Option<String>,
    /// Median time of one `select_action` call, ms.
    pub policy_step_median_ms: f64,
    pub videos: Vec<PathBuf>,
}

fn observation(cameras: &CameraShapes, o: &Obs) -> Observation {
    let mut images = BTreeMap::new();
    for (key, _) in cameras {
        let cam = key.strip_prefix("observation.images.").unwrap_or(key);
        if let Some(img) = o.images.get(cam) {
            images.insert(
                key.clone(),
                PolicyImage::rgb8(img.height, img.width, img.rgb.clone()),
            );
        }
    }
    Observation {
        state: Some(o.qpos.iter().map(|&x| x as f32).collect()),
        env_state: Some(o.env_state.iter().map(|&x| x as f32).collect()),
        images,
    }
}

/// The simulator cameras a policy reads, and the one size they share.
fn policy_cameras(cams: &CameraShapes) -> Result<(Vec<String>, (usize, usize)), EvalError> {
    let mut names = Vec::new();
    let mut size = None;
    for (key, [_, h, w]) in cams {
        let cam = key.strip_prefix("observation.images.").ok_or_else(|| {
            EvalError::Invalid(format!(
                "camera `{key}` is not an observation.images.<cam> key"
            ))
        })?;
        names.push(cam.to_string());
        if *size.get_or_insert((*h, *w)) != (*h, *w) {
            return Err(EvalError::Invalid(
                "the policy's cameras have different sizes; the simulator renders one size a request".into(),
            ));
        }
    }
    Ok((names, size.unwrap_or((480, 640))))
}

/// The execution a rollout config asks for, given the checkpoint's n_action_steps.
pub fn execution(cfg: &RolloutConfig, default_n_action_steps: usize) -> Execution {
    match (cfg.ensemble, cfg.blend) {
        (Some(coeff), _) => Execution::Ensemble { coeff },
        (None, Some((query_freq, temperature))) => Execution::Blend {
            query_freq,
            temperature,
        },
        (None, None) => Execution::Queue {
            n_action_steps: cfg.n_action_steps.unwrap_or(default_n_action_steps),
        },
    }
}

/// Runs the episodes with `policy` as configured by its caller (the execution set on the
/// in-process policy or on the remote client; [`execution`] reads it from the config).
pub fn rollout(
    sim: &mut Sim,
    policy: &mut dyn Controller,
    cfg: &RolloutConfig,
    server: Option<String>,
    progress: Option<&indicatif::ProgressBar>,
) -> Result<RolloutReport, EvalError> {
    let cams = policy.cameras().clone();
    let (cameras, size) = policy_cameras(&cams)?;
    let dim = cfg.task.env_state_dim();
    if let Some(d) = policy.env_state_dim().filter(|d| *d != dim) {
        return Err(EvalError::Invalid(format!(
            "the policy reads a {d}-D environment state; {} gives {dim}",
            cfg.task.name()
        )));
    }
    std::fs::create_dir_all(&cfg.out).map_err(|e| EvalError::io(&cfg.out, e))?;
    let mut results = Vec::new();
    let mut step_ms = Vec::new();
    let mut videos = Vec::new();
    // Where chunks begin: every `period` steps from the episode's start.
    let period = match policy.execution() {
        Execution::Queue { n_action_steps } => Some(n_action_steps.max(1)),
        Execution::Blend { query_freq, .. } => Some(query_freq.max(1)),
        Execution::Ensemble { .. } => None,
    };
    let mut jumps = BoundaryJumps::default();
    // The deployment checks of the rendered frames (an in-process policy: a server checks its
    // own), and what the run found wrong.
    let mut camera_check = policy.camera_check();
    let mut warnings = Vec::new();
    for k in 0..cfg.episodes {
        let seed = cfg.seed + k as u64;
        let record_video = k < cfg.videos;
        let mut obs = sim.reset(&Reset {
            task: cfg.task,
            seed,
            mode: Mode::Joint,
            cameras: cameras.clone(),
            size,
            quality: cfg.quality,
        })?;
        policy.reset()?;
        let mut fingerprint = Fnv::new();
        let mut frames = Vec::new();
        let video_cam = vec![cfg.video_camera.clone()];
        let grab = |sim: &mut Sim, frames: &mut Vec<u8>| -> Result<(), EvalError> {
            let imgs = sim.render(&video_cam, cfg.video_size)?;
            if let Some(i) = imgs.get(&cfg.video_camera) {
                frames.extend_from_slice(&i.rgb);
            }
            Ok(())
        };
        if record_video {
            grab(sim, &mut frames)?;
        }
        let (mut max_reward, mut ret, mut steps) = (0f64, 0f64, 0);
        let mut prev: Option<Vec<f32>> = None;
        for t_step in 0..cfg.max_steps {
            let t = Instant::now();
            let o = observation(&cams, &obs);
            for w in camera_check
                .as_mut()
                .map(|c| c.observe(&o))
                .unwrap_or_default()
            {
                tracing::warn!("{w}");
                warnings.push(w);
            }
            let a = policy.select_action(&o)?;
            step_ms.push(t.elapsed().as_secs_f64() * 1e3);
            fingerprint.add(&a);
            if let (Some(p), Some(period)) = (&prev, period) {
                jumps.add(p, &a, t_step % period == 0);
            }
            prev = Some(a.clone());
            let a: Vec<f64> = a.iter().map(|&x| x as f64).collect();
            obs = sim.step(&a)?;
            steps += 1;
            if record_video {
                grab(sim, &mut frames)?;
            }
            ret += obs.reward;
            max_reward = max_reward.max(obs.reward);
            if obs.reward >= 4.0 {
                break;
            }
        }
        if record_video {
            let p = cfg
                .out
                .join(format!("videos/episode_{k:03}_seed{seed}.mp4"));
            encode_frames(
                &p,
                &frames,
                cfg.video_size.0,
                cfg.video_size.1,
                50.0,
                Codec::H264,
            )?;
            videos.push(p);
        }
        results.push(EpisodeResult {
            seed,
            max_reward,
            ret,
            success: max_reward >= 4.0,
            steps,
            action_fingerprint: fingerprint.hex(),
        });
        if let Some(b) = progress {
            b.inc(1);
            let s = results.iter().filter(|r| r.success).count();
            b.set_message(format!("{s}/{} successes", results.len()));
        }
    }
    let n = results.len().max(1) as f64;
    let mut stage_rates = [0.0; 4];
    for (i, r) in stage_rates.iter_mut().enumerate() {
        *r = results
            .iter()
            .filter(|e| e.max_reward >= (i + 1) as f64)
            .count() as f64
            / n;
    }
    step_ms.sort_by(f64::total_cmp);
    let execution = policy.execution();
    let ci = |rate: f64| {
        wilson_ci95(
            (rate * results.len() as f64).round() as usize,
            results.len(),
        )
    };
    let chunk_boundary_ratio = jumps.ratio();
    if let Some(r) = chunk_boundary_ratio.filter(|r| *r > JERKY_RATIO) {
        let w = format!(
            "execution is jerky at chunk boundaries: the actions change {r:.1} times as much where a new chunk begins as between (above {JERKY_RATIO}); execute with temporal ensembling (--ensemble 0.01) or re-query more often (--query-freq)"
        );
        tracing::warn!("{w}");
        warnings.push(w);
    }
    let report = RolloutReport {
        success_rate: stage_rates[3],
        success_ci95: ci(stage_rates[3]),
        stage_ci95: stage_rates.map(ci),
        chunk_boundary_ratio,
        warnings,
        stage_rates,
        mean_return: results.iter().map(|r| r.ret).sum::<f64>() / n,
        episodes: results,
        task: cfg.task,
        ensemble: match execution {
            Execution::Ensemble { coeff } => Some(coeff),
            _ => None,
        },
        n_action_steps: match execution {
            Execution::Queue { n_action_steps } => n_action_steps,
            _ => 1,
        },
        execution: execution.describe(),
        server,
        policy_step_median_ms: step_ms.get(step_ms.len() / 2).copied().unwrap_or(0.0),
        videos,
    };
    let json =
        serde_json::to_string_pretty(&report).map_err(|e| EvalError::Invalid(e.to_string()))?;
    let p = cfg.out.join("eval.json");
    act_data::error::write_atomic(&p, json.as_bytes())?;
    plot_summary(&report, &cfg.out.join("summary.png"))?;
    Ok(report)
}

/// FNV-1a, 64 bits, over f32 bit patterns.
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }

    fn add(&mut self, v: &[f32]) {
        for x in v {
            for b in x.to_bits().to_le_bytes() {
                self.0 = (self.0 ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
    }

    fn hex(&self) -> String {
        format!("{:016x}", self.0)
    }
}

/// Stage rates as bars, and each episode's maximum reward.
pub fn plot_summary(r: &RolloutReport, out: &Path) -> Result<(), EvalError> {
    act_data::plot::draw_png(out, |png| draw_summary(r, out, png))
}

/// [`plot_summary`] onto `png` (`out` names the plot in errors).
fn draw_summary(
    r: &RolloutReport,
    out: &Path,
    png: &mut act_data::plot::Png,
) -> Result<(), EvalError> {
    let err =
        |e: &dyn std::fmt::Display| EvalError::Invalid(format!("{}: plot: {e}", out.display()));
    let root = png.area((1000, 420));
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mode = &r.execution;
    // The headline spans the figure: in the left panel's caption it was cut at both ends.
    let root = root
        .titled(
            &format!(
                "{}: success {:.0}% (95% CI {:.0}-{:.0}%) of {} episodes ({mode})",
                r.task.name(),
                r.success_rate * 100.0,
                r.success_ci95[0] * 100.0,
                r.success_ci95[1] * 100.0,
                r.episodes.len(),
            ),
            ("sans-serif", 18),
        )
        .map_err(|e| err(&e))?;
    let (left, right) = root.split_horizontally(400);
    let mut c = ChartBuilder::on(&left)
        .caption("share of episodes per reward stage", ("sans-serif", 16))
        .margin(12)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(0.5..4.5, 0.0..1.0)
        .map_err(|e| err(&e))?;
    c.configure_mesh()
        .x_desc("reward stage reached")
        .y_desc("share of episodes")
        .draw()
        .map_err(|e| err(&e))?;
    c.draw_series(r.stage_rates.iter().enumerate().map(|(i, v)| {
        let x = i as f64 + 1.0;
        Rectangle::new(
            [(x - 0.35, 0.0), (x + 0.35, *v)],
            RGBColor(31, 119, 180).filled(),
        )
    }))
    .map_err(|e| err(&e))?;
    // Each stage's 95% interval as an error bar.
    c.draw_series(r.stage_ci95.iter().enumerate().flat_map(|(i, [lo, hi])| {
        let x = i as f64 + 1.0;
        [
            PathElement::new(vec![(x, *lo), (x, *hi)], BLACK.stroke_width(2)),
            PathElement::new(vec![(x - 0.1, *lo), (x + 0.1, *lo)], BLACK.stroke_width(2)),
            PathElement::new(vec![(x - 0.1, *hi), (x + 0.1, *hi)], BLACK.stroke_width(2)),
        ]
    }))
    .map_err(|e| err(&e))?;
    let n = r.episodes.len().max(1);
    let mut c2 = ChartBuilder::on(&right)
        .caption(
            format!(
                "max reward per episode (mean return {:.1}{})",
                r.mean_return,
                r.chunk_boundary_ratio
                    .map(|b| format!(", chunk boundary ratio {b:.2}"))
                    .unwrap_or_default()
            ),
            ("sans-serif", 16),
        )
        .margin(12)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(0.0..n as f64, -0.2..4.2)
        .map_err(|e| err(&e))?;
    c2.configure_mesh()
        .x_desc("episode")
        .y_desc("max reward")
        .draw()
        .map_err(|e| err(&e))?;
    c2.draw_series(r.episodes.iter().enumerate().map(|(i, e)| {
        let color = if e.success {
            RGBColor(44, 160, 44)
        } else {
            RGBColor(214, 39, 40)
        };
        Circle::new((i as f64 + 0.5, e.max_reward), 4, color.filled())
    }))
    .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The summary figure is written at its size, headline included, for a report of 50
    /// episodes (the plot is the thing tested; the rates are made up).
    #[test]
    fn summary_plot_is_written() {
        let episodes: Vec<EpisodeResult> = (0..50)
            .map(|i| EpisodeResult {
                seed: 1000 + i,
                max_reward: (i % 5) as f64,
                ret: (i % 5) as f64 * 25.0,
                success: i % 5 == 4,
                steps: 400,
                action_fingerprint: String::new(),
            })
            .collect();
        let report = RolloutReport {
            success_rate: 0.2,
            success_ci95: wilson_ci95(10, 50),
            stage_rates: [0.8, 0.6, 0.4, 0.2],
            stage_ci95: [40, 30, 20, 10].map(|k| wilson_ci95(k, 50)),
            chunk_boundary_ratio: Some(1.5),
            warnings: Vec::new(),
            mean_return: 50.0,
            episodes,
            task: crate::sim::Task::TransferCube,
            ensemble: None,
            n_action_steps: 100,
            execution: "action queue, 100 steps a chunk".into(),
            server: None,
            policy_step_median_ms: 1.0,
            videos: Vec::new(),
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("summary.png");
        plot_summary(&report, &p).unwrap();
        let png = std::fs::read(&p).unwrap();
        // PNG signature, then the IHDR chunk's width and height.
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        assert_eq!((be(&png[16..20]), be(&png[20..24])), (1000, 420));
    }
}
