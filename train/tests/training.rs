//! act-train end to end through its binary (each run in its own process, since the backend RNG is
//! process-wide): the playbook's smoke test, exact resume, Ctrl-C, a NaN stop, config errors and
//! the LeRobot export, on a synthetic dataset written by act-data's writer.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use act_infer::{Observation, Policy};
use act_train::metrics::{self, Record};
use burn::tensor::Device;

fn config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/test_tiny.toml")
}

fn dataset(dir: &Path, episodes: usize) -> PathBuf {
    let p = dir.join("reach");
    act_data::synthetic::write_reach_dataset(&p, episodes, 60).expect("write dataset");
    p
}

fn act_train(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_act-train"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("run act-train")
}

fn run(ds: &Path, out: &Path, extra: &[&str]) -> Output {
    let cfg = config();
    let (d, o) = (
        format!("dataset.path={}", ds.display()),
        format!("output.dir={}", out.display()),
    );
    let mut args = vec![
        "--config",
        cfg.to_str().unwrap(),
        "--quiet",
        "--set",
        &d,
        "--set",
        &o,
    ];
    args.extend_from_slice(extra);
    act_train(&args)
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "act-train failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn train_losses(out: &Path) -> Vec<(u64, f64)> {
    metrics::read(&out.join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .filter(|r: &Record| r.split == "train")
        .map(|r| (r.step, r.loss))
        .collect()
}

/// The playbook's smoke test: 10 episodes, 100 steps of the tiny recipe; the loss falls, the
/// artifacts are there, and the policy's normalized actions stay within [-3, 3].
#[test]
fn smoke_test_learns_and_writes_a_loadable_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 10);
    let out = tmp.path().join("run");
    ok(&run(&ds, &out, &["--set", "dataset.val_fraction=0.2"]));

    let losses = train_losses(&out);
    assert_eq!(losses.len(), 100);
    let mean = |s: &[(u64, f64)]| s.iter().map(|x| x.1).sum::<f64>() / s.len() as f64;
    let (first, last) = (mean(&losses[..20]), mean(&losses[80..]));
    assert!(
        last < 0.5 * first,
        "loss did not fall: first 20 {first}, last 20 {last}"
    );
    let recs = metrics::read(&out.join("metrics.jsonl")).unwrap();
    let val: Vec<&Record> = recs.iter().filter(|r| r.split == "val").collect();
    assert_eq!(
        val.iter().map(|r| r.step).collect::<Vec<_>>(),
        [25, 50, 75, 100]
    );
    assert!(recs.iter().filter(|r| r.split == "train").all(|r| {
        r.grad_norm.is_some_and(f64::is_finite)
            && r.samples_per_s.is_some_and(|s| s > 0.0)
            && r.data_wait.is_some_and(|w| (0.0..=1.0).contains(&w))
            && r.lr == Some(1e-3)
    }));
    let png = std::fs::read(out.join("loss.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    let last = out.join("checkpoints/last");
    assert_eq!(std::fs::read_link(&last).unwrap(), Path::new("000100"));
    assert!(out.join("checkpoints/000050/model.safetensors").is_file());
    for f in act_train::checkpoint::LEROBOT_FILES {
        assert!(last.join(f).is_file(), "{f} missing");
    }
    for f in [
        "stats.json",
        "train_config.toml",
        "training_state/optimizer.safetensors",
    ] {
        assert!(last.join(f).is_file(), "{f} missing");
    }

    // The checkpoint runs in act-infer; its chunks, normalized by the action stats, are in range.
    let policy = Policy::load(&last, &Device::flex()).unwrap();
    let data = act_data::LeRobotDataset::open(&ds).unwrap();
    let stats = data.stats.as_ref().unwrap();
    let a = &stats.0["action"];
    let (state, env) = (
        &data.numeric["observation.state"],
        &data.numeric["observation.environment_state"],
    );
    let mut worst = 0f64;
    for i in (0..data.num_frames()).step_by(37) {
        let obs = Observation {
            state: Some(state.row(i).to_vec()),
            env_state: Some(env.row(i).to_vec()),
            ..Default::default()
        };
        for step in policy.predict_chunk(&obs).unwrap() {
            for (j, x) in step.iter().enumerate() {
                let z = (*x as f64 - a.mean[j]) / (a.std[j] + 1e-8);
                worst = worst.max(z.abs());
            }
        }
    }
    assert!(worst <= 3.0, "a normalized action reached {worst}");
}

/// A run of N steps, and a run of N/2 steps resumed to N, give identical losses at every step.
#[test]
fn resume_continues_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 4);
    // 4 x 60 frames / batch 8 = 30 batches an epoch: 40 steps cross an epoch boundary.
    let common = [
        "--set",
        "training.val_freq=0",
        "--set",
        "training.save_freq=0",
    ];
    let full = tmp.path().join("full");
    let mut a = common.to_vec();
    a.extend(["--set", "training.steps=40"]);
    ok(&run(&ds, &full, &a));
    let half = tmp.path().join("half");
    let mut b = common.to_vec();
    b.extend(["--set", "training.steps=20"]);
    ok(&run(&ds, &half, &b));
    ok(&act_train(&[
        "--resume",
        half.to_str().unwrap(),
        "--quiet",
        "--set",
        "training.steps=40",
    ]));
    let (x, y) = (train_losses(&full), train_losses(&half));
    assert_eq!(x.len(), 40);
    assert_eq!(x, y, "resumed losses differ");
    // Resuming without new steps changes nothing; a run directory that holds a run is refused.
    let again = run(&ds, &half, &[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
}

/// A cosine run trained in segments (`--until 15`, `--resume --until 30`, `--resume`) is the
/// uninterrupted run: the schedule spans training.steps whatever the segment.
#[test]
fn segments_train_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 4);
    let common = [
        "--set",
        "training.val_freq=0",
        "--set",
        "training.save_freq=0",
        "--set",
        "training.steps=40",
        "--set",
        "training.schedule=\"cosine\"",
        "--set",
        "training.warmup_steps=5",
    ];
    let full = tmp.path().join("full");
    ok(&run(&ds, &full, &common));
    let seg = tmp.path().join("seg");
    let mut a = common.to_vec();
    a.extend(["--until", "15"]);
    let first = run(&ds, &seg, &a);
    ok(&first);
    assert!(
        String::from_utf8_lossy(&first.stdout).contains("paused at step 15 of 40"),
        "{}",
        String::from_utf8_lossy(&first.stdout)
    );
    let s = seg.to_str().unwrap();
    ok(&act_train(&["--resume", s, "--quiet", "--until", "30"]));
    assert_eq!(train_losses(&seg).len(), 30);
    ok(&act_train(&["--resume", s, "--quiet"]));
    assert_eq!(
        train_losses(&full),
        train_losses(&seg),
        "segmented losses differ"
    );
}

