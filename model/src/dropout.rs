//! Dropout for training on the CPU, with the mask drawn by a counter-based hash.
//!
//! burn's `Dropout::forward` samples a Bernoulli per element through chacha20 and its generic
//! distribution sampler on one thread, then multiplies twice (by the mask, then by `1/(1-p)`).
//! ACT drops out at every residual branch, inside every feed-forward and on every attention map:
//! about 21 M elements a step at batch 8 even state-only, and that sampling was a sixth of a
//! training step's CPU time, all of it serial. Here a mask element is a hash of a per-call seed
//! and its index, so the mask is the same whatever the thread count, is built in parallel, and
//! already holds `1/(1-p)` where it keeps, so the input is multiplied once.
//!
//! The per-call seed is drawn from the backend's generator, so `device.seed(s)` (the trainer's
//! per-step seed) still fixes every mask of a step, and a resumed run draws the same ones.
//! Off the Flex device (wgpu) burn's own dropout runs on the device.

use burn::nn::Dropout;
use burn::tensor::{Device, Distribution, Int, Tensor, TensorData};
use rayon::prelude::*;

/// Elements per parallel task: large enough that a task outweighs its scheduling.
const CHUNK: usize = 1 << 16;

/// `dropout.forward(x)` with the same conditions (a module in training, on an autodiff device,
/// `prob > 0`), the mask built here on the Flex device.
pub fn dropout<const D: usize>(dropout: &Dropout, x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    if !dropout.training.is_enabled() || !device.is_autodiff() || dropout.prob == 0.0 {
        return x;
    }
    if device.clone().inner() != Device::flex() {
        return dropout.forward(x);
    }
    let shape = x.dims();
    let mask = keep_mask(shape.iter().product(), dropout.prob, draw_seed(&device));
    x * Tensor::<D>::from_data(TensorData::new(mask, shape), &device)
}

/// 64 bits from the backend's generator (four 16-bit draws: the sampler's integer range is the
/// default int type's, which may be 32 bits).
fn draw_seed(device: &Device) -> u64 {
    let draws = Tensor::<1, Int>::random([4], Distribution::Uniform(0.0, 65536.0), device)
        .into_data()
        .convert::<i64>();
    draws
        .iter::<i64>()
        .fold(0u64, |acc, d| (acc << 16) | (d as u64 & 0xffff))
}

/// `n` mask values: `1/(1-prob)` with probability `1-prob`, else 0. Element `i` depends only on
/// `seed` and `i`.
pub fn keep_mask(n: usize, prob: f64, seed: u64) -> Vec<f32> {
    let keep = 1.0 - prob;
    // Kept when the element's 32 random bits fall below keep * 2^32.
    let threshold = (keep * 4294967296.0).round() as u64;
    let scale = (1.0 / keep) as f32;
    let mut mask = vec![0f32; n];
    mask.par_chunks_mut(CHUNK).enumerate().for_each(|(c, out)| {
        let base = (c * CHUNK) as u64;
        for (j, pair) in out.chunks_mut(2).enumerate() {
            let h = mix(seed, (base >> 1) + j as u64);
            for (k, v) in pair.iter_mut().enumerate() {
                let bits = (h >> (32 * k)) & 0xffff_ffff;
                *v = if bits < threshold { scale } else { 0.0 };
            }
        }
    });
    mask
}

/// SplitMix64's output function on the `counter`-th step from `seed`: 64 well-mixed bits, each
/// counter independently.
fn mix(seed: u64, counter: u64) -> u64 {
    let mut z = seed.wrapping_add(counter.wrapping_add(1).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::DropoutConfig;

    fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    #[test]
    fn mask_keeps_one_minus_p_scaled() {
        let n = 1_000_003;
        let m = keep_mask(n, 0.1, 7);
        let scale = (1.0 / 0.9) as f32;
        assert!(m.iter().all(|&v| v == 0.0 || v == scale));
        let kept = m.iter().filter(|&&v| v != 0.0).count() as f64 / n as f64;
        // Binomial sd at n = 1e6 is 3e-4.
        assert!((kept - 0.9).abs() < 2e-3, "kept {kept}");
        // Consecutive elements (the two halves of one hash, and across hashes) are not correlated.
        let both = m.windows(2).filter(|w| w[0] != 0.0 && w[1] != 0.0).count() as f64;
        assert!((both / (n - 1) as f64 - 0.81).abs() < 3e-3);
    }

    #[test]
    fn mask_depends_on_seed_and_index_only() {
        let n = 3 * CHUNK + 5;
        let a = keep_mask(n, 0.5, 42);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        assert_eq!(a, one.install(|| keep_mask(n, 0.5, 42)));
        // A prefix is the mask of the shorter tensor.
        assert_eq!(&a[..1001], &keep_mask(1001, 0.5, 42)[..]);
        assert_ne!(a, keep_mask(n, 0.5, 43));
    }

    #[test]
    fn dropout_is_the_identity_off_autodiff() {
        let d = DropoutConfig::new(0.5).init();
        let x = Tensor::<1>::ones([1000], &Device::flex());
        let y = vals(dropout(&d, x));
        assert!(y.iter().all(|&v| v == 1.0));
    }
}
