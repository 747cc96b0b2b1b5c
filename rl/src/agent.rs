//! The agent network as the actor and the learner use it: one forward over a
//! `[T, B, ...]` block of observations, whatever the network.
//!
//! - `mlp`: vector observations (CartPole's `state`): separate actor and critic MLPs
//!   with tanh and orthogonal init (gain √2, actor head 0.01, critic head 1), as
//!   CleanRL's `ppo.py`.
//! - `policy`: the DescRL navigation policy of `descrl-model` — GRU memory (AV-Nav)
//!   replayed over the segment from its start state, or the SMT (SAVi). With memory
//!   size 1 (SAVi stage 1) every step stands alone. With memory M > 1 (stage 2) the
//!   actor keeps the memory entries of each env's last M - 1 steps
//!   ([`Policy::memory_entries`](descrl_model::policy::Policy::memory_entries)) and
//!   ships them as the segment's start state (`smt_memory`); the learner recomputes the
//!   segment's own entries and runs every step on the M entries up to it, cut at
//!   episode starts. With the encoders frozen (`freeze_encoders`, as SAVi does) the
//!   cached entries are exactly what the learner would compute.
//!
//! Weights travel as safetensors bytes ([`Agent::weights_bytes`]), every variable by
//! its dotted name, so a Python reader sees the same names.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;

use descrl_model::aux_heads::AuxTask;
use descrl_model::memory::MemoryKind;
use descrl_model::obs::ObsTensors;
use descrl_model::policy::{Policy, PolicyInput, PolicyOutput};
use descrl_model::PolicyConfig;
use descrl_sim::obs::{DType, FieldSpec, ObsSpec};
use safetensors::tensor::{Dtype as StDtype, TensorView};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::config::{ModelKind, RunConfig};

/// Name of the GRU state in segments' `initial_state`: `[N, layers, hidden]` f32.
pub const GRU_STATE: &str = "gru_h";

/// Name of the SMT's cached memory in segments' `initial_state`: `[N, M - 1, E]` f32,
/// the memory entries of the env's last M - 1 steps, oldest first (invalid ones
/// zero).
pub const SMT_STATE: &str = "smt_memory";

/// Name of the goal descriptor's episode belief in segments' `initial_state`
/// (`goal_descriptor.belief = "episode"`): `[N, 1, 2 + C + 1]` f32, the goal's location
/// in the episode's start frame, the category belief and whether anything was heard.
pub const BELIEF_STATE: &str = "goal_belief";

/// Why an agent cannot be built or run.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("model: {0}")]
    Model(#[from] descrl_model::ModelError),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("{field}: {reason}")]
    Config { field: String, reason: String },
    #[error("weights: {0}")]
    Weights(String),
}

type Result<T> = std::result::Result<T, AgentError>;

enum Net {
    Mlp {
        input: String,
        actor: nn::Sequential,
        critic: nn::Sequential,
    },
    Nav(Box<Policy>),
}

/// A network, its variables and its device.
pub struct Agent {
    pub vs: nn::VarStore,
    net: Net,
    pub num_actions: i64,
    /// Variable names in a fixed order (sorted), with their tensors.
    vars: Vec<(String, Tensor)>,
}

/// One forward pass over `T·B` samples (time-major: sample `t·B + b`).
pub struct Forward {
    /// `[T·B, A]`.
    pub logits: Tensor,
    /// `[T·B]`.
    pub values: Tensor,
    /// The GRU's state after the last step `[L, B, H]`.
    pub hidden: Option<Tensor>,
    /// The navigation policy's full output (for the ADPredictor's CE).
    pub policy: Option<PolicyOutput>,
}

impl Agent {
    /// The run's network for the observations and actions of its task, on `device`.
    pub fn for_run(config: &RunConfig, device: Device) -> Result<Agent> {
        Agent::new(
            config,
            &crate::obs_spec(config),
            crate::num_actions(config),
            device,
        )
    }

    /// Builds the run's network for observations `spec` on `device`, seeded.
    pub fn new(
        config: &RunConfig,
        spec: &ObsSpec,
        num_actions: i64,
        device: Device,
    ) -> Result<Agent> {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let net = match config.model.kind {
            ModelKind::Mlp => {
                let field = spec
                    .fields
                    .iter()
                    .find(|f| !f.privileged && f.dtype == DType::F32 && f.shape.len() == 1)
                    .ok_or_else(|| AgentError::Config {
                        field: "model.kind".into(),
                        reason: format!(
                            "mlp needs one non-privileged f32 vector field; the spec has {:?}",
                            spec.names()
                        ),
                    })?;
                let in_dim = field.shape[0] as i64;
                Net::Mlp {
                    input: field.name.clone(),
                    actor: mlp(
                        &(&root / "actor"),
                        in_dim,
                        &config.model.hidden,
                        num_actions,
                        0.01,
                    ),
                    critic: mlp(&(&root / "critic"), in_dim, &config.model.hidden, 1, 1.0),
                }
            }
            ModelKind::Policy => {
                let pc: PolicyConfig = config.policy_config().map_err(|e| AgentError::Config {
                    field: "model".into(),
                    reason: e.to_string(),
                })?;
                if pc.num_actions != num_actions {
                    return Err(AgentError::Config {
                        field: "model.policy.num_actions".into(),
                        reason: format!("{} but the task has {num_actions}", pc.num_actions),
                    });
                }
                let policy = Policy::new(&root, &pc, &spec.policy_view())?;
                policy.apply_freezing(&vs);
                Net::Nav(Box::new(policy))
            }
        };
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Agent {
            vs,
            net,
            num_actions,
            vars,
        })
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Per-env recurrent state the segments carry (`[N, ...]` each).
    pub fn state_spec(&self) -> Vec<FieldSpec> {
        match &self.net {
            Net::Nav(p) if p.config.memory.kind.is_recurrent() => {
                let h = p.initial_state(1, Device::Cpu).expect("recurrent state");
                let s = h.size();
                vec![FieldSpec::new(
                    GRU_STATE,
                    &[s[0] as usize, s[2] as usize],
                    DType::F32,
                    false,
                    "GRU hidden state (LSTM: hidden, then cell states) before the segment's \
                     first step [layers (LSTM: 2·layers), hidden]",
                )]
            }
            Net::Nav(p) if p.config.memory.memory_size > 1 && p.belief_state_dim().is_some() => {
                vec![FieldSpec::new(
                    SMT_STATE,
                    &[p.config.memory.memory_size as usize, p.entry_dim() as usize],
                    DType::F32,
                    false,
                    "SMT memory entries of the last M - 1 steps before the segment, then \
                     the goal descriptor's episode belief in the first 2 + C + 1 columns of \
                     row M - 1 (the rest zero) [M, entry]",
                )]
            }
            Net::Nav(p) if p.belief_state_dim().is_some() => vec![FieldSpec::new(
                BELIEF_STATE,
                &[1, p.belief_state_dim().unwrap_or(0) as usize],
                DType::F32,
                false,
                "the goal descriptor's belief before the segment's first step [1, goal \
                 location in the episode's start frame (2), category belief (C), heard (1)]",
            )],
            Net::Nav(p) if p.config.memory.memory_size > 1 => vec![FieldSpec::new(
                SMT_STATE,
                &[
                    p.config.memory.memory_size as usize - 1,
                    p.entry_dim() as usize,
                ],
                DType::F32,
                false,
                "SMT memory entries of the last M - 1 steps before the segment [M - 1, entry]",
            )],
            _ => Vec::new(),
        }
    }

