//! The ADGenerator (paper §3.1, phase 1): a captioning model from a window of frames
//! and actions to an action description.
//!
//! Frames V_0..V_{T-1} of 7 channels (RGB, depth, and the semantic image as a fixed
//! 3-colour palette) go through a CNN to 512-d features, each concatenated with the
//! one-hot action a_{i+1} taken after it; a transformer encoder runs over the pairs and
//! a transformer decoder produces the words, teacher-forced with CE in training.

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};

use crate::encoder::{VisualEncoder, VisualEncoderConfig, VisualEncoderKind};
use crate::memory::Context;
use crate::nn::{sinusoidal_positions, AttentionConfig, DecoderCache, DecoderLayer, EncoderLayer};
use crate::vocab::BOS;
use crate::{ModelError, Result};

/// Channels of one ADGenerator frame: RGB (3) + depth (1) + semantic palette (3).
pub const FRAME_CHANNELS: i64 = 7;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdGeneratorConfig {
    pub num_actions: i64,
    /// Frame CNN (`use_rgb`/`use_depth` are ignored: all 7 channels are used). Paper:
    /// 128×128 input, 512-d output.
    pub frame: VisualEncoderConfig,
    pub attention: AttentionConfig,
    pub encoder_layers: i64,
    pub decoder_layers: i64,
    /// Frames per window (paper: k + 1 = 20).
    pub max_frames: i64,
    pub vocab_size: i64,
    pub word_dim: i64,
    pub max_len: i64,
}

impl Default for AdGeneratorConfig {
    fn default() -> Self {
        AdGeneratorConfig {
            num_actions: 4,
            frame: VisualEncoderConfig {
                kind: VisualEncoderKind::SaviResnet,
                input_size: 128,
                use_rgb: true,
                use_depth: true,
                out_dim: 512,
                base_channels: 32,
                groups: 8,
            },
            attention: AttentionConfig {
                d_model: 256,
                heads: 8,
                ff_dim: 1024,
                dropout: 0.1,
            },
            encoder_layers: 2,
            decoder_layers: 2,
            max_frames: 20,
            vocab_size: 1000,
            word_dim: 300,
            max_len: 80,
        }
    }
}

impl AdGeneratorConfig {
    pub fn tiny() -> Self {
        let mut c = AdGeneratorConfig::default();
        c.frame.input_size = 32;
        c.frame.out_dim = 32;
        c.frame.base_channels = 8;
        c.frame.groups = 4;
        c.attention = AttentionConfig {
            d_model: 32,
            heads: 4,
            ff_dim: 64,
            dropout: 0.0,
        };
        c.encoder_layers = 1;
        c.decoder_layers = 1;
        c.max_frames = 8;
        c.vocab_size = 64;
        c.word_dim = 16;
        c.max_len = 16;
        c
    }

    pub fn validate(&self) -> Result<()> {
        self.attention.validate("attention")?;
        self.frame.validate("frame", FRAME_CHANNELS)?;
        if self.vocab_size < 5 {
            return Err(ModelError::config(
                "vocab_size",
                self.vocab_size,
                "must be >= 5",
            ));
        }
        if self.max_frames < 1 || self.max_len < 2 || self.decoder_layers < 1 {
            return Err(ModelError::config(
                "max_frames",
                self.max_frames,
                "max_frames >= 1, max_len >= 2, decoder_layers >= 1 are needed",
            ));
        }
        Ok(())
    }
}

/// One window for the ADGenerator, every tensor `[B, T, ...]`.
pub struct FrameWindow<'a> {
    pub rgb: &'a Tensor,
    pub depth: &'a Tensor,
    /// `u8 [B, T, H, W]` category ids.
    pub semantic: &'a Tensor,
    /// `i64 [B, T]`: the action taken after each frame.
    pub actions: &'a Tensor,
    /// `bool [B, T]`.
    pub mask: &'a Tensor,
}

