//! PPO + λ·CE on a batch of segments: GAE(γ, λ), the clipped surrogate, the clipped
//! value loss, the entropy bonus, per-minibatch advantage normalisation, global
//! gradient-norm clipping, Adam, a learning-rate schedule, epochs × minibatches.
//!
//! `L = L_clip + c_v·L_V − c_e·H + λ·L_CE`; L_CE counts only steps whose segment
//! carries a label (mask), and is absent when no step has one or the network has no
//! ADPredictor. With a GRU the minibatches are split over env sequences (each replays
//! its whole segment from the shipped start state); otherwise over single steps.

use std::collections::BTreeMap;

use descrl_model::aux_heads::AuxTask;
use descrl_model::obs::{names, ObsTensors};
use descrl_proto::tensor::{to_f32, to_u8, TensorError};
use descrl_proto::v1::Segment;
use descrl_sim::rng::{mix_seed, SimRng};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::adam::{clip_grad_norm, zero_grad, Adam};
use crate::agent::{Agent, AgentError};
use crate::config::{RunConfig, Schedule};

/// Why an update could not run.
#[derive(Debug, thiserror::Error)]
pub enum PpoError {
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error("segment: {0}")]
    Tensor(#[from] TensorError),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("model: {0}")]
    Model(#[from] descrl_model::ModelError),
    #[error("batch: {0}")]
    Batch(String),
}

type Result<T> = std::result::Result<T, PpoError>;

/// One env's T steps, as GAE reads them.
pub struct Trace<'a> {
    pub rewards: &'a [f32],
    pub values: &'a [f32],
    pub terminated: &'a [bool],
    pub truncated: &'a [bool],
    /// V of the cut-off state where `truncated` (optional).
    pub trunc_values: Option<&'a [f32]>,
    /// V(s_T).
    pub bootstrap: f32,
}

/// GAE over one env's T steps. `done_t` cuts the trace after step t; after a
/// terminated step nothing is bootstrapped, after a truncated one `trunc_value_t`
/// (0 when unknown). Returns (advantages, returns).
pub fn gae(tr: &Trace, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let Trace {
        rewards,
        values,
        terminated,
        truncated,
        trunc_values,
        bootstrap,
    } = *tr;
    let t = rewards.len();
    let mut adv = vec![0f32; t];
    let mut next_value = bootstrap;
    let mut last = 0f32;
    for i in (0..t).rev() {
        let (nv, carry) = if terminated[i] {
            (0.0, 0.0)
        } else if truncated[i] {
            (trunc_values.map_or(0.0, |v| v[i]), 0.0)
        } else {
            (next_value, 1.0)
        };
        let delta = rewards[i] + gamma * nv - values[i];
        last = delta + gamma * lambda * carry * last;
        adv[i] = last;
        next_value = values[i];
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// What GAE reads from the config: γ, λ, and the reward scale the critic learns in.
#[derive(Debug, Clone, Copy)]
pub struct GaeParams {
    pub gamma: f32,
    pub lambda: f32,
    pub reward_scale: f32,
}

impl GaeParams {
    pub fn from_config(p: &crate::config::PpoSection) -> GaeParams {
        GaeParams {
            gamma: p.gamma,
            lambda: p.gae_lambda,
            reward_scale: p.reward_scale,
        }
    }
}

/// Segments stacked along the env dimension: every tensor `[T, B, ...]`.
pub struct Batch {
    pub steps: i64,
    pub envs: i64,
    pub obs: ObsTensors,
    pub actions: Tensor,
    pub old_log_probs: Tensor,
    pub old_values: Tensor,
    pub advantages: Tensor,
    pub returns: Tensor,
    /// 0 where the state is reset before the step (the previous step ended an episode).
    pub not_done: Tensor,
    /// Start states `[L, B, H]`: the GRU's, or the SMT's cached memory (L = M - 1).
    pub h0: Option<Tensor>,
    /// Description targets `[T, B, L]` and which steps have one `[T, B]`.
    pub labels: Option<(Tensor, Tensor)>,
    /// Soft targets `[T, B, L, K]` (ids, probabilities), when some segment has them;
    /// steps with only hard labels get them one-hot, padding zero probability.
    pub soft: Option<(Tensor, Tensor)>,
}

/// The k3 estimate (Schulman; what CleanRL logs) of KL(p ‖ q) from `log_r = log q/p`
/// on samples drawn from p: mean of (r − 1) − log r.
fn approx_kl(log_r: &Tensor) -> f64 {
    tch::no_grad(|| {
        ((log_r.exp() - 1.0) - log_r)
            .mean(Kind::Float)
            .double_value(&[])
    })
}

fn wire_to_tch(t: &descrl_proto::v1::Tensor, field: &str, device: Device) -> Result<Tensor> {
    use descrl_sim::obs::DType;
    let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
    let dtype = descrl_proto::tensor::dtype_from_proto(t.dtype)
        .ok_or_else(|| PpoError::Batch(format!("{field}: unknown dtype {}", t.dtype)))?;
    let kind = match dtype {
        DType::U8 => Kind::Uint8,
        DType::F32 => Kind::Float,
        DType::I64 => Kind::Int64,
    };
    descrl_proto::tensor::check_byte_length(t, field)?;
    Ok(Tensor::from_data_size(&t.bytes, &shape, kind).to_device(device))
}

fn required<'a>(
    t: &'a Option<descrl_proto::v1::Tensor>,
    field: &str,
) -> Result<&'a descrl_proto::v1::Tensor> {
    t.as_ref()
        .ok_or_else(|| PpoError::Batch(format!("{field}: missing")))
}