    /// A fresh recurrent state `[L, B, H]` for `batch` envs, if the network has one:
    /// the GRU's zeros, or an SMT memory of M - 1 invalid entries.
    pub fn initial_state(&self, batch: i64) -> Option<Tensor> {
        match &self.net {
            Net::Nav(p) if p.config.memory.memory_size == 1 && p.belief_state_dim().is_some() => {
                let dim = p.belief_state_dim().unwrap_or(0);
                Some(Tensor::zeros([1, batch, dim], (Kind::Float, self.device())))
            }
            Net::Nav(p) if p.config.memory.kind == MemoryKind::Smt => {
                let m = p.config.memory.memory_size;
                // The episode belief rides in one more row.
                let rows = m - 1 + i64::from(p.belief_state_dim().is_some());
                (m > 1).then(|| {
                    Tensor::zeros([rows, batch, p.entry_dim()], (Kind::Float, self.device()))
                })
            }
            Net::Nav(p) => p.initial_state(batch, self.device()),
            Net::Mlp { .. } => None,
        }
    }

    /// Whether the ADPredictor is there to train.
    pub fn has_ad_predictor(&self) -> bool {
        matches!(&self.net, Net::Nav(p) if p.ad_predictor.is_some())
    }

    /// The ADPredictor's vocabulary size and longest description, if it has one.
    pub fn ad_dims(&self) -> Option<(i64, i64)> {
        match &self.net {
            Net::Nav(p) => p.ad_predictor.as_ref().map(|_| {
                (
                    p.config.ad_predictor.vocab_size,
                    p.config.ad_predictor.max_len,
                )
            }),
            Net::Mlp { .. } => None,
        }
    }

    /// What one step's forward pass costs (`descrl_model::flops`); None for the MLP.
    pub fn forward_flops(&self) -> Option<descrl_model::flops::PolicyFlops> {
        match &self.net {
            Net::Nav(p) => Some(p.forward_flops()),
            Net::Mlp { .. } => None,
        }
    }

    /// Runs observations `[T, B, ...]` (GRU: from `h0 [L, B, H]`, resetting where
    /// `not_done [T, B]` is 0).
    pub fn forward(
        &self,
        obs: &ObsTensors,
        h0: Option<&Tensor>,
        not_done: Option<&Tensor>,
        train: bool,
    ) -> Result<Forward> {
        match &self.net {
            Net::Mlp {
                input,
                actor,
                critic,
            } => {
                let x = obs.get(input)?;
                let d = *x.size().last().unwrap_or(&1);
                let x = x.view([-1, d]).to_kind(Kind::Float);
                Ok(Forward {
                    logits: actor.forward(&x),
                    values: critic.forward(&x).squeeze_dim(1),
                    hidden: None,
                    policy: None,
                })
            }
            Net::Nav(p) => {
                let out = self.nav_forward(p, obs, h0, not_done, train)?;
                Ok(Forward {
                    logits: out.logits.shallow_clone(),
                    values: out.value.shallow_clone(),
                    hidden: out.hidden.as_ref().map(|h| h.shallow_clone()),
                    policy: Some(out),
                })
            }
        }
    }

    /// The navigation policy over `[T, B, ...]`: the GRU from `h0`, the SMT over the
    /// segment from its cached memory, or (memory 1) the SMT on each step alone.
    fn nav_forward(
        &self,
        p: &Policy,
        obs: &ObsTensors,
        h0: Option<&Tensor>,
        not_done: Option<&Tensor>,
        train: bool,
    ) -> Result<PolicyOutput> {
        Ok(match p.config.memory.kind {
            MemoryKind::Gru | MemoryKind::Lstm => {
                let h0 = h0.ok_or_else(|| AgentError::Config {
                    field: "initial_state".into(),
                    reason: "a recurrent policy needs a start state".into(),
                })?;
                let (t, b) = leading_dims(obs)?;
                let ones = Tensor::ones([t, b], (Kind::Float, self.device()));
                let nd = not_done.unwrap_or(&ones);
                p.forward(
                    &PolicyInput::Sequence {
                        obs,
                        h0,
                        not_done: nd,
                    },
                    train,
                )?
            }
            MemoryKind::Smt if p.config.memory.memory_size > 1 => {
                let state = h0.ok_or_else(|| AgentError::Config {
                    field: "initial_state".into(),
                    reason: format!(
                        "the SMT with memory {} needs the cached memory ({SMT_STATE})",
                        p.config.memory.memory_size
                    ),
                })?;
                smt_over_segment(p, obs, state, not_done, train)?
            }
            MemoryKind::Smt if p.belief_state_dim().is_some() => {
                let state = h0.ok_or_else(|| AgentError::Config {
                    field: "initial_state".into(),
                    reason: format!("an episode belief needs its state ({BELIEF_STATE})"),
                })?;
                smt_with_belief(p, obs, state, not_done, train)?
            }
            MemoryKind::Smt => {
                let flat = obs.flatten_leading(2);
                let window = ObsTensors {
                    fields: flat
                        .fields
                        .iter()
                        .map(|(k, v)| (k.clone(), v.unsqueeze(1)))
                        .collect::<BTreeMap<_, _>>(),
                };
                let n = window
                    .fields
                    .values()
                    .next()
                    .map(|t| t.size()[0])
                    .unwrap_or(0);
                let mask = Tensor::ones([n, 1], (Kind::Bool, self.device()));
                p.forward(
                    &PolicyInput::Window {
                        obs: &window,
                        mask: &mask,
                    },
                    train,
                )?
            }
        })
    }

