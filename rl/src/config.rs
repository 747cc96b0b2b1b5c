//! The run config: one TOML file per run (`configs/*.toml`), validated at start-up.
//!
//! Every field has a default, so a file names only what differs. Unknown fields are
//! refused (serde names them and lists the allowed ones); [`RunConfig::validate`]
//! checks the values and names the field of the first bad one. `--set a.b=v` flags
//! override fields before parsing ([`RunConfig::from_toml_with`]).

use std::path::Path;

use descrl_model::PolicyConfig;
use descrl_sim::cartpole::CartPoleConfig;
use descrl_sim::env::ObsConfig;
use descrl_sim::house::HouseConfig;
use descrl_sim::obs::{DType, FieldSpec, ObsSpec};
use descrl_sim::sound::SoundSplit;
use descrl_sim::split::Split;
use descrl_sim::task::{TaskConfig, TaskKind};
use descrl_sim::vec_env::VecEnvConfig;
use serde::{Deserialize, Serialize};

/// A config value that is out of range: names the field, the value and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}` = {value}: {allowed}")]
    Value {
        field: String,
        value: String,
        allowed: String,
    },
    #[error("config: {0}")]
    Parse(String),
    #[error("cannot read config {path}: {reason}")]
    Read { path: String, reason: String },
    #[error("--set {arg}: {reason}")]
    Override { arg: String, reason: String },
}

/// toml's message for a value that does not deserialise ends in a line "in `KEY`";
/// this puts the key first: "field `ppo.lr_schedule`: unknown variant `cosine`,
/// expected `constant` or `linear`".
fn field_error(message: &str) -> ConfigError {
    let message = message.trim_end();
    match message.rsplit_once("\nin `") {
        Some((what, key)) if key.ends_with('`') => ConfigError::Parse(format!(
            "field `{}`: {}",
            &key[..key.len() - 1],
            what.trim_end()
        )),
        _ => ConfigError::Parse(message.to_string()),
    }
}

fn bad(field: &str, value: impl std::fmt::Display, allowed: &str) -> ConfigError {
    ConfigError::Value {
        field: field.to_string(),
        value: value.to_string(),
        allowed: allowed.to_string(),
    }
}

/// The whole run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub run: RunSection,
    pub env: EnvSection,
    pub model: ModelSection,
    pub ppo: PpoSection,
    pub actor: ActorSection,
    pub learner: LearnerSection,
    pub eval: EvalSection,
    pub descrl: DescrlSection,
    pub il: IlSection,
}

/// Imitation of the simulator's oracle (VLN; R2R's teacher and student forcing, and
/// DAgger): the learner adds `coef`·L_IL, the cross-entropy from the policy to the
/// oracle's action (the privileged `oracle_action`, the next move on a shortest path
/// from where the agent is) at every step, whatever the actors did; the actors act as
/// the oracle with probability β. β = 1 throughout is teacher forcing; β falling to 0
/// is DAgger (the labels stay the oracle's while the states become the policy's own);
/// β = 0 is student forcing. PPO's terms stay, weighted by `rl_coef` (IL + RL), or go
/// (`rl_coef = 0`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IlSection {
    /// Weight of L_IL (0: no imitation: the run is PPO's).
    pub coef: f32,
    /// Weight of PPO's terms (policy, value, entropy) beside L_IL; with `coef = 0`
    /// PPO's terms have weight 1 whatever this says.
    pub rl_coef: f32,
    /// Probability that an env takes the oracle's action, at the run's start.
    pub beta: f64,
    /// β at `run.total_env_steps` (`beta_schedule = "linear"`).
    pub beta_final: f64,
    pub beta_schedule: Schedule,
    /// Inflection weighting (Krantz et al. 2020, VLN-CE): L_IL weighs the steps where
    /// the oracle's action changes from the step before (a turn after moves, STOP at
    /// the end, an episode's first step) by this, the others by 1, and is the weighted
    /// mean. 1 = off; VLN-CE uses 3.2, the inverse of its inflection frequency.
    pub inflection_weight: f32,
}

impl Default for IlSection {
    fn default() -> Self {
        IlSection {
            coef: 0.0,
            rl_coef: 1.0,
            beta: 0.0,
            beta_final: 0.0,
            beta_schedule: Schedule::Constant,
            inflection_weight: 1.0,
        }
    }
}

impl IlSection {
    /// Whether the learner trains on the oracle's actions.
    pub fn enabled(&self) -> bool {
        self.coef > 0.0
    }

    /// The weight of PPO's terms.
    pub fn rl_weight(&self) -> f64 {
        if self.enabled() {
            f64::from(self.rl_coef)
        } else {
            1.0
        }
    }
}

/// Name, seed and length of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Label of the run (metrics, logs).
    pub name: String,
    /// Seed of everything: actor `i` steps its envs from `mix(seed, i)`, the learner
    /// shuffles minibatches from `mix(seed, update)`.
    pub seed: u64,
    /// The learner stops after training on this many env steps.
    pub total_env_steps: u64,
    /// Start from these model weights: a `descrl-learner pretrain` output (step 1,
    /// PT — paper §3.3), a learner checkpoint directory, or a run directory (its
    /// newest checkpoint that reads: SAVi's stage 2 from stage 1). The optimiser and the
    /// counters start fresh; `--resume` from this run's own checkpoint wins. Unset:
    /// random initial weights (no PT).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_from: Option<String>,
}

/// The simulator each actor runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvSection {
    /// cartpole, savnav, audionav, objnav, vln; or external (a simulator of its own
    /// behind the `Simulator` service, declared in `env.external`).
    pub task: TaskKind,
    /// House size preset: tiny, small, medium, large.
    pub house: String,
    /// Training scenes (of the train split).
    pub num_scenes: usize,
    /// Sensors and privileged fields.
    pub obs: ObsConfig,
    /// Navigation task settings (step limit, success distance, sound duration, ...).
    pub task_config: TaskConfig,
    /// CartPole settings (step limit).
    pub cartpole: CartPoleConfig,
    /// Where the actors' envs run: `embedded` (each actor's own simulator) or
    /// `remote` (`Simulator` services, e.g. `descrl-sim serve` or a Python
    /// simulator; their observation spec must be the one this section describes).
    pub backend: EnvBackend,
    /// Addresses (`host:port` or `http://host:port`) of the `Simulator` servers when
    /// `backend = "remote"`: actor i steps `remote[i % len]` (with
    /// `servers_per_actor = k`: `remote[(i·k + j) % len]`, j < k), unless its own
    /// `--sim` flags name its servers.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub remote: Vec<String>,
    /// How many of `remote` each actor steps (its envs are theirs together; with two
    /// or more, `actor.overlap_steps` overlaps their steps with inference).
    pub servers_per_actor: usize,
    /// `task = "external"`: what its servers observe and how many actions they take.
    #[serde(skip_serializing_if = "ExternalSection::is_empty")]
    pub external: ExternalSection,
}

