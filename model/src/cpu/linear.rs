//! Linear layers on the CPU, as a backend extension ([`TrainLinear`]): `x · W + b`, optionally
//! followed by ReLU, forward and backward on the `gemm` crate with no serial pass over the
//! output. Training runs every linear through it; inference every linear of more rows than
//! [`super::streamed`] streams (the encoder's image tokens, the decoder's 100 queries).
//!
//! Through burn, a training step's linear is a tracked matmul and a tracked bias add, and burn-flex
//! allocates every matmul output as `vec![0u8; n]` and then copies it into an aligned buffer: a
//! zeroing and a copy of the whole output on one thread before the product starts, then the bias
//! add, then (in the feed-forward) a ReLU, each a further pass, and in the backward the same
//! allocation for `dx` and `dW` and a single-threaded column sum for `db`. ACT's transformer runs
//! 65 linears a step state-only (6 in each of the VAE encoder's and the encoder's 4 layers, 10 in
//! the decoder layer, 7 input and output projections), over up to `batch · 102` rows: a state-only
//! step's second thread sat idle through that work. Here the output is filled with the bias in
//! parallel and the gemm adds the product to it; ReLU is one parallel pass while the rows are
//! fresh; the gradients are written straight by the gemm into fresh buffers, and `db` is summed by
//! column blocks, each block's rows in order, so every run gives the same bits.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, TensorMetadata, backend_extension};
use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::activation::relu;
use burn::tensor::{DType, Device, Tensor};
use rayon::prelude::*;

use super::base::{f32s, in_place, tensor};
use super::gemm::gemm_into;
use super::profile::{self, Group};

/// Rows per parallel task of the elementwise passes.
const ROW_BLOCK: usize = 64;

/// Columns per task of the bias gradient's column sums.
const COLUMN_BLOCK: usize = 128;

/// Products below `m · n · k` of this run on one thread (burn-flex's own threshold).
const PARALLEL_FLOPS: usize = 192 * 192 * 192;

/// `linear.forward(x)`, through [`TrainLinear`] on the Flex device (f32, with a bias; untracked
/// off autodiff); burn's otherwise.
pub fn linear<const D: usize>(linear: &Linear, x: Tensor<D>) -> Tensor<D> {
    match fused_bias(linear, &x) {
        Some(bias) => fused(linear, bias, x, false),
        None => linear.forward(x),
    }
}

/// `relu(linear.forward(x))`, fused as [`linear`] is.
pub fn linear_relu<const D: usize>(linear: &Linear, x: Tensor<D>) -> Tensor<D> {
    match fused_bias(linear, &x) {
        Some(bias) => fused(linear, bias, x, true),
        None => relu(linear.forward(x)),
    }
}

/// The layer's bias where the fused op applies.
fn fused_bias<'a, const D: usize>(
    linear: &'a Linear,
    x: &Tensor<D>,
) -> Option<&'a Param<Tensor<1>>> {
    let device = x.device();
    let fuses = device.clone().inner() == Device::flex() && x.dtype() == DType::F32;
    linear.bias.as_ref().filter(|_| fuses)
}

fn fused<const D: usize>(
    linear: &Linear,
    bias: &Param<Tensor<1>>,
    x: Tensor<D>,
    relu: bool,
) -> Tensor<D> {
    Tensor::from_dispatch(<burn::backend::Dispatch as TrainLinear>::act_linear(
        x.into_dispatch(),
        linear.weight.val().into_dispatch(),
        bias.val().into_dispatch(),
        relu,
    ))
}