pub struct AdGenerator {
    pub config: AdGeneratorConfig,
    frame_cnn: VisualEncoder,
    palette: Tensor,
    in_proj: nn::Linear,
    encoder: Vec<EncoderLayer>,
    words: nn::Embedding,
    word_proj: nn::Linear,
    decoder: Vec<DecoderLayer>,
    out: nn::Linear,
    frame_pos: Tensor,
    word_pos: Tensor,
}

impl AdGenerator {
    pub fn new(p: &nn::Path, c: &AdGeneratorConfig) -> Result<AdGenerator> {
        c.validate()?;
        let d = c.attention.d_model;
        // A fixed pseudo-random colour per semantic id (not learned).
        let palette = Tensor::from_slice(
            &(0..256u32 * 3)
                .map(|i| ((i.wrapping_mul(2654435761) >> 13) % 255) as f32 / 255.0)
                .collect::<Vec<_>>(),
        )
        .view([256, 3])
        .to_device(p.device());
        Ok(AdGenerator {
            config: c.clone(),
            frame_cnn: VisualEncoder::new(p / "frame_cnn", &c.frame, FRAME_CHANNELS),
            palette,
            in_proj: nn::linear(
                p / "in_proj",
                c.frame.out_dim + c.num_actions,
                d,
                Default::default(),
            ),
            encoder: (0..c.encoder_layers)
                .map(|i| EncoderLayer::new(p / format!("encoder{i}"), &c.attention))
                .collect(),
            words: nn::embedding(p / "words", c.vocab_size, c.word_dim, Default::default()),
            word_proj: nn::linear(p / "word_proj", c.word_dim, d, Default::default()),
            decoder: (0..c.decoder_layers)
                .map(|i| DecoderLayer::new(p / format!("decoder{i}"), &c.attention))
                .collect(),
            out: nn::linear(p / "out", d, c.vocab_size, Default::default()),
            frame_pos: sinusoidal_positions(c.max_frames, d, p.device()),
            word_pos: sinusoidal_positions(c.max_len, d, p.device()),
        })
    }

    /// Encodes a window: the context the decoder attends to.
    pub fn encode(&self, w: &FrameWindow, train: bool) -> Result<Context> {
        let (b, t) = w.mask.size2()?;
        self.check_frames(t)?;
        let f = self
            .frame_features(
                &w.rgb.flatten(0, 1),
                &w.depth.flatten(0, 1),
                &w.semantic.flatten(0, 1),
            )
            .view([b, t, -1]);
        self.encode_features(&f, w.actions, w.mask, train)
    }

    fn check_frames(&self, t: i64) -> Result<()> {
        if t > self.config.max_frames {
            return Err(ModelError::input(
                "frames",
                format!("at most max_frames = {}", self.config.max_frames),
                format!("{t}"),
            ));
        }
        Ok(())
    }

    /// The frame CNN's features `[N, frame.out_dim]` of single frames: `rgb` u8 (or
    /// 0–255 float) `[N, H, W, 3]`, `depth [N, H, W, 1]`, `semantic` u8 `[N, H, W]`. A
    /// frame's features depend on that frame alone (GroupNorm, no batch statistics), so
    /// they can be computed once and reused by every window that holds the frame.
    pub fn frame_features(&self, rgb: &Tensor, depth: &Tensor, semantic: &Tensor) -> Tensor {
        let n = rgb.size()[0];
        let rgb = rgb.to_kind(Kind::Float) / 255.0;
        let depth = depth.to_kind(Kind::Float);
        let sem = self
            .palette
            .index_select(0, &semantic.to_kind(Kind::Int64).flatten(0, -1));
        let sem = sem.view([n, depth.size()[1], depth.size()[2], 3]);
        let frames = Tensor::cat(&[rgb, depth, sem], -1);
        self.frame_cnn.forward(&frames)
    }

