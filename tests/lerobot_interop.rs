//! act-data against the real lerobot package: the fixtures under tests/fixtures were written by
//! `LeRobotDataset` (tests/interop/make_fixtures.py), and so were the expected samples. Every frame
//! act-data builds must equal what `dataset[i]` returned there.

use crate::common;

use act_data::LeRobotDataset;
use act_data::chunk::ChunkConfig;
use act_data::sample::{DirectFrames, HostData, build_sample};
use common::{Expected, fixtures, load_expected};

/// Codec tolerance for video frames: AV1 decoded by PyAV (LeRobot) and by the ffmpeg program go
/// through different YUV->RGB conversions.
const VIDEO_MEAN_ABS: f64 = 2.0;
const VIDEO_MAX_ABS: u8 = 12;

fn compare_dataset(dir: &str, expected: &str, cfg: ChunkConfig) {
    let ds = LeRobotDataset::open(fixtures().join(dir)).expect("fixture opens");
    let expected = load_expected(expected);
    assert_eq!(expected.len(), ds.num_frames(), "{dir}: frame count");
    let frames = DirectFrames::new(&ds, None);
    let video: Vec<String> = ds.info.video_keys();
    let mut worst_video = (0.0f64, 0u8);
    for (&i, want) in &expected {
        let got = build_sample(&ds, &frames, i, &cfg).expect("sample builds");
        for (key, exp) in want {
            let g = got.get(key).unwrap_or_else(|| {
                panic!("{dir}[{i}]: act-data has no `{key}` (has {:?})", got.keys())
            });
            assert_eq!(g.shape, exp.shape(), "{dir}[{i}] `{key}` shape");
            match (exp, &g.data) {
                (Expected::F32(_, e), HostData::F32(v)) => assert_eq!(v, e, "{dir}[{i}] `{key}`"),
                (Expected::I64(_, e), HostData::I64(v)) => assert_eq!(v, e, "{dir}[{i}] `{key}`"),
                (Expected::Bool(_, e), HostData::Bool(v)) => assert_eq!(v, e, "{dir}[{i}] `{key}`"),
                (Expected::U8(_, e), HostData::F32(v)) => {
                    let ours: Vec<u8> = v.iter().map(|x| (x * 255.0).round() as u8).collect();
                    let diffs: Vec<u8> = ours.iter().zip(e).map(|(a, b)| a.abs_diff(*b)).collect();
                    let mean = diffs.iter().map(|&d| d as f64).sum::<f64>() / diffs.len() as f64;
                    let max = diffs.iter().copied().max().unwrap_or(0);
                    if video.iter().any(|k| key.starts_with(k.as_str())) {
                        worst_video = (worst_video.0.max(mean), worst_video.1.max(max));
                        assert!(
                            mean <= VIDEO_MEAN_ABS && max <= VIDEO_MAX_ABS,
                            "{dir}[{i}] `{key}`: video frame differs, mean {mean:.3} max {max}"
                        );
                    } else {
                        assert_eq!(max, 0, "{dir}[{i}] `{key}`: image frame differs");
                    }
                }
                (e, g) => panic!("{dir}[{i}] `{key}`: dtype mismatch, expected {e:?}, got {g:?}"),
            }
        }
        // The timestamp LeRobot reports is a tensor too; tasks are strings and not compared here.
    }
    eprintln!(
        "{dir}: {} frames match; worst video frame mean abs {:.3}, max {}",
        expected.len(),
        worst_video.0,
        worst_video.1
    );
}

#[test]
fn v30_video_and_image_cameras_match_lerobot() {
    compare_dataset(
        "v30_mixed",
        "v30_mixed.expected.safetensors",
        ChunkConfig {
            chunk_size: 10,
            n_obs_steps: 1,
        },
    );
}

#[test]
fn v30_history_matches_lerobot_delta_timestamps() {
    compare_dataset(
        "v30_mixed",
        "v30_mixed.history.safetensors",
        ChunkConfig {
            chunk_size: 10,
            n_obs_steps: 3,
        },
    );
}

#[test]
fn v30_state_only_matches_lerobot() {
    compare_dataset(
        "v30_state",
        "v30_state.expected.safetensors",
        ChunkConfig {
            chunk_size: 10,
            n_obs_steps: 1,
        },
    );
    compare_dataset(
        "v30_state",
        "v30_state.history.safetensors",
        ChunkConfig {
            chunk_size: 10,
            n_obs_steps: 3,
        },
    );
}

#[test]
fn v21_reads_like_lerobots_own_v30_conversion() {
    // LeRobot 0.6.1 reads v3.0 only; its v2.1 -> v3.0 converter made v21_video_v30, and that is
    // what the expected values come from. act-data must read both the same way.
    let cfg = ChunkConfig {
        chunk_size: 10,
        n_obs_steps: 1,
    };
    compare_dataset("v21_video", "v21_video.expected.safetensors", cfg);
    compare_dataset("v21_video_v30", "v21_video.expected.safetensors", cfg);
    let cfg = ChunkConfig {
        chunk_size: 10,
        n_obs_steps: 3,
    };
    compare_dataset("v21_video", "v21_video.history.safetensors", cfg);
}

#[test]
fn metadata_matches_lerobot() {
    let ds = LeRobotDataset::open(fixtures().join("v30_mixed")).unwrap();
    assert_eq!(ds.info.codebase_version, "v3.0");
    assert_eq!(
        ds.episodes.iter().map(|e| e.length).collect::<Vec<_>>(),
        vec![12, 7, 20]
    );
    assert_eq!(ds.tasks, vec!["pick the cube", "place the cube"]);
    assert_eq!(ds.episodes[1].tasks, vec!["place the cube"]);
    // Cameras in info.json order (LeRobot feeds them to the model in this order).
    assert_eq!(
        ds.camera_keys(),
        vec!["observation.images.top", "observation.images.wrist"]
    );
    // The tiny shard size split the data over several files.
    let files: std::collections::BTreeSet<_> =
        ds.episodes.iter().map(|e| e.data_file.clone()).collect();
    assert!(
        files.len() > 1,
        "expected several data files, got {files:?}"
    );
    let v21 = LeRobotDataset::open(fixtures().join("v21_video")).unwrap();
    assert_eq!(v21.info.codebase_version, "v2.1");
    assert_eq!(v21.tasks, vec!["stack the blocks"]);
    assert_eq!(v21.num_frames(), 21);
}