/// A simulator outside this project (`env.task = "external"`, `env.backend =
/// "remote"`): what its `Simulator` servers must answer at connect. The learner builds
/// the network from it without a server; each actor checks its servers against it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExternalSection {
    /// The task name the servers give (`SpecResponse.task`), e.g. `miniworld`.
    pub name: String,
    /// Discrete actions `0..num_actions`.
    pub num_actions: u32,
    /// The observation fields, in the order the servers send them.
    pub fields: Vec<ExternalField>,
}

/// One observation field of an external simulator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalField {
    /// The name the network reads it by (`rgb` `[H, W, 3]` u8 and `depth` `[H, W, 1]`
    /// f32 feed the navigation policy's visual encoder).
    pub name: String,
    /// u8, f32 or i64.
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl ExternalSection {
    fn is_empty(&self) -> bool {
        *self == ExternalSection::default()
    }

    /// The observation spec the servers must have.
    pub fn spec(&self) -> ObsSpec {
        ObsSpec {
            fields: self
                .fields
                .iter()
                .map(|f| FieldSpec::new(&f.name, &f.shape, f.dtype, false, "external simulator"))
                .collect(),
        }
    }

    /// Name, action count and fields, each in its bounds.
    fn validate(&self) -> Result<(), ConfigError> {
        let e = "env.external";
        if self.name.is_empty() || self.name.len() > 128 {
            return Err(bad(
                &format!("{e}.name"),
                format!("{:?}", self.name),
                "the task name the Simulator servers give, 1 to 128 characters",
            ));
        }
        if !(1..=1024).contains(&self.num_actions) {
            return Err(bad(
                &format!("{e}.num_actions"),
                self.num_actions,
                "must be in 1..=1024 (discrete actions)",
            ));
        }
        if self.fields.is_empty() || self.fields.len() > 64 {
            return Err(bad(
                &format!("{e}.fields"),
                self.fields.len(),
                "list 1 to 64 fields: { name, dtype, shape }",
            ));
        }
        for (i, f) in self.fields.iter().enumerate() {
            let at = format!("{e}.fields[{i}]");
            if f.name.is_empty() || f.name.len() > 64 {
                return Err(bad(
                    &format!("{at}.name"),
                    format!("{:?}", f.name),
                    "1 to 64 characters",
                ));
            }
            if self.fields[..i].iter().any(|g| g.name == f.name) {
                return Err(bad(
                    &format!("{at}.name"),
                    &f.name,
                    "is listed twice; field names are unique",
                ));
            }
            let elems = f.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
            if f.shape.is_empty()
                || f.shape.len() > 4
                || f.shape.contains(&0)
                || elems.is_none_or(|n| n > 1 << 24)
            {
                return Err(bad(
                    &format!("{at}.shape"),
                    format!("{:?}", f.shape),
                    "1 to 4 dims, each >= 1, at most 2^24 elements per env",
                ));
            }
        }
        Ok(())
    }
}

/// Where an actor's envs run (`env.backend`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvBackend {
    /// The actor's own vector env (`descrl-sim` in process).
    #[default]
    Embedded,
    /// `descrl.v1.Simulator` servers, stepped over gRPC.
    Remote,
}

/// The agent network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelSection {
    /// `mlp` (vector observations, e.g. CartPole: separate actor and critic MLPs,
    /// tanh, orthogonal init as CleanRL) or `policy` (the DescRL navigation policy).
    pub kind: ModelKind,
    /// Hidden widths of the MLPs (kind = mlp).
    pub hidden: Vec<i64>,
    /// Preset of the navigation policy (kind = policy): savi (= paper), av_nav, tiny.
    pub preset: String,
    /// Fields changed on top of the preset, as a nested table, e.g.
    /// `[model.preset_overrides.memory]` / `memory_size = 1`.
    pub preset_overrides: toml::Table,
    /// Full policy config; replaces the preset when given.
    pub policy: Option<PolicyConfig>,
    /// Device of the learner's copy: cpu, cuda, cuda:N. Actors always act on CPU.
    pub device: String,
}

/// PPO + λ·CE hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoSection {
    /// Discount γ.
    pub gamma: f32,
    /// GAE λ.
    pub gae_lambda: f32,
    /// Surrogate clip ε.
    pub clip: f32,
    /// Clip the value loss around the behaviour values with the same ε.
    pub clip_value: bool,
    pub value_coef: f32,
    /// Weight of the entropy bonus (at the start, with `entropy_schedule = "linear"`).
    pub entropy_coef: f32,
    /// `constant`, or `linear`: the entropy bonus's weight goes from `entropy_coef` at
    /// the start to `entropy_coef_final` at `run.total_env_steps` (explore early, act
    /// decisively late).
    pub entropy_schedule: Schedule,
    /// The entropy bonus's weight at `run.total_env_steps` (`entropy_schedule =
    /// "linear"`).
    pub entropy_coef_final: f32,
    /// λ of the action-description CE loss (paper: 0.1); 0 turns it off.
    pub ce_coef: f32,
    /// Weight of each other auxiliary task's loss (`model...aux.tasks`, paper
    /// Table 5): `L = L_RL + λ·L_CE + aux_coef·Σ L_aux + goal_coef·L_goal`.
    pub aux_coef: f32,
    /// Weight of the goal descriptor's losses (location MSE + category CE on audible
    /// steps, SAVi), when the network has one.
    pub goal_coef: f32,
    /// Adam learning rate at the start.
    pub lr: f64,
    /// `constant`, or `linear` (annealed to 0 at `run.total_env_steps`).
    pub lr_schedule: Schedule,
    pub adam_eps: f64,
    /// Global gradient-norm clip; 0 turns it off.
    pub max_grad_norm: f64,
    /// Passes over each batch.
    pub epochs: usize,
    /// Minibatches per pass. With a GRU the split is over env sequences.
    pub minibatches: usize,
    /// Normalise advantages per minibatch.
    pub normalize_advantages: bool,
    /// KL guard: no more minibatch steps in an update once the policy's approximate
    /// KL from where the update began exceeds this (0: always run `epochs`).
    pub target_kl: f64,
    /// Rewards are multiplied by this before GAE, so the critic learns returns of
    /// this scale (the value clip ε is in these units); episode returns are reported
    /// unscaled.
    pub reward_scale: f32,
    /// Decoupled PPO (Hilton et al. 2021, "Batch size-invariance for policy
    /// optimization"): the ratio is clipped around the policy at the update's start
    /// (the proximal policy), not around the lagged actors' policy, and each step's
    /// term is weighted by π_start / π_actor (truncated at `max_is_weight`), which
    /// corrects for the lag. The value clip is then around the values at the
    /// update's start as well. Off: classic PPO on the actors' policy and values.
    pub decoupled: bool,
    /// Truncation of the decoupled objective's importance weights π_start / π_actor.
    pub max_is_weight: f64,
}

