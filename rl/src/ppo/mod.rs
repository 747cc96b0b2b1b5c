//! PPO + λ·CE on a batch of segments: GAE(γ, λ), the clipped surrogate, the clipped
//! value loss, the entropy bonus, per-minibatch advantage normalisation, global
//! gradient-norm clipping, Adam, a learning-rate schedule, epochs × minibatches.
//!
//! `L = L_clip + c_v·L_V − c_e·H + λ·L_CE`; L_CE counts only steps whose segment
//! carries a label (mask), and is absent when no step has one or the network has no
//! ADPredictor. With a GRU the minibatches are split over env sequences (each replays
//! its whole segment from the shipped start state); otherwise over single steps.

//!
//! [`Trainer::update`] is the loop; [`batch`] builds what it trains on (decoding, GAE
//! per env, label stacking) and `aux_targets` the auxiliary heads' targets.

mod aux_targets;
pub mod batch;

use std::collections::BTreeMap;

use descrl_model::aux_heads::AuxTask;
use descrl_model::obs::{names, ObsTensors};
use descrl_proto::tensor::TensorError;
use descrl_proto::v1::Segment;
use descrl_sim::rng::{mix_seed, SimRng};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::adam::{clip_grad_norm, zero_grad, Adam};
use crate::agent::{Agent, AgentError, Forward};
use crate::config::{PpoSection, RunConfig, Schedule};
use aux_targets::{AuxTargets, HeadTargets};
pub use batch::{gae, inflection_weights, Batch, GaeParams, Trace};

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
    /// The batch decoded but holds what no update may train on (an action outside
    /// the task's, a non-finite reward or value, a token id outside the vocabulary):
    /// nothing was changed, and the caller drops the batch and goes on.
    #[error("untrainable batch: {0}")]
    Untrainable(String),
}

type Result<T> = std::result::Result<T, PpoError>;

/// The k3 estimate (Schulman; what CleanRL logs) of KL(p ‖ q) from `log_r = log q/p`
/// on samples drawn from p: mean of (r − 1) − log r.
fn approx_kl(log_r: &Tensor) -> f64 {
    tch::no_grad(|| {
        ((log_r.exp() - 1.0) - log_r)
            .mean(Kind::Float)
            .double_value(&[])
    })
}