    /// The ADPredictor's CE against `targets [n, L]` (PAD-padded word ids, EOS
    /// included) for samples where `sample_mask [n]` is true — or, with `soft`
    /// (`[n, L, K]` ids and probabilities), against the teacher's top-k
    /// distributions (knowledge distillation); None without an ADPredictor.
    ///
    /// The decoder runs on the labelled samples only (in a PPO batch at a label stride
    /// of 8 an eighth), grouped by length: sorted by their number of words, cut into at
    /// most [`CE_GROUPS`] groups of at least [`CE_GROUP_ROWS`] samples, and each group
    /// decoded only as far as its longest description. Positions past a description's
    /// EOS count for nothing and, the decoder being causal, change nothing before them,
    /// so this is the mean over every counted token of one padded pass, without the
    /// padding's work (descriptions average half of a `max_len` of 64).
    pub fn description_ce(
        &self,
        fwd: &Forward,
        targets: &Tensor,
        sample_mask: &Tensor,
        soft: Option<(&Tensor, &Tensor)>,
    ) -> Result<Option<Tensor>> {
        let rows = sample_mask.nonzero().squeeze_dim(1);
        let n = rows.size()[0];
        if n == 0 {
            return Ok(None);
        }
        let targets = targets.index_select(0, &rows);
        let soft = soft.map(|(i, p)| (i.index_select(0, &rows), p.index_select(0, &rows)));
        let mut sum = Tensor::zeros([], (Kind::Float, targets.device()));
        let mut count = Tensor::zeros([], (Kind::Float, targets.device()));
        for (group, len) in length_groups(&targets, soft.as_ref().map(|(_, p)| p)) {
            let words = targets.index_select(0, &group).narrow(1, 0, len);
            let Some(logits) = self.description_logits_rows(
                fwd,
                Some(&rows.index_select(0, &group)),
                &words,
                true,
            )?
            else {
                return Ok(None);
            };
            let every = Tensor::ones([words.size()[0]], (Kind::Bool, words.device()));
            let (s, c) = match &soft {
                Some((ids, probs)) => descrl_model::loss::ce_soft_sum(
                    &logits,
                    &ids.index_select(0, &group).narrow(1, 0, len),
                    &probs.index_select(0, &group).narrow(1, 0, len),
                    &every,
                ),
                None => descrl_model::loss::ce_hard_sum(&logits, &words, &every),
            };
            sum += s;
            count += c;
        }
        Ok(Some(sum / count.clamp_min(1.0)))
    }

    /// The ADPredictor's teacher-forced next-word logits `[n, L, V]` for `targets
    /// [n, L]` (`train`: with dropout); None without an ADPredictor.
    pub fn description_logits(
        &self,
        fwd: &Forward,
        targets: &Tensor,
        train: bool,
    ) -> Result<Option<Tensor>> {
        self.description_logits_rows(fwd, None, targets, train)
    }

    /// [`Agent::description_logits`] for the samples `rows` of `fwd` only (`targets`
    /// holds those samples' words; None: every sample).
    pub fn description_logits_rows(
        &self,
        fwd: &Forward,
        rows: Option<&Tensor>,
        targets: &Tensor,
        train: bool,
    ) -> Result<Option<Tensor>> {
        match (&self.net, &fwd.policy) {
            (Net::Nav(p), Some(out)) if p.ad_predictor.is_some() => {
                Ok(Some(p.describe_logits_rows(out, rows, targets, train)?))
            }
            _ => Ok(None),
        }
    }

    /// Whether the network has SAVi's goal descriptor (with its own losses).
    pub fn has_goal_descriptor(&self) -> bool {
        matches!(&self.net, Net::Nav(p) if p.config.goal_descriptor.enabled)
    }

    /// The auxiliary tasks the network has heads for (paper Table 5).
    pub fn aux_tasks(&self) -> Vec<AuxTask> {
        match &self.net {
            Net::Nav(p) => p.aux.tasks().collect(),
            Net::Mlp { .. } => Vec::new(),
        }
    }

    /// The auxiliary losses of `fwd`'s samples: `targets[task] = (target [n, ..],
    /// mask [n])`.
    pub fn aux_losses(
        &self,
        fwd: &Forward,
        targets: &BTreeMap<AuxTask, (Tensor, Tensor)>,
    ) -> Result<BTreeMap<AuxTask, Tensor>> {
        match (&self.net, &fwd.policy) {
            (Net::Nav(p), Some(out)) => Ok(p.aux.losses_masked(&out.features, targets)?),
            _ => Ok(BTreeMap::new()),
        }
    }

    /// The goal descriptor's (location, category) losses on `fwd`'s samples against
    /// `point_goal [n, 2]`, `goal_category [n]` where `audible [n]`; None without one.
    pub fn goal_losses(
        &self,
        fwd: &Forward,
        point_goal: &Tensor,
        goal_category: &Tensor,
        audible: &Tensor,
    ) -> Option<(Tensor, Tensor)> {
        let pred = fwd.policy.as_ref()?.goal.as_ref()?;
        Some(descrl_model::goal_descriptor::goal_losses(
            pred,
            point_goal,
            goal_category,
            audible,
        ))
    }

    /// The goal descriptor's predictions on observations `[n, ...]` alone (no memory,
    /// no decoder); None without one.
    pub fn goal_prediction(
        &self,
        obs: &ObsTensors,
    ) -> Result<Option<descrl_model::goal_descriptor::GoalPrediction>> {
        match &self.net {
            Net::Nav(p) => Ok(p.goal_prediction(obs)?),
            Net::Mlp { .. } => Ok(None),
        }
    }

