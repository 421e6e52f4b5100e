//! Dropout for training on the CPU, with the mask drawn by a counter-based hash.
//!
//! burn's `Dropout::forward` samples a Bernoulli per element through chacha20 and its generic
//! distribution sampler on one thread, then multiplies twice (by the mask, then by `1/(1-p)`).
//! ACT drops out at every residual branch, inside every feed-forward and on every attention map:
//! about 21 M elements a step at batch 8 even state-only, and that sampling was a sixth of a
//! training step's CPU time, all of it serial. Here a mask element is a hash of a per-call seed
//! and its index, so the mask is the same whatever the thread count, and it already holds
//! `1/(1-p)` where it keeps.
//!
//! On the Flex autodiff device the mask is never stored: [`TrainDropout`] applies it while it
//! hashes, in one parallel pass (into the input's own buffer when no one else holds it), and the
//! backward hashes it again from the seed. A residual branch, `skip + dropout(x)`, is one op
//! ([`residual_dropout`]), so the add is not a further serial pass. burn multiplied by a mask
//! tensor, then added, each on one thread into a fresh buffer, and held the mask until the
//! backward.
//!
//! The per-call seed is drawn from the backend's generator, so `device.seed(s)` (the trainer's
//! per-step seed) still fixes every mask of a step, and a resumed run draws the same ones.
//! Off the Flex device (wgpu) burn's own dropout runs on the device.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, TensorMetadata, backend_extension};
use burn::nn::Dropout;
use burn::tensor::{DType, Device, Distribution, Int, Tensor};
use rayon::prelude::*;

use super::base::{f32s, in_place, owns_buffer, tensor};
#[cfg(target_arch = "x86_64")]
use super::isa::{Isa, isa};
use super::profile::{self, Group};

/// Elements per parallel task: large enough that a task outweighs its scheduling. Even, so that
/// a task's elements pair up as the hash's do.
const CHUNK: usize = 1 << 16;

/// Mask values hashed at a time, on the stack: a divisor of [`CHUNK`].
const BLOCK: usize = 1024;

/// `dropout.forward(x)` with the same conditions (a module in training, on an autodiff device,
/// `prob > 0`), the mask applied by [`TrainDropout`] on the Flex device.
pub fn dropout<const D: usize>(dropout: &Dropout, x: Tensor<D>) -> Tensor<D> {
    match fused_seed(dropout, &x) {
        Fused::Identity => x,
        Fused::Burn => dropout.forward(x),
        Fused::Seed(seed) => {
            Tensor::from_dispatch(<burn::backend::Dispatch as TrainDropout>::act_dropout(
                x.into_dispatch(),
                dropout.prob,
                seed,
            ))
        }
    }
}

/// `skip + dropout.forward(x)`, one op on the Flex autodiff device.
pub fn residual_dropout<const D: usize>(
    skip: Tensor<D>,
    dropout: &Dropout,
    x: Tensor<D>,
) -> Tensor<D> {
    match fused_seed(dropout, &x) {
        Fused::Identity => skip + x,
        Fused::Burn => skip + dropout.forward(x),
        Fused::Seed(seed) if skip.dims() == x.dims() => Tensor::from_dispatch(
            <burn::backend::Dispatch as TrainDropout>::act_residual_dropout(
                skip.into_dispatch(),
                x.into_dispatch(),
                dropout.prob,
                seed,
            ),
        ),
        // A broadcast add: the mask op alone.
        Fused::Seed(seed) => {
            skip + Tensor::from_dispatch(<burn::backend::Dispatch as TrainDropout>::act_dropout(
                x.into_dispatch(),
                dropout.prob,
                seed,
            ))
        }
    }
}

/// How a dropout call runs.
enum Fused {
    /// Not in training, not on an autodiff device, or `prob = 0`.
    Identity,
    /// Off the Flex device, or not f32: burn's dropout.
    Burn,
    /// [`TrainDropout`] with this per-call seed.
    Seed(u64),
}

fn fused_seed<const D: usize>(dropout: &Dropout, x: &Tensor<D>) -> Fused {
    let device = x.device();
    if !dropout.training.is_enabled() || !device.is_autodiff() || dropout.prob == 0.0 {
        return Fused::Identity;
    }
    if device.clone().inner() != Device::flex() || x.dtype() != DType::F32 {
        return Fused::Burn;
    }
    Fused::Seed(draw_seed(&device))
}

