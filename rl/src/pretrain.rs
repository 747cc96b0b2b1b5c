//! Step 1 of phase 2 (PT, paper §3.3): the observation encoder, the shared
//! transformer and the ADPredictor learn to predict the ADGenerator's descriptions
//! from the agent's own observations, with no RL. Step 2 (PPO + λ·CE) then starts
//! from these weights (`run.init_from`).
//!
//! Trained on a dataset from `descrl-teacher build-dataset` ([`crate::pretrain_set`]),
//! evaluated on a held-out one (other scenes) by teacher-forced CE and token accuracy
//! (argmax = the ADGenerator's word, PAD positions excluded, EOS included).
//!
//! Not here: the RL heads (no gradient reaches them), the dataset's making.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use descrl_model::obs::ObsTensors;
use descrl_model::vocab::PAD;
use descrl_sim::obs::Buffer;
use descrl_sim::rng::SimRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::adam::{clip_grad_norm, zero_grad, Adam};
use crate::agent::Agent;
use crate::config::RunConfig;
use crate::pretrain_set::{BuildSpec, Dataset};

/// How step 1 trains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainOptions {
    /// Optimiser steps.
    pub steps: usize,
    /// Samples per step.
    pub batch_size: usize,
    pub lr: f64,
    /// Global grad-norm clip.
    pub max_grad_norm: f64,
    /// Held-out evaluation every this many steps (and at 0 and the end).
    pub eval_every: usize,
    /// Distil from the stored top-k soft targets when the dataset has them.
    pub soft: bool,
    pub seed: u64,
}

impl Default for PretrainOptions {
    fn default() -> Self {
        PretrainOptions {
            steps: 2000,
            batch_size: 64,
            lr: 5e-4,
            max_grad_norm: 1.0,
            eval_every: 250,
            soft: true,
            seed: 1,
        }
    }
}

/// One held-out evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    pub step: usize,
    pub elapsed_s: f64,
    /// Mean training CE since the last point (NaN at step 0).
    pub train_ce: f64,
    /// Teacher-forced CE against the hard labels.
    pub val_ce: f64,
    /// Share of label tokens (EOS included, PAD not) whose argmax is the label's.
    pub val_token_accuracy: f64,
    /// Share of samples whose every token is right.
    pub val_sentence_accuracy: f64,
}

/// What `pretrain` did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PretrainReport {
    pub format: String,
    pub options: PretrainOptions,
    pub train_samples: usize,
    pub val_samples: usize,
    /// The training set's build spec (variant, k, split, ...).
    pub train_spec: BuildSpec,
    pub points: Vec<EvalPoint>,
    /// CRC-32 of `model.safetensors`.
    pub model_crc32: u32,
    /// The run config the weights are for, as TOML.
    pub config: String,
}

pub const REPORT: &str = "pretrain.json";
pub const MODEL: &str = "model.safetensors";

/// A dataset as tensors on the device.
struct Tensors {
    n: i64,
    obs: BTreeMap<String, Tensor>,
    ids: Tensor,
    soft: Option<(Tensor, Tensor)>,
}

impl Tensors {
    fn from(set: &Dataset, device: Device) -> Tensors {
        let mut obs: BTreeMap<String, Vec<Tensor>> = BTreeMap::new();
        let (mut ids, mut sids, mut sprobs) = (Vec::new(), Vec::new(), Vec::new());
        let (l, k) = (
            set.manifest.spec.max_len as i64,
            set.manifest.spec.soft_top_k as i64,
        );
        for s in &set.shards {
            let n = s.n as i64;
            for (f, b) in &s.fields {
                let mut shape = vec![n];
                shape.extend(f.shape.iter().map(|&d| d as i64));
                let t = match b {
                    Buffer::U8(v) => Tensor::from_slice(v),
                    Buffer::F32(v) => Tensor::from_slice(v),
                    Buffer::I64(v) => Tensor::from_slice(v),
                };
                obs.entry(f.name.clone())
                    .or_default()
                    .push(t.view(shape.as_slice()));
            }
            ids.push(Tensor::from_slice(&s.ids).view([n, l]));
            if k > 0 {
                sids.push(Tensor::from_slice(&s.soft_ids).view([n, l, k]));
                sprobs.push(Tensor::from_slice(&s.soft_probs).view([n, l, k]));
            }
        }
        Tensors {
            n: set.samples() as i64,
            obs: obs
                .into_iter()
                .map(|(name, v)| (name, Tensor::cat(&v, 0).to_device(device)))
                .collect(),
            ids: Tensor::cat(&ids, 0).to_device(device),
            soft: (k > 0).then(|| {
                (
                    Tensor::cat(&sids, 0).to_device(device),
                    Tensor::cat(&sprobs, 0).to_device(device),
                )
            }),
        }
    }