    /// [`Self::encode`] from the frames' features `[B, T, frame.out_dim]` (see
    /// [`Self::frame_features`]), the actions `i64 [B, T]` and the mask `bool [B, T]`.
    pub fn encode_features(
        &self,
        f: &Tensor,
        actions: &Tensor,
        mask: &Tensor,
        train: bool,
    ) -> Result<Context> {
        let t = mask.size2()?.1;
        self.check_frames(t)?;
        let a = actions
            .clamp(0, self.config.num_actions - 1)
            .one_hot(self.config.num_actions)
            .to_kind(Kind::Float);
        let x = self.in_proj.forward(&Tensor::cat(&[f, &a], 2))
            + self.frame_pos.narrow(0, 0, t).unsqueeze(0);
        let context = self
            .encoder
            .iter()
            .fold(x, |h, l| l.forward(&h, Some(mask), train));
        Ok(Context {
            query: context.select(1, 0),
            context,
            mask: mask.shallow_clone(),
        })
    }

    /// Teacher-forced logits `[B, L, V]` for target words `[B, L]` (w_1 .. EOS).
    pub fn forward(&self, ctx: &Context, words: &Tensor, train: bool) -> Result<Tensor> {
        let (b, l) = words.size2()?;
        if l < 1 || l > self.config.max_len {
            return Err(ModelError::input(
                "description tokens",
                format!("[B, 1..={}]", self.config.max_len),
                format!("{:?}", words.size()),
            ));
        }
        let bos = Tensor::full([b, 1], BOS, (Kind::Int64, words.device()));
        let inp = Tensor::cat(&[bos, words.narrow(1, 0, l - 1)], 1);
        let x = self.word_proj.forward(&self.words.forward(&inp))
            + self.word_pos.narrow(0, 0, l).unsqueeze(0);
        let h = self.decoder.iter().fold(x, |h, layer| {
            layer.forward(&h, &ctx.context, Some(&ctx.mask), true, train)
        });
        Ok(self.out.forward(&h))
    }

    /// Generates descriptions for encoded windows, one position per word (a key/value
    /// cache per decoder layer; the memory's keys and values computed once), each
    /// window leaving the batch at its EOS.
    pub fn generate(
        &self,
        ctx: &Context,
        strategy: &crate::decoding::DecodeStrategy,
    ) -> Result<Vec<Vec<i64>>> {
        let b = ctx.context.size()[0];
        let mut state = self.start_decoding(ctx);
        crate::decoding::decode_incremental(
            &mut state,
            b,
            ctx.context.device(),
            BOS,
            self.config.max_len,
            strategy,
        )
    }

    /// [`Self::generate`], also giving each window's top-`k` soft targets: at every
    /// position of the sentence produced (its words, then the token that ended it), the
    /// `k` most likely next words and their probabilities under the generator, row-major
    /// `[positions, k]`. They come from the decoding's own logits, which are the
    /// teacher-forced ones of that sentence, so no second pass is run.
    #[allow(clippy::type_complexity)]
    pub fn generate_with_soft_targets(
        &self,
        ctx: &Context,
        strategy: &crate::decoding::DecodeStrategy,
        k: i64,
    ) -> Result<(Vec<Vec<i64>>, Vec<(Vec<f32>, Vec<i64>)>)> {
        let b = ctx.context.size()[0];
        let k = k.clamp(1, self.config.vocab_size);
        let mut soft: Vec<(Vec<f32>, Vec<i64>)> = vec![(Vec::new(), Vec::new()); b as usize];
        let mut state = self.start_decoding(ctx);
        let words = crate::decoding::decode_incremental_observed(
            &mut state,
            b,
            ctx.context.device(),
            BOS,
            self.config.max_len,
            strategy,
            |logits, rows| {
                let (p, ids) = logits.softmax(-1, Kind::Float).topk(k, -1, true, true);
                let p = Vec::<f32>::try_from(p.to_device(tch::Device::Cpu).flatten(0, -1))?;
                let ids = Vec::<i64>::try_from(ids.to_device(tch::Device::Cpu).flatten(0, -1))?;
                let k = k as usize;
                for (j, &r) in rows.iter().enumerate() {
                    soft[r].0.extend_from_slice(&p[j * k..(j + 1) * k]);
                    soft[r].1.extend_from_slice(&ids[j * k..(j + 1) * k]);
                }
                Ok(())
            },
        )?;
        Ok((words, soft))
    }

