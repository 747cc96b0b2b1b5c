//! Multi-head attention and pre-norm transformer encoder/decoder layers.
//!
//! Masks are boolean with `true` = may be attended to. A key-padding mask has shape
//! `[B, Lk]`; causal masking is a flag. Every query must see at least one key (the
//! callers keep the current step or the first token valid), else softmax yields NaN.

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};

use crate::{ModelError, Result};

/// Width and depth of a transformer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttentionConfig {
    /// Model width (SMT: 128).
    pub d_model: i64,
    /// Attention heads; must divide `d_model` (SMT: 8).
    pub heads: i64,
    /// Feed-forward width (SMT: 256).
    pub ff_dim: i64,
    /// Dropout in attention and feed-forward while training (0 = off).
    pub dropout: f64,
}

impl AttentionConfig {
    pub fn validate(&self, prefix: &str) -> Result<()> {
        if self.d_model < 1 || self.heads < 1 || self.d_model % self.heads != 0 {
            return Err(ModelError::config(
                &format!("{prefix}.heads"),
                self.heads,
                &format!(
                    "must be >= 1 and divide {prefix}.d_model = {}",
                    self.d_model
                ),
            ));
        }
        if self.ff_dim < 1 {
            return Err(ModelError::config(
                &format!("{prefix}.ff_dim"),
                self.ff_dim,
                "must be >= 1",
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(ModelError::config(
                &format!("{prefix}.dropout"),
                self.dropout,
                "must be in [0, 1)",
            ));
        }
        Ok(())
    }
}

/// `[len, d]` sinusoidal positional encodings (Vaswani et al.).
pub fn sinusoidal_positions(len: i64, d: i64, device: tch::Device) -> Tensor {
    let pos = Tensor::arange(len, (Kind::Float, device)).unsqueeze(1);
    let i = Tensor::arange_start_step(0, d, 2, (Kind::Float, device));
    let freq = (i * (-(10000f64.ln()) / d as f64)).exp();
    let angles = pos * freq.unsqueeze(0);
    let pe = Tensor::zeros([len, d], (Kind::Float, device));
    let half = (d + 1) / 2;
    pe.slice(1, 0, d, 2).copy_(&angles.sin().narrow(1, 0, half));
    pe.slice(1, 1, d, 2)
        .copy_(&angles.cos().narrow(1, 0, d / 2));
    pe
}

/// `[l, l]` boolean lower-triangular mask (`true` = may attend).
pub fn causal_mask(l: i64, device: tch::Device) -> Tensor {
    Tensor::ones([l, l], (Kind::Bool, device)).tril(0)
}

/// Multi-head attention with separate query/key/value projections.
#[derive(Debug)]
pub struct MultiHeadAttention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    o: nn::Linear,
    heads: i64,
    dropout: f64,
}

impl MultiHeadAttention {
    pub fn new(p: nn::Path, c: &AttentionConfig) -> Self {
        let lin = |name: &str| nn::linear(&p / name, c.d_model, c.d_model, Default::default());
        MultiHeadAttention {
            q: lin("q"),
            k: lin("k"),
            v: lin("v"),
            o: lin("o"),
            heads: c.heads,
            dropout: c.dropout,
        }
    }

    /// FLOPs of `lq` queries attending to `lk` keys (one sample, see `crate::flops`):
    /// the four projections and the two attention products.
    pub fn flops(&self, lq: i64, lk: i64) -> f64 {
        use crate::flops::linear;
        let d = self.q.ws.size()[0] as f64;
        let (lq, lk) = (lq as f64, lk as f64);
        (linear(&self.q) + linear(&self.o)) * lq
            + (linear(&self.k) + linear(&self.v)) * lk
            + 2.0 * 2.0 * lq * lk * d
    }