/// What one update did (means over its minibatches).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// L_CE, when some step had a label.
    pub ce_loss: Option<f64>,
    /// L_IL (imitation runs): the cross-entropy to the oracle's actions, and the share
    /// of steps where the policy's most likely action is the oracle's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub il_loss: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub il_accuracy: Option<f64>,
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
    /// A minibatch's gradient was not finite: the update ended there without its
    /// step (the steps before it stand).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub non_finite: bool,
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
    /// Steps of labels-only segments whose late descriptions this update trained on.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub late_labelled_steps: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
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
    /// before-the-first-action value); None for tasks without STOP (CartPole, an
    /// external simulator's).
    fn stop_watch(&self, batch: &Batch) -> Option<Tensor> {
        if !self.config.env.task.is_navigation() {
            return None;
        }
        let prev = batch.obs.fields.get(names::PREV_ACTION)?;
        Some(
            prev.view([batch.steps, batch.envs])
                .eq(descrl_sim::env::NO_ACTION)
                .to_kind(Kind::Float),
        )
    }

    /// One PPO update on `segments` (validated, same T); bumps the counters. CleanRL's
    /// loop: epochs of shuffled minibatches, each one [`ppo_loss`] plus
    /// [`Trainer::extra_losses`], one clipped Adam step; the KL guard
    /// (`ppo.target_kl`) may end it early.
    pub fn update(&mut self, segments: &[Segment]) -> Result<UpdateStats> {
        self.update_with_late(segments, &[])
    }

    /// [`Trainer::update`], with λ·L_CE also over `late`: labels-only segments (one
    /// step each, `Segment.labels_only`) whose descriptions came after their step's
    /// segment had shipped. They are split over the minibatches as the batch's own
    /// units are, every epoch, and each minibatch's L_CE is the mean over its labelled
    /// steps, on time and late together; they add nothing else (no PPO term, no env
    /// steps). With `late` empty this is exactly [`Trainer::update`].
    pub fn update_with_late(
        &mut self,
        segments: &[Segment],
        late: &[Segment],
    ) -> Result<UpdateStats> {
        let p = self.config.ppo.clone();
        let device = self.agent.device();
        let batch = self.trainable_batch(segments)?;
        let late = self.late_batch(late)?;
        let il = self.config.il.clone();
        let oracle = self.imitation_labels(&batch)?;
        let rl_weight = il.rl_weight();
        let seed = mix_seed(self.config.run.seed, self.counters.updates);
        tch::manual_seed(seed as i64);
        let mut rng = SimRng::seed_from_u64(seed);
        let vars = self.agent.trainable();
        let lr = self.lr();
        let mut stats = UpdateStats {
            lr,
            entropy_coef: self.entropy_coef(),
            batch_steps: batch.len() as u64,
            labelled_steps: batch.labelled_steps(),
            late_labelled_steps: late.as_ref().map_or(0, |l| l.batch.labelled_steps()),
            ..Default::default()
        };
        let aux = AuxTargets::from_batch(&batch, &self.agent, &self.config)?;
        let (units, mb_size) = self.minibatch_units(&batch);
        let flat = (!self.recurrent).then(|| batch.obs.flatten_leading(2));
        let start = self.start_of_update(&batch, flat.as_ref(), units, &mut stats)?;
        let mut sums = Sums::default();
        'epochs: for epoch in 0..p.epochs {
            let mut order: Vec<i64> = (0..units).collect();
            order.shuffle(&mut rng);
            let chunks = (units + mb_size as i64 - 1) / mb_size as i64;
            for (c, chunk) in order.chunks(mb_size).enumerate() {
                let idx = Tensor::from_slice(chunk).to_device(device);
                let (fwd, pick) = self.forward_units(&batch, flat.as_ref(), idx)?;
                let mb = Minibatch::pick(&batch, &start, &pick);
                let logp_all = fwd.logits.log_softmax(-1, Kind::Float);
                let new_logp = logp_all
                    .gather(1, &mb.actions.unsqueeze(1), false)
                    .squeeze_dim(1);
                if self.kl_guard_trips(&new_logp, &mb.start_logp, &mut stats) {
                    stats.epochs_run = epoch as u64 + 1;
                    break 'epochs;
                }
                let terms = ppo_loss(&p, &logp_all, &new_logp, &fwd.values, &mb);
                let mut loss = (&terms.pg_loss + &terms.v_loss * f64::from(p.value_coef)
                    - &terms.entropy * stats.entropy_coef)
                    * rl_weight;
                if let Some((o, w)) = &oracle {
                    let w = w.as_ref().map(&pick);
                    loss +=
                        il_loss(&logp_all, &pick(o), w.as_ref(), &mut sums) * f64::from(il.coef);
                }
                let late_ce = match &late {
                    Some(l) => l.ce(self, c as i64, chunks)?,
                    None => None,
                };
                for (l, coef) in
                    self.extra_losses(&fwd, &batch, aux.as_ref(), &pick, late_ce, &mut sums)?
                {
                    loss += l * coef;
                }
                // A backstop (the batch was checked): a non-finite gradient takes no
                // step, so the weights stay the last good ones.
                let Some(grad_norm) = self.step(&vars, &loss, lr) else {
                    stats.non_finite = true;
                    stats.epochs_run = epoch as u64 + 1;
                    break 'epochs;
                };
                sums.add(&terms, f64::from(p.clip), grad_norm);
            }
            stats.epochs_run = epoch as u64 + 1;
        }
        sums.finish(
            &mut stats,
            aux.as_ref().is_some_and(|a| a.goal.is_some()),
            oracle.is_some(),
        );
        stats.explained_variance = explained_variance(&batch.returns, &batch.old_values);
        self.counters.updates += 1;
        self.counters.env_steps += batch.len() as u64;
        self.counters.policy_version += 1;
        Ok(stats)
    }

    /// The batch of `segments` (labels only where λ·CE trains), checked for what no
    /// update may train on.
    fn trainable_batch(&self, segments: &[Segment]) -> Result<Batch> {
        let p = &self.config.ppo;
        let with_labels = p.ce_coef > 0.0 && self.agent.has_ad_predictor();
        let gae = GaeParams::from_config(p);
        let batch = Batch::from_segments(segments, gae, self.agent.device(), with_labels)?;
        batch
            .check_trainable(self.agent.num_actions, self.agent.ad_dims().map(|d| d.0))
            .map_err(PpoError::Untrainable)?;
        Ok(batch)
    }

    /// The policy before this update's steps: what the KL guard measures from, the
    /// decoupled objective's proximal policy (with the importance weights
    /// π_start / π_actor that correct for the lag), and where π(STOP) at episode
    /// starts and overall is read (navigation: action 0 is STOP). Fills the stats that
    /// describe the batch as it came.
    fn start_of_update(
        &self,
        batch: &Batch,
        flat: Option<&ObsTensors>,
        units: i64,
        stats: &mut UpdateStats,
    ) -> Result<StartPolicy> {
        let p = &self.config.ppo;
        let starts = self.stop_watch(batch);
        let (policy, values) = self.policy_now(batch, flat, units)?;
        // Non-finite observations show here, before any step.
        if !batch::all_finite(&policy) || !batch::all_finite(&values) {
            return Err(PpoError::Untrainable(
                "the policy's outputs on the batch are not all finite (non-finite observations?)"
                    .into(),
            ));
        }
        let logp = policy
            .gather(2, &batch.actions.unsqueeze(2), false)
            .squeeze_dim(2);
        let is_weight = p.decoupled.then(|| {
            (&logp - &batch.old_log_probs)
                .exp()
                .clamp_max(p.max_is_weight)
        });
        if let Some(w) = &is_weight {
            stats.is_weight_mean = Some(w.mean(Kind::Float).double_value(&[]));
        }
        // KL(actor ‖ start) on the actions taken: 0 when the actors acted with the
        // weights this update starts from.
        stats.actor_kl = approx_kl(&(&logp - &batch.old_log_probs));
        tch::no_grad(|| {
            if let Some(at_start) = &starts {
                let stop = policy.select(2, 0).exp();
                stats.stop_prob = Some(stop.mean(Kind::Float).double_value(&[]));
                let n = at_start.sum(Kind::Float).double_value(&[]);
                stats.stop_prob_start =
                    (n > 0.0).then(|| (stop * at_start).sum(Kind::Float).double_value(&[]) / n);
            }
            let ret = batch.returns.reshape([-1]);
            stats.return_mean = ret.mean(Kind::Float).double_value(&[]);
            let v = batch.old_values.reshape([-1]);
            stats.value_mean = v.mean(Kind::Float).double_value(&[]);
            stats.value_std = v.std(true).double_value(&[]);
            stats.return_std = ret.std(true).double_value(&[]);
            stats.advantage_std = batch.advantages.reshape([-1]).std(true).double_value(&[]);
        });
        Ok(StartPolicy {
            logp,
            values,
            is_weight,
        })
    }

    /// The losses beside PPO's on one minibatch, each with its weight: λ·L_CE on the
    /// steps with a description, the auxiliary heads (`ppo.aux_coef`) and the goal
    /// descriptor's location and category (`ppo.goal_coef`). Their values go into
    /// `sums`.
    /// Imitation's labels when `[il]` is on: the oracle's action at every step, and the
    /// steps' weights when `il.inflection_weight` is above 1.
    fn imitation_labels(&self, batch: &Batch) -> Result<Option<(Tensor, Option<Tensor>)>> {
        let il = &self.config.il;
        if !il.enabled() {
            return Ok(None);
        }
        let labels = batch
            .oracle_actions(self.agent.num_actions)
            .map_err(PpoError::Untrainable)?;
        let weights = (il.inflection_weight > 1.0)
            .then(|| inflection_weights(&labels, &batch.not_done, f64::from(il.inflection_weight)));
        Ok(Some((labels, weights)))
    }

    /// What a minibatch is drawn from (envs for a recurrent network, whose state runs
    /// along each env's steps; steps otherwise), and how many go in each.
    fn minibatch_units(&self, batch: &Batch) -> (i64, usize) {
        let units = if self.recurrent {
            batch.envs
        } else {
            batch.len()
        };
        let mb_count = (self.config.ppo.minibatches as i64).min(units).max(1);
        (units, ((units + mb_count - 1) / mb_count) as usize)
    }

    /// The KL guard: KL from the policy at the start of this update (not from the
    /// actors', which lag has already moved away from); past `ppo.target_kl`, no more
    /// steps. Imitation moves the policy on purpose: the guard is PPO's alone.
    fn kl_guard_trips(
        &self,
        new_logp: &Tensor,
        start_logp: &Tensor,
        stats: &mut UpdateStats,
    ) -> bool {
        let target = self.config.ppo.target_kl;
        if target <= 0.0 || self.config.il.enabled() {
            return false;
        }
        stats.kl_from_start = approx_kl(&(new_logp - start_logp));
        stats.kl_stopped = stats.kl_from_start > target;
        stats.kl_stopped
    }

    /// One Adam step on `loss` with the gradient clipped to `ppo.max_grad_norm`; the
    /// norm before clipping, or `None` (and no step) when it is not finite.
    fn step(&mut self, vars: &[(String, Tensor)], loss: &Tensor, lr: f64) -> Option<f64> {
        zero_grad(vars);
        loss.backward();
        let grad_norm = clip_grad_norm(vars, self.config.ppo.max_grad_norm);
        if !grad_norm.is_finite() {
            zero_grad(vars);
            return None;
        }
        self.adam.step(vars, lr);
        Some(grad_norm)
    }

    /// L_CE over the labelled steps of `pick`'s part of `batch`, and how many there
    /// are; None when none is labelled.
    fn ce_on(&self, fwd: &Forward, batch: &Batch, pick: &Pick) -> Result<Option<(Tensor, f64)>> {
        let Some((ids, have)) = &batch.labels else {
            return Ok(None);
        };
        let (ids, have) = (pick(ids), pick(have));
        let n = have.sum(Kind::Float).double_value(&[]);
        if n == 0.0 {
            return Ok(None);
        }
        let soft = batch.soft.as_ref().map(|(i, p)| (pick(i), pick(p)));
        let soft = soft.as_ref().map(|(i, p)| (i, p));
        Ok(self
            .agent
            .description_ce(fwd, &ids, &have, soft)?
            .map(|ce| (ce, n)))
    }

    /// The late labels' batch (one step of every labels-only segment's envs), checked
    /// as any batch; None when there are none or λ·CE does not train.
    fn late_batch(&self, late: &[Segment]) -> Result<Option<LateBatch>> {
        let trains_ce = self.config.ppo.ce_coef > 0.0 && self.agent.has_ad_predictor();
        if late.is_empty() || !trains_ce {
            return Ok(None);
        }
        let gae = GaeParams::from_config(&self.config.ppo);
        let batch = Batch::from_segments(late, gae, self.agent.device(), true)?;
        batch
            .check_trainable(self.agent.num_actions, self.agent.ad_dims().map(|d| d.0))
            .map_err(PpoError::Untrainable)?;
        let flat = (!self.recurrent).then(|| batch.obs.flatten_leading(2));
        Ok(Some(LateBatch { batch, flat }))
    }

    /// `late_ce`: L_CE over this minibatch's share of the late labels, with the number
    /// of labelled steps it is the mean over.
    fn extra_losses(
        &self,
        fwd: &Forward,
        batch: &Batch,
        aux: Option<&AuxTargets>,
        pick: &Pick,
        late_ce: Option<(Tensor, f64)>,
        sums: &mut Sums,
    ) -> Result<Vec<(Tensor, f64)>> {
        let p = &self.config.ppo;
        let mut out = Vec::new();
        let on_time = match &batch.labels {
            Some(_) => self.ce_on(fwd, batch, pick)?,
            None => None,
        };
        // One mean over the labelled steps of both (each mean weighted by its count).
        let ce = match (on_time, late_ce) {
            (Some((a, na)), Some((b, nb))) => Some((a * na + b * nb) / (na + nb)),
            (Some((a, _)), None) | (None, Some((a, _))) => Some(a),
            (None, None) => None,
        };
        if let Some(ce) = ce {
            sums.ce += ce.double_value(&[]);
            sums.ce_n += 1.0;
            out.push((ce, f64::from(p.ce_coef)));
        }
        let Some(aux) = aux else { return Ok(out) };
        let picked: HeadTargets = aux
            .heads
            .iter()
            .map(|(&k, (y, m))| (k, (pick(y), pick(m))))
            .collect();
        for (task, l) in self.agent.aux_losses(fwd, &picked)? {
            *sums.aux.entry(task).or_default() += l.double_value(&[]);
            out.push((l, f64::from(p.aux_coef)));
        }
        if let Some((goal, cat, audible)) = &aux.goal {
            let (g, c, a) = (pick(goal), pick(cat), pick(audible));
            if let Some((l_loc, l_cat)) = self.agent.goal_losses(fwd, &g, &c, &a) {
                sums.goal.0 += l_loc.double_value(&[]);
                sums.goal.1 += l_cat.double_value(&[]);
                out.push((l_loc + l_cat, f64::from(p.goal_coef)));
            }
        }
        Ok(out)
    }
}

