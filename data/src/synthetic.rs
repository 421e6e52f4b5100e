//! A small synthetic ALOHA-shaped dataset, written through the real writer, for smoke tests of
//! training and inference pipelines (the workspace's training tests use it).

use std::collections::BTreeMap;
use std::path::Path;

use crate::writer::{DatasetWriter, EpisodeData, WriterConfig};
use crate::{Dtype, Feature};

/// Writes a LeRobot v3.0 dataset of `episodes` episodes of `len` frames at 50 fps: a 7-D
/// `observation.environment_state` (an object pose, fixed within an episode), a 14-D
/// `observation.state` that follows the 14-D `action` one step behind, and actions that move
/// each joint from a rest pose toward a goal that depends on the object pose. A policy can learn
/// it from the environment state alone.
pub fn write_reach_dataset(dir: &Path, episodes: usize, len: usize) -> crate::Result<()> {
    let f = Feature::new;
    let mut features = indexmap::IndexMap::new();
    features.insert("observation.state".to_string(), f(Dtype::Float32, &[14]));
    features.insert(
        "observation.environment_state".to_string(),
        f(Dtype::Float32, &[7]),
    );
    features.insert("action".to_string(), f(Dtype::Float32, &[14]));
    let mut wr = DatasetWriter::create(dir, WriterConfig::new(50.0, features))?;
    // A fixed LCG keeps the data identical everywhere without a dependency.
    let mut seed: u64 = 0x2545_F491_4F6C_DD1D;
    let mut uniform = move || {
        seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (seed >> 40) as f32 / (1u64 << 24) as f32
    };
    for _ in 0..episodes {
        let pose: Vec<f32> = vec![
            uniform() * 0.2,
            0.4 + uniform() * 0.2,
            0.05,
            1.0,
            0.0,
            0.0,
            0.0,
        ];
        let goal: Vec<f32> = (0..14)
            .map(|j| pose[j % 3] * (1.0 + j as f32 * 0.1) - 0.1 * (j % 5) as f32)
            .collect();
        let mut action = Vec::with_capacity(len * 14);
        let mut state = Vec::with_capacity(len * 14);
        for t in 0..len {
            let s = (t as f32 / len.saturating_sub(1).max(1) as f32).min(1.0);
            let smooth = s * s * (3.0 - 2.0 * s);
            for g in &goal {
                action.push(g * smooth);
            }
        }
        for t in 0..len {
            let prev = t.saturating_sub(1);
            state.extend_from_slice(&action[prev * 14..prev * 14 + 14]);
        }
        let env: Vec<f32> = (0..len).flat_map(|_| pose.clone()).collect();
        wr.add_episode(EpisodeData {
            tasks: vec!["reach the object".into(); len],
            numeric: BTreeMap::from([
                ("observation.state".into(), state),
                ("observation.environment_state".into(), env),
                ("action".into(), action),
            ]),
            images: BTreeMap::new(),
            timestamps: None,
        })?;
    }
    wr.finish()?;
    Ok(())
}
