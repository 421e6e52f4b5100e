//! How far to trust a success rate measured on a few episodes: the Wilson score interval. The
//! ACT guide's "results are inconsistent between evaluation runs" is most often this: 20 episodes
//! at 50% are anywhere from 30% to 70% at 95% confidence.

/// z for a two-sided 95% interval.
const Z95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval at 95% for `successes` out of `n` trials, as `[lo, hi]`; `[0, 1]`
/// when there were no trials.
pub fn wilson_ci95(successes: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (n, p) = (n as f64, successes as f64 / n as f64);
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(center - half).max(0.0), (center + half).min(1.0)]
}

/// Action changes where a new chunk began against the others: the guide's "execution is jerky
/// at chunk boundaries".
#[derive(Debug, Clone, Default)]
pub struct BoundaryJumps {
    boundary: (f64, usize),
    inside: (f64, usize),
}

impl BoundaryJumps {
    /// Adds the step from `prev` to `next` (the mean over dimensions of |a_t - a_(t-1)|),
    /// where `new_chunk` says a new chunk began at `next`.
    pub fn add(&mut self, prev: &[f32], next: &[f32], new_chunk: bool) {
        let n = prev.len().min(next.len()).max(1) as f64;
        let d: f64 = prev
            .iter()
            .zip(next)
            .map(|(a, b)| (*b as f64 - *a as f64).abs())
            .sum::<f64>()
            / n;
        let slot = if new_chunk {
            &mut self.boundary
        } else {
            &mut self.inside
        };
        slot.0 += d;
        slot.1 += 1;
    }

    /// The mean change at chunk starts over the mean elsewhere; `None` when either kind of step
    /// is missing (ensembling starts a chunk every step) or the policy never moved in between.
    pub fn ratio(&self) -> Option<f64> {
        let (b, i) = (self.boundary, self.inside);
        if b.1 == 0 || i.1 == 0 || i.0 <= 0.0 {
            return None;
        }
        Some((b.0 / b.1 as f64) / (i.0 / i.1 as f64))
    }
}

/// The guide's threshold: chunk starts that move the arm more than 3 times as much as the steps
/// between them.
pub const JERKY_RATIO: f64 = 3.0;

#[cfg(test)]
mod tests {
    use super::*;

    /// Against Wilson's formula evaluated on its own (in Python, double precision): 7 of 10
    /// gives [0.3968, 0.8922]; the edges stay in [0, 1] and are not degenerate (0 of 20 still
    /// leaves up to 16%).
    #[test]
    fn wilson_matches_its_formula() {
        let [lo, hi] = wilson_ci95(7, 10);
        assert!(
            (lo - 0.396_77).abs() < 1e-4 && (hi - 0.892_20).abs() < 1e-4,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson_ci95(0, 20);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.161_14).abs() < 1e-4, "{hi}");
        let [lo, hi] = wilson_ci95(20, 20);
        assert!((lo - 0.838_86).abs() < 1e-4 && hi == 1.0, "{lo}");
        assert_eq!(wilson_ci95(0, 0), [0.0, 1.0]);
    }

    /// A hand-made sequence: chunks of 3 steps, each chunk's first action jumping by 0.9 and the
    /// steps inside moving 0.1: the ratio is 9.
    #[test]
    fn the_boundary_ratio_of_a_hand_made_sequence() {
        let mut a = vec![0.0f32; 2];
        let mut j = BoundaryJumps::default();
        for t in 1..12 {
            let new_chunk = t % 3 == 0;
            let step = if new_chunk { 0.9 } else { 0.1 };
            let next: Vec<f32> = a.iter().map(|x| x + step).collect();
            j.add(&a, &next, new_chunk);
            a = next;
        }
        assert!((j.ratio().unwrap() - 9.0).abs() < 1e-5);
        let mut every = BoundaryJumps::default();
        every.add(&[0.0], &[1.0], true);
        assert_eq!(every.ratio(), None);
    }
}
