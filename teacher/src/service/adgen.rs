//! The `adgen` backend: the phase-1 ADGenerator labels windows in batches — greedy
//! words (or sampled, for `Describe`), and the top-k soft targets of its own next-word
//! distribution at every position of the sentence it produced.

use std::path::Path;

use descrl_model::decoding::DecodeStrategy;
use descrl_model::vocab::{EOS, PAD};
use descrl_proto::v1::{Description, SoftTargets};
use descrl_sim::speaker;
use descrl_transport::tensor;
use tch::{Device, Kind, Tensor};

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
    /// Decode by re-running the decoder over the whole prefix at every word (the
    /// reference `bench` times the cached decoding against).
    pub uncached: bool,
}

impl AdgenBackend {
    pub fn load(dir: &Path, device: Device) -> anyhow::Result<AdgenBackend> {
        Ok(AdgenBackend {
            generator: train::load(dir, device)?,
            device,
            uncached: false,
        })
    }
}

impl Backend for AdgenBackend {
    fn spec(&self) -> WindowSpec {
        let c = &self.generator.checkpoint.spec.model;
        WindowSpec {
            resolution: c.frame.input_size as usize,
            max_frames: c.max_frames as usize,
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
        let packed = Packed::new(windows, dev);
        let model = &self.generator.model;
        let ctx = model.encode(&packed.window(), false)?;
        let generated = if self.uncached {
            model.generate_uncached(&ctx, strategy)?
        } else {
            model.generate(&ctx, strategy)?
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
        let soft = if soft_top_k > 0 {
            let l = sentences.iter().map(Vec::len).max().unwrap_or(1);
            let mut words = vec![PAD; b * l];
            for (i, s) in sentences.iter().enumerate() {
                words[i * l..i * l + s.len()].copy_from_slice(s);
            }
            let words = Tensor::from_slice(&words)
                .view([b as i64, l as i64])
                .to_device(dev);
            let probs = model.forward(&ctx, &words, false)?.softmax(-1, Kind::Float);
            let k = soft_top_k.min(model.config.vocab_size as usize) as i64;
            let (p, ids) = probs.topk(k, -1, true, true);
            let p: Vec<f32> = Vec::<f32>::try_from(p.to_device(Device::Cpu).flatten(0, -1))?;
            let ids: Vec<i64> = Vec::<i64>::try_from(ids.to_device(Device::Cpu).flatten(0, -1))?;
            Some((p, ids, l, k as usize))
        } else {
            None
        };
        let backend = self.name();
        Ok(sentences
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let soft_targets = soft.as_ref().map(|(p, ids, l, k)| {
                    let (n, from) = (s.len(), i * l * k);
                    SoftTargets {
                        ids: tensor::from_i64(&[n, *k], &ids[from..from + n * k]).ok(),
                        probs: tensor::from_f32(&[n, *k], &p[from..from + n * k]).ok(),
                    }
                });
                Ok(Description {
                    token_ids: s.clone(),
                    text: speaker::detokenize(s),
                    soft_targets,
                    backend: backend.clone(),
                })
            })
            .collect())
    }
}
