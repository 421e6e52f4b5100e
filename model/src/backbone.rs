//! ResNet-18 up to layer4 (torchvision's layout and names), with frozen batch norm: running
//! statistics used as they are, never updated; the affine parameters fixed; the convolutions
//! still train.

use crate::cpu_conv::conv2d;
use burn::module::{Module, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::tensor::activation::relu;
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
            Some(d) => d.bn.forward(conv2d(&d.conv, x.clone())),
            None => x.clone(),
        };
        let out = relu(self.bn1.forward(conv2d(&self.conv1, x)));
        let out = self.bn2.forward(conv2d(&self.conv2, out));
        relu(out + identity)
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

    /// `[B, 3, H, W]` (ImageNet-normalized) to layer4's `[B, 512, H/32, W/32]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = relu(self.bn1.forward(conv2d(&self.conv1, x)));
        let mut x = self.maxpool.forward(x);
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