impl Batch {
    /// Builds the batch (GAE per env column, on rewards × `reward_scale`) from
    /// validated segments of equal T.
    pub fn from_segments(
        segments: &[Segment],
        gae_params: GaeParams,
        device: Device,
        with_labels: bool,
    ) -> Result<Batch> {
        let first = segments
            .first()
            .ok_or_else(|| PpoError::Batch("no segments".into()))?;
        let t = first.steps as usize;
        let mut fields: std::collections::BTreeMap<String, Vec<Tensor>> = Default::default();
        let (mut actions, mut logp, mut values, mut adv, mut ret, mut nd) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        let mut h0 = Vec::new();
        let mut label_ids = Vec::new();
        let mut label_mask = Vec::new();
        let mut label_soft = Vec::new();
        let mut envs = 0;
        for seg in segments {
            if seg.steps as usize != t {
                return Err(PpoError::Batch(format!(
                    "segment {} has T = {}, the batch has {t}",
                    seg.segment_id, seg.steps
                )));
            }
            let n = seg.num_envs as usize;
            envs += n;
            for nt in &seg.observations {
                let tensor = nt
                    .tensor
                    .as_ref()
                    .ok_or_else(|| PpoError::Batch(format!("observations.{}: empty", nt.name)))?;
                fields
                    .entry(nt.name.clone())
                    .or_default()
                    .push(wire_to_tch(tensor, &nt.name, device)?);
            }
            let mut r = to_f32(required(&seg.rewards, "rewards")?, "rewards")?;
            if gae_params.reward_scale != 1.0 {
                r.iter_mut().for_each(|x| *x *= gae_params.reward_scale);
            }
            let v = to_f32(required(&seg.values, "values")?, "values")?;
            let term = to_u8(required(&seg.terminated, "terminated")?, "terminated")?;
            let trunc = to_u8(required(&seg.truncated, "truncated")?, "truncated")?;
            let boot = to_f32(
                required(&seg.bootstrap_value, "bootstrap_value")?,
                "bootstrap_value",
            )?;
            let tv = match &seg.truncation_values {
                Some(x) => Some(to_f32(x, "truncation_values")?),
                None => None,
            };
            let mut a_seg = vec![0f32; t * n];
            let mut r_seg = vec![0f32; t * n];
            let mut nd_seg = vec![1f32; t * n];
            for e in 0..n {
                let col = |x: &[f32]| (0..t).map(|i| x[i * n + e]).collect::<Vec<f32>>();
                let colb = |x: &[u8]| (0..t).map(|i| x[i * n + e] != 0).collect::<Vec<bool>>();
                let (te, tr) = (colb(&term), colb(&trunc));
                let tvc = tv.as_ref().map(|x| col(x));
                let (rc, vc) = (col(&r), col(&v));
                let trace = Trace {
                    rewards: &rc,
                    values: &vc,
                    terminated: &te,
                    truncated: &tr,
                    trunc_values: tvc.as_deref(),
                    bootstrap: boot[e],
                };
                let (a, rr) = gae(&trace, gae_params.gamma, gae_params.lambda);
                for i in 0..t {
                    a_seg[i * n + e] = a[i];
                    r_seg[i * n + e] = rr[i];
                    if i > 0 && (te[i - 1] || tr[i - 1]) {
                        nd_seg[i * n + e] = 0.0;
                    }
                }
            }
            let shape = [t as i64, n as i64];
            actions.push(wire_to_tch(
                required(&seg.actions, "actions")?,
                "actions",
                device,
            )?);
            logp.push(wire_to_tch(
                required(&seg.log_probs, "log_probs")?,
                "log_probs",
                device,
            )?);
            values.push(Tensor::from_slice(&v).view(shape).to_device(device));
            adv.push(Tensor::from_slice(&a_seg).view(shape).to_device(device));
            ret.push(Tensor::from_slice(&r_seg).view(shape).to_device(device));
            nd.push(Tensor::from_slice(&nd_seg).view(shape).to_device(device));
            // The one start state the spec allows (GRU state or SMT memory).
            if let Some(s) = seg.initial_state.first() {
                let field = format!("initial_state.{}", s.name);
                let st = s
                    .tensor
                    .as_ref()
                    .ok_or_else(|| PpoError::Batch(format!("{field}: empty")))?;
                // [N, L, H] -> [L, N, H].
                h0.push(wire_to_tch(st, &field, device)?.permute([1, 0, 2]));
            }
            if with_labels {
                let (ids, mask) = match &seg.labels {
                    Some(l) => (
                        l.token_ids
                            .as_ref()
                            .map(|x| wire_to_tch(x, "labels.token_ids", device))
                            .transpose()?,
                        l.mask
                            .as_ref()
                            .map(|x| wire_to_tch(x, "labels.mask", device))
                            .transpose()?,
                    ),
                    None => (None, None),
                };
                label_ids.push(ids);
                label_mask.push(mask);
                let soft = match seg.labels.as_ref().map(|l| (&l.soft_ids, &l.soft_probs)) {
                    Some((Some(i), Some(p))) => Some((
                        wire_to_tch(i, "labels.soft_ids", device)?,
                        wire_to_tch(p, "labels.soft_probs", device)?,
                    )),
                    _ => None,
                };
                label_soft.push(soft);
            }
        }
        let obs = ObsTensors {
            fields: fields
                .into_iter()
                .map(|(k, v)| (k, Tensor::cat(&v, 1)))
                .collect(),
        };
        let mut soft = None;
        let labels = if with_labels && label_ids.iter().any(|x| x.is_some()) {
            // Segments without labels get an all-PAD, all-masked block of the same L.
            let l = label_ids
                .iter()
                .flatten()
                .next()
                .map(|x| x.size()[2])
                .unwrap_or(1);
            let k = label_soft.iter().flatten().next().map(|(i, _)| i.size()[3]);
            let mut ids = Vec::new();
            let mut have = Vec::new();
            let (mut sids, mut sprobs) = (Vec::new(), Vec::new());
            for (((i, m), sf), seg) in label_ids
                .into_iter()
                .zip(label_mask)
                .zip(label_soft)
                .zip(segments)
            {
                let n = seg.num_envs as i64;
                let (i, m) = match (i, m) {
                    (Some(i), Some(m)) => {
                        let m = m.to_kind(Kind::Bool);
                        (i.masked_fill(&m.logical_not(), 0), m)
                    }
                    _ => (
                        Tensor::zeros([t as i64, n, l], (Kind::Int64, device)),
                        Tensor::zeros([t as i64, n, l], (Kind::Bool, device)),
                    ),
                };
                if let Some(k) = k {
                    let (si, sp) = match sf {
                        Some((si, sp)) => (si, sp * m.unsqueeze(3).to_kind(Kind::Float)),
                        None => {
                            // One-hot from the hard targets, in slot 0 of K.
                            let si = i.unsqueeze(3).repeat([1, 1, 1, k]);
                            let sp = Tensor::zeros([t as i64, n, l, k], (Kind::Float, device));
                            sp.narrow(3, 0, 1)
                                .copy_(&m.unsqueeze(3).to_kind(Kind::Float));
                            (si, sp)
                        }
                    };
                    sids.push(si);
                    sprobs.push(sp);
                }
                have.push(m.any_dim(2, false));
                ids.push(i);
            }
            if k.is_some() {
                soft = Some((Tensor::cat(&sids, 1), Tensor::cat(&sprobs, 1)));
            }
            Some((Tensor::cat(&ids, 1), Tensor::cat(&have, 1)))
        } else {
            None
        };
        Ok(Batch {
            steps: t as i64,
            envs: envs as i64,
            obs,
            actions: Tensor::cat(&actions, 1),
            old_log_probs: Tensor::cat(&logp, 1),
            old_values: Tensor::cat(&values, 1),
            advantages: Tensor::cat(&adv, 1),
            returns: Tensor::cat(&ret, 1),
            not_done: Tensor::cat(&nd, 1),
            h0: if h0.is_empty() {
                None
            } else {
                Some(Tensor::cat(&h0, 1))
            },
            labels,
            soft,
        })
    }

