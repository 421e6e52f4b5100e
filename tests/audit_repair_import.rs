//! The temporal audit on episodes with known defects, the repair of a dropped frame, the ALOHA
//! HDF5 import against the arrays h5py wrote, the ROS bag import (`import/rosbag.rs`) and the
//! dataset card.

use crate::common;
#[path = "import/rosbag.rs"]
mod rosbag;

use std::collections::BTreeMap;
use std::path::Path;

use act_data::aloha::{ConvertConfig, convert};
use act_data::audit::{AuditConfig, Flag, audit_dataset};
use act_data::repair::{Outcome, repair};
use act_data::sample::{DirectFrames, FrameSource};
use act_data::writer::{DatasetWriter, EpisodeData, ImageStorage, WriterConfig};
use act_data::{Dtype, Feature, LeRobotDataset};
use common::{Expected, fixtures};
use indexmap::IndexMap;

const FPS: f64 = 10.0;
const N: usize = 100;

/// The smooth signal every episode records, as a function of time.
fn signal(t: f64, d: usize) -> f32 {
    ((0.9 + 0.2 * d as f64) * t + d as f64).sin() as f32
}

/// Deterministic noise in [-1, 1].
fn noise(i: usize) -> f64 {
    let x = (i as u64)
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((x >> 33) as f64 / (1u64 << 31) as f64) * 2.0 - 1.0
}

fn camera(t: f64) -> Vec<u8> {
    let v = ((t * 37.0) as usize % 256) as u8;
    vec![v; 8 * 8 * 3]
}

fn episode(ts: Vec<f64>) -> EpisodeData {
    let n = ts.len();
    let state: Vec<f32> = ts
        .iter()
        .flat_map(|&t| (0..3).map(move |d| signal(t, d)))
        .collect();
    EpisodeData {
        tasks: vec!["test".into(); n],
        numeric: BTreeMap::from([
            ("observation.state".into(), state.clone()),
            ("action".into(), state),
        ]),
        images: BTreeMap::from([(
            "observation.images.cam".into(),
            ts.iter().flat_map(|&t| camera(t)).collect(),
        )]),
        timestamps: Some(ts.iter().map(|&t| t as f32).collect()),
    }
}

fn uniform(n: usize) -> Vec<f64> {
    (0..n).map(|i| i as f64 / FPS).collect()
}

/// Clean, jitter, one dropped frame, a 2.5x gap, 10 Hz drifting to 8 Hz, a short episode.
fn defect_timestamps() -> Vec<Vec<f64>> {
    let jitter: Vec<f64> = (0..N).map(|i| i as f64 / FPS + 0.02 * noise(i)).collect();
    let mut dropped = uniform(N + 1);
    dropped.remove(40);
    let gap: Vec<f64> = (0..N)
        .map(|i| i as f64 / FPS + if i >= 50 { 0.15 } else { 0.0 })
        .collect();
    let mut drift = vec![0.0];
    for i in 1..N {
        let dt = 0.1 + 0.025 * (i - 1) as f64 / (N - 2) as f64;
        drift.push(drift[i - 1] + dt);
    }
    vec![uniform(N), jitter, dropped, gap, drift, uniform(60)]
}

fn write(dir: &Path, episodes: Vec<Vec<f64>>) -> LeRobotDataset {
    let mut f = IndexMap::new();
    f.insert(
        "observation.state".to_string(),
        Feature::new(Dtype::Float32, &[3]),
    );
    f.insert("action".to_string(), Feature::new(Dtype::Float32, &[3]));
    f.insert(
        "observation.images.cam".to_string(),
        Feature::new(Dtype::Image, &[8, 8, 3]),
    );
    let mut cfg = WriterConfig::new(FPS, f);
    cfg.image_storage = ImageStorage::Png;
    let mut w = DatasetWriter::create(dir, cfg).unwrap();
    for ts in episodes {
        w.add_episode(episode(ts)).unwrap();
    }
    LeRobotDataset::open(w.finish().unwrap()).unwrap()
}