/// What every actor does (the learner hands this config to actors at Register).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorSection {
    /// Envs each actor steps together (N of its segments).
    pub num_envs: usize,
    /// Simulator threads per actor.
    pub env_threads: usize,
    /// T: steps per segment.
    pub segment_steps: u32,
    /// Torch intra-op threads for inference.
    pub torch_threads: i32,
    /// Segments the actor may send per policy version (0: no limit). Each new
    /// version adds this much credit, banked up to twice as much (one update of
    /// look-ahead, so acting overlaps learning); with none left the actor waits for
    /// the next version. Keeps fast envs from flooding the learner with segments that
    /// would go stale; with A actors, `segments_per_update / A` (rounded up) makes
    /// the actors send what the learner uses.
    pub max_segments_per_version: u32,
    /// With remote envs on two or more `Simulator` servers (`env.servers_per_actor`),
    /// choose one server's next actions while the others step, instead of stepping
    /// all and then thinking. It pays where the servers have cores of their own
    /// (other hosts): each group's inference costs nearly what the whole batch's
    /// does, so with the servers on the actor's own cores it can be slower (README).
    /// Runs with descriptions step every env at once (the labeler sees every env at
    /// the same step).
    pub overlap_steps: bool,
}

/// The learner's loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    /// Segments per PPO update (batch = this × T × N).
    pub segments_per_update: usize,
    /// Segments older than this many policy versions are dropped (counted, reason
    /// `stale`).
    pub max_policy_lag: u64,
    /// Ingest queue bound; actors block (back-pressure) when it is full.
    pub queue_capacity: usize,
    /// Largest N an actor may register with.
    pub max_envs: u32,
    /// Checkpoint every this many updates (and at the end); 0: only at the end.
    pub checkpoint_every: u64,
    /// Checkpoints kept.
    pub keep_checkpoints: usize,
    /// Torch intra-op threads for the update.
    pub torch_threads: i32,
    /// Collapse warning: the learner warns (and counts
    /// `descrl_collapse_warnings_total`) when π(STOP) at episode starts stays above
    /// this for `collapse_updates` updates in a row; 0 turns it off.
    pub collapse_stop_prob: f64,
    pub collapse_updates: u64,
    /// Registered actors at most; past it `Register` forgets actors idle for
    /// `actor_expiry_s` first, and refuses (RESOURCE_EXHAUSTED, counted) if none is.
    pub max_actors: usize,
    /// An actor with no open stream that sent no segment for this long (seconds) may
    /// be forgotten to make room.
    pub actor_expiry_s: f64,
    /// gRPC streams (PushSegments + WatchWeights) one registered actor may hold open
    /// at once (an actor uses 2).
    pub max_streams_per_actor: usize,
    /// HTTP/2 streams one connection may open at once.
    pub grpc_max_streams_per_connection: u32,
    /// Largest request of `Register`, `Health` and `WatchWeights`, bytes (segments:
    /// 256 MiB).
    pub grpc_small_request_bytes: usize,
    /// Longest a `Register` or `Health` request may take to arrive, seconds.
    pub grpc_unary_timeout_s: f64,
    /// HTTP/2 keep-alive: ping interval and the wait for its answer, seconds.
    pub grpc_keepalive_s: f64,
    /// Late labels (labels-only segments, `descrl.late_labels`) kept for the next
    /// update, in labelled steps; past it the oldest are dropped (counted).
    pub late_label_capacity: usize,
}

/// Periodic evaluation (navigation tasks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSection {
    /// Evaluate every this many updates (and at the end); 0 turns it off.
    pub every: u64,
    /// Episodes per split.
    pub episodes: usize,
    /// Splits to evaluate on: val, test.
    pub splits: Vec<Split>,
    /// Scenes per split.
    pub num_scenes: usize,
    /// Pick the most likely action instead of sampling.
    pub greedy: bool,
    /// Envs stepped together.
    pub num_envs: usize,
    /// `heard` or `unheard` clips (default: unheard, the clips no training episode
    /// plays; the paper's Heard and Unheard columns).
    pub sounds: Option<SoundSplit>,
}

/// The agent network's kind (`model.kind`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Separate actor and critic MLPs over one vector observation (CartPole).
    #[default]
    Mlp,
    /// The DescRL navigation policy (`model.preset`, `model.policy`).
    Policy,
}

/// How a weight changes over a run (`ppo.lr_schedule`, `ppo.entropy_schedule`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// The start value throughout.
    #[default]
    Constant,
    /// Linear from the start value at step 0 to the end value at
    /// `run.total_env_steps`.
    Linear,
}

impl Schedule {
    /// The value at `progress` (the share of the run done, in [0, 1]).
    pub fn at(self, start: f64, end: f64, progress: f64) -> f64 {
        match self {
            Schedule::Constant => start,
            Schedule::Linear => start + (end - start) * progress,
        }
    }
}

/// Which windows the teacher describes (paper §3.3).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// No descriptions: plain PPO.
    #[default]
    None,
    /// P-DescRL: the past k+1 frames and actions.
    Past,
    /// F-DescRL: the next k+1 frames along the shortest path (oracle).
    Future,
    /// PF-DescRL: past and future.
    PastFuture,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::None => "none",
            Variant::Past => "past",
            Variant::Future => "future",
            Variant::PastFuture => "past_future",
        }
    }

    /// Whether its windows hold frames along the oracle's path ahead (F-, PF-DescRL).
    pub fn uses_future(self) -> bool {
        matches!(self, Variant::Future | Variant::PastFuture)
    }
}

/// The description path (paper §3.3): what windows the actors send to the teacher,
/// how often, and how long a segment waits for its labels. λ is `ppo.ce_coef`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DescrlSection {
    /// none, past, future, past_future.
    pub variant: Variant,
    /// Window of k+1 frames (paper: k+1 = 20 on SAVNav).
    pub k: usize,
    /// Label every this many steps of each env (1: every step).
    pub label_stride: u32,
    /// A finished segment waits at most this long for its labels, then ships with
    /// the missing ones masked.
    pub label_deadline_ms: u64,
    /// Label requests in flight per actor; beyond this a window is not sent (masked,
    /// counted) so the actor never waits on the teacher.
    pub max_in_flight: usize,
    /// Top-k soft targets asked per token (knowledge distillation: L_CE against the
    /// teacher's distributions); 0: hard targets only.
    pub soft_top_k: u32,
    /// The teacher's gRPC address (an actor's `--teacher` overrides it).
    pub teacher: String,
    /// Keep what a label needs (its step's observation and recurrent state) when its
    /// segment ships before the answer, and ship the answer when it comes, as a
    /// labels-only segment the learner trains L_CE on: no label the teacher gives is
    /// lost to the deadline.
    pub late_labels: bool,
    /// How long such a step waits for its answer after its segment shipped (ms).
    pub late_label_ms: u64,
}

impl Default for DescrlSection {
    fn default() -> Self {
        DescrlSection {
            variant: Variant::None,
            k: 9,
            label_stride: 4,
            label_deadline_ms: 500,
            max_in_flight: 256,
            soft_top_k: 0,
            teacher: "http://127.0.0.1:50061".into(),
            late_labels: true,
            late_label_ms: 30_000,
        }
    }
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            name: "run".into(),
            seed: 1,
            total_env_steps: 500_000,
            init_from: None,
        }
    }
}

impl Default for EnvSection {
    fn default() -> Self {
        EnvSection {
            task: TaskKind::CartPole,
            house: "tiny".into(),
            num_scenes: 50,
            obs: ObsConfig::default(),
            task_config: TaskConfig::default(),
            cartpole: CartPoleConfig::default(),
            backend: EnvBackend::Embedded,
            remote: Vec::new(),
            servers_per_actor: 1,
            external: ExternalSection::default(),
        }
    }
}

