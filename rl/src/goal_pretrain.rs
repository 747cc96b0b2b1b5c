//! SAVi's pre-training of the goal descriptor's category classifier (Chen et al. 2021,
//! §4.2: the category predictor is trained on heard sounds first and then frozen, so
//! RL starts from a belief Ĉ that already names the category). Here: the goal
//! descriptor's own audio CNN and its category head learn the goal's category from the
//! spectrograms of audible steps (cross-entropy against the privileged
//! `goal_category`), on episodes of the train scenes played by the network's fresh
//! policy, and are scored on the val scenes. Nothing else in the network moves. Step 2
//! then starts from the output (`run.init_from`) with `goal_descriptor.freeze_category`
//! keeping the head as it is; the location head is left to step 2's online loss.
//!
//! Not here: the location regressor (SAVi trains it online too), step 1 (PT, in
//! [`crate::pretrain`]), which an `init` of this one can start from.

use std::time::Instant;

use anyhow::Context;
use descrl_model::goal_descriptor::goal_losses;
use descrl_sim::obs::names;
use descrl_sim::split::Split;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::adam::{clip_grad_norm, zero_grad, Adam};
use crate::agent::Agent;
use crate::config::RunConfig;
use crate::ppo::{Batch, GaeParams};
use crate::rollout::Collector;

/// The variables this pre-training moves: the goal descriptor's audio CNN and its
/// category head.
pub const TRAINED: [&str; 2] = ["goal_descriptor.audio.", "goal_descriptor.category."];

/// How it trains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoalPretrainOptions {
    /// Optimiser steps, one segment of `actor.num_envs × actor.segment_steps` fresh
    /// steps each.
    pub steps: usize,
    pub lr: f64,
    pub max_grad_norm: f64,
    /// Held-out evaluation every this many steps (and at 0 and the end).
    pub eval_every: usize,
    /// Segments of val-scene steps in the held-out set.
    pub val_segments: usize,
    pub seed: u64,
}

impl Default for GoalPretrainOptions {
    fn default() -> Self {
        GoalPretrainOptions {
            steps: 300,
            lr: 5e-4,
            max_grad_norm: 1.0,
            eval_every: 50,
            val_segments: 8,
            seed: 1,
        }
    }
}

/// One held-out evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoalPoint {
    pub step: usize,
    pub elapsed_s: f64,
    /// Mean training CE since the last point (NaN at step 0).
    pub train_ce: f64,
    /// CE on the held-out audible steps.
    pub val_ce: f64,
    /// Share of held-out audible steps whose most likely category is the goal's.
    pub val_accuracy: f64,
    /// Audible steps in the held-out set.
    pub val_steps: usize,
}

/// What it did, written as `pretrain.json` beside the weights (the file
/// `run.init_from` checks the weights' CRC-32 against).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GoalPretrainReport {
    pub format: String,
    pub options: GoalPretrainOptions,
    /// The weights it started from (`--init`), if any.
    pub init: Option<String>,
    pub points: Vec<GoalPoint>,
    pub model_crc32: u32,
    /// The run config the weights are for, as TOML.
    pub config: String,
}

/// Episodes' segments as batches: observations with the privileged fields.
struct Segments {
    collector: Collector,
    gae: GaeParams,
}

impl Segments {
    fn new(config: &RunConfig, agent: &Agent, split: Split, seed: u64) -> anyhow::Result<Self> {
        let mut env_config = config.vec_env_config(0);
        env_config.split = split;
        env_config.seed = seed;
        let env = descrl_sim::vec_env::VecEnv::new(
            env_config,
            config.house()?,
            config.env.task_config.clone(),
            config.env.cartpole,
        )?;
        Ok(Segments {
            collector: Collector::new(env, config.actor.segment_steps, seed, agent),
            gae: GaeParams::from_config(&config.ppo),
        })
    }

    fn next(&mut self, agent: &Agent) -> anyhow::Result<Batch> {
        let segment = self.collector.collect(agent, 0, 0)?;
        Ok(Batch::from_segments(
            std::slice::from_ref(&segment),
            self.gae,
            agent.device(),
            false,
        )?)
    }
}

/// The category targets `[n]` and the audible mask `[n]` of a batch.
fn targets(batch: &Batch) -> anyhow::Result<(Tensor, Tensor)> {
    let get = |name: &str| {
        batch.obs.fields.get(name).with_context(|| {
            format!(
                "the goal descriptor's pre-training learns from `{name}`, which the observations lack (env.obs.privileged = true)"
            )
        })
    };
    let category = get(names::GOAL_CATEGORY)?.view([-1]);
    let audible = get(names::IS_SILENT)?.view([-1]).eq(0);
    Ok((category, audible))
}

/// The category CE over a batch's audible steps (and the count of right argmaxes and
/// of audible steps), from the goal descriptor alone.
fn category_ce(agent: &Agent, batch: &Batch) -> anyhow::Result<(Tensor, f64, f64)> {
    // The batch is `[T, B, ...]`; the goal descriptor takes steps `[T·B, ...]`.
    let pred = agent
        .goal_prediction(&batch.obs.flatten_leading(2))?
        .context("the network has no goal descriptor")?;
    let (category, audible) = targets(batch)?;
    let point_goal = Tensor::zeros([category.size()[0], 2], (Kind::Float, agent.device()));
    let (_, ce) = goal_losses(&pred, &point_goal, &category, &audible);
    let w = audible.logical_and(&category.ge(0)).to_kind(Kind::Float);
    let right = (pred
        .category_logits
        .argmax(-1, false)
        .eq_tensor(&category)
        .to_kind(Kind::Float)
        * &w)
        .sum(Kind::Float)
        .double_value(&[]);
    let n = w.sum(Kind::Float).double_value(&[]);
    Ok((ce, right, n))
}