/// `x · weight + bias` over the last axis of `x` (`weight`: `[d_input, d_output]`, burn's
/// layout), then ReLU when `relu`, and the pieces of its gradient.
#[backend_extension(Flex, Autodiff)]
pub trait TrainLinear: Backend {
    /// The layer's output.
    fn act_linear(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
    ) -> FloatTensor<Self>;
    /// ReLU's backward: `grad` where the layer's output `y` is positive, else 0.
    fn act_relu_grad(grad: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `dx = grad · weightᵀ`.
    fn act_linear_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// `dW = xᵀ · grad` and `db = Σ grad` over the rows.
    fn act_linear_param_grads(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// Whether an `m x n x k` product is worth both threads.
fn parallel([m, n, k]: [usize; 3]) -> bool {
    m * n * k >= PARALLEL_FLOPS
}

/// `lhs · rhs` (shapes and strides as [`gemm_into`]) into a fresh `m x n` buffer.
fn product(mnk: [usize; 3], lhs: (&[f32], usize, usize), rhs: (&[f32], usize, usize)) -> Vec<f32> {
    let len = mnk[0] * mnk[1];
    let mut out = Vec::with_capacity(len);
    // SAFETY: `out` holds `len` floats of capacity, `n` to a row; without read_dst the gemm
    // writes all of them and reads none, so they are initialized when the length is set.
    unsafe {
        gemm_into(
            mnk,
            (out.as_mut_ptr(), mnk[1]),
            false,
            lhs,
            rhs,
            parallel(mnk),
        );
        out.set_len(len);
    }
    out
}

/// `x`'s shape with the last axis `d`.
fn with_last(x: &FlexTensor, d: usize) -> Vec<usize> {
    let mut dims = x.shape().to_vec();
    if let Some(last) = dims.last_mut() {
        *last = d;
    }
    dims
}

impl TrainLinear for Flex {
    fn act_linear(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, relu: bool) -> FlexTensor {
        let (xs, w, b) = (f32s(&x), f32s(&weight), f32s(&bias));
        let d_out = b.len();
        let d_in = w.len() / d_out.max(1);
        let rows = xs.len() / d_in.max(1);
        let _span = profile::span(profile::linear_group(), 2 * (rows * d_in * d_out) as u64);
        let len = rows * d_out;
        let mut y = Vec::with_capacity(len);
        y.spare_capacity_mut()[..len]
            .par_chunks_mut(ROW_BLOCK * d_out.max(1))
            .for_each(|block| {
                for row in block.chunks_exact_mut(d_out) {
                    row.write_copy_of_slice(&b);
                }
            });
        // SAFETY: the chunks cover the `len` floats in whole rows of `d_out`, each written with
        // the bias; the gemm then reads and adds to them, writing nothing outside them.
        unsafe {
            y.set_len(len);
            let mnk = [rows, d_out, d_in];
            gemm_into(
                mnk,
                (y.as_mut_ptr(), d_out),
                true,
                (&xs, 1, d_in),
                (&w, 1, d_out),
                parallel(mnk),
            );
        }
        if relu {
            y.par_chunks_mut(ROW_BLOCK * d_out.max(1))
                .for_each(|block| {
                    // A select rather than `max`: a NaN stays NaN, as in torch's relu. Written
                    // unconditionally so that the loop vectorizes.
                    for v in block.iter_mut() {
                        *v = if *v < 0.0 { 0.0 } else { *v };
                    }
                });
        }
        tensor(y, with_last(&x, d_out))
    }

    fn act_relu_grad(grad: FlexTensor, y: FlexTensor) -> FlexTensor {
        let ys = f32s(&y);
        in_place(grad, |g| {
            g.par_chunks_mut(ROW_BLOCK * 512)
                .zip(ys.par_chunks(ROW_BLOCK * 512))
                .for_each(|(g, y)| {
                    // burn-flex's relu_backward: kept where the output is > 0 or NaN.
                    for (g, y) in g.iter_mut().zip(y) {
                        *g = if *y > 0.0 || y.is_nan() { *g } else { 0.0 };
                    }
                });
        })
    }

    fn act_linear_input_grad(weight: FlexTensor, grad: FlexTensor) -> FlexTensor {
        let [d_in, d_out] = [weight.shape()[0], weight.shape()[1]];
        let (w, g) = (f32s(&weight), f32s(&grad));
        let rows = g.len() / d_out.max(1);
        // weightᵀ as [d_out, d_in]: element (o, i) at i · d_out + o.
        let dx = product([rows, d_in, d_out], (&g, 1, d_out), (&w, d_out, 1));
        tensor(dx, with_last(&grad, d_in))
    }

    fn act_linear_param_grads(x: FlexTensor, grad: FlexTensor) -> (FlexTensor, FlexTensor) {
        let d_in = x.shape()[x.shape().num_dims() - 1];
        let d_out = grad.shape()[grad.shape().num_dims() - 1];
        let (xs, g) = (f32s(&x), f32s(&grad));
        let rows = g.len() / d_out.max(1);
        // xᵀ as [d_in, rows]: element (i, r) at r · d_in + i.
        let dw = product([d_in, d_out, rows], (&xs, d_in, 1), (&g, 1, d_out));
        let mut db = vec![0f32; d_out];
        db.par_chunks_mut(COLUMN_BLOCK)
            .enumerate()
            .for_each(|(c, acc)| {
                let start = c * COLUMN_BLOCK;
                for row in g.chunks_exact(d_out) {
                    for (a, v) in acc.iter_mut().zip(&row[start..]) {
                        *a += v;
                    }
                }
            });
        (tensor(dw, vec![d_in, d_out]), tensor(db, vec![d_out]))
    }
}

/// The linear layer's backward step, and the profile group its forward ran in.
#[derive(Debug)]
struct LinearBackward(Group);

impl<B: Backend + TrainLinear> Backward<B, 3> for LinearBackward {
    /// `x`, `weight`, and the output when ReLU follows.
    type State = (
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        Option<B::FloatTensorPrimitive>,
    );

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (x, weight, y) = ops.state;
        let [px, pw, pb] = ops.parents;
        let product = 2 * (grad.shape().num_elements() * weight.shape()[0]) as u64;
        let products = u64::from(px.is_some()) + u64::from(pw.is_some() || pb.is_some());
        let _span = profile::span(self.0, product * products);
        let grad = match y {
            Some(y) => B::act_relu_grad(grad, y),
            None => grad,
        };
        if let Some(node) = px {
            grads.register::<B>(node.id, B::act_linear_input_grad(weight, grad.clone()));
        }
        if pw.is_some() || pb.is_some() {
            let (dw, db) = B::act_linear_param_grads(x, grad);
            for (parent, g) in [(pw, dw), (pb, db)] {
                if let Some(node) = parent {
                    grads.register::<B>(node.id, g);
                }
            }
        }
    }
}

impl<B: Backend + TrainLinear, C: CheckpointStrategy> TrainLinear for Autodiff<B, C> {
    fn act_linear(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
    ) -> FloatTensor<Self> {
        match LinearBackward(profile::linear_group())
            .prepare::<C>([x.node(), weight.node(), bias.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let (x, weight) = (x.into_primitive(), weight.into_primitive());
                let y = B::act_linear(x.clone(), weight.clone(), bias.into_primitive(), relu);
                prep.finish((x, weight, relu.then(|| y.clone())), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::act_linear(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
                relu,
            )),
        }
    }

    fn act_relu_grad(grad: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self> {
        // Untracked: second derivatives are not needed by training.
        FloatTensor::<Self>::new(B::act_relu_grad(grad.into_primitive(), y.into_primitive()))
    }

    fn act_linear_input_grad(
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        FloatTensor::<Self>::new(B::act_linear_input_grad(
            weight.into_primitive(),
            grad.into_primitive(),
        ))
    }

    fn act_linear_param_grads(
        x: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (dw, db) = B::act_linear_param_grads(x.into_primitive(), grad.into_primitive());
        (FloatTensor::<Self>::new(dw), FloatTensor::<Self>::new(db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{max_err, vals};
    use burn::module::Param;
    use burn::nn::LinearConfig;
    use burn::tensor::TensorData;

    /// Output and the three gradients against burn's Linear (and ReLU) on the autodiff device,
    /// on shapes above and below the parallel threshold, with more columns than one block of the
    /// bias gradient and a row count that leaves a partial block.
    #[test]
    fn matches_burns_linear_and_its_gradients() {
        let device = Device::flex().autodiff();
        for (b, s, d_in, d_out) in [(3, 45, 40, 300), (2, 100, 256, 320), (1, 3, 5, 7)] {
            for fuse_relu in [false, true] {
                let mut l = LinearConfig::new(d_in, d_out).init(&device);
                let wv: Vec<f32> = (0..d_in * d_out)
                    .map(|i| ((i * 37 % 101) as f32 - 50.0) / 200.0)
                    .collect();
                l.weight = Param::from_tensor(Tensor::<2>::from_data(
                    TensorData::new(wv, [d_in, d_out]),
                    &device,
                ));
                let bv: Vec<f32> = (0..d_out).map(|i| (i % 9) as f32 * 0.1 - 0.4).collect();
                l.bias = Some(Param::from_tensor(Tensor::<1>::from_data(
                    TensorData::new(bv, [d_out]),
                    &device,
                )));
                let xv: Vec<f32> = (0..b * s * d_in)
                    .map(|i| ((i * 7919 % 1000) as f32 / 250.0) - 2.0)
                    .collect();
                let gv: Vec<f32> = (0..b * s * d_out).map(|i| (i % 13) as f32 - 6.0).collect();
                let x = || {
                    Tensor::<3>::from_data(TensorData::new(xv.clone(), [b, s, d_in]), &device)
                        .require_grad()
                };
                let w = Tensor::<3>::from_data(TensorData::new(gv, [b, s, d_out]), &device);
                let (x1, x2) = (x(), x());
                let (y_ours, y_burn) = if fuse_relu {
                    (linear_relu(&l, x1.clone()), relu(l.forward(x2.clone())))
                } else {
                    (linear(&l, x1.clone()), l.forward(x2.clone()))
                };
                let case = format!("{b}x{s}x{d_in}->{d_out}, relu {fuse_relu}");
                let e = max_err(&vals(y_ours.clone()), &vals(y_burn.clone()));
                assert!(e < 1e-5, "{case}: output {e}");
                let g_ours = (y_ours * w.clone()).sum().backward();
                let g_burn = (y_burn * w).sum().backward();
                let e = max_err(
                    &vals(x1.grad(&g_ours).unwrap()),
                    &vals(x2.grad(&g_burn).unwrap()),
                );
                assert!(e < 1e-4, "{case}: dx {e}");
                let e = max_err(
                    &vals(l.weight.val().grad(&g_ours).unwrap()),
                    &vals(l.weight.val().grad(&g_burn).unwrap()),
                );
                assert!(e < 1e-3, "{case}: dW {e}");
                let bias = l.bias.as_ref().unwrap().val();
                let e = max_err(
                    &vals(bias.grad(&g_ours).unwrap()),
                    &vals(bias.grad(&g_burn).unwrap()),
                );
                assert!(e < 1e-3, "{case}: db {e}");
            }
        }
    }
}
