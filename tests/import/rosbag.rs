//! ROS bags (written by the pure-Python `rosbags` library, tests/interop/make_rosbag_fixtures.py)
//! against the values that script computed from the arrays it wrote: every storage, every
//! message type, the header clock, interpolation of a half-rate topic, a dropped stretch and a
//! shuffled joint order. Then the error cases.

use act_data::LeRobotDataset;
use act_data::rosbag::{ImportConfig, ImportReport, TimeSource, import, parse_map};
use act_data::sample::{DirectFrames, FrameSource};
use act_data::writer::ImageStorage;

use crate::common::{Expected, fixtures, load_expected_flat};

/// The `--map`s the expected values are for (MAPS in the generating script).
const MAPS: [&str; 14] = [
    "/joint_states=observation.state",
    "/gripper=observation.state",
    "/joint_states.velocity=observation.velocity",
    "/joint_states.effort=observation.effort",
    "/pose=observation.pose",
    "/twist=observation.twist",
    "/cmd=action",
    "/cam/rgb=observation.images.rgb",
    "/cam/bgr=observation.images.bgr",
    "/cam/rgba=observation.images.rgba",
    "/cam/bgra=observation.images.bgra",
    "/cam/mono=observation.images.mono",
    "/wrist/jpeg=observation.images.wrist_jpeg",
    "/wrist/png=observation.images.wrist_png",
];

fn config(maps: &[&str]) -> ImportConfig {
    let mut cfg = ImportConfig::new(50.0, maps.iter().map(|m| parse_map(m).unwrap()).collect());
    cfg.image_storage = ImageStorage::Png;
    cfg
}

fn convert(input: &str, cfg: &ImportConfig) -> (tempfile::TempDir, ImportReport) {
    let tmp = tempfile::tempdir().unwrap();
    let r = import(
        &fixtures().join("rosbag").join(input),
        &tmp.path().join("out"),
        cfg,
    )
    .unwrap_or_else(|e| panic!("{input}: {e}"));
    (tmp, r)
}

/// Compares a converted dataset with the expected values (`prefix` "" or "log/").
fn compare(input: &str, r: &ImportReport, prefix: &str) {
    let exp = load_expected_flat("rosbag/expected.safetensors");
    let ds = LeRobotDataset::open(&r.output).unwrap();
    let frames = DirectFrames::new(&ds, None);
    assert_eq!(ds.episodes.len(), 2, "{input}");
    for (e, ep) in ds.episodes.iter().enumerate() {
        for key in ds.info.features.keys() {
            let Some(want) = exp.get(&format!("{e}/{prefix}{key}")) else {
                continue;
            };
            let rows = ep.dataset_from_index..ep.dataset_to_index;
            match want {
                Expected::F32(shape, want) => {
                    assert_eq!(shape[0], ep.length, "{input} episode {e} {key}: frames");
                    let got: Vec<f32> =
                        rows.flat_map(|i| ds.numeric[key].row(i).to_vec()).collect();
                    for (i, (g, w)) in got.iter().zip(want).enumerate() {
                        assert!(
                            (g - w).abs() <= 1e-6 * w.abs().max(1.0),
                            "{input} episode {e} {key}[{i}]: {g} != {w}"
                        );
                    }
                }
                Expected::U8(_, want) => {
                    let got: Vec<u8> = rows
                        .flat_map(|i| frames.frame(key, i).unwrap().into_owned())
                        .collect();
                    assert_eq!(got.len(), want.len(), "{input} episode {e} {key}");
                    let frame = want.len() / ep.length;
                    for (k, (g, w)) in got.chunks(frame).zip(want.chunks(frame)).enumerate() {
                        let diff: Vec<u8> = g.iter().zip(w).map(|(a, b)| a.abs_diff(*b)).collect();
                        let mean = diff.iter().map(|&d| d as f64).sum::<f64>() / frame as f64;
                        let max = diff.iter().copied().max().unwrap_or(0);
                        // JPEG has no one decoded image (PIL's libjpeg-turbo against zune-jpeg):
                        // a few levels here and there. A wrong pick is 8 levels off in red
                        // everywhere (mean 2.7).
                        let ok = if key.ends_with("jpeg") {
                            mean <= 1.0 && max <= 6
                        } else {
                            max == 0
                        };
                        assert!(
                            ok,
                            "{input} episode {e} {key} frame {k}: mean {mean:.2}, max {max}"
                        );
                    }
                }
                other => panic!("{key}: {other:?}"),
            }
        }
        // The dropped stretch, as the script's rule gives it.
        let Expected::I64(_, want) = &exp[&format!("{e}/{prefix}dropped/joint_states")] else {
            panic!("dropped dtype")
        };
        let got: Vec<i64> = r
            .dropped
            .iter()
            .filter(|d| d.episode == e && d.topic == "/joint_states")
            .flat_map(|d| d.frames.iter().map(|&f| f as i64))
            .collect();
        assert_eq!(&got, want, "{input} episode {e}: dropped frames");
    }
    assert_eq!(
        ds.info.features["observation.state"].names["motors"][0],
        "shoulder"
    );
}