    /// The visual encoder's embedding `[n, V]` of observations `[n, ...]`; None
    /// without one.
    pub fn visual_embedding(&self, obs: &ObsTensors) -> Result<Option<Tensor>> {
        match &self.net {
            Net::Nav(p) => Ok(p.visual_embedding(obs)?),
            Net::Mlp { .. } => Ok(None),
        }
    }

    /// The ADPredictor's descriptions (word ids, EOS excluded) of every sample of
    /// `fwd`, decoded with `strategy`; None without an ADPredictor.
    pub fn describe(
        &self,
        fwd: &Forward,
        strategy: &descrl_model::decoding::DecodeStrategy,
    ) -> Result<Option<Vec<Vec<i64>>>> {
        match (&self.net, &fwd.policy) {
            (Net::Nav(p), Some(out)) if p.ad_predictor.is_some() => {
                Ok(Some(tch::no_grad(|| p.describe(out, strategy))?))
            }
            _ => Ok(None),
        }
    }

    /// Every variable, frozen ones included, sorted by name.
    pub fn all_variables(&self) -> Vec<(String, Tensor)> {
        self.vars
            .iter()
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect()
    }

    /// Variables that the optimiser updates (frozen ones excluded), sorted by name.
    pub fn trainable(&self) -> Vec<(String, Tensor)> {
        self.vars
            .iter()
            .filter(|(_, t)| t.requires_grad())
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect()
    }

    /// Every variable as safetensors bytes (f32, CPU).
    pub fn weights_bytes(&self) -> Result<Vec<u8>> {
        tensors_to_safetensors(&self.vars)
    }

    /// Loads safetensors bytes made by [`Agent::weights_bytes`] of the same config.
    /// Nothing is changed unless every variable is there with its shape.
    pub fn load_weights_bytes(&mut self, bytes: &[u8]) -> Result<()> {
        self.load_weights_bytes_keeping(bytes, &[])
    }

    /// [`Agent::load_weights_bytes`], except that the variables named in `keep` stay
    /// as they are (step 2 after PT keeps its fresh RL heads: PT never trains them).
    pub fn load_weights_bytes_keeping(&mut self, bytes: &[u8], keep: &[&str]) -> Result<()> {
        self.load_weights(bytes, keep, false).map(|_| ())
    }

    /// Initialisation from another network's weights (`run.init_from`): as
    /// [`Agent::load_weights_bytes_keeping`], and a layer that `bytes` does not have
    /// at all (no variable under its path: a module this config adds, such as SAVi's
    /// goal descriptor on PT weights made without one) keeps its fresh init. A layer
    /// that is there with a variable missing or of another shape is an error, and
    /// nothing changes. Returns the variables that kept their init for that reason.
    pub fn init_weights_bytes(&mut self, bytes: &[u8], keep: &[&str]) -> Result<Vec<String>> {
        self.load_weights(bytes, keep, true)
    }

    fn load_weights(
        &mut self,
        bytes: &[u8],
        keep: &[&str],
        new_layers: bool,
    ) -> Result<Vec<String>> {
        let loaded = safetensors_to_tensors(bytes)?;
        let map: BTreeMap<&str, &Tensor> = loaded.iter().map(|(n, t)| (n.as_str(), t)).collect();
        let layer = |name: &str| name.rsplit_once('.').map_or("", |(l, _)| l).to_string();
        let file_layers: std::collections::BTreeSet<String> =
            map.keys().map(|n| layer(n)).collect();
        let mut fresh = Vec::new();
        for (name, var) in self
            .vars
            .iter()
            .filter(|(n, _)| !keep.contains(&n.as_str()))
        {
            let Some(t) = map.get(name.as_str()) else {
                if new_layers && !file_layers.contains(&layer(name)) {
                    fresh.push(name.clone());
                    continue;
                }
                return Err(AgentError::Weights(format!("variable `{name}` missing")));
            };
            if t.size() != var.size() {
                return Err(AgentError::Weights(format!(
                    "variable `{name}`: shape {:?}, expected {:?}",
                    t.size(),
                    var.size()
                )));
            }
        }
        tch::no_grad(|| {
            for (name, var) in self
                .vars
                .iter()
                .filter(|(n, _)| !keep.contains(&n.as_str()))
            {
                if let Some(t) = map.get(name.as_str()) {
                    let mut v = var.shallow_clone();
                    v.copy_(t);
                }
            }
        });
        Ok(fresh)
    }
}

/// The `[T, B]` of observations `[T, B, ...]`.
/// At most this many length groups in [`Agent::description_ce`].
pub const CE_GROUPS: i64 = 4;
/// And at least this many samples in each.
pub const CE_GROUP_ROWS: i64 = 64;

/// `targets [n, L]` (and the soft targets' `probs [n, L, K]`) cut into groups of
/// samples of similar length: each group's indices into the n samples and the
/// positions it needs (its longest description, at least 1).
fn length_groups(targets: &Tensor, probs: Option<&Tensor>) -> Vec<(Tensor, i64)> {
    let (n, l) = (targets.size()[0], targets.size()[1]);
    let mut counted = targets.ne(descrl_model::vocab::PAD);
    if let Some(p) = probs {
        counted = counted.logical_or(&p.sum_dim_intlist(2, false, Kind::Float).gt(0.0));
    }
    // A sample's length: one past its last counted position.
    let at = Tensor::arange_start(1, l + 1, (Kind::Int64, targets.device()));
    let len = (counted.to_kind(Kind::Int64) * at.unsqueeze(0)).amax(1, false);
    let (sorted, order) = len.sort(0, false);
    let sorted = Vec::<i64>::try_from(&sorted).unwrap_or_default();
    let groups = (n / CE_GROUP_ROWS).clamp(1, CE_GROUPS);
    (0..groups)
        .map(|g| {
            let (from, to) = (g * n / groups, (g + 1) * n / groups);
            let longest = sorted.get(to as usize - 1).copied().unwrap_or(l);
            (order.narrow(0, from, to - from), longest.clamp(1, l))
        })
        .collect()
}

