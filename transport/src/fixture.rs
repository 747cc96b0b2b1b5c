//! Well-formed example segments of a chosen size, for tests, examples and the
//! transport benchmark.
//!
//! Not for training: the numbers are deterministic filler with the right shapes,
//! dtypes and ranges.

use descrl_proto::v1::{LabelSlots, NamedTensor, Segment};
use descrl_sim::obs::{DType, FieldSpec, ObsSpec};

use crate::spec::{LabelSpec, SegmentSpec};
use crate::tensor::{from_f32, from_i64, from_u8, TensorError};

/// A SAVNav-like spec (RGB u8, depth f32, spectrogram f32, pose f32) whose segments
/// carry about `target_bytes` of observations with T = `steps`, N = `num_envs`.
/// The RGB side grows with the target; the other fields stay small.
pub fn spec_of_size(target_bytes: usize, steps: u32, num_envs: u32) -> SegmentSpec {
    let per_env_step = (target_bytes / (steps as usize * num_envs as usize)).max(64);
    // depth: 1/5 of the bytes as f32, rgb: the rest as u8 (both "images", side×side).
    let depth_elems = (per_env_step / 5 / 4).max(1);
    let rgb_elems = per_env_step.saturating_sub(depth_elems * 4 + 4 * 4).max(3);
    SegmentSpec {
        observations: ObsSpec {
            fields: vec![
                FieldSpec::new("rgb", &[rgb_elems / 3, 3], DType::U8, false, "RGB"),
                FieldSpec::new("depth", &[depth_elems], DType::F32, false, "depth"),
                FieldSpec::new("pose", &[4], DType::F32, false, "x, y, heading, t"),
            ],
        },
        embeddings: vec![],
        initial_state: vec![FieldSpec::new("gru_h", &[1, 8], DType::F32, false, "")],
        steps,
        max_envs: num_envs,
        num_actions: 4,
        labels: Some(LabelSpec {
            max_tokens: 4,
            vocab_size: 100,
            soft_top_k: None,
        }),
    }
}

/// A segment that passes [`crate::validate::validate_segment`] for `spec` with
/// N = `spec.max_envs`.
pub fn segment_for(
    spec: &SegmentSpec,
    actor_id: u64,
    segment_id: u64,
) -> Result<Segment, TensorError> {
    let t = spec.steps as usize;
    let n = spec.max_envs as usize;
    let tn = [t, n];
    let field = |f: &FieldSpec, prefix: &[usize]| -> Result<NamedTensor, TensorError> {
        let mut shape = prefix.to_vec();
        shape.extend_from_slice(&f.shape);
        let len: usize = shape.iter().product();
        let tensor = match f.dtype {
            DType::U8 => {
                let v: Vec<u8> = (0..len).map(|i| (i % 251) as u8).collect();
                from_u8(&shape, &v)?
            }
            DType::F32 => {
                let v: Vec<f32> = (0..len).map(|i| (i % 97) as f32 * 0.01).collect();
                from_f32(&shape, &v)?
            }
            DType::I64 => from_i64(&shape, &vec![0; len])?,
        };
        Ok(NamedTensor {
            name: f.name.clone(),
            tensor: Some(tensor),
        })
    };
    let observations = spec
        .observations
        .fields
        .iter()
        .map(|f| field(f, &tn))
        .collect::<Result<_, _>>()?;
    let embeddings = spec
        .embeddings
        .iter()
        .map(|f| field(f, &tn))
        .collect::<Result<_, _>>()?;
    let initial_state = spec
        .initial_state
        .iter()
        .map(|f| field(f, &[n]))
        .collect::<Result<_, _>>()?;
    let actions: Vec<i64> = (0..t * n)
        .map(|i| (i % spec.num_actions.max(1) as usize) as i64)
        .collect();
    let labels = match spec.labels {
        None => None,
        Some(ls) => {
            let l = ls.max_tokens as usize;
            let ids: Vec<i64> = (0..t * n * l)
                .map(|i| (i % ls.vocab_size.max(1) as usize) as i64)
                .collect();
            Some(LabelSlots {
                token_ids: Some(from_i64(&[t, n, l], &ids)?),
                mask: Some(from_u8(&[t, n, l], &vec![1; t * n * l])?),
                soft_ids: None,
                soft_probs: None,
            })
        }
    };
    Ok(Segment {
        actor_id,
        segment_id,
        policy_version: 0,
        steps: spec.steps,
        num_envs: spec.max_envs,
        observations,
        embeddings,
        actions: Some(from_i64(&tn, &actions)?),
        log_probs: Some(from_f32(&tn, &vec![-1.386; t * n])?),
        values: Some(from_f32(&tn, &vec![0.5; t * n])?),
        rewards: Some(from_f32(&tn, &vec![-0.01; t * n])?),
        terminated: Some(from_u8(&tn, &vec![0; t * n])?),
        truncated: Some(from_u8(&tn, &vec![0; t * n])?),
        initial_state,
        bootstrap_value: Some(from_f32(&[n], &vec![0.25; n])?),
        truncation_values: None,
        labels,
        created_unix_ms: 0,
        episodes: Vec::new(),
        labels_only: false,
    })
}