#[test]
fn every_storage_gives_the_values_the_writer_computed() {
    for input in [
        "ros1",
        "ros1_compressed",
        "ros2_sqlite3",
        "ros2_mcap",
        "mcap",
    ] {
        let (_tmp, r) = convert(input, &config(&MAPS));
        assert_eq!((r.episodes, r.fps), (2, 50.0), "{input}");
        compare(input, &r, "");
    }
}

#[test]
fn log_times_pair_the_late_camera_with_the_wrong_frame() {
    let mut cfg = config(&MAPS);
    cfg.time = TimeSource::Log;
    let (_tmp, r) = convert("ros2_mcap", &cfg);
    compare("ros2_mcap --time log", &r, "log/");
    // On log times the camera, logged 60 ms late, sits beside other joint states: the header
    // clock is what pairs the right frame.
    let exp = load_expected_flat("rosbag/expected.safetensors");
    let differ = |k: &str| match (&exp[&format!("0/{k}")], &exp[&format!("0/log/{k}")]) {
        (Expected::U8(_, a), Expected::U8(_, b)) => a != b,
        (Expected::F32(_, a), Expected::F32(_, b)) => a != b,
        _ => panic!("{k}: dtype"),
    };
    assert!(differ("observation.images.rgb") && differ("observation.state"));
}

#[test]
fn the_card_names_the_bags_the_clock_and_the_dropped_frames() {
    let (_tmp, r) = convert("ros1", &config(&MAPS[..7]));
    let card = std::fs::read_to_string(r.output.join("README.md")).unwrap();
    for want in [
        "`ep_000.bag`",
        "`/joint_states` velocity (sensor_msgs/JointState) -> `observation.velocity`, times from the header stamps",
        "`/cmd` data (std_msgs/Float64MultiArray) -> `action`, times from the bag's log times",
        "Resampled to 50 fps",
        "dropped frames of `/joint_states`: 12 frames (21-32)",
    ] {
        assert!(card.contains(want), "card lacks {want:?}:\n{card}");
    }
}

fn error(input: &str, maps: &[&str]) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let e = import(&fixtures().join("rosbag").join(input), &out, &config(maps))
        .unwrap_err()
        .to_string();
    assert!(
        !out.exists(),
        "{input}: a half-written dataset was left behind"
    );
    e
}

#[test]
fn bad_bags_get_errors_that_say_where() {
    let cases: [(&str, &[&str], &[&str]); 9] = [
        (
            "bad/truncated.bag",
            &MAPS[..1],
            &["truncated.bag", "byte", "truncated"],
        ),
        (
            "bad/truncated.mcap",
            &MAPS[..1],
            &["truncated.mcap", "byte", "truncated"],
        ),
        (
            "ros1/ep_000.bag",
            &["/nope=action"],
            &[
                "/nope",
                "no such topic",
                "/joint_states (sensor_msgs/JointState)",
            ],
        ),
        (
            "ros1/ep_000.bag",
            &["/status=action"],
            &["/status", "std_msgs/String", "cannot be mapped"],
        ),
        (
            "mcap/ep_000.mcap",
            &["/depth=observation.images.depth"],
            &["/depth", "`16UC1` is not supported"],
        ),
        (
            "ros1/ep_000.bag",
            &["/joint_states.speed=action"],
            &["has no field `speed`", "velocity"],
        ),
        (
            "ros1/ep_000.bag",
            &["/cam/rgb=observation.state"],
            &["/cam/rgb", "observation.images.NAME"],
        ),
        (
            "bad/size_change",
            &[
                "/joint_states=observation.state",
                "/cam/rgb=observation.images.rgb",
            ],
            &["/cam/rgb message 10", "size must not change"],
        ),
        (
            "bad/no_overlap.bag",
            &["/joint_states=observation.state", "/cmd=action"],
            &["do not overlap", "/cmd", "/joint_states"],
        ),
    ];
    for (input, maps, wants) in cases {
        let e = error(input, maps);
        for w in wants {
            assert!(e.contains(w), "{input}: {e:?} lacks {w:?}");
        }
    }
}

#[test]
fn skip_bad_leaves_the_broken_bag_out() {
    let e = error("bad/mixed", &MAPS[..7]);
    assert!(e.contains("b.bag"), "{e}");
    let mut cfg = config(&MAPS[..7]);
    cfg.skip_bad = true;
    let (_tmp, r) = convert("bad/mixed", &cfg);
    assert_eq!(r.episodes, 1);
    assert_eq!(r.skipped.len(), 1);
    assert!(r.skipped[0].0.ends_with("b.bag"));
}