fn leading_dims(obs: &ObsTensors) -> Result<(i64, i64)> {
    let any = obs
        .fields
        .values()
        .next()
        .ok_or_else(|| AgentError::Config {
            field: "observations".into(),
            reason: "no fields".into(),
        })?;
    Ok((any.size()[0], any.size()[1]))
}

/// The SMT with memory M > 1 over observations `[T, B, ...]` that follow the cached
/// entries `state [M - 1, B, E]`: step t sees the M entries up to and including its
/// own, less those that are invalid or from an earlier episode (`not_done [T, B]` = 0
/// where step t starts a new one). With the goal descriptor's episode belief the state
/// has one more row, `[M, B, E]`: the belief before the segment in the first 2 + C + 1
/// columns of row M - 1. The output's `hidden` is the memory (and the belief) after
/// the last step, in the state's form.
fn smt_over_segment(
    p: &Policy,
    obs: &ObsTensors,
    state: &Tensor,
    not_done: Option<&Tensor>,
    train: bool,
) -> Result<PolicyOutput> {
    let m = p.config.memory.memory_size;
    let e = p.entry_dim();
    let s = state.size();
    let (t, b) = leading_dims(obs)?;
    let belief_dim = p.belief_state_dim();
    let rows = m - 1 + i64::from(belief_dim.is_some());
    if s != [rows, b, e] {
        return Err(AgentError::Config {
            field: format!("initial_state.{SMT_STATE}"),
            reason: format!("shape {s:?}, expected [{rows}, {b}, {e}]"),
        });
    }
    let device = state.device();
    let belief0 = belief_dim.map(|d| state.select(0, m - 1).narrow(1, 0, d));
    let state = state.narrow(0, 0, m - 1);
    let (entries, goal) = p.memory_entries(&obs.flatten_leading(2))?;
    let belief = match &belief0 {
        Some(b0) => Some(p.carried_belief(&entries.view([t, b, e]), not_done, b0)?),
        None => None,
    };
    let seq = Tensor::cat(&[state.to_kind(Kind::Float), entries.view([t, b, e])], 0);
    let valid = p.entry_valid(&seq);
    // Episode number of each position: the cached entries are of the episode the
    // segment starts in (the actor clears them when one ends).
    let starts = match not_done {
        Some(nd) => nd.lt(0.5).to_kind(Kind::Int64),
        None => Tensor::zeros([t, b], (Kind::Int64, device)),
    };
    let episode = Tensor::cat(
        &[
            Tensor::zeros([m - 1, b], (Kind::Int64, device)),
            starts.cumsum(0, Kind::Int64),
        ],
        0,
    );
    let window = seq
        .unfold(0, m, 1)
        .permute([0, 1, 3, 2])
        .reshape([t * b, m, e]);
    let own = episode.narrow(0, m - 1, t).unsqueeze(-1);
    let mask = valid
        .unfold(0, m, 1)
        .logical_and(&episode.unfold(0, m, 1).eq_tensor(&own))
        .reshape([t * b, m]);
    let words = p.encode_instruction(&obs.flatten_leading(2), train)?;
    let v_lc = belief.as_ref().map(|(v, _)| v.view([t * b, -1]));
    let mut out = p.forward_entries_with(&window, &mask, goal, words, v_lc, train)?;
    // What the next step remembers: the last M - 1 entries of the last step's episode.
    let keep = valid.narrow(0, t, m - 1).logical_and(
        &episode
            .narrow(0, t, m - 1)
            .eq_tensor(&episode.select(0, t + m - 2).unsqueeze(0)),
    );
    let memory = seq.narrow(0, t, m - 1).detach() * keep.to_kind(Kind::Float).unsqueeze(-1);
    out.hidden = Some(match belief {
        Some((_, last)) => {
            let row = last
                .detach()
                .constant_pad_nd([0, e - last.size()[1]])
                .unsqueeze(0);
            Tensor::cat(&[memory, row], 0)
        }
        None => memory,
    });
    Ok(out)
}

/// The SMT with memory 1 over observations `[T, B, ...]`, each step alone but for the
/// goal descriptor's belief, carried over the episode from `state [1, B, S]` (cleared
/// where `not_done [T, B]` is 0). The output's `hidden` is the belief after the last
/// step, in the state's form.
fn smt_with_belief(
    p: &Policy,
    obs: &ObsTensors,
    state: &Tensor,
    not_done: Option<&Tensor>,
    train: bool,
) -> Result<PolicyOutput> {
    let (t, b) = leading_dims(obs)?;
    let dim = p.belief_state_dim().unwrap_or(0);
    if state.size() != [1, b, dim] {
        return Err(AgentError::Config {
            field: format!("initial_state.{BELIEF_STATE}"),
            reason: format!("shape {:?}, expected [1, {b}, {dim}]", state.size()),
        });
    }
    let flat = obs.flatten_leading(2);
    let (entries, goal) = p.memory_entries(&flat)?;
    let e = entries.size()[1];
    let (v_lc, last) = p.carried_belief(&entries.view([t, b, e]), not_done, &state.select(0, 0))?;
    let mask = Tensor::ones([t * b, 1], (Kind::Bool, state.device()));
    let words = p.encode_instruction(&flat, train)?;
    let mut out = p.forward_entries_with(
        &entries.unsqueeze(1),
        &mask,
        goal,
        words,
        Some(v_lc.view([t * b, -1])),
        train,
    )?;
    out.hidden = Some(last.unsqueeze(0).detach());
    Ok(out)
}

/// The file beside a checkpoint's weights that says what network they are for.
pub const MODEL_JSON: &str = "model.json";
/// `model.json`'s `format`.
pub const MODEL_FORMAT: &str = "descrl-model/1";

