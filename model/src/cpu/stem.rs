//! The backbone's stem for training on the CPU: conv1 (7x7, stride 2), its frozen batch norm
//! and ReLU, and the 3x3 stride-2 max pool after it as one op ([`TrainStem`]), forward and
//! backward.
//!
//! Apart, the stem wrote its convolution's output (157 MB at batch 8, 480x640), read it back
//! in the max pool, and in the backward wrote the pool's input gradient of that size, masked it
//! and read it again in the weight gradient; burn's max pool and its backward alone were about
//! 0.6 s of a 480x640 training step (docs/cpu-kernels.md). Here the convolution runs in bands of output rows whose
//! im2col, output and pooling stay in L2, and only the pooled map and each maximum's position
//! in its window are kept. The backward rebuilds each band's output gradient from those (the
//! ReLU mask is the pooled value's: the position a gradient goes to holds the window's
//! maximum) and feeds it straight to the weight gradient's product.
//!
//! The same function as the separate ops, in their order of operations: `y · scale + shift`,
//! burn-flex's ReLU (NaN passes), burn-flex's max pool (the first maximum of a window in row
//! order wins; a NaN wins over every number, the last NaN over an earlier one), the pool's
//! gradient summed in output order. Only the weight gradient's sums run in another order (a
//! test holds the op to the separate ops). The input gradient, never needed by ACT (the images
//! do not train), goes through the whole output gradient and [`TrainConv`].

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::nn::pool::MaxPool2d;
use burn::tensor::Tensor;
use rayon::prelude::*;

use super::base::{SharedOut, f32s, tensor};
use super::conv::{Epilogue, Geometry, TrainConv, train_padding, weight_grad_tiles};
use super::gemm::{Parallelism, gemm_call};
use super::profile::{self, Group};

/// `maxpool(relu(conv1(x) · scale + shift))` through [`TrainStem`] where it runs (the Flex
/// device, a convolution [`TrainConv`] takes, and ResNet's pool: 3x3, stride 2, padding 1);
/// `None` elsewhere, for the separate ops.
pub fn stem(
    conv: &Conv2d,
    pool: &MaxPool2d,
    x: &Tensor<4>,
    epilogue: Epilogue,
) -> Option<Tensor<4>> {
    let padding = train_padding(conv, x)?;
    let resnet_pool = pool.kernel_size == [3, 3]
        && pool.stride == [2, 2]
        && pool.dilation == [1, 1]
        && !pool.ceil_mode
        && matches!(pool.padding, PaddingConfig2d::Explicit(1, 1, 1, 1));
    if !resnet_pool || !epilogue.relu {
        return None;
    }
    let out = <burn::backend::Dispatch as TrainStem>::act_stem(
        x.clone().into_dispatch(),
        conv.weight.val().into_dispatch(),
        epilogue,
        conv.stride[0],
        padding,
    );
    Some(Tensor::from_dispatch(out.0))
}