/// 64 bits from the backend's generator (four 16-bit draws: the sampler's integer range is the
/// default int type's, which may be 32 bits).
pub(crate) fn draw_seed(device: &Device) -> u64 {
    let draws = Tensor::<1, Int>::random([4], Distribution::Uniform(0.0, 65536.0), device)
        .into_data()
        .convert::<i64>();
    draws
        .iter::<i64>()
        .fold(0u64, |acc, d| (acc << 16) | (d as u64 & 0xffff))
}

/// The mask of one dropout call: element `i` is `scale` when hash bits fall below `threshold`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Mask {
    seed: u64,
    threshold: u64,
    scale: f32,
}

impl Mask {
    pub(crate) fn new(prob: f64, seed: u64) -> Self {
        let keep = 1.0 - prob;
        Self {
            seed,
            // Kept when the element's 32 random bits fall below keep * 2^32.
            threshold: (keep * 4294967296.0).round() as u64,
            scale: (1.0 / keep) as f32,
        }
    }

    /// `f(j, m)` for each element `start + j` of `0..len`, `m` its mask value.
    #[inline]
    fn for_each(&self, start: usize, len: usize, mut f: impl FnMut(usize, f32)) {
        let mut block = [0f32; BLOCK];
        for b in (0..len).step_by(BLOCK) {
            let block = &mut block[..BLOCK.min(len - b)];
            self.fill(start + b, block);
            for (j, m) in block.iter().enumerate() {
                f(b + j, *m);
            }
        }
    }

    /// The mask values of elements `start..start + out.len()`, the hashes vectorized where the
    /// CPU has 64-bit vector multiplies (the same integer arithmetic, so the same values, on
    /// every CPU).
    pub(crate) fn fill(&self, start: usize, out: &mut [f32]) {
        // An odd start is the second half of a pair's hash.
        let (start, out) = match out.split_first_mut() {
            Some((first, rest)) if start % 2 == 1 => {
                *first = self.value(mix(self.seed, (start >> 1) as u64) >> 32);
                (start + 1, rest)
            }
            _ => (start, out),
        };
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512dq")]
            fn avx512(mask: &Mask, start: usize, out: &mut [f32]) {
                mask.fill_scalar(start, out)
            }
            // AVX2 has no 64-bit lane multiply: the compiler builds each from three 32-bit ones.
            #[target_feature(enable = "avx2")]
            fn avx2(mask: &Mask, start: usize, out: &mut [f32]) {
                mask.fill_scalar(start, out)
            }
            match isa() {
                // SAFETY: the CPU has the features avx512 is compiled for (`isa` detects DQ).
                Isa::Avx512 => return unsafe { avx512(self, start, out) },
                // SAFETY: the CPU has AVX2.
                Isa::Avx2 => return unsafe { avx2(self, start, out) },
                Isa::Sse | Isa::Generic => {}
            }
        }
        self.fill_scalar(start, out)
    }

    #[inline(always)]
    fn value(&self, bits: u64) -> f32 {
        if bits < self.threshold {
            self.scale
        } else {
            0.0
        }
    }

    /// [`Mask::fill`] from an even `start`.
    #[inline(always)]
    fn fill_scalar(&self, start: usize, out: &mut [f32]) {
        let value = |bits: u64| self.value(bits);
        let base = (start >> 1) as u64;
        let (pairs, tail) = out.as_chunks_mut::<2>();
        for (p, pair) in pairs.iter_mut().enumerate() {
            let h = mix(self.seed, base + p as u64);
            *pair = [value(h & 0xffff_ffff), value(h >> 32)];
        }
        if let [last] = tail {
            *last = value(mix(self.seed, base + pairs.len() as u64) & 0xffff_ffff);
        }
    }

    /// `out[i] = op(out[i], m_i)` over a whole tensor, by chunks in parallel.
    fn apply(&self, out: &mut [f32], op: impl Fn(&mut f32, f32) + Sync) {
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, o)| {
            self.for_each(c * CHUNK, o.len(), |j, m| op(&mut o[j], m));
        });
    }
}

/// `n` mask values: `1/(1-prob)` with probability `1-prob`, else 0. Element `i` depends only on
/// `seed` and `i`.
pub fn keep_mask(n: usize, prob: f64, seed: u64) -> Vec<f32> {
    let mut mask = vec![0f32; n];
    Mask::new(prob, seed).apply(&mut mask, |v, m| *v = m);
    mask
}

