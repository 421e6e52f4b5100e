//! The core of multi-head attention for training on the CPU, as a backend extension
//! ([`TrainAttention`]): `softmax(q · kᵀ / √d_k, key padding masked) · v` per head, with the
//! attention weights' dropout, forward and backward in one parallel pass over (batch, head).
//!
//! burn builds it from parts, each a tracked op into a fresh buffer: the heads' transposes (a
//! copy of q, k and v, and of the context back), two batched matmuls (each output zeroed and
//! copied on one thread by burn-flex before the product), the scaling, the mask fill, the
//! softmax (max, subtract, exp, sum, divide), the dropout's product; and their backward steps
//! one by one. ACT attends 10 times a step (the VAE encoder's and the encoder's 4 layers, the
//! decoder's self- and cross-attention), up to `batch · 8 heads` maps of 102 x 102. Here a task
//! is one (batch, head): it reads its head's columns of `q`, `k` and `v` in place (`[B, S, D]`,
//! the head `h` at columns `h · d_k ..`), and writes its columns of the context straight into
//! `[B, S, D]`; the products are single-threaded gemms on the task's block, the softmax runs
//! over rows while they are in cache, and the dropout mask is hashed ([`super::dropout`]) as it
//! is applied, again in the backward, never stored. The weights before dropout are kept for
//! the backward, as burn keeps them.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, TensorMetadata, backend_extension};
use burn::nn::attention::MultiHeadAttention;
use burn::tensor::{Bool, DType, Device, Tensor};
use rayon::prelude::*;

use super::base::{SharedOut, f32s, tensor};
use super::dropout::{Mask, draw_seed};
use super::gemm::gemm_into;
use super::profile::{self, Group, PartClock};
use super::softmax;

/// burn's `MultiHeadAttention` core from the projected `q` (`[B, S1, D]`), `k` and `v`
/// (`[B, S2, D]`), fused on the Flex device (f32, plain softmax; at inference too, untracked);
/// `None` elsewhere, for burn's ops to run.
pub fn attention(
    mha: &MultiHeadAttention,
    [q, k, v]: [&Tensor<3>; 3],
    key_padding_mask: Option<&Tensor<2, Bool>>,
) -> Option<Tensor<3>> {
    let device = q.device();
    if mha.quiet_softmax || device.clone().inner() != Device::flex() || q.dtype() != DType::F32 {
        return None;
    }
    let [b, _, _] = q.dims();
    let s2 = k.dims()[1];
    let pad = match key_padding_mask {
        Some(m) => m.clone().float(),
        None => Tensor::<2>::zeros([b, s2], &device),
    };
    // Dropout only in training, as [`super::dropout::dropout`].
    let prob = if mha.dropout.training.is_enabled() && device.is_autodiff() {
        mha.dropout.prob
    } else {
        0.0
    };
    let seed = if prob > 0.0 { draw_seed(&device) } else { 0 };
    let (context, _) = <burn::backend::Dispatch as TrainAttention>::act_attention(
        q.clone().into_dispatch(),
        k.clone().into_dispatch(),
        v.clone().into_dispatch(),
        pad.into_dispatch(),
        Heads {
            n_heads: mha.n_heads,
            min_float: mha.min_float,
            prob,
            seed,
        },
    );
    Some(Tensor::from_dispatch(context))
}

/// The per-call settings: the head count, the fill of padded keys' scores (burn's
/// `min_float`), and the weights' dropout (`prob = 0`: none).
#[derive(Debug, Clone, Copy)]
pub struct Heads {
    pub n_heads: usize,
    pub min_float: f64,
    pub prob: f64,
    pub seed: u64,
}

/// Multi-head attention's core and its gradients. `pad`: `[B, S2]`, 1 where a key is padding.
#[backend_extension(Flex, Autodiff)]
pub trait TrainAttention: Backend {
    /// The context `[B, S1, D]` and the attention weights before dropout, `[B, H, S1, S2]`.
    fn act_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        pad: FloatTensor<Self>,
        heads: Heads,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
    /// `dq`, `dk`, `dv` from the context's `grad` and the forward's weights.
    #[allow(clippy::too_many_arguments)]
    fn act_attention_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        pad: FloatTensor<Self>,
        weights: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        heads: Heads,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Shapes of one call.
#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    s1: usize,
    s2: usize,
    d: usize,
    h: usize,
    dk: usize,
}

