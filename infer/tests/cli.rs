//! The act-infer command: `predict` on a LeRobot checkpoint agrees with LeRobot within 1e-4, and
//! `bench --json` prints the promised fields.

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

/// A copy of the `policy_state` checkpoint in `tmp`, for a test to damage.
fn copy_checkpoint(tmp: &Path) -> PathBuf {
    let ckpt = tmp.join("ckpt");
    std::fs::create_dir(&ckpt).unwrap();
    for e in std::fs::read_dir(fixtures().join("policy_state")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, ckpt.join(p.file_name().unwrap())).unwrap();
    }
    ckpt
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
    for k in ["first_call_ms", "peak_rss_mb", "device", "threads", "isa"] {
        assert!(!v[k].is_null(), "{k}");
    }
    assert!(v.get("profile").is_none(), "a profile only with --profile");
}

/// `--profile` adds the op groups of a chunk: the linears' FLOPs, the rest, and a total whose
/// time is the groups' sum; `ACT_RS_MAX_ISA` caps the instruction set the JSON names, and a
/// value it does not know is an error naming it.
#[test]
fn bench_profile_names_the_groups_and_the_isa() {
    let run = |isa: &str| {
        Command::new(env!("CARGO_BIN_EXE_act-infer"))
            .args(["bench", "--checkpoint"])
            .arg(fixtures().join("policy_state"))
            .args(["--iters", "2", "--threads", "1", "--json", "--profile"])
            .env("ACT_RS_MAX_ISA", isa)
            .output()
            .unwrap()
    };
    let st = run("sse");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    assert_eq!(v["isa"], "sse");
    let p = &v["profile"];
    assert_eq!(p["isa"], "sse");
    let rows = p["rows"].as_array().unwrap();
    let row = |g: &str| rows.iter().find(|r| r["group"] == g).cloned();
    let total = row("total").expect("a total row");
    let groups: f64 = rows
        .iter()
        .filter(|r| r["group"] != "total" && !r["group"].as_str().unwrap().starts_with("allocator"))
        .map(|r| r["ms"].as_f64().unwrap())
        .sum();
    assert!((groups - total["ms"].as_f64().unwrap()).abs() < 1e-6 * (1.0 + groups));
    assert!(total["gflop"].as_f64().unwrap() > 0.0, "{total}");
    assert!(row("attention projections").is_some() && row("feed-forward").is_some());
    let bad = run("avx3");
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("ACT_RS_MAX_ISA") && err.contains("avx3"),
        "{err}"
    );
}

/// A checkpoint's config.json is user input: out-of-range or mistyped values are errors that
/// name the file and the field (exit 1), never a panic inside burn (exit 101).
#[test]
fn hostile_config_values_are_errors_not_panics() {
    let src = fixtures().join("policy_state");
    let cases = [
        (
            "dropout",
            serde_json::json!(9223372036854775808u64),
            "`dropout` = 9223372036854776000",
        ),
        (
            "dim_model",
            serde_json::json!(-4),
            "`dim_model` = -4: expected a non-negative integer",
        ),
        (
            "n_heads",
            serde_json::json!(3),
            "not divisible by n_heads 3",
        ),
        ("chunk_size", serde_json::json!(0), "`chunk_size` = 0"),
        (
            "use_vae",
            serde_json::json!("yes"),
            "`use_vae` = \"yes\": expected true or false",
        ),
        (
            "feedforward_activation",
            serde_json::json!("tanh"),
            "feedforward_activation `tanh`",
        ),
    ];
    for (field, value, want) in cases {
        let tmp = tempfile::tempdir().unwrap();
        let ckpt = copy_checkpoint(tmp.path());
        let path = ckpt.join("config.json");
        let mut cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        cfg[field] = value;
        std::fs::write(&path, cfg.to_string()).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_act-infer"))
            .args(["predict", "--checkpoint", ckpt.to_str().unwrap(), "--input"])
            .arg(src.join("predict_input.safetensors"))
            .arg("--output")
            .arg(tmp.path().join("a.safetensors"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{field}: {err}");
        assert!(
            err.contains("config.json") && err.contains(want),
            "{field}: {err}"
        );
    }
}

/// Seeded mutations of a real LeRobot checkpoint's files (config.json, the weights, the
/// normalizer's statistics), through loading and one prediction: each gives a result or an
/// error, never a panic.
#[test]
fn mutated_checkpoints_give_errors_not_panics() {
    use act_data::mutate::{Mutator, refused};
    let src = fixtures().join("policy_state");
    let files = [
        "config.json",
        "model.safetensors",
        "policy_preprocessor_step_3_normalizer_processor.safetensors",
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors",
        "policy_preprocessor.json",
    ];
    let batch =
        act_model::weights::read_safetensors_f32(&src.join("predict_input.safetensors")).unwrap();
    let device = burn::tensor::Device::flex();
    let mut rng = Mutator::new(30);
    let mut errors = 0;
    for k in 0..1000 {
        let tmp = tempfile::tempdir().unwrap();
        let ckpt = copy_checkpoint(tmp.path());
        let file = ckpt.join(files[k % files.len()]);
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, rng.mutate(&bytes)).unwrap();
        let r = refused(|| -> Result<(), act_infer::InferError> {
            let policy = act_infer::Policy::load(&ckpt, &device)?;
            policy.predict_batch(&batch)?;
            Ok(())
        });
        match r {
            Ok(r) => errors += r as usize,
            Err(p) => panic!("{}, mutation {k}: panicked: {p}", files[k % files.len()]),
        }
    }
    assert!(errors > 200, "{errors} of 1000 refused");
}
