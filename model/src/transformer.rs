//! DETR-style transformer layers as LeRobot's ACT builds them: post-norm by default (pre-norm as an
//! option), and the position embedding added to queries and keys only, never to values. burn's
//! own TransformerEncoder/Decoder cannot do that, so the layers are built from its parts.
//! Everything here is batch-first: `[B, S, D]`.

use burn::module::Module;
use burn::nn::attention::{MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, quiet_softmax, softmax};
use burn::tensor::{Bool, Device, Tensor};

use crate::ModelError;
use crate::config::{ActConfig, Activation};
use crate::cpu::attention::attention;
use crate::cpu::dropout::{dropout, residual_dropout};
use crate::cpu::layer_norm::layer_norm;
use crate::cpu::linear::{linear, linear_relu};
use crate::cpu::profile::{self, Group};
use crate::cpu::streamed::CpuLinear;

fn mha(c: &ActConfig, device: &Device) -> MultiHeadAttention {
    MultiHeadAttentionConfig::new(c.dim_model, c.n_heads)
        .with_dropout(c.dropout)
        .init(device)
}

/// One attention's four projections packed for the CPU ([`crate::cpu::streamed`]), set by
/// `pack_for_cpu` on a network prepared for inference.
#[derive(Debug, Clone)]
pub struct CpuAttention {
    query: CpuLinear,
    key: CpuLinear,
    value: CpuLinear,
    output: CpuLinear,
}

impl CpuAttention {
    fn new(mha: &MultiHeadAttention) -> Result<Self, ModelError> {
        Ok(Self {
            query: CpuLinear::new(&mha.query)?,
            key: CpuLinear::new(&mha.key)?,
            value: CpuLinear::new(&mha.value)?,
            output: CpuLinear::new(&mha.output)?,
        })
    }
}

/// burn's `MultiHeadAttention::forward`, step for step, with the projections through the packed
/// linears when there are some (inference on the CPU) and the attention weights' dropout through
/// [`dropout`] (a no-op at inference); in training on the CPU the core after the projections is
/// [`attention`], and the projections [`linear`].
fn attend(
    mha: &MultiHeadAttention,
    cpu: Option<&CpuAttention>,
    [query, key, value]: [Tensor<3>; 3],
    key_padding_mask: Option<Tensor<2, Bool>>,
) -> Tensor<3> {
    let q = project(cpu.map(|c| &c.query), &mha.query, query);
    attend_projected(mha, cpu, q, [key, value], key_padding_mask)
}

/// A linear through its packed form when there is one.
fn project(packed: Option<&CpuLinear>, l: &Linear, x: Tensor<3>) -> Tensor<3> {
    profile::labelled(Group::AttentionProjection, || match packed {
        Some(p) => p.forward(l, x),
        None => linear(l, x),
    })
}

/// [`attend`] from the query already projected.
fn attend_projected(
    mha: &MultiHeadAttention,
    cpu: Option<&CpuAttention>,
    q: Tensor<3>,
    [key, value]: [Tensor<3>; 2],
    key_padding_mask: Option<Tensor<2, Bool>>,
) -> Tensor<3> {
    let k = project(cpu.map(|c| &c.key), &mha.key, key);
    let v = project(cpu.map(|c| &c.value), &mha.value, value);
    attend_core(mha, cpu, [q, k, v], key_padding_mask)
}

/// [`attend`] from the query, key and value already projected.
fn attend_core(
    mha: &MultiHeadAttention,
    cpu: Option<&CpuAttention>,
    [q, k, v]: [Tensor<3>; 3],
    key_padding_mask: Option<Tensor<2, Bool>>,
) -> Tensor<3> {
    let [b, s1, d] = q.dims();
    let s2 = k.dims()[1];
    if let Some(context) = attention(mha, [&q, &k, &v], key_padding_mask.as_ref()) {
        return project(cpu.map(|c| &c.output), &mha.output, context);
    }
    let heads = |t: Tensor<3>, s: usize| t.reshape([b, s, mha.n_heads, mha.d_k]).swap_dims(1, 2);
    let (q, k, v) = (heads(q, s1), heads(k, s2), heads(v, s2));
    let mut scores = q.matmul(k.transpose()).div_scalar((mha.d_k as f32).sqrt());
    if let Some(m) = key_padding_mask {
        scores = scores.mask_fill(m.reshape([b, 1, 1, s2]), mha.min_float);
    }
    let weights = if mha.quiet_softmax {
        quiet_softmax(scores, 3)
    } else {
        softmax(scores, 3)
    };
    let weights = dropout(&mha.dropout, weights);
    let context = weights.matmul(v).swap_dims(1, 2).reshape([b, s1, d]);
    project(cpu.map(|c| &c.output), &mha.output, context)
}