/// The policy an update starts from, over the whole batch `[T, B]`: log π(a_t) of the
/// actions taken, V(s_t), and (decoupled PPO) the truncated importance weights.
struct StartPolicy {
    logp: Tensor,
    values: Tensor,
    is_weight: Option<Tensor>,
}

/// The late labels of an update: one step of N envs (T = 1), so a recurrent
/// network's units (envs) and a flat one's (steps) are the same N.
struct LateBatch {
    batch: Batch,
    flat: Option<ObsTensors>,
}

impl LateBatch {
    /// L_CE over minibatch `c` of `chunks`'s share of the late steps (every
    /// `chunks`-th, from `c`), and how many of them are labelled; None when it has none.
    fn ce(&self, trainer: &Trainer, c: i64, chunks: i64) -> Result<Option<(Tensor, f64)>> {
        let rows: Vec<i64> = (c..self.batch.envs)
            .step_by(chunks.max(1) as usize)
            .collect();
        if rows.is_empty() {
            return Ok(None);
        }
        let idx = Tensor::from_slice(&rows).to_device(trainer.agent.device());
        let (fwd, pick) = trainer.forward_units(&self.batch, self.flat.as_ref(), idx)?;
        trainer.ce_on(&fwd, &self.batch, &pick)
    }
}