/// What a reader outside Rust needs to rebuild the network of `agent` (the run
/// `config`'s) from its safetensors: the kind, the action count, the observation spec
/// (the privileged fields are marked; the policy never reads them), the per-env state
/// the forward pass starts from, and the resolved network config (`mlp`: input field,
/// hidden widths, tanh; `policy`: the [`PolicyConfig`] with every preset filled in).
/// The bytes of `model.json`, pretty-printed.
pub fn model_json(config: &RunConfig, agent: &Agent) -> Result<Vec<u8>> {
    let cannot = |e: serde_json::Error| AgentError::Config {
        field: "model".into(),
        reason: format!("cannot write the network's description as JSON: {e}"),
    };
    let spec = crate::obs_spec(config);
    let fields = |f: &[FieldSpec]| -> Vec<serde_json::Value> {
        f.iter()
            .map(|f| {
                serde_json::json!({
                    "name": f.name,
                    "shape": f.shape,
                    "dtype": f.dtype,
                    "privileged": f.privileged,
                })
            })
            .collect()
    };
    let mut out = serde_json::json!({
        "format": MODEL_FORMAT,
        "num_actions": agent.num_actions,
        "obs_spec": fields(&spec.fields),
        "state": fields(&agent.state_spec()),
    });
    match &agent.net {
        Net::Mlp { input, .. } => {
            out["kind"] = "mlp".into();
            out["mlp"] = serde_json::json!({
                "input": input,
                "hidden": config.model.hidden,
                "activation": "tanh",
            });
        }
        Net::Nav(p) => {
            out["kind"] = "policy".into();
            out["policy"] = serde_json::to_value(&p.config).map_err(cannot)?;
        }
    }
    serde_json::to_vec_pretty(&out).map_err(cannot)
}

/// Writes [`model_json`] to `dir/model.json` (through a temporary file and a rename).
pub fn write_model_json(dir: &Path, config: &RunConfig, agent: &Agent) -> anyhow::Result<()> {
    let path = dir.join(MODEL_JSON);
    let tmp = dir.join(format!(".{MODEL_JSON}.tmp"));
    std::fs::write(&tmp, model_json(config, agent)?)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))
}

/// Linear layers with tanh between, orthogonal init (gain √2), last layer gain `head`.
fn mlp(p: &nn::Path, input: i64, hidden: &[i64], out: i64, head: f64) -> nn::Sequential {
    let mut seq = nn::seq();
    let mut d = input;
    let lin = |p: nn::Path, i: i64, o: i64, gain: f64| {
        nn::linear(
            p,
            i,
            o,
            nn::LinearConfig {
                ws_init: nn::Init::Orthogonal { gain },
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            },
        )
    };
    for (i, &h) in hidden.iter().enumerate() {
        seq = seq
            .add(lin(p / format!("l{i}"), d, h, 2f64.sqrt()))
            .add_fn(|x| x.tanh());
        d = h;
    }
    seq.add(lin(p / "head", d, out, head))
}