fn with_pos(x: &Tensor<3>, pos: Option<&Tensor<3>>) -> Tensor<3> {
    match pos {
        Some(p) => x.clone() + p.clone(),
        None => x.clone(),
    }
}

/// linear1 -> activation -> dropout -> linear2.
#[derive(Module, Debug)]
pub struct FeedForward {
    pub linear1: Linear,
    pub linear2: Linear,
    pub dropout: Dropout,
    #[module(skip)]
    pub activation: Activation,
    /// linear1 and linear2 packed for the CPU (inference only).
    #[module(skip)]
    pub cpu: Option<[CpuLinear; 2]>,
}

impl FeedForward {
    fn new(c: &ActConfig, device: &Device) -> Self {
        Self {
            linear1: LinearConfig::new(c.dim_model, c.dim_feedforward).init(device),
            linear2: LinearConfig::new(c.dim_feedforward, c.dim_model).init(device),
            dropout: DropoutConfig::new(c.dropout).init(),
            activation: c.feedforward_activation,
            cpu: None,
        }
    }

    fn pack_for_cpu(&mut self) -> Result<(), ModelError> {
        self.cpu = Some([
            CpuLinear::new(&self.linear1)?,
            CpuLinear::new(&self.linear2)?,
        ]);
        Ok(())
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        profile::labelled(Group::FeedForward, || self.forward_unlabelled(x))
    }

    fn forward_unlabelled(&self, x: Tensor<3>) -> Tensor<3> {
        let h = match (&self.cpu, self.activation) {
            (Some([l1, _]), Activation::Gelu) => gelu(l1.forward(&self.linear1, x)),
            (None, Activation::Gelu) => gelu(linear(&self.linear1, x)),
            // Glu is refused by ActConfig::validate.
            (Some([l1, _]), _) => l1.forward_relu(&self.linear1, x),
            (None, _) => linear_relu(&self.linear1, x),
        };
        match &self.cpu {
            Some([_, l2]) => l2.forward(&self.linear2, h),
            None => linear(&self.linear2, dropout(&self.dropout, h)),
        }
    }
}

#[derive(Module, Debug)]
pub struct EncoderLayer {
    pub self_attn: MultiHeadAttention,
    pub ff: FeedForward,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub dropout1: Dropout,
    pub dropout2: Dropout,
    #[module(skip)]
    pub pre_norm: bool,
    /// self_attn's projections packed for the CPU (inference only).
    #[module(skip)]
    pub cpu_attn: Option<CpuAttention>,
}

impl EncoderLayer {
    pub fn new(c: &ActConfig, device: &Device) -> Self {
        Self {
            self_attn: mha(c, device),
            ff: FeedForward::new(c, device),
            norm1: LayerNormConfig::new(c.dim_model).init(device),
            norm2: LayerNormConfig::new(c.dim_model).init(device),
            dropout1: DropoutConfig::new(c.dropout).init(),
            dropout2: DropoutConfig::new(c.dropout).init(),
            pre_norm: c.pre_norm,
            cpu_attn: None,
        }
    }

    /// Packs the linear layers for [`crate::cpu::streamed`]: inference on the CPU only (dropout
    /// is no longer applied).
    pub fn pack_for_cpu(&mut self) -> Result<(), ModelError> {
        self.cpu_attn = Some(CpuAttention::new(&self.self_attn)?);
        self.ff.pack_for_cpu()
    }

    /// `key_padding_mask`: `[B, S]`, true where a token is padding.
    pub fn forward(
        &self,
        x: Tensor<3>,
        pos: Option<&Tensor<3>>,
        key_padding_mask: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        self.forward_rows(x, pos, key_padding_mask, None)
    }

