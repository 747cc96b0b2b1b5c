//! The observation spec: named arrays with shape and dtype, and their batch buffers.
//!
//! Every env describes what it observes through one [`ObsSpec`]; the actor, the
//! learner and the wire format all read shapes and dtypes from it, so adding a sensor
//! is adding a field. Fields marked `privileged` exist only for training (the oracle,
//! auxiliary losses, the teacher) and must never reach the policy.
//!
//! A [`ObsBatch`] holds one contiguous buffer per field for all envs of a vector
//! env, env-major (`[num_envs, ...shape]`), so batched inference reads it as is.

use serde::{Deserialize, Serialize};

use crate::{Result, SimError};

/// The field names of the simulator's specs: every crate that reads a field by name
/// uses these.
pub mod names {
    pub const RGB: &str = "rgb";
    pub const DEPTH: &str = "depth";
    pub const SEMANTIC: &str = "semantic";
    pub const SPECTROGRAM: &str = "spectrogram";
    pub const POSE: &str = "pose";
    pub const PREV_ACTION: &str = "prev_action";
    pub const CATEGORY: &str = "category";
    pub const INSTRUCTION: &str = "instruction";
    pub const POINT_GOAL: &str = "point_goal";
    pub const GOAL_CATEGORY: &str = "goal_category";
    pub const GEODESIC_DISTANCE: &str = "geodesic_distance";
    pub const ORACLE_ACTION: &str = "oracle_action";
    pub const IS_SILENT: &str = "is_silent";
    /// CartPole's four state variables.
    pub const STATE: &str = "state";
}

/// Element type of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    U8,
    F32,
    I64,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::F32 => 4,
            DType::I64 => 8,
        }
    }
}

/// One named array.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
    /// Training-only (oracle, ground truth): never a policy input.
    pub privileged: bool,
    pub doc: String,
}

impl FieldSpec {
    pub fn new(name: &str, shape: &[usize], dtype: DType, privileged: bool, doc: &str) -> Self {
        FieldSpec {
            name: name.to_string(),
            shape: shape.to_vec(),
            dtype,
            privileged,
            doc: doc.to_string(),
        }
    }

    /// Elements per env.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// What an env observes.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ObsSpec {
    pub fields: Vec<FieldSpec>,
}

impl ObsSpec {
    /// Index of a field by name.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.fields.iter().position(|f| f.name == name)
    }

    /// A field by name, or an error listing the fields there are.
    pub fn field(&self, name: &str) -> Result<&FieldSpec> {
        self.fields
            .iter()
            .find(|f| f.name == name)
            .ok_or_else(|| SimError::UnknownName {
                kind: "observation field",
                name: name.to_string(),
                allowed: self.names().join(", "),
            })
    }

    pub fn names(&self) -> Vec<&str> {
        self.fields.iter().map(|f| f.name.as_str()).collect()
    }

    /// The spec without its privileged fields: what a policy may see.
    pub fn policy_view(&self) -> ObsSpec {
        ObsSpec {
            fields: self
                .fields
                .iter()
                .filter(|f| !f.privileged)
                .cloned()
                .collect(),
        }
    }
}

/// A field's storage for a batch of envs.
#[derive(Debug, Clone, PartialEq)]
pub enum Buffer {
    U8(Vec<u8>),
    F32(Vec<f32>),
    I64(Vec<i64>),
}

impl Buffer {
    fn zeros(dtype: DType, len: usize) -> Buffer {
        match dtype {
            DType::U8 => Buffer::U8(vec![0; len]),
            DType::F32 => Buffer::F32(vec![0.0; len]),
            DType::I64 => Buffer::I64(vec![0; len]),
        }
    }

    pub fn as_f32(&self) -> Option<&[f32]> {
        match self {
            Buffer::F32(v) => Some(v),
            _ => None,
        }
    }
    pub fn as_u8(&self) -> Option<&[u8]> {
        match self {
            Buffer::U8(v) => Some(v),
            _ => None,
        }
    }
    pub fn as_i64(&self) -> Option<&[i64]> {
        match self {
            Buffer::I64(v) => Some(v),
            _ => None,
        }
    }
}

/// Observations of all envs, one buffer per field.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsBatch {
    pub spec: ObsSpec,
    pub num_envs: usize,
    pub buffers: Vec<Buffer>,
}

/// Mutable per-field slices of a contiguous range of envs.
pub struct ObsChunk<'a> {
    fields: Vec<ChunkField<'a>>,
}

