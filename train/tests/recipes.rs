//! Every recipe in configs/ parses, with no unknown key, into a valid ACT config.

use std::path::Path;

use act_model::ActFeatures;
use act_train::TrainConfig;

#[test]
fn every_recipe_parses() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            let c = TrainConfig::load(&p, &[]).unwrap_or_else(|e| panic!("{e}"));
            let cams = c.dataset.cameras.clone().unwrap_or_default();
            c.act_config(ActFeatures {
                state_dim: Some(14),
                env_state_dim: c.dataset.use_env_state.then_some(7),
                cameras: cams,
                action_dim: 14,
            })
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            n += 1;
        }
    }
    assert!(n >= 5, "{n} recipes");
}