/// Named f32 tensors as safetensors bytes.
pub fn tensors_to_safetensors(vars: &[(String, Tensor)]) -> Result<Vec<u8>> {
    let mut data: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(vars.len());
    for (name, t) in vars {
        let t = t
            .detach()
            .to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .contiguous();
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let numel = t.numel();
        let mut bytes = vec![0u8; numel * 4];
        t.copy_data_u8(&mut bytes, numel);
        data.push((name.clone(), shape, bytes));
    }
    let views = data
        .iter()
        .map(|(n, s, b)| {
            TensorView::new(StDtype::F32, s.clone(), b)
                .map(|v| (n.as_str(), v))
                .map_err(|e| AgentError::Weights(format!("{n}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize(views, None).map_err(|e| AgentError::Weights(e.to_string()))
}

/// Safetensors bytes as named f32 CPU tensors.
pub fn safetensors_to_tensors(bytes: &[u8]) -> Result<Vec<(String, Tensor)>> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| AgentError::Weights(format!("not safetensors: {e}")))?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        if view.dtype() != StDtype::F32 {
            return Err(AgentError::Weights(format!(
                "`{name}`: dtype {:?}, expected F32",
                view.dtype()
            )));
        }
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let t = Tensor::from_data_size(view.data(), &shape, Kind::Float);
        out.push((name, t));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_round_trip_and_bad_bytes_change_nothing() {
        let _torch = descrl_model::fixtures::torch_lock();
        let (a, mut b) = crate::test_configs::two_cartpole_agents();
        let before = b.weights_bytes().unwrap();
        assert!(b.load_weights_bytes(b"not weights").is_err());
        assert_eq!(b.weights_bytes().unwrap(), before);
        b.load_weights_bytes(&a.weights_bytes().unwrap()).unwrap();
        assert_eq!(b.weights_bytes().unwrap(), a.weights_bytes().unwrap());
    }

    fn stage2_config(memory: i64) -> RunConfig {
        crate::test_configs::savnav_tiny(&format!(
            r#"
[env.task_config]
max_steps = 7
[model.preset_overrides]
freeze_encoders = true
[model.preset_overrides.memory]
kind = "smt"
memory_size = {memory}
[model.preset_overrides.goal_descriptor]
enabled = true
[model.preset_overrides.ad_predictor]
enabled = true
[actor]
num_envs = 3
segment_steps = 12
"#
        ))
    }

    /// SAVi stage 2: what the actor computes one step at a time, carrying the cached
    /// memory and clearing it at episode ends, is what the learner computes from the
    /// segment and its start state; the memory changes the output, and entries of an
    /// earlier episode do not.
    #[test]
    fn smt_memory_replayed_by_the_learner_matches_the_actor() {
        let _torch = descrl_model::fixtures::torch_lock();
        let config = stage2_config(5);
        tch::manual_seed(0);
        let agent = Agent::new(&config, &crate::obs_spec(&config), 4, Device::Cpu).unwrap();
        let spec = agent.state_spec();
        assert_eq!(spec.len(), 1);
        assert_eq!(spec[0].name, SMT_STATE);
        let env = config.vec_env(0).unwrap();
        let mut c = crate::rollout::Collector::new(env, 12, 3, &agent);
        let _ = c.collect(&agent, 1, 0).unwrap();
        let seg = c.collect(&agent, 1, 0).unwrap();
        assert!(
            seg.episodes.len() >= 3,
            "episodes of at most 7 steps end inside a 12-step segment"
        );
        let batch = crate::test_configs::one_segment_batch(&seg);
        let h0 = batch.h0.as_ref().expect("smt memory");
        assert_eq!(h0.size(), [4, 3, agent_entry_dim(&agent)]);
        let cached = agent_valid(&agent, h0).sum(Kind::Int64).int64_value(&[]);
        assert!(cached > 0, "the second segment starts with cached entries");
        let replay = forward_no_grad(&agent, &batch, h0);
        let diff = max_gap(&replay.values, &batch.old_values.flatten(0, 1));
        assert!(
            diff < 1e-4,
            "learner's values differ from the actor's by {diff}"
        );
        // The ADPredictor reads the same memory (DescRL on stage 2, as in the paper).
        let (_, max_len) = agent.ad_dims().unwrap();
        let words = Tensor::ones([36, max_len], (Kind::Int64, Device::Cpu));
        let logits = tch::no_grad(|| agent.description_logits(&replay, &words, false))
            .unwrap()
            .unwrap();
        assert_eq!(logits.size()[..2], [36, max_len]);
        assert!(bool::try_from(logits.isfinite().all()).unwrap());
        // Without the cached entries step 0 sees only itself: another output.
        let fresh = agent.initial_state(3).unwrap();
        let alone = forward_no_grad(&agent, &batch, &fresh);
        let first = |f: &Forward| f.values.narrow(0, 0, 3);
        assert!(
            max_gap(&first(&alone), &first(&replay)) > 1e-6,
            "the memory must matter"
        );
        // An episode start cuts the memory: garbage in the cache is not seen by any
        // env whose episode starts at step 0.
        let nd = batch.not_done.copy();
        let _ = nd.get(0).fill_(0.0);
        let noisy = &fresh + Tensor::randn(fresh.size(), (Kind::Float, Device::Cpu));
        let (a, b) = tch::no_grad(|| {
            (
                agent
                    .forward(&batch.obs, Some(&fresh), Some(&nd), false)
                    .unwrap(),
                agent
                    .forward(&batch.obs, Some(&noisy), Some(&nd), false)
                    .unwrap(),
            )
        });
        assert!(a.values.allclose(&b.values, 1e-5, 1e-5, false));
        // A start state of the wrong shape is refused, naming it.
        let bad = Tensor::zeros([2, 3, 5], (Kind::Float, Device::Cpu));
        let e = agent
            .forward(&batch.obs, Some(&bad), Some(&batch.not_done), false)
            .err()
            .unwrap();
        assert!(e.to_string().contains(SMT_STATE), "{e}");
        // And PPO trains on it (the encoders stay as they are: frozen).
        let encoders = |a: &Agent| -> BTreeMap<String, Tensor> {
            a.vs.variables()
                .into_iter()
                .filter(|(n, _)| n.starts_with("encoder."))
                .map(|(n, t)| (n, t.copy()))
                .collect()
        };
        let enc_before = encoders(&agent);
        let mut trainer = crate::ppo::Trainer::new(agent, config);
        let stats = trainer.update(std::slice::from_ref(&seg)).unwrap();
        assert!(stats.policy_loss.is_finite() && stats.value_loss.is_finite());
        let enc_after = encoders(&trainer.agent);
        assert!(!enc_before.is_empty());
        for (name, x) in &enc_before {
            assert!(x.equal(&enc_after[name]), "frozen {name} moved");
        }
    }

    /// SAVi's stage 1 with its goal descriptor's belief over the episode: the belief
    /// the actor carries from step to step (cleared at episode ends) is what the
    /// learner computes again over the segment from its start state, it changes what
    /// the policy does, and PPO trains on it.
    #[test]
    fn episode_belief_replayed_by_the_learner_matches_the_actor() {
        for memory in [1, 4] {
            episode_belief_replayed(memory);
        }
    }

    fn episode_belief_replayed(memory: i64) {
        let _torch = descrl_model::fixtures::torch_lock();
        let config = crate::test_configs::savnav_tiny(&format!(
            r#"
[env.task_config]
max_steps = 7
[model.preset_overrides.memory]
kind = "smt"
memory_size = {memory}
[model.preset_overrides.goal_descriptor]
enabled = true
belief = "episode"
[actor]
num_envs = 3
segment_steps = 12
"#
        ));
        tch::manual_seed(0);
        let agent = Agent::new(&config, &crate::obs_spec(&config), 4, Device::Cpu).unwrap();
        let spec = agent.state_spec();
        assert_eq!(spec.len(), 1);
        let (name, rows) = if memory == 1 {
            (BELIEF_STATE, 1)
        } else {
            (SMT_STATE, memory)
        };
        assert_eq!(spec[0].name, name);
        let env = config.vec_env(0).unwrap();
        let mut c = crate::rollout::Collector::new(env, 12, 3, &agent);
        let _ = c.collect(&agent, 1, 0).unwrap();
        let seg = c.collect(&agent, 1, 0).unwrap();
        assert!(seg.episodes.len() >= 3, "episodes end inside the segment");
        let batch = crate::test_configs::one_segment_batch(&seg);
        let h0 = batch.h0.as_ref().expect("belief state");
        let width = if memory == 1 {
            2 + 21 + 1
        } else {
            agent_entry_dim(&agent)
        };
        assert_eq!(h0.size(), [rows, 3, width]);
        // The belief: the last row's first 2 + C + 1 columns; its heard flag last.
        let heard = h0
            .select(0, rows - 1)
            .select(1, 23)
            .sum(Kind::Float)
            .double_value(&[]);
        assert!(heard > 0.0, "the second segment starts with a belief");
        let replay = forward_no_grad(&agent, &batch, h0);
        let diff = max_gap(&replay.values, &batch.old_values.flatten(0, 1));
        assert!(
            diff < 1e-4,
            "learner's values differ from the actor's by {diff}"
        );
        // Without the carried belief the first step is another: the belief matters.
        let fresh = agent.initial_state(3).unwrap();
        let alone = forward_no_grad(&agent, &batch, &fresh);
        let first = |f: &Forward| f.values.narrow(0, 0, 3);
        let gap = max_gap(&first(&alone), &first(&replay));
        assert!(gap > 1e-6, "the carried belief must matter");
        if memory > 1 {
            // The memory alone cleared, the belief kept: still another first step.
            let only_belief = h0.copy();
            let _ = only_belief.narrow(0, 0, rows - 1).zero_();
            let b = forward_no_grad(&agent, &batch, &only_belief);
            let gap = max_gap(&first(&b), &first(&alone));
            assert!(gap > 1e-6, "the belief row must matter beside the memory");
        }
        let bad = Tensor::zeros([1, 3, 5], (Kind::Float, Device::Cpu));
        let e = agent
            .forward(&batch.obs, Some(&bad), Some(&batch.not_done), false)
            .err()
            .unwrap();
        assert!(e.to_string().contains(name), "{e}");
        let mut trainer = crate::ppo::Trainer::new(agent, config);
        let stats = trainer.update(std::slice::from_ref(&seg)).unwrap();
        assert!(stats.policy_loss.is_finite() && stats.value_loss.is_finite());
    }

    /// L_CE decoded in length groups, each only as far as its longest description, is
    /// the one padded pass over every labelled sample: the same loss and the same
    /// gradients, hard and soft targets, with unlabelled samples left out.
    #[test]
    fn description_ce_in_length_groups_is_the_padded_pass() {
        let _torch = descrl_model::fixtures::torch_lock();
        let config = crate::test_configs::savnav_tiny(
            r#"
[model.preset_overrides.memory]
kind = "smt"
memory_size = 1
[model.preset_overrides.ad_predictor]
enabled = true
max_len = 20
[actor]
num_envs = 14
segment_steps = 12
"#,
        );
        tch::manual_seed(5);
        let agent = Agent::new(&config, &crate::obs_spec(&config), 4, Device::Cpu).unwrap();
        let (vocab, max_len) = agent.ad_dims().unwrap();
        let env = config.vec_env(0).unwrap();
        let mut c = crate::rollout::Collector::new(env, 12, 14, &agent);
        let seg = c.collect(&agent, 1, 0).unwrap();
        let obs = crate::test_configs::one_segment_batch(&seg).obs;
        let n = 168;
        // Descriptions of 1..=max_len words (the last EOS), PAD after; every 7th
        // sample unlabelled: 144 labelled, two groups.
        let mut ids = vec![descrl_model::vocab::PAD; (n * max_len) as usize];
        for i in 0..n {
            let len = 1 + (i * 7919) % max_len;
            for t in 0..len {
                ids[(i * max_len + t) as usize] = 4 + (i + 3 * t) % (vocab - 4);
            }
            ids[(i * max_len + len - 1) as usize] = descrl_model::vocab::EOS;
        }
        let targets = Tensor::from_slice(&ids).view([n, max_len]);
        let have = Tensor::from_slice(&(0..n).map(|i| i % 7 != 3).collect::<Vec<_>>());
        let k = 3;
        let soft_ids =
            (targets.unsqueeze(2) + Tensor::arange(k, (Kind::Int64, Device::Cpu))).remainder(vocab);
        let soft_p = Tensor::rand([n, max_len, k], (Kind::Float, Device::Cpu))
            * targets.ne(descrl_model::vocab::PAD).unsqueeze(2);
        let grads = |loss: Tensor| -> (f64, Vec<Tensor>) {
            for (_, v) in agent.trainable() {
                let mut g = v.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
            }
            loss.backward();
            let g = agent
                .trainable()
                .iter()
                .map(|(_, v)| match v.grad() {
                    g if g.defined() => g.copy(),
                    _ => v.zeros_like(),
                })
                .collect();
            (loss.double_value(&[]), g)
        };
        for soft in [false, true] {
            let fwd = agent.forward(&obs, None, None, true).unwrap();
            let s = soft.then_some((&soft_ids, &soft_p));
            let (grouped, g_grouped) = grads(
                agent
                    .description_ce(&fwd, &targets, &have, s)
                    .unwrap()
                    .unwrap(),
            );
            let fwd = agent.forward(&obs, None, None, true).unwrap();
            let rows = have.nonzero().squeeze_dim(1);
            let pick = |t: &Tensor| t.index_select(0, &rows);
            let logits = agent
                .description_logits_rows(&fwd, Some(&rows), &pick(&targets), true)
                .unwrap()
                .unwrap();
            let every = Tensor::ones([rows.size()[0]], (Kind::Bool, Device::Cpu));
            let padded = match soft {
                true => {
                    descrl_model::loss::ce_soft(&logits, &pick(&soft_ids), &pick(&soft_p), &every)
                }
                false => descrl_model::loss::ce_hard(&logits, &pick(&targets), &every),
            };
            let (padded, g_padded) = grads(padded);
            assert!(
                (grouped - padded).abs() < 1e-5,
                "soft {soft}: {grouped} vs {padded}"
            );
            let mut moved = 0;
            for (a, b) in g_grouped.iter().zip(&g_padded) {
                let scale = b.abs().max().double_value(&[]);
                let d = (a - b).abs().max().double_value(&[]);
                assert!(
                    d <= 1e-4 * scale + 1e-7,
                    "soft {soft}: gradients differ by {d} (scale {scale})"
                );
                moved += usize::from(scale > 0.0);
            }
            assert!(moved > 0, "the CE trains something");
        }
        assert_eq!(length_groups(&targets.narrow(0, 0, 100), None).len(), 1);
        let groups = length_groups(&targets, None);
        assert_eq!(groups.len(), 2);
        assert!(
            groups[0].1 < groups[1].1 && groups[1].1 == max_len,
            "{:?}",
            groups.iter().map(|g| g.1).collect::<Vec<_>>()
        );
    }

    /// The agent over a one-segment batch from start state `h0`, without gradients.
    fn forward_no_grad(agent: &Agent, batch: &crate::ppo::Batch, h0: &Tensor) -> Forward {
        tch::no_grad(|| {
            agent
                .forward(&batch.obs, Some(h0), Some(&batch.not_done), false)
                .unwrap()
        })
    }

    /// The largest absolute difference between `a` and `b`.
    fn max_gap(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    fn agent_entry_dim(a: &Agent) -> i64 {
        match &a.net {
            Net::Nav(p) => p.entry_dim(),
            Net::Mlp { .. } => 0,
        }
    }

    fn agent_valid(a: &Agent, entries: &Tensor) -> Tensor {
        match &a.net {
            Net::Nav(p) => p.entry_valid(entries),
            Net::Mlp { .. } => unreachable!(),
        }
    }
}
