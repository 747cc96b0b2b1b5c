//! The ADPredictor (paper §3.2): a transformer decoder over word tokens that predicts
//! the action description D_t, sharing the memory encoder and the N_SD shared decoder
//! layers with the policy.
//!
//! Its first token ŵ_0 is a projection of the goal descriptor's belief (L̂, Ĉ) — or a
//! learned start vector when there is no goal descriptor — so the description is
//! predicted with the goal in view. It is always teacher-forced in training; see
//! `crate::loss` for L_CE and `crate::decoding` for generation.

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Tensor};

use crate::decoder_stack::{DecoderStack, StackCache, Task};
use crate::decoding::IncrementalDecoder;
use crate::memory::Context;
use crate::nn::sinusoidal_positions;
use crate::{ModelError, Result};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdPredictorConfig {
    pub enabled: bool,
    /// Words in the vocabulary (must equal the saved vocabulary's size).
    pub vocab_size: i64,
    /// Word-vector width (GloVe: 300), projected to the model width.
    pub word_dim: i64,
    /// Longest description, EOS included.
    pub max_len: i64,
}

impl AdPredictorConfig {
    pub fn validate(&self) -> Result<()> {
        if self.vocab_size < 5 {
            return Err(ModelError::config(
                "ad_predictor.vocab_size",
                self.vocab_size,
                "must be >= 5 (4 special tokens and a word)",
            ));
        }
        if self.word_dim < 1 || self.max_len < 2 {
            return Err(ModelError::config(
                "ad_predictor.max_len",
                self.max_len,
                "must be >= 2, and word_dim >= 1",
            ));
        }
        Ok(())
    }
}

#[derive(Debug)]
pub struct AdPredictor {
    words: nn::Embedding,
    word_proj: nn::Linear,
    goal_proj: Option<nn::Linear>,
    start: Option<Tensor>,
    out: nn::Linear,
    positions: Tensor,
    pub max_len: i64,
}

impl AdPredictor {
    /// `goal_dim` = 2 + categories when a goal descriptor feeds the first token, else 0.
    pub fn new(p: nn::Path, c: &AdPredictorConfig, d_model: i64, goal_dim: i64) -> Self {
        let words = nn::embedding(&p / "words", c.vocab_size, c.word_dim, Default::default());
        AdPredictor {
            words,
            word_proj: nn::linear(&p / "word_proj", c.word_dim, d_model, Default::default()),
            goal_proj: (goal_dim > 0)
                .then(|| nn::linear(&p / "goal_proj", goal_dim, d_model, Default::default())),
            start: (goal_dim == 0).then(|| {
                p.var(
                    "start",
                    &[d_model],
                    nn::Init::Randn {
                        mean: 0.0,
                        stdev: 0.02,
                    },
                )
            }),
            // Small output weights: L_CE starts near ln V instead of tens of nats,
            // so λ·CE does not swamp PPO's first updates.
            out: nn::linear(
                &p / "out",
                d_model,
                c.vocab_size,
                nn::LinearConfig {
                    ws_init: nn::Init::Randn {
                        mean: 0.0,
                        stdev: 0.01,
                    },
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                },
            ),
            positions: sinusoidal_positions(c.max_len, d_model, p.device()),
            max_len: c.max_len,
        }
    }

    /// Overwrites the word vectors (e.g. from GloVe: `Vocab::glove_vectors`).
    pub fn set_word_vectors(&mut self, m: &Tensor) -> Result<()> {
        let ws = self.words.ws.size();
        if m.size() != ws {
            return Err(ModelError::input(
                "word vectors",
                format!("{ws:?}"),
                format!("{:?}", m.size()),
            ));
        }
        tch::no_grad(|| self.words.ws.copy_(&m.to_device(self.words.ws.device())));
        Ok(())
    }

    /// ŵ_0 `[B, D]`: from the belief `v_lc = (L̂, Ĉ) [B, 2 + C]`, or the start vector.
    pub fn first_token(&self, v_lc: Option<&Tensor>, batch: i64) -> Result<Tensor> {
        match (&self.goal_proj, v_lc, &self.start) {
            (Some(g), Some(v), _) => Ok(g.forward(v)),
            (None, _, Some(s)) => Ok(s.unsqueeze(0).expand([batch, -1], false)),
            _ => Err(ModelError::input(
                "goal belief",
                "(L̂, Ĉ) from the goal descriptor",
                "none",
            )),
        }
    }

