//! The other auxiliary tasks of the paper's comparison (Table 5), each a head on the
//! policy's features with its own loss, selected in config so the comparison is one
//! flag: next action, progress (self-monitoring), next frame (its visual embedding),
//! next spectrogram, goal location, goal category.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Kind, Tensor};

use crate::{ModelError, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AuxTask {
    /// CE against the next action taken (i64 `[N]`).
    NextAction,
    /// MSE of sigmoid output against progress in [0, 1] (`[N]`; Ma et al. 2019).
    Progress,
    /// MSE against the next step's visual embedding (`[N, visual.out_dim]`, detached).
    NextFrame,
    /// MSE against the next spectrogram, flattened (`[N, 2·65·26]`).
    NextSpectrogram,
    /// MSE against the privileged point goal (`[N, 2]`).
    GoalLocation,
    /// CE against the privileged goal category (i64 `[N]`, -1 = none).
    GoalCategory,
}

impl AuxTask {
    pub const ALL: [AuxTask; 6] = [
        AuxTask::NextAction,
        AuxTask::Progress,
        AuxTask::NextFrame,
        AuxTask::NextSpectrogram,
        AuxTask::GoalLocation,
        AuxTask::GoalCategory,
    ];

    pub fn name(self) -> &'static str {
        match self {
            AuxTask::NextAction => "next_action",
            AuxTask::Progress => "progress",
            AuxTask::NextFrame => "next_frame",
            AuxTask::NextSpectrogram => "next_spectrogram",
            AuxTask::GoalLocation => "goal_location",
            AuxTask::GoalCategory => "goal_category",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuxConfig {
    /// Which heads to build (empty = none).
    pub tasks: Vec<AuxTask>,
}

/// Output sizes the heads need from the rest of the network.
#[derive(Debug, Clone, Copy)]
pub struct AuxDims {
    pub features: i64,
    pub num_actions: i64,
    pub num_categories: i64,
    pub visual: i64,
    pub spectrogram: i64,
}

#[derive(Debug)]
pub struct AuxHeads {
    heads: BTreeMap<AuxTask, nn::Linear>,
}

impl AuxHeads {
    pub fn new(p: nn::Path, c: &AuxConfig, d: AuxDims) -> Result<Self> {
        let mut heads = BTreeMap::new();
        for &task in &c.tasks {
            let out = match task {
                AuxTask::NextAction => d.num_actions,
                AuxTask::Progress => 1,
                AuxTask::NextFrame => d.visual,
                AuxTask::NextSpectrogram => d.spectrogram,
                AuxTask::GoalLocation => 2,
                AuxTask::GoalCategory => d.num_categories,
            };
            if out < 1 {
                return Err(ModelError::config(
                    "aux.tasks",
                    task.name(),
                    "needs the matching encoder (visual / audio) enabled",
                ));
            }
            heads.insert(
                task,
                nn::linear(&p / task.name(), d.features, out, Default::default()),
            );
        }
        Ok(AuxHeads { heads })
    }

    pub fn tasks(&self) -> impl Iterator<Item = AuxTask> + '_ {
        self.heads.keys().copied()
    }

    /// The loss of each head that has a target in `targets`; `mask [N]` (bool) selects
    /// the rows that count. A head without a target is an error naming it.
    pub fn losses(
        &self,
        features: &Tensor,
        targets: &BTreeMap<AuxTask, Tensor>,
        mask: &Tensor,
    ) -> Result<BTreeMap<AuxTask, Tensor>> {
        let with_masks = targets
            .iter()
            .map(|(&k, t)| (k, (t.shallow_clone(), mask.shallow_clone())))
            .collect();
        self.losses_masked(features, &with_masks)
    }

    /// As [`AuxHeads::losses`], each head with its own row mask: `targets[task] =
    /// (target, mask [N] bool)` (e.g. next-step targets do not exist at an episode's
    /// last step).
    pub fn losses_masked(
        &self,
        features: &Tensor,
        targets: &BTreeMap<AuxTask, (Tensor, Tensor)>,
    ) -> Result<BTreeMap<AuxTask, Tensor>> {
        let mut out = BTreeMap::new();
        for (&task, head) in &self.heads {
            let (target, mask) = targets.get(&task).ok_or_else(|| {
                ModelError::input(task.name(), "an auxiliary target", "none given")
            })?;
            let mut w = mask.to_kind(Kind::Float).view([-1]);
            let y = head.forward(features);
            let per_row = match task {
                AuxTask::NextAction | AuxTask::GoalCategory => {
                    // -1: no class here (e.g. VLN's goal); not counted.
                    let t = target.view([-1]);
                    w *= t.ge(0).to_kind(Kind::Float);
                    y.log_softmax(-1, Kind::Float)
                        .gather(1, &t.clamp_min(0).unsqueeze(1), false)
                        .squeeze_dim(1)
                        .neg()
                }
                AuxTask::Progress => (y.squeeze_dim(1).sigmoid() - target.view([-1])).square(),
                _ => (y - target.reshape([features.size()[0], -1]))
                    .square()
                    .mean_dim(1, false, Kind::Float),
            };
            out.insert(
                task,
                (per_row * &w).sum(Kind::Float) / w.sum(Kind::Float).clamp_min(1.0),
            );
        }
        Ok(out)
    }
}
