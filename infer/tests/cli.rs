//! The act-infer command: `predict` on a LeRobot checkpoint agrees with LeRobot within 1e-4, and
//! `bench --json` prints the promised fields.

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn tensor(path: &Path, key: &str) -> (Vec<usize>, Vec<f32>) {
    act_model::weights::read_safetensors_f32(path)
        .unwrap()
        .remove(key)
        .unwrap()
}

#[test]
fn predict_matches_lerobot() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let out = tmp.path().join("actions.safetensors");
    let st = Command::new(env!("CARGO_BIN_EXE_act-infer"))
        .args(["predict", "--checkpoint", ckpt.to_str().unwrap(), "--input"])
        .arg(ckpt.join("predict_input.safetensors"))
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let (shape, got) = tensor(&out, "action");
    let (want_shape, want) = tensor(&ckpt.join("rollout.safetensors"), "predict.actions");
    assert_eq!(shape, want_shape);
    let err = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        err <= 1e-4,
        "act-infer predict differs from LeRobot by {err}"
    );
}

#[test]
fn bench_json_has_the_promised_fields() {
    let st = Command::new(env!("CARGO_BIN_EXE_act-infer"))
        .args(["bench", "--checkpoint"])
        .arg(fixtures().join("policy_state"))
        .args(["--iters", "2", "--threads", "1", "--json"])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    for k in ["chunk", "select_ensemble", "select_queue"] {
        for f in ["median_ms", "p90_ms", "p99_ms"] {
            assert!(v[k][f].is_number(), "{k}.{f}");
        }
    }
    for k in ["first_call_ms", "peak_rss_mb", "device", "threads"] {
        assert!(!v[k].is_null(), "{k}");
    }
}
