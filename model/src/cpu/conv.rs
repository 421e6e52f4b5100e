//! The backbone's convolutions for training on the CPU: forward, input gradient and weight
//! gradient as im2col and one `gemm` call each over a group of images, wired into burn's
//! autodiff as a backend extension ([`TrainConv`]).
//!
//! burn Flex's own convolution ran a ResNet-18 training step's trunk (batch 8 at 96x128) in
//! 118 ms forward and 300 ms backward, against PyTorch's 49 and 92: its backward goes through a
//! transposed convolution and a per-image weight convolution whose gemms are thin (a third of the
//! time in the 1-row microkernel), and layer3/layer4 maps of 48 and 12 pixels make per-image
//! gemms thinner still. Here the images of a group share one gemm, with the image index folded
//! into the pixel axis:
//!
//! - forward: `Y[Cout, N] = W[Cout, K] · col[K, N]`, `K = Cin·kh·kw`, `N = images · Ho·Wo`;
//! - weight gradient: `dW[Cout, K] = dY[Cout, N] · col[K, N]^T`, accumulated over groups; with
//!   64 or 128 output channels its transpose `dW^T = col · dY^T`, the pixel axis cut into fixed
//!   chunks, one single-threaded gemm each ([`weight_grad_t`]): the gemm crate neither splits a
//!   product over its reduction axis nor runs the thin `Cout x K` orientation fast;
//! - input gradient: `dcol[K, N] = W^T · dY`, scattered back by col2im, image by image.
//!
//! On maps of at least [`TILE_PIXELS`] output pixels (the stem; layer1 and layer2 at 480x640)
//! the forward and the weight gradient make the im2col tile by tile instead, each tile in L2 from
//! being written to being read, and the weight gradient reads dY in place: the whole matrix was
//! 45 MB per image at the stem, written and read back through memory. Strided kernels read
//! phase-split input rows, so every run of an im2col row is one copy. The im2col matrices and
//! gathered gradients are reused buffers ([`Scratch`]): fresh ones of this size came from mmap,
//! their page faults and zeroing as costly as filling them.
//!
//! The 3x3 stride-1 convolutions on maps of at least 256 pixels take [`winograd`] (as at
//! inference) for the forward and the input gradient instead: the input gradient of such a
//! convolution is the same convolution with the kernel flipped and its channel axes swapped.
//! Their weight gradient takes [`winograd_grad`], the same transforms run backwards.
//!
//! The backbone's convolutions take [`conv2d_bn`]: the frozen batch norm after each, the block's
//! residual and ReLU applied in one parallel pass over the output, and their backward steps in
//! one pass over the gradient, with burn's order of operations, so the bits are those of the
//! separate ops. That took the trunk (batch 8 at 96x128, `time_backbone_train`, three rounds
//! beside the previous build) from 117-142 to 106-111 ms forward and 275-303 to 250-274 ms
//! backward.
//!
//! The gemm crate splits each call over the output tile, the Winograd passes split over tiles,
//! and the chunked weight gradients add their partial sums in chunk order, so every sum runs in
//! a fixed order and a step gives the same bits on every run (exact resume depends on it; a test
//! holds it).
//!
//! Only square convolutions without groups or dilation come here (all of ResNet-18's and the
//! 1x1 input projection); the rest, and every other device, keep burn's `conv2d`.
//! The stem's convolution goes with its max pool through `cpu::stem`, which builds on the
//! tiles here.

use burn::backend::TensorMetadata;
use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, NodeGuard, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::{ActivationOps, ConvOptions, FloatTensorOps, ModuleOps};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Device, Tensor, TensorData};
use rayon::prelude::*;

use super::base::{SharedOut, f32s, in_place, tensor, transpose};
use super::gemm::{Parallelism, gemm_call, gemm_slice};
use super::profile::{self, Group};
use super::winograd::{self, winograd_tile};
use super::winograd_grad;

/// At most this many floats of im2col matrix per gemm group (64 MB); a group has at least one
/// image. The unit tests use a small bound so that they see groups of one and of several images.
#[cfg(not(test))]
const GROUP_COL_FLOATS: usize = 16 << 20;
#[cfg(test)]
const GROUP_COL_FLOATS: usize = 20_000;

/// Scratch buffers (im2col matrices, gathered gradients, gemm outputs) kept between calls, so
/// that a step reuses their pages: a fresh buffer of this size comes from mmap, and its page
/// faults and the kernel's zeroing cost about as much as filling it (the stem's 14.5 MB im2col at
/// batch 8, 96x128). At most [`SCRATCH_KEEP`] are kept.
static SCRATCH: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());
const SCRATCH_KEEP: usize = 6;

/// A scratch buffer of `len` floats whose values are unspecified (the previous user's):
/// every caller writes all of it before reading.
struct Scratch(Vec<f32>);

impl Scratch {
    fn take(len: usize) -> Self {
        let mut pool = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
        // The smallest kept buffer that holds `len`, else the largest (grown).
        let pick = (0..pool.len())
            .filter(|&i| pool[i].capacity() >= len)
            .min_by_key(|&i| pool[i].capacity())
            .or_else(|| (0..pool.len()).max_by_key(|&i| pool[i].capacity()));
        let mut v = pick.map(|i| pool.swap_remove(i)).unwrap_or_default();
        drop(pool);
        if v.len() >= len {
            v.truncate(len);
        } else {
            v.resize(len, 0.0);
        }
        Self(v)
    }
}

impl std::ops::Deref for Scratch {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl std::ops::DerefMut for Scratch {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let mut pool = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
        pool.push(std::mem::take(&mut self.0));
        if pool.len() > SCRATCH_KEEP {
            // Drop the smallest.
            if let Some(i) = (0..pool.len()).min_by_key(|&i| pool[i].capacity()) {
                pool.swap_remove(i);
            }
        }
    }
}

/// The padding [`TrainConv`] computes `conv` on `x` with, or `None` where burn's `conv2d` runs:
/// square convolutions without groups or dilation, f32 on the Flex device.
pub fn train_padding(conv: &Conv2d, x: &Tensor<4>) -> Option<usize> {
    let [kh, kw] = conv.kernel_size;
    let padding = match conv.padding {
        PaddingConfig2d::Explicit(ph, pw, ph2, pw2) if ph == pw && ph == ph2 && pw == pw2 => ph,
        PaddingConfig2d::Valid => 0,
        _ => return None,
    };
    let plain =
        conv.groups == 1 && conv.dilation == [1, 1] && kh == kw && conv.stride[0] == conv.stride[1];
    (plain && x.device().inner() == Device::flex() && x.dtype() == DType::F32).then_some(padding)
}

/// `conv.forward(x)` through [`TrainConv`] on the Flex device when the convolution is one it
/// handles (a bias is added after it); burn's otherwise.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = train_padding(conv, &x) else {
        return conv.forward(x);
    };
    let out = <burn::backend::Dispatch as TrainConv>::act_conv2d(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        conv.stride[0],
        padding,
    );
    let y: Tensor<4> = Tensor::from_dispatch(out);
    match &conv.bias {
        Some(b) => {
            let c = b.dims()[0];
            y + b.val().reshape([1, c, 1, 1])
        }
        None => y,
    }
}

