//! Chunk sampling, LeRobot's rule: sample `t` holds the observations at `t + d` for the history
//! offsets `d` in `1-n_obs_steps ..= 0`, and the actions `t .. t+chunk_size-1`. Indices outside the
//! episode are clamped to its first or last frame and flagged in `<key>_is_pad`.

use crate::dataset::Episode;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ChunkConfig {
    /// Actions per sample (LeRobot ACT default 100).
    pub chunk_size: usize,
    /// Observation frames per sample; ACT uses 1. With more, observations gain a leading time axis.
    pub n_obs_steps: usize,
}

impl Default for ChunkConfig {
    fn default() -> Self {
        Self {
            chunk_size: 100,
            n_obs_steps: 1,
        }
    }
}

impl ChunkConfig {
    /// LeRobot's `action_delta_indices`.
    pub fn action_deltas(&self) -> Vec<i64> {
        (0..self.chunk_size as i64).collect()
    }

    /// LeRobot's `observation_delta_indices`: None when there is no history (n_obs_steps == 1).
    pub fn observation_deltas(&self) -> Option<Vec<i64>> {
        (self.n_obs_steps > 1).then(|| (1 - self.n_obs_steps as i64..=0).collect())
    }
}

/// The global indices a query touches and which of them fall outside the episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Query {
    pub indices: Vec<usize>,
    pub is_pad: Vec<bool>,
}

/// Resolves `index + delta` for each delta inside `episode`, as LeRobot's `_get_query_indices`.
pub fn query(episode: &Episode, index: usize, deltas: &[i64]) -> Query {
    let start = episode.dataset_from_index as i64;
    let end = episode.dataset_to_index as i64;
    let mut indices = Vec::with_capacity(deltas.len());
    let mut is_pad = Vec::with_capacity(deltas.len());
    for &d in deltas {
        let q = index as i64 + d;
        indices.push(q.clamp(start, end - 1) as usize);
        is_pad.push(q < start || q >= end);
    }
    Query { indices, is_pad }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn ep(from: usize, to: usize) -> Episode {
        Episode {
            episode_index: 0,
            length: to - from,
            tasks: vec![],
            dataset_from_index: from,
            dataset_to_index: to,
            data_file: Default::default(),
            videos: BTreeMap::new(),
        }
    }

    #[test]
    fn clamps_and_pads_past_the_episode_end() {
        let cfg = ChunkConfig {
            chunk_size: 4,
            n_obs_steps: 1,
        };
        let q = query(&ep(10, 13), 11, &cfg.action_deltas());
        assert_eq!(q.indices, vec![11, 12, 12, 12]);
        assert_eq!(q.is_pad, vec![false, false, true, true]);
    }

    #[test]
    fn history_pads_before_the_episode_start() {
        let cfg = ChunkConfig {
            chunk_size: 1,
            n_obs_steps: 3,
        };
        let q = query(&ep(10, 20), 11, &cfg.observation_deltas().unwrap());
        assert_eq!(q.indices, vec![10, 10, 11]);
        assert_eq!(q.is_pad, vec![true, false, false]);
    }
}
