//! Phase 1 (paper §3.1): the ADGenerator learns to caption oracle paths — frames and
//! the actions taken after them in, the instruction out — with teacher forcing and
//! cross-entropy. Held-out scenes (the val split) give CE, token accuracy (teacher
//! forced, arg-max against the reference, PAD left out) and corpus BLEU-4 of greedy
//! captions; the checkpoint holds the weights, the config and the vocabulary.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use descrl_model::ad_generator::{AdGenerator, AdGeneratorConfig};
use descrl_model::decoding::DecodeStrategy;
use descrl_model::loss::ce_hard;
use descrl_model::vocab::{Vocab, EOS, PAD};
use descrl_sim::speaker;
use descrl_sim::split::Split;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

use super::bleu::BleuStats;
use super::data::{DataSpec, Dataset};

/// Everything a phase-1 run is made from; saved into the checkpoint's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratorSpec {
    pub model: AdGeneratorConfig,
    /// Training data (train-split scenes).
    pub train: DataSpec,
    /// Held-out data: `val`-split scenes, never seen in training.
    pub val: DataSpec,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Evaluate on the held-out set every this many steps (and at the end).
    pub eval_every: usize,
    pub seed: u64,
    /// Which evaluated weights the checkpoint keeps (absent in checkpoints made before
    /// the choice existed: they kept the last).
    #[serde(default)]
    pub keep: Keep,
}

/// Which of the evaluated weights a phase-1 run writes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Keep {
    /// The weights after the last step.
    #[default]
    Last,
    /// The evaluation with the highest held-out BLEU-4 (the earliest of equals).
    BestBleu,
    /// The evaluation with the lowest held-out CE (the earliest of equals).
    BestCe,
}

impl Keep {
    /// Whether `new` beats `best` by this rule.
    fn better(self, new: &EvalReport, best: &EvalReport) -> bool {
        match self {
            Keep::Last => true,
            Keep::BestBleu => new.val_bleu4 > best.val_bleu4,
            Keep::BestCe => new.val_ce < best.val_ce,
        }
    }
}

impl GeneratorSpec {
    /// The generator shipped for the tiny config: 32-pixel frames, paths of up to 20
    /// states (the paper's k + 1 = 20), instructions of up to 64 tokens.
    pub fn tiny() -> GeneratorSpec {
        let mut model = AdGeneratorConfig::tiny();
        model.vocab_size = speaker::vocab_size() as i64;
        model.max_frames = 20;
        model.max_len = 64;
        model.word_dim = 32;
        model.attention.d_model = 64;
        model.attention.ff_dim = 128;
        model.encoder_layers = 2;
        model.decoder_layers = 2;
        model.frame.out_dim = 64;
        model.frame.base_channels = 8;
        let speaker = speaker::SpeakerConfig {
            min_moves: 2,
            max_moves: 10,
            goal_near_object_prob: 0.8,
        };
        let data = |scenes, samples, seed| DataSpec {
            house: "tiny".into(),
            scenes,
            samples,
            seed,
            resolution: model.frame.input_size as u32,
            speaker: speaker.clone(),
        };
        GeneratorSpec {
            train: data(40, 6000, 1),
            val: data(10, 400, 2),
            model,
            steps: 8000,
            batch_size: 32,
            lr: 1e-3,
            max_grad_norm: 1.0,
            eval_every: 1000,
            seed: 1,
            keep: Keep::BestBleu,
        }
    }

    /// Checks what the model config does not: the data must fit the model.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.model.validate()?;
        for (name, d) in [("train", &self.train), ("val", &self.val)] {
            if d.resolution as i64 != self.model.frame.input_size {
                anyhow::bail!(
                    "{name}.resolution {} must equal model.frame.input_size {}",
                    d.resolution,
                    self.model.frame.input_size
                );
            }
            if d.samples == 0 || d.scenes == 0 {
                anyhow::bail!("{name}.samples and {name}.scenes must be >= 1");
            }
            d.speaker.validate()?;
        }
        if self.model.vocab_size != speaker::vocab_size() as i64 {
            anyhow::bail!(
                "model.vocab_size {} must equal the speaker vocabulary's {}",
                self.model.vocab_size,
                speaker::vocab_size()
            );
        }
        if self.batch_size == 0 || self.steps == 0 {
            anyhow::bail!("steps and batch_size must be >= 1");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            anyhow::bail!("lr must be > 0, got {}", self.lr);
        }
        Ok(())
    }
}