#[test]
fn audit_flags_exactly_the_known_defects() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = write(&tmp.path().join("ds"), defect_timestamps());
    let cfg = AuditConfig {
        expected_fps: FPS,
        expected_frames: Some(N),
    };
    let r = audit_dataset(&ds, &cfg);
    let flags: Vec<Vec<Flag>> = r.episodes.iter().map(|a| a.flags.clone()).collect();
    assert_eq!(
        flags,
        vec![
            vec![],
            vec![Flag::Jitter],
            vec![Flag::Gap],
            vec![Flag::Gap],
            vec![Flag::Drift],
            vec![Flag::Count]
        ]
    );
    assert_eq!(r.episodes[2].dropped_frames, 1);
    assert_eq!(r.episodes[2].gap_after, vec![40]);
    assert!((r.flagged_fraction - 5.0 / 6.0).abs() < 1e-12);
    // Without a nominal length, a drifting clock also shows as too many frames for its duration.
    let r = audit_dataset(
        &ds,
        &AuditConfig {
            expected_fps: FPS,
            expected_frames: None,
        },
    );
    assert_eq!(r.episodes[4].flags, vec![Flag::Count, Flag::Drift]);
    assert!(r.episodes[5].flags.is_empty());
    // The JSON has the fields `act-data audit --json` promises.
    let j = r.to_json();
    for k in [
        "episode_index",
        "frames",
        "mean_interval_s",
        "std_interval_s",
        "max_gap_s",
        "effective_fps",
        "flags",
    ] {
        assert!(j["episodes"][0].get(k).is_some(), "missing `{k}`");
    }
    assert!(j["flagged_fraction"].is_number() && j["mean_interval_s"].is_number());
}

#[test]
fn repair_fills_a_dropped_frame_and_rejects_drift() {
    let tmp = tempfile::tempdir().unwrap();
    let ts = defect_timestamps();
    let ds = write(
        &tmp.path().join("src"),
        vec![ts[0].clone(), ts[2].clone(), ts[4].clone()],
    );
    let cfg = AuditConfig {
        expected_fps: FPS,
        expected_frames: None,
    };
    let out = tmp.path().join("fixed");
    let (report, _) = repair(&ds, &out, &cfg, None).unwrap();
    assert_eq!(report.episodes[0].outcome, Outcome::Kept);
    assert_eq!(
        report.episodes[1].outcome,
        Outcome::Repaired { inserted: vec![40] }
    );
    assert!(
        matches!(&report.episodes[2].outcome, Outcome::Rejected { reason } if reason.contains("drift")),
        "{:?}",
        report.episodes[2]
    );
    assert_eq!((report.kept, report.repaired, report.rejected), (1, 1, 1));

    let fixed = LeRobotDataset::open(&out).unwrap();
    // The dropped episode spanned N+1 frame slots with one missing.
    assert_eq!(
        fixed.episodes.iter().map(|e| e.length).collect::<Vec<_>>(),
        vec![N, N + 1]
    );
    let ep = &fixed.episodes[1];
    for key in ["observation.state", "action"] {
        for k in 0..=N {
            let row = fixed.numeric[key].row(ep.dataset_from_index + k);
            let t = k as f64 / FPS;
            for (d, &v) in row.iter().enumerate() {
                let err = (v - signal(t, d)).abs();
                let tol = if k == 40 { 1e-3 } else { 0.0 };
                assert!(
                    err <= tol,
                    "{key} frame {k} dim {d}: {v} vs {} (err {err})",
                    signal(t, d)
                );
            }
        }
    }
    // The camera repeats the nearest recorded frame.
    let frames = DirectFrames::new(&fixed, None);
    let got = frames
        .frame("observation.images.cam", ep.dataset_from_index + 40)
        .unwrap();
    assert!(got.as_ref() == camera(3.9).as_slice() || got.as_ref() == camera(4.1).as_slice());
    assert_eq!(fixed.timestamp[ep.dataset_from_index + 40], 4.0);
    // New statistics and a card.
    assert_eq!(
        fixed.stats.as_ref().unwrap().0["action"].count,
        2 * N as u64 + 1
    );
    assert!(out.join("README.md").exists());
    assert!(
        LeRobotDataset::open(tmp.path().join("src"))
            .unwrap()
            .num_frames()
            == ds.num_frames(),
        "source untouched"
    );
}

