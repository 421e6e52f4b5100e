//! Scripted demonstrations into a LeRobot v3.0 dataset, the way the original ACT records them
//! (record_sim_episodes.py): the scripted end-effector policy runs in the mocap env; its joint
//! trajectory, with each gripper joint replaced by the normalized gripper command, is replayed as
//! joint actions in the joint-control env from the same object pose; that replay is what is
//! recorded. An episode succeeds when the replay reaches reward 4.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_data::aloha::{ALOHA_FPS, ALOHA_MOTORS};
use act_data::writer::{DatasetWriter, EpisodeData, WriterConfig};
use act_data::{Dtype, Feature};
use serde::Serialize;

use crate::EvalError;
use crate::scripted::{EPISODE_LEN, Plan, normalize_gripper_position};
use crate::sim::{Mode, Quality, Reset, Sim, Task};

pub const STATE: &str = "observation.state";
pub const ENV_STATE: &str = "observation.environment_state";
pub const ACTION: &str = "action";

#[derive(Debug, Clone)]
pub struct RecordConfig {
    pub task: Task,
    /// Episodes to keep.
    pub episodes: usize,
    /// The first seed; attempt k uses seed + k.
    pub seed: u64,
    /// At most this many attempts (failed demonstrations are retried with the next seed).
    pub max_attempts: usize,
    pub keep_failed: bool,
    /// Cameras to record (`top`, ...), at `size`.
    pub cameras: Vec<String>,
    pub size: (usize, usize),
    pub quality: Quality,
    pub out: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub seed: u64,
    pub max_reward: f64,
    pub success: bool,
    pub kept: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordReport {
    pub attempted: usize,
    pub succeeded: usize,
    pub kept: usize,
    pub dataset: PathBuf,
    pub task: Task,
    pub render_quality: Quality,
    pub episodes: Vec<EpisodeResult>,
}

/// One demonstration: the replayed episode and its best reward.
pub struct Demo {
    pub data: EpisodeData,
    pub max_reward: f64,
}

fn f32s(v: &[f64]) -> impl Iterator<Item = f32> + '_ {
    v.iter().map(|&x| x as f32)
}

/// Runs the scripted policy for `seed` and replays it; returns the recorded replay.
pub fn demonstrate(sim: &mut Sim, cfg: &RecordConfig, seed: u64) -> Result<Demo, EvalError> {
    let ee = Reset {
        task: cfg.task,
        seed,
        mode: Mode::EndEffector,
        cameras: vec![],
        size: cfg.size,
        quality: cfg.quality,
    };
    let first = sim.reset(&ee)?;
    let plan = Plan::new(cfg.task, &first).ok_or_else(|| {
        EvalError::Sim("the end-effector env's first observation lacks mocap poses".into())
    })?;
    // The joint trajectory: qpos at every step (reset included), grippers set to their command.
    let mut joints: Vec<Vec<f64>> = Vec::with_capacity(EPISODE_LEN + 1);
    let to_joint = |o: &crate::sim::Obs| -> Result<Vec<f64>, EvalError> {
        let ctrl = o
            .gripper_ctrl
            .as_ref()
            .ok_or_else(|| EvalError::Sim("no gripper_ctrl in the end-effector env".into()))?;
        let mut q = o.qpos.clone();
        if q.len() != 14 || ctrl.len() != 4 {
            return Err(EvalError::Protocol(format!(
                "qpos has {} values, gripper_ctrl {}",
                q.len(),
                ctrl.len()
            )));
        }
        q[6] = normalize_gripper_position(ctrl[0]);
        q[13] = normalize_gripper_position(ctrl[2]);
        Ok(q)
    };
    joints.push(to_joint(&first)?);
    for t in 0..EPISODE_LEN {
        let o = sim.step(&plan.action(t))?;
        joints.push(to_joint(&o)?);
    }
    let joint = Reset {
        mode: Mode::Joint,
        cameras: cfg.cameras.clone(),
        ..ee
    };
    let mut obs = sim.reset(&joint)?;
    let n = EPISODE_LEN;
    let mut state = Vec::with_capacity(n * 14);
    let mut env = Vec::with_capacity(n * cfg.task.env_state_dim());
    let mut action = Vec::with_capacity(n * 14);
    let mut images: BTreeMap<String, Vec<u8>> = cfg
        .cameras
        .iter()
        .map(|c| {
            (
                c.clone(),
                Vec::with_capacity(n * cfg.size.0 * cfg.size.1 * 3),
            )
        })
        .collect();
    let mut max_reward: f64 = 0.0;
    for a in joints.iter().take(n) {
        state.extend(f32s(&obs.qpos));
        env.extend(f32s(&obs.env_state));
        action.extend(f32s(a));
        for (cam, buf) in images.iter_mut() {
            let img = obs.images.get(cam).ok_or_else(|| {
                EvalError::Sim(format!("the simulator returned no `{cam}` image"))
            })?;
            buf.extend_from_slice(&img.rgb);
        }
        obs = sim.step(a)?;
        max_reward = max_reward.max(obs.reward);
    }
    let mut numeric = BTreeMap::new();
    numeric.insert(STATE.to_string(), state);
    numeric.insert(ENV_STATE.to_string(), env);
    numeric.insert(ACTION.to_string(), action);
    Ok(Demo {
        data: EpisodeData {
            tasks: vec![cfg.task.instruction().to_string(); n],
            numeric,
            images: images
                .into_iter()
                .map(|(c, v)| (format!("observation.images.{c}"), v))
                .collect(),
            timestamps: None,
        },
        max_reward,
    })
}

