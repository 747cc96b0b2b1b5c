//! What a receiver expects of a segment: the [`SegmentSpec`], and the observation
//! spec's conversion to and from its wire form.
//!
//! The learner builds one `SegmentSpec` from its run config at start-up and checks
//! every segment against it (`descrl_transport::validate`), whichever transport it came over.

use crate::v1;
use descrl_sim::obs::{FieldSpec, ObsSpec};

use crate::tensor::{dtype_from_proto, dtype_name, dtype_to_proto};

/// What a segment must look like. Shapes are per env; the validator adds `[T, N]`
/// (per-step tensors) or `[N]` (initial state) in front.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentSpec {
    /// Observation fields every segment carries, `[T, N, ...shape]` each. Empty when
    /// segments carry cached embeddings only.
    pub observations: ObsSpec,
    /// Cached embeddings, `[T, N, ...shape]` each (SAVi stage 2).
    pub embeddings: Vec<FieldSpec>,
    /// Recurrent state / memory at the segment start, `[N, ...shape]` each.
    pub initial_state: Vec<FieldSpec>,
    /// T: steps per segment.
    pub steps: u32,
    /// Largest N accepted (an actor's `num_envs`); guards memory.
    pub max_envs: u32,
    /// Number of discrete actions: every action must lie in `0..num_actions`.
    pub num_actions: u32,
    /// Label slots, when the run has the auxiliary description loss.
    pub labels: Option<LabelSpec>,
}

/// Shape of the label slots: L tokens per step, K soft targets per token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LabelSpec {
    /// L: tokens per label (padded).
    pub max_tokens: u32,
    /// Vocabulary size: every token id must lie in `0..vocab_size`.
    pub vocab_size: u32,
    /// K of the soft targets, when they are allowed.
    pub soft_top_k: Option<u32>,
}

/// Why a wire observation spec cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    #[error("observation spec field `{field}`: dtype {got} is not one of u8, f32, i64")]
    Dtype { field: String, got: String },
    #[error("observation spec field `{field}` appears twice")]
    Duplicate { field: String },
    #[error("observation spec field `{field}` has shape {shape:?}: more than {MAX_FIELD_ELEMENTS} elements per env")]
    TooLarge { field: String, shape: Vec<u64> },
    #[error("observation spec field `{field}`: dimension {dim} does not fit in usize")]
    Dimension { field: String, dim: u64 },
}

/// The wire form of an observation spec.
pub fn obs_spec_to_proto(spec: &ObsSpec) -> v1::ObsSpec {
    v1::ObsSpec {
        fields: spec.fields.iter().map(field_to_proto).collect(),
    }
}

/// The wire form of one field spec.
pub fn field_to_proto(f: &FieldSpec) -> v1::FieldSpec {
    v1::FieldSpec {
        name: f.name.clone(),
        shape: f.shape.iter().map(|&d| d as u64).collect(),
        dtype: dtype_to_proto(f.dtype) as i32,
        privileged: f.privileged,
        doc: f.doc.clone(),
    }
}

/// The most elements one observation field may have per env (64 Mi: a 4,096² RGB
/// image is 48 Mi), so a peer's spec cannot make a receiver allocate without bound.
pub const MAX_FIELD_ELEMENTS: u64 = 1 << 26;

/// An observation spec from its wire form, refusing unknown dtypes, duplicates and
/// fields of more than [`MAX_FIELD_ELEMENTS`] elements.
pub fn obs_spec_from_proto(spec: &v1::ObsSpec) -> Result<ObsSpec, SpecError> {
    let mut fields: Vec<FieldSpec> = Vec::with_capacity(spec.fields.len());
    for f in &spec.fields {
        if fields.iter().any(|g| g.name == f.name) {
            return Err(SpecError::Duplicate {
                field: f.name.clone(),
            });
        }
        let dtype = dtype_from_proto(f.dtype).ok_or_else(|| SpecError::Dtype {
            field: f.name.clone(),
            got: dtype_name(f.dtype),
        })?;
        let elements = f
            .shape
            .iter()
            .try_fold(1u64, |n, &d| n.checked_mul(d))
            .filter(|&n| n <= MAX_FIELD_ELEMENTS);
        if elements.is_none() {
            return Err(SpecError::TooLarge {
                field: f.name.clone(),
                shape: f.shape.clone(),
            });
        }
        let shape = f
            .shape
            .iter()
            .map(|&d| {
                usize::try_from(d).map_err(|_| SpecError::Dimension {
                    field: f.name.clone(),
                    dim: d,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        fields.push(FieldSpec {
            name: f.name.clone(),
            shape,
            dtype,
            privileged: f.privileged,
            doc: f.doc.clone(),
        });
    }
    Ok(ObsSpec { fields })
}

#[cfg(test)]
mod tests {
    use super::*;
    use descrl_sim::obs::DType;

    #[test]
    fn a_spec_too_large_to_allocate_is_refused_by_name() {
        // Found by the `simulator` fuzz target: a server's spec of [2^32, 2^32] made the
        // actor's batch allocation overflow.
        for shape in [vec![1u64 << 32, 1 << 32], vec![1 << 27], vec![u64::MAX, 2]] {
            let wire = v1::ObsSpec {
                fields: vec![v1::FieldSpec {
                    name: "huge".into(),
                    shape: shape.clone(),
                    dtype: v1::Dtype::F32 as i32,
                    privileged: false,
                    doc: String::new(),
                }],
            };
            let e = obs_spec_from_proto(&wire).unwrap_err().to_string();
            assert!(e.contains("`huge`") && e.contains("more than"), "{e}");
        }
        let ok = v1::ObsSpec {
            fields: vec![v1::FieldSpec {
                name: "rgb".into(),
                shape: vec![128, 128, 3],
                dtype: v1::Dtype::U8 as i32,
                privileged: false,
                doc: String::new(),
            }],
        };
        obs_spec_from_proto(&ok).unwrap();
    }

    #[test]
    fn obs_spec_round_trips() {
        let spec = ObsSpec {
            fields: vec![
                FieldSpec::new("rgb", &[64, 64, 3], DType::U8, false, "egocentric RGB"),
                FieldSpec::new("goal", &[2], DType::F32, true, "oracle"),
            ],
        };
        let back = obs_spec_from_proto(&obs_spec_to_proto(&spec)).unwrap();
        assert_eq!(back, spec);
    }

    #[test]
    fn unknown_dtype_and_duplicates_are_refused() {
        let mut wire = obs_spec_to_proto(&ObsSpec {
            fields: vec![FieldSpec::new("a", &[1], DType::U8, false, "")],
        });
        wire.fields[0].dtype = 0;
        let e = obs_spec_from_proto(&wire).unwrap_err();
        assert_eq!(
            e.to_string(),
            "observation spec field `a`: dtype unspecified is not one of u8, f32, i64"
        );
        wire.fields[0].dtype = v1::Dtype::U8 as i32;
        wire.fields.push(wire.fields[0].clone());
        assert!(matches!(
            obs_spec_from_proto(&wire),
            Err(SpecError::Duplicate { .. })
        ));
    }
}