#[test]
fn resample_brings_every_episode_to_one_rate() {
    let tmp = tempfile::tempdir().unwrap();
    let ts = defect_timestamps();
    let ds = write(&tmp.path().join("src"), vec![ts[0].clone(), ts[4].clone()]);
    let cfg = AuditConfig {
        expected_fps: FPS,
        expected_frames: None,
    };
    let out = tmp.path().join("5hz");
    let (report, _) = repair(&ds, &out, &cfg, Some(5.0)).unwrap();
    assert_eq!(report.resampled, 2);
    let r = LeRobotDataset::open(&out).unwrap();
    assert_eq!(r.info.fps, 5.0);
    assert_eq!(r.episodes[0].length, 50);
    let audit = audit_dataset(
        &r,
        &AuditConfig {
            expected_fps: 5.0,
            expected_frames: None,
        },
    );
    assert!(
        audit.episodes.iter().all(|a| a.flags.is_empty()),
        "{:?}",
        audit.episodes
    );
    // The drifting episode, now on the 5 Hz grid, follows the signal.
    let ep = &r.episodes[1];
    for k in 1..ep.length - 1 {
        let v = r.numeric["action"].row(ep.dataset_from_index + k)[0];
        assert!((v - signal(k as f64 / 5.0, 0)).abs() < 1e-3, "frame {k}");
    }
}

fn expected_hdf5() -> BTreeMap<String, Expected> {
    common::load_expected_flat("aloha_hdf5.expected.safetensors")
}

#[test]
fn aloha_hdf5_converts_to_the_same_values() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("aloha");
    let cfg = ConvertConfig {
        fps: None,
        task: "transfer the cube".into(),
        image_storage: ImageStorage::Png,
        reader: None,
    };
    let r = convert(&fixtures().join("aloha_hdf5"), &out, &cfg).unwrap();
    assert_eq!(
        (r.episodes, r.frames, r.fps, r.sim),
        (2, 29, 50.0, Some(true))
    );
    let ds = LeRobotDataset::open(&out).unwrap();
    assert_eq!(ds.info.robot_type.as_deref(), Some("aloha"));
    assert_eq!(
        ds.camera_keys(),
        vec!["observation.images.left_wrist", "observation.images.top"]
    );
    assert_eq!(ds.info.features["action"].names["motors"][0], "left_waist");
    let exp = expected_hdf5();
    let frames = DirectFrames::new(&ds, None);
    for (e, ep) in ds.episodes.iter().enumerate() {
        for (key, path) in [
            ("observation.state", "/observations/qpos"),
            ("observation.velocity", "/observations/qvel"),
            ("action", "/action"),
        ] {
            let Expected::F32(shape, want) = &exp[&format!("{e}{path}")] else {
                panic!("{path} dtype")
            };
            assert_eq!(shape[0], ep.length);
            let got: Vec<f32> = (ep.dataset_from_index..ep.dataset_to_index)
                .flat_map(|i| ds.numeric[key].row(i).to_vec())
                .collect();
            assert_eq!(&got, want, "episode {e} {key}");
        }
        for cam in ["top", "left_wrist"] {
            let Expected::U8(_, want) = &exp[&format!("{e}/observations/images/{cam}")] else {
                panic!("image dtype")
            };
            let got: Vec<u8> = (ep.dataset_from_index..ep.dataset_to_index)
                .flat_map(|i| {
                    frames
                        .frame(&format!("observation.images.{cam}"), i)
                        .unwrap()
                        .into_owned()
                })
                .collect();
            assert_eq!(&got, want, "episode {e} camera {cam}");
        }
    }
    assert!(ds.stats.is_some() && out.join("README.md").exists());
}

