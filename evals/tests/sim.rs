//! The real simulator process (evals/sim/.venv from evals/setup-sim.sh): determinism, failure
//! handling, and scripted demonstrations recorded into a dataset act-data accepts.

use std::time::{Duration, Instant};

use act_eval::record::{RecordConfig, record};
use act_eval::sim::{Mode, Quality, Reset, Sim, SimConfig, Task};

fn sim() -> Sim {
    Sim::start(SimConfig::discover().expect("run evals/setup-sim.sh")).expect("start simulator")
}

fn reset(task: Task, seed: u64) -> Reset {
    Reset {
        task,
        seed,
        mode: Mode::Joint,
        cameras: vec!["top".into()],
        size: (48, 64),
        quality: Quality::Fast,
    }
}

fn episode(sim: &mut Sim, seed: u64) -> Vec<act_eval::sim::Obs> {
    let mut out = vec![sim.reset(&reset(Task::TransferCube, seed)).unwrap()];
    let start = out[0].qpos.clone();
    for t in 0..15 {
        // Sway the waist joints a little from the start pose.
        let mut a = start.clone();
        a[0] += 0.02 * t as f64;
        a[7] -= 0.02 * t as f64;
        out.push(sim.step(&a).unwrap());
    }
    out
}

#[test]
fn a_seeded_episode_repeats_exactly() {
    let mut s = sim();
    let a = episode(&mut s, 7);
    let b = episode(&mut s, 7);
    assert_eq!(a, b, "same seed and actions gave different observations");
    assert_eq!(a[0].images["top"].rgb.len(), 48 * 64 * 3);
    assert_eq!(a[0].env_state.len(), 7);
    // Another seed puts the cube elsewhere (gym-aloha's pose sampler).
    let c = s.reset(&reset(Task::TransferCube, 8)).unwrap();
    assert_ne!(c.env_state[..3], a[0].env_state[..3]);
    s.close().unwrap();
}

#[test]
fn a_killed_simulator_is_a_clear_error_not_a_hang() {
    let mut s = sim();
    s.reset(&reset(Task::Insertion, 0)).unwrap();
    let kill = std::process::Command::new("kill")
        .args(["-9", &s.pid().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let t = Instant::now();
    let e = s.step(&[0.0; 14]).unwrap_err().to_string();
    assert!(t.elapsed() < Duration::from_secs(10));
    assert!(e.contains("simulator"), "{e}");
}

#[test]
fn a_stalled_simulator_times_out_with_its_stderr() {
    let mut cfg = SimConfig::discover().unwrap();
    cfg.timeout = Duration::from_secs(2);
    let mut s = Sim::start(cfg).unwrap();
    s.reset(&reset(Task::TransferCube, 0)).unwrap();
    // A bad request is answered with the simulator's own error, and the process lives on.
    let e = s.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(e.contains("[14]"), "{e}");
    std::process::Command::new("kill")
        .args(["-STOP", &s.pid().to_string()])
        .status()
        .unwrap();
    let t = Instant::now();
    let e = s.step(&[0.0; 14]).unwrap_err().to_string();
    assert!(
        t.elapsed() < Duration::from_secs(8),
        "took {:?}",
        t.elapsed()
    );
    assert!(e.contains("did not answer") && e.contains("2 s"), "{e}");
}

#[test]
fn scripted_demonstrations_succeed_and_make_a_valid_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let mut s = sim();
    let cfg = RecordConfig {
        task: Task::TransferCube,
        episodes: 2,
        seed: 0,
        max_attempts: 4,
        keep_failed: false,
        cameras: vec!["top".into()],
        size: (48, 64),
        quality: Quality::Fastest,
        out: out.clone(),
    };
    let r = record(&mut s, &cfg, None).unwrap();
    assert_eq!(r.kept, 2);
    assert!(r.succeeded >= 2);
    let ds = act_data::LeRobotDataset::open(&out).unwrap();
    assert_eq!(ds.episodes.len(), 2);
    assert_eq!(ds.num_frames(), 800);
    assert_eq!(ds.numeric["observation.environment_state"].dim, 7);
    assert_eq!(ds.camera_keys(), ["observation.images.top"]);
    let frames = ds.frames("observation.images.top", 0, 3, None).unwrap();
    assert_eq!(frames.len(), 3 * 48 * 64 * 3);
    assert!(ds.stats.as_ref().unwrap().0.contains_key("action"));
    let audit = act_data::audit::audit_dataset(
        &ds,
        &act_data::audit::AuditConfig {
            expected_fps: 50.0,
            expected_frames: Some(400),
        },
    );
    assert!(
        audit.episodes.iter().all(|e| e.flags.is_empty()),
        "{}",
        audit.table()
    );
    let prov: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/act_rs_sim.json")).unwrap()).unwrap();
    assert_eq!(prov["render_quality"], "fastest");
    s.close().unwrap();
}

/// Two simulator processes write the dataset one writes: the same episodes, in seed order, with
/// the same frames and numbers (a failed attempt in the middle shifts nothing).
#[test]
fn parallel_recording_writes_the_sequential_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = |out: &str| RecordConfig {
        task: Task::TransferCube,
        episodes: 3,
        seed: 10,
        max_attempts: 8,
        keep_failed: false,
        cameras: vec!["top".into()],
        size: (24, 32),
        quality: Quality::Fastest,
        out: dir.path().join(out),
    };
    let mut one = sim();
    let a = record(&mut one, &cfg("one"), None).unwrap();
    let mut two = [sim(), sim()];
    let b = act_eval::record::record_parallel(&mut two, &cfg("two"), None).unwrap();
    let seeds = |r: &act_eval::record::RecordReport| {
        r.episodes
            .iter()
            .map(|e| (e.seed, e.kept))
            .collect::<Vec<_>>()
    };
    assert_eq!(seeds(&a), seeds(&b));
    let (x, y) = (
        act_data::LeRobotDataset::open(dir.path().join("one")).unwrap(),
        act_data::LeRobotDataset::open(dir.path().join("two")).unwrap(),
    );
    assert_eq!(x.num_frames(), y.num_frames());
    assert_eq!(x.numeric, y.numeric);
    let n = x.num_frames();
    for (ep_x, ep_y) in x.episodes.iter().zip(&y.episodes) {
        assert_eq!(ep_x.length, ep_y.length);
    }
    assert_eq!(
        x.frames("observation.images.top", n - 5, 5, None).unwrap(),
        y.frames("observation.images.top", n - 5, 5, None).unwrap()
    );
}