fn features(cfg: &RecordConfig) -> indexmap::IndexMap<String, Feature> {
    let mut f = indexmap::IndexMap::new();
    let mut state = Feature::new(Dtype::Float32, &[14]);
    state.names = serde_json::json!(ALOHA_MOTORS);
    f.insert(STATE.to_string(), state.clone());
    let d = cfg.task.env_state_dim();
    f.insert(ENV_STATE.to_string(), Feature::new(Dtype::Float32, &[d]));
    f.insert(ACTION.to_string(), state);
    for c in &cfg.cameras {
        f.insert(
            format!("observation.images.{c}"),
            Feature::new(Dtype::Video, &[cfg.size.0, cfg.size.1, 3]),
        );
    }
    f
}

/// Records demonstrations until `episodes` are kept or `max_attempts` are spent.
pub fn record(
    sim: &mut Sim,
    cfg: &RecordConfig,
    progress: Option<&indicatif::ProgressBar>,
) -> Result<RecordReport, EvalError> {
    record_parallel(std::slice::from_mut(sim), cfg, progress)
}

/// Attempts a worker may run ahead of the oldest one not yet written, per worker: bounds the
/// episodes held in memory (each 15 MB of frames per camera at 96x128, 370 MB at 480x640).
const LOOKAHEAD_PER_SIM: usize = 2;

