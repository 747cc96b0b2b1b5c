//! The instruction encoder (VLN): the `instruction` field's word ids (BOS … EOS,
//! PAD-padded, the speaker's vocabulary) to one state per word that the policy attends
//! to, and how the policy attends to them.
//!
//! - `encoder = "lstm"`: R2R's Seq2Seq encoder (Anderson et al. 2018): word embeddings
//!   through an LSTM, one output per word.
//! - `encoder = "transformer"`: word embeddings projected to the model width, sinusoidal
//!   positions, pre-norm transformer encoder layers over the words (padding masked).
//!
//! and `fusion`:
//! - `"soft_dot"`: Seq2Seq's attention: the memory's state `h` attends to the words
//!   (α = softmax(e·W h)), and `tanh(W_c [Σ α e; h])` replaces it as the query the heads
//!   read.
//! - `"cross_attention"`: the words join the memory's context, so the decoder stack's
//!   query (the current step, after the SMT's history) cross-attends to the history
//!   and the instruction together: a cross-modal transformer agent.
//!
//! Either way the ADPredictor, which cross-attends to the same context, sees them too.
//! Instructions longer than `max_words` are cut there (the rows cut are counted; see
//! [`instructions_cut`]).

use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, nn::RNN, Kind, Tensor};

use crate::nn::attention::sinusoidal_positions;
use crate::nn::{AttentionConfig, EncoderLayer};
use crate::{ModelError, Result};

/// Which instruction encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum InstructionEncoderKind {
    #[default]
    Lstm,
    Transformer,
}

/// How the policy reads the encoded words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum InstructionFusion {
    #[default]
    SoftDot,
    CrossAttention,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InstructionConfig {
    /// Read the `instruction` field (VLN).
    pub enabled: bool,
    pub encoder: InstructionEncoderKind,
    pub fusion: InstructionFusion,
    /// Word ids (the speaker's vocabulary: `descrl_sim::speaker::vocab_size()`).
    pub vocab_size: i64,
    /// Word embedding width.
    pub word_dim: i64,
    /// The encoder's limit: words past it are cut (and counted).
    pub max_words: i64,
    /// LSTM layers, or transformer encoder layers.
    pub layers: i64,
}

impl Default for InstructionConfig {
    fn default() -> Self {
        InstructionConfig {
            enabled: false,
            encoder: InstructionEncoderKind::Lstm,
            fusion: InstructionFusion::SoftDot,
            vocab_size: descrl_sim::speaker::vocab_size() as i64,
            word_dim: 32,
            max_words: 80,
            layers: 1,
        }
    }
}

impl InstructionConfig {
    pub fn validate(&self) -> Result<()> {
        if self.vocab_size < 4 {
            return Err(ModelError::config(
                "instruction.vocab_size",
                self.vocab_size,
                "must be >= 4 (PAD, BOS, EOS, UNK and the words)",
            ));
        }
        for (name, v, max) in [
            ("instruction.word_dim", self.word_dim, 4096),
            ("instruction.max_words", self.max_words, 1024),
            ("instruction.layers", self.layers, 8),
        ] {
            if !(1..=max).contains(&v) {
                return Err(ModelError::config(
                    name,
                    v,
                    &format!("must be in 1..={max}"),
                ));
            }
        }
        Ok(())
    }
}

/// Rows whose instruction was longer than the encoder's `max_words` and was cut, over
/// every encoder of this process (the actor and the learner export it as
/// `descrl_instructions_cut_total`).
pub fn instructions_cut() -> u64 {
    CUT.load(Ordering::Relaxed)
}

static CUT: AtomicU64 = AtomicU64::new(0);
static WARNED: std::sync::Once = std::sync::Once::new();

/// The encoded instruction of each sample.
#[derive(Debug)]
pub struct Words {
    /// `[N, W, D]`.
    pub states: Tensor,
    /// `[N, W]` bool, true = a word (BOS … EOS); the first position is always true.
    pub mask: Tensor,
}

