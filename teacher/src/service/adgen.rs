//! The `adgen` backend: the phase-1 ADGenerator labels windows in batches — greedy
//! words (or sampled, for `Describe`), and the top-k soft targets of its own next-word
//! distribution at every position of the sentence it produced.

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::time::Instant;

use descrl_model::decoding::DecodeStrategy;
use descrl_model::memory::Context;
use descrl_model::native_decoder::NativeDecoder;
use descrl_model::vocab::{EOS, PAD};
use descrl_proto::v1::{Description, SoftTargets};
use descrl_sim::speaker;
use descrl_transport::tensor;
use tch::{Device, Kind, Tensor};

use super::fifo::FifoMap;
use super::window::{Packed, Window, WindowSpec};
use crate::generator::train::{self, LoadedGenerator};

/// A labeller of batches of windows (the batcher's worker owns one).
pub trait Backend {
    /// What windows it takes.
    fn spec(&self) -> WindowSpec;
    /// Its name in `Description.backend`.
    fn name(&self) -> String;
    /// One description per window (same order), decoded with `strategy`, with
    /// `soft_top_k` soft targets per token when > 0; a window that got none says why.
    /// Err: the whole batch failed.
    fn label(
        &mut self,
        windows: &[&Window],
        strategy: &DecodeStrategy,
        soft_top_k: usize,
    ) -> anyhow::Result<Vec<Result<Description, String>>>;
}

pub struct AdgenBackend {
    generator: LoadedGenerator,
    device: Device,
    /// How words are decoded (what `bench` compares, batch by batch).
    pub decoder: Decoder,
    /// The decoder in plain Rust (CPU only).
    native: Option<NativeDecoder>,
    /// Seconds the last `label` call spent in each stage.
    pub last_stages: Stages,
    frames: FrameCache,
}

/// The ways [`AdgenBackend`] can decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoder {
    /// Greedy words in plain Rust (`descrl_model::native_decoder`), frames from the
    /// cache: what `serve` runs on the CPU. Sampling (and a GPU) fall back to
    /// [`Decoder::Libtorch`].
    Native,
    /// Through libtorch with a key/value cache, frames from the cache (issue 15's first
    /// fast path; what runs on a GPU).
    Libtorch,
    /// The reference the others are timed and tested against: every frame through the
    /// CNN, the decoder re-run over the whole prefix at every word, the soft targets
    /// from a second, teacher-forced pass (what the teacher did before issue 15).
    Reference,
}

/// Where one batch's time went (`bench` reports the medians).
#[derive(Debug, Clone, Copy, Default)]
pub struct Stages {
    /// The window encoder: the frame CNN on the frames not cached, and the transformer
    /// encoder.
    pub encode_s: f64,
    /// The words.
    pub decode_s: f64,
    /// The soft targets (the reference's teacher-forced pass; the fast path gets them
    /// while decoding).
    pub soft_s: f64,
    /// Frames of the batch's windows whose CNN features came from the cache, and those
    /// that went through the CNN.
    pub frames_cached: usize,
    pub frames_computed: usize,
}

/// The frame CNN's features by frame content key, bounded (the oldest go first).
/// Consecutive windows of one env share all frames but one, so with a cache an actor's
/// label costs one frame through the CNN, not `k + 1`.
struct FrameCache {
    features: FifoMap<u128, Box<[f32]>>,
    /// The features of an all-zero frame (what padding positions hold).
    pad: Option<Box<[f32]>>,
}

/// Frames whose features the backend keeps (at 64 features each, 4 MiB).
pub const FRAME_CACHE_ENTRIES: usize = 16_384;

impl AdgenBackend {
    pub fn load(dir: &Path, device: Device) -> anyhow::Result<AdgenBackend> {
        let generator = train::load(dir, device)?;
        let native = match device {
            Device::Cpu => Some(generator.model.native_decoder()?),
            _ => None,
        };
        Ok(AdgenBackend {
            generator,
            device,
            decoder: Decoder::Native,
            native,
            last_stages: Stages::default(),
            frames: FrameCache {
                features: FifoMap::new(FRAME_CACHE_ENTRIES),
                pad: None,
            },
        })
    }

    /// Forgets every cached frame feature.
    pub fn clear_frame_cache(&mut self) {
        self.frames.features.clear();
    }

