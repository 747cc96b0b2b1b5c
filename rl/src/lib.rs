//! `descrl-rl`: what the DescRL actor and learner share (docs/ARCHITECTURE.md §3: code two services
//! need lives in a lower crate, once).
//!
//! - [`config`]: the run config (`configs/*.toml`), validated, with `--set` overrides.
//! - [`agent`]: the network as both services run it, and its weights as bytes.
//! - [`rollout`]: stepping a vector env and cutting segments of T steps.
//! - [`ppo`]: GAE and the PPO + λ·CE update; [`adam`]: the optimiser.
//! - [`checkpoint`]: atomic, checksummed learner checkpoints.
//! - [`pretrain_set`]: the step-1 (PT) dataset on disk; [`pretrain`]: step 1 itself.
//!
//! Not here: transports (`descrl-transport`), the services' loops and CLIs.

pub mod adam;
pub mod agent;
pub mod checkpoint;
pub mod config;
pub mod goal_pretrain;
pub mod ppo;
pub mod pretrain;
pub mod pretrain_set;
pub mod rollout;

use descrl_proto::spec::SegmentSpec;
use descrl_sim::env::nav_spec;
use descrl_sim::env::CartPoleEnv;
use descrl_sim::obs::ObsSpec;
use descrl_sim::task::TaskKind;

pub use agent::Agent;
pub use config::RunConfig;
pub use ppo::{Trainer, UpdateStats};

/// The observation spec the run's envs produce.
pub fn obs_spec(config: &RunConfig) -> ObsSpec {
    match config.env.task {
        TaskKind::CartPole => CartPoleEnv::spec(),
        TaskKind::External => config.env.external.spec(),
        task => nav_spec(task, &config.env.obs, &config.env.task_config),
    }
}

/// Number of actions of the run's task.
pub fn num_actions(config: &RunConfig) -> i64 {
    match config.env.task {
        TaskKind::CartPole => 2,
        TaskKind::External => i64::from(config.env.external.num_actions),
        _ => 4,
    }
}

/// What the learner checks every segment against.
pub fn segment_spec(config: &RunConfig, agent: &Agent) -> SegmentSpec {
    SegmentSpec {
        observations: obs_spec(config),
        embeddings: Vec::new(),
        initial_state: agent.state_spec(),
        steps: config.actor.segment_steps,
        max_envs: config.learner.max_envs,
        num_actions: num_actions(config) as u32,
        labels: agent
            .ad_dims()
            .filter(|_| config.ppo.ce_coef > 0.0)
            .map(|(vocab, len)| descrl_proto::spec::LabelSpec {
                max_tokens: len as u32,
                vocab_size: vocab as u32,
                soft_top_k: (config.descrl.soft_top_k > 0).then_some(config.descrl.soft_top_k),
            }),
    }
}

/// Run configs the crate's tests share.
#[cfg(test)]
pub(crate) mod test_configs {
    use crate::RunConfig;

    /// A labels-only segment's id in tests (the actor's start at 2^62).
    pub const LABELS_ONLY_ID: u64 = 1 << 62;

    /// SAVNav on 2 tiny scenes with depth and the spectrogram at 32 px and the
    /// privileged fields, the tiny navigation policy without RGB, no evaluation;
    /// `extra` adds the tables a test needs (none of those named here).
    pub fn savnav_tiny(extra: &str) -> RunConfig {
        let toml = format!(
            r#"
[env]
task = "savnav"
house = "tiny"
num_scenes = 2
[env.obs]
privileged = true
[env.obs.sensors]
rgb = false
depth = true
spectrogram = true
[env.obs.sensors.camera]
resolution = 32
[model]
kind = "policy"
preset = "tiny"
[model.preset_overrides.visual]
use_rgb = false
[eval]
every = 0
{extra}"#
        );
        RunConfig::from_toml(&toml).unwrap()
    }

    /// The batch of one segment as the learner builds it (γ 0.99, λ 0.95, rewards
    /// unscaled, no labels), for tests that replay or train on a collected segment.
    pub fn one_segment_batch(seg: &descrl_proto::v1::Segment) -> crate::ppo::Batch {
        let gae = crate::ppo::GaeParams {
            gamma: 0.99,
            lambda: 0.95,
            reward_scale: 1.0,
        };
        crate::ppo::Batch::from_segments(std::slice::from_ref(seg), gae, tch::Device::Cpu, false)
            .unwrap()
    }

    /// Two CartPole MLP agents of the default config with different weights (torch
    /// seeds 0 and 1), for tests that move weights from one to the other.
    pub fn two_cartpole_agents() -> (crate::agent::Agent, crate::agent::Agent) {
        let config = RunConfig::default();
        let spec = descrl_sim::env::CartPoleEnv::spec();
        let new = |seed| {
            tch::manual_seed(seed);
            crate::agent::Agent::new(&config, &spec, 2, tch::Device::Cpu).unwrap()
        };
        (new(0), new(1))
    }
}
