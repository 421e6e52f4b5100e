//! The main job's path in small: scripted demonstrations from the real simulator, a few training
//! steps of the tiny recipe, a rollout of the trained checkpoint in the simulator. Checks that
//! every artifact is produced and well formed; success rates belong to the measured runs.

use std::path::Path;

use act_eval::record::{RecordConfig, record};
use act_eval::rollout::{RolloutConfig, execution, rollout};
use act_eval::sim::{Quality, Sim, SimConfig, Task};
use act_infer::Policy;
use act_train::trainer::RunOptions;
use act_train::{TrainConfig, train};
use burn::tensor::Device;

/// `episodes` scripted transfer-cube demonstrations from seed 0, state only, into `out`, as the
/// main job records them.
fn record_transfer(sim: &mut Sim, out: &Path, episodes: usize) {
    let rec = record(
        sim,
        &RecordConfig {
            task: Task::TransferCube,
            episodes,
            seed: 0,
            max_attempts: 2 * episodes,
            keep_failed: false,
            cameras: vec![],
            size: (480, 640),
            quality: Quality::Stock,
            out: out.to_path_buf(),
        },
        None,
    )
    .unwrap();
    assert_eq!(rec.kept, episodes);
}

#[test]
fn record_train_rollout() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("demos");
    let mut sim = Sim::start(SimConfig::discover().expect("run evals/setup-sim.sh")).unwrap();
    record_transfer(&mut sim, &ds, 3);

    let cfg_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/test_tiny.toml");
    let run = dir.path().join("run");
    let cfg = TrainConfig::load(
        &cfg_path,
        &[
            format!("dataset.path={}", ds.display()),
            format!("output.dir={}", run.display()),
            "training.steps=30".into(),
            "training.val_freq=0".into(),
            "dataset.val_fraction=0.0".into(),
        ],
    )
    .unwrap();
    let out = train(&cfg, &RunOptions::default()).unwrap();
    assert_eq!(out.steps_done, 30);
    assert!(run.join("metrics.jsonl").is_file() && run.join("loss.png").is_file());

    let mut policy = Policy::load(&out.last_checkpoint, &Device::flex()).unwrap();
    let eval = dir.path().join("eval");
    let cfg = RolloutConfig {
        task: Task::TransferCube,
        episodes: 2,
        seed: 1000,
        ensemble: Some(0.01),
        n_action_steps: None,
        blend: None,
        max_steps: 40,
        videos: 1,
        video_camera: "top".into(),
        video_size: (96, 128),
        quality: Quality::Fastest,
        out: eval.clone(),
    };
    policy.set_execution(execution(&cfg, policy.config.n_action_steps));
    let r = rollout(&mut sim, &mut policy, &cfg, None, None).unwrap();
    assert_eq!(r.episodes.len(), 2);
    assert!(r.episodes.iter().all(|e| e.steps > 0 && e.steps <= 40));
    assert!((0.0..=1.0).contains(&r.success_rate));
    assert!(
        r.stage_rates.windows(2).all(|w| w[0] >= w[1]),
        "{:?}",
        r.stage_rates
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(eval.join("eval.json")).unwrap()).unwrap();
    assert_eq!(json["episodes"].as_array().unwrap().len(), 2);
    for k in ["success_rate", "stage_rates", "mean_return"] {
        assert!(!json[k].is_null(), "{k}");
    }
    let png = std::fs::read(eval.join("summary.png")).unwrap();
    assert_eq!(&png[..4], b"\x89PNG");
    // The video decodes back to the frames of the episode: initial frame plus one per step.
    let video = &r.videos[0];
    let steps = r.episodes[0].steps;
    let frames =
        act_data::video::decode_frames(video, 0.0, steps + 1, 50.0, (96, 128), (96, 128)).unwrap();
    assert_eq!(frames.len(), (steps + 1) * 96 * 128 * 3);
    sim.close().unwrap();
}

/// The main job's own recording (50 scripted transfer-cube demonstrations, seed 0) passes
/// `act-data validate`: the cube far to one side in some episodes turns the right waist further,
/// a continuum across episodes, not outliers.
#[test]
fn the_main_jobs_recording_passes_validate() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("demos");
    let mut sim = Sim::start(SimConfig::discover().expect("run evals/setup-sim.sh")).unwrap();
    record_transfer(&mut sim, &ds, 50);
    let dataset = act_data::LeRobotDataset::open(&ds).unwrap();
    let r = act_data::validate::check(&dataset, "action", false).unwrap();
    let widest = r
        .dims
        .iter()
        .map(|d| d.episode_deviation)
        .fold(0.0, f64::max);
    assert!(
        r.pass && r.outlier_episodes.is_empty(),
        "{}",
        act_data::cli::validate_text(&r)
    );
    assert!(
        widest < act_data::validate::OUTLIER_GAP / 2.0,
        "widest gap {widest}"
    );
}