impl Default for ModelSection {
    fn default() -> Self {
        ModelSection {
            kind: ModelKind::Mlp,
            hidden: vec![64, 64],
            preset: "tiny".into(),
            preset_overrides: toml::Table::new(),
            policy: None,
            device: "cpu".into(),
        }
    }
}

impl Default for PpoSection {
    /// CleanRL's `ppo.py` defaults.
    fn default() -> Self {
        PpoSection {
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            clip_value: true,
            value_coef: 0.5,
            entropy_coef: 0.01,
            entropy_schedule: Schedule::Constant,
            entropy_coef_final: 0.0,
            ce_coef: 0.0,
            aux_coef: 0.1,
            goal_coef: 1.0,
            lr: 2.5e-4,
            lr_schedule: Schedule::Linear,
            adam_eps: 1e-5,
            max_grad_norm: 0.5,
            epochs: 4,
            minibatches: 4,
            normalize_advantages: true,
            target_kl: 0.0,
            reward_scale: 1.0,
            decoupled: false,
            max_is_weight: 2.0,
        }
    }
}

impl Default for ActorSection {
    fn default() -> Self {
        ActorSection {
            num_envs: 2,
            env_threads: 1,
            segment_steps: 128,
            torch_threads: 1,
            max_segments_per_version: 0,
            overlap_steps: false,
        }
    }
}

impl Default for LearnerSection {
    fn default() -> Self {
        LearnerSection {
            segments_per_update: 2,
            max_policy_lag: 2,
            queue_capacity: 4,
            max_envs: 256,
            checkpoint_every: 100,
            keep_checkpoints: 3,
            torch_threads: 1,
            collapse_stop_prob: 0.5,
            collapse_updates: 10,
            max_actors: 64,
            actor_expiry_s: 300.0,
            max_streams_per_actor: 4,
            grpc_max_streams_per_connection: 16,
            grpc_small_request_bytes: 64 << 10,
            grpc_unary_timeout_s: 10.0,
            grpc_keepalive_s: 20.0,
            late_label_capacity: 4096,
        }
    }
}

impl Default for EvalSection {
    fn default() -> Self {
        EvalSection {
            every: 0,
            episodes: 50,
            splits: vec![Split::Val],
            num_scenes: 10,
            greedy: false,
            num_envs: 8,
            sounds: None,
        }
    }
}

impl RunConfig {
    /// Parses TOML text and validates it.
    pub fn from_toml(text: &str) -> Result<RunConfig, ConfigError> {
        Self::from_toml_with(text, &[])
    }