/// The stem as one op, and the two gradients of its convolution. `positions`: where each pooled
/// value came from in its 3x3 window (`ky · 3 + kx`, as floats).
#[backend_extension(Flex, Autodiff)]
pub trait TrainStem: Backend {
    /// The pooled map `[B, Cout, Hp, Wp]` and the positions, of the same shape.
    fn act_stem(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
    /// The weight gradient from the pooled map's `grad`.
    #[allow(clippy::too_many_arguments)]
    fn act_stem_weight_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        pooled: FloatTensor<Self>,
        positions: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        scale: Vec<f32>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// The convolution's whole output gradient `[B, Cout, Ho, Wo]` from the pooled map's
    /// `grad` (for the input gradient).
    #[allow(clippy::too_many_arguments)]
    fn act_stem_conv_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        pooled: FloatTensor<Self>,
        positions: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        scale: Vec<f32>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
}

/// The pooled map's size along an axis of `len` convolution outputs (3 wide, stride 2, padding 1).
fn pooled_len(len: usize) -> usize {
    (len - 1) / 2 + 1
}

/// The window rows (or columns) `2·p - 1 ..= 2·p + 1` inside `0..len`, as the window's first
/// tap inside (1 where the first falls on the padding) and the range.
fn window(p: usize, len: usize) -> (usize, std::ops::Range<usize>) {
    let first = usize::from(p == 0);
    (first, 2 * p + first - 1..(2 * p + 2).min(len))
}

/// Pooled outputs `pys` of one channel plane from convolution rows `rows` (`plane`: those rows,
/// `Wo` apart), as burn-flex's max pool picks them; values and positions into `out` and `pos`
/// (`Wp` apart). Each window row's pick first, then the pick among the rows': the first maximum
/// in row order is the first row's holding it, at its first place in that row, and the last
/// NaN the last row's with one, at its last, so the two steps pick what one scan would. The
/// rows' picks (values and places) are made once for the two windows that share a row.
#[inline(always)]
fn pool_rows(
    plane: &[f32],
    rows: std::ops::Range<usize>,
    (out_h, out_w): (usize, usize),
    pys: std::ops::Range<usize>,
    (out, pos): (&mut [f32], &mut [f32]),
    (hv, hk): (&mut Vec<f32>, &mut Vec<f32>),
) {
    let wp = pooled_len(out_w);
    // The later candidate `v` replaces the pick `b` as one scan would have it.
    let later = |b: f32, v: f32| (v > b) | v.is_nan();
    hv.resize(rows.len() * wp, 0.0);
    hk.resize(rows.len() * wp, 0.0);
    for (r, (hv, hk)) in hv
        .chunks_exact_mut(wp)
        .zip(hk.chunks_exact_mut(wp))
        .enumerate()
    {
        let row = &plane[r * out_w..][..out_w];
        let edge = |px: usize| {
            let (kx0, wx) = window(px, out_w);
            let (mut b, mut k) = (row[wx.start], kx0 as f32);
            for (kx, c) in (kx0 + 1..).zip(wx.start + 1..wx.end) {
                if later(b, row[c]) {
                    (b, k) = (row[c], kx as f32);
                }
            }
            (b, k)
        };
        // Windows 1..full lie inside the row (columns 2·px - 1 ..= 2·px + 1); written without
        // branches so that they vectorize.
        let full = if out_w >= 3 {
            ((out_w - 2) / 2 + 1).min(wp)
        } else {
            1
        };
        (hv[0], hk[0]) = edge(0);
        for px in 1..full {
            let c = 2 * px - 1;
            let (v0, v1, v2) = (row[c], row[c + 1], row[c + 2]);
            let t1 = later(v0, v1);
            let (b, k) = (if t1 { v1 } else { v0 }, if t1 { 1.0 } else { 0.0 });
            let t2 = later(b, v2);
            hv[px] = if t2 { v2 } else { b };
            hk[px] = if t2 { 2.0 } else { k };
        }
        for px in full..wp {
            (hv[px], hk[px]) = edge(px);
        }
    }
    for (i, py) in pys.enumerate() {
        let (ky0, wy) = window(py, out_h);
        let (o, p) = (&mut out[i * wp..][..wp], &mut pos[i * wp..][..wp]);
        let first = (wy.start - rows.start) * wp;
        let base = (ky0 * 3) as f32;
        for px in 0..wp {
            (o[px], p[px]) = (hv[first + px], base + hk[first + px]);
        }
        for (ky, iy) in (ky0 + 1..).zip(wy.start + 1..wy.end) {
            let at = (iy - rows.start) * wp;
            let (v, k) = (&hv[at..][..wp], &hk[at..][..wp]);
            let base = (ky * 3) as f32;
            for px in 0..wp {
                let t = later(o[px], v[px]);
                o[px] = if t { v[px] } else { o[px] };
                p[px] = if t { base + k[px] } else { p[px] };
            }
        }
    }
}

/// [`pool_rows`] compiled for the instruction set in use (its loops vectorize).
fn pool_rows_isa(
    plane: &[f32],
    rows: std::ops::Range<usize>,
    dims: (usize, usize),
    pys: std::ops::Range<usize>,
    out: (&mut [f32], &mut [f32]),
    h: (&mut Vec<f32>, &mut Vec<f32>),
) {
    #[cfg(target_arch = "x86_64")]
    {
        use super::isa::{Isa, isa};
        #[target_feature(enable = "avx512f")]
        fn avx512(
            plane: &[f32],
            rows: std::ops::Range<usize>,
            dims: (usize, usize),
            pys: std::ops::Range<usize>,
            out: (&mut [f32], &mut [f32]),
            h: (&mut Vec<f32>, &mut Vec<f32>),
        ) {
            pool_rows(plane, rows, dims, pys, out, h)
        }
        #[target_feature(enable = "avx2")]
        fn avx2(
            plane: &[f32],
            rows: std::ops::Range<usize>,
            dims: (usize, usize),
            pys: std::ops::Range<usize>,
            out: (&mut [f32], &mut [f32]),
            h: (&mut Vec<f32>, &mut Vec<f32>),
        ) {
            pool_rows(plane, rows, dims, pys, out, h)
        }
        match isa() {
            // SAFETY: the CPU has AVX-512F.
            Isa::Avx512 => return unsafe { avx512(plane, rows, dims, pys, out, h) },
            // SAFETY: the CPU has AVX2.
            Isa::Avx2 => return unsafe { avx2(plane, rows, dims, pys, out, h) },
            Isa::Sse | Isa::Generic => {}
        }
    }
    pool_rows(plane, rows, dims, pys, out, h)
}

/// The forward: bands of pooled rows per task, each band's convolution rows (one row shared with
/// the band before is computed again) as an im2col tile and one single-threaded gemm, the
/// epilogue and the pool while they are in cache.
fn stem_forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    epilogue: &Epilogue,
    stride: usize,
    padding: usize,
) -> (FlexTensor, FlexTensor) {
    let g = Geometry::new(x, weight, stride, padding);
    let (xs, w) = (f32s(x), f32s(weight));
    let (hp, wp) = (pooled_len(g.out_h), pooled_len(g.out_w));
    let (k, cout, ow) = (g.k(), g.cout, g.out_w);
    let band = (g.tile_rows().0 / 2).max(1);
    let bands = hp.div_ceil(band);
    let phased = g.phases(&xs, 0..g.batch);
    let plane = hp * wp;
    let mut pooled = vec![0f32; g.batch * cout * plane];
    let mut positions = vec![0f32; g.batch * cout * plane];
    let (out, pos) = (
        SharedOut(pooled.as_mut_ptr()),
        SharedOut(positions.as_mut_ptr()),
    );
    let Epilogue { scale, shift, .. } = epilogue;
    (0..g.batch * bands).into_par_iter().for_each_init(
        || (Vec::new(), Vec::new(), (Vec::new(), Vec::new())),
        |(col, y, (hv, hk)), i| {
            let (j, b) = (i / bands, i % bands);
            let pys = b * band..((b + 1) * band).min(hp);
            let rows = (2 * pys.start).saturating_sub(1)..(2 * pys.end).min(g.out_h);
            g.col_rows(&phased, j, rows.clone(), col);
            let tn = rows.len() * ow;
            y.resize(cout * tn, 0.0);
            // SAFETY: y is Cout x tn row-major; w is Cout x K and col K x tn, row-major.
            unsafe {
                gemm_call(
                    [cout, tn, k],
                    (y.as_mut_ptr(), tn),
                    false,
                    (&w, 1, k),
                    (col.as_ptr(), 1, tn),
                    Parallelism::None,
                );
            }
            for (c, yc) in y.chunks_exact_mut(tn).enumerate() {
                let (s, t) = (scale[c], shift[c]);
                // burn's order: `y * scale`, `+ shift`, then burn-flex's ReLU (NaN passes).
                for v in yc.iter_mut() {
                    let a = *v * s + t;
                    *v = if a.is_nan() || a > 0.0 { a } else { 0.0 };
                }
                let at = (j * cout + c) * plane + pys.start * wp;
                let n = pys.len() * wp;
                // SAFETY: this task alone writes pooled rows `pys` of plane (j, c), inside
                // both outputs.
                let (o, p) = unsafe {
                    (
                        std::slice::from_raw_parts_mut({ out }.0.add(at), n),
                        std::slice::from_raw_parts_mut({ pos }.0.add(at), n),
                    )
                };
                let h = (&mut *hv, &mut *hk);
                pool_rows_isa(yc, rows.clone(), (g.out_h, ow), pys.clone(), (o, p), h);
            }
        },
    );
    let shape = [g.batch, cout, hp, wp];
    (tensor(pooled, shape), tensor(positions, shape))
}

