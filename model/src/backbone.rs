//! ResNet-18 up to layer4 (torchvision's layout and names), with frozen batch norm: running
//! statistics used as they are, never updated; the affine parameters fixed; the convolutions
//! still train.

use crate::ModelError;
use crate::cpu::conv::{Epilogue, conv2d, conv2d_bn, train_padding};
use crate::cpu::stem::stem;
use crate::cpu::trunk::{BlockWeights, ConvWeights, TrunkWeights};
use burn::module::{Module, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::tensor::activation;
use burn::tensor::{Device, Tensor};

/// torchvision's `FrozenBatchNorm2d`: `y = (x - mean) / sqrt(var + eps) * weight + bias` with all
/// four as buffers (no gradient).
#[derive(Module, Debug)]
pub struct FrozenBatchNorm2d {
    pub weight: Param<Tensor<1>>,
    pub bias: Param<Tensor<1>>,
    pub running_mean: Param<Tensor<1>>,
    pub running_var: Param<Tensor<1>>,
    /// Set once the layer has been folded into the convolution before it: then it is the identity.
    #[module(skip)]
    pub folded: bool,
}

pub const BN_EPS: f64 = 1e-5;

fn buffer(t: Tensor<1>) -> Param<Tensor<1>> {
    Param::from_tensor(t).set_require_grad(false)
}

impl FrozenBatchNorm2d {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            weight: buffer(Tensor::ones([channels], device)),
            bias: buffer(Tensor::zeros([channels], device)),
            running_mean: buffer(Tensor::zeros([channels], device)),
            running_var: buffer(Tensor::ones([channels], device)),
            folded: false,
        }
    }

    /// The per-channel scale and shift this layer applies (what folding into a conv uses).
    pub fn scale_shift(&self) -> (Tensor<1>, Tensor<1>) {
        // Same order of operations as torchvision: scale = w * rsqrt(var + eps).
        let scale = self.weight.val() * (self.running_var.val() + BN_EPS).sqrt().recip();
        let shift = self.bias.val() - self.running_mean.val() * scale.clone();
        (scale, shift)
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if self.folded {
            return x;
        }
        let (scale, shift) = self.scale_shift();
        let c = scale.dims()[0];
        x * scale.reshape([1, c, 1, 1]) + shift.reshape([1, c, 1, 1])
    }
}

/// Folds `bn` into `conv` for inference: `W' = W * scale` per output channel, `b' = shift`.
/// The network computes the same function with one pass less over every feature map.
fn fold(conv: &mut Conv2d, bn: &mut FrozenBatchNorm2d) {
    if bn.folded {
        return;
    }
    let (scale, shift) = bn.scale_shift();
    let c = scale.dims()[0];
    let w = conv.weight.val() * scale.reshape([c, 1, 1, 1]);
    let b = match &conv.bias {
        Some(b) => b.val() * bn.scale_shift().0 + shift,
        None => shift,
    };
    conv.weight = Param::from_tensor(w).set_require_grad(false);
    conv.bias = Some(Param::from_tensor(b).set_require_grad(false));
    bn.folded = true;
}

/// `relu?(bn(conv(x)) + residual?)`: as one op through [`conv2d_bn`] where it takes the
/// convolution (a bias-free one before a batch norm not yet folded), as burn's ops otherwise.
fn conv_bn(
    conv: &Conv2d,
    bn: &FrozenBatchNorm2d,
    x: Tensor<4>,
    residual: Option<Tensor<4>>,
    relu: bool,
) -> Tensor<4> {
    if let Some((padding, epilogue)) = fused_epilogue(conv, bn, &x, relu) {
        return conv2d_bn(conv, padding, x, residual, epilogue);
    }
    let y = bn.forward(conv2d(conv, x));
    let y = match residual {
        Some(r) => y + r,
        None => y,
    };
    if relu { activation::relu(y) } else { y }
}

/// The convolution's padding and the [`Epilogue`] of `bn` (and ReLU) after it where the CPU
/// training kernels take them: a bias-free convolution [`train_padding`] accepts, before a batch
/// norm not yet folded. `None` for burn's ops.
fn fused_epilogue(
    conv: &Conv2d,
    bn: &FrozenBatchNorm2d,
    x: &Tensor<4>,
    relu: bool,
) -> Option<(usize, Epilogue)> {
    let padding = match (bn.folded, &conv.bias) {
        (false, None) => train_padding(conv, x)?,
        _ => return None,
    };
    let (scale, shift) = bn.scale_shift();
    let values = |t: Tensor<1>| t.into_data().convert::<f32>().try_into_vec::<f32>();
    let (scale, shift) = (values(scale).ok()?, values(shift).ok()?);
    Some((padding, Epilogue { scale, shift, relu }))
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, pad: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_bias(false)
        .init(device)
}