/// One minibatch's steps `[N]`: the actions, the log-probabilities and values the ratio
/// and the value are clipped around (the actors', or with `ppo.decoupled` those at
/// the update's start, with their importance weights), the start policy's
/// log-probabilities for the KL guard, advantages and returns.
struct Minibatch {
    actions: Tensor,
    anchor_logp: Tensor,
    anchor_values: Tensor,
    is_weight: Option<Tensor>,
    start_logp: Tensor,
    advantages: Tensor,
    returns: Tensor,
}

impl Minibatch {
    fn pick(batch: &Batch, start: &StartPolicy, pick: &Pick) -> Minibatch {
        let (anchor_logp, anchor_values) = match &start.is_weight {
            Some(_) => (pick(&start.logp), pick(&start.values)),
            None => (pick(&batch.old_log_probs), pick(&batch.old_values)),
        };
        Minibatch {
            actions: pick(&batch.actions),
            anchor_logp,
            anchor_values,
            is_weight: start.is_weight.as_ref().map(pick),
            start_logp: pick(&start.logp),
            advantages: pick(&batch.advantages),
            returns: pick(&batch.returns),
        }
    }
}

/// PPO's own terms on one minibatch, and the log-ratio they were computed with.
struct PpoTerms {
    pg_loss: Tensor,
    v_loss: Tensor,
    entropy: Tensor,
    log_ratio: Tensor,
}