    /// The layer's output for its first `rows` tokens only (all of them with `None`): every
    /// token is a key and a value, but after the attention each token goes its own way, so the
    /// others' queries, feed-forward and norms are work whose result no one reads.
    fn forward_rows(
        &self,
        x: Tensor<3>,
        pos: Option<&Tensor<3>>,
        key_padding_mask: Option<Tensor<2, Bool>>,
        rows: Option<usize>,
    ) -> Tensor<3> {
        let first = |t: Tensor<3>| match rows {
            Some(n) => t.narrow(1, 0, n),
            None => t,
        };
        let skip = first(x.clone());
        let x = if self.pre_norm {
            layer_norm(&self.norm1, x)
        } else {
            x
        };
        let qk = with_pos(&x, pos);
        let context = attend(
            &self.self_attn,
            self.cpu_attn.as_ref(),
            [first(qk.clone()), qk, x],
            key_padding_mask,
        );
        let x = residual_dropout(skip, &self.dropout1, context);
        let (skip, x) = if self.pre_norm {
            (x.clone(), layer_norm(&self.norm2, x))
        } else {
            let x = layer_norm(&self.norm1, x);
            (x.clone(), x)
        };
        let x = residual_dropout(skip, &self.dropout2, self.ff.forward(x));
        if self.pre_norm {
            x
        } else {
            layer_norm(&self.norm2, x)
        }
    }
}

/// Encoder layers, then a final norm only with pre-norm (LeRobot's `nn.Identity` otherwise).
#[derive(Module, Debug)]
pub struct Encoder {
    pub layers: Vec<EncoderLayer>,
    pub norm: Option<LayerNorm>,
}

impl Encoder {
    pub fn new(c: &ActConfig, n_layers: usize, device: &Device) -> Self {
        Self {
            layers: (0..n_layers)
                .map(|_| EncoderLayer::new(c, device))
                .collect(),
            norm: c
                .pre_norm
                .then(|| LayerNormConfig::new(c.dim_model).init(device)),
        }
    }

    pub fn pack_for_cpu(&mut self) -> Result<(), ModelError> {
        self.layers
            .iter_mut()
            .try_for_each(EncoderLayer::pack_for_cpu)
    }

    pub fn forward(
        &self,
        x: Tensor<3>,
        pos: Option<&Tensor<3>>,
        key_padding_mask: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        self.forward_rows(x, pos, key_padding_mask, None)
    }

    /// [`Self::forward`]'s output for the first `rows` tokens: the last layer computes only
    /// theirs (the CVAE encoder reads its cls token alone; this is a fifth of a state-only
    /// training step's work that LeRobot does and drops).
    pub fn forward_first(
        &self,
        x: Tensor<3>,
        pos: Option<&Tensor<3>>,
        key_padding_mask: Option<Tensor<2, Bool>>,
        rows: usize,
    ) -> Tensor<3> {
        self.forward_rows(x, pos, key_padding_mask, Some(rows))
    }

    fn forward_rows(
        &self,
        mut x: Tensor<3>,
        pos: Option<&Tensor<3>>,
        key_padding_mask: Option<Tensor<2, Bool>>,
        rows: Option<usize>,
    ) -> Tensor<3> {
        let last = self.layers.len().saturating_sub(1);
        for (i, l) in self.layers.iter().enumerate() {
            let rows = if i == last { rows } else { None };
            x = l.forward_rows(x, pos, key_padding_mask.clone(), rows);
        }
        let x = match (rows, self.layers.is_empty()) {
            // No layer to take the rows: take them here.
            (Some(n), true) => x.narrow(1, 0, n),
            _ => x,
        };
        match &self.norm {
            Some(n) => layer_norm(n, x),
            None => x,
        }
    }
}

#[derive(Module, Debug)]
pub struct DecoderLayer {
    pub self_attn: MultiHeadAttention,
    pub multihead_attn: MultiHeadAttention,
    pub ff: FeedForward,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub norm3: LayerNorm,
    pub dropout1: Dropout,
    pub dropout2: Dropout,
    pub dropout3: Dropout,
    #[module(skip)]
    pub pre_norm: bool,
    /// multihead_attn's projections packed for the CPU (inference only).
    #[module(skip)]
    pub cpu_cross_attn: Option<CpuAttention>,
}

