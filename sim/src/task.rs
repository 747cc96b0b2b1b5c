//! The tasks: what the goal is, how reward is paid, when an episode ends, what counts
//! as success (docs/ARCHITECTURE.md §2).
//!
//! | task | goal | reward | success |
//! |---|---|---|---|
//! | SAVNav | a sounding object; the sound plays `duration` steps | `-0.01 + (d_prev - d_cur) + 10·[STOP on the source node]` | STOP with DTG < `success_distance` |
//! | AudioNav | as SAVNav, the sound never stops | as SAVNav | as SAVNav |
//! | ObjNav | a category (one-hot); any instance | `2.5·[success] + (d_prev - d_cur) - 0.001` | STOP with DTG < `success_distance` |
//! | VLN | the end of an instructed path | `-0.01 + (d_prev - d_cur) + 2.5·[success]` | STOP with NE < `vln_success_distance` (3 m) |
//!
//! `d` is the geodesic distance (metres) to the nearest goal node: the goal view points
//! (nodes within `success_distance` of the object that see it) or, for VLN, the path's
//! end. Every episode ends at STOP or after `max_steps` actions (500). SAVi pays the
//! success bonus only when the agent stops on the sound-source node, the view point
//! nearest the object — stricter than the success metric. CartPole-v1 is in
//! `cartpole`. `External` is a task of a simulator outside this crate, reached
//! through the `Simulator` service (e.g. a Python gymnasium env): its rewards and ends
//! are the server's, and the embedded vector env refuses it.

use serde::{Deserialize, Serialize};

use crate::category::Category;
use crate::{Result, SimError};

/// The task kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    SavNav,
    AudioNav,
    ObjNav,
    Vln,
    CartPole,
    /// A simulator of its own behind the `Simulator` service; the run config declares
    /// its observations and actions (`env.external`).
    External,
}

impl TaskKind {
    pub const ALL: [TaskKind; 6] = [
        TaskKind::SavNav,
        TaskKind::AudioNav,
        TaskKind::ObjNav,
        TaskKind::Vln,
        TaskKind::CartPole,
        TaskKind::External,
    ];

    pub fn name(self) -> &'static str {
        match self {
            TaskKind::SavNav => "savnav",
            TaskKind::AudioNav => "audionav",
            TaskKind::ObjNav => "objnav",
            TaskKind::Vln => "vln",
            TaskKind::CartPole => "cartpole",
            TaskKind::External => "external",
        }
    }

    /// Parses a task name (`savnav`, `audionav`, `objnav`, `vln`, `cartpole`, `external`).
    pub fn from_name(name: &str) -> Result<TaskKind> {
        TaskKind::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| SimError::UnknownName {
                kind: "task",
                name: name.to_string(),
                allowed: TaskKind::ALL.map(|t| t.name()).join(", "),
            })
    }

    /// Whether the goal sounds (SAVNav, AudioNav).
    pub fn is_audio(self) -> bool {
        matches!(self, TaskKind::SavNav | TaskKind::AudioNav)
    }

    /// Whether this is one of the embedded navigation tasks (all but CartPole and an
    /// external simulator's task).
    pub fn is_navigation(self) -> bool {
        !matches!(self, TaskKind::CartPole | TaskKind::External)
    }

    /// Reward terms of the task.
    pub fn reward(self) -> RewardSpec {
        match self {
            TaskKind::SavNav | TaskKind::AudioNav => RewardSpec {
                slack: -0.01,
                success: 10.0,
            },
            TaskKind::ObjNav => RewardSpec {
                slack: -0.001,
                success: 2.5,
            },
            TaskKind::Vln => RewardSpec {
                slack: -0.01,
                success: 2.5,
            },
            TaskKind::CartPole => RewardSpec {
                slack: 1.0,
                success: 0.0,
            },
            // The server pays its own rewards.
            TaskKind::External => RewardSpec {
                slack: 0.0,
                success: 0.0,
            },
        }
    }
}

impl std::fmt::Display for TaskKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Reward `r = slack + (d_prev - d_cur) + success·[bonus]` of a navigation task; where
/// the bonus is paid on the audio tasks is [`TaskConfig::success_bonus`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardSpec {
    pub slack: f32,
    pub success: f32,
}

/// Which STOP earns the success bonus of SAVNav and AudioNav.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SuccessBonus {
    /// Only a STOP on the sound-source node, the view point nearest the object
    /// (SoundSpaces' `reaching_goal`), while the metrics count any view point.
    #[default]
    SourceNode,
    /// Any STOP the metrics count as a success (closer than `success_distance` to one
    /// of the goal's view points). On SAVNav tiny's val episodes the source node is
    /// farther than the nearest view point in 61 % of them (1.8 actions more on the
    /// shortest path), so this pays the shortest path; trained with it, the main job
    /// scored lower (README, issue 14's table), so it is an option, not the default.
    Success,
}

