//! The act-data command on the committed fixtures.

use std::path::PathBuf;
use std::process::Command;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures")
        .join(name)
}

fn act_data(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_act-data"))
        .args(args)
        .output()
        .expect("runs")
}

fn copy(name: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dst = tmp.path().join(name);
    let st = Command::new("cp")
        .arg("-r")
        .arg(fixture(name))
        .arg(&dst)
        .status()
        .unwrap();
    assert!(st.success());
    (tmp, dst)
}

#[test]
fn info_json_reports_the_dataset() {
    let out = act_data(&["info", fixture("v30_mixed").to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["codebase_version"], "v3.0");
    assert_eq!(v["episodes"], 3);
    assert_eq!(v["frames"], 39);
    assert_eq!(v["fps"], 10.0);
    assert_eq!(
        v["cameras"],
        serde_json::json!(["observation.images.top", "observation.images.wrist"])
    );
    assert_eq!(
        v["tasks"],
        serde_json::json!(["pick the cube", "place the cube"])
    );
    let text = act_data(&["info", fixture("v21_video").to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("v2.1"));
}

#[test]
fn stats_write_then_validate_passes_and_a_wrong_stat_fails() {
    let (_t, dir) = copy("v30_state");
    let d = dir.to_str().unwrap();
    let out = act_data(&["stats", d, "--write"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = act_data(&["validate", d]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("PASS"), "{text}");
    // Shift one stored mean: that dimension must fail, and the exit code say so.
    let p = dir.join("meta/stats.json");
    let mut s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let m = s["action"]["mean"][3].as_f64().unwrap();
    s["action"]["mean"][3] = serde_json::json!(m + 0.5);
    std::fs::write(&p, s.to_string()).unwrap();
    let out = act_data(&["validate", d, "--json"]);
    assert_eq!(out.status.code(), Some(1));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["pass"], false);
    assert_eq!(r["dims"][3]["pass"], false);
    assert_eq!(r["dims"][2]["pass"], true);
}

#[test]
fn sample_writes_the_training_sample() {
    let tmp = tempfile::tempdir().unwrap();
    let out_path = tmp.path().join("s.safetensors");
    let out = act_data(&[
        "sample",
        fixture("v30_mixed").to_str().unwrap(),
        "--index",
        "15",
        "--chunk-size",
        "10",
        "--out",
        out_path.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&out_path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(st.tensor("action").unwrap().shape(), &[10, 6]);
    // Frame 15 is frame 3 of episode 1 (7 frames): actions 3..6 are real, 4 more are padding.
    let pad = st.tensor("action_is_pad").unwrap();
    assert_eq!(pad.data(), &[0, 0, 0, 0, 1, 1, 1, 1, 1, 1]);
    assert_eq!(
        st.tensor("observation.images.top").unwrap().shape(),
        &[3, 64, 80]
    );
    assert_eq!(
        st.tensor("observation.images.wrist").unwrap().shape(),
        &[3, 32, 40]
    );
}

#[test]
fn plot_writes_a_png() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("chunks.png");
    let out = act_data(&[
        "plot",
        fixture("v30_mixed").to_str().unwrap(),
        "--episode",
        "2",
        "--chunks",
        "3",
        "--chunk-size",
        "8",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&png).unwrap();
    assert!(img.width() >= 800 && img.height() >= 400);
}

#[test]
fn errors_name_the_file_and_exit_nonzero() {
    let out = act_data(&["info", "/nonexistent/dataset"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/dataset/meta/info.json"));
}

#[test]
fn audit_reports_clean_fixture_and_writes_the_report_beside_it() {
    let (_t, dir) = copy("v30_mixed");
    let out = act_data(&["audit", dir.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["flagged_fraction"], 0.0);
    assert_eq!(v["episodes"].as_array().unwrap().len(), 3);
    assert!(dir.with_file_name("v30_mixed.audit.json").exists());
    // A nominal length the episodes do not have flags them, and the exit code says so.
    let out = act_data(&["audit", dir.to_str().unwrap(), "--expected-frames", "40"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stdout).contains("count"));
}

#[test]
fn convert_aloha_hdf5_writes_a_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("aloha");
    let out = act_data(&[
        "convert",
        "--from",
        "aloha-hdf5",
        fixture("aloha_hdf5").to_str().unwrap(),
        out_dir.to_str().unwrap(),
        "--task",
        "transfer the cube",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info = act_data(&["info", out_dir.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(v["frames"], 29);
    assert_eq!(v["fps"], 50.0);
    assert_eq!(v["tasks"], serde_json::json!(["transfer the cube"]));
}

#[test]
fn rlds_convert_and_export_through_the_command() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("imported");
    let out = act_data(&[
        "convert",
        "--from",
        "rlds",
        fixture("rlds_tfds").to_str().unwrap(),
        ds.to_str().unwrap(),
        "--png",
        "--map",
        "steps/observation/wrist_image=",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["episodes"], 3);
    assert_eq!(v["frames"], 22);
    assert!(
        v["skipped"]
            .as_array()
            .unwrap()
            .contains(&serde_json::json!("steps/observation/wrist_image")),
        "{v}"
    );
    let rlds = tmp.path().join("rlds");
    let out = act_data(&[
        "export",
        "--to",
        "rlds",
        ds.to_str().unwrap(),
        rlds.to_str().unwrap(),
        "--image-format",
        "jpeg",
        "--name",
        "my_robot",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(rlds.join("my_robot-train.tfrecord-00000-of-00001").exists());
    let features = std::fs::read_to_string(rlds.join("features.json")).unwrap();
    assert!(features.contains("\"jpeg\"") && !features.contains("wrist_image"));
    // An unknown step key in --map is an error naming it.
    let out = act_data(&[
        "convert",
        "--from",
        "rlds",
        fixture("rlds_tfds").to_str().unwrap(),
        tmp.path().join("x").to_str().unwrap(),
        "--map",
        "observation/joints=observation.state",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("steps/observation/joints") && err.contains("features.json"),
        "{err}"
    );
}

#[test]
fn topics_and_rosbag_convert_through_the_command() {
    let bag = fixture("rosbag/ros2_sqlite3/ep_000");
    let out = act_data(&["topics", bag.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let topics = v[0]["topics"].as_array().unwrap();
    let js = topics
        .iter()
        .find(|t| t["topic"] == "/joint_states")
        .unwrap();
    assert_eq!(js["msgtype"], "sensor_msgs/msg/JointState");
    assert_eq!(
        (js["messages"].as_u64(), js["header"].as_bool()),
        (Some(51), Some(true))
    );
    assert!((js["rate_hz"].as_f64().unwrap() - 50.0).abs() < 0.5);
    let status = topics.iter().find(|t| t["topic"] == "/status").unwrap();
    assert_eq!(
        (status["header"].as_bool(), status["supported"].as_bool()),
        (Some(false), Some(false))
    );

    // No --map: the topics, what to map, and no dataset.
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    let args = [
        "convert",
        "--from",
        "rosbag",
        bag.to_str().unwrap(),
        ds.to_str().unwrap(),
        "--fps",
        "50",
    ];
    let out = act_data(&args);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stdout).contains("/joint_states"));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--map TOPIC[.FIELD]=FEATURE"));
    assert!(!ds.exists());

    let mut args = args.to_vec();
    args.extend([
        "--map",
        "/joint_states=observation.state",
        "--map",
        "/cmd=action",
        "--json",
    ]);
    let out = act_data(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["episodes"], 1);
    assert_eq!(r["mapping"][1]["stamp"], "log");
    assert!(tmp.path().join("ds.convert.json").exists());
    let info = act_data(&["info", ds.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(
        v["features"]["observation.state"]["shape"],
        serde_json::json!([3])
    );
}

/// Runs one act-data command whose output is `out` (its path inside `{dir}`), three ways:
/// onto a roomy disk (to learn the output's size), onto a full tmpfs with half that size free,
/// and onto the same tmpfs once the space is freed. On the full disk it must fail, say "no space
/// left" and name a path on that disk, and leave nothing behind; with space it must succeed.
fn full_disk_loses_nothing(what: &str, args: &[&str], out: &str) {
    let roomy = tempfile::tempdir().unwrap();
    let run = |dir: &std::path::Path| {
        let args: Vec<String> = args
            .iter()
            .map(|a| a.replace("{dir}", dir.to_str().unwrap()))
            .collect();
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        act_data(&args)
    };
    let ok = run(roomy.path());
    assert!(
        ok.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let size = act_data::tmpfs::bytes_under(&roomy.path().join(out));
    assert!(size > 0, "{what}: wrote nothing");
    let Some(fs) = act_data::tmpfs::Tmpfs::mount(size * 2 + (1 << 20)) else {
        return;
    };
    let filler = fs.fill(size / 2).unwrap();
    let full = run(fs.path());
    let err = String::from_utf8_lossy(&full.stderr);
    assert!(!full.status.success(), "{what}: succeeded on a full disk");
    assert!(
        act_data::tmpfs::says_disk_full(&err) && err.contains(fs.path().to_str().unwrap()),
        "{what}: the error must name the path and the full disk: {err}"
    );
    assert_eq!(
        err.matches("os error 28").count(),
        1,
        "{what}: the cause is said once: {err}"
    );
    assert_eq!(
        fs.contents(),
        Vec::<PathBuf>::new(),
        "{what}: left behind on the full disk"
    );
    std::fs::remove_file(filler).unwrap();
    let freed = run(fs.path());
    assert!(
        freed.status.success(),
        "{what}, with the space freed: {}",
        String::from_utf8_lossy(&freed.stderr)
    );
    assert!(act_data::tmpfs::bytes_under(&fs.path().join(out)) > 0);
}

/// Every importer, the RLDS export, the fixed copies of validate and audit, and the sample and
/// plot files, onto a real full filesystem (a tmpfs; skipped where mounting is not allowed).
#[test]
fn a_full_disk_fails_every_writer_cleanly() {
    let fx = |name: &str| fixture(name).to_str().unwrap().to_string();
    let (aloha, rlds, bag, npz, mixed, state) = (
        fx("aloha_hdf5"),
        fx("rlds_tfds"),
        fx("rosbag/ros2_sqlite3/ep_000"),
        fx("numpy/episodes"),
        fx("v30_mixed"),
        fx("v30_state"),
    );
    // audit writes its report beside the dataset: a copy, not the fixture.
    let (_t, audited) = copy("v30_mixed");
    let audited = audited.to_str().unwrap();
    let cases: Vec<(&str, Vec<&str>, &str)> = vec![
        (
            "convert --from aloha-hdf5",
            vec!["convert", "--from", "aloha-hdf5", &aloha, "{dir}/ds"],
            "ds",
        ),
        (
            "convert --from rlds",
            vec!["convert", "--from", "rlds", &rlds, "{dir}/ds", "--png"],
            "ds",
        ),
        (
            "convert --from rosbag",
            vec![
                "convert",
                "--from",
                "rosbag",
                &bag,
                "{dir}/ds",
                "--fps",
                "50",
                "--map",
                "/joint_states=observation.state",
                "--map",
                "/cmd=action",
            ],
            "ds",
        ),
        (
            "convert --from numpy",
            vec![
                "convert",
                "--from",
                "numpy",
                &npz,
                "{dir}/ds",
                "--fps",
                "10",
                "--map",
                "qpos=observation.state",
            ],
            "ds",
        ),
        (
            "export --to rlds",
            vec!["export", "--to", "rlds", &mixed, "{dir}/rlds"],
            "rlds",
        ),
        (
            "validate --fix --clip",
            vec!["validate", &state, "--fix", "{dir}/fixed", "--clip", "3"],
            "fixed",
        ),
        (
            "audit --fix",
            vec!["audit", audited, "--fix", "{dir}/fixed", "--resample", "10"],
            "fixed",
        ),
        (
            "sample",
            vec![
                "sample",
                &mixed,
                "--index",
                "3",
                "--out",
                "{dir}/s.safetensors",
            ],
            "s.safetensors",
        ),
        (
            "plot",
            vec!["plot", &mixed, "--episode", "0", "--out", "{dir}/p.png"],
            "p.png",
        ),
    ];
    for (what, args, out) in cases {
        full_disk_loses_nothing(what, &args, out);
    }
}

/// Statistics written into a dataset on a full disk: the error names meta/stats.json and the
/// disk, and the dataset keeps its old statistics and still opens.
#[test]
fn stats_on_a_full_disk_keep_the_old_ones() {
    let Some(fs) = act_data::tmpfs::Tmpfs::mount(8 << 20) else {
        return;
    };
    let ds = fs.path().join("v30_state");
    let st = Command::new("cp")
        .arg("-r")
        .arg(fixture("v30_state"))
        .arg(&ds)
        .status()
        .unwrap();
    assert!(st.success());
    let stats = ds.join("meta/stats.json");
    let old = std::fs::read(&stats).unwrap();
    // Stale statistics, so that the new ones differ and must be written in full.
    std::fs::write(
        &stats,
        String::from_utf8(old.clone()).unwrap().replace("0.", "1."),
    )
    .unwrap();
    let stale = std::fs::read(&stats).unwrap();
    fs.fill(0).unwrap();
    let out = act_data(&["stats", ds.to_str().unwrap(), "--write"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "stats --write succeeded on a full disk"
    );
    assert!(
        act_data::tmpfs::says_disk_full(&err) && err.contains("stats.json"),
        "{err}"
    );
    assert_eq!(std::fs::read(&stats).unwrap(), stale);
    let before: Vec<_> = std::fs::read_dir(ds.join("meta"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(
        before.iter().all(|n| !n.to_string_lossy().starts_with('.')),
        "a temp file left in meta/: {before:?}"
    );
    let info = act_data(&["info", ds.to_str().unwrap()]);
    assert!(info.status.success());
}

/// The ALOHA conversion reads each file through `act-data read-hdf5` in a process of its own;
/// what it streams back is the file as read in this process, value for value.
#[test]
fn hdf5_episodes_read_in_their_own_process_are_the_same() {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_act-data"));
    let tmp = tempfile::tempdir().unwrap();
    let convert = |reader: Option<PathBuf>, out: &str| {
        let cfg = act_data::aloha::ConvertConfig {
            image_storage: act_data::writer::ImageStorage::Png,
            reader,
            ..Default::default()
        };
        let out = tmp.path().join(out);
        act_data::aloha::convert(&fixture("aloha_hdf5"), &out, &cfg).unwrap();
        act_data::LeRobotDataset::open(&out).unwrap()
    };
    let (a, b) = (convert(None, "here"), convert(Some(exe), "apart"));
    assert_eq!(a.num_frames(), b.num_frames());
    for key in ["observation.state", "observation.velocity", "action"] {
        let rows = |d: &act_data::LeRobotDataset| {
            (0..d.num_frames())
                .flat_map(|i| d.numeric[key].row(i).to_vec())
                .collect::<Vec<f32>>()
        };
        assert!(rows(&a) == rows(&b), "{key} differs");
    }
    // The frames too: PNG storage keeps them in the data file, written the same way.
    let rel = "data/chunk-000/file-000.parquet";
    let (x, y) = (
        std::fs::read(tmp.path().join("here").join(rel)).unwrap(),
        std::fs::read(tmp.path().join("apart").join(rel)).unwrap(),
    );
    assert!(x == y, "{rel} differs");
}

/// 1,000 seeded mutations of a real ALOHA episode (bit flips, bytes overwritten, lengths
/// inflated, cuts, repeats), read as `act-data convert` reads them: each is read or refused with
/// an error naming the file, never a crash of the caller. libhdf5 itself segfaults on some;
/// those come back as errors that say so. A dataset that declares more than the file can
/// hold is refused before it is allocated.
#[test]
fn mutated_hdf5_episodes_give_errors_not_crashes() {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_act-data"));
    let original = std::fs::read(fixture("aloha_hdf5/episode_0.hdf5")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let mut rng = act_data::mutate::Mutator::new(32);
    let inputs: Vec<Vec<u8>> = (0..1000).map(|_| rng.mutate(&original)).collect();
    let results: Vec<(usize, Result<bool, String>)> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..4)
            .map(|w| {
                let (inputs, exe, dir) = (&inputs, &exe, tmp.path());
                s.spawn(move || {
                    (w..inputs.len())
                        .step_by(4)
                        .map(|k| {
                            let path = dir.join(format!("m{k}.hdf5"));
                            std::fs::write(&path, &inputs[k]).unwrap();
                            let r = act_data::mutate::no_panic(|| {
                                act_data::aloha::episode_frames(&path, Some(exe))
                            })
                            .map(|r| match r {
                                Ok(_) => false,
                                Err(e) => {
                                    let e = e.to_string();
                                    assert!(e.contains(&format!("m{k}.hdf5")), "{k}: {e}");
                                    true
                                }
                            });
                            (k, r)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap())
            .collect()
    });
    let mut refused = 0;
    for (k, r) in results {
        match r {
            Ok(true) => refused += 1,
            Ok(false) => {}
            Err(p) => panic!("mutation {k} panicked: {p}"),
        }
    }
    // Most mutations land in image bytes and still read; the structural ones must be refused.
    assert!(refused > 100, "{refused} of 1000 refused");
}

/// An episode on which libhdf5 1.10.8 segfaults in its attribute decoder (input 5318 of
/// `cargo run -p act-data --example fuzz -- --seed 3`, a mutation of the ALOHA fixture): the
/// conversion reads it in a process of its own, so it is an error naming the file, not a crash.
#[test]
fn an_episode_that_crashes_libhdf5_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("out");
    let dir = fixture("aloha_hdf5_bad/crashes_libhdf5");
    let out = act_data(&[
        "convert",
        "--from",
        "aloha-hdf5",
        dir.to_str().unwrap(),
        out_dir.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("episode_0.hdf5"), "{err}");
    assert!(!out_dir.exists());
}
