//! The agent network as the actor and the learner use it: one forward over a
//! `[T, B, ...]` block of observations, whatever the network.
//!
//! - `mlp`: vector observations (CartPole's `state`): separate actor and critic MLPs
//!   with tanh and orthogonal init (gain √2, actor head 0.01, critic head 1), as
//!   CleanRL's `ppo.py`.
//! - `policy`: the DescRL navigation policy of `descrl-model` — GRU memory (AV-Nav)
//!   replayed over the segment from its start state, or the SMT with memory size 1
//!   (SAVi stage 1). SMT memory > 1 needs cached embeddings of earlier steps, which
//!   segments do not carry yet: refused with a message.
//!
//! Weights travel as safetensors bytes ([`Agent::weights_bytes`]), every variable by
//! its dotted name, so a Python reader sees the same names.

use std::collections::BTreeMap;

use descrl_model::aux_heads::AuxTask;
use descrl_model::memory::MemoryKind;
use descrl_model::obs::ObsTensors;
use descrl_model::policy::{Policy, PolicyInput, PolicyOutput};
use descrl_model::PolicyConfig;
use descrl_sim::obs::{DType, FieldSpec, ObsSpec};
use safetensors::tensor::{Dtype as StDtype, TensorView};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::config::RunConfig;

/// Name of the GRU state in segments' `initial_state`: `[N, layers, hidden]` f32.
pub const GRU_STATE: &str = "gru_h";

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
    /// Builds the run's network for observations `spec` on `device`, seeded.
    pub fn new(
        config: &RunConfig,
        spec: &ObsSpec,
        num_actions: i64,
        device: Device,
    ) -> Result<Agent> {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let net = match config.model.kind.as_str() {
            "mlp" => {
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
            _ => {
                let pc: PolicyConfig = config.policy_config().map_err(|e| AgentError::Config {
                    field: "model".into(),
                    reason: e.to_string(),
                })?;
                if pc.memory.kind == MemoryKind::Smt && pc.memory.memory_size != 1 {
                    return Err(AgentError::Config {
                        field: "model.policy.memory.memory_size".into(),
                        reason: format!(
                            "{} with the SMT: segments carry raw observations only, so the \
                             learner can replay memory size 1 (SAVi stage 1); larger memories \
                             need the stage-2 embedding cache, not built yet. Use 1, or \
                             memory.kind = gru",
                            pc.memory.memory_size
                        ),
                    });
                }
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
            Net::Nav(p) if p.config.memory.kind == MemoryKind::Gru => {
                let h = p.initial_state(1, Device::Cpu).expect("gru state");
                let s = h.size();
                vec![FieldSpec::new(
                    GRU_STATE,
                    &[s[0] as usize, s[2] as usize],
                    DType::F32,
                    false,
                    "GRU hidden state before the segment's first step [layers, hidden]",
                )]
            }
            _ => Vec::new(),
        }
    }

    /// A zero recurrent state `[L, B, H]` for `batch` envs, if the network has one.
    pub fn initial_state(&self, batch: i64) -> Option<Tensor> {
        match &self.net {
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
                let out = match p.config.memory.kind {
                    MemoryKind::Gru => {
                        let h0 = h0.ok_or_else(|| AgentError::Config {
                            field: "initial_state".into(),
                            reason: "the GRU policy needs a start state".into(),
                        })?;
                        let any = obs
                            .fields
                            .values()
                            .next()
                            .ok_or_else(|| AgentError::Config {
                                field: "observations".into(),
                                reason: "no fields".into(),
                            })?;
                        let (t, b) = (any.size()[0], any.size()[1]);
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
                };
                Ok(Forward {
                    logits: out.logits.shallow_clone(),
                    values: out.value.shallow_clone(),
                    hidden: out.hidden.as_ref().map(|h| h.shallow_clone()),
                    policy: Some(out),
                })
            }
        }
    }

    /// The ADPredictor's CE against `targets [n, L]` (PAD-padded word ids, EOS
    /// included) for samples where `sample_mask [n]` is true — or, with `soft`
    /// (`[n, L, K]` ids and probabilities), against the teacher's top-k
    /// distributions (knowledge distillation); None without an ADPredictor.
    pub fn description_ce(
        &self,
        fwd: &Forward,
        targets: &Tensor,
        sample_mask: &Tensor,
        soft: Option<(&Tensor, &Tensor)>,
    ) -> Result<Option<Tensor>> {
        let Some(logits) = self.description_logits(fwd, targets, true)? else {
            return Ok(None);
        };
        Ok(Some(match soft {
            Some((ids, probs)) => descrl_model::loss::ce_soft(&logits, ids, probs, sample_mask),
            None => descrl_model::loss::ce_hard(&logits, targets, sample_mask),
        }))
    }

    /// The ADPredictor's teacher-forced next-word logits `[n, L, V]` for `targets
    /// [n, L]` (`train`: with dropout); None without an ADPredictor.
    pub fn description_logits(
        &self,
        fwd: &Forward,
        targets: &Tensor,
        train: bool,
    ) -> Result<Option<Tensor>> {
        match (&self.net, &fwd.policy) {
            (Net::Nav(p), Some(out)) if p.ad_predictor.is_some() => {
                Ok(Some(p.describe_logits(out, targets, train)?))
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
        let loaded = safetensors_to_tensors(bytes)?;
        let map: BTreeMap<&str, &Tensor> = loaded.iter().map(|(n, t)| (n.as_str(), t)).collect();
        for (name, var) in &self.vars {
            let t = map
                .get(name.as_str())
                .ok_or_else(|| AgentError::Weights(format!("variable `{name}` missing")))?;
            if t.size() != var.size() {
                return Err(AgentError::Weights(format!(
                    "variable `{name}`: shape {:?}, expected {:?}",
                    t.size(),
                    var.size()
                )));
            }
        }
        tch::no_grad(|| {
            for (name, var) in &self.vars {
                let mut v = var.shallow_clone();
                v.copy_(map[name.as_str()]);
            }
        });
        Ok(())
    }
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
    use descrl_sim::env::CartPoleEnv;

    #[test]
    fn weights_round_trip_and_bad_bytes_change_nothing() {
        let config = RunConfig::default();
        let spec = CartPoleEnv::spec();
        tch::manual_seed(0);
        let a = Agent::new(&config, &spec, 2, Device::Cpu).unwrap();
        tch::manual_seed(1);
        let mut b = Agent::new(&config, &spec, 2, Device::Cpu).unwrap();
        let before = b.weights_bytes().unwrap();
        assert!(b.load_weights_bytes(b"not weights").is_err());
        assert_eq!(b.weights_bytes().unwrap(), before);
        b.load_weights_bytes(&a.weights_bytes().unwrap()).unwrap();
        assert_eq!(b.weights_bytes().unwrap(), a.weights_bytes().unwrap());
    }

    #[test]
    fn smt_memory_above_one_is_refused_with_a_reason() {
        let mut config = RunConfig::default();
        config.env.task = descrl_sim::task::TaskKind::SavNav;
        config.model.kind = "policy".into();
        let mut pc = PolicyConfig::tiny();
        pc.memory.memory_size = 8;
        config.model.policy = Some(pc);
        let spec = ObsSpec { fields: vec![] };
        let e = Agent::new(&config, &spec, 4, Device::Cpu).err().unwrap();
        assert!(e.to_string().contains("memory_size"), "{e}");
    }
}
