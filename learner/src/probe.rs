//! `descrl-learner probe`: the network's outputs on real observations, written for a
//! reader outside Rust to check itself against (the Python package's
//! `descrl.policy`).
//!
//! The weights come from a learner checkpoint (`ckpt-XXXXXXXX/`), a run directory (its
//! newest good checkpoint) or a `descrl-learner pretrain` output, each with the run
//! config it was made with (`state.json` / `pretrain.json`; `--config` and `--set`
//! override it). The agent plays the run's embedded env for two segments of T steps
//! with its sampled actions, as an actor would; the second one (so the GRU state or
//! the SMT's cached memory it starts from is not the fresh one) becomes a PPO batch,
//! and the forward pass the learner runs on it is written to `OUT/probe.safetensors`:
//!
//! - `obs.<field>`: every observation field `[T, B, ...]` in its own dtype (u8, f32,
//!   i64), privileged ones included;
//! - `not_done [T, B]` f32 (0 where an episode starts at the step), `actions [T, B]`
//!   i64 (the ones sampled), `state` (the start state `[L, B, H]`: the GRU's, or the
//!   SMT's last M - 1 memory entries; absent when the network has none);
//! - `logits [T·B, A]`, `values [T·B]`, `probs [T·B, A]` (softmax of the logits), f32,
//!   time-major (sample t·B + b).
//!
//! Beside it `OUT/model.json` says what network the weights are for.

use std::path::{Path, PathBuf};

use anyhow::Context;
use descrl_rl::ppo::{Batch, GaeParams};
use descrl_rl::rollout::Collector;
use descrl_rl::{checkpoint, pretrain, RunConfig};
use tch::{Device, Kind, Tensor};

/// The file the outputs go to.
pub const PROBE: &str = "probe.safetensors";

/// `descrl-learner probe`.
#[derive(clap::Args)]
pub struct ProbeArgs {
    /// A checkpoint directory (ckpt-XXXXXXXX), a run directory (its newest good
    /// checkpoint) or a `descrl-learner pretrain` output (model.safetensors and
    /// pretrain.json).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Run config to use instead of the one inside the checkpoint.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config field, TOML syntax (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Where probe.safetensors and model.json go (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Envs B (default: the config's actor.num_envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Steps T of each segment (default: the config's actor.segment_steps).
    #[arg(long)]
    pub steps: Option<u32>,
    /// Seed of the envs and the sampled actions (default: the config's run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
}

/// Weights and the config they were saved with.
struct Source {
    /// The directory the weights are in.
    dir: PathBuf,
    /// The run config as TOML, if the directory records one.
    config: Option<String>,
    /// `model.safetensors`.
    model: Vec<u8>,
}

