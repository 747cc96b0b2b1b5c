//! Building blocks shared by the networks: attention layers and positional encodings.
//!
//! Written here because tch has no `nn.Transformer`; the layers are pre-norm (layer
//! norm before each sub-layer) and use libtorch's fused scaled-dot-product attention.

pub mod attention;

pub use attention::{
    causal_mask, sinusoidal_positions, AttentionConfig, DecoderCache, DecoderLayer, EncoderLayer,
    MultiHeadAttention,
};
