//! Observations as tensors, and the checks that a config fits an observation spec.
//!
//! [`ObsTensors`] holds one tensor per field with the batch dimensions first
//! (`[N, ...shape]` from an [`ObsBatch`], or `[B, M, ...shape]` for a memory window).
//! [`require_field`] is what every network calls at construction, so a config that
//! does not fit the simulator's spec fails before any forward pass, naming the field.

use std::collections::BTreeMap;

use descrl_sim::obs::{Buffer, DType, FieldSpec, ObsBatch, ObsSpec};
use tch::{Device, Kind, Tensor};

use crate::{ModelError, Result};

/// Field names the networks read (the simulator's names).
pub use descrl_sim::obs::names;

/// Named tensors sharing their leading (batch) dimensions.
#[derive(Debug, Default)]
pub struct ObsTensors {
    pub fields: BTreeMap<String, Tensor>,
}

impl ObsTensors {
    /// Copies every field of `batch` into a tensor `[num_envs, ...shape]` on `device`.
    pub fn from_batch(batch: &ObsBatch, device: Device) -> Result<ObsTensors> {
        let mut fields = BTreeMap::new();
        for (spec, buf) in batch.spec.fields.iter().zip(&batch.buffers) {
            let mut shape = vec![batch.num_envs as i64];
            shape.extend(spec.shape.iter().map(|&s| s as i64));
            let t = match buf {
                Buffer::U8(v) => Tensor::from_slice(v),
                Buffer::F32(v) => Tensor::from_slice(v),
                Buffer::I64(v) => Tensor::from_slice(v),
            };
            fields.insert(
                spec.name.clone(),
                t.view(shape.as_slice()).to_device(device),
            );
        }
        Ok(ObsTensors { fields })
    }

    /// A field, or an error listing the fields there are.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.fields.get(name).ok_or_else(|| {
            let have: Vec<&str> = self.fields.keys().map(String::as_str).collect();
            ModelError::input(
                name,
                "a field of the observations",
                format!("absent; have {}", have.join(", ")),
            )
        })
    }

    pub fn insert(&mut self, name: &str, t: Tensor) {
        self.fields.insert(name.to_string(), t);
    }

    /// Every field with its `lead` leading dims merged into one (`[B, M, ..] -> [B*M, ..]`).
    pub fn flatten_leading(&self, lead: usize) -> ObsTensors {
        let fields = self
            .fields
            .iter()
            .map(|(k, t)| {
                let s = t.size();
                let n: i64 = s[..lead].iter().product();
                let mut shape = vec![n];
                shape.extend_from_slice(&s[lead..]);
                (k.clone(), t.reshape(shape.as_slice()))
            })
            .collect();
        ObsTensors { fields }
    }

    /// Every field repeated `m` times along a new dim 1 (`[B, ..] -> [B, m, ..]`), as a
    /// window of identical steps; used by tests and benchmarks.
    pub fn tile_window(&self, m: i64) -> ObsTensors {
        let fields = self
            .fields
            .iter()
            .map(|(k, t)| {
                let t = t.unsqueeze(1);
                let mut rep = vec![1i64; t.dim()];
                rep[1] = m;
                (k.clone(), t.repeat(rep.as_slice()).contiguous())
            })
            .collect();
        ObsTensors { fields }
    }

    /// The tensors for the envs/rows `idx` (along dim 0).
    pub fn select(&self, idx: &Tensor) -> ObsTensors {
        let fields = self
            .fields
            .iter()
            .map(|(k, t)| (k.clone(), t.index_select(0, idx)))
            .collect();
        ObsTensors { fields }
    }
}

/// The tch kind of a simulator dtype.
pub fn kind_of(dtype: DType) -> Kind {
    match dtype {
        DType::U8 => Kind::Uint8,
        DType::F32 => Kind::Float,
        DType::I64 => Kind::Int64,
    }
}

/// The field `name` of `spec`, checked for `dtype` and rank, or an error naming the
/// field and the config field that asked for it. Privileged fields are refused unless
/// `privileged_ok` (policy inputs must never be privileged).
pub fn require_field<'a>(
    spec: &'a ObsSpec,
    name: &str,
    dtype: DType,
    rank: usize,
    config_field: &str,
    privileged_ok: bool,
) -> Result<&'a FieldSpec> {
    let f = spec.fields.iter().find(|f| f.name == name).ok_or_else(|| {
        ModelError::obs(
            name,
            format!(
                "not in the observation spec (have {})",
                spec.names().join(", ")
            ),
            config_field,
        )
    })?;
    if f.dtype != dtype {
        return Err(ModelError::obs(
            name,
            format!("dtype is {:?}, the network needs {dtype:?}", f.dtype),
            config_field,
        ));
    }
    if f.shape.len() != rank {
        return Err(ModelError::obs(
            name,
            format!(
                "shape {:?} has rank {}, the network needs rank {rank}",
                f.shape,
                f.shape.len()
            ),
            config_field,
        ));
    }
    if f.privileged && !privileged_ok {
        return Err(ModelError::obs(
            name,
            "is privileged (training-only) and may not be a policy input",
            config_field,
        ));
    }
    Ok(f)
}