    /// Number of steps in the batch.
    pub fn len(&self) -> i64 {
        self.steps * self.envs
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What one update did (means over its minibatches).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// L_CE, when some step had a label.
    pub ce_loss: Option<f64>,
    /// Each auxiliary task's loss (paper Table 5), by name.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub aux_losses: BTreeMap<String, f64>,
    /// The goal descriptor's location MSE and category CE, when it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_location_loss: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_category_loss: Option<f64>,
    /// Approximate KL and the fraction of clipped ratios, measured from the policy
    /// the ratio is clipped around: the actors' (classic PPO) or the one at the
    /// update's start (`ppo.decoupled`).
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub grad_norm: f64,
    pub explained_variance: f64,
    /// What a collapse into STOP looks like (navigation only): the policy's mean
    /// π(STOP) at the first step of episodes, and over every step, before the
    /// update's steps (the weights the actors acted with, up to lag).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_prob_start: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stop_prob: Option<f64>,
    /// Scales the critic and the advantages work at: mean and standard deviation of
    /// the GAE returns, and the standard deviation of the raw advantages.
    #[serde(default)]
    pub return_mean: f64,
    #[serde(default)]
    pub return_std: f64,
    #[serde(default)]
    pub advantage_std: f64,
    /// Mean and standard deviation of the values the actors acted with.
    #[serde(default)]
    pub value_mean: f64,
    #[serde(default)]
    pub value_std: f64,
    /// Epochs begun, minibatch steps taken, and whether the KL guard
    /// (`ppo.target_kl`) ended the update early; the KL from the policy at the start
    /// of the update where the guard last measured it.
    #[serde(default)]
    pub epochs_run: u64,
    #[serde(default)]
    pub minibatches_run: u64,
    #[serde(default)]
    pub kl_stopped: bool,
    #[serde(default)]
    pub kl_from_start: f64,
    /// Decoupled PPO (`ppo.decoupled`): the mean importance weight π_start / π_actor
    /// (after truncation); 1 when the actors acted with the learner's policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub is_weight_mean: Option<f64>,
    /// How far the actors' policy was from the one this update starts from
    /// (approximate KL on the actions taken; policy lag shows here).
    #[serde(default)]
    pub actor_kl: f64,
    pub lr: f64,
    /// The entropy bonus's weight in this update (`ppo.entropy_schedule`).
    #[serde(default)]
    pub entropy_coef: f64,
    pub batch_steps: u64,
    pub labelled_steps: u64,
}

/// Counters a checkpoint keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// PPO updates done.
    pub updates: u64,
    /// Env steps trained on.
    pub env_steps: u64,
    /// Version of the newest weights: 1 for the initial ones (0 means "none" on the
    /// wire), then one more per update.
    pub policy_version: u64,
}

/// Targets of the auxiliary losses over a `[T, B]` batch, built once per update.
struct AuxTargets {
    /// Per head: target `[T, B, ...]` and the steps where it exists `[T, B]`.
    heads: BTreeMap<AuxTask, (Tensor, Tensor)>,
    /// The goal descriptor's: point goal `[T, B, 2]`, category `[T, B]`, audible
    /// `[T, B]`.
    goal: Option<(Tensor, Tensor, Tensor)>,
}