/// The variables it trains; an error when the network cannot be pre-trained so.
fn trained_vars(agent: &Agent, config: &RunConfig) -> anyhow::Result<Vec<(String, Tensor)>> {
    if !agent.has_goal_descriptor() {
        anyhow::bail!(
            "the network has no goal descriptor to pre-train (model.preset_overrides.goal_descriptor.enabled = true)"
        );
    }
    if config.policy_config()?.goal_descriptor.share_audio {
        anyhow::bail!(
            "goal_descriptor.share_audio = true: the category head reads the policy's audio encoder, which this pre-training does not move; SAVi's goal descriptor has its own audio CNN (share_audio = false)"
        );
    }
    // Frozen or not in step 2, the head learns here.
    let vars: Vec<(String, Tensor)> = agent
        .all_variables()
        .into_iter()
        .filter(|(n, _)| TRAINED.iter().any(|p| n.starts_with(p)))
        .collect();
    for (_, t) in &vars {
        let _ = t.set_requires_grad(true);
    }
    Ok(vars)
}

/// Trains the goal descriptor's category classifier of `agent`; calls `on_point` at
/// each evaluation. Returns the points. Only the variables under [`TRAINED`] change.
pub fn pretrain_goal_category(
    agent: &mut Agent,
    config: &RunConfig,
    options: &GoalPretrainOptions,
    mut on_point: impl FnMut(&GoalPoint),
) -> anyhow::Result<Vec<GoalPoint>> {
    if options.steps == 0 || options.val_segments == 0 {
        anyhow::bail!("--steps and --val-segments must be >= 1");
    }
    // What step 2 freezes stays frozen there: the flags come back as they were.
    let all = agent.all_variables();
    let was: Vec<bool> = all.iter().map(|(_, t)| t.requires_grad()).collect();
    for (_, t) in &all {
        let _ = t.set_requires_grad(false);
    }
    let result = trained_vars(agent, config)
        .and_then(|vars| train(agent, config, options, &vars, &mut on_point));
    for ((_, t), w) in all.iter().zip(was) {
        let _ = t.set_requires_grad(w);
    }
    result
}

fn train(
    agent: &Agent,
    config: &RunConfig,
    options: &GoalPretrainOptions,
    vars: &[(String, Tensor)],
    on_point: &mut impl FnMut(&GoalPoint),
) -> anyhow::Result<Vec<GoalPoint>> {
    tch::manual_seed(options.seed as i64);
    let seed = descrl_sim::rng::mix_seed(options.seed, 9100);
    let mut held_out = Segments::new(config, agent, Split::Val, seed ^ 1)?;
    let val: Vec<Batch> = (0..options.val_segments)
        .map(|_| held_out.next(agent))
        .collect::<anyhow::Result<_>>()?;
    let mut train_set = Segments::new(config, agent, Split::Train, seed)?;
    let mut adam = Adam::new(vars, config.ppo.adam_eps);
    let start = Instant::now();
    let mut points = Vec::new();
    let mut point = |step: usize, train_ce: f64| -> anyhow::Result<()> {
        let (mut nll, mut right, mut n) = (0.0, 0.0, 0.0);
        for b in &val {
            let (ce, r, k) = tch::no_grad(|| category_ce(agent, b))?;
            nll += ce.double_value(&[]) * k;
            right += r;
            n += k;
        }
        let p = GoalPoint {
            step,
            elapsed_s: start.elapsed().as_secs_f64(),
            train_ce,
            val_ce: nll / n.max(1.0),
            val_accuracy: right / n.max(1.0),
            val_steps: n as usize,
        };
        on_point(&p);
        points.push(p);
        Ok(())
    };
    point(0, f64::NAN)?;
    let (mut sum, mut count) = (0.0, 0.0);
    for step in 1..=options.steps {
        let batch = train_set.next(agent)?;
        let (ce, _, n) = category_ce(agent, &batch)?;
        if n > 0.0 {
            zero_grad(vars);
            ce.backward();
            clip_grad_norm(vars, options.max_grad_norm);
            adam.step(vars, options.lr);
            sum += ce.double_value(&[]);
            count += 1.0;
        }
        if step % options.eval_every.max(1) == 0 || step == options.steps {
            point(step, if count > 0.0 { sum / count } else { f64::NAN })?;
            (sum, count) = (0.0, 0.0);
        }
    }
    Ok(points)
}

/// Writes `out/model.safetensors`, `out/model.json` and `out/pretrain.json` (the
/// report, with the weights' CRC-32 that `run.init_from` checks).
pub fn save(
    out: &std::path::Path,
    config: &RunConfig,
    agent: &Agent,
    mut report: GoalPretrainReport,
) -> anyhow::Result<()> {
    crate::pretrain::write_output(out, config, agent, &mut report, |r| &mut r.model_crc32)
}