impl DecoderLayer {
    pub fn new(c: &ActConfig, device: &Device) -> Self {
        Self {
            self_attn: mha(c, device),
            multihead_attn: mha(c, device),
            ff: FeedForward::new(c, device),
            norm1: LayerNormConfig::new(c.dim_model).init(device),
            norm2: LayerNormConfig::new(c.dim_model).init(device),
            norm3: LayerNormConfig::new(c.dim_model).init(device),
            dropout1: DropoutConfig::new(c.dropout).init(),
            dropout2: DropoutConfig::new(c.dropout).init(),
            dropout3: DropoutConfig::new(c.dropout).init(),
            pre_norm: c.pre_norm,
            cpu_cross_attn: None,
        }
    }

    /// Packs the cross-attention and feed-forward linears for [`crate::cpu::streamed`] (inference
    /// on the CPU only; the self-attention block is precomputed there).
    pub fn pack_for_cpu(&mut self) -> Result<(), ModelError> {
        self.cpu_cross_attn = Some(CpuAttention::new(&self.multihead_attn)?);
        self.ff.pack_for_cpu()
    }

    /// The self-attention block: `(skip, x)` for the cross-attention block, `batch` wide. `x`
    /// and `query_pos` may be one wide: the first layer's input is zeros for every observation,
    /// so its projections are computed once and broadcast to the batch, where the attention
    /// weights' dropout makes the observations differ (LeRobot projects the same rows `batch`
    /// times).
    pub fn self_attention_block(
        &self,
        x: Tensor<3>,
        query_pos: &Tensor<3>,
        batch: usize,
    ) -> (Tensor<3>, Tensor<3>) {
        let skip = x.clone();
        let x = if self.pre_norm {
            layer_norm(&self.norm1, x)
        } else {
            x
        };
        let qk = with_pos(&x, Some(query_pos));
        let mha = &self.self_attn;
        let widen = |t: Tensor<3>| match t.dims() {
            [b, s, d] if b != batch => t.expand([batch, s, d]),
            _ => t,
        };
        let qkv = [
            widen(project(None, &mha.query, qk.clone())),
            widen(project(None, &mha.key, qk)),
            widen(project(None, &mha.value, x)),
        ];
        let context = attend_core(mha, None, qkv, None);
        let x = residual_dropout(skip, &self.dropout1, context);
        if self.pre_norm {
            (x.clone(), layer_norm(&self.norm2, x))
        } else {
            let x = layer_norm(&self.norm1, x);
            (x.clone(), x)
        }
    }

    /// The cross-attention's projected query from the self-attention block's `x`.
    pub fn cross_query(&self, x: &Tensor<3>, query_pos: &Tensor<3>) -> Tensor<3> {
        let cpu = self.cpu_cross_attn.as_ref().map(|c| &c.query);
        project(
            cpu,
            &self.multihead_attn.query,
            with_pos(x, Some(query_pos)),
        )
    }

    /// Cross-attention over the memory and the feed-forward block, from the self-attention
    /// block's `(skip, x)` and, when given, the cross-attention's projected query
    /// ([`Self::cross_query`]: the same for every observation in the first layer).
    pub fn cross_attention_blocks(
        &self,
        (skip, x): (Tensor<3>, Tensor<3>),
        query: Option<Tensor<3>>,
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        let q = query.unwrap_or_else(|| self.cross_query(&x, query_pos));
        let k = with_pos(memory, Some(memory_pos));
        let context = attend_projected(
            &self.multihead_attn,
            self.cpu_cross_attn.as_ref(),
            q,
            [k, memory.clone()],
            None,
        );
        let x = residual_dropout(skip, &self.dropout2, context);
        let (skip, x) = if self.pre_norm {
            (x.clone(), layer_norm(&self.norm3, x))
        } else {
            let x = layer_norm(&self.norm2, x);
            (x.clone(), x)
        };
        let x = residual_dropout(skip, &self.dropout3, self.ff.forward(x));
        if self.pre_norm {
            x
        } else {
            layer_norm(&self.norm3, x)
        }
    }

    pub fn forward(
        &self,
        x: Tensor<3>,
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        let sa = self.self_attention_block(x, query_pos, memory.dims()[0]);
        self.cross_attention_blocks(sa, None, memory, query_pos, memory_pos)
    }
}

/// Decoder layers, always followed by `decoder.norm`.
#[derive(Module, Debug)]
pub struct Decoder {
    pub layers: Vec<DecoderLayer>,
    pub norm: LayerNorm,
}

impl Decoder {
    pub fn new(c: &ActConfig, device: &Device) -> Self {
        Self {
            layers: (0..c.n_decoder_layers)
                .map(|_| DecoderLayer::new(c, device))
                .collect(),
            norm: LayerNormConfig::new(c.dim_model).init(device),
        }
    }