    /// Parses TOML text, applies `key.path=value` overrides (values in TOML syntax;
    /// a bare word is taken as a string), and validates.
    pub fn from_toml_with(text: &str, overrides: &[String]) -> Result<RunConfig, ConfigError> {
        let mut value: toml::Table =
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        for arg in overrides {
            apply_override(&mut value, arg)?;
        }
        check_depth(&value, "", 0)?;
        let config: RunConfig = toml::Value::Table(value)
            .try_into()
            .map_err(|e: toml::de::Error| field_error(&e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Reads and parses a config file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<RunConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_toml_with(&text, overrides).map_err(|e| match e {
            ConfigError::Parse(m) => ConfigError::Parse(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// The config as TOML (what the learner hands actors, and stores in checkpoints).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a RunConfig always serialises")
    }

    /// The policy config of `model.kind = policy`: `model.policy`, else the preset.
    pub fn policy_config(&self) -> Result<PolicyConfig, ConfigError> {
        if let Some(p) = &self.model.policy {
            return Ok(p.clone());
        }
        let mut preset = PolicyConfig::preset(&self.model.preset).map_err(|_| {
            bad(
                "model.preset",
                &self.model.preset,
                "allowed are savi (= paper), av_nav, tiny",
            )
        })?;
        if self.env.task == TaskKind::External {
            // The presets are sized for the embedded tasks' 4 actions.
            preset.num_actions = i64::from(self.env.external.num_actions);
        }
        if self.model.preset_overrides.is_empty() {
            return Ok(preset);
        }
        let mut table = toml::Table::try_from(&preset)
            .map_err(|e| ConfigError::Parse(format!("model preset: {e}")))?;
        merge(&mut table, &self.model.preset_overrides);
        toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| {
                ConfigError::Parse(format!("model.preset_overrides: {e}"))
            })
    }

    /// The house of the run's scenes.
    pub fn house(&self) -> Result<HouseConfig, ConfigError> {
        HouseConfig::preset(&self.env.house).map_err(|_| {
            bad(
                "env.house",
                &self.env.house,
                "allowed are tiny, small, medium, large",
            )
        })
    }

    /// The vector env of actor `actor_index` (train split, auto-reset).
    pub fn vec_env_config(&self, actor_index: u64) -> VecEnvConfig {
        VecEnvConfig {
            task: self.env.task,
            num_envs: self.actor.num_envs,
            threads: self.actor.env_threads,
            seed: descrl_sim::rng::mix_seed(self.run.seed, 1000 + actor_index),
            split: Split::Train,
            num_scenes: self.env.num_scenes,
            auto_reset: true,
            sounds: None,
            obs: self.env.obs.clone(),
        }
    }

    /// The embedded vector env of actor `actor_index`, as [`RunConfig::vec_env_config`]
    /// describes it, in the run's house.
    pub fn vec_env(&self, actor_index: u64) -> anyhow::Result<descrl_sim::vec_env::VecEnv> {
        Ok(descrl_sim::vec_env::VecEnv::new(
            self.vec_env_config(actor_index),
            self.house()?,
            self.env.task_config.clone(),
            self.env.cartpole,
        )?)
    }

    /// Checks every value; the error names the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_external()?;
        self.validate_ppo()?;
        self.validate_actor_learner()?;
        if self.run.total_env_steps == 0 {
            return Err(bad("run.total_env_steps", 0, "must be >= 1"));
        }
        self.validate_model()?;
        self.validate_env()?;
        self.validate_descrl()?;
        self.validate_il()?;
        self.validate_aux()?;
        self.validate_eval()
    }

    fn validate_ppo(&self) -> Result<(), ConfigError> {
        let p = &self.ppo;
        let unit = |field: &str, v: f32| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(bad(field, v, "must lie in [0, 1]"))
            }
        };
        let non_negative = |field: &str, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(bad(field, v, "must be a finite number >= 0"))
            }
        };
        unit("ppo.gamma", p.gamma)?;
        unit("ppo.gae_lambda", p.gae_lambda)?;
        if !(p.clip > 0.0 && p.clip < 1.0) {
            return Err(bad("ppo.clip", p.clip, "must lie in (0, 1)"));
        }
        non_negative("ppo.value_coef", p.value_coef)?;
        non_negative("ppo.entropy_coef", p.entropy_coef)?;
        non_negative("ppo.entropy_coef_final", p.entropy_coef_final)?;
        non_negative("ppo.ce_coef", p.ce_coef)?;
        non_negative("ppo.aux_coef", p.aux_coef)?;
        non_negative("ppo.goal_coef", p.goal_coef)?;
        if !(p.lr.is_finite() && p.lr > 0.0) {
            return Err(bad("ppo.lr", p.lr, "must be > 0"));
        }
        if !(p.adam_eps.is_finite() && p.adam_eps > 0.0) {
            return Err(bad("ppo.adam_eps", p.adam_eps, "must be > 0"));
        }
        if !(p.max_grad_norm.is_finite() && p.max_grad_norm >= 0.0) {
            return Err(bad(
                "ppo.max_grad_norm",
                p.max_grad_norm,
                "must be >= 0 (0: off)",
            ));
        }
        if !(p.target_kl.is_finite() && p.target_kl >= 0.0) {
            return Err(bad("ppo.target_kl", p.target_kl, "must be >= 0 (0: off)"));
        }
        if !(p.reward_scale.is_finite() && p.reward_scale > 0.0) {
            return Err(bad("ppo.reward_scale", p.reward_scale, "must be > 0"));
        }
        if !(p.max_is_weight.is_finite() && p.max_is_weight >= 1.0) {
            return Err(bad("ppo.max_is_weight", p.max_is_weight, "must be >= 1"));
        }
        if p.epochs == 0 {
            return Err(bad("ppo.epochs", 0, "must be >= 1"));
        }
        if p.minibatches == 0 {
            return Err(bad("ppo.minibatches", 0, "must be >= 1"));
        }
        Ok(())
    }

    /// The actors' and the learner's sizes, and the batch they make against
    /// `ppo.minibatches`. Long: one independent check per field, each with its message.
    fn validate_actor_learner(&self) -> Result<(), ConfigError> {
        let p = &self.ppo;
        let a = &self.actor;
        if a.num_envs == 0 || a.num_envs > self.learner.max_envs as usize {
            return Err(bad(
                "actor.num_envs",
                a.num_envs,
                &format!(
                    "must lie in 1..={} (learner.max_envs)",
                    self.learner.max_envs
                ),
            ));
        }
        if a.env_threads == 0 {
            return Err(bad("actor.env_threads", 0, "must be >= 1"));
        }
        if a.segment_steps == 0 {
            return Err(bad("actor.segment_steps", 0, "must be >= 1"));
        }
        if a.torch_threads < 1 {
            return Err(bad("actor.torch_threads", a.torch_threads, "must be >= 1"));
        }
        let l = &self.learner;
        if l.segments_per_update == 0 {
            return Err(bad("learner.segments_per_update", 0, "must be >= 1"));
        }
        if l.queue_capacity == 0 {
            return Err(bad("learner.queue_capacity", 0, "must be >= 1"));
        }
        if l.keep_checkpoints == 0 {
            return Err(bad("learner.keep_checkpoints", 0, "must be >= 1"));
        }
        if l.max_actors == 0 {
            return Err(bad("learner.max_actors", 0, "must be >= 1"));
        }
        if !(l.actor_expiry_s.is_finite() && l.actor_expiry_s > 0.0) {
            return Err(bad(
                "learner.actor_expiry_s",
                l.actor_expiry_s,
                "must be a finite number of seconds > 0",
            ));
        }
        for (field, v) in [
            ("learner.grpc_unary_timeout_s", l.grpc_unary_timeout_s),
            ("learner.grpc_keepalive_s", l.grpc_keepalive_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(field, v, "must be a finite number of seconds > 0"));
            }
        }
        if l.grpc_max_streams_per_connection < 2 {
            return Err(bad(
                "learner.grpc_max_streams_per_connection",
                l.grpc_max_streams_per_connection,
                "must be >= 2",
            ));
        }
        if l.grpc_small_request_bytes < 1024 {
            return Err(bad(
                "learner.grpc_small_request_bytes",
                l.grpc_small_request_bytes,
                "must be >= 1024 (a Register request is up to ~1 KiB)",
            ));
        }
        if l.max_streams_per_actor < 2 {
            return Err(bad(
                "learner.max_streams_per_actor",
                l.max_streams_per_actor,
                "must be >= 2 (an actor pushes segments and watches weights)",
            ));
        }
        if l.torch_threads < 1 {
            return Err(bad(
                "learner.torch_threads",
                l.torch_threads,
                "must be >= 1",
            ));
        }
        let batch = self.batch_steps();
        if batch < p.minibatches {
            return Err(bad(
                "ppo.minibatches",
                p.minibatches,
                &format!("must be <= the batch of {batch} steps"),
            ));
        }
        if !(0.0..=1.0).contains(&l.collapse_stop_prob) {
            return Err(bad(
                "learner.collapse_stop_prob",
                l.collapse_stop_prob,
                "must lie in [0, 1] (0: off)",
            ));
        }
        if l.collapse_updates == 0 {
            return Err(bad("learner.collapse_updates", 0, "must be >= 1"));
        }
        Ok(())
    }

    /// The network's kind against the task, the policy's own checks, the device.
    fn validate_model(&self) -> Result<(), ConfigError> {
        match self.model.kind {
            ModelKind::Mlp => {
                if self.model.hidden.is_empty() || self.model.hidden.iter().any(|&h| h < 1) {
                    return Err(bad(
                        "model.hidden",
                        format!("{:?}", self.model.hidden),
                        "needs one or more widths >= 1",
                    ));
                }
            }
            ModelKind::Policy => {
                if self.env.task == TaskKind::CartPole {
                    return Err(bad(
                        "model.kind",
                        "policy",
                        "the navigation policy needs a navigation task; use mlp for cartpole",
                    ));
                }
                let pc = self.policy_config()?;
                pc.validate()
                    .map_err(|e| bad("model.policy", "(see message)", &e.to_string()))?;
            }
        }
        self.model
            .device
            .parse::<descrl_model::DeviceSpec>()
            .map_err(|_| {
                bad(
                    "model.device",
                    &self.model.device,
                    "allowed are cpu, cuda, cuda:N",
                )
            })?;
        Ok(())
    }

    /// `env.task = "external"` and its `env.external` table, before anything that
    /// builds on its spec (the network).
    fn validate_external(&self) -> Result<(), ConfigError> {
        if self.env.task == TaskKind::External {
            if self.env.backend != EnvBackend::Remote {
                return Err(bad(
                    "env.backend",
                    "embedded",
                    "task = \"external\" runs in Simulator servers of its own: set env.backend = \"remote\"",
                ));
            }
            self.env.external.validate()?;
        } else if !self.env.external.is_empty() {
            return Err(bad(
                "env.external",
                "(set)",
                "is read only with env.task = \"external\"; set that, or drop env.external",
            ));
        }
        Ok(())
    }

    /// The house, the task's values, the sensors, the scene count, the servers.
    fn validate_env(&self) -> Result<(), ConfigError> {
        self.house()?;
        self.env
            .task_config
            .validate()
            .map_err(|e| bad("env.task_config", "(see message)", &e.to_string()))?;
        // The camera's and the audio's settings, named as the config spells them.
        self.env.obs.sensors.validate().map_err(|e| match e {
            descrl_sim::SimError::InvalidConfig {
                field,
                value,
                allowed,
            } => bad(&format!("env.obs.sensors.{field}"), value, &allowed),
            e => bad("env.obs.sensors", "(see message)", &e.to_string()),
        })?;
        if self.env.num_scenes == 0 {
            return Err(bad("env.num_scenes", 0, "must be >= 1"));
        }
        if self.env.backend == EnvBackend::Embedded && !self.env.remote.is_empty() {
            return Err(bad(
                "env.remote",
                format!("{:?}", self.env.remote),
                "is read only with env.backend = \"remote\"; set that, or drop env.remote",
            ));
        }
        if !(1..=64).contains(&self.env.servers_per_actor) {
            return Err(bad(
                "env.servers_per_actor",
                self.env.servers_per_actor,
                "must be in 1..=64",
            ));
        }
        if let Some(a) = self
            .env
            .remote
            .iter()
            .find(|a| a.is_empty() || a.len() > 256)
        {
            return Err(bad(
                "env.remote",
                format!("{a:?}"),
                "each entry must be a host:port of 1 to 256 characters",
            ));
        }
        Ok(())
    }

    fn validate_eval(&self) -> Result<(), ConfigError> {
        if self.eval.every > 0 {
            if self.eval.episodes == 0 {
                return Err(bad("eval.episodes", 0, "must be >= 1 when eval.every > 0"));
            }
            if self.eval.num_envs == 0 {
                return Err(bad("eval.num_envs", 0, "must be >= 1"));
            }
            if !self.env.task.is_navigation() {
                return Err(bad(
                    "eval.every",
                    self.eval.every,
                    "evaluation on episode sets needs an embedded navigation task; use 0 for cartpole and external",
                ));
            }
        }
        Ok(())
    }
}

