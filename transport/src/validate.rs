//! Checks a received [`Segment`] against the run's [`SegmentSpec`]: every tensor's
//! presence, dtype, shape, byte length and values (finite f32, 0/1 flags, actions
//! and token ids in range).
//!
//! Each failure is a [`ValidationError`] whose message names the field, what was
//! expected and what came; the learner returns it as `INVALID_ARGUMENT` (gRPC) or an
//! `Ack` with `ACK_CODE_INVALID_ARGUMENT` (shared memory). The checks here need no
//! state; those that do (known actor, policy version) are the learner's, through
//! [`crate::ingest::SegmentGate`].

use descrl_proto::v1::{NamedTensor, Segment, Tensor};
use descrl_sim::obs::{DType, FieldSpec};

use crate::spec::SegmentSpec;
use crate::tensor::{check_byte_length, dtype_name, sim_dtype_name, ByteLength, TensorError};

/// Why a segment is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ValidationError {
    #[error("{field}: missing; expected {expected}")]
    Missing { field: String, expected: String },
    #[error("{field}: not expected; allowed are {allowed}")]
    Unexpected { field: String, allowed: String },
    #[error("{field}: appears more than once")]
    Duplicate { field: String },
    #[error("{field}: expected dtype {expected}, got {got}")]
    Dtype {
        field: String,
        expected: &'static str,
        got: String,
    },
    #[error("{field}: expected shape {expected:?}, got {got:?}")]
    Shape {
        field: String,
        expected: Vec<u64>,
        got: Vec<u64>,
    },
    #[error("{field}: {0}", field = .0.field)]
    ByteLength(ByteLength),
    #[error("{field}: element {index} is {value}, expected a finite number")]
    NonFinite {
        field: String,
        index: u64,
        value: f32,
    },
    #[error("{field}: element {index} is {value}, expected {allowed}")]
    OutOfRange {
        field: String,
        index: u64,
        value: String,
        allowed: String,
    },
    #[error("{field}: expected {expected}, got {got}")]
    Value {
        field: String,
        expected: String,
        got: String,
    },
}

impl ValidationError {
    /// Short label of the cause, for the `reason` of rejection counters.
    pub fn kind(&self) -> &'static str {
        match self {
            ValidationError::Missing { .. } => "missing",
            ValidationError::Unexpected { .. } => "unexpected",
            ValidationError::Duplicate { .. } => "duplicate",
            ValidationError::Dtype { .. } => "dtype",
            ValidationError::Shape { .. } => "shape",
            ValidationError::ByteLength(_) => "byte_length",
            ValidationError::NonFinite { .. } => "non_finite",
            ValidationError::OutOfRange { .. } => "out_of_range",
            ValidationError::Value { .. } => "value",
        }
    }
}

impl From<TensorError> for ValidationError {
    fn from(e: TensorError) -> Self {
        match e {
            TensorError::ByteLength(b) => ValidationError::ByteLength(b),
            TensorError::Dtype {
                field,
                expected,
                got,
            } => ValidationError::Dtype {
                field,
                expected,
                got,
            },
            TensorError::Overflow { field, shape } => ValidationError::Value {
                field,
                expected: "a shape whose size fits in 64 bits".into(),
                got: format!("{shape:?}"),
            },
            TensorError::Numel {
                field,
                shape,
                expected,
                got,
            } => ValidationError::Value {
                field,
                expected: format!("{expected} elements for shape {shape:?}"),
                got: got.to_string(),
            },
        }
    }
}

/// Checks a tensor's dtype, shape and byte length; returns it for value checks.
pub fn check_tensor<'a>(
    t: Option<&'a Tensor>,
    field: &str,
    dtype: DType,
    shape: &[u64],
) -> Result<&'a Tensor, ValidationError> {
    let t = t.ok_or_else(|| ValidationError::Missing {
        field: field.to_string(),
        expected: format!("{} {shape:?}", sim_dtype_name(dtype)),
    })?;
    let want = crate::tensor::dtype_to_proto(dtype) as i32;
    if t.dtype != want {
        return Err(ValidationError::Dtype {
            field: field.to_string(),
            expected: sim_dtype_name(dtype),
            got: dtype_name(t.dtype),
        });
    }
    if t.shape != shape {
        return Err(ValidationError::Shape {
            field: field.to_string(),
            expected: shape.to_vec(),
            got: t.shape.clone(),
        });
    }
    check_byte_length(t, field)?;
    Ok(t)
}