impl Words {
    /// The rows `idx` (i64) of both.
    pub fn index_select(&self, idx: &Tensor) -> Words {
        Words {
            states: self.states.index_select(0, idx),
            mask: self.mask.index_select(0, idx),
        }
    }
}

#[derive(Debug)]
enum Encoder {
    Lstm(nn::LSTM),
    Transformer {
        proj: nn::Linear,
        layers: Vec<EncoderLayer>,
        norm: nn::LayerNorm,
    },
}

/// Word ids `[N, W]` → [`Words`] of width `d_model`.
#[derive(Debug)]
pub struct InstructionEncoder {
    pub config: InstructionConfig,
    emb: nn::Embedding,
    encoder: Encoder,
    d_model: i64,
}

impl InstructionEncoder {
    pub fn new(p: nn::Path, c: &InstructionConfig, attention: &AttentionConfig) -> Self {
        let d = attention.d_model;
        let emb = nn::embedding(&p / "emb", c.vocab_size, c.word_dim, Default::default());
        let encoder = match c.encoder {
            InstructionEncoderKind::Lstm => Encoder::Lstm(nn::lstm(
                &p / "lstm",
                c.word_dim,
                d,
                nn::RNNConfig {
                    num_layers: c.layers,
                    batch_first: true,
                    ..Default::default()
                },
            )),
            InstructionEncoderKind::Transformer => Encoder::Transformer {
                proj: nn::linear(&p / "proj", c.word_dim, d, Default::default()),
                layers: (0..c.layers)
                    .map(|i| EncoderLayer::new(&p / format!("layer{i}"), attention))
                    .collect(),
                norm: nn::layer_norm(&p / "norm", vec![d], Default::default()),
            },
        };
        InstructionEncoder {
            config: c.clone(),
            emb,
            encoder,
            d_model: d,
        }
    }

    /// FLOPs of encoding `words` words (one sample).
    pub fn flops(&self, words: i64) -> f64 {
        let (w, d, e) = (
            words as f64,
            self.d_model as f64,
            self.config.word_dim as f64,
        );
        match &self.encoder {
            Encoder::Lstm(_) => {
                (0..self.config.layers)
                    .map(|i| {
                        let input = if i == 0 { e } else { d };
                        2.0 * 4.0 * (input * d + d * d)
                    })
                    .sum::<f64>()
                    * w
            }
            Encoder::Transformer { layers, .. } => {
                2.0 * e * d * w + layers.iter().map(|l| l.flops(words)).sum::<f64>()
            }
        }
    }

    /// Encodes `ids [N, W]` (any integer kind; out-of-vocabulary ids read as UNK). Only
    /// the first `max_words` positions are read, and only as many as the longest
    /// instruction of the batch needs; a row with a word past `max_words` is cut
    /// there, counted, and warned about once per process.
    pub fn forward(&self, ids: &Tensor, train: bool) -> Result<Words> {
        if ids.dim() != 2 {
            return Err(ModelError::input(
                "instruction",
                "[N, W] word ids",
                format!("{:?}", ids.size()),
            ));
        }
        let ids = ids.to_kind(Kind::Int64);
        let (n, w) = (ids.size()[0], ids.size()[1]);
        let limit = w.min(self.config.max_words);
        let valid_all = ids.ne(crate::vocab::PAD);
        if w > limit {
            let cut = valid_all
                .narrow(1, limit, w - limit)
                .any_dim(1, false)
                .sum(Kind::Int64)
                .int64_value(&[]);
            if cut > 0 {
                CUT.fetch_add(cut as u64, Ordering::Relaxed);
                WARNED.call_once(|| {
                    tracing::warn!(
                        max_words = self.config.max_words,
                        "an instruction longer than the encoder's instruction.max_words was cut \
                         there (counted in descrl_instructions_cut_total; raise max_words to read it whole)"
                    );
                });
            }
        }
        // Positions up to the longest instruction of the batch (PAD after it changes
        // nothing: the LSTM is unidirectional and the transformer masks it).
        let len = if n == 0 {
            1
        } else {
            let last = valid_all
                .narrow(1, 0, limit)
                .to_kind(Kind::Int64)
                .cumsum(1, Kind::Int64)
                .argmax(1, false)
                .max()
                .int64_value(&[]);
            (last + 1).clamp(1, limit)
        };
        let ids = ids.narrow(1, 0, len);
        let ids = ids.where_self(
            &ids.ge(0).logical_and(&ids.lt(self.config.vocab_size)),
            &Tensor::full_like(&ids, crate::vocab::UNK),
        );
        // An env's instruction is the same at every step of its episode: encode each
        // distinct one once and hand its states to every row that has it.
        let (distinct, rows, _) = ids.unique_dim(0, false, true, false);
        let u = distinct.size()[0];
        // An all-PAD row (no instruction) still attends to its first position.
        let distinct_mask = Tensor::cat(
            &[
                Tensor::ones([u, 1], (Kind::Bool, ids.device())),
                distinct.ne(crate::vocab::PAD).narrow(1, 1, len - 1),
            ],
            1,
        );
        let x = self.emb.forward(&distinct);
        let states = match &self.encoder {
            Encoder::Lstm(lstm) => lstm.seq(&x).0,
            Encoder::Transformer { proj, layers, norm } => {
                let mut h = proj.forward(&x)
                    + sinusoidal_positions(len, self.d_model, x.device()).unsqueeze(0);
                for l in layers {
                    h = l.forward(&h, Some(&distinct_mask), train);
                }
                norm.forward(&h)
            }
        };
        Ok(Words {
            states: states.index_select(0, &rows),
            mask: distinct_mask.index_select(0, &rows),
        })
    }
}