/// A `pretrain` output (`model.safetensors` checked against its `pretrain.json`'s
/// CRC-32, whose `config` is the run config), else a checkpoint or run directory.
fn source(path: &Path) -> anyhow::Result<Source> {
    if !path.is_dir() {
        anyhow::bail!(
            "--checkpoint {}: no such directory (give a ckpt-XXXXXXXX directory, a run directory or a pretrain output)",
            path.display()
        );
    }
    let report = path.join(pretrain::REPORT);
    if report.is_file() && !path.join("state.json").exists() {
        let text = std::fs::read_to_string(&report)
            .with_context(|| format!("cannot read {}", report.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} does not parse", report.display()))?;
        let weights = path.join(pretrain::MODEL);
        let model = std::fs::read(&weights)
            .with_context(|| format!("cannot read {}", weights.display()))?;
        if let Some(want) = v.get("model_crc32").and_then(|c| c.as_u64()) {
            let crc = crc32fast::hash(&model);
            if u64::from(crc) != want {
                anyhow::bail!(
                    "{} is corrupt (CRC-32 {crc:08x}, {} records {want:08x})",
                    weights.display(),
                    report.display()
                );
            }
        }
        return Ok(Source {
            dir: path.to_path_buf(),
            config: v
                .get("config")
                .and_then(|c| c.as_str())
                .filter(|c| !c.trim().is_empty())
                .map(String::from),
            model,
        });
    }
    let loaded: checkpoint::Loaded = crate::eval::load_checkpoint(path)?;
    Ok(Source {
        dir: loaded.dir.clone(),
        config: Some(loaded.state.config.clone()),
        model: loaded.model_bytes().to_vec(),
    })
}

/// The config: `--config` or the checkpoint's, with `--set`, `--envs`, `--steps` and
/// `--seed` applied.
fn config(args: &ProbeArgs, src: &Source) -> anyhow::Result<RunConfig> {
    let mut config = match (&args.config, &src.config) {
        (Some(path), _) => RunConfig::load(path, &args.overrides)
            .with_context(|| format!("config {}", path.display()))?,
        (None, Some(text)) => RunConfig::from_toml_with(text, &args.overrides)
            .with_context(|| format!("the config inside {}", src.dir.display()))?,
        (None, None) => anyhow::bail!("{} records no run config: give --config", src.dir.display()),
    };
    if let Some(b) = args.envs {
        if b == 0 {
            anyhow::bail!("--envs must be >= 1");
        }
        config.actor.num_envs = b;
    }
    if let Some(t) = args.steps {
        if t == 0 {
            anyhow::bail!("--steps must be >= 1");
        }
        config.actor.segment_steps = t;
    }
    if let Some(s) = args.seed {
        config.run.seed = s;
    }
    if config.env.backend == descrl_rl::config::EnvBackend::Remote {
        anyhow::bail!(
            "env.backend = \"remote\": probe plays the embedded envs only (--set env.backend=\"embedded\")"
        );
    }
    Ok(config)
}

/// A tensor as the file keeps it: on the CPU, contiguous, its dtype unchanged.
fn host(t: &Tensor) -> Tensor {
    t.detach().to_device(Device::Cpu).contiguous()
}

pub fn command(args: &ProbeArgs) -> anyhow::Result<()> {
    let src = source(&args.checkpoint)?;
    let config = config(args, &src)?;
    let mut agent = crate::run_dir::new_agent(&config)?;
    agent.load_weights_bytes(&src.model).with_context(|| {
        format!(
            "the weights of {} (for this config's network)",
            src.dir.display()
        )
    })?;
    tch::manual_seed(config.run.seed as i64);
    let env = config.vec_env(1)?;
    let seed = descrl_sim::rng::mix_seed(config.run.seed, 7000);
    let mut collector = Collector::new(env, config.actor.segment_steps, seed, &agent);
    // The first segment only brings the recurrent state somewhere: the second starts
    // from it.
    collector.collect(&agent, 1, 0)?;
    let segment = collector.collect(&agent, 1, 0)?;
    let batch = Batch::from_segments(
        std::slice::from_ref(&segment),
        GaeParams::from_config(&config.ppo),
        agent.device(),
        false,
    )?;
    let fwd = tch::no_grad(|| {
        agent.forward(&batch.obs, batch.h0.as_ref(), Some(&batch.not_done), false)
    })?;
    let mut tensors: Vec<(String, Tensor)> = batch
        .obs
        .fields
        .iter()
        .map(|(name, t)| (format!("obs.{name}"), host(t)))
        .collect();
    tensors.push(("not_done".into(), host(&batch.not_done)));
    tensors.push(("actions".into(), host(&batch.actions)));
    if let Some(h0) = &batch.h0 {
        tensors.push(("state".into(), host(h0)));
    }
    let logits = host(&fwd.logits).to_kind(Kind::Float);
    tensors.push(("probs".into(), logits.softmax(-1, Kind::Float).contiguous()));
    tensors.push(("logits".into(), logits));
    tensors.push(("values".into(), host(&fwd.values).to_kind(Kind::Float)));
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let path = args.out.join(PROBE);
    Tensor::write_safetensors(&tensors, &path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    descrl_rl::agent::write_model_json(&args.out, &config, &agent)?;
    println!(
        "probe: {} ({} steps × {} envs, weights {}) and {}",
        path.display(),
        batch.steps,
        batch.envs,
        src.dir.join(pretrain::MODEL).display(),
        args.out.join(descrl_rl::agent::MODEL_JSON).display()
    );
    Ok(())
}