/// Ctrl-C saves a checkpoint and exits; the run can then be resumed.
#[test]
fn interrupt_saves_a_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 4);
    let out = tmp.path().join("run");
    let cfg = config();
    let child = Command::new(env!("CARGO_BIN_EXE_act-train"))
        .args(["--config", cfg.to_str().unwrap(), "--quiet"])
        .args(["--set", &format!("dataset.path={}", ds.display())])
        .args(["--set", &format!("output.dir={}", out.display())])
        .args([
            "--set",
            "training.steps=100000",
            "--set",
            "training.save_freq=0",
        ])
        .env("RUST_BACKTRACE", "0")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let metrics = out.join("metrics.jsonl");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&metrics).map_or(true, |s| s.lines().count() < 3) {
        assert!(t0.elapsed().as_secs() < 120, "training never started");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let o = child.wait_with_output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let state = act_train::checkpoint::read_state(&out.join("checkpoints/last")).unwrap();
    assert!(state.step >= 3 && state.step < 100000);
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
}

#[test]
fn a_diverging_loss_stops_with_the_step_and_last_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 4);
    let out = tmp.path().join("run");
    let o = run(
        &ds,
        &out,
        &[
            "--set",
            "training.lr=1e30",
            "--set",
            "training.save_freq=1",
            "--set",
            "training.val_freq=0",
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("step ") && err.contains("Last good checkpoint"),
        "{err}"
    );
    assert!(err.contains("checkpoints/0000"), "{err}");
}