/// Index of the first non-finite f32 (NaN or ±inf) in little-endian bytes.
///
/// Blocks are OR-reduced without early exit so the loop vectorises; only a block
/// that holds a bad value is searched element by element.
pub fn first_non_finite(bytes: &[u8]) -> Option<(usize, f32)> {
    const EXP: u32 = 0x7f80_0000;
    const BLOCK: usize = 4096;
    for (b, block) in bytes.chunks(BLOCK).enumerate() {
        let bad = block.chunks_exact(4).fold(false, |acc, c| {
            acc | (u32::from_le_bytes([c[0], c[1], c[2], c[3]]) & EXP == EXP)
        });
        if bad {
            for (i, c) in block.chunks_exact(4).enumerate() {
                let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                if !v.is_finite() {
                    return Some((b * BLOCK / 4 + i, v));
                }
            }
        }
    }
    None
}

/// Checks an f32 tensor and that all its values are finite.
pub fn check_f32(t: Option<&Tensor>, field: &str, shape: &[u64]) -> Result<(), ValidationError> {
    let t = check_tensor(t, field, DType::F32, shape)?;
    if let Some((index, value)) = first_non_finite(&t.bytes) {
        return Err(ValidationError::NonFinite {
            field: field.to_string(),
            index: index as u64,
            value,
        });
    }
    Ok(())
}

/// Checks a u8 tensor of flags: every element 0 or 1.
pub fn check_flags(t: Option<&Tensor>, field: &str, shape: &[u64]) -> Result<(), ValidationError> {
    let t = check_tensor(t, field, DType::U8, shape)?;
    if let Some(i) = t.bytes.iter().position(|&b| b > 1) {
        return Err(ValidationError::OutOfRange {
            field: field.to_string(),
            index: i as u64,
            value: t.bytes[i].to_string(),
            allowed: "0 or 1".into(),
        });
    }
    Ok(())
}

/// Checks an i64 tensor whose values must lie in `0..bound`.
pub fn check_index(
    t: Option<&Tensor>,
    field: &str,
    shape: &[u64],
    bound: u32,
) -> Result<(), ValidationError> {
    let t = check_tensor(t, field, DType::I64, shape)?;
    for (i, c) in t.bytes.chunks_exact(8).enumerate() {
        let v = i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        if v < 0 || v >= i64::from(bound) {
            return Err(ValidationError::OutOfRange {
                field: field.to_string(),
                index: i as u64,
                value: v.to_string(),
                allowed: format!("0..{bound}"),
            });
        }
    }
    Ok(())
}

/// Checks a tensor by its field spec's dtype (finite values for f32).
fn check_field(
    t: Option<&Tensor>,
    field: &str,
    spec: &FieldSpec,
    prefix: &[u64],
) -> Result<(), ValidationError> {
    let mut shape = prefix.to_vec();
    shape.extend(spec.shape.iter().map(|&d| d as u64));
    match spec.dtype {
        DType::F32 => check_f32(t, field, &shape),
        d => check_tensor(t, field, d, &shape).map(|_| ()),
    }
}

/// Checks a list of named tensors against field specs: each spec'd field exactly
/// once, nothing else.
fn check_named(
    group: &str,
    got: &[NamedTensor],
    specs: &[FieldSpec],
    prefix: &[u64],
) -> Result<(), ValidationError> {
    for (i, nt) in got.iter().enumerate() {
        let field = format!("{group}.{}", nt.name);
        if got[..i].iter().any(|o| o.name == nt.name) {
            return Err(ValidationError::Duplicate { field });
        }
        if !specs.iter().any(|s| s.name == nt.name) {
            let allowed: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
            return Err(ValidationError::Unexpected {
                field,
                allowed: if allowed.is_empty() {
                    "none".into()
                } else {
                    allowed.join(", ")
                },
            });
        }
    }
    for spec in specs {
        let field = format!("{group}.{}", spec.name);
        let t = got
            .iter()
            .find(|nt| nt.name == spec.name)
            .and_then(|nt| nt.tensor.as_ref());
        check_field(t, &field, spec, prefix)?;
    }
    Ok(())
}