/// A 1x1 strided convolution and its batch norm, where a block changes width or resolution.
#[derive(Module, Debug)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: FrozenBatchNorm2d,
}

#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: FrozenBatchNorm2d,
    pub conv2: Conv2d,
    pub bn2: FrozenBatchNorm2d,
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let downsample = (stride != 1 || cin != cout).then(|| Downsample {
            conv: conv(cin, cout, 1, stride, 0, device),
            bn: FrozenBatchNorm2d::new(cout, device),
        });
        Self {
            conv1: conv(cin, cout, 3, stride, 1, device),
            bn1: FrozenBatchNorm2d::new(cout, device),
            conv2: conv(cout, cout, 3, 1, 1, device),
            bn2: FrozenBatchNorm2d::new(cout, device),
            downsample,
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => conv_bn(&d.conv, &d.bn, x.clone(), None, false),
            None => x.clone(),
        };
        let out = conv_bn(&self.conv1, &self.bn1, x, None, true);
        conv_bn(&self.conv2, &self.bn2, out, Some(identity), true)
    }
}

#[derive(Module, Debug)]
pub struct ResNet18 {
    pub conv1: Conv2d,
    pub bn1: FrozenBatchNorm2d,
    pub maxpool: MaxPool2d,
    pub layer1: Vec<BasicBlock>,
    pub layer2: Vec<BasicBlock>,
    pub layer3: Vec<BasicBlock>,
    pub layer4: Vec<BasicBlock>,
}

/// Channels of layer4's output (torchvision's `fc.in_features`).
pub const FEATURE_CHANNELS: usize = 512;

impl ResNet18 {
    pub fn new(device: &Device) -> Self {
        let layer = |cin: usize, cout: usize, stride: usize| {
            vec![
                BasicBlock::new(cin, cout, stride, device),
                BasicBlock::new(cout, cout, 1, device),
            ]
        };
        Self {
            conv1: conv(3, 64, 7, 2, 3, device),
            bn1: FrozenBatchNorm2d::new(64, device),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layer1: layer(64, 64, 1),
            layer2: layer(64, 128, 2),
            layer3: layer(128, 256, 2),
            layer4: layer(256, 512, 2),
        }
    }

    /// Folds every frozen batch norm into its convolution (inference only: the folded weights
    /// no longer train, and LeRobot's names no longer describe them).
    pub fn fold_batch_norm(&mut self) {
        fold(&mut self.conv1, &mut self.bn1);
        for b in self
            .layer1
            .iter_mut()
            .chain(&mut self.layer2)
            .chain(&mut self.layer3)
            .chain(&mut self.layer4)
        {
            fold(&mut b.conv1, &mut b.bn1);
            fold(&mut b.conv2, &mut b.bn2);
            if let Some(d) = &mut b.downsample {
                fold(&mut d.conv, &mut d.bn);
            }
        }
    }

    /// The weights the CPU inference trunk ([`crate::cpu::trunk`]) packs: this backbone's, its
    /// batch norms folded in (call [`Self::fold_batch_norm`] first), and the projection `proj`
    /// that follows it.
    pub fn trunk_weights(&self, proj: &Conv2d) -> Result<TrunkWeights, ModelError> {
        let blocks = || {
            self.layer1
                .iter()
                .chain(&self.layer2)
                .chain(&self.layer3)
                .chain(&self.layer4)
        };
        let all_folded = self.bn1.folded
            && blocks().all(|b| {
                b.bn1.folded && b.bn2.folded && b.downsample.as_ref().is_none_or(|d| d.bn.folded)
            });
        if !all_folded {
            return Err(ModelError::Config(
                "CPU trunk: fold the batch norms before packing the backbone".into(),
            ));
        }
        Ok(TrunkWeights {
            conv1: conv_weights(&self.conv1)?,
            blocks: blocks()
                .map(|b| {
                    Ok(BlockWeights {
                        conv1: conv_weights(&b.conv1)?,
                        conv2: conv_weights(&b.conv2)?,
                        downsample: b
                            .downsample
                            .as_ref()
                            .map(|d| conv_weights(&d.conv))
                            .transpose()?,
                    })
                })
                .collect::<Result<_, ModelError>>()?,
            proj: conv_weights(proj)?,
        })
    }