/// What follows a backbone convolution, per output channel `c`:
/// `relu?(y · scale[c] + shift[c] + residual?)` (a frozen batch norm, the block's residual, ReLU).
#[derive(Debug, Clone)]
pub struct Epilogue {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
    pub relu: bool,
}

/// `relu?(conv(x) · scale + shift + residual?)` as one op: `conv` bias-free, with the padding
/// [`train_padding`] gave. The separate ops (burn's broadcast multiply and add, the residual add,
/// ReLU, and their backward steps) were four passes over each feature map forward and three
/// backward, each into a fresh buffer on one thread; here it is one pass each way, in the same
/// order of operations, so the same bits (a test holds it).
pub fn conv2d_bn(
    conv: &Conv2d,
    padding: usize,
    x: Tensor<4>,
    residual: Option<Tensor<4>>,
    epilogue: Epilogue,
) -> Tensor<4> {
    type D = burn::backend::Dispatch;
    let (x, weight) = (x.into_dispatch(), conv.weight.val().into_dispatch());
    let stride = conv.stride[0];
    Tensor::from_dispatch(match residual {
        Some(r) => {
            let r = r.into_dispatch();
            <D as TrainConv>::act_conv2d_bn_residual(x, weight, r, epilogue, stride, padding)
        }
        None => <D as TrainConv>::act_conv2d_bn(x, weight, epilogue, stride, padding),
    })
}

/// A square-kernel, bias-free, ungrouped 2-D convolution and its two gradients, NCHW.
#[backend_extension(Flex, Autodiff)]
pub trait TrainConv: Backend {
    /// `x [B, Cin, H, W]` with `weight [Cout, Cin, k, k]`.
    fn act_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// `relu?(act_conv2d(x, weight) · scale + shift)`, per output channel.
    fn act_conv2d_bn(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// `relu?(act_conv2d(x, weight) · scale + shift + residual)`, per output channel.
    fn act_conv2d_bn_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// The gradient reaching the convolution of [`TrainConv::act_conv2d_bn`] from the epilogue's
    /// `grad` when it has no ReLU: `grad · scale` per channel.
    fn act_bn_backward(grad: FloatTensor<Self>, scale: Vec<f32>) -> FloatTensor<Self>;
    /// The same through ReLU: `grad` masked where the op's `output` is 0, times `scale`.
    fn act_relu_bn_backward(
        grad: FloatTensor<Self>,
        output: FloatTensor<Self>,
        scale: Vec<f32>,
    ) -> FloatTensor<Self>;
    /// The gradient with respect to `x` (only its shape is read) from the output's `grad`.
    fn act_conv2d_x_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
    /// The gradient with respect to `weight` from the output's `grad`.
    fn act_conv2d_weight_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self>;
}

fn options(stride: usize, padding: usize) -> ConvOptions<2> {
    ConvOptions::new([stride, stride], [padding, padding], [1, 1], 1)
}

/// The forward convolution, NCHW values.
fn conv_forward(g: &Geometry, x: &FlexTensor, weight: &FlexTensor) -> Vec<f32> {
    let (x, w) = (f32s(x), f32s(weight));
    if g.winograd() {
        return winograd_nchw(&x, &w, g.batch, g.cin, g.cout, g.h, g.w);
    }
    let mut y = vec![0f32; g.batch * g.cout * g.pixels()];
    if g.tiled() {
        // Tile by tile: each tile's im2col in L2, and its gemm writes the tile's columns of
        // every output plane of its image.
        let (p, ow) = (g.pixels(), g.out_w);
        let phased = g.phases(&x, 0..g.batch);
        let (_, tiles) = g.tile_rows();
        let out = SharedOut(y.as_mut_ptr());
        (0..g.batch * tiles)
            .into_par_iter()
            .for_each_init(Vec::new, |col, i| {
                let (j, t) = (i / tiles, i % tiles);
                let oys = g.col_tile(&phased, j, t, col);
                let tn = oys.len() * ow;
                // SAFETY: the tile writes y[j][co][oys.start·Wo ..][..tn] for co in 0..Cout
                // (rows p apart), inside y and disjoint from every other tile's; w is
                // Cout x K row-major and col K x tn row-major, as given.
                unsafe {
                    gemm_call(
                        [g.cout, tn, g.k()],
                        ({ out }.0.add(j * g.cout * p + oys.start * ow), p),
                        false,
                        (&w, 1, g.k()),
                        (col.as_ptr(), 1, tn),
                        Parallelism::None,
                    );
                }
            });
        return y;
    }
    for images in g.groups() {
        let n = images.len() * g.pixels();
        let col = g.im2col(&x, images.clone());
        let mut y_cn = Scratch::take(g.cout * n);
        // Y[Cout, N] = W[Cout, K] · col[K, N]
        gemm_slice(
            [g.cout, n, g.k()],
            (&mut y_cn, n, false),
            (&w, 1, g.k()),
            (&col, 1, n),
            true,
        );
        g.scatter_images(&y_cn, &mut y, images);
    }
    y
}

/// The convolution and its [`Epilogue`] in one pass over the output.
fn conv_bn_forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    residual: Option<&FlexTensor>,
    epilogue: &Epilogue,
    stride: usize,
    padding: usize,
) -> FlexTensor {
    let g = Geometry::new(x, weight, stride, padding);
    let mut y = conv_forward(&g, x, weight);
    let residual = residual.map(f32s);
    let Epilogue { scale, shift, relu } = epilogue;
    let p = g.pixels();
    y.par_chunks_mut(p).enumerate().for_each(|(plane, out)| {
        let c = plane % g.cout;
        let (s, t) = (scale[c], shift[c]);
        let r = residual.as_ref().map(|r| &r[plane * p..][..p]);
        // burn's order: `y * scale`, `+ shift`, `+ residual`, then burn-flex's ReLU (NaN
        // passes).
        for (i, v) in out.iter_mut().enumerate() {
            let mut a = *v * s + t;
            if let Some(r) = r {
                a += r[i];
            }
            *v = if *relu && !(a.is_nan() || a > 0.0) {
                0.0
            } else {
                a
            };
        }
    });
    tensor(y, [g.batch, g.cout, g.out_h, g.out_w])
}

/// `grad` masked by ReLU where `output` is given (burn-flex's `relu_backward`: kept where the
/// output is > 0 or NaN), then times the batch norm's `scale` per channel, in one pass: in
/// place when `grad` owns its buffer alone (a copy had made the stem's, 39 MB at 2 x 480x640,
/// cost 27 ms).
fn bn_backward(grad: FlexTensor, output: Option<&FlexTensor>, scale: &[f32]) -> FlexTensor {
    let shape = grad.layout().shape().to_vec();
    let (cout, p) = (shape[1], shape[2..].iter().product::<usize>());
    let output = output.map(f32s);
    in_place(grad, |g| {
        g.par_chunks_mut(p).enumerate().for_each(|(plane, gp)| {
            let s = scale[plane % cout];
            let out = output.as_ref().map(|o| &o[plane * p..][..p]);
            for (i, v) in gp.iter_mut().enumerate() {
                let kept = out.is_none_or(|o| o[i].is_nan() || o[i] > 0.0);
                *v = if kept { *v } else { 0.0 } * s;
            }
        })
    })
}