    /// Teacher-forced logits `[B, L, V]` for `words [B, L]` as [`Self::forward`]
    /// gives them, computed one position at a time through the decoding cache (what
    /// the cached decoding's logits are checked against).
    pub fn forced_logits_cached(&self, ctx: &Context, words: &Tensor) -> Result<Tensor> {
        use crate::decoding::IncrementalDecoder;
        let (b, l) = words.size2()?;
        let mut state = self.start_decoding(ctx);
        let mut last = Tensor::full([b], BOS, (Kind::Int64, words.device()));
        let mut out = Vec::with_capacity(l as usize);
        for pos in 0..l {
            out.push(state.step(&last, pos)?);
            last = words.select(1, pos);
        }
        Ok(Tensor::stack(&out, 1))
    }

    /// The decoder in plain Rust for greedy labelling on the CPU (see
    /// [`crate::native_decoder`]): the same words and soft targets as
    /// [`Self::generate_with_soft_targets`] with greedy decoding, without libtorch's
    /// per-op cost. The weights are copied now.
    pub fn native_decoder(&self) -> Result<crate::native_decoder::NativeDecoder> {
        let _guard = tch::no_grad_guard();
        let words = self.word_proj.forward(&self.words.ws);
        crate::native_decoder::NativeDecoder::new(
            &words,
            &self.word_pos,
            self.decoder
                .iter()
                .map(|l| l.native())
                .collect::<Result<_>>()?,
            crate::native_decoder::Linear::of(&self.out)?,
            self.config.attention.heads as usize,
        )
    }

    /// A decoding state for the encoded windows `ctx`: each decoder layer's cache
    /// with the windows' keys and values, no words yet.
    fn start_decoding(&self, ctx: &Context) -> GeneratorState<'_> {
        GeneratorState {
            model: self,
            caches: self
                .decoder
                .iter()
                .map(|layer| layer.start_cache(&ctx.context, Some(&ctx.mask)))
                .collect(),
        }
    }

    /// The same as [`Self::generate`] by re-running the decoder over the whole prefix
    /// at every word: the reference the cached decoding is tested against.
    pub fn generate_uncached(
        &self,
        ctx: &Context,
        strategy: &crate::decoding::DecodeStrategy,
    ) -> Result<Vec<Vec<i64>>> {
        let b = ctx.context.size()[0];
        crate::decoding::decode(
            b,
            ctx.context.device(),
            self.config.max_len,
            strategy,
            |prefix| {
                let l = prefix.size()[1];
                let words = Tensor::cat(
                    &[
                        prefix.shallow_clone(),
                        Tensor::zeros([b, 1], (Kind::Int64, ctx.context.device())),
                    ],
                    1,
                );
                Ok(self.forward(ctx, &words, false)?.select(1, l))
            },
        )
    }
}

/// The ADGenerator part-way through decoding a batch of windows.
struct GeneratorState<'a> {
    model: &'a AdGenerator,
    caches: Vec<DecoderCache>,
}

impl crate::decoding::IncrementalDecoder for GeneratorState<'_> {
    fn step(&mut self, last: &Tensor, pos: i64) -> Result<Tensor> {
        let m = self.model;
        let x = m.word_proj.forward(&m.words.forward(&last.unsqueeze(1)))
            + m.word_pos.narrow(0, pos, 1).unsqueeze(0);
        let h = m
            .decoder
            .iter()
            .zip(self.caches.iter_mut())
            .fold(x, |h, (layer, cache)| layer.step(&h, cache));
        Ok(m.out.forward(&h).select(1, 0))
    }

    fn keep(&mut self, rows: &Tensor) {
        for c in &mut self.caches {
            c.keep(rows);
        }
    }
}