    /// conv1, bn1, ReLU and the max pool: as one op on the CPU while training
    /// ([`crate::cpu::stem`]), as burn's ops otherwise.
    fn stem(&self, x: Tensor<4>) -> Tensor<4> {
        if let Some((_, epilogue)) = fused_epilogue(&self.conv1, &self.bn1, &x, true)
            && let Some(y) = stem(&self.conv1, &self.maxpool, &x, epilogue)
        {
            return y;
        }
        let x = conv_bn(&self.conv1, &self.bn1, x, None, true);
        self.maxpool.forward(x)
    }

    /// `[B, 3, H, W]` (ImageNet-normalized) to layer4's `[B, 512, H/32, W/32]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = self.stem(x);
        for b in self
            .layer1
            .iter()
            .chain(&self.layer2)
            .chain(&self.layer3)
            .chain(&self.layer4)
        {
            x = b.forward(x);
        }
        x
    }
}

/// A burn convolution's weights as plain values: square, undilated, ungrouped, equal strides
/// and symmetric padding (what ResNet-18 and the projection have).
fn conv_weights(conv: &Conv2d) -> Result<ConvWeights, ModelError> {
    let [cout, cin, kh, kw] = conv.weight.dims();
    let [sh, sw] = conv.stride;
    let pad = match &conv.padding {
        PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => *t,
        PaddingConfig2d::Valid => 0,
        other => {
            return Err(ModelError::Config(format!(
                "CPU trunk: padding {other:?} is not symmetric explicit padding"
            )));
        }
    };
    if kh != kw || sh != sw || conv.dilation != [1, 1] || conv.groups != 1 {
        return Err(ModelError::Config(format!(
            "CPU trunk: kernel {kh}x{kw}, stride {sh}x{sw}, dilation {:?}, groups {}: \
             expected a square, undilated, ungrouped convolution",
            conv.dilation, conv.groups
        )));
    }
    let values = |t: Tensor<1>, what: &str| {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| ModelError::Weights(format!("CPU trunk: reading the {what}: {e:?}")))
    };
    Ok(ConvWeights {
        cout,
        cin,
        k: kh,
        stride: sh,
        pad,
        weight: values(conv.weight.val().flatten(0, 3), "convolution weight")?,
        bias: conv
            .bias
            .as_ref()
            .map(|b| values(b.val(), "convolution bias"))
            .transpose()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::trunk::CpuVisionTrunk;
    use crate::testing::vals;
    use burn::tensor::{Distribution, TensorData};

    /// Bit equality, naming the first element that differs (not the whole tensor).
    fn same(a: Vec<f32>, b: Vec<f32>, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        if let Some(i) = (0..a.len()).find(|&i| a[i].to_bits() != b[i].to_bits()) {
            panic!("{what}[{i}]: {} vs {}", a[i], b[i]);
        }
    }

    fn seq(n: usize, k: usize, lo: f32, span: f32) -> Vec<f32> {
        (0..n)
            .map(|i| lo + span * ((i * k % 997) as f32 / 997.0))
            .collect()
    }

    /// The fused convolution, batch norm, residual and ReLU give the bits of burn's separate ops,
    /// forward and every gradient (input, weight, residual), through im2col and Winograd, with a
    /// negative batch-norm scale among the channels.
    #[test]
    fn fused_conv_bn_is_the_separate_ops_bit_for_bit() {
        let device = Device::flex().autodiff();
        // (cin, cout, kernel, stride, padding, [b, h, w], residual, relu)
        for (cin, cout, k, s, p, [b, h, w], residual, relu) in [
            (16, 32, 3, 1, 1, [2, 17, 19], false, true),
            (16, 16, 3, 1, 1, [2, 17, 19], true, true),
            (8, 8, 3, 1, 1, [3, 5, 6], true, true),
            (8, 16, 3, 2, 1, [2, 11, 13], false, true),
            (8, 16, 1, 2, 0, [2, 11, 13], false, false),
            (3, 8, 7, 2, 3, [2, 19, 23], false, true),
        ] {
            let c = conv(cin, cout, k, s, p, &device);
            let mut bn = FrozenBatchNorm2d::new(cout, &device);
            let t = |v: Vec<f32>| buffer(Tensor::from_data(TensorData::new(v, [cout]), &device));
            bn.weight = t(seq(cout, 31, -0.5, 2.0));
            bn.bias = t(seq(cout, 17, -0.3, 0.6));
            bn.running_mean = t(seq(cout, 7, -0.2, 0.4));
            bn.running_var = t(seq(cout, 13, 0.5, 1.0));
            let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
            let input = |shape: [usize; 4], salt: usize| {
                let n = shape.iter().product();
                Tensor::<4>::from_data(
                    TensorData::new(seq(n, 7919 + salt, -1.0, 2.0), shape),
                    &device,
                )
                .require_grad()
            };
            let (x1, x2) = (input([b, cin, h, w], 0), input([b, cin, h, w], 0));
            let (r1, r2) = (input([b, cout, oh, ow], 3), input([b, cout, oh, ow], 3));
            let fused = conv_bn(&c, &bn, x1.clone(), residual.then(|| r1.clone()), relu);
            // The same convolution unfused: the CPU kernel's, then burn's batch norm, add and ReLU.
            let mut apart = bn.forward(conv2d(&c, x2.clone()));
            if residual {
                apart = apart + r2.clone();
            }
            if relu {
                apart = activation::relu(apart);
            }
            let what = format!("{cin}->{cout} k{k} s{s} {b}x{h}x{w} residual {residual}");
            same(
                vals(fused.clone()),
                vals(apart.clone()),
                &format!("{what}: output"),
            );
            let m = b * cout * oh * ow;
            let wts = Tensor::<4>::from_data(
                TensorData::new(seq(m, 101, -3.0, 6.0), [b, cout, oh, ow]),
                &device,
            );
            let g1 = (fused * wts.clone()).sum().backward();
            let g2 = (apart * wts).sum().backward();
            let grad = |t: &Tensor<4>, g| vals(t.grad(g).unwrap());
            same(grad(&x1, &g1), grad(&x2, &g2), &format!("{what}: dx"));
            let dw = |g| vals(c.weight.val().grad(g).unwrap());
            same(dw(&g1), dw(&g2), &format!("{what}: dw"));
            if residual {
                same(
                    grad(&r1, &g1),
                    grad(&r2, &g2),
                    &format!("{what}: dresidual"),
                );
            }
        }
    }

    fn randomize(bn: &mut FrozenBatchNorm2d, device: &Device) {
        let c = bn.weight.dims()[0];
        let r = |lo, hi| {
            Param::from_tensor(Tensor::<1>::random(
                [c],
                Distribution::Uniform(lo, hi),
                device,
            ))
        };
        bn.weight = r(0.5, 1.5);
        bn.bias = r(-0.5, 0.5);
        bn.running_mean = r(-0.2, 0.2);
        bn.running_var = r(0.5, 2.0);
    }

    /// The CPU inference trunk against burn's convolutions on the same folded weights, at odd sizes (the
    /// padding and stride edges) and with two images (the batch edge).
    #[test]
    fn matches_the_burn_backbone() {
        let device = Device::flex();
        let mut net = ResNet18::new(&device);
        randomize(&mut net.bn1, &device);
        for b in net
            .layer1
            .iter_mut()
            .chain(&mut net.layer2)
            .chain(&mut net.layer3)
            .chain(&mut net.layer4)
        {
            randomize(&mut b.bn1, &device);
            randomize(&mut b.bn2, &device);
            if let Some(d) = &mut b.downsample {
                randomize(&mut d.bn, &device);
            }
        }
        let proj = Conv2dConfig::new([512, 32], [1, 1]).init(&device);
        let unpacked = net.trunk_weights(&proj);
        assert!(unpacked.is_err(), "an unfolded backbone must be refused");
        net.fold_batch_norm();
        let trunk = CpuVisionTrunk::new(&net.trunk_weights(&proj).unwrap()).unwrap();
        // 37x53: layer4's maps (2x2, 8 pixels for the two images) and the projection stream
        // through the weights. 97x131: layer1's maps (25x33) take the Winograd path, with
        // partial tiles. 480x640, ALOHA's camera: F(4x4, 3x3) on layers 1-3 (layer1 in blocks
        // per core, the others one block split by point), F(2x2, 3x3) on layer4.
        for [h, w] in [[37, 53], [97, 131], [480, 640]] {
            let x = Tensor::<4>::random([2, 3, h, w], Distribution::Normal(0.0, 1.0), &device);
            let feat = net.forward(x.clone());
            let [n, d, fh, fw] = proj.forward(feat).dims();
            let want = proj
                .forward(net.forward(x.clone()))
                .reshape([n, d, fh * fw])
                .swap_dims(1, 2)
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let (got, hw) = trunk.forward(x, &device).unwrap();
            assert_eq!(hw, [fh, fw]);
            assert_eq!(got.dims(), [n, fh * fw, d]);
            let got = got.into_data().try_to_vec::<f32>().unwrap();
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = got
                .iter()
                .zip(&want)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                err <= 1e-4 * scale.max(1.0),
                "{h}x{w}: max abs err {err} (scale {scale})"
            );
        }
    }
}
