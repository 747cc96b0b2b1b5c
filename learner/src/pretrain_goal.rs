//! `descrl-learner pretrain-goal`: SAVi's pre-training of the goal descriptor's
//! category classifier from the command line ([`descrl_rl::goal_pretrain`]). The
//! output directory is what `run.init_from` takes; `--init` starts from another
//! output (the PT weights of step 1), so one directory can carry both.

use std::path::PathBuf;

use anyhow::Context;
use descrl_rl::goal_pretrain::{self, GoalPretrainOptions, GoalPretrainReport};
use descrl_rl::{pretrain, RunConfig};

#[derive(clap::Args)]
pub struct PretrainGoalArgs {
    /// Run config (TOML) of the step-2 run the weights are for (its goal descriptor
    /// on, `env.obs.privileged` for the goal's category).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config field, TOML syntax (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Output directory: model.safetensors and pretrain.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Weights to start from (a `pretrain` output or a checkpoint directory); the
    /// output keeps them and adds the trained classifier.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Optimiser steps, one fresh segment (actor.num_envs × actor.segment_steps) each.
    #[arg(long, default_value_t = 300)]
    pub steps: usize,
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 1.0)]
    pub max_grad_norm: f64,
    #[arg(long, default_value_t = 50)]
    pub eval_every: usize,
    /// Segments of val-scene steps held out.
    #[arg(long, default_value_t = 8)]
    pub val_segments: usize,
    /// Seed of the weights and the episodes (default: the config's run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Torch intra-op threads (default: the config's learner.torch_threads).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn command(a: &PretrainGoalArgs) -> anyhow::Result<()> {
    let config = RunConfig::load(&a.config, &a.overrides)
        .with_context(|| format!("config {}", a.config.display()))?;
    tch::set_num_threads(a.threads.unwrap_or(config.learner.torch_threads).max(1));
    let seed = a.seed.unwrap_or(config.run.seed);
    tch::manual_seed(seed as i64);
    let mut agent = crate::run_dir::new_agent(&config)?;
    if let Some(init) = &a.init {
        pretrain::init_from(&mut agent, init)
            .with_context(|| format!("--init {}", init.display()))?;
    }
    let options = GoalPretrainOptions {
        steps: a.steps,
        lr: a.lr,
        max_grad_norm: a.max_grad_norm,
        eval_every: a.eval_every,
        val_segments: a.val_segments,
        seed,
    };
    eprintln!(
        "descrl-learner: the goal descriptor's category classifier on {} steps of {} × {} train-scene steps, held out {} segments of val scenes ({} categories: chance {:.3})",
        options.steps,
        config.actor.num_envs,
        config.actor.segment_steps,
        options.val_segments,
        descrl_sim::category::NUM_CATEGORIES,
        1.0 / descrl_sim::category::NUM_CATEGORIES as f64
    );
    let points = goal_pretrain::pretrain_goal_category(&mut agent, &config, &options, |p| {
        eprintln!(
            "[{:7.1}s] step {:5}  train CE {:.3}  val CE {:.3}  val accuracy {:.3} ({} audible steps)",
            p.elapsed_s, p.step, p.train_ce, p.val_ce, p.val_accuracy, p.val_steps
        );
    })?;
    let report = GoalPretrainReport {
        format: "descrl-goal-pretrain/1".into(),
        options,
        init: a.init.as_ref().map(|p| p.display().to_string()),
        points,
        model_crc32: 0,
        config: config.to_toml(),
    };
    goal_pretrain::save(&a.out, &config, &agent, report.clone())?;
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
