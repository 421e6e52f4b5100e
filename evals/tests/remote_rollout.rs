//! `act-eval rollout --server`: the same checkpoint and seeds through `act-infer serve` give the
//! in-process rollout's per-episode results, down to the executed actions' fingerprint. The
//! checkpoint is LeRobot's state-only fixture (joint state 14, object pose 7, action 14).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

fn checkpoint() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/policy_state")
}

/// act-infer, built beside act-eval by `cargo test --workspace`.
fn act_infer() -> PathBuf {
    let p = Path::new(env!("CARGO_BIN_EXE_act-eval")).with_file_name("act-infer");
    assert!(
        p.exists(),
        "{} is missing: cargo build -p act-infer",
        p.display()
    );
    p
}

struct Server(Child, String);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn serve(extra: &[&str]) -> Server {
    let mut child = Command::new(act_infer())
        .args(["serve", "--port", "0", "--checkpoint"])
        .arg(checkpoint())
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let _ = BufReader::new(stdout).read_line(&mut line);
        let _ = tx.send(line);
    });
    let line = rx.recv_timeout(Duration::from_secs(120)).unwrap();
    let url = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap()
        .to_string();
    Server(child, url)
}

/// The per-episode results of one `act-eval rollout` (5 episodes of 120 steps).
fn rollout(args: &[&str], out: &Path) -> serde_json::Value {
    let st = Command::new(env!("CARGO_BIN_EXE_act-eval"))
        .args([
            "rollout",
            "--task",
            "transfer_cube",
            "--episodes",
            "5",
            "--seed",
            "1000",
        ])
        .args(["--max-steps", "120", "--out"])
        .arg(out)
        .args(args)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "act-eval rollout {args:?}");
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("eval.json")).unwrap()).unwrap();
    j["episodes"].clone()
}

#[test]
fn remote_rollout_matches_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = checkpoint();
    let ckpt = ckpt.to_str().unwrap();
    let local = rollout(&["--checkpoint", ckpt], &dir.path().join("local"));
    assert_eq!(local.as_array().unwrap().len(), 5);
    // A chunk-mode server: the client runs the checkpoint's action queue.
    let s = serve(&[]);
    let remote = rollout(&["--server", &s.1], &dir.path().join("remote"));
    assert_eq!(remote, local);

    // LeRobot's temporal ensembling, on a step-mode server against in process.
    let local = rollout(
        &["--checkpoint", ckpt, "--ensemble", "0.01"],
        &dir.path().join("local-e"),
    );
    let s = serve(&["--mode", "step", "--ensemble", "0.01"]);
    let remote = rollout(&["--server", &s.1], &dir.path().join("remote-e"));
    assert_eq!(remote, local);
    let fingerprints: std::collections::BTreeSet<_> = local
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["action_fingerprint"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        fingerprints.len(),
        5,
        "five seeds, five different action sequences"
    );
}

/// An eval report and its video onto a full disk (a real tmpfs; skipped where mounting is not
/// allowed): the rollout fails naming the path and the full disk, and every file it leaves is
/// whole (no half-written report, video or plot); with the space freed it writes them all.
#[test]
fn a_full_disk_leaves_no_half_written_report_or_video() {
    let ckpt = checkpoint();
    let run = |out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_act-eval"))
            .args(["rollout", "--task", "transfer_cube", "--episodes", "1"])
            .args(["--max-steps", "30", "--videos", "1", "--checkpoint"])
            .arg(&ckpt)
            .arg("--out")
            .arg(out)
            .stdout(Stdio::null())
            .output()
            .unwrap()
    };
    let roomy = tempfile::tempdir().unwrap();
    let ok = run(roomy.path());
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let written = act_data::tmpfs::files_under(roomy.path());
    assert!(written.iter().any(|p| p.ends_with("eval.json")));
    assert!(
        written
            .iter()
            .any(|p| p.extension().is_some_and(|e| e == "mp4"))
    );
    let size = act_data::tmpfs::bytes_under(roomy.path());
    let Some(fs) = act_data::tmpfs::Tmpfs::mount(size * 2 + (1 << 20)) else {
        return;
    };
    let out = fs.path().join("eval");
    let filler = fs.fill(size / 2).unwrap();
    let full = run(&out);
    let err = String::from_utf8_lossy(&full.stderr);
    assert!(
        !full.status.success(),
        "the rollout succeeded on a full disk"
    );
    assert!(
        act_data::tmpfs::says_disk_full(&err) && err.contains(fs.path().to_str().unwrap()),
        "the error must name the path and the full disk: {err}"
    );
    // What was written before the disk filled is whole: a report that parses, files that are
    // byte for byte the roomy run's (the rollout is seeded).
    for rel in fs.contents() {
        let p = fs.path().join(&rel);
        if !p.is_file() {
            continue;
        }
        let rel = rel
            .strip_prefix("eval")
            .expect("only the rollout's directory is written");
        let bytes = std::fs::read(&p).unwrap();
        if rel.extension().is_some_and(|e| e == "json") {
            serde_json::from_slice::<serde_json::Value>(&bytes)
                .unwrap_or_else(|e| panic!("{}: half-written: {e}", p.display()));
        } else {
            let want = std::fs::read(roomy.path().join(rel)).unwrap();
            assert!(bytes == want, "{}: half-written", p.display());
        }
    }
    std::fs::remove_file(filler).unwrap();
    let freed = run(&out);
    assert!(
        freed.status.success(),
        "{}",
        String::from_utf8_lossy(&freed.stderr)
    );
    assert!(out.join("eval.json").is_file() && out.join("summary.png").is_file());
}