/// The project vocabulary as a model vocabulary (the same ids as the simulator's).
pub fn project_vocab() -> Vocab {
    let words = ["<pad>", "<bos>", "<eos>", "<unk>"]
        .into_iter()
        .chain(speaker::vocabulary().iter().copied())
        .map(str::to_string)
        .collect();
    Vocab::from_words(words).expect("the speaker vocabulary has no duplicates")
}

/// Held-out scores.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    pub step: usize,
    pub train_ce: f64,
    pub val_ce: f64,
    pub val_token_accuracy: f64,
    pub val_bleu4: f64,
    pub val_precisions: [f64; 4],
    pub val_examples: usize,
    pub elapsed_s: f64,
    /// A few greedy captions next to their references.
    pub captions: Vec<Caption>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Caption {
    pub generated: String,
    pub reference: String,
}

/// What `config.json` of a generator checkpoint holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GeneratorCheckpoint {
    pub spec: GeneratorSpec,
    /// The held-out scores of the weights kept (`spec.keep`).
    pub report: EvalReport,
    /// The last evaluation, when the weights kept are from an earlier one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last: Option<EvalReport>,
}

/// Trains, evaluating every `eval_every` steps (each report goes to `on_eval`), and
/// writes the checkpoint of the weights `spec.keep` picks to `out`. Returns their
/// report.
pub fn train(
    spec: &GeneratorSpec,
    device: Device,
    out: &Path,
    mut on_eval: impl FnMut(&EvalReport),
) -> anyhow::Result<EvalReport> {
    spec.validate()?;
    let max_frames = spec.model.max_frames as usize;
    let max_len = spec.model.max_len as usize;
    let train = Dataset::build(&spec.train, Split::Train, max_frames, max_len)?;
    let val = Dataset::build(&spec.val, Split::Val, max_frames, max_len)?;
    if train.is_empty() || val.is_empty() {
        anyhow::bail!(
            "no samples fit max_frames = {max_frames} (train left out {}, val {})",
            train.too_long,
            val.too_long
        );
    }
    tracing::info!(
        train = train.len(),
        val = val.len(),
        too_long = train.too_long + val.too_long,
        cut_to_max_len = train.cut + val.cut,
        "speaker data ready"
    );
    tch::manual_seed(spec.seed as i64);
    let vs = nn::VarStore::new(device);
    let model = AdGenerator::new(&vs.root(), &spec.model)?;
    let mut opt = nn::Adam::default().build(&vs, spec.lr)?;
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(spec.seed);
    let mut order: Vec<usize> = (0..train.len()).collect();
    let mut cursor = order.len();
    let started = Instant::now();
    let mut ce_sum = 0.0;
    let mut ce_n = 0usize;
    // The kept evaluation and, unless it is the final step's, a copy of its weights.
    let mut best: Option<(EvalReport, Option<Weights>)> = None;
    let mut last = None;
    for step in 1..=spec.steps {
        if cursor + spec.batch_size > order.len() {
            order.shuffle(&mut rng);
            cursor = 0;
        }
        let idx = &order[cursor..(cursor + spec.batch_size).min(order.len())];
        cursor += spec.batch_size;
        let batch = train.batch(idx, device)?;
        let ctx = model.encode(&batch.frames.window(), true)?;
        let logits = model.forward(&ctx, &batch.tokens, true)?;
        let all = Tensor::ones([idx.len() as i64], (Kind::Bool, device));
        let loss = ce_hard(&logits, &batch.tokens, &all);
        opt.backward_step_clip_norm(&loss, spec.max_grad_norm);
        let ce = loss.double_value(&[]);
        if !ce.is_finite() {
            anyhow::bail!(
                "training CE became {ce} at step {step}; lower lr (now {})",
                spec.lr
            );
        }
        ce_sum += ce;
        ce_n += 1;
        if step % spec.eval_every == 0 || step == spec.steps {
            let mut report = evaluate(&model, &val, device)?;
            report.step = step;
            report.train_ce = ce_sum / ce_n as f64;
            report.elapsed_s = started.elapsed().as_secs_f64();
            (ce_sum, ce_n) = (0.0, 0);
            on_eval(&report);
            if best
                .as_ref()
                .is_none_or(|(b, _)| spec.keep.better(&report, b))
            {
                // Weights of the final step need no copy: they stay in `vs`.
                let weights = (step < spec.steps).then(|| snapshot(&vs));
                best = Some((report.clone(), weights));
            }
            last = Some(report);
        }
    }
    let last = last.expect("the last step evaluates");
    let (report, weights) = best.expect("the last step evaluates");
    if let Some(w) = &weights {
        restore(&vs, w);
    }
    let kept_last = report.step == last.step;
    descrl_model::checkpoint::save(
        out,
        &vs,
        &GeneratorCheckpoint {
            spec: spec.clone(),
            report: report.clone(),
            last: (!kept_last).then_some(last),
        },
        Some(&project_vocab()),
    )?;
    Ok(report)
}