impl TrainConv for Flex {
    fn act_conv2d(x: FlexTensor, weight: FlexTensor, stride: usize, padding: usize) -> FlexTensor {
        let g = Geometry::new(&x, &weight, stride, padding);
        let _span = profile::span(Group::Convolution, g.flop());
        tensor(
            conv_forward(&g, &x, &weight),
            [g.batch, g.cout, g.out_h, g.out_w],
        )
    }

    fn act_conv2d_bn(
        x: FlexTensor,
        weight: FlexTensor,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> FlexTensor {
        let flop = Geometry::new(&x, &weight, stride, padding).flop();
        let _span = profile::span(Group::Convolution, flop);
        conv_bn_forward(&x, &weight, None, &epilogue, stride, padding)
    }

    fn act_conv2d_bn_residual(
        x: FlexTensor,
        weight: FlexTensor,
        residual: FlexTensor,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> FlexTensor {
        let flop = Geometry::new(&x, &weight, stride, padding).flop();
        let _span = profile::span(Group::Convolution, flop);
        conv_bn_forward(&x, &weight, Some(&residual), &epilogue, stride, padding)
    }

    fn act_bn_backward(grad: FlexTensor, scale: Vec<f32>) -> FlexTensor {
        let _span = profile::span(Group::Convolution, 0);
        bn_backward(grad, None, &scale)
    }

    fn act_relu_bn_backward(grad: FlexTensor, output: FlexTensor, scale: Vec<f32>) -> FlexTensor {
        let _span = profile::span(Group::Convolution, 0);
        bn_backward(grad, Some(&output), &scale)
    }

    fn act_conv2d_x_backward(
        x: FlexTensor,
        weight: FlexTensor,
        grad: FlexTensor,
        stride: usize,
        padding: usize,
    ) -> FlexTensor {
        let g = Geometry::new(&x, &weight, stride, padding);
        let _span = profile::span(Group::Convolution, g.flop());
        let (w, dy) = (f32s(&weight), f32s(&grad));
        if g.winograd() {
            // A 3x3 stride-1 pad-1 convolution's input gradient is the same convolution of the
            // output gradient with the kernel flipped and its channel axes swapped.
            let flipped = flip_kernel(&w, g.cout, g.cin);
            let dx = winograd_nchw(&dy, &flipped, g.batch, g.cout, g.cin, g.h, g.w);
            return tensor(dx, [g.batch, g.cin, g.h, g.w]);
        }
        let mut dx = vec![0f32; g.batch * g.cin * g.h * g.w];
        for images in g.groups() {
            let n = images.len() * g.pixels();
            let dy_cn = g.gather_images(&dy, images.clone());
            let mut dcol = Scratch::take(g.k() * n);
            // dcol[K, N] = W^T[K, Cout] · dY[Cout, N]
            gemm_slice(
                [g.k(), n, g.cout],
                (&mut dcol, n, false),
                (&w, g.k(), 1),
                (&dy_cn, 1, n),
                true,
            );
            g.col2im(&dcol, &mut dx, images);
        }
        tensor(dx, [g.batch, g.cin, g.h, g.w])
    }

    fn act_conv2d_weight_backward(
        x: FlexTensor,
        weight: FlexTensor,
        grad: FlexTensor,
        stride: usize,
        padding: usize,
    ) -> FlexTensor {
        let g = Geometry::new(&x, &weight, stride, padding);
        let _span = profile::span(Group::Convolution, g.flop());
        let (x, dy) = (f32s(&x), f32s(&grad));
        // With few output channels (64 or 128: the stem, layer1, layer2) the gemm computes the
        // transpose, dW^T[K, Cout] = col · dY^T, its pixel axis split across the threads
        // ([`weight_grad_t`]); the gemm crate runs dW[Cout, K] = dY · col^T there 2-4x slower
        // and splits neither over the pixels (`time_weight_grad`, batch 8 at 96x128: the stem
        // 14.7 ms against 3.4, layer1 12.3 against 2.8). With 256 and 512 channels the
        // orientations run alike, the split is slower, and the transpose back costs more than
        // it saves. Large maps take the tiles of [`weight_grad_tiled`]. The 3x3 stride-1
        // convolutions that run forward by Winograd take its transforms here too, with 4 (or
        // 2.25) times fewer multiplies: at batch 8, AVX2, layer2-4 at 480x640 and layer1 at
        // 96x128 in 0.41-0.53 of im2col's time, layer1 at 480x640 in 0.64-0.72
        // (docs/cpu-kernels.md, training item 17).
        if g.winograd() {
            let dw = winograd_weight_grad_nchw(&x, &dy, &g);
            return tensor(dw, [g.cout, g.cin, g.kernel, g.kernel]);
        }
        if g.tiled() {
            return weight_grad_tiled(&g, &x, &dy);
        }
        let mut dw = vec![0f32; g.cout * g.k()];
        let transposed = g.cout <= 128;
        let mut dw_t = Scratch::take(if transposed { g.k() * g.cout } else { 0 });
        for (i, images) in g.groups().enumerate() {
            let n = images.len() * g.pixels();
            let col = g.im2col(&x, images.clone());
            let dy_cn = g.gather_images(&dy, images);
            if transposed {
                weight_grad_t([g.k(), g.cout, n], &col, &dy_cn, &mut dw_t, i > 0);
            } else {
                // dW[Cout, K] (+)= dY[Cout, N] · col^T[N, K]
                gemm_slice(
                    [g.cout, g.k(), n],
                    (&mut dw, g.k(), i > 0),
                    (&dy_cn, 1, n),
                    (&col, n, 1),
                    true,
                );
            }
        }
        if transposed {
            transpose(&dw_t, g.k(), g.cout, &mut dw);
        }
        tensor(dw, [g.cout, g.cin, g.kernel, g.kernel])
    }
}

impl<B: Backend + TrainConv, C: CheckpointStrategy> TrainConv for Autodiff<B, C> {
    fn act_conv2d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        /// burn's own `Conv2DNoBias` backward step, on [`TrainConv`]'s gradients.
        #[derive(Debug)]
        struct ConvBackward;

        impl<B: Backend + TrainConv> Backward<B, 2> for ConvBackward {
            type State = (NodeId, NodeId, usize, usize);

            fn backward(
                self,
                ops: Ops<Self::State, 2>,
                grads: &mut Gradients,
                checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_weight] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x_state, weight_state, stride, padding) = ops.state;
                let ids = [node_x, node_weight].map(|p| p.map(|n| n.id));
                let conv = [(ids[0], x_state), (ids[1], weight_state)];
                conv_grads::<B>(conv, grad, stride, padding, grads, checkpointer);
            }
        }

