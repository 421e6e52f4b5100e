//! The ACT guide's own control loop (`ACTInferenceLoop`, section 6): a new chunk every
//! `query_freq` steps, and each executed action a blend of every stored chunk's prediction for this
//! step, weighted `exp(-offset / temperature)` where `offset` is the chunk's age in steps, so the
//! newest chunk weighs most. LeRobot's [`crate::ensemble::TemporalEnsembler`] instead queries every
//! step and weighs the oldest prediction most.

use std::collections::VecDeque;

pub struct ChunkBlender {
    query_freq: usize,
    temperature: f64,
    chunk_size: usize,
    /// Stored chunks with the step that generated them; at most `chunk_size`, as the guide's
    /// `deque(maxlen=chunk_size)`.
    chunks: VecDeque<(Vec<Vec<f32>>, usize)>,
    step: usize,
}

impl ChunkBlender {
    pub fn new(query_freq: usize, temperature: f64, chunk_size: usize) -> Self {
        Self {
            query_freq: query_freq.max(1),
            temperature,
            chunk_size,
            chunks: VecDeque::with_capacity(chunk_size),
            step: 0,
        }
    }

    pub fn reset(&mut self) {
        self.chunks.clear();
        self.step = 0;
    }

    /// Whether this step queries the policy for a new chunk.
    pub fn needs_chunk(&self) -> bool {
        self.step.is_multiple_of(self.query_freq)
    }

    /// How many of the coming steps will not query (0: the next one will, or this one).
    pub fn ticks_until_chunk(&self) -> usize {
        (self.query_freq - self.step % self.query_freq) % self.query_freq
    }

    /// The action for this step, given the new chunk when [`Self::needs_chunk`] asked for one.
    /// None when no stored chunk covers the step (a chunk was due and not given).
    pub fn update(&mut self, chunk: Option<Vec<Vec<f32>>>) -> Option<Vec<f32>> {
        if let Some(c) = chunk {
            if self.chunks.len() == self.chunk_size {
                self.chunks.pop_front();
            }
            self.chunks.push_back((c, self.step));
        }
        let dim = self.chunks.front()?.0.first()?.len();
        let mut action = vec![0f64; dim];
        let mut total = 0f64;
        for (c, at) in &self.chunks {
            let offset = self.step - at;
            if let Some(a) = c.get(offset).filter(|_| offset < self.chunk_size) {
                let w = (-(offset as f64) / self.temperature).exp();
                for (s, x) in action.iter_mut().zip(a) {
                    *s += w * *x as f64;
                }
                total += w;
            }
        }
        if total == 0.0 {
            return None;
        }
        self.step += 1;
        Some(action.into_iter().map(|s| (s / total) as f32).collect())
    }
}