/// Named copies of a model's variables.
type Weights = Vec<(String, Tensor)>;

/// Copies of every variable, by name.
fn snapshot(vs: &nn::VarStore) -> Weights {
    vs.variables()
        .into_iter()
        .map(|(n, t)| (n, t.detach().copy()))
        .collect()
}

/// Puts a [`snapshot`] back.
fn restore(vs: &nn::VarStore, weights: &[(String, Tensor)]) {
    let vars = vs.variables();
    tch::no_grad(|| {
        for (name, w) in weights {
            if let Some(v) = vars.get(name) {
                let mut v = v.shallow_clone();
                v.copy_(w);
            }
        }
    });
}

/// A trained generator read back from its checkpoint directory.
pub struct LoadedGenerator {
    pub model: AdGenerator,
    pub vs: nn::VarStore,
    pub checkpoint: GeneratorCheckpoint,
    pub vocab: Vocab,
}

/// Reads a checkpoint written by [`train`]; its vocabulary must be the project's.
pub fn load(dir: &Path, device: Device) -> anyhow::Result<LoadedGenerator> {
    let checkpoint: GeneratorCheckpoint = descrl_model::checkpoint::load_config(dir)
        .with_context(|| format!("{} is not an ADGenerator checkpoint", dir.display()))?;
    let vocab = descrl_model::checkpoint::load_vocab(dir)?
        .with_context(|| format!("{}: no vocab.json", dir.display()))?;
    if vocab.words() != project_vocab().words() {
        anyhow::bail!(
            "{}: its vocabulary ({} words) is not this build's speaker vocabulary ({} words); retrain the generator",
            dir.display(),
            vocab.len(),
            project_vocab().len()
        );
    }
    let mut vs = nn::VarStore::new(device);
    let model = AdGenerator::new(&vs.root(), &checkpoint.spec.model)?;
    descrl_model::checkpoint::load_weights(dir, &mut vs)?;
    Ok(LoadedGenerator {
        model,
        vs,
        checkpoint,
        vocab,
    })
}

/// CE, token accuracy and BLEU-4 of `model` on every example of `data`.
pub fn evaluate(model: &AdGenerator, data: &Dataset, device: Device) -> anyhow::Result<EvalReport> {
    let _guard = tch::no_grad_guard();
    let mut bleu = BleuStats::default();
    let (mut nll, mut correct, mut tokens) = (0.0, 0i64, 0i64);
    let mut captions = Vec::new();
    let idx: Vec<usize> = (0..data.len()).collect();
    for chunk in idx.chunks(64) {
        let batch = data.batch(chunk, device)?;
        let ctx = model.encode(&batch.frames.window(), false)?;
        let logits = model.forward(&ctx, &batch.tokens, false)?;
        let counted = batch.tokens.ne(PAD);
        let n = counted.sum(Kind::Int64).int64_value(&[]);
        let all = Tensor::ones([chunk.len() as i64], (Kind::Bool, device));
        nll += ce_hard(&logits, &batch.tokens, &all).double_value(&[]) * n as f64;
        correct += logits
            .argmax(-1, false)
            .eq_tensor(&batch.tokens)
            .logical_and(&counted)
            .sum(Kind::Int64)
            .int64_value(&[]);
        tokens += n;
        let generated = model.generate(&ctx, &DecodeStrategy::Greedy)?;
        for (g, &i) in generated.iter().zip(chunk) {
            let hyp = words(g);
            let reference = words(&data.examples[i].tokens);
            bleu.add(&hyp, &reference);
            if captions.len() < 8 {
                captions.push(Caption {
                    generated: speaker::detokenize(&hyp),
                    reference: data.examples[i].sample.instruction.clone(),
                });
            }
        }
    }
    Ok(EvalReport {
        step: 0,
        train_ce: f64::NAN,
        val_ce: nll / tokens.max(1) as f64,
        val_token_accuracy: correct as f64 / tokens.max(1) as f64,
        val_bleu4: bleu.bleu(),
        val_precisions: [1, 2, 3, 4].map(|n| bleu.precision(n)),
        val_examples: data.len(),
        elapsed_s: 0.0,
        captions,
    })
}

/// The word ids of a token sequence, up to EOS, without PAD.
fn words(ids: &[i64]) -> Vec<i64> {
    ids.iter()
        .copied()
        .take_while(|&t| t != EOS)
        .filter(|&t| t != PAD)
        .collect()
}