    /// Encodes `windows` with each distinct frame through the CNN once, and not at all
    /// when its features are cached. Windows without frame keys go the whole way.
    fn encode(&mut self, windows: &[&Window]) -> anyhow::Result<(Context, usize, usize)> {
        let model = &self.generator.model;
        let dev = self.device;
        if self.decoder == Decoder::Reference
            || windows.iter().any(|w| w.frame_keys.len() != w.frames)
        {
            let packed = Packed::new(windows, dev);
            let n = windows.iter().map(|w| w.frames).sum();
            return Ok((model.encode(&packed.window(), false)?, 0, n));
        }
        let b = windows.len();
        let t = windows.iter().map(|w| w.frames).max().unwrap_or(1).max(1);
        let r = windows.first().map_or(1, |w| w.resolution);
        let px = r * r;
        let dim = model.config.frame.out_dim as usize;
        // The distinct frames not cached (and the zero frame, once, if padding is needed).
        let mut todo: Vec<(u128, &Window, usize)> = Vec::new();
        let mut queued = HashSet::new();
        let mut cached = 0;
        for w in windows {
            for (j, &key) in w.frame_keys.iter().enumerate() {
                if self.frames.features.contains_key(&key) {
                    cached += 1;
                } else if queued.insert(key) {
                    todo.push((key, w, j));
                }
            }
        }
        let need_pad = self.frames.pad.is_none() && windows.iter().any(|w| w.frames < t);
        let m = todo.len() + need_pad as usize;
        let mut fresh: HashMap<u128, Box<[f32]>> = HashMap::with_capacity(todo.len());
        if m > 0 {
            let mut rgb = vec![0u8; m * px * 3];
            let mut depth = vec![0f32; m * px];
            let mut sem = vec![0u8; m * px];
            for (i, (_, w, j)) in todo.iter().enumerate() {
                rgb[i * px * 3..(i + 1) * px * 3]
                    .copy_from_slice(&w.rgb[j * px * 3..(j + 1) * px * 3]);
                depth[i * px..(i + 1) * px].copy_from_slice(&w.depth[j * px..(j + 1) * px]);
                sem[i * px..(i + 1) * px].copy_from_slice(&w.semantic[j * px..(j + 1) * px]);
            }
            let (mi, ri) = (m as i64, r as i64);
            let f = model.frame_features(
                &Tensor::from_slice(&rgb)
                    .view([mi, ri, ri, 3])
                    .to_device(dev),
                &Tensor::from_slice(&depth)
                    .view([mi, ri, ri, 1])
                    .to_device(dev),
                &Tensor::from_slice(&sem).view([mi, ri, ri]).to_device(dev),
            );
            let f: Vec<f32> = Vec::try_from(f.to_device(Device::Cpu).flatten(0, -1))?;
            for (i, (key, _, _)) in todo.iter().enumerate() {
                fresh.insert(*key, f[i * dim..(i + 1) * dim].into());
            }
            if need_pad {
                self.frames.pad = Some(f[todo.len() * dim..].into());
            }
        }
        let mut feats = vec![0f32; b * t * dim];
        let mut actions = vec![0i64; b * t];
        let mut mask = vec![false; b * t];
        for (i, w) in windows.iter().enumerate() {
            for j in 0..t {
                let at = (i * t + j) * dim;
                let f = match w.frame_keys.get(j) {
                    Some(key) => fresh.get(key).or_else(|| self.frames.features.get(key)),
                    None => self.frames.pad.as_ref(),
                };
                let f = f.ok_or_else(|| anyhow::anyhow!("frame features missing"))?;
                feats[at..at + dim].copy_from_slice(f);
            }
            actions[i * t..i * t + w.frames].copy_from_slice(&w.actions);
            mask[i * t..i * t + w.frames].copy_from_slice(&w.mask);
        }
        for (key, f) in fresh {
            self.frames.features.put(key, f);
        }
        let (bi, ti) = (b as i64, t as i64);
        let ctx = model.encode_features(
            &Tensor::from_slice(&feats)
                .view([bi, ti, dim as i64])
                .to_device(dev),
            &Tensor::from_slice(&actions).view([bi, ti]).to_device(dev),
            &Tensor::from_slice(&mask).view([bi, ti]).to_device(dev),
            false,
        )?;
        metrics::counter!("descrl_teacher_frame_cache_hits_total").increment(cached as u64);
        metrics::counter!("descrl_teacher_frame_cache_misses_total").increment(todo.len() as u64);
        Ok((ctx, cached, todo.len()))
    }
}

