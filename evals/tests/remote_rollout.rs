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