        match ConvBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                prep.finish(
                    (x_state, weight_state, stride, padding),
                    B::act_conv2d(x.into_primitive(), weight.into_primitive(), stride, padding),
                )
            }
            OpsKind::UnTracked(prep) => prep.finish(B::act_conv2d(
                x.into_primitive(),
                weight.into_primitive(),
                stride,
                padding,
            )),
        }
    }

    fn act_conv2d_bn(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node()];
        track_conv_bn::<B, C, 2>(nodes, [x, weight], None, epilogue, stride, padding)
    }

    fn act_conv2d_bn_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        epilogue: Epilogue,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), residual.node()];
        let r = Some(residual.into_primitive());
        track_conv_bn::<B, C, 3>(nodes, [x, weight], r, epilogue, stride, padding)
    }

    // Second derivatives are not needed by training; burn's ops give them if they ever are.
    fn act_bn_backward(grad: FloatTensor<Self>, scale: Vec<f32>) -> FloatTensor<Self> {
        let c = scale.len();
        let scale = Self::float_from_data(TensorData::new(scale, [1, c, 1, 1]), &grad.device());
        Self::float_mul(grad, scale)
    }

    fn act_relu_bn_backward(
        grad: FloatTensor<Self>,
        output: FloatTensor<Self>,
        scale: Vec<f32>,
    ) -> FloatTensor<Self> {
        let grad = <Self as ActivationOps<Self>>::relu_backward(output, grad);
        Self::act_bn_backward(grad, scale)
    }

    fn act_conv2d_x_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        <Self as ModuleOps<Self>>::conv2d_x_backward(x, weight, grad, options(stride, padding))
    }

    fn act_conv2d_weight_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        <Self as ModuleOps<Self>>::conv2d_weight_backward(x, weight, grad, options(stride, padding))
    }
}

/// The epilogue's backward step, then the convolution's. Parents: `x`, `weight`, and the residual
/// when there is one (`N = 3`).
#[derive(Debug)]
struct ConvBnBackward<const N: usize>;

impl<B: Backend + TrainConv, const N: usize> Backward<B, N> for ConvBnBackward<N> {
    /// `x`, `weight`, the op's output when it ends in ReLU, the scale, stride, padding.
    type State = (
        NodeId,
        NodeId,
        Option<B::FloatTensorPrimitive>,
        Vec<f32>,
        usize,
        usize,
    );

    fn backward(
        self,
        ops: Ops<Self::State, N>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, weight_state, output, scale, stride, padding) = ops.state;
        let ids = ops.parents.map(|p| p.map(|n| n.id));
        // The residual's gradient is ReLU's masked one; the convolution's is that times the
        // scale (one pass when nothing else needs the masked gradient).
        let grad = match (ids.get(2).copied().flatten(), output) {
            (Some(residual), output) => {
                let masked = match output {
                    Some(out) => B::relu_backward(out, grad),
                    None => grad,
                };
                grads.register::<B>(residual, masked.clone());
                B::act_bn_backward(masked, scale)
            }
            (None, Some(out)) => B::act_relu_bn_backward(grad, out, scale),
            (None, None) => B::act_bn_backward(grad, scale),
        };
        let conv = [(ids[0], x_state), (ids[1], weight_state)];
        conv_grads::<B>(conv, grad, stride, padding, grads, checkpointer);
    }
}

/// [`TrainConv::act_conv2d_bn`] (with the residual when given) on the autodiff graph.
fn track_conv_bn<B: Backend + TrainConv, C: CheckpointStrategy, const N: usize>(
    nodes: [NodeGuard; N],
    [x, weight]: [FloatTensor<Autodiff<B, C>>; 2],
    residual: Option<B::FloatTensorPrimitive>,
    epilogue: Epilogue,
    stride: usize,
    padding: usize,
) -> FloatTensor<Autodiff<B, C>> {
    let relu = epilogue.relu;
    let scale = epilogue.scale.clone();
    let forward = |x: B::FloatTensorPrimitive, weight: B::FloatTensorPrimitive| match residual {
        Some(r) => B::act_conv2d_bn_residual(x, weight, r, epilogue, stride, padding),
        None => B::act_conv2d_bn(x, weight, epilogue, stride, padding),
    };
    match ConvBnBackward::<N>
        .prepare::<C>(nodes)
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let x_state = prep.checkpoint(&x);
            let weight_state = prep.checkpoint(&weight);
            let out = forward(x.into_primitive(), weight.into_primitive());
            let kept = relu.then(|| out.clone());
            prep.finish((x_state, weight_state, kept, scale, stride, padding), out)
        }
        OpsKind::UnTracked(prep) => {
            prep.finish(forward(x.into_primitive(), weight.into_primitive()))
        }
    }
}

/// Registers the convolution's input and weight gradients for the parents that track one.
fn conv_grads<B: Backend + TrainConv>(
    [(node_x, x_state), (node_weight, weight_state)]: [(Option<NodeId>, NodeId); 2],
    grad: B::FloatTensorPrimitive,
    stride: usize,
    padding: usize,
    grads: &mut Gradients,
    checkpointer: &mut Checkpointer,
) {
    let x = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(x_state);
    let weight = checkpointer.retrieve_node_output::<B::FloatTensorPrimitive>(weight_state);
    if let Some(node) = node_x {
        let dx = B::act_conv2d_x_backward(x.clone(), weight.clone(), grad.clone(), stride, padding);
        grads.register::<B>(node, dx);
    }
    if let Some(node) = node_weight {
        let dw = B::act_conv2d_weight_backward(x, weight, grad, stride, padding);
        grads.register::<B>(node, dw);
    }
}

/// `w'[ci][co][ky][kx] = w[co][ci][2 - ky][2 - kx]` for a `[cout][cin][3][3]` kernel, in
/// parallel over `ci`.
fn flip_kernel(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let mut out = vec![0f32; w.len()];
    out.par_chunks_mut(cout * 9)
        .enumerate()
        .for_each(|(ci, block)| {
            for (co, dst) in block.chunks_exact_mut(9).enumerate() {
                let src = &w[(co * cin + ci) * 9..][..9];
                for (t, d) in dst.iter_mut().enumerate() {
                    *d = src[8 - t];
                }
            }
        });
    out
}

/// A 3x3 stride-1 pad-1 convolution of NCHW `x` with `w` (`[cout][cin][3][3]`) by
/// [`winograd`] through NHWC, a run of images at a time (as many as
/// [`winograd::Weights::images_per_run`] allows), so the NHWC copies are a run's size.
fn winograd_nchw(
    x: &[f32],
    w: &[f32],
    batch: usize,
    cin: usize,
    cout: usize,
    h: usize,
    width: usize,
) -> Vec<f32> {
    let hw = h * width;
    let weights = winograd::Weights::new(w, cin, cout, winograd_tile(cout));
    let bias = vec![0f32; cout];
    let group = weights.images_per_run(h, width).min(batch);
    let mut y = vec![0f32; batch * cout * hw];
    let (mut x_hwc, mut y_hwc) = (vec![0f32; group * hw * cin], vec![0f32; group * hw * cout]);
    for (g, y_g) in y.chunks_mut(group * cout * hw).enumerate() {
        let images = y_g.len() / (cout * hw);
        for i in 0..images {
            let b = g * group + i;
            transpose(
                &x[b * cin * hw..][..cin * hw],
                cin,
                hw,
                &mut x_hwc[i * hw * cin..],
            );
        }
        let conv = winograd::Conv {
            images,
            h,
            w: width,
            cin,
            cout,
            weights: &weights,
            bias: &bias,
            relu: false,
        };
        conv.run(
            &x_hwc[..images * hw * cin],
            None,
            &mut y_hwc[..images * hw * cout],
        );
        for (i, y_b) in y_g.chunks_exact_mut(cout * hw).enumerate() {
            transpose(&y_hwc[i * hw * cout..][..hw * cout], hw, cout, y_b);
        }
    }
    y
}