    /// Teacher-forced logits `[B, L, V]`: position l predicts word l+1 of `words [B, L]`
    /// given ŵ_0 and words 0..l (`words` is the target: w_1 .. EOS, PAD-padded).
    pub fn forward(
        &self,
        stack: &DecoderStack,
        first: &Tensor,
        words: &Tensor,
        ctx: &Context,
        train: bool,
    ) -> Result<Tensor> {
        let l = words.size().get(1).copied().unwrap_or(0);
        if l < 1 || l > self.max_len {
            return Err(ModelError::input(
                "description tokens",
                format!("[B, 1..={}]", self.max_len),
                format!("{:?}", words.size()),
            ));
        }
        let prev = self
            .word_proj
            .forward(&self.words.forward(&words.narrow(1, 0, l - 1)));
        let x = Tensor::cat(&[first.unsqueeze(1), prev], 1)
            + self.positions.narrow(0, 0, l).unsqueeze(0);
        let h = stack.forward(Task::Ad, &x, &ctx.context, &ctx.mask, train);
        Ok(self.out.forward(&h))
    }

    /// FLOPs of one teacher-forced pass of `len` positions over a memory of `memory`
    /// entries (one sample): the word projection, `stack`'s ADPredictor layers and the
    /// vocabulary projection at every position.
    pub fn flops(&self, stack: &DecoderStack, len: i64, memory: i64) -> f64 {
        use crate::flops::linear;
        let first = self.goal_proj.as_ref().map_or(0.0, linear);
        first
            + (linear(&self.word_proj) + linear(&self.out)) * len as f64
            + stack.flops(Task::Ad, len, memory)
    }

    /// A word-by-word decoder of descriptions (a key/value cache per layer) for the
    /// first tokens `first [B, D]` against `ctx`; see [`crate::decoding::decode_incremental`].
    pub fn start_decoding<'a>(
        &'a self,
        stack: &'a DecoderStack,
        first: &Tensor,
        ctx: &Context,
    ) -> PredictorState<'a> {
        PredictorState {
            adp: self,
            stack,
            first: first.shallow_clone(),
            cache: stack.start_cache(Task::Ad, &ctx.context, &ctx.mask),
        }
    }

    /// Next-word logits `[B, V]` after the generated prefix `prefix [B, l]` (l may be 0).
    pub fn next_logits(
        &self,
        stack: &DecoderStack,
        first: &Tensor,
        prefix: &Tensor,
        ctx: &Context,
    ) -> Result<Tensor> {
        let b = first.size()[0];
        let l = prefix.size().get(1).copied().unwrap_or(0);
        let dummy = Tensor::zeros([b, 1], (tch::Kind::Int64, first.device()));
        let words = Tensor::cat(&[prefix.shallow_clone(), dummy], 1);
        let logits = self.forward(stack, first, &words, ctx, false)?;
        Ok(logits.select(1, l))
    }
}

/// [`AdPredictor::start_decoding`]'s state: the rows still decoding, their first
/// tokens and the stack's caches.
#[derive(Debug)]
pub struct PredictorState<'a> {
    adp: &'a AdPredictor,
    stack: &'a DecoderStack,
    first: Tensor,
    cache: StackCache,
}

impl IncrementalDecoder for PredictorState<'_> {
    /// Position 0 is ŵ_0 (the first token's vector; `last` is not read), later ones
    /// the word fed back.
    fn step(&mut self, last: &Tensor, pos: i64) -> Result<Tensor> {
        if pos >= self.adp.max_len {
            return Err(ModelError::input(
                "description position",
                format!("< {}", self.adp.max_len),
                pos.to_string(),
            ));
        }
        let x = if pos == 0 {
            self.first.shallow_clone()
        } else {
            self.adp.word_proj.forward(&self.adp.words.forward(last))
        };
        let x = (x + self.adp.positions.get(pos)).unsqueeze(1);
        let h = self.stack.step(&x, &mut self.cache);
        Ok(self.adp.out.forward(&h).squeeze_dim(1))
    }

    fn keep(&mut self, rows: &Tensor) {
        self.first = self.first.index_select(0, rows);
        self.cache.keep(rows);
    }
}