impl Dims {
    fn new(q: &FlexTensor, k: &FlexTensor, n_heads: usize) -> Self {
        let (qs, ks) = (q.shape(), k.shape());
        let d = qs[2];
        Self {
            b: qs[0],
            s1: qs[1],
            s2: ks[1],
            d,
            h: n_heads,
            dk: d / n_heads,
        }
    }

    /// Offset of head `h`'s first element of batch `b` in a `[B, S, D]` tensor.
    /// The FLOPs of `products` `S1 x S2 x d_k` products per head (2 forward, 4 backward).
    fn flop(&self, products: usize) -> u64 {
        (2 * products * self.b * self.s1 * self.s2 * self.d) as u64
    }

    fn head(&self, s: usize, b: usize, h: usize) -> usize {
        b * s * self.d + h * self.dk
    }
}

impl TrainAttention for Flex {
    fn act_attention(
        q: FlexTensor,
        k: FlexTensor,
        v: FlexTensor,
        pad: FlexTensor,
        heads: Heads,
    ) -> (FlexTensor, FlexTensor) {
        let n = Dims::new(&q, &k, heads.n_heads);
        let mut span = profile::span(Group::Attention, n.flop(2));
        let clock = PartClock::default();
        let (qs, ks, vs, pad) = (f32s(&q), f32s(&k), f32s(&v), f32s(&pad));
        let scale = (n.dk as f32).sqrt();
        let mask = Mask::new(heads.prob, heads.seed);
        let map = n.s1 * n.s2;
        // Both outputs uninitialized until their gemms write them: zeroing the weights first
        // would be a serial pass (23 MB per call for the encoder at 480x640).
        let n_weights = n.b * n.h * map;
        let mut weights: Vec<f32> = Vec::with_capacity(n_weights);
        let len = n.b * n.s1 * n.d;
        let mut context = Vec::with_capacity(len);
        let out = SharedOut(context.as_mut_ptr());
        weights.spare_capacity_mut()[..n_weights]
            .par_chunks_mut(map)
            .enumerate()
            .for_each_init(Vec::new, |dropped, (task, p)| {
                let (b, h) = (task / n.h, task % n.h);
                let task_start = profile::thread_clock();
                let out = &out;
                // Scores: q_bh · k_bhᵀ (k_bhᵀ element (j, t) at t·D + j), into the task's map.
                // SAFETY: p is the task's S1 x S2 map; without read_dst the gemm writes every
                // element of it and reads none, so it is initialized after, and viewed as floats.
                let p = unsafe {
                    gemm_into(
                        [n.s1, n.s2, n.dk],
                        (p.as_mut_ptr().cast::<f32>(), n.s2),
                        false,
                        (&qs[n.head(n.s1, b, h)..], 1, n.d),
                        (&ks[n.head(n.s2, b, h)..], n.d, 1),
                        false,
                    );
                    &mut *(p as *mut [std::mem::MaybeUninit<f32>] as *mut [f32])
                };
                let pad = &pad[b * n.s2..][..n.s2];
                let part_start = profile::thread_clock();
                for row in p.chunks_exact_mut(n.s2) {
                    softmax::row(row, scale, pad, heads.min_float as f32);
                }
                clock.part(part_start);
                // The dropout of the weights, then the context: p_dropped · v_bh.
                let weights: &[f32] = if heads.prob > 0.0 {
                    dropped.resize(map, 0.0);
                    mask.fill(task * map, dropped);
                    for (m, p) in dropped.iter_mut().zip(p.iter()) {
                        *m *= p;
                    }
                    dropped
                } else {
                    p
                };
                // SAFETY: rows 0..S1 of columns h·d_k.. (d_k of them) of batch b of the
                // context, inside its `len` floats of capacity and this task's alone.
                unsafe {
                    gemm_into(
                        [n.s1, n.dk, n.s2],
                        ({ out }.0.add(n.head(n.s1, b, h)), n.d),
                        false,
                        (weights, 1, n.s2),
                        (&vs[n.head(n.s2, b, h)..], 1, n.d),
                        false,
                    );
                }
                clock.task(task_start);
            });
        if let Some(span) = &mut span {
            span.split_off(Group::Softmax, clock.fraction());
        }
        // SAFETY: the tasks' blocks together are all of `[B, S1, D]` and of the weights, each
        // written by a gemm that reads nothing.
        unsafe {
            context.set_len(len);
            weights.set_len(n_weights);
        }
        (
            tensor(context, vec![n.b, n.s1, n.d]),
            tensor(weights, vec![n.b, n.h, n.s1, n.s2]),
        )
    }

