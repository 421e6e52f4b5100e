//! DETR-style transformer layers as LeRobot's ACT builds them: post-norm by default (pre-norm as an
//! option), and the position embedding added to queries and keys only, never to values. burn's
//! own TransformerEncoder/Decoder cannot do that, so the layers are built from its parts.
//! Everything here is batch-first: `[B, S, D]`.

use burn::module::Module;
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, relu};
use burn::tensor::{Bool, Device, Tensor};

use crate::config::{ActConfig, Activation};

fn mha(c: &ActConfig, device: &Device) -> MultiHeadAttention {
    MultiHeadAttentionConfig::new(c.dim_model, c.n_heads)
        .with_dropout(c.dropout)
        .init(device)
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
}

impl FeedForward {
    fn new(c: &ActConfig, device: &Device) -> Self {
        Self {
            linear1: LinearConfig::new(c.dim_model, c.dim_feedforward).init(device),
            linear2: LinearConfig::new(c.dim_feedforward, c.dim_model).init(device),
            dropout: DropoutConfig::new(c.dropout).init(),
            activation: c.feedforward_activation,
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.linear1.forward(x);
        let h = match self.activation {
            Activation::Gelu => gelu(h),
            // Glu is refused by ActConfig::validate.
            Activation::Relu | Activation::Glu => relu(h),
        };
        self.linear2.forward(self.dropout.forward(h))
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
        }
    }

    /// `key_padding_mask`: `[B, S]`, true where a token is padding.
    pub fn forward(
        &self,
        x: Tensor<3>,
        pos: Option<&Tensor<3>>,
        key_padding_mask: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let skip = x.clone();
        let x = if self.pre_norm {
            self.norm1.forward(x)
        } else {
            x
        };
        let qk = with_pos(&x, pos);
        let mut input = MhaInput::new(qk.clone(), qk, x);
        if let Some(m) = key_padding_mask {
            input = input.mask_pad(m);
        }
        let x = skip + self.dropout1.forward(self.self_attn.forward(input).context);
        let (skip, x) = if self.pre_norm {
            (x.clone(), self.norm2.forward(x))
        } else {
            let x = self.norm1.forward(x);
            (x.clone(), x)
        };
        let x = skip + self.dropout2.forward(self.ff.forward(x));
        if self.pre_norm {
            x
        } else {
            self.norm2.forward(x)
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

    pub fn forward(
        &self,
        mut x: Tensor<3>,
        pos: Option<&Tensor<3>>,
        key_padding_mask: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        for l in &self.layers {
            x = l.forward(x, pos, key_padding_mask.clone());
        }
        match &self.norm {
            Some(n) => n.forward(x),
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
        }
    }

    /// The self-attention block: `(skip, x)` for the cross-attention block.
    pub fn self_attention_block(
        &self,
        x: Tensor<3>,
        query_pos: &Tensor<3>,
    ) -> (Tensor<3>, Tensor<3>) {
        let skip = x.clone();
        let x = if self.pre_norm {
            self.norm1.forward(x)
        } else {
            x
        };
        let qk = with_pos(&x, Some(query_pos));
        let x = skip
            + self.dropout1.forward(
                self.self_attn
                    .forward(MhaInput::new(qk.clone(), qk, x))
                    .context,
            );
        if self.pre_norm {
            (x.clone(), self.norm2.forward(x))
        } else {
            let x = self.norm1.forward(x);
            (x.clone(), x)
        }
    }

    /// Cross-attention over the memory and the feed-forward block, from the self-attention
    /// block's `(skip, x)`.
    pub fn cross_attention_blocks(
        &self,
        (skip, x): (Tensor<3>, Tensor<3>),
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        let q = with_pos(&x, Some(query_pos));
        let k = with_pos(memory, Some(memory_pos));
        let x = skip
            + self.dropout2.forward(
                self.multihead_attn
                    .forward(MhaInput::new(q, k, memory.clone()))
                    .context,
            );
        let (skip, x) = if self.pre_norm {
            (x.clone(), self.norm3.forward(x))
        } else {
            let x = self.norm2.forward(x);
            (x.clone(), x)
        };
        let x = skip + self.dropout3.forward(self.ff.forward(x));
        if self.pre_norm {
            x
        } else {
            self.norm3.forward(x)
        }
    }

    pub fn forward(
        &self,
        x: Tensor<3>,
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        let sa = self.self_attention_block(x, query_pos);
        self.cross_attention_blocks(sa, memory, query_pos, memory_pos)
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

    pub fn forward(
        &self,
        x: Tensor<3>,
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        match self.layers.first() {
            None => self.norm.forward(x),
            Some(l0) => {
                let first = l0.self_attention_block(x, query_pos);
                self.forward_from(first, memory, query_pos, memory_pos)
            }
        }
    }

    /// The forward pass from the first layer's self-attention block output
    /// ([`DecoderLayer::self_attention_block`]), which depends on the decoder input and the query
    /// positions only. Needs at least one layer.
    pub fn forward_from(
        &self,
        first: (Tensor<3>, Tensor<3>),
        memory: &Tensor<3>,
        query_pos: &Tensor<3>,
        memory_pos: &Tensor<3>,
    ) -> Tensor<3> {
        let mut x = self.layers[0].cross_attention_blocks(first, memory, query_pos, memory_pos);
        for l in &self.layers[1..] {
            x = l.forward(x, memory, query_pos, memory_pos);
        }
        self.norm.forward(x)
    }
}