/// The convolution's output gradient over rows `rows` of image `j`, `Cout` planes of
/// `rows.len() · Wo` into `dy`: the pooled `grad`s added where their maxima were, in output
/// order (burn's max pool backward), kept where the maximum passed ReLU (> 0 or NaN), times the
/// batch norm's scale.
fn conv_grad_rows(
    g: &Geometry,
    (pooled, positions, grad): (&[f32], &[f32], &[f32]),
    scale: &[f32],
    j: usize,
    rows: std::ops::Range<usize>,
    dy: &mut [f32],
) {
    let (hp, wp, ow) = (pooled_len(g.out_h), pooled_len(g.out_w), g.out_w);
    let tn = rows.len() * ow;
    // Pooled rows whose windows reach `rows`: `2·py - 1 <= last` and `2·py + 1 >= first`.
    let pys = rows.start.saturating_sub(1).div_ceil(2)..(rows.end / 2 + 1).min(hp);
    for (c, d) in dy.chunks_exact_mut(tn).enumerate() {
        d.fill(0.0);
        let plane = (j * g.cout + c) * hp * wp;
        for py in pys.clone() {
            for px in 0..wp {
                let at = plane + py * wp + px;
                let p = positions[at] as usize;
                let iy = (2 * py + p / 3).wrapping_sub(1);
                if !rows.contains(&iy) {
                    continue;
                }
                let v = pooled[at];
                if v.is_nan() || v > 0.0 {
                    let ix = (2 * px + p % 3).wrapping_sub(1);
                    let e = &mut d[(iy - rows.start) * ow + ix];
                    *e += grad[at];
                }
            }
        }
        let s = scale[c];
        for v in d.iter_mut() {
            *v *= s;
        }
    }
}