impl AuxTargets {
    /// Next-step targets come from step t+1 of the same env and episode (none at a
    /// segment's last step or an episode's end); goal targets from the privileged
    /// fields at t.
    fn from_batch(batch: &Batch, agent: &Agent, config: &RunConfig) -> Result<Option<AuxTargets>> {
        let tasks = agent.aux_tasks();
        let want_goal = config.ppo.goal_coef > 0.0 && agent.has_goal_descriptor();
        if (tasks.is_empty() || config.ppo.aux_coef <= 0.0) && !want_goal {
            return Ok(None);
        }
        let (t, b) = (batch.steps, batch.envs);
        let device = batch.actions.device();
        let field = |name: &str, task: &str| -> Result<&Tensor> {
            batch.obs.fields.get(name).ok_or_else(|| {
                PpoError::Batch(format!(
                    "{task} learns from the `{name}` field, which the segments lack (env.obs.privileged = true, or the sensor on)"
                ))
            })
        };
        // x[t+1] at t (the last step repeats; it is masked out).
        let shift = |x: &Tensor| {
            if t > 1 {
                Tensor::cat(&[x.narrow(0, 1, t - 1), x.narrow(0, t - 1, 1)], 0)
            } else {
                x.shallow_clone()
            }
        };
        let next_valid = if t > 1 {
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
        let every = Tensor::ones([t, b], (Kind::Bool, device));
        let mut heads = BTreeMap::new();
        let active = if config.ppo.aux_coef > 0.0 {
            tasks
        } else {
            Vec::new()
        };
        for task in active {
            let entry = match task {
                AuxTask::NextAction => (
                    shift(&batch.actions).masked_fill(&next_valid.logical_not(), -1),
                    next_valid.shallow_clone(),
                ),
                AuxTask::NextSpectrogram => (
                    shift(field(names::SPECTROGRAM, task.name())?).to_kind(Kind::Float),
                    next_valid.shallow_clone(),
                ),
                AuxTask::NextFrame => {
                    let next = ObsTensors {
                        fields: batch
                            .obs
                            .fields
                            .iter()
                            .map(|(k, v)| (k.clone(), shift(v)))
                            .collect(),
                    };
                    let emb = tch::no_grad(|| agent.visual_embedding(&next.flatten_leading(2)))?
                        .ok_or_else(|| {
                            PpoError::Batch("next_frame needs the visual encoder".into())
                        })?;
                    (emb.view([t, b, -1]), next_valid.shallow_clone())
                }
                AuxTask::Progress => {
                    // 1 at the goal, 0 at the task's longest start distance or beyond.
                    let d = field(names::GEODESIC_DISTANCE, task.name())?.view([t, b]);
                    let far = f64::from(config.env.task_config.max_geodesic_m.max(1e-3));
                    ((d / far).clamp(0.0, 1.0).neg() + 1.0, every.shallow_clone())
                }
                AuxTask::GoalLocation => (
                    field(names::POINT_GOAL, task.name())?.shallow_clone(),
                    every.shallow_clone(),
                ),
                AuxTask::GoalCategory => (
                    field(names::GOAL_CATEGORY, task.name())?.view([t, b]),
                    every.shallow_clone(),
                ),
            };
            heads.insert(task, entry);
        }
        let goal = if want_goal {
            let silent = field(names::IS_SILENT, "the goal descriptor")?.view([t, b]);
            Some((
                field(names::POINT_GOAL, "the goal descriptor")?.shallow_clone(),
                field(names::GOAL_CATEGORY, "the goal descriptor")?.view([t, b]),
                silent.eq(0),
            ))
        } else {
            None
        };
        Ok(Some(AuxTargets { heads, goal }))
    }
}

/// Takes one minibatch's steps out of a `[T, B, ...]` batch tensor.
type Pick<'a> = Box<dyn Fn(&Tensor) -> Tensor + 'a>;

/// The agent, its optimiser and the counters: what the learner (and the synchronous
/// loop) updates.
pub struct Trainer {
    pub agent: Agent,
    pub adam: Adam,
    pub config: RunConfig,
    pub counters: Counters,
    recurrent: bool,
}

impl Trainer {
    pub fn new(agent: Agent, config: RunConfig) -> Trainer {
        let adam = Adam::new(&agent.trainable(), config.ppo.adam_eps);
        let recurrent = !agent.state_spec().is_empty();
        Trainer {
            agent,
            adam,
            config,
            counters: Counters {
                policy_version: 1,
                ..Counters::default()
            },
            recurrent,
        }
    }

    /// The share of `run.total_env_steps` trained so far, at most 1: where the linear
    /// schedules (learning rate, entropy weight) stand.
    fn progress(&self) -> f64 {
        (self.counters.env_steps as f64 / self.config.run.total_env_steps.max(1) as f64).min(1.0)
    }

    /// The learning rate of the next update (`ppo.lr_schedule`: linear goes to 0).
    /// Not `Schedule::at(lr, 0, x)`: `lr * (1 - x)` rounds differently from
    /// `lr + (0 - lr) * x`, and every run with a linear rate (CartPole's) would change
    /// weights (`scripts/same-weights.sh` shows it).
    pub fn lr(&self) -> f64 {
        let p = &self.config.ppo;
        match p.lr_schedule {
            Schedule::Constant => p.lr,
            Schedule::Linear => p.lr * (1.0 - self.progress()),
        }
    }

    /// The entropy bonus's weight in the next update.
    pub fn entropy_coef(&self) -> f64 {
        let p = &self.config.ppo;
        p.entropy_schedule.at(
            f64::from(p.entropy_coef),
            f64::from(p.entropy_coef_final),
            self.progress(),
        )
    }

    /// The forward pass over some of the batch's units (env sequences for a recurrent
    /// policy, single steps otherwise) and `pick`, which takes the same steps out of
    /// a `[T, B, ...]` batch tensor as `[N, ...]`, in the order the forward pass
    /// returns them (T-major: whole env sequences for a recurrent policy).
    fn forward_units(
        &self,
        batch: &Batch,
        flat: Option<&ObsTensors>,
        idx: Tensor,
    ) -> Result<(crate::agent::Forward, Pick<'static>)> {
        if self.recurrent {
            let obs = ObsTensors {
                fields: batch
                    .obs
                    .fields
                    .iter()
                    .map(|(k, v)| (k.clone(), v.index_select(1, &idx)))
                    .collect(),
            };
            let h0 = batch.h0.as_ref().map(|h| h.index_select(1, &idx));
            let nd = batch.not_done.index_select(1, &idx);
            let fwd = self.agent.forward(&obs, h0.as_ref(), Some(&nd), true)?;
            Ok((
                fwd,
                Box::new(move |x: &Tensor| x.index_select(1, &idx).flatten(0, 1)),
            ))
        } else {
            let flat = flat.ok_or_else(|| PpoError::Batch("flat observations missing".into()))?;
            let obs = ObsTensors {
                fields: flat
                    .fields
                    .iter()
                    .map(|(k, v)| (k.clone(), v.index_select(0, &idx).unsqueeze(0)))
                    .collect(),
            };
            let fwd = self.agent.forward(&obs, None, None, true)?;
            Ok((
                fwd,
                Box::new(move |x: &Tensor| x.flatten(0, 1).index_select(0, &idx)),
            ))
        }
    }