/// Task settings. Defaults are SoundSpaces' / habitat's where they give one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// Success when STOP is called closer than this (metres, geodesic) to a goal view
    /// point; also the radius of the view points around an object. SoundSpaces: 1.0.
    pub success_distance: f32,
    /// VLN success: navigation error below this (metres). R2R: 3.0.
    pub vln_success_distance: f32,
    /// Episode length limit in actions. SoundSpaces: 500.
    pub max_steps: u32,
    /// Geodesic distance of the start from the goal, metres: at least / at most.
    pub min_geodesic_m: f32,
    pub max_geodesic_m: f32,
    /// SAVNav sound duration in steps: Gaussian mean and standard deviation, clipped
    /// below at `sound_duration_min` (SAVi: 15 s ± 9 s, at least 5 s).
    pub sound_duration_mean: f32,
    pub sound_duration_std: f32,
    pub sound_duration_min: u32,
    /// Chance that an episode has a distractor sound (another category, elsewhere).
    pub distractor_prob: f32,
    /// Goal categories to draw from (empty: all 21).
    pub goal_categories: Vec<Category>,
    /// Length of the VLN instruction token field.
    pub instruction_len: usize,
    /// Which STOP earns SAVNav's and AudioNav's success bonus: `"source_node"`
    /// (SoundSpaces') or `"success"`.
    pub success_bonus: SuccessBonus,
}

impl Default for TaskConfig {
    fn default() -> Self {
        TaskConfig {
            success_distance: 1.0,
            vln_success_distance: 3.0,
            max_steps: 500,
            min_geodesic_m: 4.0,
            max_geodesic_m: 40.0,
            sound_duration_mean: 15.0,
            sound_duration_std: 9.0,
            sound_duration_min: 5,
            distractor_prob: 0.0,
            goal_categories: Vec::new(),
            instruction_len: 128,
            success_bonus: SuccessBonus::SourceNode,
        }
    }
}

impl TaskConfig {
    /// Checks every field; the error names the field and what is allowed.
    pub fn validate(&self) -> Result<()> {
        let finite_nonneg = |field: &str, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(SimError::config(field, v, "must be a finite number >= 0"))
            }
        };
        finite_nonneg("task.success_distance", self.success_distance)?;
        if self.success_distance == 0.0 {
            return Err(SimError::config(
                "task.success_distance",
                0.0,
                "must be > 0 (success is distance < success_distance)",
            ));
        }
        finite_nonneg("task.vln_success_distance", self.vln_success_distance)?;
        if self.vln_success_distance == 0.0 {
            return Err(SimError::config(
                "task.vln_success_distance",
                0.0,
                "must be > 0",
            ));
        }
        if self.max_steps == 0 {
            return Err(SimError::config("task.max_steps", 0, "must be >= 1"));
        }
        finite_nonneg("task.min_geodesic_m", self.min_geodesic_m)?;
        if self.max_geodesic_m.is_nan() || self.max_geodesic_m < self.min_geodesic_m {
            return Err(SimError::config(
                "task.max_geodesic_m",
                self.max_geodesic_m,
                "must be >= task.min_geodesic_m",
            ));
        }
        finite_nonneg("task.sound_duration_mean", self.sound_duration_mean)?;
        finite_nonneg("task.sound_duration_std", self.sound_duration_std)?;
        if self.sound_duration_min == 0 {
            return Err(SimError::config(
                "task.sound_duration_min",
                0,
                "must be >= 1 step",
            ));
        }
        if !(0.0..=1.0).contains(&self.distractor_prob) {
            return Err(SimError::config(
                "task.distractor_prob",
                self.distractor_prob,
                "must be in [0, 1]",
            ));
        }
        if !(2..=1024).contains(&self.instruction_len) {
            return Err(SimError::config(
                "task.instruction_len",
                self.instruction_len,
                "must be in 2..=1024 tokens",
            ));
        }
        Ok(())
    }

    /// The goal categories in use.
    pub fn categories(&self) -> Vec<Category> {
        if self.goal_categories.is_empty() {
            Category::all().collect()
        } else {
            self.goal_categories.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_task_configs_name_the_field() {
        let cases = [
            (
                TaskConfig {
                    success_distance: -1.0,
                    ..Default::default()
                },
                "task.success_distance",
            ),
            (
                TaskConfig {
                    max_steps: 0,
                    ..Default::default()
                },
                "task.max_steps",
            ),
            (
                TaskConfig {
                    max_geodesic_m: 1.0,
                    ..Default::default()
                },
                "task.max_geodesic_m",
            ),
            (
                TaskConfig {
                    distractor_prob: 2.0,
                    ..Default::default()
                },
                "task.distractor_prob",
            ),
        ];
        for (config, field) in cases {
            let err = config.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{err}");
        }
        assert!(TaskConfig::default().validate().is_ok());
    }

    #[test]
    fn unknown_task_and_category_names_are_errors() {
        let err = TaskKind::from_name("pointnav").unwrap_err().to_string();
        assert!(err.contains("unknown task `pointnav`"), "{err}");
        assert!(
            err.contains("savnav, audionav, objnav, vln, cartpole"),
            "{err}"
        );
        let toml_err = toml::from_str::<TaskConfig>("goal_categories = [\"lamp\"]")
            .unwrap_err()
            .to_string();
        assert!(toml_err.contains("unknown category `lamp`"), "{toml_err}");
        let unknown_field = toml::from_str::<TaskConfig>("succes_distance = 1.0")
            .unwrap_err()
            .to_string();
        assert!(unknown_field.contains("succes_distance"), "{unknown_field}");
    }
}