impl RunConfig {
    /// Auxiliary tasks and the goal descriptor learn from privileged fields (the
    /// point goal, the goal category, the geodesic distance) or the spectrogram.
    fn validate_aux(&self) -> Result<(), ConfigError> {
        if self.model.kind != ModelKind::Policy {
            return Ok(());
        }
        let pc = self.policy_config()?;
        let privileged = self.env.obs.privileged;
        for task in &pc.aux.tasks {
            use descrl_model::aux_heads::AuxTask;
            let needs_privileged = matches!(
                task,
                AuxTask::Progress | AuxTask::GoalLocation | AuxTask::GoalCategory
            );
            if needs_privileged && !privileged {
                return Err(bad(
                    "model.preset_overrides.aux.tasks",
                    task.name(),
                    "learns from privileged fields: set env.obs.privileged = true",
                ));
            }
            if *task == AuxTask::NextSpectrogram && !self.env.obs.sensors.spectrogram {
                return Err(bad(
                    "model.preset_overrides.aux.tasks",
                    task.name(),
                    "needs env.obs.sensors.spectrogram = true",
                ));
            }
        }
        if pc.goal_descriptor.enabled && self.ppo.goal_coef > 0.0 && !privileged {
            return Err(bad(
                "model.preset_overrides.goal_descriptor.enabled",
                true,
                "its losses need the point goal and category: set env.obs.privileged = true (or ppo.goal_coef = 0)",
            ));
        }
        Ok(())
    }

    /// Imitation: weights ≥ 0, β in [0, 1], and the oracle's actions to learn from.
    fn validate_il(&self) -> Result<(), ConfigError> {
        let il = &self.il;
        for (field, v) in [("il.coef", il.coef), ("il.rl_coef", il.rl_coef)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(field, v, "must be a finite number >= 0"));
            }
        }
        for (field, v) in [("il.beta", il.beta), ("il.beta_final", il.beta_final)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(field, v, "must lie in [0, 1]"));
            }
        }
        let iota = il.inflection_weight;
        if !(iota.is_finite() && iota >= 1.0) {
            return Err(bad(
                "il.inflection_weight",
                iota,
                "must be a finite number >= 1 (1 = every step weighs the same; VLN-CE uses 3.2)",
            ));
        }
        if il.enabled() || il.beta > 0.0 || il.beta_final > 0.0 {
            let what = if il.enabled() { "il.coef" } else { "il.beta" };
            if !self.env.task.is_navigation() {
                return Err(bad(
                    what,
                    "> 0",
                    "needs a navigation task with an oracle (savnav, audionav, objnav, vln)",
                ));
            }
            if !self.env.obs.privileged {
                return Err(bad(
                    what,
                    "> 0",
                    "needs the oracle's actions: set env.obs.privileged = true",
                ));
            }
        }
        Ok(())
    }

    /// β, the share of the actors' steps the oracle takes, for weights of
    /// `policy_version` (the linear schedule reaches `il.beta_final` at
    /// `run.total_env_steps`, counted in updates of the configured batch).
    pub fn il_beta(&self, policy_version: u64) -> f64 {
        let progress = (policy_version as f64 * self.batch_steps() as f64
            / self.run.total_env_steps.max(1) as f64)
            .min(1.0);
        self.il
            .beta_schedule
            .at(self.il.beta, self.il.beta_final, progress)
    }

    /// Env steps of one update's batch: segments per update × envs × segment steps.
    pub fn batch_steps(&self) -> usize {
        self.learner.segments_per_update * self.actor.num_envs * self.actor.segment_steps as usize
    }

    /// How the actors mix in the oracle for weights of `policy_version`: None when β
    /// is 0 there (the policy acts alone).
    pub fn oracle_mix(&self, policy_version: u64) -> Option<crate::rollout::OracleMix> {
        let beta = self.il_beta(policy_version);
        (beta > 0.0).then_some(crate::rollout::OracleMix { beta })
    }

    /// With a description variant: a navigation policy with an ADPredictor, λ > 0,
    /// and the RGB, depth and semantic sensors the teacher reads.
    fn validate_descrl(&self) -> Result<(), ConfigError> {
        let d = &self.descrl;
        if d.variant == Variant::None {
            return Ok(());
        }
        let v = d.variant.name();
        if self.model.kind != ModelKind::Policy {
            return Err(bad(
                "descrl.variant",
                v,
                "needs model.kind = policy (descriptions are of navigation)",
            ));
        }
        if !self.policy_config()?.ad_predictor.enabled {
            return Err(bad(
                "descrl.variant",
                v,
                "needs model.preset_overrides.ad_predictor.enabled = true",
            ));
        }
        if self.ppo.ce_coef <= 0.0 {
            return Err(bad(
                "descrl.variant",
                v,
                "needs ppo.ce_coef (λ) > 0, e.g. 0.1 as in the paper",
            ));
        }
        let s = &self.env.obs.sensors;
        if !(s.rgb && s.depth && s.semantic) {
            return Err(bad(
                "descrl.variant",
                v,
                "needs env.obs.sensors rgb, depth and semantic on (the teacher's frames)",
            ));
        }
        if !(1..=63).contains(&d.k) {
            return Err(bad(
                "descrl.k",
                d.k,
                "must lie in 1..=63 (window of k+1 frames)",
            ));
        }
        if d.label_stride == 0 {
            return Err(bad("descrl.label_stride", 0, "must be >= 1"));
        }
        if d.soft_top_k > 20 {
            return Err(bad("descrl.soft_top_k", d.soft_top_k, "must lie in 0..=20"));
        }
        if d.max_in_flight == 0 {
            return Err(bad("descrl.max_in_flight", 0, "must be >= 1"));
        }
        if d.late_label_ms > 600_000 {
            return Err(bad(
                "descrl.late_label_ms",
                d.late_label_ms,
                "must lie in 0..=600000 (10 minutes)",
            ));
        }
        if !(d.teacher.starts_with("http://") || d.teacher.starts_with("https://")) {
            return Err(bad(
                "descrl.teacher",
                &d.teacher,
                "must be an http:// or https:// address",
            ));
        }
        Ok(())
    }
}

