//! act-infer against LeRobot's runtime on fixtures recorded by tests/interop/make_policy_fixtures.py:
//! the temporal ensembler on random chunks (1e-6), and the whole pipeline (normalize, predict,
//! queue or ensemble, unnormalize) on a saved LeRobot checkpoint (1e-4).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use act_infer::ensemble::TemporalEnsembler;
use act_infer::{Observation, Policy};
use act_model::weights::{read_safetensors_f32, write_safetensors_f32};
use burn::tensor::Device;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn read(path: &Path) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    read_safetensors_f32(path).unwrap()
}

#[test]
fn ensembler_matches_lerobot() {
    let f = read(&fixtures().join("ensembler.safetensors"));
    let (shape, chunks) = &f["chunks"];
    let (steps, chunk, dim) = (shape[0], shape[2], shape[3]);
    let mut e = TemporalEnsembler::new(0.01, chunk);
    let mut worst = 0f32;
    for s in 0..steps {
        let c: Vec<Vec<f32>> = (0..chunk)
            .map(|i| chunks[(s * chunk + i) * dim..(s * chunk + i + 1) * dim].to_vec())
            .collect();
        let got = e.update(&c);
        let want = &f["actions"].1[s * dim..(s + 1) * dim];
        worst = got
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(worst, f32::max);
    }
    assert!(worst <= 1e-6, "ensembler differs from LeRobot's by {worst}");
}

fn rollout(mode: &str) -> (f32, usize) {
    let dir = fixtures().join("policy_state");
    let f = read(&dir.join("rollout.safetensors"));
    let mut p = Policy::load(&dir, &Device::flex()).unwrap();
    if mode == "ensemble" {
        p.set_temporal_ensemble(Some(0.01));
    }
    let (shape, want) = &f[&format!("{mode}.actions")];
    let mut worst = 0f32;
    for t in 0..shape[0] {
        let obs = Observation {
            state: Some(f[&format!("obs.{t}.observation.state")].1.clone()),
            env_state: Some(
                f[&format!("obs.{t}.observation.environment_state")]
                    .1
                    .clone(),
            ),
            images: BTreeMap::new(),
        };
        let a = p.select_action(&obs).unwrap();
        let w = &want[t * shape[1]..(t + 1) * shape[1]];
        worst = a
            .iter()
            .zip(w)
            .map(|(x, y)| (x - y).abs())
            .fold(worst, f32::max);
    }
    (worst, shape[0])
}

#[test]
fn queue_rollout_matches_lerobot() {
    let (worst, n) = rollout("queue");
    assert!(worst <= 1e-4, "queue: {n} steps, worst {worst}");
}

#[test]
fn ensembled_rollout_matches_lerobot() {
    let (worst, n) = rollout("ensemble");
    assert!(worst <= 1e-4, "ensemble: {n} steps, worst {worst}");
}

#[test]
fn missing_statistic_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let src = fixtures().join("policy_state");
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
    }
    // Drop observation.state.std from the normalizer's state file.
    let p = tmp
        .path()
        .join("policy_preprocessor_step_3_normalizer_processor.safetensors");
    let mut f = read(&p);
    f.remove("observation.state.std");
    write_safetensors_f32(&p, &f, None).unwrap();
    let e = Policy::load(tmp.path(), &Device::flex())
        .err()
        .expect("must fail")
        .to_string();
    assert!(
        e.contains("observation.state.std") && e.contains("normalizer_processor.safetensors"),
        "{e}"
    );
}

#[test]
fn wrong_observations_are_errors() {
    let mut p = Policy::load(&fixtures().join("policy_state"), &Device::flex()).unwrap();
    let short = Observation {
        state: Some(vec![0.0; 13]),
        env_state: Some(vec![0.0; 7]),
        images: BTreeMap::new(),
    };
    assert!(
        p.select_action(&short)
            .unwrap_err()
            .to_string()
            .contains("13 values")
    );
    let nan = Observation {
        state: Some(vec![f32::NAN; 14]),
        env_state: Some(vec![0.0; 7]),
        images: BTreeMap::new(),
    };
    assert!(
        p.select_action(&nan)
            .unwrap_err()
            .to_string()
            .contains("NaN")
    );
    let none = Observation {
        state: None,
        env_state: Some(vec![0.0; 7]),
        images: BTreeMap::new(),
    };
    assert!(
        p.select_action(&none)
            .unwrap_err()
            .to_string()
            .contains("observation.state")
    );
}