    /// Samples `idx` as one time step of a `[1, B]` block.
    fn obs(&self, idx: &Tensor) -> ObsTensors {
        ObsTensors {
            fields: self
                .obs
                .iter()
                .map(|(k, v)| (k.clone(), v.index_select(0, idx).unsqueeze(0)))
                .collect(),
        }
    }
}

/// Checks that `set` was built for `config`'s policy inputs and ADPredictor.
fn check_fits(set: &Dataset, config: &RunConfig, agent: &Agent) -> anyhow::Result<()> {
    let spec = &set.manifest.spec;
    let dir = set.dir.display();
    let want = crate::obs_spec(config).policy_view();
    if spec.fields != want.fields {
        let have: Vec<String> = spec
            .fields
            .iter()
            .map(|f| format!("{} {:?} {:?}", f.name, f.dtype, f.shape))
            .collect();
        let need: Vec<String> = want
            .fields
            .iter()
            .map(|f| format!("{} {:?} {:?}", f.name, f.dtype, f.shape))
            .collect();
        anyhow::bail!(
            "dataset {dir} holds observations [{}] but this config's policy reads [{}]; build the dataset with the same config",
            have.join(", "),
            need.join(", ")
        );
    }
    let (vocab, max_len) = agent.ad_dims().context(
        "pretrain trains the ADPredictor: set model.preset_overrides.ad_predictor.enabled = true",
    )?;
    if spec.max_len as i64 != max_len || spec.vocab_size as i64 != vocab {
        anyhow::bail!(
            "dataset {dir} has labels of length {} over {} words; the ADPredictor takes length {max_len} over {vocab}",
            spec.max_len,
            spec.vocab_size
        );
    }
    Ok(())
}

/// Teacher-forced CE, token and sentence accuracy of `agent` on all of `data`.
fn evaluate(agent: &Agent, data: &Tensors) -> anyhow::Result<(f64, f64, f64)> {
    let _guard = tch::no_grad_guard();
    let device = agent.device();
    let (mut nll, mut right, mut tokens, mut whole) = (0f64, 0f64, 0f64, 0f64);
    let chunk = 256;
    let mut from = 0;
    while from < data.n {
        let m = chunk.min(data.n - from);
        let idx = Tensor::arange_start(from, from + m, (Kind::Int64, device));
        let fwd = agent.forward(&data.obs(&idx), None, None, false)?;
        let targets = data.ids.index_select(0, &idx);
        let logits = agent
            .description_logits(&fwd, &targets, false)?
            .context("no ADPredictor")?;
        let real = targets.ne(PAD);
        let logp = logits.log_softmax(-1, Kind::Float);
        let tok_nll = logp
            .gather(2, &targets.unsqueeze(2), false)
            .squeeze_dim(2)
            .neg();
        nll += (tok_nll * real.to_kind(Kind::Float))
            .sum(Kind::Float)
            .double_value(&[]);
        let hit = logits
            .argmax(-1, false)
            .eq_tensor(&targets)
            .logical_and(&real);
        right += hit.sum(Kind::Float).double_value(&[]);
        tokens += real.sum(Kind::Float).double_value(&[]);
        let wrong = real.logical_and(&hit.logical_not()).any_dim(1, false);
        whole += wrong.logical_not().sum(Kind::Float).double_value(&[]);
        from += m;
    }
    let t = tokens.max(1.0);
    Ok((nll / t, right / t, whole / (data.n.max(1) as f64)))
}

