//! LeRobot's `ACTTemporalEnsembler`, in its online form: every tick a new chunk arrives, each
//! pending step's running average is updated with weights `w_i = exp(-coeff * i)` (i = 0 the oldest
//! prediction), and the first step is consumed. Counts are clamped to the chunk size.

pub struct TemporalEnsembler {
    weights: Vec<f32>,
    cumsum: Vec<f32>,
    /// Pending steps: running average and how many predictions it holds.
    pending: Vec<(Vec<f32>, usize)>,
    chunk_size: usize,
}

impl TemporalEnsembler {
    pub fn new(coeff: f64, chunk_size: usize) -> Self {
        // As torch computes them: float32 exp, then a cumulative sum.
        let weights: Vec<f32> = (0..chunk_size)
            .map(|i| (-(coeff as f32) * i as f32).exp())
            .collect();
        let mut cumsum = Vec::with_capacity(chunk_size);
        let mut acc = 0f32;
        for w in &weights {
            acc += w;
            cumsum.push(acc);
        }
        Self {
            weights,
            cumsum,
            pending: Vec::with_capacity(chunk_size),
            chunk_size,
        }
    }

    pub fn reset(&mut self) {
        self.pending.clear();
    }

    /// Takes a chunk (`chunk_size` actions) and returns the action to execute now.
    pub fn update(&mut self, chunk: &[Vec<f32>]) -> Vec<f32> {
        if self.pending.is_empty() {
            self.pending.extend(chunk.iter().map(|a| (a.clone(), 1)));
        } else {
            for ((avg, count), new) in self.pending.iter_mut().zip(chunk) {
                let (prev, w, next) = (
                    self.cumsum[*count - 1],
                    self.weights[*count],
                    self.cumsum[*count],
                );
                for (a, n) in avg.iter_mut().zip(new) {
                    *a = (*a * prev + n * w) / next;
                }
                *count = (*count + 1).min(self.chunk_size);
            }
            // The last step has no running average yet.
            if let Some(last) = chunk.last() {
                self.pending.push((last.clone(), 1));
            }
        }
        self.pending.remove(0).0
    }
}