impl Backend for AdgenBackend {
    fn spec(&self) -> WindowSpec {
        let c = &self.generator.checkpoint.spec.model;
        WindowSpec {
            resolution: c.frame.input_size as usize,
            max_frames: c.max_frames as usize,
            num_actions: c.num_actions as usize,
        }
    }

    fn name(&self) -> String {
        "adgenerator".into()
    }

    fn label(
        &mut self,
        windows: &[&Window],
        strategy: &DecodeStrategy,
        soft_top_k: usize,
    ) -> anyhow::Result<Vec<Result<Description, String>>> {
        let _guard = tch::no_grad_guard();
        let b = windows.len();
        let dev = self.device;
        let t0 = Instant::now();
        let (ctx, frames_cached, frames_computed) = self.encode(windows)?;
        let t1 = Instant::now();
        let model = &self.generator.model;
        let k = soft_top_k.min(model.config.vocab_size as usize);
        let native = match (self.decoder, strategy, &self.native) {
            (Decoder::Native, DecodeStrategy::Greedy, Some(n)) => Some(n),
            _ => None,
        };
        let (generated, mut soft) = if let Some(n) = native {
            let (g, s) = n.generate(&ctx, k)?;
            (g, (k > 0).then_some(s))
        } else if self.decoder == Decoder::Reference {
            (model.generate_uncached(&ctx, strategy)?, None)
        } else if k > 0 {
            let (g, s) = model.generate_with_soft_targets(&ctx, strategy, k as i64)?;
            (g, Some(s))
        } else {
            (model.generate(&ctx, strategy)?, None)
        };
        // Each sentence: its words, then EOS (added when decoding hit max_len).
        let sentences: Vec<Vec<i64>> = generated
            .iter()
            .map(|g| {
                let mut s: Vec<i64> = g
                    .iter()
                    .copied()
                    .take_while(|&t| t != EOS && t != PAD)
                    .collect();
                s.truncate(model.config.max_len as usize - 1);
                s.push(EOS);
                s
            })
            .collect();
        let t2 = Instant::now();
        if k > 0 && soft.is_none() {
            // The reference: a teacher-forced pass over the sentences produced.
            let l = sentences.iter().map(Vec::len).max().unwrap_or(1);
            let mut words = vec![PAD; b * l];
            for (i, s) in sentences.iter().enumerate() {
                words[i * l..i * l + s.len()].copy_from_slice(s);
            }
            let words = Tensor::from_slice(&words)
                .view([b as i64, l as i64])
                .to_device(dev);
            let probs = model.forward(&ctx, &words, false)?.softmax(-1, Kind::Float);
            let (p, ids) = probs.topk(k as i64, -1, true, true);
            let p: Vec<f32> = Vec::<f32>::try_from(p.to_device(Device::Cpu).flatten(0, -1))?;
            let ids: Vec<i64> = Vec::<i64>::try_from(ids.to_device(Device::Cpu).flatten(0, -1))?;
            let row = l * k;
            soft = Some(
                (0..b)
                    .map(|i| {
                        (
                            p[i * row..(i + 1) * row].to_vec(),
                            ids[i * row..(i + 1) * row].to_vec(),
                        )
                    })
                    .collect(),
            );
        }
        self.last_stages = Stages {
            encode_s: (t1 - t0).as_secs_f64(),
            decode_s: (t2 - t1).as_secs_f64(),
            soft_s: t2.elapsed().as_secs_f64(),
            frames_cached,
            frames_computed,
        };
        let backend = self.name();
        sentences
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let soft_targets = match &soft {
                    None => None,
                    Some(soft) => {
                        let (p, ids) = &soft[i];
                        let n = s.len();
                        anyhow::ensure!(
                            p.len() >= n * k && ids.len() >= n * k,
                            "soft targets for {} of the sentence's {n} positions",
                            p.len() / k.max(1)
                        );
                        Some(SoftTargets {
                            ids: tensor::from_i64(&[n, k], &ids[..n * k]).ok(),
                            probs: tensor::from_f32(&[n, k], &p[..n * k]).ok(),
                        })
                    }
                };
                Ok(Ok(Description {
                    token_ids: s.clone(),
                    text: speaker::detokenize(s),
                    soft_targets,
                    backend: backend.clone(),
                }))
            })
            .collect()
    }
}
