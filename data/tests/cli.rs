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