/// SplitMix64's output function on the `counter`-th step from `seed`: 64 well-mixed bits, each
/// counter independently.
#[inline(always)]
fn mix(seed: u64, counter: u64) -> u64 {
    let mut z = seed.wrapping_add(counter.wrapping_add(1).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Dropout with a hashed mask ([`keep_mask`]'s), and its gradient.
#[backend_extension(Flex, Autodiff)]
pub trait TrainDropout: Backend {
    /// `x · keep_mask(prob, seed)`.
    fn act_dropout(x: FloatTensor<Self>, prob: f64, seed: u64) -> FloatTensor<Self>;
    /// `skip + x · keep_mask(prob, seed)`, `skip` and `x` of one shape.
    fn act_residual_dropout(
        skip: FloatTensor<Self>,
        x: FloatTensor<Self>,
        prob: f64,
        seed: u64,
    ) -> FloatTensor<Self>;
    /// The gradient of either for `x`: `grad · keep_mask(prob, seed)`.
    fn act_dropout_grad(grad: FloatTensor<Self>, prob: f64, seed: u64) -> FloatTensor<Self>;
}

impl TrainDropout for Flex {
    fn act_dropout(mut x: FlexTensor, prob: f64, seed: u64) -> FlexTensor {
        let _span = profile::span(Group::Dropout, 0);
        let mask = Mask::new(prob, seed);
        if owns_buffer(&mut x) {
            return in_place(x, |v| mask.apply(v, |v, m| *v *= m));
        }
        // x is held elsewhere (the feed-forward's ReLU output, kept for its backward): the
        // product goes straight into a new buffer in parallel, not through a serial copy of x.
        let xs = f32s(&x);
        let mut out = Vec::with_capacity(xs.len());
        out.spare_capacity_mut()[..xs.len()]
            .par_chunks_mut(CHUNK)
            .zip(xs.par_chunks(CHUNK))
            .enumerate()
            .for_each(|(c, (o, x))| {
                mask.for_each(c * CHUNK, o.len(), |j, m| {
                    o[j].write(x[j] * m);
                });
            });
        // SAFETY: the chunks cover all `xs.len()` elements, each written once.
        unsafe { out.set_len(xs.len()) };
        tensor(out, x.shape())
    }

    fn act_residual_dropout(skip: FlexTensor, x: FlexTensor, prob: f64, seed: u64) -> FlexTensor {
        let _span = profile::span(Group::Dropout, 0);
        let mask = Mask::new(prob, seed);
        let xs = f32s(&x);
        in_place(skip, |s| {
            s.par_chunks_mut(CHUNK)
                .zip(xs.par_chunks(CHUNK))
                .enumerate()
                .for_each(|(c, (s, x))| {
                    mask.for_each(c * CHUNK, s.len(), |j, m| s[j] += x[j] * m);
                });
        })
    }

    fn act_dropout_grad(grad: FlexTensor, prob: f64, seed: u64) -> FlexTensor {
        let _span = profile::span(Group::Dropout, 0);
        Self::act_dropout(grad, prob, seed)
    }
}

/// Dropout's backward step: the mask hashed again from the seed.
#[derive(Debug)]
struct DropoutBackward;

impl<B: Backend + TrainDropout> Backward<B, 1> for DropoutBackward {
    /// `prob`, `seed`.
    type State = (f64, u64);

    fn backward(
        self,
        ops: Ops<Self::State, 1>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (prob, seed) = ops.state;
        if let [Some(node)] = ops.parents {
            grads.register::<B>(node.id, B::act_dropout_grad(grad, prob, seed));
        }
    }
}

/// The residual branch's backward step: `skip` gets the gradient as it is.
#[derive(Debug)]
struct ResidualDropoutBackward;

impl<B: Backend + TrainDropout> Backward<B, 2> for ResidualDropoutBackward {
    /// `prob`, `seed`.
    type State = (f64, u64);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (prob, seed) = ops.state;
        let [skip, x] = ops.parents;
        match (skip, x) {
            (Some(s), Some(x)) => {
                grads.register::<B>(s.id, grad.clone());
                grads.register::<B>(x.id, B::act_dropout_grad(grad, prob, seed));
            }
            (Some(s), None) => grads.register::<B>(s.id, grad),
            (None, Some(x)) => grads.register::<B>(x.id, B::act_dropout_grad(grad, prob, seed)),
            (None, None) => {}
        }
    }
}

impl<B: Backend + TrainDropout, C: CheckpointStrategy> TrainDropout for Autodiff<B, C> {
    fn act_dropout(x: FloatTensor<Self>, prob: f64, seed: u64) -> FloatTensor<Self> {
        match DropoutBackward
            .prepare::<C>([x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                prep.finish((prob, seed), B::act_dropout(x.into_primitive(), prob, seed))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::act_dropout(x.into_primitive(), prob, seed)),
        }
    }

    fn act_residual_dropout(
        skip: FloatTensor<Self>,
        x: FloatTensor<Self>,
        prob: f64,
        seed: u64,
    ) -> FloatTensor<Self> {
        let y = |skip: FloatTensor<Self>, x: FloatTensor<Self>| {
            B::act_residual_dropout(skip.into_primitive(), x.into_primitive(), prob, seed)
        };
        match ResidualDropoutBackward
            .prepare::<C>([skip.node(), x.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((prob, seed), y(skip, x)),
            OpsKind::UnTracked(prep) => prep.finish(y(skip, x)),
        }
    }

    fn act_dropout_grad(grad: FloatTensor<Self>, prob: f64, seed: u64) -> FloatTensor<Self> {
        // Untracked: second derivatives are not needed by training.
        FloatTensor::<Self>::new(B::act_dropout_grad(grad.into_primitive(), prob, seed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::vals;
    use burn::nn::DropoutConfig;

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
        // Any run of it, from an odd start too.
        for start in [333, 1024, 2 * CHUNK - 1] {
            let mut run = vec![0f32; 2500];
            Mask::new(0.5, 42).fill(start, &mut run);
            assert_eq!(run, &a[start..start + 2500], "from {start}");
        }
        assert_ne!(a, keep_mask(n, 0.5, 43));
    }

    #[test]
    fn dropout_is_the_identity_off_autodiff() {
        let d = DropoutConfig::new(0.5).init();
        let x = Tensor::<1>::ones([1000], &Device::flex());
        let y = vals(dropout(&d, x));
        assert!(y.iter().all(|&v| v == 1.0));
    }

    /// The fused ops are `x · mask` and `skip + x · mask` to the bit, over several chunks and
    /// an odd tail, and their gradients `grad · mask` (and `grad` for `skip`).
    #[test]
    fn fused_dropout_is_the_mask_product_and_so_are_its_gradients() {
        use burn::backend::Dispatch;
        let device = Device::flex().autodiff();
        let dims = [2, 3, CHUNK / 2 + 5];
        let n: usize = dims.iter().product();
        let (prob, seed) = (0.3, 99);
        let mask = keep_mask(n, prob, seed);
        let xv: Vec<f32> = (0..n).map(|i| (i % 17) as f32 * 0.25 - 2.0).collect();
        let sv: Vec<f32> = (0..n).map(|i| (i % 11) as f32 * 0.5 - 1.0).collect();
        let wv: Vec<f32> = (0..n).map(|i| (i % 5) as f32 - 2.5).collect();
        let t = |v: &Vec<f32>| {
            Tensor::<3>::from_data(burn::tensor::TensorData::new(v.clone(), dims), &device)
        };
        let product: Vec<f32> = xv.iter().zip(&mask).map(|(x, m)| x * m).collect();
        let residual: Vec<f32> = sv.iter().zip(&product).map(|(s, p)| s + p).collect();
        let w_masked: Vec<f32> = wv.iter().zip(&mask).map(|(w, m)| w * m).collect();

        let x = t(&xv).require_grad();
        let y = Tensor::<3>::from_dispatch(Dispatch::act_dropout(
            x.clone().into_dispatch(),
            prob,
            seed,
        ));
        assert_eq!(vals(y.clone()), product);
        let g = (y * t(&wv)).sum().backward();
        assert_eq!(vals(x.grad(&g).unwrap()), w_masked);

        let (skip, x) = (t(&sv).require_grad(), t(&xv).require_grad());
        let y = Tensor::<3>::from_dispatch(Dispatch::act_residual_dropout(
            skip.clone().into_dispatch(),
            x.clone().into_dispatch(),
            prob,
            seed,
        ));
        assert_eq!(vals(y.clone()), residual);
        let g = (y * t(&wv)).sum().backward();
        assert_eq!(vals(skip.grad(&g).unwrap()), wv);
        assert_eq!(vals(x.grad(&g).unwrap()), w_masked);
    }
}