/// The weight gradient of a 3x3 stride-1 pad-1 convolution of NCHW `x` with output gradient
/// `dy` by [`winograd_grad`] through NHWC, a run of images at a time (as many as
/// [`winograd_grad::WeightGrad::images_per_run`] says).
fn winograd_weight_grad_nchw(x: &[f32], dy: &[f32], g: &Geometry) -> Vec<f32> {
    let (cin, cout, hw) = (g.cin, g.cout, g.h * g.w);
    let mut grad = winograd_grad::WeightGrad::new(cin, cout, winograd_tile(cout));
    let group = grad.images_per_run(g.h, g.w).min(g.batch);
    let (mut x_hwc, mut dy_hwc) = (
        Scratch::take(group * hw * cin),
        Scratch::take(group * hw * cout),
    );
    for at in (0..g.batch).step_by(group) {
        let images = group.min(g.batch - at);
        for i in 0..images {
            let b = at + i;
            transpose(
                &x[b * cin * hw..][..cin * hw],
                cin,
                hw,
                &mut x_hwc[i * hw * cin..],
            );
            let dy_b = &dy[b * cout * hw..][..cout * hw];
            transpose(dy_b, cout, hw, &mut dy_hwc[i * hw * cout..]);
        }
        grad.add(
            &x_hwc[..images * hw * cin],
            &dy_hwc[..images * hw * cout],
            images,
            g.h,
            g.w,
        );
    }
    grad.finish()
}

/// `dW^T[K, Cout] = Σ col · dY^T` on a large map, from im2col tiles ([`Geometry::col_tile`])
/// rather than the whole matrix, reading dY in place (`dY^T[tile pixels, Cout]` is a strided
/// view of the NCHW gradient).
fn weight_grad_tiled(g: &Geometry, x: &[f32], dy: &[f32]) -> FlexTensor {
    let (cout, p, ow) = (g.cout, g.pixels(), g.out_w);
    let (rows, _) = g.tile_rows();
    weight_grad_tiles(g, x, rows, |j, oys, _| {
        Some((&dy[j * cout * p + oys.start * ow..], p))
    })
}

/// [`weight_grad_tiled`]'s sum over tiles of `rows` output rows, each tile's `dY[Cout, tile
/// pixels]` from `dy_tile(image, rows, buffer)`: a slice and its channel stride where it lies in
/// place, or `None` once it is written into the task's buffer (`Cout x tile pixels`); the
/// weight gradient `[Cout, Cin, k, k]`. The batch's tiles are cut into fixed runs, one per
/// partial sum, each run's tiles added into its partial in order by single-threaded gemms, then
/// the partials added in run order. The runs depend on the shapes only, so the bits are the same
/// on every run.
pub(super) fn weight_grad_tiles<'a, F>(
    g: &Geometry,
    x: &[f32],
    rows: usize,
    dy_tile: F,
) -> FlexTensor
where
    F: Fn(usize, std::ops::Range<usize>, &mut Vec<f32>) -> Option<(&'a [f32], usize)> + Sync,
{
    let (k, cout, ow) = (g.k(), g.cout, g.out_w);
    let phased = g.phases(x, 0..g.batch);
    let tiles = g.out_h.div_ceil(rows);
    let total = g.batch * tiles;
    // Every run holds at least one tile, so each partial is written whole.
    let per = total.div_ceil(total.min(WEIGHT_GRAD_CHUNKS));
    let runs = total.div_ceil(per);
    let mut partials = Scratch::take(runs * k * cout);
    partials
        .par_chunks_mut(k * cout)
        .enumerate()
        .for_each(|(run, part)| {
            let (mut col, mut buf) = (Vec::new(), Vec::new());
            for (n, i) in (run * per..((run + 1) * per).min(total)).enumerate() {
                let (j, t) = (i / tiles, i % tiles);
                let oys = t * rows..((t + 1) * rows).min(g.out_h);
                g.col_rows(&phased, j, oys.clone(), &mut col);
                let tn = oys.len() * ow;
                let (dy, cs) = match dy_tile(j, oys, &mut buf) {
                    Some(in_place) => in_place,
                    None => (&buf[..], tn),
                };
                // dW^T[K, Cout] (+)= col[K, tn] · dY^T[tn, Cout]
                gemm_slice(
                    [k, cout, tn],
                    (part, cout, n > 0),
                    (&col, 1, tn),
                    (dy, cs, 1),
                    false,
                );
            }
        });
    let mut dw_t = Scratch::take(k * cout);
    add_partials(&partials, &mut dw_t, false);
    let mut dw = vec![0f32; cout * k];
    transpose(&dw_t, k, cout, &mut dw);
    tensor(dw, [cout, g.cin, g.kernel, g.kernel])
}

/// `dst (+)= Σ partials`, the partials (`dst`-sized, back to back) added in order, in parallel
/// over blocks of `dst`.
fn add_partials(partials: &[f32], dst: &mut [f32], accumulate: bool) {
    const BLOCK: usize = 4096;
    let len = dst.len();
    dst.par_chunks_mut(BLOCK).enumerate().for_each(|(b, d)| {
        for (j, v) in d.iter_mut().enumerate() {
            let at = b * BLOCK + j;
            let sum = partials[at..]
                .iter()
                .step_by(len)
                .skip(1)
                .fold(partials[at], |s, p| s + p);
            *v = if accumulate { *v + sum } else { sum };
        }
    });
}

/// Pixels per chunk of [`weight_grad_t`]'s split (at most [`WEIGHT_GRAD_CHUNKS`] chunks).
const WEIGHT_GRAD_CHUNK_PIXELS: usize = 2048;
const WEIGHT_GRAD_CHUNKS: usize = 8;

/// `dW^T[K, Cout] (+)= col[K, N] · dY^T[N, Cout]` with the pixel axis `N` cut into fixed chunks:
/// one single-threaded gemm per chunk into its own partial sum, in parallel, then the partials
/// added in chunk order. The chunks depend on `N` only, not on the threads, so the bits are the
/// same on every run. Small `N` takes one gemm over the threads.
fn weight_grad_t(
    [k, cout, n]: [usize; 3],
    col: &[f32],
    dy_cn: &[f32],
    dst: &mut [f32],
    accumulate: bool,
) {
    let chunks = (n / WEIGHT_GRAD_CHUNK_PIXELS).clamp(1, WEIGHT_GRAD_CHUNKS);
    if chunks == 1 {
        gemm_slice(
            [k, cout, n],
            (dst, cout, accumulate),
            (col, 1, n),
            (dy_cn, n, 1),
            true,
        );
        return;
    }
    let per = n.div_ceil(chunks);
    let mut partials = Scratch::take(chunks * k * cout);
    partials
        .par_chunks_mut(k * cout)
        .enumerate()
        .for_each(|(c, part)| {
            let (p0, p1) = (c * per, ((c + 1) * per).min(n));
            gemm_slice(
                [k, cout, p1 - p0],
                (part, cout, false),
                (&col[p0..], 1, n),
                (&dy_cn[p0..], n, 1),
                false,
            );
        });
    add_partials(&partials, dst, accumulate);
}

/// Output pixels of one im2col tile on the large maps (the stem, and layer1 and layer2 at
/// 480x640): `K x TILE_PIXELS` floats, 1.2 MB at the stem's `K = 147`, stay in L2 between being
/// written and read by the gemm. The whole matrix went through memory twice: 45 MB per image at
/// the stem. The unit tests use a small tile so that their maps take both paths.
#[cfg(not(test))]
const TILE_PIXELS: usize = 2048;
#[cfg(test)]
const TILE_PIXELS: usize = 64;

/// Input planes as im2col reads them ([`Geometry::phases`]): `[image][ci][phase][iy][wp]`.
pub(super) struct Phased<'a> {
    data: std::borrow::Cow<'a, [f32]>,
    s: usize,
    wp: usize,
}

