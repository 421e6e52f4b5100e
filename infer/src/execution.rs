//! How predicted chunks become one action per control tick: LeRobot's action queue, LeRobot's
//! temporal ensembling, or the ACT guide's blended re-query loop. The [`Executor`] holds that state
//! apart from the network, so the in-process [`crate::Policy`], each connection of `act-infer serve`
//! and the robot-side [`crate::remote`] client run the same code.

use std::collections::VecDeque;

use serde::Serialize;

use crate::blend::ChunkBlender;
use crate::ensemble::TemporalEnsembler;

/// One chunk: `chunk_size` actions of `action_dim` values, in robot units.
pub type Chunk = Vec<Vec<f32>>;

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Execution {
    /// Execute the first `n_action_steps` actions of each chunk, then predict again.
    Queue { n_action_steps: usize },
    /// LeRobot's `ACTTemporalEnsembler`: predict every step, average with `exp(-coeff * i)`.
    Ensemble { coeff: f64 },
    /// The ACT guide's loop: predict every `query_freq` steps, blend with `exp(-offset / temperature)`.
    Blend { query_freq: usize, temperature: f64 },
}

impl Execution {
    /// Whether this execution can run on chunks of `chunk_size` actions.
    pub fn check(&self, chunk_size: usize) -> Result<(), crate::InferError> {
        let bad = |m: String| Err(crate::InferError::Observation(m));
        match *self {
            Self::Queue { n_action_steps } => check_n_action_steps(n_action_steps, chunk_size),
            Self::Ensemble { coeff } if !coeff.is_finite() => {
                bad(format!("ensemble coefficient {coeff} is not a number"))
            }
            Self::Blend {
                query_freq,
                temperature,
            } if query_freq == 0
                || query_freq > chunk_size
                || temperature.is_nan()
                || temperature <= 0.0 =>
            {
                bad(format!(
                    "query_freq {query_freq} must be in 1..={chunk_size} (every step needs a chunk that covers it) and the temperature {temperature} positive"
                ))
            }
            _ => Ok(()),
        }
    }

    pub fn describe(&self) -> String {
        match self {
            Self::Queue { n_action_steps } => {
                format!("action queue, {n_action_steps} steps a chunk")
            }
            Self::Ensemble { coeff } => format!("temporal ensembling {coeff}"),
            Self::Blend {
                query_freq,
                temperature,
            } => format!("blended re-query every {query_freq} steps, temperature {temperature}"),
        }
    }
}

enum State {
    Queue(usize, VecDeque<Vec<f32>>),
    Ensemble(TemporalEnsembler),
    Blend(ChunkBlender),
}

pub struct Executor {
    execution: Execution,
    state: State,
}

impl Executor {
    pub fn new(execution: Execution, chunk_size: usize) -> Self {
        let state = match execution {
            Execution::Queue { n_action_steps } => {
                State::Queue(n_action_steps.clamp(1, chunk_size.max(1)), VecDeque::new())
            }
            Execution::Ensemble { coeff } => {
                State::Ensemble(TemporalEnsembler::new(coeff, chunk_size))
            }
            Execution::Blend {
                query_freq,
                temperature,
            } => State::Blend(ChunkBlender::new(query_freq, temperature, chunk_size)),
        };
        Self { execution, state }
    }

    pub fn execution(&self) -> Execution {
        self.execution
    }

    /// Call at every episode start.
    pub fn reset(&mut self) {
        match &mut self.state {
            State::Queue(_, q) => q.clear(),
            State::Ensemble(e) => e.reset(),
            State::Blend(b) => b.reset(),
        }
    }

    /// Whether this tick needs a new chunk from the network.
    pub fn needs_chunk(&self) -> bool {
        match &self.state {
            State::Queue(_, q) => q.is_empty(),
            State::Ensemble(_) => true,
            State::Blend(b) => b.needs_chunk(),
        }
    }

    /// How many of the coming ticks will not need a chunk (0: the next one will, or this one).
    pub fn ticks_until_chunk(&self) -> usize {
        match &self.state {
            State::Queue(_, q) => q.len(),
            State::Ensemble(_) => 0,
            State::Blend(b) => b.ticks_until_chunk(),
        }
    }

    /// This tick's action, given the new chunk when [`Self::needs_chunk`] asked for one. None when
    /// a needed chunk was not given.
    pub fn step(&mut self, chunk: Option<Chunk>) -> Option<Vec<f32>> {
        match &mut self.state {
            State::Queue(n, q) => {
                if let Some(c) = chunk {
                    q.clear();
                    q.extend(c.into_iter().take(*n));
                }
                q.pop_front()
            }
            State::Ensemble(e) => chunk.map(|c| e.update(&c)),
            State::Blend(b) => b.update(chunk),
        }
    }
}

/// n_action_steps must lie in 1..=chunk_size.
pub fn check_n_action_steps(n: usize, chunk_size: usize) -> Result<(), crate::InferError> {
    if n == 0 || n > chunk_size {
        return Err(crate::InferError::Observation(format!(
            "n_action_steps {n} must be in 1..={chunk_size}"
        )));
    }
    Ok(())
}