/// Seq2Seq's soft-dot attention (Luong et al.): `h [N, D]` attends to the words and
/// `tanh(W_c [context; h])` comes out.
#[derive(Debug)]
pub struct SoftDotAttention {
    query: nn::Linear,
    out: nn::Linear,
}

impl SoftDotAttention {
    pub fn new(p: nn::Path, d: i64) -> Self {
        let no_bias = nn::LinearConfig {
            bias: false,
            ..Default::default()
        };
        SoftDotAttention {
            query: nn::linear(&p / "query", d, d, no_bias),
            out: nn::linear(&p / "out", 2 * d, d, no_bias),
        }
    }

    /// FLOPs for one sample over `words` words.
    pub fn flops(&self, words: i64) -> f64 {
        let d = self.query.ws.size()[0] as f64;
        2.0 * d * d + 2.0 * 2.0 * words as f64 * d + 2.0 * 2.0 * d * d
    }

    pub fn forward(&self, h: &Tensor, words: &Words) -> Tensor {
        let q = self.query.forward(h).unsqueeze(2);
        let scores = words.states.bmm(&q).squeeze_dim(2);
        let scores = scores.masked_fill(&words.mask.logical_not(), f64::NEG_INFINITY);
        let alpha = scores.softmax(1, Kind::Float).unsqueeze(1);
        let ctx = alpha.bmm(&words.states).squeeze_dim(1);
        self.out
            .forward(&Tensor::cat(&[ctx, h.shallow_clone()], 1))
            .tanh()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both encoders: every test runs on each.
    const KINDS: [InstructionEncoderKind; 2] = [
        InstructionEncoderKind::Lstm,
        InstructionEncoderKind::Transformer,
    ];

    fn encoder(kind: InstructionEncoderKind, max_words: i64) -> (nn::VarStore, InstructionEncoder) {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let c = InstructionConfig {
            enabled: true,
            encoder: kind,
            max_words,
            ..InstructionConfig::default()
        };
        let a = AttentionConfig {
            d_model: 16,
            heads: 2,
            ff_dim: 32,
            dropout: 0.0,
        };
        let e = InstructionEncoder::new(vs.root() / "instruction", &c, &a);
        (vs, e)
    }

    /// `BOS w… EOS` of `len` words, PAD-padded to `width`.
    fn ids(lens: &[i64], width: i64) -> Tensor {
        let rows: Vec<Tensor> = lens
            .iter()
            .map(|&n| {
                let mut v = vec![crate::vocab::PAD; width as usize];
                v[0] = 1;
                for (i, x) in v.iter_mut().enumerate().take(n as usize + 1).skip(1) {
                    *x = 4 + i as i64;
                }
                v[n as usize + 1] = 2;
                Tensor::from_slice(&v)
            })
            .collect();
        Tensor::stack(&rows, 0)
    }

    #[test]
    fn an_instruction_past_the_limit_is_cut_and_counted_not_a_crash() {
        let _torch = crate::fixtures::torch_lock();
        for kind in KINDS {
            let (_vs, e) = encoder(kind, 8);
            let before = instructions_cut();
            // Three rows: 3 words (fits), 12 and 20 words (past the 8-word limit).
            let w = e.forward(&ids(&[3, 12, 20], 32), false).unwrap();
            assert_eq!(
                w.states.size(),
                [3, 8, 16],
                "{kind:?}: read up to the limit"
            );
            assert!(
                instructions_cut() >= before + 2,
                "{kind:?}: the two long rows counted"
            );
            assert!(bool::try_from(w.states.isfinite().all()).unwrap());
            // Short batches read only as far as their longest instruction.
            let w = e.forward(&ids(&[2, 3], 32), false).unwrap();
            assert_eq!(w.states.size(), [2, 5, 16]);
            let mask: Vec<bool> = Vec::try_from(w.mask.get(0)).unwrap();
            assert_eq!(mask, [true, true, true, true, false]);
        }
    }

    #[test]
    fn each_distinct_instruction_is_encoded_once_with_the_same_states() {
        let _torch = crate::fixtures::torch_lock();
        for kind in KINDS {
            let (_vs, e) = encoder(kind, 64);
            // Rows 0, 2 and 3 share an instruction: their states are row 0's alone.
            let batch = e.forward(&ids(&[6, 3, 6, 6], 16), false).unwrap();
            let alone = e.forward(&ids(&[6], 16), false).unwrap();
            for r in [0, 2, 3] {
                let diff = (batch.states.get(r) - alone.states.get(0))
                    .abs()
                    .max()
                    .double_value(&[]);
                assert!(diff < 1e-5, "{kind:?}: row {r} differs by {diff}");
            }
            let short = e.forward(&ids(&[3], 16), false).unwrap();
            let diff = (batch.states.get(1).narrow(0, 0, 5) - short.states.get(0))
                .abs()
                .max()
                .double_value(&[]);
            assert!(diff < 1e-5, "{kind:?}: the short row differs by {diff}");
            let mask: Vec<bool> = Vec::try_from(batch.mask.get(1)).unwrap();
            assert_eq!(mask, [true, true, true, true, true, false, false, false]);
        }
    }

    #[test]
    fn padding_and_bad_ids_change_nothing_and_crash_nothing() {
        let _torch = crate::fixtures::torch_lock();
        for kind in KINDS {
            let (_vs, e) = encoder(kind, 64);
            let narrow = e.forward(&ids(&[5], 8), false).unwrap();
            let wide = e.forward(&ids(&[5, 20], 40), false).unwrap();
            let diff = (narrow.states.get(0) - wide.states.get(0).narrow(0, 0, 7))
                .abs()
                .max()
                .double_value(&[]);
            assert!(diff < 1e-5, "{kind:?}: more PAD moved the states by {diff}");
            // Out-of-vocabulary and negative ids read as UNK; an all-PAD row still
            // has one position to attend to.
            let bad = Tensor::from_slice(&[1i64, 99_999, -5, 2, 0, 0]).view([1, 6]);
            let w = e.forward(&bad, false).unwrap();
            assert!(bool::try_from(w.states.isfinite().all()).unwrap());
            let empty = Tensor::zeros([2, 6], (Kind::Int64, tch::Device::Cpu));
            let w = e.forward(&empty, false).unwrap();
            assert_eq!(w.mask.size(), [2, 1]);
            let att = SoftDotAttention::new(_vs.root() / "att", 16);
            let h = Tensor::randn([2, 16], (Kind::Float, tch::Device::Cpu));
            assert!(bool::try_from(att.forward(&h, &w).isfinite().all()).unwrap());
        }
    }
}
