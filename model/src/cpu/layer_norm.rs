//! Layer normalization for training on the CPU: forward and backward each one parallel pass
//! over the rows, as a backend extension ([`TrainLayerNorm`]).
//!
//! Under autodiff burn computes `LayerNorm` from its parts (mean, subtract, square, mean, add
//! epsilon, square root, divide, scale, shift), each a tracked op into a fresh buffer, and their
//! backward steps one by one, on one thread: ACT normalizes after every attention and feed-forward
//! block (20 layer norms a step with LeRobot's defaults: 8 in the VAE encoder, 8 in the encoder,
//! 4 in the decoder, over `[batch · tokens, 512]`), and a state-only step's second
//! thread sat idle through them. Here the forward is `(x - mean) / sqrt(var + eps) · gamma + beta`
//! per row, in burn's order of operations, and the backward is the usual closed form,
//! `dx = (g - mean(g) - x̂ · mean(g · x̂)) / sqrt(var + eps)` with `g = dy · gamma`, and
//! `dgamma = Σ dy · x̂`, `dbeta = Σ dy` over the rows, summed in fixed blocks of rows so that every
//! run gives the same bits.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, TensorMetadata, backend_extension};
use burn::nn::LayerNorm;
use burn::tensor::{DType, Device, Tensor};
use rayon::prelude::*;

use super::base::{f32s, tensor};
use super::profile::{self, Group};

/// The epsilon of every layer norm ACT builds: `LayerNormConfig`'s default, as torch's
/// `nn.LayerNorm`'s (burn keeps a module's own epsilon private).
pub const EPSILON: f64 = 1e-5;

/// Rows per task, and per partial sum of the parameter gradients.
const ROW_BLOCK: usize = 64;

/// `layer_norm.forward(x)` through [`TrainLayerNorm`] on the Flex autodiff device (f32, with a
/// beta); burn's otherwise (at inference burn-flex has its own fused layer norm).
pub fn layer_norm<const D: usize>(ln: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    let Some(beta) = &ln.beta else {
        return ln.forward(x);
    };
    if !device.is_autodiff() || device.clone().inner() != Device::flex() || x.dtype() != DType::F32
    {
        return ln.forward(x);
    }
    Tensor::from_dispatch(<burn::backend::Dispatch as TrainLayerNorm>::act_layer_norm(
        x.into_dispatch(),
        ln.gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        EPSILON,
    ))
}

/// Layer normalization over the last axis and its gradients.
#[backend_extension(Flex, Autodiff)]
pub trait TrainLayerNorm: Backend {
    /// `(x - mean) / sqrt(var + epsilon) · gamma + beta` over the last axis of `x`.
    fn act_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self>;
    /// The gradients of `x`, `gamma` and `beta` from the output's `grad`.
    fn act_layer_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Each row's mean and `sqrt(var + epsilon)`, as burn computes them (the mean of the
/// centered squares).
fn moments(row: &[f32], epsilon: f64) -> (f32, f32) {
    let d = row.len() as f32;
    let mean = row.iter().sum::<f32>() / d;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    (mean, (var + epsilon as f32).sqrt())
}

impl TrainLayerNorm for Flex {
    fn act_layer_norm(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
    ) -> FlexTensor {
        let _span = profile::span(Group::LayerNorm, 0);
        let shape = x.shape();
        let (x, gamma, beta) = (f32s(&x), f32s(&gamma), f32s(&beta));
        let d = gamma.len();
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(ROW_BLOCK * d)
            .zip(x.par_chunks(ROW_BLOCK * d))
            .for_each(|(yb, xb)| {
                for (yr, xr) in yb.chunks_exact_mut(d).zip(xb.chunks_exact(d)) {
                    let (mean, denom) = moments(xr, epsilon);
                    for (((o, v), g), b) in yr.iter_mut().zip(xr).zip(&*gamma).zip(&*beta) {
                        *o = (v - mean) / denom * g + b;
                    }
                }
            });
        FlexTensor::from_data(burn::tensor::TensorData::new(y, shape))
    }