    /// log π(· | s_t) `[T, B, A]` and V(s_t) `[T, B]` over the batch under the
    /// weights as they are.
    fn policy_now(
        &self,
        batch: &Batch,
        flat: Option<&ObsTensors>,
        units: i64,
    ) -> Result<(Tensor, Tensor)> {
        tch::no_grad(|| {
            let all = Tensor::arange(units, (Kind::Int64, batch.actions.device()));
            let (fwd, _) = self.forward_units(batch, flat, all)?;
            // Every unit in order: the forward pass's order is [T, B] T-major.
            Ok((
                fwd.logits
                    .log_softmax(-1, Kind::Float)
                    .view([batch.steps, batch.envs, -1]),
                fwd.values.view([batch.steps, batch.envs]),
            ))
        })
    }

    /// `[T, B]` 1.0 where a navigation episode starts (`prev_action` is the
    /// before-the-first-action value); None for tasks without STOP.
    fn stop_watch(&self, batch: &Batch) -> Option<Tensor> {
        if self.config.env.task == descrl_sim::task::TaskKind::CartPole {
            return None;
        }
        let prev = batch.obs.fields.get(names::PREV_ACTION)?;
        Some(
            prev.view([batch.steps, batch.envs])
                .eq(descrl_sim::env::NO_ACTION)
                .to_kind(Kind::Float),
        )
    }