    /// `query [B, Lq, D]` attends to `kv [B, Lk, D]`.
    pub fn forward(
        &self,
        query: &Tensor,
        kv: &Tensor,
        key_mask: Option<&Tensor>,
        causal: bool,
        train: bool,
    ) -> Tensor {
        let (k, v) = self.keys_values(kv);
        let (b, lq, lk) = (query.size()[0], query.size()[1], kv.size()[1]);
        let mut mask: Option<Tensor> = key_mask.map(|m| m.view([b, 1, 1, lk]));
        if causal {
            let c = causal_mask(lq, query.device()).view([1, 1, lq, lk]);
            mask = Some(match mask {
                Some(m) => m.logical_and(&c),
                None => c,
            });
        }
        self.attend(query, &k, &v, mask, train)
    }

    /// The keys and values of `kv [B, L, D]`, split into heads: `[B, H, L, D / H]`
    /// each. What a decoder caches, so a new word costs one position.
    pub fn keys_values(&self, kv: &Tensor) -> (Tensor, Tensor) {
        let (k, v) = (self.k.forward(kv), self.v.forward(kv));
        (self.heads_of(k), self.heads_of(v))
    }

    fn heads_of(&self, t: Tensor) -> Tensor {
        let (b, l, d) = t.size3().unwrap_or((0, 0, 0));
        t.view([b, l, self.heads, d / self.heads]).transpose(1, 2)
    }

    /// `query [B, Lq, D]` attends to keys and values from [`Self::keys_values`];
    /// `mask` broadcasts to `[B, H, Lq, Lk]` (`true` = may attend).
    pub fn attend(
        &self,
        query: &Tensor,
        k: &Tensor,
        v: &Tensor,
        mask: Option<Tensor>,
        train: bool,
    ) -> Tensor {
        let (b, lq, d) = query.size3().unwrap_or((0, 0, 0));
        let q = self.heads_of(self.q.forward(query));
        let p = if train { self.dropout } else { 0.0 };
        let out = Tensor::scaled_dot_product_attention(&q, k, v, mask, p, false, None, false);
        self.o
            .forward(&out.transpose(1, 2).contiguous().view([b, lq, d]))
    }
}

#[derive(Debug)]
struct FeedForward {
    l1: nn::Linear,
    l2: nn::Linear,
}

impl FeedForward {
    fn new(p: nn::Path, c: &AttentionConfig) -> Self {
        FeedForward {
            l1: nn::linear(&p / "l1", c.d_model, c.ff_dim, Default::default()),
            l2: nn::linear(&p / "l2", c.ff_dim, c.d_model, Default::default()),
        }
    }
    fn flops(&self, l: i64) -> f64 {
        (crate::flops::linear(&self.l1) + crate::flops::linear(&self.l2)) * l as f64
    }

    fn forward(&self, x: &Tensor, dropout: f64, train: bool) -> Tensor {
        self.l2
            .forward(&self.l1.forward(x).relu().dropout(dropout, train))
    }
}

/// The layer norms' epsilon (torch's default).
const LAYER_NORM_EPS: f64 = 1e-5;

fn layer_norm(p: nn::Path, d: i64) -> nn::LayerNorm {
    nn::layer_norm(
        p,
        vec![d],
        nn::LayerNormConfig {
            eps: LAYER_NORM_EPS,
            ..Default::default()
        },
    )
}

/// Pre-norm transformer encoder layer: self-attention, then feed-forward.
#[derive(Debug)]
pub struct EncoderLayer {
    norm1: nn::LayerNorm,
    attn: MultiHeadAttention,
    norm2: nn::LayerNorm,
    ff: FeedForward,
    dropout: f64,
}

impl EncoderLayer {
    pub fn new(p: nn::Path, c: &AttentionConfig) -> Self {
        EncoderLayer {
            norm1: layer_norm(&p / "norm1", c.d_model),
            attn: MultiHeadAttention::new(&p / "attn", c),
            norm2: layer_norm(&p / "norm2", c.d_model),
            ff: FeedForward::new(&p / "ff", c),
            dropout: c.dropout,
        }
    }

    /// FLOPs over `len` positions (one sample).
    pub fn flops(&self, len: i64) -> f64 {
        self.attn.flops(len, len) + self.ff.flops(len)
    }