/// Imitation's loss: cross-entropy to the oracle's actions `y`, the mean over the steps
/// or, with inflection weights `w`, their weighted mean; its value and the share of
/// steps where the policy's argmax is the oracle's go into `sums`.
fn il_loss(logp_all: &Tensor, y: &Tensor, w: Option<&Tensor>, sums: &mut Sums) -> Tensor {
    let nll = -logp_all.gather(1, &y.unsqueeze(1), false).squeeze_dim(1);
    let l_il = match w {
        Some(w) => (&nll * w).sum(Kind::Float) / w.sum(Kind::Float),
        None => nll.mean(Kind::Float),
    };
    tch::no_grad(|| {
        sums.il += l_il.double_value(&[]);
        sums.il_hits += logp_all
            .argmax(1, false)
            .eq_tensor(y)
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[]);
    });
    l_il
}

/// The clipped surrogate (advantages normalised over the minibatch), the value loss
/// (clipped around the anchor's values when `ppo.clip_value`) and the mean entropy,
/// as in CleanRL's `ppo.py`; with `ppo.decoupled` the surrogate is weighted by the
/// importance weights.
fn ppo_loss(
    p: &PpoSection,
    logp_all: &Tensor,
    new_logp: &Tensor,
    values: &Tensor,
    mb: &Minibatch,
) -> PpoTerms {
    let log_ratio = new_logp - &mb.anchor_logp;
    let ratio = log_ratio.exp();
    let adv = &mb.advantages;
    let adv = if p.normalize_advantages && adv.size()[0] > 1 {
        (adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8)
    } else {
        adv.shallow_clone()
    };
    let clip = f64::from(p.clip);
    let pg = (-&adv * &ratio).maximum(&(-&adv * ratio.clamp(1.0 - clip, 1.0 + clip)));
    let pg_loss = match &mb.is_weight {
        Some(w) => (pg * w).mean(Kind::Float),
        None => pg.mean(Kind::Float),
    };
    let (ret, v_err) = (&mb.returns, (values - &mb.returns).square());
    let v_err = if p.clip_value {
        let v_clipped = &mb.anchor_values + (values - &mb.anchor_values).clamp(-clip, clip);
        v_err.maximum(&(v_clipped - ret).square())
    } else {
        v_err
    };
    let v_loss = v_err.mean(Kind::Float) * 0.5;
    let entropy =
        (-(logp_all.exp() * logp_all).sum_dim_intlist(1, false, Kind::Float)).mean(Kind::Float);
    PpoTerms {
        pg_loss,
        v_loss,
        entropy,
        log_ratio,
    }
}

