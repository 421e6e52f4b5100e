//! The CPU kernels beneath the network: what makes ACT fast on burn's Flex (CPU) backend, for
//! inference and for training. The network modules call into here; nothing here imports them.
//! docs/cpu-kernels.md gives the design and what each kernel bought, with its measurement.
//!
//! - [`isa`]: the instruction set the kernels dispatch to (`ACT_RS_MAX_ISA` caps it).
//! - [`profile`]: op-group timers for the benches' `--profile`.
//! - [`base`]: what every kernel shares (a Flex tensor's values, in-place updates, the pointer
//!   parallel tasks write through); [`gemm`]: the one entry of every matrix product, to
//!   [`sgemm`] (our AVX2 and AVX-512 kernels) or the gemm crate.
//! - Inference: [`trunk`], ResNet-18 to layer4 and the input projection on NHWC maps from plain
//!   weights ([`winograd`] for the 3x3 stride-1 convolutions); [`streamed`], linear layers of a
//!   few rows streamed through their weights.
//! - Training, as burn backend extensions with their own backward on Flex (burn's ops on every
//!   other device): [`conv`], the backbone's convolutions with their batch norm, residual and
//!   ReLU (im2col + gemm, Winograd for 3x3 stride 1: [`winograd_grad`] its weight gradient),
//!   and [`stem`], conv1 with its pool;
//!   [`linear`], the transformer's linear
//!   layers (also inference's above a few rows); [`attention`], the attention core, with
//!   [`softmax`] vectorized;
//!   [`layer_norm`]; [`dropout`], masks hashed from a counter in parallel.

pub mod attention;
pub mod base;
pub mod conv;
pub mod dropout;
pub mod gemm;
pub mod isa;
pub mod layer_norm;
pub mod linear;
pub mod profile;
pub mod sgemm;
pub mod softmax;
pub mod stem;
pub mod streamed;
pub mod trunk;
pub mod winograd;
pub mod winograd_grad;