    fn act_layer_norm_backward(
        x: FlexTensor,
        gamma: FlexTensor,
        grad: FlexTensor,
        epsilon: f64,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let _span = profile::span(Group::LayerNorm, 0);
        let shape = x.shape();
        let (x, gamma, dy) = (f32s(&x), f32s(&gamma), f32s(&grad));
        let d = gamma.len();
        let mut dx = vec![0f32; x.len()];
        // Per block of rows: dx, and the block's share of dgamma and dbeta.
        let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
            .par_chunks_mut(ROW_BLOCK * d)
            .zip(x.par_chunks(ROW_BLOCK * d))
            .zip(dy.par_chunks(ROW_BLOCK * d))
            .map(|((dxb, xb), dyb)| {
                let (mut dgamma, mut dbeta) = (vec![0f32; d], vec![0f32; d]);
                let mut xhat = vec![0f32; d];
                for ((dxr, xr), dyr) in dxb
                    .chunks_exact_mut(d)
                    .zip(xb.chunks_exact(d))
                    .zip(dyb.chunks_exact(d))
                {
                    let (mean, denom) = moments(xr, epsilon);
                    let (mut g_mean, mut gx_mean) = (0f32, 0f32);
                    for i in 0..d {
                        xhat[i] = (xr[i] - mean) / denom;
                        let g = dyr[i] * gamma[i];
                        g_mean += g;
                        gx_mean += g * xhat[i];
                        dgamma[i] += dyr[i] * xhat[i];
                        dbeta[i] += dyr[i];
                    }
                    let (g_mean, gx_mean) = (g_mean / d as f32, gx_mean / d as f32);
                    for i in 0..d {
                        dxr[i] = (dyr[i] * gamma[i] - g_mean - xhat[i] * gx_mean) / denom;
                    }
                }
                (dgamma, dbeta)
            })
            .collect();
        let (mut dgamma, mut dbeta) = (vec![0f32; d], vec![0f32; d]);
        for (pg, pb) in &partials {
            for i in 0..d {
                dgamma[i] += pg[i];
                dbeta[i] += pb[i];
            }
        }
        (
            FlexTensor::from_data(burn::tensor::TensorData::new(dx, shape)),
            tensor(dgamma, [d]),
            tensor(dbeta, [d]),
        )
    }
}

/// The layer norm's backward step: the three gradients from [`TrainLayerNorm`].
#[derive(Debug)]
struct LayerNormBackward;

impl<B: Backend + TrainLayerNorm> Backward<B, 3> for LayerNormBackward {
    /// `x`, `gamma`, epsilon.
    type State = (B::FloatTensorPrimitive, B::FloatTensorPrimitive, f64);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (x, gamma, epsilon) = ops.state;
        let (dx, dgamma, dbeta) = B::act_layer_norm_backward(x, gamma, grad, epsilon);
        let [px, pg, pb] = ops.parents;
        for (parent, g) in [(px, dx), (pg, dgamma), (pb, dbeta)] {
            if let Some(node) = parent {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

impl<B: Backend + TrainLayerNorm, C: CheckpointStrategy> TrainLayerNorm for Autodiff<B, C> {
    fn act_layer_norm(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        match LayerNormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let (x, gamma) = (x.into_primitive(), gamma.into_primitive());
                let y = B::act_layer_norm(x.clone(), gamma.clone(), beta.into_primitive(), epsilon);
                prep.finish((x, gamma, epsilon), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::act_layer_norm(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                epsilon,
            )),
        }
    }

    fn act_layer_norm_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (dx, dgamma, dbeta) = B::act_layer_norm_backward(
            x.into_primitive(),
            gamma.into_primitive(),
            grad.into_primitive(),
            epsilon,
        );
        // Untracked: second derivatives are not needed by training.
        (
            FloatTensor::<Self>::new(dx),
            FloatTensor::<Self>::new(dgamma),
            FloatTensor::<Self>::new(dbeta),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{max_err, vals};
    use burn::module::Param;
    use burn::nn::LayerNormConfig;
    use burn::tensor::TensorData;

    /// Output and the three gradients against burn's LayerNorm on the autodiff device, at a row
    /// count that leaves a partial block, with a non-trivial gamma and beta.
    #[test]
    fn matches_burns_layer_norm_and_its_gradients() {
        let device = Device::flex().autodiff();
        let (b, s, d) = (3, 45, 40);
        let mut ln = LayerNormConfig::new(d).init(&device);
        let param = |f: fn(usize) -> f32| {
            let v: Vec<f32> = (0..d).map(f).collect();
            Param::from_tensor(Tensor::<1>::from_data(TensorData::new(v, [d]), &device))
        };
        ln.gamma = param(|i| 1.0 + (i % 7) as f32 * 0.1 - 0.3);
        ln.beta = Some(param(|i| (i % 5) as f32 * 0.2 - 0.4));
        let xv: Vec<f32> = (0..b * s * d)
            .map(|i| ((i * 7919 % 1000) as f32 / 250.0) - 2.0 + (i / d) as f32 * 0.1)
            .collect();
        let wv: Vec<f32> = (0..b * s * d).map(|i| (i % 13) as f32 - 6.0).collect();
        let x = || {
            Tensor::<3>::from_data(TensorData::new(xv.clone(), [b, s, d]), &device).require_grad()
        };
        let w = Tensor::<3>::from_data(TensorData::new(wv, [b, s, d]), &device);
        let (x1, x2) = (x(), x());
        let y_ours = layer_norm(&ln, x1.clone());
        let y_burn = ln.forward(x2.clone());
        assert!(
            max_err(&vals(y_ours.clone()), &vals(y_burn.clone())) < 1e-5,
            "output"
        );
        let g_ours = (y_ours * w.clone()).sum().backward();
        let g_burn = (y_burn * w).sum().backward();
        let e = max_err(
            &vals(x1.grad(&g_ours).unwrap()),
            &vals(x2.grad(&g_burn).unwrap()),
        );
        assert!(e < 1e-4, "dx: {e}");
        let e = max_err(
            &vals(ln.gamma.val().grad(&g_ours).unwrap()),
            &vals(ln.gamma.val().grad(&g_burn).unwrap()),
        );
        assert!(e < 1e-3, "dgamma: {e}");
        let beta = ln.beta.as_ref().unwrap().val();
        let e = max_err(
            &vals(beta.grad(&g_ours).unwrap()),
            &vals(beta.grad(&g_burn).unwrap()),
        );
        assert!(e < 1e-3, "dbeta: {e}");
    }
}