    /// `x` and `query_pos` may be one wide, then broadcast to the memory's batch.
    pub fn forward(
        &self,
        x: Tensor<3>,
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        let [batch, _, _] = memory.dims();
        match self.layers.first() {
            None => {
                let [_, s, d] = x.dims();
                layer_norm(&self.norm, x.expand([batch, s, d]))
            }
            Some(l0) => {
                let first = l0.self_attention_block(x, query_pos, batch);
                self.forward_from(first, None, memory, query_pos, memory_pos)
            }
        }
    }

    pub fn pack_for_cpu(&mut self) -> Result<(), ModelError> {
        self.layers
            .iter_mut()
            .try_for_each(DecoderLayer::pack_for_cpu)
    }

    /// The forward pass from the first layer's self-attention block output
    /// ([`DecoderLayer::self_attention_block`]) and, when given, its cross-attention's projected
    /// query ([`DecoderLayer::cross_query`]), which depend on the decoder input and the query
    /// positions only. Needs at least one layer.
    pub fn forward_from(
        &self,
        first: (Tensor<3>, Tensor<3>),
        query: Option<Tensor<3>>,
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        let mut x =
            self.layers[0].cross_attention_blocks(first, query, memory, query_pos, memory_pos);
        for l in &self.layers[1..] {
            x = l.forward(x, memory, query_pos, memory_pos);
        }
        layer_norm(&self.norm, x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ActFeatures;
    use crate::testing::{max_err, vals};
    use burn::tensor::{Distribution, TensorData};

    /// `forward_first` is `forward` and then the first rows, in the output and in every
    /// gradient, post-norm and pre-norm, with padded keys: the rows it leaves out reach nothing.
    #[test]
    fn the_first_rows_alone_match_the_whole_encoder() {
        let device = Device::flex().autodiff();
        for pre_norm in [false, true] {
            let mut c = ActConfig::new(ActFeatures {
                state_dim: Some(3),
                env_state_dim: None,
                cameras: vec![],
                action_dim: 2,
            });
            (c.dim_model, c.n_heads, c.dim_feedforward) = (16, 2, 24);
            (c.dropout, c.pre_norm) = (0.0, pre_norm);
            let encoder = Encoder::new(&c, 2, &device);
            let (b, s, d) = (2, 7, 16);
            let x = Tensor::<3>::random([b, s, d], Distribution::Normal(0.0, 1.0), &device)
                .require_grad();
            let pos = Tensor::<3>::random([1, s, d], Distribution::Normal(0.0, 1.0), &device);
            let pad: Vec<bool> = (0..b * s).map(|i| i % s >= s - 1 - i / s).collect();
            let mask = Tensor::<2, Bool>::from_data(TensorData::new(pad, [b, s]), &device);
            // A weighted sum, so every output element's gradient differs.
            let w = Tensor::<3>::random([b, 1, d], Distribution::Normal(0.0, 1.0), &device);
            let run = |out: Tensor<3>| {
                let grads = (out.clone() * w.clone()).sum().backward();
                let last = &encoder.layers[1];
                let g = |t: Tensor<2>| vals(t.grad(&grads).expect("a gradient"));
                (
                    vals(out),
                    vals(x.grad(&grads).expect("a gradient")),
                    [
                        g(last.self_attn.query.weight.val()),
                        g(last.self_attn.key.weight.val()),
                        g(last.self_attn.value.weight.val()),
                        g(last.ff.linear1.weight.val()),
                        g(encoder.layers[0].ff.linear2.weight.val()),
                    ],
                )
            };
            let whole = run(encoder
                .forward(x.clone(), Some(&pos), Some(mask.clone()))
                .narrow(1, 0, 1));
            let first = run(encoder.forward_first(x.clone(), Some(&pos), Some(mask.clone()), 1));
            assert!(
                max_err(&whole.0, &first.0) < 1e-6,
                "pre_norm {pre_norm}: outputs"
            );
            assert!(
                max_err(&whole.1, &first.1) < 1e-5,
                "pre_norm {pre_norm}: dx"
            );
            for (i, (a, b)) in whole.2.iter().zip(&first.2).enumerate() {
                assert!(max_err(a, b) < 1e-5, "pre_norm {pre_norm}: gradient {i}");
            }
        }
    }
}
