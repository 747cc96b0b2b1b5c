//! `descrl-learner pretrain`: step 1 of phase 2 (PT, paper §3.3) from the command
//! line — the ADPredictor, the observation encoder and the shared transformer learn
//! the ADGenerator's descriptions on a `build-dataset` set, scored on a held-out one.
//! The output directory is what `run.init_from` takes for step 2.

use std::path::PathBuf;

use anyhow::Context;
use descrl_rl::pretrain::{self, PretrainOptions, PretrainReport};
use descrl_rl::pretrain_set::Dataset;
use descrl_rl::RunConfig;

#[derive(clap::Args)]
pub struct PretrainArgs {
    /// Run config (TOML) of the step-2 run the weights are for.
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config field, TOML syntax (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Training set (from `descrl-teacher build-dataset --split train`).
    #[arg(long)]
    pub train: PathBuf,
    /// Held-out set (other scenes: `build-dataset --split val`).
    #[arg(long)]
    pub val: PathBuf,
    /// Output directory: model.safetensors and pretrain.json.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    #[arg(long, default_value_t = 64)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 1.0)]
    pub max_grad_norm: f64,
    #[arg(long, default_value_t = 250)]
    pub eval_every: usize,
    /// Train on the hard labels even when the set has soft targets.
    #[arg(long)]
    pub hard: bool,
    /// Seed of the weights and the batch order (default: the config's run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Torch intra-op threads (default: the config's learner.torch_threads).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn command(a: &PretrainArgs) -> anyhow::Result<()> {
    let mut config = RunConfig::load(&a.config, &a.overrides)
        .with_context(|| format!("config {}", a.config.display()))?;
    // PT trains from single steps. The SMT's weights do not depend on its memory
    // size, so a config with a longer memory is pretrained with memory 1 and its
    // weights start step 2 with the config's memory as they are.
    if config.model.kind == descrl_rl::config::ModelKind::Policy {
        let policy = config.policy_config()?;
        if policy.memory.kind == descrl_model::memory::MemoryKind::Smt
            && policy.memory.memory_size > 1
        {
            eprintln!(
                "descrl-learner: PT trains single steps: the SMT runs with memory 1 here (the config's {} applies in step 2; the weights do not depend on it)",
                policy.memory.memory_size
            );
            let mut overrides = a.overrides.clone();
            overrides.push("model.preset_overrides.memory.memory_size=1".into());
            config = RunConfig::load(&a.config, &overrides)
                .with_context(|| format!("config {}", a.config.display()))?;
        }
    }
    tch::set_num_threads(a.threads.unwrap_or(config.learner.torch_threads).max(1));
    let seed = a.seed.unwrap_or(config.run.seed);
    tch::manual_seed(seed as i64);
    let mut agent = crate::run_dir::new_agent(&config)?;
    let train = Dataset::open(&a.train).context("--train")?;
    let val = Dataset::open(&a.val).context("--val")?;
    eprintln!(
        "descrl-learner: pretraining on {} samples ({} {} windows, k = {}), held out {} ({} split)",
        train.samples(),
        train.manifest.spec.split,
        train.manifest.spec.variant,
        train.manifest.spec.k,
        val.samples(),
        val.manifest.spec.split
    );
    let options = PretrainOptions {
        steps: a.steps,
        batch_size: a.batch_size,
        lr: a.lr,
        max_grad_norm: a.max_grad_norm,
        eval_every: a.eval_every,
        soft: !a.hard,
        seed,
    };
    let points = pretrain::pretrain(&mut agent, &config, &train, &val, &options, |p| {
        eprintln!(
            "[{:7.1}s] step {:6}  train CE {:.3}  val CE {:.3}  token acc {:.3}  sentence acc {:.3}",
            p.elapsed_s, p.step, p.train_ce, p.val_ce, p.val_token_accuracy, p.val_sentence_accuracy
        );
    })?;
    let report = PretrainReport {
        format: "descrl-pretrain/1".into(),
        options,
        train_samples: train.samples(),
        val_samples: val.samples(),
        train_spec: train.manifest.spec.clone(),
        points,
        model_crc32: 0,
        config: config.to_toml(),
    };
    pretrain::save(&a.out, &config, &agent, report.clone())?;
    eprintln!(
        "descrl-learner: wrote {} (start step 2 with --set run.init_from=\"{}\")",
        a.out.display(),
        a.out.display()
    );
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}