/// NumPy episodes (tests/interop/make_numpy_fixtures.py): stored and deflated `.npz`, a Fortran-
/// order array, a rename, an int16 column, an array that is not a feature.
#[test]
fn numpy_episodes_import_with_their_values() {
    use act_data::numpy;
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = numpy::ImportConfig::new(
        10.0,
        vec![numpy::parse_map("qpos=observation.state").unwrap()],
    );
    cfg.image_storage = ImageStorage::Png;
    let out = tmp.path().join("out");
    let r = numpy::import(&fixtures().join("numpy/episodes"), &out, &cfg).unwrap();
    assert_eq!((r.episodes, r.frames), (2, 16));
    assert_eq!(r.skipped, vec!["notes".to_string()]);
    let exp = load_expected_flat("numpy/expected.safetensors");
    let ds = LeRobotDataset::open(&out).unwrap();
    let frames = DirectFrames::new(&ds, None);
    for (e, ep) in ds.episodes.iter().enumerate() {
        let rows = || ep.dataset_from_index..ep.dataset_to_index;
        for key in ["observation.state", "action", "observation.gripper"] {
            let Expected::F32(_, want) = &exp[&format!("{e}/{key}")] else {
                panic!()
            };
            let got: Vec<f32> = rows()
                .flat_map(|i| ds.numeric[key].row(i).to_vec())
                .collect();
            assert_eq!(&got, want, "episode {e} {key}");
        }
        let Expected::U8(_, want) = &exp[&format!("{e}/observation.images.top")] else {
            panic!()
        };
        let got: Vec<u8> = rows()
            .flat_map(|i| {
                frames
                    .frame("observation.images.top", i)
                    .unwrap()
                    .into_owned()
            })
            .collect();
        assert_eq!(&got, want, "episode {e} camera");
    }
    let e = numpy::import(&fixtures().join("numpy/bad"), &tmp.path().join("bad"), &cfg)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("episode_0.npz") && e.contains("`action`") && e.contains("row 3, column 1"),
        "{e}"
    );
    assert!(!tmp.path().join("bad").exists());
}

/// Seeded mutations of real bags (bit flips, bytes overwritten, lengths inflated to 0xFFFFFFFF,
/// truncation, stretches deleted or repeated) through the whole read path: each gives a result or an error, never a panic.
#[test]
fn mutated_bags_give_errors_not_panics() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(&MAPS);
    let mut rng = act_data::mutate::Mutator::new(29);
    let mut errors = 0;
    let mut total = 0;
    for (input, ext) in [
        ("ros1/ep_000.bag", "bag"),
        ("ros1_compressed/ep_000.bag", "bag"),
        ("ros1_compressed/ep_001.bag", "bag"),
        ("mcap/ep_000.mcap", "mcap"),
        ("mcap/ep_001.mcap", "mcap"),
    ] {
        let original = std::fs::read(fixtures().join("rosbag").join(input)).unwrap();
        for k in 0..400 {
            let b = rng.mutate(&original);
            let path = tmp.path().join(format!("m.{ext}"));
            std::fs::write(&path, &b).unwrap();
            let r = act_data::mutate::no_panic(|| act_data::rosbag::read_episode(&path, &cfg));
            match r {
                // A decoder thread's panic comes back as an error that says so.
                Ok(Err(e)) if e.to_string().contains("panicked") => {
                    panic!("{input}, mutation {k}: {e}")
                }
                Ok(Err(_)) => errors += 1,
                Ok(Ok(_)) => {}
                Err(p) => panic!("{input}, mutation {k}: panicked: {p}"),
            }
            total += 1;
        }
    }
    // Most mutations hit image bytes and still decode; the structural ones must be refused.
    assert!(errors > total / 10, "{errors} of {total} refused");
}

/// Found by `cargo run -p act-data --example fuzz -- --seed 1`: its input 844, an MCAP whose
/// `/cmd` array changes length mid-topic, once slipped past the layout check and panicked in the
/// interpolation. Replayed here (a mutation's draws do not depend on the input it mutates).
#[test]
fn an_array_whose_length_changes_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let original = std::fs::read(fixtures().join("rosbag/mcap/ep_001.mcap")).unwrap();
    let mut rng = act_data::mutate::Mutator::new(1);
    for _ in 0..844 {
        rng.mutate(&original);
    }
    let path = tmp.path().join("m.mcap");
    std::fs::write(&path, rng.mutate(&original)).unwrap();
    let cfg = ImportConfig::new(
        50.0,
        [
            "/joint_states=observation.state",
            "/cmd=action",
            "/wrist/jpeg=observation.images.w",
        ]
        .iter()
        .map(|m| parse_map(m).unwrap())
        .collect(),
    );
    let r = act_data::mutate::no_panic(|| act_data::rosbag::read_episode(&path, &cfg));
    let e = r.expect("no panic").err().expect("an error").to_string();
    assert!(e.contains("the first message has"), "{e}");
}