    /// One PPO update on `segments` (validated, same T); bumps the counters.
    pub fn update(&mut self, segments: &[Segment]) -> Result<UpdateStats> {
        let p = self.config.ppo.clone();
        let device = self.agent.device();
        let with_labels = p.ce_coef > 0.0 && self.agent.has_ad_predictor();
        let batch =
            Batch::from_segments(segments, GaeParams::from_config(&p), device, with_labels)?;
        let seed = mix_seed(self.config.run.seed, self.counters.updates);
        tch::manual_seed(seed as i64);
        let mut rng = SimRng::seed_from_u64(seed);
        let vars = self.agent.trainable();
        let lr = self.lr();
        let entropy_coef = self.entropy_coef();
        let mut stats = UpdateStats {
            lr,
            entropy_coef,
            batch_steps: batch.len() as u64,
            labelled_steps: batch
                .labels
                .as_ref()
                .map_or(0, |(_, m)| m.sum(Kind::Int64).int64_value(&[]) as u64),
            ..Default::default()
        };
        let aux = AuxTargets::from_batch(&batch, &self.agent, &self.config)?;
        let mut aux_sums: BTreeMap<AuxTask, f64> = BTreeMap::new();
        let mut goal_sums = (0f64, 0f64);
        let (t, b) = (batch.steps, batch.envs);
        let units = if self.recurrent { b } else { t * b };
        let mb_count = (p.minibatches as i64).min(units).max(1);
        let flat = if self.recurrent {
            None
        } else {
            Some(batch.obs.flatten_leading(2))
        };
        let mut n_mb = 0f64;
        let mut ce_sum = 0f64;
        let mut ce_n = 0f64;
        // The policy before this update's steps: what the KL guard measures from, the
        // decoupled objective's proximal policy, and where π(STOP) at episode starts
        // (no previous action) and overall is read (navigation: action 0 is STOP).
        let starts = self.stop_watch(&batch);
        let (start_policy, start_values) = self.policy_now(&batch, flat.as_ref(), units)?;
        let start_logp = start_policy
            .gather(2, &batch.actions.unsqueeze(2), false)
            .squeeze_dim(2);
        // What the ratio and the value are clipped around: the actors' policy and
        // values (classic PPO), or those at the update's start (decoupled), with
        // the importance weights π_start / π_actor that correct for the lag.
        let anchor = p.decoupled.then(|| {
            (
                &start_logp,
                &start_values,
                (&start_logp - &batch.old_log_probs)
                    .exp()
                    .clamp_max(p.max_is_weight),
            )
        });
        if let Some((_, _, w)) = &anchor {
            stats.is_weight_mean = Some(w.mean(Kind::Float).double_value(&[]));
        }
        // KL(actor ‖ start) on the actions taken: 0 when the actors acted with the
        // weights this update starts from.
        stats.actor_kl = approx_kl(&(&start_logp - &batch.old_log_probs));
        if let Some(at_start) = &starts {
            tch::no_grad(|| {
                let stop = start_policy.select(2, 0).exp();
                stats.stop_prob = Some(stop.mean(Kind::Float).double_value(&[]));
                let n = at_start.sum(Kind::Float).double_value(&[]);
                stats.stop_prob_start =
                    (n > 0.0).then(|| (stop * at_start).sum(Kind::Float).double_value(&[]) / n);
            });
        }
        tch::no_grad(|| {
            let adv = batch.advantages.reshape([-1]);
            let ret = batch.returns.reshape([-1]);
            stats.return_mean = ret.mean(Kind::Float).double_value(&[]);
            let v = batch.old_values.reshape([-1]);
            stats.value_mean = v.mean(Kind::Float).double_value(&[]);
            stats.value_std = v.std(true).double_value(&[]);
            stats.return_std = ret.std(true).double_value(&[]);
            stats.advantage_std = adv.std(true).double_value(&[]);
        });
        'epochs: for epoch in 0..p.epochs {
            let mut order: Vec<i64> = (0..units).collect();
            order.shuffle(&mut rng);
            for chunk in order.chunks(((units + mb_count - 1) / mb_count) as usize) {
                let idx = Tensor::from_slice(chunk).to_device(device);
                let (fwd, pick) = self.forward_units(&batch, flat.as_ref(), idx)?;
                let (actions, old_logp, old_v, adv, ret) = (
                    pick(&batch.actions),
                    pick(&batch.old_log_probs),
                    pick(&batch.old_values),
                    pick(&batch.advantages),
                    pick(&batch.returns),
                );
                let labels = batch.labels.as_ref().map(|(ids, m)| (pick(ids), pick(m)));
                let soft = batch.soft.as_ref().map(|(i, p)| (pick(i), pick(p)));
                let logp_all = fwd.logits.log_softmax(-1, Kind::Float);
                let new_logp = logp_all
                    .gather(1, &actions.unsqueeze(1), false)
                    .squeeze_dim(1);
                let entropy = -(logp_all.exp() * &logp_all).sum_dim_intlist(1, false, Kind::Float);
                // KL guard (`ppo.target_kl`): KL from the policy at the start of this
                // update (not from the actors' policy, which lag has already moved
                // away from); past the target, no more steps.
                if p.target_kl > 0.0 {
                    let kl = approx_kl(&(&new_logp - pick(&start_logp)));
                    stats.kl_from_start = kl;
                    if kl > p.target_kl {
                        stats.kl_stopped = true;
                        stats.epochs_run = epoch as u64 + 1;
                        break 'epochs;
                    }
                }
                let (anchor_logp, anchor_v, weight) = match &anchor {
                    Some((lp, v, w)) => (pick(lp), pick(v), Some(pick(w))),
                    None => (old_logp, old_v, None),
                };
                let log_ratio = &new_logp - &anchor_logp;
                let ratio = log_ratio.exp();
                let adv = if p.normalize_advantages && adv.size()[0] > 1 {
                    (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8)
                } else {
                    adv
                };
                let clip = f64::from(p.clip);
                let pg1 = -&adv * &ratio;
                let pg2 = -&adv * ratio.clamp(1.0 - clip, 1.0 + clip);
                let pg = pg1.maximum(&pg2);
                let pg_loss = match &weight {
                    Some(w) => (pg * w).mean(Kind::Float),
                    None => pg.mean(Kind::Float),
                };
                let v = &fwd.values;
                let v_loss = if p.clip_value {
                    let v_clipped = &anchor_v + (v - &anchor_v).clamp(-clip, clip);
                    let a = (v - &ret).square();
                    let b = (v_clipped - &ret).square();
                    a.maximum(&b).mean(Kind::Float) * 0.5
                } else {
                    (v - &ret).square().mean(Kind::Float) * 0.5
                };
                let ent = entropy.mean(Kind::Float);
                let mut loss = &pg_loss + &v_loss * f64::from(p.value_coef) - &ent * entropy_coef;
                if let Some((ids, have)) = &labels {
                    if have.any().int64_value(&[]) != 0 {
                        let soft = soft.as_ref().map(|(i, p)| (i, p));
                        if let Some(ce) = self.agent.description_ce(&fwd, ids, have, soft)? {
                            ce_sum += ce.double_value(&[]);
                            ce_n += 1.0;
                            loss += ce * f64::from(p.ce_coef);
                        }
                    }
                }
                if let Some(aux) = &aux {
                    let picked: BTreeMap<AuxTask, (Tensor, Tensor)> = aux
                        .heads
                        .iter()
                        .map(|(&k, (y, m))| (k, (pick(y), pick(m))))
                        .collect();
                    for (task, l) in self.agent.aux_losses(&fwd, &picked)? {
                        *aux_sums.entry(task).or_default() += l.double_value(&[]);
                        loss += l * f64::from(p.aux_coef);
                    }
                    if let Some((goal, cat, audible)) = &aux.goal {
                        let (g, c, a) = (pick(goal), pick(cat), pick(audible));
                        if let Some((l_loc, l_cat)) = self.agent.goal_losses(&fwd, &g, &c, &a) {
                            goal_sums.0 += l_loc.double_value(&[]);
                            goal_sums.1 += l_cat.double_value(&[]);
                            loss += (l_loc + l_cat) * f64::from(p.goal_coef);
                        }
                    }
                }
                zero_grad(&vars);
                loss.backward();
                let gn = clip_grad_norm(&vars, p.max_grad_norm);
                self.adam.step(&vars, lr);
                tch::no_grad(|| {
                    stats.policy_loss += pg_loss.double_value(&[]);
                    stats.value_loss += v_loss.double_value(&[]);
                    stats.entropy += ent.double_value(&[]);
                    stats.approx_kl += approx_kl(&log_ratio);
                    stats.clip_fraction += (&ratio - 1.0)
                        .abs()
                        .gt(clip)
                        .to_kind(Kind::Float)
                        .mean(Kind::Float)
                        .double_value(&[]);
                });
                stats.grad_norm += gn;
                n_mb += 1.0;
            }
            stats.epochs_run = epoch as u64 + 1;
        }
        stats.minibatches_run = n_mb as u64;
        for x in [
            &mut stats.policy_loss,
            &mut stats.value_loss,
            &mut stats.entropy,
            &mut stats.approx_kl,
            &mut stats.clip_fraction,
            &mut stats.grad_norm,
        ] {
            *x /= n_mb.max(1.0);
        }
        stats.ce_loss = (ce_n > 0.0).then(|| ce_sum / ce_n);
        stats.aux_losses = aux_sums
            .into_iter()
            .map(|(k, v)| (k.name().to_string(), v / n_mb.max(1.0)))
            .collect();
        if aux.as_ref().is_some_and(|a| a.goal.is_some()) && n_mb > 0.0 {
            stats.goal_location_loss = Some(goal_sums.0 / n_mb);
            stats.goal_category_loss = Some(goal_sums.1 / n_mb);
        }
        let y = batch.returns.reshape([-1]);
        let var_y = y.var(true).double_value(&[]);
        stats.explained_variance = if var_y > 0.0 {
            1.0 - (&y - batch.old_values.reshape([-1]))
                .var(true)
                .double_value(&[])
                / var_y
        } else {
            f64::NAN
        };
        self.counters.updates += 1;
        self.counters.env_steps += batch.len() as u64;
        self.counters.policy_version += 1;
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-worked: γ = 0.5, λ = 1, rewards 1, 1, 1, values 0, bootstrap 2.
    #[test]
    fn gae_by_hand() {
        const F: [bool; 3] = [false; 3];
        const TERM: [bool; 3] = [false, true, false];
        let tr =
            |term: &'static [bool], trunc: &'static [bool], tv: Option<&'static [f32]>| Trace {
                rewards: &[1.0, 1.0, 1.0],
                values: &[0.0, 0.0, 0.0],
                terminated: term,
                truncated: trunc,
                trunc_values: tv,
                bootstrap: 2.0,
            };
        let (a, ret) = gae(&tr(&F, &F, None), 0.5, 1.0);
        // Step 2: 1 + 0.5·2 = 2; step 1: 1 + 0.5·2 = 2; step 0: 1 + 0.5·2 = 2.
        assert_eq!(a, vec![2.0, 2.0, 2.0]);
        assert_eq!(ret, a);
        // Terminated at step 1: nothing flows back across it.
        let (a, _) = gae(&tr(&TERM, &F, None), 0.5, 1.0);
        assert_eq!(a, vec![1.5, 1.0, 2.0]);
        // Truncated at step 1 with a known value 4 of the cut-off state: bootstrap it.
        let (a, _) = gae(&tr(&F, &TERM, Some(&[0.0, 4.0, 0.0])), 0.5, 1.0);
        assert_eq!(a, vec![2.5, 3.0, 2.0]);
    }