    pub fn forward(&self, x: &Tensor, key_mask: Option<&Tensor>, train: bool) -> Tensor {
        let h = self.norm1.forward(x);
        let x = x + self
            .attn
            .forward(&h, &h, key_mask, false, train)
            .dropout(self.dropout, train);
        let h = self.norm2.forward(&x);
        &x + self
            .ff
            .forward(&h, self.dropout, train)
            .dropout(self.dropout, train)
    }
}

/// Pre-norm transformer decoder layer: (causal) self-attention, cross-attention to a
/// memory, feed-forward.
#[derive(Debug)]
pub struct DecoderLayer {
    norm1: nn::LayerNorm,
    self_attn: MultiHeadAttention,
    norm2: nn::LayerNorm,
    cross_attn: MultiHeadAttention,
    norm3: nn::LayerNorm,
    ff: FeedForward,
    dropout: f64,
}

impl DecoderLayer {
    pub fn new(p: nn::Path, c: &AttentionConfig) -> Self {
        DecoderLayer {
            norm1: layer_norm(&p / "norm1", c.d_model),
            self_attn: MultiHeadAttention::new(&p / "self_attn", c),
            norm2: layer_norm(&p / "norm2", c.d_model),
            cross_attn: MultiHeadAttention::new(&p / "cross_attn", c),
            norm3: layer_norm(&p / "norm3", c.d_model),
            ff: FeedForward::new(&p / "ff", c),
            dropout: c.dropout,
        }
    }

    /// FLOPs of `len` positions attending to a memory of `memory` entries (one
    /// sample; a causal self-attention is counted whole, as it is computed).
    pub fn flops(&self, len: i64, memory: i64) -> f64 {
        self.self_attn.flops(len, len) + self.cross_attn.flops(len, memory) + self.ff.flops(len)
    }

    /// `x [B, L, D]` (causal over L when `causal`) attends to `memory [B, S, D]`.
    pub fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_mask: Option<&Tensor>,
        causal: bool,
        train: bool,
    ) -> Tensor {
        let d = self.dropout;
        let h = self.norm1.forward(x);
        let x = x + self
            .self_attn
            .forward(&h, &h, None, causal, train)
            .dropout(d, train);
        let h = self.norm2.forward(&x);
        let x = &x
            + self
                .cross_attn
                .forward(&h, memory, memory_mask, false, train)
                .dropout(d, train);
        let h = self.norm3.forward(&x);
        &x + self.ff.forward(&h, d, train).dropout(d, train)
    }
}

/// What [`DecoderLayer::step`] keeps between words: the self-attention's keys and
/// values of the words so far, and the cross-attention's of the memory (computed
/// once).
#[derive(Debug)]
pub struct DecoderCache {
    words: Option<(Tensor, Tensor)>,
    memory: (Tensor, Tensor),
    memory_mask: Option<Tensor>,
}

impl DecoderCache {
    /// Keeps the batch rows `rows` (indices into the current rows), in that order:
    /// how finished sequences leave the batch.
    pub fn keep(&mut self, rows: &Tensor) {
        let sel = |(k, v): &(Tensor, Tensor)| (k.index_select(0, rows), v.index_select(0, rows));
        self.words = self.words.as_ref().map(sel);
        self.memory = sel(&self.memory);
        self.memory_mask = self.memory_mask.as_ref().map(|m| m.index_select(0, rows));
    }
}

impl DecoderLayer {
    /// A cache for decoding against `memory [B, S, D]` (`memory_mask [B, S]`).
    pub fn start_cache(&self, memory: &Tensor, memory_mask: Option<&Tensor>) -> DecoderCache {
        let b = memory.size()[0];
        let s = memory.size()[1];
        DecoderCache {
            words: None,
            memory: self.cross_attn.keys_values(memory),
            memory_mask: memory_mask.map(|m| m.view([b, 1, 1, s])),
        }
    }