#[test]
fn config_errors_name_the_key_and_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.toml");
    std::fs::write(
        &bad,
        "[dataset]\npath = \"x\"\n[training]\nlearning_rate = 1e-4\n[output]\ndir = \"o\"\n",
    )
    .unwrap();
    let o = act_train(&["--config", bad.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("learning_rate"),
        "{err}"
    );
    let o = act_train(&[
        "--config",
        bad.to_str().unwrap(),
        "--set",
        "training.learning_rate",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("section.key=value"));
    // A dataset without stats.json is named, with the command that writes it.
    let ds = dataset(tmp.path(), 2);
    std::fs::remove_file(ds.join("meta/stats.json")).unwrap();
    let o = run(&ds, &tmp.path().join("run"), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("stats.json") && err.contains("act-data stats"),
        "{err}"
    );
}

/// `act-train export` writes the directory LeRobot loads; act-infer gives the same actions from it
/// as from the checkpoint (tests/interop/check_exported_policy.py checks LeRobot itself).
#[test]
fn export_lerobot_round_trips() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 2);
    let out = tmp.path().join("run");
    ok(&run(
        &ds,
        &out,
        &["--set", "training.steps=5", "--set", "training.val_freq=0"],
    ));
    let exported = tmp.path().join("exported");
    ok(&act_train(&[
        "export",
        out.to_str().unwrap(),
        "--format",
        "lerobot",
        exported.to_str().unwrap(),
    ]));
    let names: std::collections::BTreeSet<String> = std::fs::read_dir(&exported)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), act_train::checkpoint::LEROBOT_FILES.len());
    let device = Device::flex();
    let (a, b) = (
        Policy::load(&out.join("checkpoints/last"), &device).unwrap(),
        Policy::load(&exported, &device).unwrap(),
    );
    let obs = Observation {
        state: Some(vec![0.1; 14]),
        env_state: Some(vec![0.1, 0.5, 0.05, 1.0, 0.0, 0.0, 0.0]),
        ..Default::default()
    };
    assert_eq!(
        a.predict_chunk(&obs).unwrap(),
        b.predict_chunk(&obs).unwrap()
    );
    // Exporting over an existing directory is refused.
    let again = act_train(&["export", out.to_str().unwrap(), exported.to_str().unwrap()]);
    assert!(!again.status.success());
}

/// A disk that fills while training (a real tmpfs; skipped where mounting is not allowed): the
/// next checkpoint fails with its path and "no space left", the one before stays whole and
/// loads, no half-written checkpoint is left, and `--resume` once space is freed finishes the
/// run as the uninterrupted one.
#[test]
fn a_full_disk_loses_no_checkpoint_and_resume_finishes_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 4);
    let common = [
        "--set",
        "training.val_freq=0",
        "--set",
        "training.save_freq=10",
        "--set",
        "training.steps=30",
    ];
    let whole = tmp.path().join("whole");
    ok(&run(&ds, &whole, &common));
    let Some(fs) = act_data::tmpfs::Tmpfs::mount(64 << 20) else {
        return;
    };
    let out = fs.path().join("run");
    let mut first = common.to_vec();
    first.extend(["--until", "10"]);
    ok(&run(&ds, &out, &first));
    let ckpts = out.join("checkpoints");
    let size = act_data::tmpfs::bytes_under(&ckpts.join("000010"));
    let filler = fs.fill(size / 2).unwrap();
    let o = act_train(&["--resume", out.to_str().unwrap(), "--quiet"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "training went on on a full disk");
    assert!(
        act_data::tmpfs::says_disk_full(&err) && err.contains(fs.path().to_str().unwrap()),
        "the error must name the path and the full disk: {err}"
    );
    assert_eq!(
        std::fs::read_link(ckpts.join("last")).unwrap(),
        Path::new("000010")
    );
    let mut names: Vec<String> = std::fs::read_dir(&ckpts)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["000010", "last"],
        "a half-written checkpoint is left"
    );
    Policy::load(&ckpts.join("last"), &Device::flex()).expect("the last checkpoint loads");
    std::fs::remove_file(filler).unwrap();
    ok(&act_train(&["--resume", out.to_str().unwrap(), "--quiet"]));
    assert_eq!(train_losses(&whole), train_losses(&out));
}

/// `act-train doctor ... --json`: its report, and its exit code.
fn doctor(args: &[&str]) -> (serde_json::Value, Option<i32>) {
    let mut a = vec!["doctor", "--json", "--frames", "48"];
    a.extend_from_slice(args);
    let o = act_train(&a);
    let v = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "doctor printed no JSON ({e}): {}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        )
    });
    (v, o.status.code())
}

fn check<'a>(report: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    report["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["check"] == name)
        .unwrap_or_else(|| panic!("no `{name}` check in {report}"))
}

/// A copy of checkpoint `src` at `dst` with `edit` applied to its weights.
fn broken(src: &Path, dst: &Path, edit: impl Fn(&mut act_model::weights::Named)) -> PathBuf {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, dst.join(p.file_name().unwrap())).unwrap();
        }
    }
    let w = dst.join("model.safetensors");
    let mut named = act_model::weights::read_safetensors_f32(&w).unwrap();
    edit(&mut named);
    act_model::weights::write_safetensors_f32(&w, &named, None).unwrap();
    dst.to_path_buf()
}

