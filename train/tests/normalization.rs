//! Training and the runtime normalize alike: what act-train applies to a batch is what act-infer
//! reads back from the checkpoint's processor files, under any `normalization_mapping`. (They once
//! differed: training normalized the environment state while the processors, by LeRobot's default
//! mapping, declared it unnormalized, so every state-only policy saw raw object poses at rollout.)

use std::collections::BTreeMap;

use act_model::ActConfig;
use act_model::normalize::{Affine, NormMode, default_mapping};
use act_train::checkpoint::write_processors;
use act_train::config::DatasetConfig;
use act_train::inputs::{ACTION, ENV_STATE, PolicyFeatures, STATE};

fn dataset_config() -> DatasetConfig {
    DatasetConfig {
        // A floor, so the constant pose dimensions do not divide by eps.
        min_std: 0.01,
        ..DatasetConfig::new("unused")
    }
}

fn mapping(entries: &[(&str, NormMode)]) -> BTreeMap<String, NormMode> {
    entries.iter().map(|(t, m)| (t.to_string(), *m)).collect()
}

fn reach_dataset(dir: &std::path::Path) -> act_data::LeRobotDataset {
    let root = dir.join("reach");
    act_data::synthetic::write_reach_dataset(&root, 2, 20).unwrap();
    act_data::LeRobotDataset::open(&root).unwrap()
}

#[test]
fn the_checkpoint_declares_the_normalization_training_applied() {
    let dir = tempfile::tempdir().unwrap();
    let ds = reach_dataset(dir.path());
    let mut env = default_mapping();
    env.insert("ENV".into(), NormMode::MeanStd);
    let mixed = mapping(&[
        ("STATE", NormMode::MinMax),
        ("ENV", NormMode::MeanStd),
        ("ACTION", NormMode::Identity),
    ]);
    for (i, map) in [default_mapping(), env, mixed].into_iter().enumerate() {
        let f = PolicyFeatures::from_dataset(&ds, &dataset_config(), &map).unwrap();
        let ckpt = dir.path().join(format!("ckpt{i}"));
        std::fs::create_dir_all(&ckpt).unwrap();
        write_processors(&ckpt, &f).unwrap();
        let mut cfg = ActConfig::new(f.act.clone());
        cfg.normalization_mapping = map.clone();
        let n = act_infer::checkpoint::read_normalization(&ckpt, &cfg).unwrap();
        for key in [STATE, ENV_STATE] {
            assert_eq!(n.inputs[key], f.norms[key], "mapping {map:?}, {key}");
        }
        // The runtime's unnormalizer undoes training's action normalization.
        let raw: Vec<f32> = (0..14).map(|k| 0.1 * k as f32 - 0.5).collect();
        let mut x = raw.clone();
        f.norms[ACTION].apply(&mut x);
        n.action.apply(&mut x);
        for (a, b) in x.iter().zip(&raw) {
            assert!((a - b).abs() < 1e-4, "mapping {map:?}: {x:?} vs {raw:?}");
        }
    }
}

#[test]
fn the_default_mapping_leaves_the_environment_state_raw_as_lerobot_does() {
    let dir = tempfile::tempdir().unwrap();
    let ds = reach_dataset(dir.path());
    let f = PolicyFeatures::from_dataset(&ds, &dataset_config(), &default_mapping()).unwrap();
    assert_eq!(f.norms[ENV_STATE], Affine::identity(7));
    assert!(!f.norms[STATE].is_identity());
}
