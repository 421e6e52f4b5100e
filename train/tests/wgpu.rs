//! Training on the wgpu backend (Mesa's software Vulkan where there is no GPU) against the CPU,
//! through act-train, from one config and seed: the same losses and first-step gradients, a
//! checkpoint that predicts the same on the other device, and an exact resume on wgpu.
//!
//! Both tests compare against one uninterrupted wgpu run ([`wgpu_run`]), trained once per test
//! process: on software Vulkan each wgpu run costs half a minute of both cores.
//!
//!     cargo test -p act-train --features wgpu --test integration wgpu::    # fusion on
//!     BURN_FUSION_MAX_EXPLORATIONS=0 cargo test ... (the same)            # fusion off
#![cfg(feature = "wgpu-backend")]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use act_infer::Policy;
use act_model::weights::read_safetensors_f32;
use act_train::metrics::{self, Record};
use burn::tensor::{Device, DeviceKind};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// configs/test_tiny.toml on one 32x40 camera of a committed fixture, dropout off (the two
/// backends draw different dropout masks; everything else comes from the CPU's seeded streams).
fn train(out: &Path, device: &str, extra: &[&str]) -> Output {
    let cfg = root().join("configs/test_tiny.toml");
    let sets = [
        format!("dataset.path={:?}", root().join("tests/fixtures/v30_mixed")),
        r#"dataset.cameras=["observation.images.wrist"]"#.to_string(),
        format!("dataset.cache_dir={:?}", out.with_extension("cache")),
        format!("output.dir={:?}", out),
        format!("device.kind={device:?}"),
        "policy.dropout=0.0".into(),
        "training.steps=5".into(),
        "training.batch_size=4".into(),
        "training.val_freq=0".into(),
        "training.save_freq=5".into(),
        "training.num_workers=1".into(),
    ];
    let mut args: Vec<String> = vec![
        "--config".into(),
        cfg.display().to_string(),
        "--quiet".into(),
    ];
    for s in sets.iter().map(String::as_str).chain(extra.iter().copied()) {
        if s.starts_with("--") {
            args.push(s.to_string());
        } else {
            args.push("--set".into());
            args.push(s.to_string());
        }
    }
    let o = Command::new(env!("CARGO_BIN_EXE_act-train"))
        .args(&args)
        .output()
        .expect("run act-train");
    assert!(
        o.status.success(),
        "act-train on {device} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn losses(out: &Path) -> Vec<(u64, f64)> {
    metrics::read(&out.join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .filter(|r: &Record| r.split == "train")
        .map(|r| (r.step, r.loss))
        .collect()
}

fn wgpu() -> Device {
    Device::wgpu(DeviceKind::DefaultDevice)
}

/// The largest difference relative to the tensor's largest value, with a floor of 1e-6 on that
/// scale: the decoder's first self-attention has query and key gradients of ~1e-10, zero but
/// for rounding (its values are all equal, so the attention weights do not matter), which are
/// compared absolutely.
fn rel(a: &[f32], b: &[f32]) -> f64 {
    let scale = a.iter().chain(b).fold(0f32, |m, v| m.max(v.abs())) as f64;
    let diff = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) as f64;
    diff / scale.max(1e-6)
}

/// The uninterrupted wgpu run, with its first step's gradients and act-train's doctor at the
/// end (the other wgpu runs skip it): trained by whichever test asks first, the other waiting.
/// Under cargo's scratch directory for this test binary, replaced by each test process.
fn wgpu_run() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("act-train-wgpu-run");
        if dir.exists() {
            std::fs::remove_dir_all(&dir).unwrap();
        }
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("wgpu");
        train(&out, "wgpu", &["--dump-grads=1"]);
        out
    })
}

#[test]
fn a_seed_trains_the_same_on_wgpu_as_on_the_cpu() {
    let tmp = tempfile::tempdir().unwrap();
    let cpu_out = tmp.path().join("cpu");
    train(&cpu_out, "cpu", &["--dump-grads=1"]);
    let gpu_out = wgpu_run().to_path_buf();

    let (a, b) = (losses(&cpu_out), losses(&gpu_out));
    assert_eq!(a.len(), 5);
    for ((s, x), (_, y)) in a.iter().zip(&b) {
        let r = (x - y).abs() / x.abs().max(1e-12);
        assert!(
            r <= 1e-3,
            "step {s}: loss {x} on the CPU, {y} on wgpu ({r:.2e} relative)"
        );
    }

    let (ga, gb) = (
        read_safetensors_f32(&cpu_out.join("grads-step-1.safetensors")).unwrap(),
        read_safetensors_f32(&gpu_out.join("grads-step-1.safetensors")).unwrap(),
    );
    assert_eq!(ga.keys().collect::<Vec<_>>(), gb.keys().collect::<Vec<_>>());
    let mut worst = (0.0, String::new());
    for (k, (shape, va)) in &ga {
        let (sb, vb) = &gb[k];
        assert_eq!(shape, sb, "{k}");
        let r = rel(va, vb);
        if r > worst.0 {
            worst = (r, k.clone());
        }
    }
    eprintln!(
        "first-step gradients: worst {:.2e} relative ({})",
        worst.0, worst.1
    );
    assert!(
        worst.0 <= 1e-3,
        "gradient of {} differs by {:.2e} relative",
        worst.1,
        worst.0
    );

    // Checkpoints cross devices: each run's checkpoint predicts the same on the CPU and wgpu.
    for out in [&cpu_out, &gpu_out] {
        let ckpt = out.join("checkpoints/last");
        let on_cpu = Policy::load(&ckpt, &Device::flex()).unwrap();
        let on_gpu = Policy::load(&ckpt, &wgpu()).unwrap();
        let obs = act_infer::bench::observation(&on_cpu);
        let (x, y) = (
            on_cpu.predict_chunk(&obs).unwrap(),
            on_gpu.predict_chunk(&obs).unwrap(),
        );
        let d = x
            .iter()
            .flatten()
            .zip(y.iter().flatten())
            .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        assert!(
            d <= 1e-4,
            "{}: CPU and wgpu predictions differ by {d}",
            ckpt.display()
        );
    }
}

#[test]
fn resume_on_wgpu_continues_the_same_run() {
    let tmp = tempfile::tempdir().unwrap();
    let part = tmp.path().join("part");
    train(
        &part,
        "wgpu",
        &["training.steps=3", "training.save_freq=3", "--no-doctor"],
    );
    let o = Command::new(env!("CARGO_BIN_EXE_act-train"))
        .args([
            "--resume",
            part.to_str().unwrap(),
            "--quiet",
            "--no-doctor",
            "--set",
            "training.steps=5",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (a, b) = (losses(wgpu_run()), losses(&part));
    assert_eq!(a.len(), 5);
    assert_eq!(b.len(), 5);
    for ((s, x), (_, y)) in a.iter().zip(&b) {
        assert!(
            (x - y).abs() <= 1e-5 * x.abs().max(1.0),
            "step {s}: {x} uninterrupted, {y} resumed"
        );
    }
}