#[test]
fn malformed_hdf5_names_the_file_and_the_dataset() {
    let cases = [
        ("missing_action", "/action"),
        ("mismatched_lengths", "/action"),
        ("wrong_image_rank", "/observations/images/top"),
    ];
    for (case, field) in cases {
        let tmp = tempfile::tempdir().unwrap();
        let dir = fixtures().join("aloha_hdf5_bad").join(case);
        let e = convert(&dir, &tmp.path().join("out"), &ConvertConfig::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("episode_0.hdf5") && e.contains(&format!("`{field}`")),
            "{case}: {e}"
        );
        assert!(!tmp.path().join("out").exists(), "{case}: nothing written");
    }
}

#[test]
fn dataset_card_describes_the_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = write(&tmp.path().join("ds"), vec![uniform(30), uniform(25)]);
    let card = std::fs::read_to_string(ds.root.join("README.md")).unwrap();
    for needle in [
        "| episodes | 2 |",
        "| frames | 55 |",
        "`observation.images.cam` | image | [8, 8, 3]",
        "## Normalization statistics",
        "0 of 2 episodes flagged",
        "`chunk_size = 100`",
        "action_is_pad",
        "LeRobotDataset(",
        "act_data::LeRobotDataset::open",
    ] {
        assert!(card.contains(needle), "card lacks {needle:?}:\n{card}");
    }
}

#[test]
fn audit_checks_observation_and_action_stream_alignment() {
    let tmp = tempfile::tempdir().unwrap();
    let mut f = IndexMap::new();
    for k in [
        "observation.state",
        "action",
        "observation.timestamp",
        "action.timestamp",
    ] {
        let dim = if k.ends_with("timestamp") { 1 } else { 2 };
        f.insert(k.to_string(), Feature::new(Dtype::Float32, &[dim]));
    }
    let mut w = DatasetWriter::create(tmp.path().join("ds"), WriterConfig::new(FPS, f)).unwrap();
    for (lag, drop) in [(0.004, false), (0.06, false), (0.0, true)] {
        let mut obs_ts: Vec<f32> = (0..40).map(|i| (i as f64 / FPS) as f32).collect();
        if drop {
            obs_ts.remove(20);
            obs_ts.push((40.0 / FPS) as f32);
        }
        let act_ts: Vec<f32> = (0..40).map(|i| (i as f64 / FPS + lag) as f32).collect();
        w.add_episode(EpisodeData {
            tasks: vec!["t".into(); 40],
            numeric: BTreeMap::from([
                ("observation.state".into(), vec![0.5; 80]),
                ("action".into(), vec![0.5; 80]),
                ("observation.timestamp".into(), obs_ts),
                ("action.timestamp".into(), act_ts),
            ]),
            images: BTreeMap::new(),
            timestamps: None,
        })
        .unwrap();
    }
    let ds = LeRobotDataset::open(w.finish().unwrap()).unwrap();
    let r = audit_dataset(
        &ds,
        &AuditConfig {
            expected_fps: FPS,
            expected_frames: None,
        },
    );
    let misaligned: Vec<bool> = r.alignment.iter().map(|a| a.misaligned).collect();
    // Episode 2's observation stream skipped a frame: from there on it pairs with the wrong actions.
    assert_eq!(misaligned, vec![false, true, true]);
    assert_eq!(r.streams["observation.timestamp"][2].flags, vec![Flag::Gap]);
    assert!(
        r.streams["action.timestamp"]
            .iter()
            .all(|a| a.flags.is_empty())
    );
    assert!(r.table().contains("alignment"));
}