/// Copies `over` into `base`, table by table.
fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

/// How deep tables may nest in a run config: the deepest real key is 4 deep
/// (`model.preset_overrides.memory.memory_size`); the TOML reader refuses a config
/// nested about 80 deep, so a deeper one (from `--set` keys or `model.preset_overrides`)
/// would be accepted here, then refused by every actor reading the learner's copy.
const MAX_DEPTH: usize = 16;

/// Refuses tables nested deeper than [`MAX_DEPTH`], naming the first key too deep.
fn check_depth(table: &toml::Table, path: &str, depth: usize) -> Result<(), ConfigError> {
    for (k, v) in table {
        let key = if path.is_empty() {
            k.clone()
        } else {
            format!("{path}.{k}")
        };
        if depth + 1 > MAX_DEPTH {
            return Err(bad(
                &key.chars().take(200).collect::<String>(),
                "(a table)",
                &format!("tables nest at most {MAX_DEPTH} deep in a run config"),
            ));
        }
        match v {
            toml::Value::Table(t) => check_depth(t, &key, depth + 1)?,
            toml::Value::Array(items) => {
                for item in items {
                    if let toml::Value::Table(t) = item {
                        check_depth(t, &key, depth + 1)?;
                    }
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// Sets `a.b.c = value` in a TOML table, creating tables on the way.
fn apply_override(root: &mut toml::Table, arg: &str) -> Result<(), ConfigError> {
    let err = |reason: &str| ConfigError::Override {
        arg: arg.to_string(),
        reason: reason.to_string(),
    };
    let (key, raw) = arg
        .split_once('=')
        .ok_or_else(|| err("expected key.path=value, e.g. ppo.lr=3e-4"))?;
    let parts: Vec<&str> = key.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(err("empty part in the key path"));
    }
    let raw = raw.trim();
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let mut table = root;
    for part in &parts[..parts.len() - 1] {
        let entry = table
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry
            .as_table_mut()
            .ok_or_else(|| err(&format!("`{part}` is a value, not a table")))?;
    }
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip() {
        let c = RunConfig::default();
        c.validate().unwrap();
        let back = RunConfig::from_toml(&c.to_toml()).unwrap();
        assert_eq!(back, c);
    }

    /// Found by the `config` fuzz target: a `--set` key 100 tables deep was accepted,
    /// and the config's own TOML (what the learner hands its actors) did not read back.
    #[test]
    fn a_config_nested_too_deep_is_refused_by_name_and_a_real_depth_is_not() {
        let deep = format!("model.preset_overrides.{}x=1", "m.".repeat(100));
        let e = RunConfig::from_toml_with("", &[deep])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.preset_overrides.m.m") && e.contains("at most 16 deep"),
            "{e}"
        );
        let ok = RunConfig::from_toml_with(
            "[model]\nkind = \"policy\"\n[env]\ntask = \"savnav\"\n",
            &["model.preset_overrides.memory.memory_size=4".into()],
        )
        .unwrap();
        assert!(RunConfig::from_toml(&ok.to_toml()).is_ok());
    }

    #[test]
    fn an_aux_task_without_its_fields_is_refused_by_name() {
        let over = [
            "env.task=\"savnav\"".to_string(),
            "model.kind=\"policy\"".to_string(),
            "env.obs.privileged=false".to_string(),
            "model.preset_overrides.aux.tasks=[\"goal_location\"]".to_string(),
            "eval.every=0".to_string(),
        ];
        let e = RunConfig::from_toml_with("", &over)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("model.preset_overrides.aux.tasks") && e.contains("privileged"),
            "{e}"
        );
    }

    #[test]
    fn imitation_needs_the_oracles_actions_and_beta_follows_its_schedule() {
        let vln = |extra: &[&str]| {
            let mut over: Vec<String> = [
                "env.task=\"vln\"",
                "model.kind=\"policy\"",
                "model.preset=\"seq2seq\"",
                "env.obs.sensors.rgb=true",
                "env.obs.sensors.depth=true",
                "env.obs.privileged=true",
                "eval.every=0",
                "il.coef=1.0",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            over.extend(extra.iter().map(|s| s.to_string()));
            RunConfig::from_toml_with("", &over)
        };
        vln(&[]).unwrap();
        let e = vln(&["env.obs.privileged=false"]).unwrap_err().to_string();
        assert!(
            e.contains("il.coef") && e.contains("env.obs.privileged"),
            "{e}"
        );
        let e = vln(&["il.beta=1.5"]).unwrap_err().to_string();
        assert!(e.contains("il.beta") && e.contains("[0, 1]"), "{e}");
        let e = vln(&["il.inflection_weight=0.5"]).unwrap_err().to_string();
        assert!(
            e.contains("il.inflection_weight") && e.contains(">= 1"),
            "{e}"
        );
        let e = RunConfig::from_toml_with("", &["il.coef=1.0".to_string()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("il.coef") && e.contains("navigation task"),
            "{e}"
        );
        // DAgger's β from 1 to 0 over the run, counted in updates of the batch.
        let c = vln(&[
            "il.beta=1.0",
            "il.beta_final=0.0",
            "il.beta_schedule=\"linear\"",
            "run.total_env_steps=10240",
            "actor.num_envs=8",
            "actor.segment_steps=64",
            "learner.segments_per_update=2",
        ])
        .unwrap();
        assert_eq!(c.il_beta(0), 1.0);
        assert!((c.il_beta(5) - 0.5).abs() < 1e-12);
        assert_eq!(c.il_beta(10), 0.0);
        assert_eq!(c.il_beta(99), 0.0);
        assert!(c.oracle_mix(10).is_none(), "β = 0: the policy acts alone");
        // PPO alone by default.
        assert!(!RunConfig::default().il.enabled());
        assert_eq!(RunConfig::default().il.rl_weight(), 1.0);
    }

    #[test]
    fn unknown_field_is_named() {
        let e = RunConfig::from_toml("[ppo]\nlearning_rate = 1e-3\n").unwrap_err();
        let m = e.to_string();
        assert!(m.contains("learning_rate"), "{m}");
        assert!(m.contains("lr"), "lists the allowed fields: {m}");
    }

    #[test]
    fn bad_values_name_the_field() {
        for (text, field) in [
            ("[ppo]\ngamma = 1.5\n", "ppo.gamma"),
            ("[learner]\nmax_actors = 0\n", "learner.max_actors"),
            (
                "[learner]\ngrpc_unary_timeout_s = 0.0\n",
                "learner.grpc_unary_timeout_s",
            ),
            (
                "[learner]\ngrpc_small_request_bytes = 10\n",
                "learner.grpc_small_request_bytes",
            ),
            ("[learner]\nactor_expiry_s = -1.0\n", "learner.actor_expiry_s"),
            (
                "[learner]\nmax_streams_per_actor = 1\n",
                "learner.max_streams_per_actor",
            ),
            ("[ppo]\nlr_schedule = \"cosine\"\n", "ppo.lr_schedule"),
            (
                "[ppo]\nentropy_schedule = \"step\"\n",
                "ppo.entropy_schedule",
            ),
            (
                "[ppo]\nentropy_coef_final = -0.1\n",
                "ppo.entropy_coef_final",
            ),
            ("[actor]\nnum_envs = 0\n", "actor.num_envs"),
            ("[model]\nkind = \"cnn\"\n", "model.kind"),
            ("[env]\nhouse = \"huge\"\n", "env.house"),
            ("[env]\nbackend = \"cloud\"\n", "env.backend"),
            ("[env]\nremote = [\"127.0.0.1:1\"]\n", "env.remote"),
            (
                "[env]\nbackend = \"remote\"\nremote = [\"\"]\n",
                "env.remote",
            ),
            (
                "[learner]\nsegments_per_update = 0\n",
                "learner.segments_per_update",
            ),
            (
                "[env.obs.sensors]\nspectrogram = true\n[env.obs.sensors.audio]\near_azimuth_deg = 200\n",
                "env.obs.sensors.audio.ear_azimuth_deg",
            ),
            (
                "[env.obs.sensors]\ndepth = true\n[env.obs.sensors.camera]\nresolution = 4\n",
                "env.obs.sensors.camera.resolution",
            ),
        ] {
            let m = RunConfig::from_toml(text).unwrap_err().to_string();
            assert!(m.contains(field), "{text}: {m}");
        }
    }

    #[test]
    fn an_external_task_gives_its_declared_spec_and_actions_and_misuses_are_refused() {
        let file =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/miniworld.toml");
        let c = RunConfig::load(&file, &[]).unwrap();
        assert_eq!(c.env.task, TaskKind::External);
        assert_eq!(crate::num_actions(&c), 3);
        let spec = crate::obs_spec(&c);
        let fields: Vec<_> = spec
            .fields
            .iter()
            .map(|f| (f.name.as_str(), f.dtype, f.shape.clone()))
            .collect();
        assert_eq!(
            fields,
            [
                ("depth", DType::F32, vec![60, 80, 1]),
                ("rgb", DType::U8, vec![60, 80, 3])
            ]
        );
        // The learner builds the network from the declared spec alone.
        let agent = crate::Agent::new(&c, &spec, 3, tch::Device::Cpu).unwrap();
        assert!(agent.ad_dims().is_none());
        let load = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            RunConfig::load(&file, &sets)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default()
        };
        for (sets, field) in [
            (&["env.backend=\"embedded\"", "env.remote=[]"][..], "env.backend"),
            (&["eval.every=10"], "eval.every"),
            (&["env.external.num_actions=0"], "env.external.num_actions"),
            (&["env.external.name=\"\""], "env.external.name"),
            (
                &["env.external.fields=[{name=\"rgb\",dtype=\"u8\",shape=[0,4,3]}]"],
                "env.external.fields[0].shape",
            ),
            (
                &["env.external.fields=[{name=\"rgb\",dtype=\"u8\",shape=[4,4,3]},{name=\"rgb\",dtype=\"f32\",shape=[1]}]"],
                "env.external.fields[1].name",
            ),
            (&["env.external.fields=[]"], "env.external.fields"),
            (&["il.coef=1.0", "env.obs.privileged=true"], "il.coef"),
        ] {
            let m = load(sets);
            assert!(m.contains(&format!("`{field}`")), "{sets:?}: {m:?}");
        }
        // A dtype the wire does not have is a parse error naming the choices.
        let m = load(&["env.external.fields=[{name=\"x\",dtype=\"f16\",shape=[1]}]"]);
        assert!(m.contains("f16") && m.contains("u8"), "{m}");
        // The table is read only by the external task.
        let m = RunConfig::from_toml("[env]\ntask = \"savnav\"\n[env.external]\nname = \"x\"\n")
            .unwrap_err()
            .to_string();
        assert!(m.contains("`env.external`"), "{m}");
    }

    #[test]
    fn remote_envs_take_every_variant() {
        // Whether the servers offer F-DescRL's look-ahead is the actor's check at start
        // (SpecResponse.look_ahead), not the config's.
        let file =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/pdescrl-tiny.toml");
        for variant in ["none", "past", "future", "past_future"] {
            let overrides = [
                "env.backend=\"remote\"".to_string(),
                "env.remote=[\"127.0.0.1:50071\"]".to_string(),
                format!("descrl.variant=\"{variant}\""),
            ];
            let c = RunConfig::load(&file, &overrides).unwrap_or_else(|e| panic!("{variant}: {e}"));
            assert_eq!(c.env.backend, EnvBackend::Remote);
            assert_eq!(c.env.remote, ["127.0.0.1:50071"]);
        }
    }

    #[test]
    fn a_closed_set_names_the_field_and_what_is_allowed_on_one_line() {
        for (text, start) in [
            (
                "[ppo]\nlr_schedule = \"cosine\"\n",
                "config: field `ppo.lr_schedule`: unknown variant `cosine`, expected `constant` or `linear`",
            ),
            (
                "[model]\nkind = \"cnn\"\n",
                "config: field `model.kind`: unknown variant `cnn`, expected `mlp` or `policy`",
            ),
        ] {
            let m = RunConfig::from_toml(text).unwrap_err().to_string();
            assert_eq!(m, start, "{text}");
        }
    }

    #[test]
    fn preset_overrides_change_only_what_they_name() {
        let c = RunConfig::from_toml(
            "[env]\ntask = \"savnav\"\n[model]\nkind = \"policy\"\npreset = \"tiny\"\n\
             [model.preset_overrides.memory]\nmemory_size = 1\n",
        )
        .unwrap();
        let p = c.policy_config().unwrap();
        let mut want = PolicyConfig::tiny();
        want.memory.memory_size = 1;
        assert_eq!(p, want);
        let e = RunConfig::from_toml(
            "[env]\ntask = \"savnav\"\n[model]\nkind = \"policy\"\n\
             [model.preset_overrides.memory]\nsize = 1\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("size"), "{e}");
    }

    #[test]
    fn overrides_apply_before_validation() {
        let c = RunConfig::from_toml_with(
            "",
            &[
                "ppo.lr=1e-3".into(),
                "run.name=abc".into(),
                "actor.num_envs=8".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.ppo.lr, 1e-3);
        assert_eq!(c.run.name, "abc");
        assert_eq!(c.actor.num_envs, 8);
        let e = RunConfig::from_toml_with("", &["ppo.gamma=2".into()]).unwrap_err();
        assert!(e.to_string().contains("ppo.gamma"));
        let e = RunConfig::from_toml_with("", &["nonsense".into()]).unwrap_err();
        assert!(e.to_string().contains("key.path=value"));
    }
}
