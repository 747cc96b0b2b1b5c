//! Targets of the auxiliary losses (paper Table 5) and of SAVi's goal descriptor over a
//! `[T, B]` batch, built once per update.

use std::collections::BTreeMap;

use descrl_model::aux_heads::AuxTask;
use descrl_model::obs::{names, ObsTensors};
use tch::{Kind, Tensor};

use super::{Batch, PpoError, Result};
use crate::agent::Agent;
use crate::config::RunConfig;

/// Per head: target `[T, B, ...]` and the steps where it exists `[T, B]`.
pub(super) type HeadTargets = BTreeMap<AuxTask, (Tensor, Tensor)>;

pub(super) struct AuxTargets {
    pub heads: HeadTargets,
    /// The goal descriptor's: point goal `[T, B, 2]`, category `[T, B]`, audible
    /// `[T, B]`.
    pub goal: Option<(Tensor, Tensor, Tensor)>,
}

/// Step t+1 of the same env and episode, read at t: none at a segment's last step or
/// after an episode's end.
struct NextStep {
    steps: i64,
    /// `[T, B]`: true where step t+1 continues the episode of step t.
    valid: Tensor,
}

impl NextStep {
    fn of(batch: &Batch) -> NextStep {
        let (t, b) = (batch.steps, batch.envs);
        let device = batch.actions.device();
        let valid = if t > 1 {
            Tensor::cat(
                &[
                    batch.not_done.narrow(0, 1, t - 1).gt(0.0),
                    Tensor::zeros([1, b], (Kind::Bool, device)),
                ],
                0,
            )
        } else {
            Tensor::zeros([t, b], (Kind::Bool, device))
        };
        NextStep { steps: t, valid }
    }

    /// x[t+1] at t (the last step repeats; it is masked out).
    fn shift(&self, x: &Tensor) -> Tensor {
        let t = self.steps;
        if t > 1 {
            Tensor::cat(&[x.narrow(0, 1, t - 1), x.narrow(0, t - 1, 1)], 0)
        } else {
            x.shallow_clone()
        }
    }
}

/// A privileged or sensor field of the batch, or an error naming what needs it.
fn field<'a>(batch: &'a Batch, name: &str, task: &str) -> Result<&'a Tensor> {
    batch.obs.fields.get(name).ok_or_else(|| {
        PpoError::Batch(format!(
            "{task} learns from the `{name}` field, which the segments lack (env.obs.privileged = true, or the sensor on)"
        ))
    })
}

/// One auxiliary head's target and where it exists.
fn head_target(
    task: AuxTask,
    batch: &Batch,
    agent: &Agent,
    config: &RunConfig,
    next: &NextStep,
) -> Result<(Tensor, Tensor)> {
    let (t, b) = (batch.steps, batch.envs);
    let every = || Tensor::ones([t, b], (Kind::Bool, batch.actions.device()));
    let next_valid = || next.valid.shallow_clone();
    Ok(match task {
        AuxTask::NextAction => (
            next.shift(&batch.actions)
                .masked_fill(&next.valid.logical_not(), -1),
            next_valid(),
        ),
        AuxTask::NextSpectrogram => (
            next.shift(field(batch, names::SPECTROGRAM, task.name())?)
                .to_kind(Kind::Float),
            next_valid(),
        ),
        AuxTask::NextFrame => {
            let shifted = ObsTensors {
                fields: batch
                    .obs
                    .fields
                    .iter()
                    .map(|(k, v)| (k.clone(), next.shift(v)))
                    .collect(),
            };
            let emb = tch::no_grad(|| agent.visual_embedding(&shifted.flatten_leading(2)))?
                .ok_or_else(|| PpoError::Batch("next_frame needs the visual encoder".into()))?;
            (emb.view([t, b, -1]), next_valid())
        }
        AuxTask::Progress => {
            // 1 at the goal, 0 at the task's longest start distance or beyond.
            let d = field(batch, names::GEODESIC_DISTANCE, task.name())?.view([t, b]);
            let far = f64::from(config.env.task_config.max_geodesic_m.max(1e-3));
            ((d / far).clamp(0.0, 1.0).neg() + 1.0, every())
        }
        AuxTask::GoalLocation => (
            field(batch, names::POINT_GOAL, task.name())?.shallow_clone(),
            every(),
        ),
        AuxTask::GoalCategory => (
            field(batch, names::GOAL_CATEGORY, task.name())?.view([t, b]),
            every(),
        ),
    })
}

impl AuxTargets {
    /// The targets of the heads the agent has (when `ppo.aux_coef` > 0) and of its goal
    /// descriptor (when `ppo.goal_coef` > 0): next-step targets from step t+1 of the
    /// same env and episode, goal targets from the privileged fields at t. None when
    /// no such loss is trained.
    pub fn from_batch(
        batch: &Batch,
        agent: &Agent,
        config: &RunConfig,
    ) -> Result<Option<AuxTargets>> {
        let tasks = agent.aux_tasks();
        let want_goal = config.ppo.goal_coef > 0.0 && agent.has_goal_descriptor();
        if (tasks.is_empty() || config.ppo.aux_coef <= 0.0) && !want_goal {
            return Ok(None);
        }
        let next = NextStep::of(batch);
        let mut heads = BTreeMap::new();
        if config.ppo.aux_coef > 0.0 {
            for task in tasks {
                heads.insert(task, head_target(task, batch, agent, config, &next)?);
            }
        }
        let goal = if want_goal {
            let what = "the goal descriptor";
            let silent = field(batch, names::IS_SILENT, what)?.view([batch.steps, batch.envs]);
            Some((
                field(batch, names::POINT_GOAL, what)?.shallow_clone(),
                field(batch, names::GOAL_CATEGORY, what)?.view([batch.steps, batch.envs]),
                silent.eq(0),
            ))
        } else {
            None
        };
        Ok(Some(AuxTargets { heads, goal }))
    }
}