/// Trains `agent` on `train`, evaluating on `val`; calls `on_point` at each
/// evaluation. Returns the points.
pub fn pretrain(
    agent: &mut Agent,
    config: &RunConfig,
    train: &Dataset,
    val: &Dataset,
    options: &PretrainOptions,
    mut on_point: impl FnMut(&EvalPoint),
) -> anyhow::Result<Vec<EvalPoint>> {
    if !agent.state_spec().is_empty() {
        anyhow::bail!(
            "pretrain trains from single steps: it needs the SMT policy with memory 1 (model.preset_overrides.memory.kind = \"smt\", memory_size = 1); the GRU's sequences are not stored"
        );
    }
    if options.steps == 0 || options.batch_size == 0 {
        anyhow::bail!("--steps and --batch-size must be >= 1");
    }
    check_fits(train, config, agent)?;
    check_fits(val, config, agent)?;
    if train.samples() == 0 || val.samples() == 0 {
        anyhow::bail!("the training and the held-out sets must hold samples");
    }
    let device = agent.device();
    let data = Tensors::from(train, device);
    let held_out = Tensors::from(val, device);
    let vars = agent.trainable();
    let mut adam = Adam::new(&vars, config.ppo.adam_eps);
    let mut rng = SimRng::seed_from_u64(options.seed);
    tch::manual_seed(options.seed as i64);
    let start = Instant::now();
    let mut points = Vec::new();
    let mut point = |agent: &Agent, step: usize, train_ce: f64| -> anyhow::Result<()> {
        let (val_ce, acc, sent) = evaluate(agent, &held_out)?;
        let p = EvalPoint {
            step,
            elapsed_s: start.elapsed().as_secs_f64(),
            train_ce,
            val_ce,
            val_token_accuracy: acc,
            val_sentence_accuracy: sent,
        };
        on_point(&p);
        points.push(p);
        Ok(())
    };
    point(agent, 0, f64::NAN)?;
    let mut order: Vec<i64> = Vec::new();
    let (mut ce_sum, mut ce_n) = (0f64, 0f64);
    let b = options.batch_size.min(data.n as usize);
    let soft = data.soft.as_ref().filter(|_| options.soft);
    for step in 1..=options.steps {
        if order.len() < b {
            let mut fresh: Vec<i64> = (0..data.n).collect();
            fresh.shuffle(&mut rng);
            order.extend(fresh);
        }
        let chosen: Vec<i64> = order.drain(..b).collect();
        let idx = Tensor::from_slice(&chosen).to_device(device);
        let fwd = agent.forward(&data.obs(&idx), None, None, true)?;
        let targets = data.ids.index_select(0, &idx);
        let all = Tensor::ones([b as i64], (Kind::Bool, device));
        let picked = soft.map(|(i, p)| (i.index_select(0, &idx), p.index_select(0, &idx)));
        let ce = agent
            .description_ce(&fwd, &targets, &all, picked.as_ref().map(|(i, p)| (i, p)))?
            .context("no ADPredictor")?;
        zero_grad(&vars);
        ce.backward();
        clip_grad_norm(&vars, options.max_grad_norm);
        adam.step(&vars, options.lr);
        ce_sum += ce.double_value(&[]);
        ce_n += 1.0;
        if step % options.eval_every.max(1) == 0 || step == options.steps {
            point(agent, step, ce_sum / ce_n)?;
            (ce_sum, ce_n) = (0.0, 0.0);
        }
    }
    Ok(points)
}

/// Writes `out/model.safetensors`, `out/model.json` (the network of `config`) and
/// `out/pretrain.json` (each fsynced, then renamed into place).
pub fn save(
    out: &Path,
    config: &RunConfig,
    agent: &Agent,
    mut report: PretrainReport,
) -> anyhow::Result<()> {
    write_output(out, config, agent, &mut report, |r| &mut r.model_crc32)
}

/// What [`save`] writes, for any report that records the weights' CRC-32 (`crc` is
/// where): the weights, the network's `model.json`, then the report as
/// `pretrain.json`, which `run.init_from` checks the weights against.
pub(crate) fn write_output<R: Serialize>(
    out: &Path,
    config: &RunConfig,
    agent: &Agent,
    report: &mut R,
    crc: impl FnOnce(&mut R) -> &mut u32,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let model = agent.weights_bytes()?;
    *crc(report) = crc32fast::hash(&model);
    write_synced(&out.join(MODEL), &model)?;
    write_synced(
        &out.join(crate::agent::MODEL_JSON),
        &crate::agent::model_json(config, agent)?,
    )?;
    write_synced(
        &out.join(REPORT),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )
}