    fn act_attention_backward(
        q: FlexTensor,
        k: FlexTensor,
        v: FlexTensor,
        pad: FlexTensor,
        weights: FlexTensor,
        grad: FlexTensor,
        heads: Heads,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let n = Dims::new(&q, &k, heads.n_heads);
        let mut span = profile::span(Group::Attention, n.flop(4));
        let clock = PartClock::default();
        let (qs, ks, vs, pad) = (f32s(&q), f32s(&k), f32s(&v), f32s(&pad));
        let (ps, dy) = (f32s(&weights), f32s(&grad));
        let scale = (n.dk as f32).sqrt();
        let mask = Mask::new(heads.prob, heads.seed);
        let map = n.s1 * n.s2;
        let (lq, lk) = (n.b * n.s1 * n.d, n.b * n.s2 * n.d);
        let (mut dq, mut dk, mut dv) = (
            Vec::with_capacity(lq),
            Vec::with_capacity(lk),
            Vec::with_capacity(lk),
        );
        let outs = [&mut dq, &mut dk, &mut dv].map(|o| SharedOut(o.as_mut_ptr()));
        (0..n.b * n.h).into_par_iter().for_each_init(
            || (vec![0f32; map], vec![0f32; map], vec![0f32; map]),
            |(m, pm, ds), task| {
                let (b, h) = (task / n.h, task % n.h);
                let task_start = profile::thread_clock();
                let [oq, ok, ov] = &outs;
                let p = &ps[task * map..][..map];
                let (at1, at2) = (n.head(n.s1, b, h), n.head(n.s2, b, h));
                let dy = &dy[at1..];
                // m: the mask (hashed once for both of its uses), pm: the dropped weights p · m.
                if heads.prob > 0.0 {
                    mask.fill(task * map, m);
                } else {
                    m.fill(1.0);
                }
                // ds: dL/d(dropped weights) = dy_bh · v_bhᵀ.
                // SAFETY: ds holds an S1 x S2 map.
                unsafe {
                    gemm_into(
                        [n.s1, n.s2, n.dk],
                        (ds.as_mut_ptr(), n.s2),
                        false,
                        (dy, 1, n.d),
                        (&vs[at2..], n.d, 1),
                        false,
                    );
                }
                for ((o, mi), pi) in pm.iter_mut().zip(m.iter()).zip(p) {
                    *o = mi * pi;
                }
                // dv_bh = (p · m)ᵀ · dy_bh.
                // SAFETY: rows 0..S2 of columns h·d_k.. of batch b of dv: inside its
                // capacity, this task's alone.
                unsafe {
                    gemm_into(
                        [n.s2, n.dk, n.s1],
                        ({ ov }.0.add(at2), n.d),
                        false,
                        (pm, n.s2, 1),
                        (dy, 1, n.d),
                        false,
                    );
                }
                // Back through the dropout and the softmax, the mask fill and the scale:
                // ds = p ∘ (g - Σ g ∘ p) / √d_k with g = ds ∘ mask, 0 at padded keys.
                let pad = &pad[b * n.s2..][..n.s2];
                let part_start = profile::thread_clock();
                for ((dsr, pr), mr) in ds
                    .chunks_exact_mut(n.s2)
                    .zip(p.chunks_exact(n.s2))
                    .zip(m.chunks_exact(n.s2))
                {
                    let mut dot = 0f32;
                    for ((g, p), m) in dsr.iter_mut().zip(pr).zip(mr) {
                        *g *= m;
                        dot += *g * p;
                    }
                    for ((g, p), pad) in dsr.iter_mut().zip(pr).zip(pad) {
                        *g = if *pad > 0.5 {
                            0.0
                        } else {
                            p * (*g - dot) / scale
                        };
                    }
                }
                clock.part(part_start);
                // dq_bh = ds · k_bh, dk_bh = dsᵀ · q_bh.
                // SAFETY: as for dv, this task's block of each.
                unsafe {
                    gemm_into(
                        [n.s1, n.dk, n.s2],
                        ({ oq }.0.add(at1), n.d),
                        false,
                        (ds, 1, n.s2),
                        (&ks[at2..], 1, n.d),
                        false,
                    );
                    gemm_into(
                        [n.s2, n.dk, n.s1],
                        ({ ok }.0.add(at2), n.d),
                        false,
                        (ds, n.s2, 1),
                        (&qs[at1..], 1, n.d),
                        false,
                    );
                }
                clock.task(task_start);
            },
        );
        if let Some(span) = &mut span {
            span.split_off(Group::Softmax, clock.fraction());
        }
        // SAFETY: task (b, h) wrote rows 0..S of columns h·d_k.. (d_k of them) of batch b of
        // each gradient, reading none: together every element of each.
        unsafe {
            dq.set_len(lq);
            dk.set_len(lk);
            dv.set_len(lk);
        }
        (
            tensor(dq, vec![n.b, n.s1, n.d]),
            tensor(dk, vec![n.b, n.s2, n.d]),
            tensor(dv, vec![n.b, n.s2, n.d]),
        )
    }
}