    /// λ = 0.95 against the recursion written out for two steps.
    #[test]
    fn gae_lambda_mixes_td_errors() {
        let (g, l) = (0.99f32, 0.95f32);
        let r = [0.5, -1.0];
        let v = [0.2, 0.4];
        let f = [false; 2];
        let trace = Trace {
            rewards: &r,
            values: &v,
            terminated: &f,
            truncated: &f,
            trunc_values: None,
            bootstrap: 0.3,
        };
        let (a, _) = gae(&trace, g, l);
        let d1 = -1.0 + g * 0.3 - 0.4;
        let d0 = 0.5 + g * 0.4 - 0.2;
        assert!((a[1] - d1).abs() < 1e-6);
        assert!((a[0] - (d0 + g * l * d1)).abs() < 1e-6);
    }
}

#[cfg(test)]
mod update_tests {
    use super::*;
    use crate::{obs_spec, RunConfig};
    use descrl_proto::tensor::{from_f32, from_i64, from_u8};
    use descrl_proto::v1::{NamedTensor, Segment};

    const BANDIT_T: usize = 64;
    const BANDIT_N: usize = 2;

    /// A trainer on a 4-float observation whose one-step episodes reward action 1.
    fn bandit_trainer(decoupled: bool) -> Trainer {
        let mut config = RunConfig::default();
        config.ppo.lr = 3e-3;
        config.ppo.lr_schedule = Schedule::Constant;
        config.ppo.entropy_coef = 0.0;
        config.ppo.decoupled = decoupled;
        config.actor.segment_steps = BANDIT_T as u32;
        tch::manual_seed(0);
        let agent = Agent::new(&config, &obs_spec(&config), 2, Device::Cpu).unwrap();
        Trainer::new(agent, config)
    }

    #[test]
    fn the_entropy_weight_follows_its_schedule() {
        let mut tr = bandit_trainer(false);
        tr.config.run.total_env_steps = 1000;
        tr.config.ppo.entropy_coef = 0.02;
        assert_eq!(tr.entropy_coef(), f64::from(0.02f32));
        tr.config.ppo.entropy_schedule = Schedule::Linear;
        tr.config.ppo.entropy_coef_final = 0.004;
        let at = |tr: &mut Trainer, steps: u64| {
            tr.counters.env_steps = steps;
            tr.entropy_coef()
        };
        assert!((at(&mut tr, 0) - 0.02).abs() < 1e-7);
        assert!((at(&mut tr, 500) - 0.012).abs() < 1e-7);
        assert!((at(&mut tr, 1000) - 0.004).abs() < 1e-7);
        assert!(
            (at(&mut tr, 5000) - 0.004).abs() < 1e-7,
            "held after the end"
        );
    }

    /// π(action 1) for the bandit's observation.
    fn prob_of_1(tr: &Trainer) -> f64 {
        let x = Tensor::from_slice(&[0.1f32; 4]).view([1, 1, 4]);
        let mut o = ObsTensors::default();
        o.insert("state", x);
        let f = tr.agent.forward(&o, None, None, false).unwrap();
        f.logits.softmax(-1, Kind::Float).double_value(&[0, 1])
    }

    /// A bandit segment where actions 0 and 1 alternate and only 1 is rewarded
    /// (advantage = r − V). The actors' log-probabilities are the trainer's own plus
    /// `stale(action)`: 0 is data from the learner's current policy.
    fn bandit_segment(tr: &Trainer, stale: impl Fn(i64) -> f32) -> Segment {
        let (t, n) = (BANDIT_T, BANDIT_N);
        let obs = vec![0.1f32; t * n * 4];
        let actions: Vec<i64> = (0..t * n).map(|i| (i % 2) as i64).collect();
        let rewards: Vec<f32> = actions.iter().map(|&a| a as f32).collect();
        let logp = tch::no_grad(|| {
            let x = Tensor::from_slice(&obs).view([t as i64, n as i64, 4]);
            let mut o = ObsTensors::default();
            o.insert("state", x);
            let f = tr.agent.forward(&o, None, None, false).unwrap();
            let lp = f.logits.log_softmax(-1, Kind::Float);
            let a = Tensor::from_slice(&actions).view([-1, 1]);
            Vec::<f32>::try_from(lp.gather(1, &a, false).view([-1])).unwrap()
        });
        let logp: Vec<f32> = logp
            .iter()
            .zip(&actions)
            .map(|(lp, &a)| lp + stale(a))
            .collect();
        Segment {
            steps: t as u32,
            num_envs: n as u32,
            observations: vec![NamedTensor {
                name: "state".into(),
                tensor: Some(from_f32(&[t, n, 4], &obs).unwrap()),
            }],
            actions: Some(from_i64(&[t, n], &actions).unwrap()),
            log_probs: Some(from_f32(&[t, n], &logp).unwrap()),
            values: Some(from_f32(&[t, n], &vec![0.0; t * n]).unwrap()),
            rewards: Some(from_f32(&[t, n], &rewards).unwrap()),
            terminated: Some(from_u8(&[t, n], &vec![1; t * n]).unwrap()),
            truncated: Some(from_u8(&[t, n], &vec![0; t * n]).unwrap()),
            bootstrap_value: Some(from_f32(&[n], &[0.0, 0.0]).unwrap()),
            ..Default::default()
        }
    }