/// Sums over an update's minibatch steps, for the means in [`UpdateStats`].
#[derive(Default)]
struct Sums {
    steps: f64,
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_fraction: f64,
    grad_norm: f64,
    ce: f64,
    ce_n: f64,
    il: f64,
    il_hits: f64,
    aux: BTreeMap<AuxTask, f64>,
    goal: (f64, f64),
}

impl Sums {
    fn add(&mut self, terms: &PpoTerms, clip: f64, grad_norm: f64) {
        tch::no_grad(|| {
            self.policy_loss += terms.pg_loss.double_value(&[]);
            self.value_loss += terms.v_loss.double_value(&[]);
            self.entropy += terms.entropy.double_value(&[]);
            self.approx_kl += approx_kl(&terms.log_ratio);
            self.clip_fraction += (terms.log_ratio.exp() - 1.0)
                .abs()
                .gt(clip)
                .to_kind(Kind::Float)
                .mean(Kind::Float)
                .double_value(&[]);
        });
        self.grad_norm += grad_norm;
        self.steps += 1.0;
    }

    /// The means into `stats` (the goal descriptor's when `goal` and some step ran).
    fn finish(self, stats: &mut UpdateStats, goal: bool, il: bool) {
        let n = self.steps.max(1.0);
        if il && self.steps > 0.0 {
            stats.il_loss = Some(self.il / n);
            stats.il_accuracy = Some(self.il_hits / n);
        }
        stats.minibatches_run = self.steps as u64;
        stats.policy_loss = self.policy_loss / n;
        stats.value_loss = self.value_loss / n;
        stats.entropy = self.entropy / n;
        stats.approx_kl = self.approx_kl / n;
        stats.clip_fraction = self.clip_fraction / n;
        stats.grad_norm = self.grad_norm / n;
        stats.ce_loss = (self.ce_n > 0.0).then(|| self.ce / self.ce_n);
        stats.aux_losses = self
            .aux
            .into_iter()
            .map(|(k, v)| (k.name().to_string(), v / n))
            .collect();
        if goal && self.steps > 0.0 {
            stats.goal_location_loss = Some(self.goal.0 / self.steps);
            stats.goal_category_loss = Some(self.goal.1 / self.steps);
        }
    }
}