/// The attention core's backward step.
#[derive(Debug)]
struct AttentionBackward;

impl<B: Backend + TrainAttention> Backward<B, 3> for AttentionBackward {
    /// `q`, `k`, `v`, `pad`, the weights, the settings.
    type State = (
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        Heads,
    );

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (q, k, v, pad, weights, heads) = ops.state;
        let (dq, dk, dv) = B::act_attention_backward(q, k, v, pad, weights, grad, heads);
        let [pq, pk, pv] = ops.parents;
        for (parent, g) in [(pq, dq), (pk, dk), (pv, dv)] {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

impl<B: Backend + TrainAttention, C: CheckpointStrategy> TrainAttention for Autodiff<B, C> {
    fn act_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        pad: FloatTensor<Self>,
        heads: Heads,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let prep = AttentionBackward
            .prepare::<C>([q.node(), k.node(), v.node()])
            .compute_bound()
            .stateful();
        let (q, k, v, pad) = (
            q.into_primitive(),
            k.into_primitive(),
            v.into_primitive(),
            pad.into_primitive(),
        );
        let (context, weights) =
            B::act_attention(q.clone(), k.clone(), v.clone(), pad.clone(), heads);
        let weights_out = FloatTensor::<Self>::new(weights.clone());
        let context = match prep {
            OpsKind::Tracked(prep) => prep.finish((q, k, v, pad, weights, heads), context),
            OpsKind::UnTracked(prep) => prep.finish(context),
        };
        (context, weights_out)
    }

    fn act_attention_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        pad: FloatTensor<Self>,
        weights: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        heads: Heads,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (dq, dk, dv) = B::act_attention_backward(
            q.into_primitive(),
            k.into_primitive(),
            v.into_primitive(),
            pad.into_primitive(),
            weights.into_primitive(),
            grad.into_primitive(),
            heads,
        );
        // Untracked: second derivatives are not needed by training.
        (
            FloatTensor::<Self>::new(dq),
            FloatTensor::<Self>::new(dk),
            FloatTensor::<Self>::new(dv),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::dropout::keep_mask;
    use crate::testing::{max_err, vals};
    use burn::backend::Dispatch;
    use burn::tensor::TensorData;
    use burn::tensor::activation::softmax;

    /// The context and `dq`, `dk`, `dv` against burn's ops in `MultiHeadAttention`'s order
    /// (heads split, scores scaled, padded keys filled, softmax, dropout by the same mask,
    /// times v, heads joined), with and without dropout, for cross-attention shapes (S1 ≠ S2,
    /// an odd map size so that masks start mid-hash) with some keys padded.
    #[test]
    fn matches_burns_attention_and_its_gradients() {
        let device = Device::flex().autodiff();
        let (b, s1, s2, h, dk) = (2, 7, 5, 3, 4);
        let d = h * dk;
        let data = |len: usize, f: fn(usize) -> f32| (0..len).map(f).collect::<Vec<f32>>();
        let qv = data(b * s1 * d, |i| ((i * 37 % 29) as f32 - 14.0) / 7.0);
        let kv = data(b * s2 * d, |i| ((i * 53 % 31) as f32 - 15.0) / 8.0);
        let vv = data(b * s2 * d, |i| ((i * 11 % 23) as f32 - 11.0) / 5.0);
        let wv = data(b * s1 * d, |i| (i % 7) as f32 - 3.0);
        // Batch 0: the last two keys padded; batch 1: the first.
        let padv: Vec<bool> = (0..b * s2).map(|i| i == 3 || i == 4 || i == s2).collect();
        let t = |v: &Vec<f32>, s: usize| {
            Tensor::<3>::from_data(TensorData::new(v.clone(), [b, s, d]), &device).require_grad()
        };
        let pad = Tensor::<2, Bool>::from_data(TensorData::new(padv, [b, s2]), &device);
        let min_float = -1.0e4;
        for prob in [0.0, 0.4] {
            let seed = 1234;
            let heads = Heads {
                n_heads: h,
                min_float,
                prob,
                seed,
            };
            let (q1, k1, v1) = (t(&qv, s1), t(&kv, s2), t(&vv, s2));
            let (ctx, _) = Dispatch::act_attention(
                q1.clone().into_dispatch(),
                k1.clone().into_dispatch(),
                v1.clone().into_dispatch(),
                pad.clone().float().into_dispatch(),
                heads,
            );
            let ours = Tensor::<3>::from_dispatch(ctx);

            let (q2, k2, v2) = (t(&qv, s1), t(&kv, s2), t(&vv, s2));
            let split = |x: Tensor<3>, s: usize| x.reshape([b, s, h, dk]).swap_dims(1, 2);
            let scores = split(q2.clone(), s1)
                .matmul(split(k2.clone(), s2).transpose())
                .div_scalar((dk as f32).sqrt())
                .mask_fill(pad.clone().reshape([b, 1, 1, s2]), min_float);
            let mut weights = softmax(scores, 3);
            if prob > 0.0 {
                let m = keep_mask(b * h * s1 * s2, prob, seed);
                weights =
                    weights * Tensor::<4>::from_data(TensorData::new(m, [b, h, s1, s2]), &device);
            }
            let burns = weights
                .matmul(split(v2.clone(), s2))
                .swap_dims(1, 2)
                .reshape([b, s1, d]);

            let e = max_err(&vals(ours.clone()), &vals(burns.clone()));
            assert!(e < 1e-5, "prob {prob}: context {e}");
            let w = Tensor::<3>::from_data(TensorData::new(wv.clone(), [b, s1, d]), &device);
            let g1 = (ours * w.clone()).sum().backward();
            let g2 = (burns * w).sum().backward();
            for (name, a, z) in [("dq", &q1, &q2), ("dk", &k1, &k2), ("dv", &v1, &v2)] {
                let e = max_err(&vals(a.grad(&g1).unwrap()), &vals(z.grad(&g2).unwrap()));
                assert!(e < 1e-4, "prob {prob}: {name} {e}");
            }
        }
    }
}