/// Shapes of one convolution.
#[derive(Debug, Clone, Copy)]
pub(super) struct Geometry {
    pub(super) batch: usize,
    pub(super) cin: usize,
    h: usize,
    w: usize,
    pub(super) cout: usize,
    pub(super) kernel: usize,
    stride: usize,
    padding: usize,
    pub(super) out_h: usize,
    pub(super) out_w: usize,
}

impl Geometry {
    pub(super) fn new(x: &FlexTensor, weight: &FlexTensor, stride: usize, padding: usize) -> Self {
        let xs = x.layout().shape();
        let ws = weight.layout().shape();
        let (batch, cin, h, w) = (xs[0], xs[1], xs[2], xs[3]);
        let (cout, kernel) = (ws[0], ws[2]);
        assert_eq!(ws[1], cin, "act_conv2d: weight channels vs input channels");
        let out = |len: usize| (len + 2 * padding - kernel) / stride + 1;
        Self {
            batch,
            cin,
            h,
            w,
            cout,
            kernel,
            stride,
            padding,
            out_h: out(h),
            out_w: out(w),
        }
    }

    /// Whether the forward and input gradient take [`winograd`]: the trunk's 3x3 stride-1
    /// convolutions, on maps large enough to fill its tiles (as at inference).
    fn winograd(&self) -> bool {
        self.kernel == 3
            && self.stride == 1
            && self.padding == 1
            && winograd::supports(self.cin, self.cout)
            && winograd::takes(self.h, self.w)
    }

    pub(super) fn k(&self) -> usize {
        self.cin * self.kernel * self.kernel
    }

    /// The direct convolution's FLOPs (torch's FlopCounter's count, also under Winograd).
    pub(super) fn flop(&self) -> u64 {
        2 * (self.batch * self.cout * self.pixels() * self.k()) as u64
    }

    pub(super) fn pixels(&self) -> usize {
        self.out_h * self.out_w
    }

    /// Consecutive image ranges whose im2col fits GROUP_COL_FLOATS (at least one image each).
    fn groups(&self) -> impl Iterator<Item = std::ops::Range<usize>> + use<> {
        let per = (GROUP_COL_FLOATS / (self.k() * self.pixels()).max(1)).max(1);
        let batch = self.batch;
        (0..batch.div_ceil(per)).map(move |i| i * per..((i + 1) * per).min(batch))
    }

    /// The outputs `o` along an axis of `len` inputs whose tap `k` reads inside the input
    /// (`o · stride + k - padding` in `0..len`), and the input index of the first.
    fn valid(&self, k: usize, len: usize, outputs: usize) -> (std::ops::Range<usize>, usize) {
        let s = self.stride;
        let lo = self.padding.saturating_sub(k).div_ceil(s);
        let hi = (len + self.padding)
            .saturating_sub(k)
            .div_ceil(s)
            .min(outputs);
        let lo = lo.min(hi);
        (lo..hi, (lo * s + k).saturating_sub(self.padding))
    }

    /// `col[K, N]`: row `(ci, ky, kx)`, column `(image - first) · P + oy · Wo + ox`.
    fn im2col(&self, x: &[f32], images: std::ops::Range<usize>) -> Scratch {
        let p = self.pixels();
        let n = images.len() * p;
        let phased = self.phases(x, images.clone());
        let mut col = Scratch::take(self.k() * n);
        col.par_chunks_mut(n).enumerate().for_each(|(r, row)| {
            for (j, dst) in row.chunks_exact_mut(p).enumerate() {
                self.fill_col_row(&phased, j, r, 0..self.out_h, dst);
            }
        });
        col
    }