/// Writes `bytes` to `path` through a temporary file, fsynced and renamed.
fn write_synced(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    use std::io::Write;
    let tmp = path.with_extension("tmp");
    let mut f =
        std::fs::File::create(&tmp).with_context(|| format!("cannot write {}", tmp.display()))?;
    f.write_all(bytes)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// `run.init_from`: loads the model weights of a `pretrain` output or a learner
/// checkpoint directory into `agent`, checking the CRC-32 its `pretrain.json` or
/// `state.json` records; given a run directory, its newest checkpoint that reads.
/// Nothing changes on an error.
pub fn init_from(agent: &mut Agent, dir: &Path) -> anyhow::Result<()> {
    let path = dir.join(MODEL);
    let checkpoints = dir.join("checkpoints");
    if !path.exists() && checkpoints.is_dir() {
        // A run directory (SAVi stage 2 from stage 1): its newest sound checkpoint.
        let (loaded, refused) = crate::checkpoint::latest(&checkpoints);
        for r in &refused {
            tracing::warn!("run.init_from: {r}");
        }
        let loaded = loaded.with_context(|| {
            format!(
                "run.init_from: no readable checkpoint under {}{}",
                checkpoints.display(),
                if refused.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", refused.join("; "))
                }
            )
        })?;
        return agent
            .load_weights_bytes(loaded.model_bytes())
            .with_context(|| {
                format!(
                    "run.init_from: the newest checkpoint under {} does not fit this network",
                    checkpoints.display()
                )
            });
    }
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "run.init_from: cannot read {} (a `descrl-learner pretrain` output or a checkpoint directory)",
            path.display()
        )
    })?;
    let recorded = [REPORT, "state.json"].iter().find_map(|name| {
        let text = std::fs::read_to_string(dir.join(name)).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        v.get("model_crc32")?.as_u64()
    });
    if let Some(want) = recorded {
        let crc = crc32fast::hash(&bytes);
        if u64::from(crc) != want {
            anyhow::bail!(
                "run.init_from: {} is corrupt (CRC-32 {crc:08x}, recorded {want:08x})",
                path.display()
            );
        }
    }
    // PT trains no RL head: the actor and critic keep this run's fresh init (V ≈ 0),
    // not whatever init the PT run happened to draw.
    let fresh = agent
        .init_weights_bytes(&bytes, &RL_HEADS)
        .with_context(|| {
            format!(
                "run.init_from: {} does not fit this network",
                path.display()
            )
        })?;
    if !fresh.is_empty() {
        tracing::warn!(
            "run.init_from: {} has no weights for {} variable(s) of layers this network adds; they keep their fresh init: {}",
            path.display(),
            fresh.len(),
            fresh.join(", ")
        );
    }
    Ok(())
}

/// The navigation policy's RL heads, which step 1 leaves untrained.
pub const RL_HEADS: [&str; 4] = ["actor.weight", "actor.bias", "critic.weight", "critic.bias"];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_from_loads_checked_weights_and_refuses_damaged_ones() {
        let _torch = descrl_model::fixtures::torch_lock();
        let (a, mut b) = crate::test_configs::two_cartpole_agents();
        let dir = tempfile::tempdir().unwrap();
        let bytes = a.weights_bytes().unwrap();
        std::fs::write(dir.path().join(MODEL), &bytes).unwrap();
        let crc = crc32fast::hash(&bytes);
        std::fs::write(
            dir.path().join(REPORT),
            format!("{{\"model_crc32\": {crc}}}"),
        )
        .unwrap();
        let before = b.weights_bytes().unwrap();
        let mut damaged = bytes.clone();
        let at = damaged.len() - 1;
        damaged[at] ^= 1;
        std::fs::write(dir.path().join(MODEL), &damaged).unwrap();
        let e = init_from(&mut b, dir.path()).unwrap_err().to_string();
        assert!(e.contains("corrupt"), "{e}");
        assert_eq!(b.weights_bytes().unwrap(), before, "nothing changed");
        std::fs::write(dir.path().join(MODEL), &bytes).unwrap();
        init_from(&mut b, dir.path()).unwrap();
        assert_eq!(b.weights_bytes().unwrap(), bytes);
        let e = init_from(&mut b, &dir.path().join("nowhere"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot read"), "{e}");
    }
}