/// [`record`] with one simulator process per element of `sims`, attempts handed out by seed.
/// Episodes are written in seed order and the first `episodes` successes kept, so the dataset is
/// the one a single process would write (a seeded episode repeats exactly in any process).
pub fn record_parallel(
    sims: &mut [Sim],
    cfg: &RecordConfig,
    progress: Option<&indicatif::ProgressBar>,
) -> Result<RecordReport, EvalError> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    if sims.is_empty() {
        return Err(EvalError::Invalid("recording needs a simulator".into()));
    }
    let mut wc = WriterConfig::new(ALOHA_FPS, features(cfg));
    wc.robot_type = Some("aloha".into());
    let mut writer = DatasetWriter::create(&cfg.out, wc)?;
    let mut results = Vec::new();
    let mut kept = 0;
    let attempts = cfg.max_attempts.max(cfg.episodes);
    let window = LOOKAHEAD_PER_SIM * sims.len();
    let (next, written, stop) = (
        AtomicUsize::new(0),
        AtomicUsize::new(0),
        AtomicBool::new(false),
    );
    let (tx, rx) = crossbeam_channel::unbounded::<(usize, Result<Demo, EvalError>)>();
    std::thread::scope(|scope| -> Result<(), EvalError> {
        for sim in sims.iter_mut() {
            let (tx, next, written, stop) = (tx.clone(), &next, &written, &stop);
            scope.spawn(move || {
                loop {
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    if k >= attempts {
                        return;
                    }
                    while k >= written.load(Ordering::SeqCst) + window {
                        if stop.load(Ordering::SeqCst) {
                            return;
                        }
                        std::thread::sleep(std::time::Duration::from_millis(20));
                    }
                    if stop.load(Ordering::SeqCst) {
                        return;
                    }
                    let demo = demonstrate(sim, cfg, cfg.seed + k as u64);
                    let failed = demo.is_err();
                    if tx.send((k, demo)).is_err() || failed {
                        return;
                    }
                }
            });
        }
        drop(tx);
        let mut pending: BTreeMap<usize, Result<Demo, EvalError>> = BTreeMap::new();
        let outcome = (|| {
            for k in 0..attempts {
                if kept == cfg.episodes {
                    break;
                }
                let demo = loop {
                    if let Some(d) = pending.remove(&k) {
                        break d;
                    }
                    match rx.recv() {
                        Ok((i, d)) => {
                            pending.insert(i, d);
                        }
                        Err(_) => {
                            return Err(EvalError::Invalid(format!(
                                "the recording workers stopped before attempt {k}"
                            )));
                        }
                    }
                }?;
                let seed = cfg.seed + k as u64;
                let success = demo.max_reward >= 4.0;
                let keep = success || cfg.keep_failed;
                if keep {
                    writer.add_episode(demo.data)?;
                    kept += 1;
                }
                written.store(k + 1, Ordering::SeqCst);
                results.push(EpisodeResult {
                    seed,
                    max_reward: demo.max_reward,
                    success,
                    kept: keep,
                });
                if let Some(b) = progress {
                    b.set_position(kept as u64);
                    let ok = results.iter().filter(|r| r.success).count();
                    b.set_message(format!(
                        "{} demos, {ok}/{} scripted successes",
                        cfg.task.name(),
                        results.len()
                    ));
                }
            }
            Ok(())
        })();
        // Workers finish the attempt they are in, then see the flag.
        stop.store(true, Ordering::SeqCst);
        outcome
    })?;
    if kept == 0 {
        return Err(EvalError::Invalid(format!(
            "no demonstration succeeded in {} attempts; nothing to write to {}",
            results.len(),
            cfg.out.display()
        )));
    }
    let dataset = writer.finish()?;
    let report = RecordReport {
        attempted: results.len(),
        succeeded: results.iter().filter(|r| r.success).count(),
        kept,
        dataset: dataset.clone(),
        task: cfg.task,
        render_quality: cfg.quality,
        episodes: results,
    };
    write_provenance(&dataset, cfg, &report)?;
    Ok(report)
}

/// `meta/act_rs_sim.json`: how the dataset was made (simulator, render quality, seeds, results).
fn write_provenance(dataset: &Path, cfg: &RecordConfig, r: &RecordReport) -> Result<(), EvalError> {
    let p = dataset.join("meta/act_rs_sim.json");
    let v = serde_json::json!({
        "simulator": "gym-aloha 0.1.5, mujoco 3.8.1, dm-control 1.0.41 (evals/sim/server.py)",
        "task": cfg.task.name(),
        "render_quality": cfg.quality.name(),
        "cameras": cfg.cameras,
        "image_size": [cfg.size.0, cfg.size.1],
        "scripted_policy": "original ACT waypoints through the mocap bodies, replayed as joint actions",
        "report": r,
    });
    let text = serde_json::to_string_pretty(&v).map_err(|e| EvalError::Invalid(e.to_string()))?;
    Ok(act_data::error::write_atomic(&p, text.as_bytes())?)
}