    /// The input planes of `images` as im2col reads them: as they are, or with a stride
    /// `s > 1` and a kernel wider than one tap, each row split into `s` phases (columns `j·s + r`
    /// for phase `r`), so that every run of a col row is one contiguous copy: the strided
    /// gather had made the stem's im2col (147 rows of 7x7/2 taps) cost as much as its gemm. A
    /// 1x1 kernel reads each input once, so it gathers directly.
    pub(super) fn phases<'a>(&self, x: &'a [f32], images: std::ops::Range<usize>) -> Phased<'a> {
        let hw = self.h * self.w;
        let s = self.stride;
        let planes = &x[images.start * self.cin * hw..images.end * self.cin * hw];
        if s == 1 || self.kernel == 1 {
            return Phased {
                data: std::borrow::Cow::Borrowed(planes),
                s: 1,
                wp: self.w,
            };
        }
        let wp = self.w.div_ceil(s);
        let plane = s * self.h * wp;
        let mut out = vec![0f32; images.len() * self.cin * plane];
        out.par_chunks_mut(plane)
            .zip(planes.par_chunks(hw))
            .for_each(|(dst, src)| {
                for (iy, row) in src.chunks_exact(self.w).enumerate() {
                    for r in 0..s {
                        let d = &mut dst[(r * self.h + iy) * wp..][..wp];
                        for (dv, v) in d.iter_mut().zip(row.iter().skip(r).step_by(s)) {
                            *dv = *v;
                        }
                    }
                }
            });
        Phased {
            data: std::borrow::Cow::Owned(out),
            s,
            wp,
        }
    }

    /// Row `r = (ci, ky, kx)` of image `j`'s im2col over output rows `oys`, into `dst`
    /// (`oys.len() · Wo` floats, every one written: zeros where the tap falls on the padding).
    fn fill_col_row(
        &self,
        phased: &Phased<'_>,
        j: usize,
        r: usize,
        oys: std::ops::Range<usize>,
        dst: &mut [f32],
    ) {
        let kk = self.kernel * self.kernel;
        let (ci, ky, kx) = (r / kk, r % kk / self.kernel, r % self.kernel);
        let (valid_y, iy0) = self.valid(ky, self.h, self.out_h);
        let (valid_x, ix0) = self.valid(kx, self.w, self.out_w);
        let Phased { data, s, wp } = phased;
        let (s, wp) = (*s, *wp);
        let plane_len = s * self.h * wp;
        let plane = &data[(j * self.cin + ci) * plane_len..][..plane_len];
        // Input column `ix0 + t·stride` is phase `ix0 % s`, index `ix0 / s + t` in it (with
        // `s = 1`, the plane itself, read every `stride`-th column).
        let (phase, j0) = (ix0 % s, ix0 / s);
        let step = self.stride / s;
        for (oy, out) in oys.zip(dst.chunks_exact_mut(self.out_w)) {
            if !valid_y.contains(&oy) {
                out.fill(0.0);
                continue;
            }
            out[..valid_x.start].fill(0.0);
            out[valid_x.end..].fill(0.0);
            let iy = iy0 + (oy - valid_y.start) * self.stride;
            let src = &plane[(phase * self.h + iy) * wp + j0..];
            let d = &mut out[valid_x.clone()];
            if step == 1 {
                d.copy_from_slice(&src[..d.len()]);
            } else {
                for (dv, v) in d.iter_mut().zip(src.iter().step_by(step)) {
                    *dv = *v;
                }
            }
        }
    }

    /// Whether this convolution's im2col is made tile by tile ([`conv_forward`],
    /// [`weight_grad_tiled`]): maps of at least one tile per image.
    fn tiled(&self) -> bool {
        self.pixels() >= TILE_PIXELS
    }

    /// Output rows per im2col tile, and tiles per image.
    pub(super) fn tile_rows(&self) -> (usize, usize) {
        let rows = (TILE_PIXELS / self.out_w).max(1);
        (rows, self.out_h.div_ceil(rows))
    }

    /// Tile `t` of image `j`: its output rows, and its im2col (`K x rows·Wo`) in `col`.
    fn col_tile(
        &self,
        phased: &Phased<'_>,
        j: usize,
        t: usize,
        col: &mut Vec<f32>,
    ) -> std::ops::Range<usize> {
        let (rows, _) = self.tile_rows();
        let oys = t * rows..((t + 1) * rows).min(self.out_h);
        self.col_rows(phased, j, oys.clone(), col);
        oys
    }

    /// Image `j`'s im2col over output rows `oys` (`K x oys.len()·Wo`), in `col`.
    pub(super) fn col_rows(
        &self,
        phased: &Phased<'_>,
        j: usize,
        oys: std::ops::Range<usize>,
        col: &mut Vec<f32>,
    ) {
        let tn = oys.len() * self.out_w;
        col.resize(self.k() * tn, 0.0);
        for (r, dst) in col.chunks_exact_mut(tn).enumerate() {
            self.fill_col_row(phased, j, r, oys.clone(), dst);
        }
    }

    /// Adds `dcol[K, N]` back into the input gradient's planes of `images`.
    fn col2im(&self, dcol: &[f32], dx: &mut [f32], images: std::ops::Range<usize>) {
        let (p, kk, hw, s) = (
            self.pixels(),
            self.kernel * self.kernel,
            self.h * self.w,
            self.stride,
        );
        let n = images.len() * p;
        let first = images.start;
        dx[first * self.cin * hw..images.end * self.cin * hw]
            .par_chunks_mut(hw)
            .enumerate()
            .for_each(|(plane_index, plane)| {
                let (j, ci) = (plane_index / self.cin, plane_index % self.cin);
                for t in 0..kk {
                    let (ky, kx) = (t / self.kernel, t % self.kernel);
                    let (oys, iy0) = self.valid(ky, self.h, self.out_h);
                    let (oxs, ix0) = self.valid(kx, self.w, self.out_w);
                    let row = &dcol[(ci * kk + t) * n + j * p..][..p];
                    for (u, oy) in oys.clone().enumerate() {
                        let dst = &mut plane[(iy0 + u * s) * self.w + ix0..];
                        let src = &row[oy * self.out_w..][oxs.clone()];
                        if s == 1 {
                            for (d, v) in dst.iter_mut().zip(src) {
                                *d += v;
                            }
                        } else {
                            for (d, v) in dst.iter_mut().step_by(s).zip(src) {
                                *d += v;
                            }
                        }
                    }
                }
            });
    }

    /// `y[b, co, :] = y_cn[co, (b - first) · P ..]` for the group's images.
    fn scatter_images(&self, y_cn: &[f32], y: &mut [f32], images: std::ops::Range<usize>) {
        let (p, n) = (self.pixels(), images.len() * self.pixels());
        y[images.start * self.cout * p..images.end * self.cout * p]
            .par_chunks_mut(p)
            .enumerate()
            .for_each(|(i, dst)| {
                let (j, co) = (i / self.cout, i % self.cout);
                dst.copy_from_slice(&y_cn[co * n + j * p..][..p]);
            });
    }

    /// `dy_cn[co, (b - first) · P ..] = dy[b, co, :]`.
    fn gather_images(&self, dy: &[f32], images: std::ops::Range<usize>) -> Scratch {
        let (p, n) = (self.pixels(), images.len() * self.pixels());
        let mut out = Scratch::take(self.cout * n);
        out.par_chunks_mut(n).enumerate().for_each(|(co, row)| {
            for (j, b) in images.clone().enumerate() {
                row[j * p..][..p].copy_from_slice(&dy[(b * self.cout + co) * p..][..p]);
            }
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::vals;
    use burn::nn::conv::Conv2dConfig;

    fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= tol * scale, "{what}[{i}]: {x} vs {y}");
        }
    }

    /// Output, input gradient and weight gradient against burn's own conv2d on the autodiff
    /// device, for every kind of convolution in ResNet-18 (7x7/2 pad 3, 3x3/1 and 3x3/2 pad 1,
    /// 1x1/2 pad 0, and the 1x1 input projection with its bias), odd sizes, and a batch in one
    /// gemm group or in several.
    #[test]
    fn matches_burns_conv2d_and_its_gradients() {
        let device = Device::flex().autodiff();
        for (cin, cout, k, stride, pad, [b, h, w]) in [
            (3, 8, 7, 2, 3, [2, 19, 23]),
            (5, 6, 3, 1, 1, [3, 9, 11]),
            (4, 7, 3, 2, 1, [2, 10, 13]),
            (6, 5, 1, 2, 0, [2, 9, 8]),
            (16, 12, 3, 1, 1, [3, 12, 14]),
            // Winograd (16-channel multiples, maps `winograd::takes`): F(4x4) and F(2x2), the
            // images of a batch in one run (each image's last tile row overhangs it, where the
            // next image's rows must read as padding).
            (16, 32, 3, 1, 1, [2, 17, 19]),
            (32, 512, 3, 1, 1, [2, 16, 17]),
            (16, 32, 3, 1, 1, [3, 17, 16]),
            // The input projection: 1x1 with a bias.
            (8, 6, 1, 1, 0, [2, 3, 4]),
        ] {
            let conv = Conv2dConfig::new([cin, cout], [k, k])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
                .with_bias(k == 1 && stride == 1)
                .init(&device);
            let n = b * cin * h * w;
            let xv: Vec<f32> = (0..n)
                .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
                .collect();
            let x = || {
                Tensor::<4>::from_data(TensorData::new(xv.clone(), [b, cin, h, w]), &device)
                    .require_grad()
            };
            let (x1, x2) = (x(), x());
            let y_ours = conv2d(&conv, x1.clone());
            let y_burn = conv.forward(x2.clone());
            let what = format!("{cin}->{cout} k{k} s{stride} p{pad} {b}x{h}x{w}");
            // Winograd's transforms add fp32 rounding (F(4x4)'s coefficients reach 8 and 1/24).
            let winograd = k == 3 && stride == 1 && winograd::takes(h, w) && cin % 16 == 0;
            let tol = if winograd { 1e-4 } else { 1e-5 };
            assert_eq!(y_ours.dims(), y_burn.dims(), "{what}");
            // A weighted sum, so each output element has its own gradient.
            let dims = y_burn.dims();
            let m = dims.iter().product::<usize>();
            let wts = Tensor::<4>::from_data(
                TensorData::new((0..m).map(|i| (i % 13) as f32 - 6.0).collect(), dims),
                &device,
            );
            close(
                &vals(y_ours.clone()),
                &vals(y_burn.clone()),
                tol,
                &format!("{what} output"),
            );
            let g_ours = (y_ours * wts.clone()).sum().backward();
            let g_burn = (y_burn * wts).sum().backward();
            close(
                &vals(x1.grad(&g_ours).unwrap()),
                &vals(x2.grad(&g_burn).unwrap()),
                tol,
                &format!("{what} dx"),
            );
            close(
                &vals(conv.weight.val().grad(&g_ours).unwrap()),
                &vals(conv.weight.val().grad(&g_burn).unwrap()),
                1e-5,
                &format!("{what} dw"),
            );
            if let Some(bias) = &conv.bias {
                close(
                    &vals(bias.val().grad(&g_ours).unwrap()),
                    &vals(bias.val().grad(&g_burn).unwrap()),
                    1e-5,
                    &format!("{what} dbias"),
                );
            }
        }
    }

    /// Exact resume needs a step to give the same bits every time: the same forward and
    /// gradients twice, on two threads, through Winograd and through groups of images.
    #[test]
    fn repeats_give_the_same_bits() {
        let device = Device::flex().autodiff();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        // The weights and the input are made once and shared by both runs: the backend's
        // generator is global, and other tests draw from it in parallel.
        let run = |conv: &Conv2d, x: &Tensor<4>| {
            let x = x.clone().detach().require_grad();
            let y = pool.install(|| conv2d(conv, x.clone()));
            let g = pool.install(|| (y.clone() * y.clone()).sum().backward());
            [
                vals(y),
                vals(x.grad(&g).unwrap()),
                vals(conv.weight.val().grad(&g).unwrap()),
            ]
        };
        for (cin, stride, [b, h, w]) in [(16, 1, [3, 20, 21]), (8, 2, [3, 15, 17])] {
            let conv = Conv2dConfig::new([cin, 32], [3, 3])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(&device);
            let x =
                Tensor::<4>::random([b, cin, h, w], burn::tensor::Distribution::Default, &device);
            assert_eq!(run(&conv, &x), run(&conv, &x));
        }
    }

    #[test]
    fn groups_cover_the_batch() {
        let g = Geometry {
            batch: 7,
            cin: 4,
            h: 20,
            w: 30,
            cout: 8,
            kernel: 3,
            stride: 1,
            padding: 1,
            out_h: 20,
            out_w: 30,
        };
        let groups: Vec<_> = g.groups().collect();
        assert!(groups.len() > 1);
        assert_eq!(groups.first().unwrap().start, 0);
        assert_eq!(groups.last().unwrap().end, 7);
        assert!(groups.windows(2).all(|w| w[0].end == w[1].start));
    }

    /// im2col against its definition, for every stride and kernel of ResNet-18 on odd sizes,
    /// from scratch buffers full of NaN: the taps on the padding must be written as zeros, not
    /// left as the previous user's values.
    #[test]
    fn im2col_writes_every_element_of_a_reused_buffer() {
        for (kernel, stride, padding, h, w) in [
            (7, 2, 3, 19, 23),
            (3, 1, 1, 9, 11),
            (3, 2, 1, 10, 13),
            (1, 2, 0, 9, 8),
            (1, 1, 0, 5, 6),
        ] {
            let out = |len: usize| (len + 2 * padding - kernel) / stride + 1;
            let (batch, cin) = (3, 2);
            let g = Geometry {
                batch,
                cin,
                h,
                w,
                cout: 4,
                kernel,
                stride,
                padding,
                out_h: out(h),
                out_w: out(w),
            };
            let x: Vec<f32> = (0..batch * cin * h * w).map(|i| i as f32 + 1.0).collect();
            let n = 2 * g.pixels();
            {
                let mut poisoned = Scratch::take(g.k() * n);
                poisoned.fill(f32::NAN);
            }
            let col = g.im2col(&x, 1..3);
            for (r, row) in col.chunks_exact(n).enumerate() {
                let (ci, ky, kx) = (r / (kernel * kernel), r / kernel % kernel, r % kernel);
                for (c, v) in row.iter().enumerate() {
                    let (b, oy, ox) = (1 + c / g.pixels(), c % g.pixels() / g.out_w, c % g.out_w);
                    let (iy, ix) = (oy * stride + ky, ox * stride + kx);
                    let inside = (padding..h + padding).contains(&iy)
                        && (padding..w + padding).contains(&ix);
                    let want = if inside {
                        x[((b * cin + ci) * h + iy - padding) * w + ix - padding]
                    } else {
                        0.0
                    };
                    assert_eq!(
                        v.to_bits(),
                        want.to_bits(),
                        "k{kernel} s{stride} row {r} col {c}"
                    );
                }
            }
            // The tiles of image 1 (the tiled path's im2col), each into a buffer of exactly
            // its size full of NaN, are the same columns.
            let phased = g.phases(&x, 0..batch);
            let (rows, tiles) = g.tile_rows();
            for t in 0..tiles {
                let oys = t * rows..((t + 1) * rows).min(g.out_h);
                let tn = oys.len() * g.out_w;
                let mut tile = vec![f32::NAN; g.k() * tn];
                assert_eq!(g.col_tile(&phased, 1, t, &mut tile), oys);
                for (r, tr) in tile.chunks_exact(tn).enumerate() {
                    let want = &col[r * n + oys.start * g.out_w..][..tn];
                    let same = tr.iter().zip(want).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "k{kernel} s{stride} tile {t} row {r}");
                }
            }
        }
    }

    /// The chunked weight gradient against its definition, with one chunk, several, and the
    /// most, added to and overwriting the destination.
    #[test]
    fn chunked_weight_gradient_is_the_product() {
        let (k, cout) = (7, 5);
        for n in [1000, 5000, 40_000] {
            let col: Vec<f32> = (0..k * n)
                .map(|i| (i * 7919 % 1000) as f32 / 500.0 - 1.0)
                .collect();
            let dy: Vec<f32> = (0..cout * n)
                .map(|i| (i * 104_729 % 1000) as f32 / 500.0 - 1.0)
                .collect();
            for accumulate in [false, true] {
                let mut got = vec![0.5f32; k * cout];
                weight_grad_t([k, cout, n], &col, &dy, &mut got, accumulate);
                for r in 0..k {
                    for c in 0..cout {
                        let want: f64 = (0..n)
                            .map(|p| col[r * n + p] as f64 * dy[c * n + p] as f64)
                            .sum::<f64>()
                            + if accumulate { 0.5 } else { 0.0 };
                        let g = got[r * cout + c] as f64;
                        assert!(
                            (g - want).abs() <= 1e-3 * want.abs().max(1.0),
                            "n {n} [{r},{c}]: {g} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