enum ChunkField<'a> {
    U8(&'a mut [u8], usize),
    F32(&'a mut [f32], usize),
    I64(&'a mut [i64], usize),
}

impl ObsBatch {
    /// Zeroed buffers for `num_envs` envs.
    pub fn new(spec: ObsSpec, num_envs: usize) -> ObsBatch {
        let buffers = spec
            .fields
            .iter()
            .map(|f| Buffer::zeros(f.dtype, f.numel() * num_envs))
            .collect();
        ObsBatch {
            spec,
            num_envs,
            buffers,
        }
    }

    /// The buffer of a field by name.
    pub fn get(&self, name: &str) -> Result<&Buffer> {
        let i = self.spec.index(name).ok_or_else(|| SimError::UnknownName {
            kind: "observation field",
            name: name.to_string(),
            allowed: self.spec.names().join(", "),
        })?;
        Ok(&self.buffers[i])
    }

    /// A copy of envs `envs` (a range of this batch's), in order.
    pub fn rows(&self, envs: std::ops::Range<usize>) -> ObsBatch {
        let buffers = self
            .spec
            .fields
            .iter()
            .zip(&self.buffers)
            .map(|(f, b)| {
                let (from, to) = (envs.start * f.numel(), envs.end * f.numel());
                match b {
                    Buffer::U8(v) => Buffer::U8(v[from..to].to_vec()),
                    Buffer::F32(v) => Buffer::F32(v[from..to].to_vec()),
                    Buffer::I64(v) => Buffer::I64(v[from..to].to_vec()),
                }
            })
            .collect();
        ObsBatch {
            spec: self.spec.clone(),
            num_envs: envs.len(),
            buffers,
        }
    }

    /// Splits the buffers into chunks of consecutive envs (`chunk_envs` each, the last
    /// may be shorter), so threads can write disjoint envs at once.
    pub fn chunks(&mut self, chunk_envs: usize) -> Vec<ObsChunk<'_>> {
        let chunk_envs = chunk_envs.max(1);
        let n_chunks = self.num_envs.div_ceil(chunk_envs);
        let mut chunks: Vec<ObsChunk> = (0..n_chunks)
            .map(|_| ObsChunk {
                fields: Vec::with_capacity(self.buffers.len()),
            })
            .collect();
        for (field, buffer) in self.spec.fields.iter().zip(self.buffers.iter_mut()) {
            let stride = field.numel();
            if stride == 0 {
                // `chunks_mut` yields nothing for an empty buffer: give each chunk an empty slice.
                for c in chunks.iter_mut() {
                    c.fields.push(ChunkField::U8(&mut [], 0));
                }
                continue;
            }
            let size = stride * chunk_envs;
            match buffer {
                Buffer::U8(v) => {
                    for (c, s) in chunks.iter_mut().zip(v.chunks_mut(size)) {
                        c.fields.push(ChunkField::U8(s, stride));
                    }
                }
                Buffer::F32(v) => {
                    for (c, s) in chunks.iter_mut().zip(v.chunks_mut(size)) {
                        c.fields.push(ChunkField::F32(s, stride));
                    }
                }
                Buffer::I64(v) => {
                    for (c, s) in chunks.iter_mut().zip(v.chunks_mut(size)) {
                        c.fields.push(ChunkField::I64(s, stride));
                    }
                }
            }
        }
        chunks
    }
}

impl ObsChunk<'_> {
    /// The rgb (u8), depth (f32) and semantic (u8) fields of one env at once (disjoint
    /// borrows), each `None` when the field is absent.
    #[allow(clippy::type_complexity)]
    pub fn view_fields(
        &mut self,
        rgb: Option<usize>,
        depth: Option<usize>,
        semantic: Option<usize>,
        env: usize,
    ) -> (Option<&mut [u8]>, Option<&mut [f32]>, Option<&mut [u8]>) {
        let (mut r, mut d, mut s) = (None, None, None);
        for (i, field) in self.fields.iter_mut().enumerate() {
            let wanted = Some(i);
            match field {
                ChunkField::U8(v, stride) => {
                    let slice = &mut v[env * *stride..(env + 1) * *stride];
                    if wanted == rgb {
                        r = Some(slice);
                    } else if wanted == semantic {
                        s = Some(slice);
                    }
                }
                ChunkField::F32(v, stride) if wanted == depth => {
                    d = Some(&mut v[env * *stride..(env + 1) * *stride]);
                }
                _ => {}
            }
        }
        (r, d, s)
    }

    /// Field `field` of the chunk's env `env` (0-based within the chunk), as f32.
    /// Panics only on a spec/dtype mismatch, which is a programming error.
    pub fn f32(&mut self, field: usize, env: usize) -> &mut [f32] {
        match &mut self.fields[field] {
            ChunkField::F32(s, stride) => &mut s[env * *stride..(env + 1) * *stride],
            _ => panic!("observation field {field} is not f32"),
        }
    }
    pub fn u8(&mut self, field: usize, env: usize) -> &mut [u8] {
        match &mut self.fields[field] {
            ChunkField::U8(s, stride) => &mut s[env * *stride..(env + 1) * *stride],
            _ => panic!("observation field {field} is not u8"),
        }
    }
    pub fn i64(&mut self, field: usize, env: usize) -> &mut [i64] {
        match &mut self.fields[field] {
            ChunkField::I64(s, stride) => &mut s[env * *stride..(env + 1) * *stride],
            _ => panic!("observation field {field} is not i64"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_write_disjoint_envs() {
        let spec = ObsSpec {
            fields: vec![
                FieldSpec::new("a", &[2], DType::F32, false, ""),
                FieldSpec::new("b", &[1], DType::I64, true, ""),
            ],
        };
        let mut batch = ObsBatch::new(spec, 5);
        {
            let mut chunks = batch.chunks(2);
            assert_eq!(chunks.len(), 3);
            for (ci, chunk) in chunks.iter_mut().enumerate() {
                for e in 0..2 {
                    let env = ci * 2 + e;
                    if env >= 5 {
                        break;
                    }
                    chunk
                        .f32(0, e)
                        .copy_from_slice(&[env as f32, -(env as f32)]);
                    chunk.i64(1, e)[0] = env as i64 * 10;
                }
            }
        }
        assert_eq!(
            batch.get("a").unwrap().as_f32().unwrap(),
            &[0.0, -0.0, 1.0, -1.0, 2.0, -2.0, 3.0, -3.0, 4.0, -4.0]
        );
        assert_eq!(
            batch.get("b").unwrap().as_i64().unwrap(),
            &[0, 10, 20, 30, 40]
        );
        assert!(batch
            .get("c")
            .unwrap_err()
            .to_string()
            .contains("allowed are a, b"));
        assert_eq!(batch.spec.policy_view().names(), vec!["a"]);
    }
}