/// 1 − Var(y − v) / Var(y) of the returns against the values the actors acted with
/// (NaN when the returns do not vary).
fn explained_variance(returns: &Tensor, values: &Tensor) -> f64 {
    let y = returns.reshape([-1]);
    let var_y = y.var(true).double_value(&[]);
    if var_y > 0.0 {
        1.0 - (&y - values.reshape([-1])).var(true).double_value(&[]) / var_y
    } else {
        f64::NAN
    }
}

#[cfg(test)]
#[path = "late_tests.rs"]
mod late_tests;

#[cfg(test)]
mod update_tests {
    use super::*;
    use crate::{obs_spec, RunConfig};
    use descrl_proto::tensor::{from_f32, from_i64, from_u8};
    use descrl_proto::v1::{NamedTensor, Segment};
    use tch::Device;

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

    /// What no update may train on changes nothing: a NaN reward, an action outside the
    /// task's, or a NaN observation (it shows in the policy's outputs at the update's
    /// start) is refused before any step, and the counters stay. A good segment
    /// afterwards still trains.
    #[test]
    fn untrainable_batches_and_non_finite_gradients_change_no_weight() {
        let _torch = descrl_model::fixtures::torch_lock();
        let mut tr = bandit_trainer(false);
        let before = tr.agent.weights_bytes().unwrap();
        let with = |f: &dyn Fn(&mut Segment)| {
            let mut seg = bandit_segment(&tr, |_| 0.0);
            f(&mut seg);
            seg
        };
        let (t, n) = (BANDIT_T, BANDIT_N);
        let mut rewards = vec![1f32; t * n];
        rewards[5] = f32::NAN;
        let nan_reward = with(&|s| s.rewards = Some(from_f32(&[t, n], &rewards).unwrap()));
        let mut actions = vec![1i64; t * n];
        actions[3] = 7;
        let bad_action = with(&|s| s.actions = Some(from_i64(&[t, n], &actions).unwrap()));
        let mut obs = vec![0.1f32; t * n * 4];
        obs[9] = f32::NAN;
        let nan_obs = with(&|s| {
            s.observations[0].tensor = Some(from_f32(&[t, n, 4], &obs).unwrap());
        });
        let good = with(&|_| {});
        for (seg, what) in [
            (
                nan_reward,
                "advantages (rewards, values, bootstrap): not all finite",
            ),
            (bad_action, "actions span 1..=7"),
            (nan_obs, "outputs on the batch are not all finite"),
        ] {
            match tr.update(std::slice::from_ref(&seg)) {
                Err(PpoError::Untrainable(why)) => assert!(why.contains(what), "{why}"),
                other => panic!("expected Untrainable ({what}), got {other:?}"),
            }
        }
        assert_eq!(tr.counters.updates, 0);
        assert_eq!(tr.agent.weights_bytes().unwrap(), before);
        let stats = tr.update(std::slice::from_ref(&good)).unwrap();
        assert!(!stats.non_finite && stats.minibatches_run > 0);
        assert_ne!(tr.agent.weights_bytes().unwrap(), before);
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
        let config = crate::test_configs::savnav_tiny(
            r#"
[model.preset_overrides.memory]
kind = "smt"
memory_size = 1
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
"#,
        );
        tch::manual_seed(0);
        let agent = Agent::new(&config, &obs_spec(&config), 4, Device::Cpu).unwrap();
        let mut trainer = Trainer::new(agent, config.clone());
        let env = config.vec_env(0).unwrap();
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
