//! scripts/vision-job.sh end to end at a tiny size: a few camera demonstrations from the real
//! simulator, a few dozen training steps in two segments with an evaluation between them, the
//! final evaluations, the curve and the report. Checks that every stage writes its files; success
//! rates belong to the measured runs.

use std::path::Path;
use std::process::Command;

#[test]
fn the_vision_job_runs_every_stage() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    // `cargo test --workspace` builds every package's binaries into one directory.
    let bin = Path::new(env!("CARGO_BIN_EXE_act-eval"))
        .parent()
        .unwrap()
        .to_path_buf();
    for b in ["act-data", "act-train"] {
        assert!(
            bin.join(b).is_file(),
            "{} missing: run the workspace's tests (cargo test --workspace)",
            bin.join(b).display()
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("job");
    let tiny = [
        "policy.dim_model=32",
        "policy.n_heads=2",
        "policy.dim_feedforward=64",
        "policy.n_encoder_layers=1",
        "policy.chunk_size=10",
        "policy.n_action_steps=10",
        "training.batch_size=2",
        "training.warmup_steps=2",
        "training.log_freq=5",
        "training.save_freq=0",
    ]
    .join(" ");
    let o = Command::new("bash")
        .arg(root.join("scripts/vision-job.sh"))
        .env("VISION_BIN", &bin)
        .env("VISION_OUT", &out)
        .env("VISION_SIZE", "24x32")
        .env("VISION_EPISODES", "3")
        .env("VISION_STEPS", "20")
        .env("VISION_SEGMENTS", "2")
        .env("VISION_CURVE_EPISODES", "2")
        .env("VISION_FINAL_EPISODES", "2")
        .env("VISION_QUALITY", "fastest")
        .env("VISION_CURVE_QUALITY", "fastest")
        .env("VISION_MAX_STEPS", "30")
        .env("VISION_SET", tiny)
        .output()
        .expect("run bash");
    assert!(
        o.status.success(),
        "vision-job.sh failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    for f in [
        "demos/meta/info.json",
        "train/metrics.jsonl",
        "curve/step-10/eval.json",
        "eval/eval.json",
        "eval_ensemble/eval.json",
        "report/report.json",
        "report/curve.png",
        "report/curve.jsonl",
        "report/loss.png",
        "report/summary.png",
        "report/summary_ensemble.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // The first segment's evaluation and the two final ones, at the steps trained.
    let points = act_eval::curve::read_points(&out.join("report/curve.jsonl")).unwrap();
    let steps: Vec<u64> = points.iter().map(|p| p.step).collect();
    assert_eq!(steps, [10, 20, 20]);
    assert!(!out.join("curve/step-20").exists());
    assert!(
        points
            .windows(2)
            .all(|w| w[0].train_minutes <= w[1].train_minutes)
    );
    assert!(points[0].train_minutes > 0.0);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["steps"], 20);
    assert_eq!(report["seeds"], "1000-1001");
    for k in ["success_rate_queue", "success_rate_ensemble_0.01"] {
        let r = report[k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&r), "{k} = {r}");
    }
    let metrics = std::fs::read_to_string(out.join("train/metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 4, "{metrics}");
}
