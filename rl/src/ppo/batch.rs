//! A PPO batch from segments: each segment's tensors decoded from the wire, GAE per env
//! column on the rewards × `reward_scale`, and the description targets stacked with
//! padding for the segments that carry none. Every tensor `[T, B, ...]`, segments
//! side by side along B.

use std::collections::BTreeMap;

use descrl_model::obs::ObsTensors;
use descrl_proto::tensor::{to_f32, to_u8};
use descrl_proto::v1::Segment;
use tch::{Device, Kind, Tensor};

use super::{PpoError, Result};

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

/// One segment's rewards (scaled), values and GAE, row-major `[T, N]` like the wire:
/// what [`gae`] gives each env column, and `not_done` (0 where the state is reset
/// before the step).
struct SegmentReturns {
    values: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    not_done: Vec<f32>,
}

impl SegmentReturns {
    /// GAE per env column of one segment of `t` steps.
    fn of(seg: &Segment, t: usize, gae_params: GaeParams) -> Result<SegmentReturns> {
        let n = seg.num_envs as usize;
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
        let mut out = SegmentReturns {
            values: Vec::new(),
            advantages: vec![0f32; t * n],
            returns: vec![0f32; t * n],
            not_done: vec![1f32; t * n],
        };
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
                out.advantages[i * n + e] = a[i];
                out.returns[i * n + e] = rr[i];
                if i > 0 && (te[i - 1] || tr[i - 1]) {
                    out.not_done[i * n + e] = 0.0;
                }
            }
        }
        out.values = v;
        Ok(out)
    }
}

/// One segment's description targets as it sent them: token ids and mask `[T, N, L]`
/// and soft targets (ids, probabilities) `[T, N, L, K]`, each possibly absent.
struct SegmentLabels {
    envs: i64,
    ids: Option<Tensor>,
    mask: Option<Tensor>,
    soft: Option<(Tensor, Tensor)>,
}

impl SegmentLabels {
    fn decode(seg: &Segment, device: Device) -> Result<SegmentLabels> {
        let tensor = |x: &Option<descrl_proto::v1::Tensor>, field: &str| {
            x.as_ref()
                .map(|x| wire_to_tch(x, field, device))
                .transpose()
        };
        let (ids, mask) = match &seg.labels {
            Some(l) => (
                tensor(&l.token_ids, "labels.token_ids")?,
                tensor(&l.mask, "labels.mask")?,
            ),
            None => (None, None),
        };
        let soft = match seg.labels.as_ref().map(|l| (&l.soft_ids, &l.soft_probs)) {
            Some((Some(i), Some(p))) => Some((
                wire_to_tch(i, "labels.soft_ids", device)?,
                wire_to_tch(p, "labels.soft_probs", device)?,
            )),
            _ => None,
        };
        Ok(SegmentLabels {
            envs: seg.num_envs as i64,
            ids,
            mask,
            soft,
        })
    }
}

/// Targets `[T, B, L]` and which steps have one `[T, B]`, and the soft targets
/// `[T, B, L, K]` when some segment sent them; None when no segment has a label.
type StackedLabels = (Option<(Tensor, Tensor)>, Option<(Tensor, Tensor)>);