/// Checks a whole segment against the spec. Stops at the first problem.
pub fn validate_segment(seg: &Segment, spec: &SegmentSpec) -> Result<(), ValidationError> {
    if seg.labels_only {
        check_labels_only(seg, spec)?;
    } else if seg.steps != spec.steps {
        return Err(ValidationError::Value {
            field: "steps".into(),
            expected: spec.steps.to_string(),
            got: seg.steps.to_string(),
        });
    }
    if seg.num_envs == 0 || seg.num_envs > spec.max_envs {
        return Err(ValidationError::Value {
            field: "num_envs".into(),
            expected: format!("1..={}", spec.max_envs),
            got: seg.num_envs.to_string(),
        });
    }
    let (t, n) = (u64::from(seg.steps), u64::from(seg.num_envs));
    let tn = [t, n];
    check_named(
        "observations",
        &seg.observations,
        &spec.observations.fields,
        &tn,
    )?;
    check_named("embeddings", &seg.embeddings, &spec.embeddings, &tn)?;
    check_named(
        "initial_state",
        &seg.initial_state,
        &spec.initial_state,
        &[n],
    )?;
    check_index(seg.actions.as_ref(), "actions", &tn, spec.num_actions)?;
    check_f32(seg.log_probs.as_ref(), "log_probs", &tn)?;
    check_f32(seg.values.as_ref(), "values", &tn)?;
    check_f32(seg.rewards.as_ref(), "rewards", &tn)?;
    check_flags(seg.terminated.as_ref(), "terminated", &tn)?;
    check_flags(seg.truncated.as_ref(), "truncated", &tn)?;
    check_f32(seg.bootstrap_value.as_ref(), "bootstrap_value", &[n])?;
    if seg.truncation_values.is_some() {
        check_f32(seg.truncation_values.as_ref(), "truncation_values", &tn)?;
    }
    check_episodes(seg)?;
    match (&seg.labels, &spec.labels) {
        (None, _) => Ok(()),
        (Some(_), None) => Err(ValidationError::Unexpected {
            field: "labels".into(),
            allowed: "none (this run has no description loss)".into(),
        }),
        (Some(labels), Some(ls)) => {
            let tnl = [t, n, u64::from(ls.max_tokens)];
            check_index(
                labels.token_ids.as_ref(),
                "labels.token_ids",
                &tnl,
                ls.vocab_size,
            )?;
            check_flags(labels.mask.as_ref(), "labels.mask", &tnl)?;
            match (&labels.soft_ids, &labels.soft_probs, ls.soft_top_k) {
                (None, None, _) => Ok(()),
                (Some(_), Some(_), Some(k)) => {
                    let tnlk = [t, n, u64::from(ls.max_tokens), u64::from(k)];
                    check_index(
                        labels.soft_ids.as_ref(),
                        "labels.soft_ids",
                        &tnlk,
                        ls.vocab_size,
                    )?;
                    check_probs(labels.soft_probs.as_ref(), "labels.soft_probs", &tnlk)
                }
                (Some(_), Some(_), None) => Err(ValidationError::Unexpected {
                    field: "labels.soft_ids".into(),
                    allowed: "none (this run has no soft targets)".into(),
                }),
                (Some(_), None, _) => Err(ValidationError::Missing {
                    field: "labels.soft_probs".into(),
                    expected: "f32 probabilities alongside labels.soft_ids".into(),
                }),
                (None, Some(_), _) => Err(ValidationError::Missing {
                    field: "labels.soft_ids".into(),
                    expected: "i64 token ids alongside labels.soft_probs".into(),
                }),
            }
        }
    }
}