fn scale(named: &mut act_model::weights::Named, key: &str, by: f32) {
    let (_, v) = named.get_mut(key).unwrap_or_else(|| panic!("no {key}"));
    v.iter_mut().for_each(|x| *x *= by);
}

/// The doctor on a trained run names what it sees, and each checkpoint broken on purpose flips
/// exactly the check for its failure: a zeroed latent projection (KL 0), a scaled one (KL far
/// above 5), a zeroed action head (constant actions: exit 1), a zeroed state projection (blind
/// to that input).
#[test]
fn doctor_names_each_broken_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path(), 10);
    let out = tmp.path().join("run");
    ok(&run(
        &ds,
        &out,
        &[
            "--set",
            "dataset.val_fraction=0.2",
            "--set",
            "training.steps=300",
        ],
    ));
    // Training ran the doctor at its end.
    let at_end: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("doctor.json")).unwrap()).unwrap();
    let (healthy, code) = doctor(&[out.to_str().unwrap()]);
    assert_eq!(at_end["checks"].as_array().unwrap().len(), 7, "{at_end}");
    assert_eq!(code, Some(0), "{healthy}");
    // The synthetic state follows the action one step behind, so the policy reads it (and, as
    // the doctor also reports, it learns to ignore the environment state).
    for name in ["action_spread", "input_use.observation.state"] {
        assert_eq!(check(&healthy, name)["status"], "ok", "{name}: {healthy}");
    }
    // 10 episodes: too few demonstrations.
    assert_eq!(check(&healthy, "dataset_size")["status"], "warn");
    assert_eq!(check(&healthy, "dataset_size")["value"], 10.0);
    for name in ["kl", "val_loss", "undertrained"] {
        check(&healthy, name);
    }
    assert_eq!(healthy["frames"].as_array().unwrap().len(), 48);

    let last = out.join("checkpoints/last");
    let d = ds.to_str().unwrap();
    // LeRobot's own checkpoint (tests/fixtures/policy_state: random weights, the same features).
    let lerobot = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/policy_state");
    let (r, _) = doctor(&["--checkpoint", lerobot.to_str().unwrap(), "--dataset", d]);
    assert!(
        check(&r, "kl")["value"]
            .as_f64()
            .is_some_and(f64::is_finite),
        "{r}"
    );
    check(&r, "input_use.observation.environment_state");
    let run_broken = |name: &str, edit: &dyn Fn(&mut act_model::weights::Named)| {
        let c = broken(&last, &tmp.path().join(name), edit);
        doctor(&["--checkpoint", c.to_str().unwrap(), "--dataset", d])
    };
    let latent = [
        "model.vae_encoder_latent_output_proj.weight",
        "model.vae_encoder_latent_output_proj.bias",
    ];
    let (r, _) = run_broken("kl0", &|n| latent.iter().for_each(|k| scale(n, k, 0.0)));
    let kl = check(&r, "kl");
    assert_eq!(
        (kl["status"].as_str(), kl["value"].as_f64()),
        (Some("warn"), Some(0.0)),
        "{kl}"
    );
    assert!(kl["message"].as_str().unwrap().contains("carries nothing"));
    let (r, _) = run_broken("kl_high", &|n| {
        scale(n, latent[0], 30.0);
        n.get_mut(latent[1])
            .unwrap()
            .1
            .iter_mut()
            .for_each(|b| *b = 3.0);
    });
    let kl = check(&r, "kl");
    assert!(
        kl["status"] == "warn" && kl["value"].as_f64().unwrap() > 5.0,
        "{kl}"
    );
    assert!(
        kl["message"]
            .as_str()
            .unwrap()
            .contains("zero at inference")
    );
    let (r, code) = run_broken("constant", &|n| scale(n, "model.action_head.weight", 0.0));
    assert_eq!(check(&r, "action_spread")["status"], "fail", "{r}");
    assert_eq!(code, Some(1));
    let state = [
        "model.encoder_robot_state_input_proj.weight",
        "model.encoder_robot_state_input_proj.bias",
    ];
    let (r, _) = run_broken("blind", &|n| state.iter().for_each(|k| scale(n, k, 0.0)));
    let c = check(&r, "input_use.observation.state");
    assert_eq!(c["status"], "warn", "{c}");
    assert!(c["value"].as_f64().unwrap() < 1e-6, "{c}");
}