/// Stacks the segments' labels along B: a segment without labels gets an all-PAD,
/// all-masked block of the same L; steps with only hard labels get soft targets
/// one-hot (slot 0 of K), padding zero probability.
fn stack_labels(parts: Vec<SegmentLabels>, t: i64, device: Device) -> StackedLabels {
    let Some(l) = parts
        .iter()
        .find_map(|x| x.ids.as_ref())
        .map(|x| x.size()[2])
    else {
        return (None, None);
    };
    let k = parts
        .iter()
        .find_map(|x| x.soft.as_ref())
        .map(|(i, _)| i.size()[3]);
    let mut ids = Vec::new();
    let mut have = Vec::new();
    let (mut sids, mut sprobs) = (Vec::new(), Vec::new());
    for part in parts {
        let n = part.envs;
        let (i, m) = match (part.ids, part.mask) {
            (Some(i), Some(m)) => {
                let m = m.to_kind(Kind::Bool);
                (i.masked_fill(&m.logical_not(), 0), m)
            }
            _ => (
                Tensor::zeros([t, n, l], (Kind::Int64, device)),
                Tensor::zeros([t, n, l], (Kind::Bool, device)),
            ),
        };
        if let Some(k) = k {
            let (si, sp) = match part.soft {
                Some((si, sp)) => (si, sp * m.unsqueeze(3).to_kind(Kind::Float)),
                None => {
                    let si = i.unsqueeze(3).repeat([1, 1, 1, k]);
                    let sp = Tensor::zeros([t, n, l, k], (Kind::Float, device));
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
    let soft = k.map(|_| (Tensor::cat(&sids, 1), Tensor::cat(&sprobs, 1)));
    (Some((Tensor::cat(&ids, 1), Tensor::cat(&have, 1))), soft)
}

/// The one start state the spec allows (the GRU's state or the SMT's cached memory),
/// `[N, L, H]` on the wire, as `[L, N, H]`.
fn start_state(seg: &Segment, device: Device) -> Result<Option<Tensor>> {
    let Some(s) = seg.initial_state.first() else {
        return Ok(None);
    };
    let field = format!("initial_state.{}", s.name);
    let st = s
        .tensor
        .as_ref()
        .ok_or_else(|| PpoError::Batch(format!("{field}: empty")))?;
    Ok(Some(wire_to_tch(st, &field, device)?.permute([1, 0, 2])))
}

/// Whether every element of `t` is finite.
pub fn all_finite(t: &Tensor) -> bool {
    t.isfinite().all().int64_value(&[]) != 0
}

/// The span (min, max) of the ids in `t` when some lie outside `0..n`.
fn outside(t: &Tensor, n: i64) -> Option<(i64, i64)> {
    let (lo, hi) = (t.min().int64_value(&[]), t.max().int64_value(&[]));
    (lo < 0 || hi >= n).then_some((lo, hi))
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
        let mut fields: BTreeMap<String, Vec<Tensor>> = Default::default();
        let (mut actions, mut logp, mut values, mut adv, mut ret, mut nd) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        let mut h0 = Vec::new();
        let mut labels = Vec::new();
        let mut envs = 0;
        for seg in segments {
            if seg.steps as usize != t {
                return Err(PpoError::Batch(format!(
                    "segment {} has T = {}, the batch has {t}",
                    seg.segment_id, seg.steps
                )));
            }
            envs += seg.num_envs as i64;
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
            let r = SegmentReturns::of(seg, t, gae_params)?;
            let shape = [t as i64, seg.num_envs as i64];
            let column = |x: &[f32]| Tensor::from_slice(x).view(shape).to_device(device);
            let wire = |x: &Option<descrl_proto::v1::Tensor>, field: &str| {
                wire_to_tch(required(x, field)?, field, device)
            };
            actions.push(wire(&seg.actions, "actions")?);
            logp.push(wire(&seg.log_probs, "log_probs")?);
            values.push(column(&r.values));
            adv.push(column(&r.advantages));
            ret.push(column(&r.returns));
            nd.push(column(&r.not_done));
            h0.extend(start_state(seg, device)?);
            if with_labels {
                labels.push(SegmentLabels::decode(seg, device)?);
            }
        }
        let (labels, soft) = stack_labels(labels, t as i64, device);
        Ok(Batch {
            steps: t as i64,
            envs,
            obs: ObsTensors {
                fields: fields
                    .into_iter()
                    .map(|(k, v)| (k, Tensor::cat(&v, 1)))
                    .collect(),
            },
            actions: Tensor::cat(&actions, 1),
            old_log_probs: Tensor::cat(&logp, 1),
            old_values: Tensor::cat(&values, 1),
            advantages: Tensor::cat(&adv, 1),
            returns: Tensor::cat(&ret, 1),
            not_done: Tensor::cat(&nd, 1),
            h0: (!h0.is_empty()).then(|| Tensor::cat(&h0, 1)),
            labels,
            soft,
        })
    }

    /// Whether an update may train on the batch: every action in `0..num_actions`,
    /// advantages, returns and log-probabilities finite (so the rewards, values and
    /// bootstrap were), and label ids inside the vocabulary. The transports check
    /// segments when they arrive; this checks the tensors the update reads, after
    /// they were copied out of the segments (shared memory can change after its
    /// check). Err says what is wrong.
    /// The oracle's action at every step `[T, B]` (imitation's labels), from the
    /// privileged `oracle_action` field; an error names the field when the segments
    /// lack it or its actions are outside the task's.
    pub fn oracle_actions(&self, num_actions: i64) -> std::result::Result<Tensor, String> {
        let field = crate::rollout::ORACLE_ACTION;
        let t = self.obs.fields.get(field).ok_or_else(|| {
            format!(
                "an imitation run (il.coef > 0) learns the oracle's action at every step, \
                 but the segments have no `{field}` field (the actors' envs need \
                 env.obs.privileged = true)"
            )
        })?;
        let t = t.to_kind(Kind::Int64).reshape([self.steps, self.envs]);
        if let Some((lo, hi)) = outside(&t, num_actions) {
            return Err(format!(
                "`{field}` spans {lo}..={hi}; the task has actions 0..{num_actions}"
            ));
        }
        Ok(t)
    }

    pub fn check_trainable(
        &self,
        num_actions: i64,
        vocab: Option<i64>,
    ) -> std::result::Result<(), String> {
        if let Some((lo, hi)) = outside(&self.actions, num_actions) {
            return Err(format!(
                "actions span {lo}..={hi}; the task has 0..{num_actions}"
            ));
        }
        for (name, t) in [
            ("advantages (rewards, values, bootstrap)", &self.advantages),
            ("returns", &self.returns),
            ("log_probs", &self.old_log_probs),
        ] {
            if !all_finite(t) {
                return Err(format!("{name}: not all finite"));
            }
        }
        let Some(vocab) = vocab else { return Ok(()) };
        let soft = self.soft.as_ref();
        for (name, ids) in [
            ("label token ids", self.labels.as_ref().map(|l| &l.0)),
            ("soft-target ids", soft.map(|s| &s.0)),
        ] {
            if let Some((lo, hi)) = ids.and_then(|ids| outside(ids, vocab)) {
                return Err(format!(
                    "{name} span {lo}..={hi}; the vocabulary has 0..{vocab}"
                ));
            }
        }
        if soft.is_some_and(|(_, p)| !all_finite(p)) {
            return Err("soft-target probabilities: not all finite".into());
        }
        Ok(())
    }

    /// Steps with a description target.
    pub fn labelled_steps(&self) -> u64 {
        self.labels
            .as_ref()
            .map_or(0, |(_, m)| m.sum(Kind::Int64).int64_value(&[]) as u64)
    }

    /// Number of steps in the batch.
    pub fn len(&self) -> i64 {
        self.steps * self.envs
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Inflection weighting of imitation's steps `[T, B]` (`oracle`: the oracle's actions,
/// `not_done`: 0 where an episode begins): `iota` where the oracle's action differs from
/// the step before in the same episode, or the step begins an episode; 1 elsewhere (also
/// at a segment's first step inside an episode, whose step before is in the previous
/// segment).
pub fn inflection_weights(oracle: &Tensor, not_done: &Tensor, iota: f64) -> Tensor {
    let starts = not_done.reshape(oracle.size()).eq(0.0);
    let inflection = oracle.ne_tensor(&oracle.roll([1], [0])).logical_or(&starts);
    // Row 0 was compared with the last row (roll wraps): only an episode start counts.
    inflection.get(0).copy_(&starts.get(0));
    inflection.to_kind(Kind::Float) * (iota - 1.0) + 1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two envs over four steps: env 0 goes F F L STOP inside one episode; env 1 goes F F,
    /// a new episode begins at step 2 (F again), then R.
    #[test]
    fn inflection_weights_mark_changes_and_episode_starts() {
        let (f, l, r, stop) = (1i64, 2, 3, 0);
        let oracle = Tensor::from_slice(&[f, f, f, f, l, f, stop, r]).reshape([4, 2]);
        let not_done = Tensor::from_slice(&[1f32, 0., 1., 1., 1., 0., 1., 1.]).reshape([4, 2]);
        let w = inflection_weights(&oracle, &not_done, 3.2);
        let w: Vec<f32> = Vec::try_from(w.reshape([-1])).unwrap();
        // Row by row (env 0, env 1): the segment's first step counts only where an
        // episode begins; then the turn; the new episode; STOP and the right turn.
        assert_eq!(w, [1.0, 3.2, 1.0, 1.0, 3.2, 3.2, 3.2, 3.2]);
        assert!(
            Vec::<f32>::try_from(inflection_weights(&oracle, &not_done, 1.0).reshape([-1]))
                .unwrap()
                .iter()
                .all(|&v| v == 1.0)
        );
    }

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