/// What a labels-only segment must be beyond any segment's checks: one step, a run
/// with a description loss, no episodes, and at least one labelled step.
fn check_labels_only(seg: &Segment, spec: &SegmentSpec) -> Result<(), ValidationError> {
    if seg.steps != 1 {
        return Err(ValidationError::Value {
            field: "steps".into(),
            expected: "1 (a labels-only segment)".into(),
            got: seg.steps.to_string(),
        });
    }
    if spec.labels.is_none() {
        return Err(ValidationError::Unexpected {
            field: "labels_only".into(),
            allowed: "false (this run has no description loss)".into(),
        });
    }
    if !seg.episodes.is_empty() {
        return Err(ValidationError::Unexpected {
            field: "episodes".into(),
            allowed: "none in a labels-only segment".into(),
        });
    }
    let labelled = seg
        .labels
        .as_ref()
        .and_then(|l| l.mask.as_ref())
        .is_some_and(|m| m.bytes.iter().any(|&b| b != 0));
    if !labelled {
        return Err(ValidationError::Missing {
            field: "labels".into(),
            expected: "a labels-only segment labels at least one of its steps".into(),
        });
    }
    Ok(())
}

/// Checks the episode summaries: env index and step inside the segment, finite numbers.
fn check_episodes(seg: &Segment) -> Result<(), ValidationError> {
    for (i, e) in seg.episodes.iter().enumerate() {
        if e.env_index >= seg.num_envs {
            return Err(ValidationError::Value {
                field: format!("episodes[{i}].env_index"),
                expected: format!("0..{}", seg.num_envs),
                got: e.env_index.to_string(),
            });
        }
        if e.step >= seg.steps {
            return Err(ValidationError::Value {
                field: format!("episodes[{i}].step"),
                expected: format!("0..{}", seg.steps),
                got: e.step.to_string(),
            });
        }
        let values = [
            ("episode_return", e.episode_return),
            ("success", e.success),
            ("spl", e.spl),
            ("sna", e.sna),
            ("dtg", e.dtg),
            ("sws", e.sws),
        ];
        if let Some((name, v)) = values.iter().find(|(_, v)| !v.is_finite()) {
            return Err(ValidationError::NonFinite {
                field: format!("episodes[{i}].{name}"),
                index: 0,
                value: *v,
            });
        }
    }
    Ok(())
}

/// Checks an f32 tensor of probabilities: finite and in [0, 1].
fn check_probs(t: Option<&Tensor>, field: &str, shape: &[u64]) -> Result<(), ValidationError> {
    check_f32(t, field, shape)?;
    let t = t.ok_or_else(|| ValidationError::Missing {
        field: field.into(),
        expected: "f32".into(),
    })?;
    for (i, c) in t.bytes.chunks_exact(4).enumerate() {
        let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        if !(0.0..=1.0).contains(&v) {
            return Err(ValidationError::OutOfRange {
                field: field.into(),
                index: i as u64,
                value: v.to_string(),
                allowed: "a probability in [0, 1]".into(),
            });
        }
    }
    Ok(())
}

/// Bytes of all tensors in a segment (for metrics and the benchmark).
pub fn payload_bytes(seg: &Segment) -> u64 {
    let named = |v: &[NamedTensor]| -> u64 {
        v.iter()
            .filter_map(|nt| nt.tensor.as_ref())
            .map(|t| t.bytes.len() as u64)
            .sum()
    };
    let one = |t: &Option<Tensor>| t.as_ref().map_or(0, |t| t.bytes.len() as u64);
    named(&seg.observations)
        + named(&seg.embeddings)
        + named(&seg.initial_state)
        + [
            &seg.actions,
            &seg.log_probs,
            &seg.values,
            &seg.rewards,
            &seg.terminated,
            &seg.truncated,
            &seg.bootstrap_value,
            &seg.truncation_values,
        ]
        .into_iter()
        .map(one)
        .sum::<u64>()
}

#[cfg(test)]
#[path = "validate_tests.rs"]
mod tests;