impl TrainStem for Flex {
    fn act_stem(
        x: FlexTensor,
        weight: FlexTensor,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> (FlexTensor, FlexTensor) {
        let flop = Geometry::new(&x, &weight, stride, padding).flop();
        let _span = profile::span(Group::Convolution, flop);
        stem_forward(&x, &weight, &epilogue, stride, padding)
    }

    fn act_stem_weight_backward(
        x: FlexTensor,
        weight: FlexTensor,
        pooled: FlexTensor,
        positions: FlexTensor,
        grad: FlexTensor,
        scale: Vec<f32>,
        stride: usize,
        padding: usize,
    ) -> FlexTensor {
        let g = Geometry::new(&x, &weight, stride, padding);
        let _span = profile::span(Group::Convolution, g.flop());
        let (xs, pooled, positions, grad) =
            (f32s(&x), f32s(&pooled), f32s(&positions), f32s(&grad));
        let saved = (&pooled[..], &positions[..], &grad[..]);
        weight_grad_tiles(&g, &xs, g.tile_rows().0, |j, rows, buf| {
            buf.resize(g.cout * rows.len() * g.out_w, 0.0);
            conv_grad_rows(&g, saved, &scale, j, rows, buf);
            None
        })
    }

    fn act_stem_conv_grad(
        x: FlexTensor,
        weight: FlexTensor,
        pooled: FlexTensor,
        positions: FlexTensor,
        grad: FlexTensor,
        scale: Vec<f32>,
        stride: usize,
        padding: usize,
    ) -> FlexTensor {
        let g = Geometry::new(&x, &weight, stride, padding);
        let (pooled, positions, grad) = (f32s(&pooled), f32s(&positions), f32s(&grad));
        let saved = (&pooled[..], &positions[..], &grad[..]);
        let p = g.pixels();
        let mut dy = vec![0f32; g.batch * g.cout * p];
        dy.par_chunks_mut(g.cout * p)
            .enumerate()
            .for_each(|(j, d)| {
                conv_grad_rows(&g, saved, &scale, j, 0..g.out_h, d);
            });
        tensor(dy, [g.batch, g.cout, g.out_h, g.out_w])
    }
}

/// The stem's backward step: the weight gradient (and the input gradient where `x` tracks one)
/// from the pooled map's gradient.
#[derive(Debug)]
struct StemBackward;

impl<B: Backend + TrainStem + TrainConv> Backward<B, 2> for StemBackward {
    /// `x`, `weight`, the pooled map, the positions, the scale, stride, padding.
    type State = (
        NodeId,
        NodeId,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        Vec<f32>,
        usize,
        usize,
    );

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, weight_state, pooled, positions, scale, stride, padding) = ops.state;
        let [node_x, node_weight] = ops.parents.map(|p| p.map(|n| n.id));
        let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
        let weight = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(weight_state);
        if let Some(node) = node_x {
            let dy = B::act_stem_conv_grad(
                x.clone(),
                weight.clone(),
                pooled.clone(),
                positions.clone(),
                grad.clone(),
                scale.clone(),
                stride,
                padding,
            );
            let dx = B::act_conv2d_x_backward(x.clone(), weight.clone(), dy, stride, padding);
            grads.register::<B>(node, dx);
        }
        if let Some(node) = node_weight {
            let dw = B::act_stem_weight_backward(
                x, weight, pooled, positions, grad, scale, stride, padding,
            );
            grads.register::<B>(node, dw);
        }
    }
}