    /// The next position: `x [B, 1, D]` attends to itself and the positions before it
    /// (from `cache`, which it extends) and to the memory. Equals the last position of
    /// [`Self::forward`] with `causal` over the whole prefix (inference, no dropout).
    pub fn step(&self, x: &Tensor, cache: &mut DecoderCache) -> Tensor {
        let h = self.norm1.forward(x);
        let (k, v) = self.self_attn.keys_values(&h);
        let (k, v) = match cache.words.take() {
            Some((pk, pv)) => (Tensor::cat(&[pk, k], 2), Tensor::cat(&[pv, v], 2)),
            None => (k, v),
        };
        let x = x + self.self_attn.attend(&h, &k, &v, None, false);
        cache.words = Some((k, v));
        let h = self.norm2.forward(&x);
        let (mk, mv) = &cache.memory;
        let mask = cache.memory_mask.as_ref().map(|m| m.shallow_clone());
        let x = &x + self.cross_attn.attend(&h, mk, mv, mask, false);
        let h = self.norm3.forward(&x);
        &x + self.ff.forward(&h, 0.0, false)
    }
}

impl DecoderLayer {
    /// This layer's weights, copied, for [`crate::native_decoder`].
    pub(crate) fn native(&self) -> Result<crate::native_decoder::Layer> {
        use crate::native_decoder::{Layer, Linear, Norm};
        let norm = |n: &nn::LayerNorm| Norm::of(n, LAYER_NORM_EPS);
        let (s, c) = (&self.self_attn, &self.cross_attn);
        Ok(Layer::new(
            norm(&self.norm1)?,
            Linear::of(&s.q)?,
            Linear::of(&s.k)?,
            Linear::of(&s.v)?,
            Linear::of(&s.o)?,
            norm(&self.norm2)?,
            [
                Linear::of(&c.q)?,
                Linear::of(&c.k)?,
                Linear::of(&c.v)?,
                Linear::of(&c.o)?,
            ],
            norm(&self.norm3)?,
            Linear::of(&self.ff.l1)?,
            Linear::of(&self.ff.l2)?,
        ))
    }
}

/// Checks that `t` has `rank` dimensions and the given trailing sizes.
pub(crate) fn check_shape(name: &str, t: &Tensor, expected: &[Option<i64>]) -> Result<()> {
    let size = t.size();
    let ok = size.len() == expected.len()
        && size
            .iter()
            .zip(expected)
            .all(|(s, e)| e.is_none_or(|e| e == *s));
    if ok {
        Ok(())
    } else {
        let exp: Vec<String> = expected
            .iter()
            .map(|e| e.map_or("_".to_string(), |v| v.to_string()))
            .collect();
        Err(ModelError::input(
            name,
            format!("shape [{}]", exp.join(", ")),
            format!("{size:?}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn causal_attention_ignores_the_future() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let c = AttentionConfig {
            d_model: 8,
            heads: 2,
            ff_dim: 16,
            dropout: 0.0,
        };
        let layer = DecoderLayer::new(vs.root() / "d", &c);
        let x = Tensor::randn([1, 5, 8], (Kind::Float, tch::Device::Cpu));
        let mem = Tensor::randn([1, 3, 8], (Kind::Float, tch::Device::Cpu));
        let a = layer.forward(&x, &mem, None, true, false);
        let x2 = x.copy();
        let _ = x2.narrow(1, 4, 1).fill_(7.0);
        let b = layer.forward(&x2, &mem, None, true, false);
        // Positions 0..4 do not see position 4.
        assert!(a
            .narrow(1, 0, 4)
            .allclose(&b.narrow(1, 0, 4), 1e-6, 1e-6, false));
        assert!(!a
            .narrow(1, 4, 1)
            .allclose(&b.narrow(1, 4, 1), 1e-6, 1e-6, false));
    }

    #[test]
    fn positions_are_sin_cos() {
        let pe = sinusoidal_positions(4, 6, tch::Device::Cpu);
        assert_eq!(pe.size(), vec![4, 6]);
        assert!((pe.double_value(&[0, 1]) - 1.0).abs() < 1e-6);
        assert!((pe.double_value(&[1, 0]) - 1f64.sin()).abs() < 1e-6);
    }
}