    /// A batch where action 1 was taken half the time and was the only one rewarded:
    /// after updates the policy prefers it, and the value moves towards the returns.
    #[test]
    fn updates_move_the_policy_towards_rewarded_actions() {
        let _torch = descrl_model::fixtures::torch_lock();
        let mut trainer = bandit_trainer(false);
        let before = prob_of_1(&trainer);
        for _ in 0..5 {
            let seg = bandit_segment(&trainer, |_| 0.0);
            let stats = trainer.update(&[seg]).unwrap();
            assert!(stats.policy_loss.is_finite() && stats.value_loss.is_finite());
            assert!(stats.actor_kl.abs() < 1e-6, "{stats:?}");
        }
        let after = prob_of_1(&trainer);
        assert!(
            after > before + 0.1,
            "P(rewarded action) {before} -> {after}"
        );
        assert_eq!(trainer.counters.updates, 5);
        assert_eq!(trainer.counters.env_steps, (5 * BANDIT_T * BANDIT_N) as u64);
    }

    /// Lagged data: the actors' policy gave the rewarded action half the probability
    /// the learner's gives it, the other one twice. Classic PPO's ratios all start
    /// outside the clip on the side that has no gradient, so its policy does not
    /// move; decoupled PPO clips around the update's start and weights by
    /// π_start / π_actor, and learns.
    #[test]
    fn decoupled_ppo_learns_from_lagged_data() {
        let _torch = descrl_model::fixtures::torch_lock();
        let stale = |a: i64| if a == 1 { -(2f32.ln()) } else { 2f32.ln() };
        let mut moved = Vec::new();
        for decoupled in [false, true] {
            let mut trainer = bandit_trainer(decoupled);
            let before = prob_of_1(&trainer);
            let seg = bandit_segment(&trainer, stale);
            let stats = trainer.update(&[seg]).unwrap();
            assert!(stats.actor_kl > 0.1, "{stats:?}");
            if decoupled {
                let w = stats.is_weight_mean.unwrap();
                assert!(
                    (w - 1.25).abs() < 1e-3,
                    "mean weight (2 + 0.5) / 2, got {w}"
                );
            } else {
                assert_eq!(stats.clip_fraction, 1.0);
                assert!(stats.is_weight_mean.is_none());
            }
            moved.push(prob_of_1(&trainer) - before);
        }
        assert!(moved[0].abs() < 0.01, "classic PPO moved by {}", moved[0]);
        assert!(moved[1] > 0.05, "decoupled PPO moved by {}", moved[1]);
    }

    /// SAVi's goal descriptor and every Table 5 auxiliary task on a real SAVNav
    /// segment: each loss is reported, and trained on the same segment they fall.
    #[test]
    fn auxiliary_and_goal_losses_are_trained() {
        let _torch = descrl_model::fixtures::torch_lock();
        let toml = r#"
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
[model.preset_overrides.memory]
kind = "smt"
memory_size = 1
[model.preset_overrides.visual]
use_rgb = false
[model.preset_overrides.goal_descriptor]
enabled = true
[model.preset_overrides.aux]
tasks = ["next_action", "progress", "next_frame", "next_spectrogram", "goal_location", "goal_category"]
[ppo]
aux_coef = 1.0
lr = 3e-3
max_grad_norm = 5.0
epochs = 2
minibatches = 2
[actor]
num_envs = 2
segment_steps = 32
[eval]
every = 0
"#;
        let config = RunConfig::from_toml(toml).unwrap();
        tch::manual_seed(0);
        let agent = Agent::new(&config, &obs_spec(&config), 4, Device::Cpu).unwrap();
        let mut trainer = Trainer::new(agent, config.clone());
        let env = descrl_sim::vec_env::VecEnv::new(
            config.vec_env_config(0),
            config.house().unwrap(),
            config.env.task_config.clone(),
            config.env.cartpole,
        )
        .unwrap();
        let mut c = crate::rollout::Collector::new(env, 32, 5, &trainer.agent);
        let seg = c.collect(&trainer.agent, 1, 0).unwrap();
        let first = trainer.update(std::slice::from_ref(&seg)).unwrap();
        let mut last = first.clone();
        for _ in 0..5 {
            last = trainer.update(std::slice::from_ref(&seg)).unwrap();
        }
        let names: Vec<&str> = first.aux_losses.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "goal_category",
                "goal_location",
                "next_action",
                "next_frame",
                "next_spectrogram",
                "progress"
            ]
        );
        for (k, v) in &first.aux_losses {
            assert!(v.is_finite(), "{k} {v}");
        }
        for k in [
            "goal_location",
            "next_action",
            "next_spectrogram",
            "progress",
        ] {
            assert!(
                last.aux_losses[k] < first.aux_losses[k],
                "{k}: {} -> {}",
                first.aux_losses[k],
                last.aux_losses[k]
            );
        }
        let (g0, g1) = (
            first.goal_location_loss.unwrap(),
            last.goal_location_loss.unwrap(),
        );
        assert!(g1 < g0, "goal descriptor location {g0} -> {g1}");
        assert!(first.goal_category_loss.unwrap().is_finite());
    }
}