impl<B: Backend + TrainStem + TrainConv, C: CheckpointStrategy> TrainStem for Autodiff<B, C> {
    fn act_stem(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let scale = epilogue.scale.clone();
        let forward = |x: FloatTensor<Self>, weight: FloatTensor<Self>| {
            B::act_stem(
                x.into_primitive(),
                weight.into_primitive(),
                epilogue,
                stride,
                padding,
            )
        };
        match StemBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let (pooled, positions) = forward(x, weight);
                let saved = (pooled.clone(), positions.clone());
                let state = (
                    x_state,
                    weight_state,
                    saved.0,
                    saved.1,
                    scale,
                    stride,
                    padding,
                );
                (
                    prep.finish(state, pooled),
                    FloatTensor::<Self>::new(positions),
                )
            }
            OpsKind::UnTracked(prep) => {
                let (pooled, positions) = forward(x, weight);
                (prep.finish(pooled), FloatTensor::<Self>::new(positions))
            }
        }
    }

    // Untracked: second derivatives are not needed by training.
    fn act_stem_weight_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        pooled: FloatTensor<Self>,
        positions: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        scale: Vec<f32>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        FloatTensor::<Self>::new(B::act_stem_weight_backward(
            x.into_primitive(),
            weight.into_primitive(),
            pooled.into_primitive(),
            positions.into_primitive(),
            grad.into_primitive(),
            scale,
            stride,
            padding,
        ))
    }

    fn act_stem_conv_grad(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        pooled: FloatTensor<Self>,
        positions: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        scale: Vec<f32>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        FloatTensor::<Self>::new(B::act_stem_conv_grad(
            x.into_primitive(),
            weight.into_primitive(),
            pooled.into_primitive(),
            positions.into_primitive(),
            grad.into_primitive(),
            scale,
            stride,
            padding,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::vals;
    use burn::module::Param;
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::pool::MaxPool2dConfig;
    use burn::tensor::{Device, TensorData, activation};

    /// Small integers from a fixed sequence: every sum the stem makes is exact in f32 in any
    /// order, so the fused op and the separate ops must agree to the bit, ties included.
    fn ints(n: usize, seed: u64, range: i64) -> Vec<f32> {
        let mut z = seed;
        (0..n)
            .map(|_| {
                z = z
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((z >> 33) as i64 % (2 * range + 1) - range) as f32
            })
            .collect()
    }

    /// Output, weight gradient and input gradient against burn's conv2d, the batch norm as
    /// burn's multiply and add, ReLU and burn's max pool, on odd and even sizes whose bands and
    /// tiles split the map several ways, with scales of either sign.
    #[test]
    fn matches_the_separate_ops() {
        let device = Device::flex().autodiff();
        for (cout, [b, h, w]) in [(8, [2, 19, 23]), (5, [1, 32, 40]), (3, [2, 14, 9])] {
            let conv = Conv2dConfig::new([3, cout], [7, 7])
                .with_stride([2, 2])
                .with_padding(PaddingConfig2d::Explicit(3, 3, 3, 3))
                .with_bias(false)
                .init(&device);
            let weight = Tensor::<4>::from_data(
                TensorData::new(ints(cout * 147, 1, 2), [cout, 3, 7, 7]),
                &device,
            );
            let conv = Conv2d {
                weight: Param::from_tensor(weight),
                ..conv
            };
            let pool = MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init();
            let scale: Vec<f32> = (0..cout)
                .map(|c| [0.5, 1.0, -1.0, 2.0, -0.5][c % 5])
                .collect();
            let shift: Vec<f32> = ints(cout, 2, 3);
            let epilogue = Epilogue {
                scale: scale.clone(),
                shift: shift.clone(),
                relu: true,
            };
            let xv = ints(b * 3 * h * w, 3, 2);
            let x = || {
                Tensor::<4>::from_data(TensorData::new(xv.clone(), [b, 3, h, w]), &device)
                    .require_grad()
            };
            let (x1, x2) = (x(), x());
            let ours = stem(&conv, &pool, &x1, epilogue).expect("the stem runs fused on Flex");
            let per_channel =
                |v: &[f32]| Tensor::<1>::from_floats(v, &device).reshape([1, cout, 1, 1]);
            let z = conv.forward(x2.clone()) * per_channel(&scale) + per_channel(&shift);
            let theirs = pool.forward(activation::relu(z));
            let what = format!("{cout} channels, {b}x{h}x{w}");
            assert_eq!(ours.dims(), theirs.dims(), "{what}");
            assert_eq!(vals(ours.clone()), vals(theirs.clone()), "{what}: output");
            let dims = theirs.dims();
            let r = Tensor::<4>::from_data(
                TensorData::new(ints(dims.iter().product(), 4, 3), dims),
                &device,
            );
            let g_ours = (ours * r.clone()).sum().backward();
            let g_theirs = (theirs * r).sum().backward();
            let w = conv.weight.val();
            let grad = |t: &Tensor<4>, g| vals(t.grad(g).expect("a gradient"));
            assert_eq!(grad(&w, &g_ours), grad(&w, &g_theirs), "{what}: dw");
            assert_eq!(grad(&x1, &g_ours), grad(&x2, &g_theirs), "{what}: dx");
        }
    }

    /// The two-step pick against one scan in burn-flex's order (first maximum; a NaN over
    /// every number, the last NaN over an earlier one), on planes full of ties and NaNs.
    #[test]
    fn pool_rows_picks_as_one_scan() {
        for (out_h, out_w) in [(7, 9), (6, 8), (1, 1), (2, 3), (5, 2)] {
            for seed in 0..20 {
                let plane: Vec<f32> = ints(out_h * out_w, seed, 2)
                    .into_iter()
                    .map(|v| if v == -2.0 { f32::NAN } else { v.max(0.0) })
                    .collect();
                let (hp, wp) = (pooled_len(out_h), pooled_len(out_w));
                let (mut out, mut pos) = (vec![0f32; hp * wp], vec![0f32; hp * wp]);
                let h = (&mut Vec::new(), &mut Vec::new());
                let dims = (out_h, out_w);
                pool_rows_isa(&plane, 0..out_h, dims, 0..hp, (&mut out, &mut pos), h);
                for py in 0..hp {
                    for px in 0..wp {
                        let (mut best, mut at) = (f32::NEG_INFINITY, None);
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) =
                                    ((2 * py + ky).wrapping_sub(1), (2 * px + kx).wrapping_sub(1));
                                if iy >= out_h || ix >= out_w {
                                    continue;
                                }
                                let v = plane[iy * out_w + ix];
                                if at.is_none() || v > best || v.is_nan() {
                                    (best, at) = (v, Some(ky * 3 + kx));
                                }
                            }
                        }
                        let i = py * wp + px;
                        let what = format!("{out_h}x{out_w} seed {seed} at ({py}, {px})");
                        assert_eq!(out[i].to_bits(), best.to_bits(), "{what}: value");
                        assert_eq!(Some(pos[i] as usize), at, "{what}: position");
                    }
                }
            }
        }
    }
}
