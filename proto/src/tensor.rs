//! Tensors on the wire: encoding plain slices and `descrl-sim` buffers into
//! [`Tensor`]s and back.
//!
//! A [`Tensor`] is `{dtype, shape, bytes}` with the elements little-endian and
//! row-major. This module only converts; it trusts nothing it decodes beyond what it
//! checks itself (dtype and byte length). Checking a received tensor against what a
//! spec expects (shape, finite values) is `descrl_transport::validate`'s job.

use crate::v1::{Dtype, NamedTensor, Tensor};
use bytes::Bytes;
use descrl_sim::obs::{names, Buffer, DType, ObsBatch};

/// Why a tensor could not be built or read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TensorError {
    /// The element count of the data does not match the shape.
    #[error("tensor `{field}`: shape {shape:?} holds {expected} elements, the data has {got}")]
    Numel {
        field: String,
        shape: Vec<u64>,
        expected: u64,
        got: u64,
    },
    /// The tensor holds another element type than the reader asked for.
    #[error("tensor `{field}`: expected dtype {expected}, got {got}")]
    Dtype {
        field: String,
        expected: &'static str,
        got: String,
    },
    /// `bytes` is not `product(shape) * size(dtype)` long.
    #[error("tensor `{field}`: {0}", field = .0.field)]
    ByteLength(ByteLength),
    /// The shape's element count does not fit in memory.
    #[error("tensor `{field}`: shape {shape:?} overflows")]
    Overflow { field: String, shape: Vec<u64> },
}

/// A tensor's bytes are not `product(shape) * size(dtype)` long: the codec's error and
/// segment validation's (which names the field without "tensor").
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("shape {shape:?} of {dtype} needs {expected} bytes, got {got}")]
pub struct ByteLength {
    pub field: String,
    pub shape: Vec<u64>,
    pub dtype: &'static str,
    pub expected: u64,
    pub got: u64,
}

/// Name of a wire dtype for messages (`"u8"`, `"f32"`, `"i64"`, or the raw value).
pub fn dtype_name(raw: i32) -> String {
    match Dtype::try_from(raw) {
        Ok(Dtype::U8) => "u8".into(),
        Ok(Dtype::F32) => "f32".into(),
        Ok(Dtype::I64) => "i64".into(),
        Ok(Dtype::Unspecified) => "unspecified".into(),
        Err(_) => format!("unknown ({raw})"),
    }
}

/// The wire dtype of a simulator dtype.
pub fn dtype_to_proto(d: DType) -> Dtype {
    match d {
        DType::U8 => Dtype::U8,
        DType::F32 => Dtype::F32,
        DType::I64 => Dtype::I64,
    }
}

/// The simulator dtype of a wire dtype; `None` for unspecified or unknown values.
pub fn dtype_from_proto(raw: i32) -> Option<DType> {
    match Dtype::try_from(raw) {
        Ok(Dtype::U8) => Some(DType::U8),
        Ok(Dtype::F32) => Some(DType::F32),
        Ok(Dtype::I64) => Some(DType::I64),
        _ => None,
    }
}

/// Short name of a simulator dtype.
pub fn sim_dtype_name(d: DType) -> &'static str {
    match d {
        DType::U8 => "u8",
        DType::F32 => "f32",
        DType::I64 => "i64",
    }
}

/// Number of elements of a shape, or `None` on overflow.
pub fn numel(shape: &[u64]) -> Option<u64> {
    shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d))
}

fn shape_u64(shape: &[usize]) -> Vec<u64> {
    shape.iter().map(|&d| d as u64).collect()
}

fn check_numel(shape: &[usize], len: usize) -> Result<(), TensorError> {
    let shape = shape_u64(shape);
    let expected = numel(&shape).ok_or_else(|| TensorError::Overflow {
        field: String::new(),
        shape: shape.clone(),
    })?;
    if expected != len as u64 {
        return Err(TensorError::Numel {
            field: String::new(),
            shape,
            expected,
            got: len as u64,
        });
    }
    Ok(())
}

/// Little-endian bytes of plain numbers. On little-endian targets this is one copy of
/// the memory as it is; elsewhere each element is swapped.
#[cfg_attr(target_endian = "little", allow(dead_code))]
trait LeBytes: Copy {
    const SIZE: usize;
    fn put_le(self, out: &mut Vec<u8>);
}

impl LeBytes for f32 {
    const SIZE: usize = 4;
    fn put_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl LeBytes for i64 {
    const SIZE: usize = 8;
    fn put_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

fn le_bytes<T: LeBytes>(data: &[T]) -> Vec<u8> {
    #[cfg(target_endian = "little")]
    {
        // SAFETY: `T` is f32 or i64 (sealed by the private trait): plain data with no
        // padding and no invalid bit patterns as bytes, so viewing the slice's memory
        // as `size_of_val(data)` bytes is sound; the view lives only for the copy.
        let raw = unsafe {
            std::slice::from_raw_parts(data.as_ptr().cast::<u8>(), std::mem::size_of_val(data))
        };
        raw.to_vec()
    }
    #[cfg(not(target_endian = "little"))]
    {
        let mut out = Vec::with_capacity(data.len() * T::SIZE);
        for &x in data {
            x.put_le(&mut out);
        }
        out
    }
}

/// A u8 tensor of `shape` from `data` (row-major).
pub fn from_u8(shape: &[usize], data: &[u8]) -> Result<Tensor, TensorError> {
    check_numel(shape, data.len())?;
    Ok(Tensor {
        dtype: Dtype::U8 as i32,
        shape: shape_u64(shape),
        bytes: Bytes::copy_from_slice(data),
    })
}

/// An f32 tensor of `shape` from `data` (row-major).
pub fn from_f32(shape: &[usize], data: &[f32]) -> Result<Tensor, TensorError> {
    check_numel(shape, data.len())?;
    Ok(Tensor {
        dtype: Dtype::F32 as i32,
        shape: shape_u64(shape),
        bytes: Bytes::from(le_bytes(data)),
    })
}

/// An i64 tensor of `shape` from `data` (row-major).
pub fn from_i64(shape: &[usize], data: &[i64]) -> Result<Tensor, TensorError> {
    check_numel(shape, data.len())?;
    Ok(Tensor {
        dtype: Dtype::I64 as i32,
        shape: shape_u64(shape),
        bytes: Bytes::from(le_bytes(data)),
    })
}

/// A u8 tensor of 0/1 from booleans (dones).
pub fn from_bool(shape: &[usize], data: &[bool]) -> Result<Tensor, TensorError> {
    let bytes: Vec<u8> = data.iter().map(|&b| u8::from(b)).collect();
    from_u8(shape, &bytes)
}

/// A tensor from a simulator buffer, with its dtype.
pub fn from_buffer(shape: &[usize], buffer: &Buffer) -> Result<Tensor, TensorError> {
    match buffer {
        Buffer::U8(v) => from_u8(shape, v),
        Buffer::F32(v) => from_f32(shape, v),
        Buffer::I64(v) => from_i64(shape, v),
    }
}

/// Checks dtype and byte length; the error names the tensor `field`.
fn expect(t: &Tensor, field: &str, dtype: Dtype) -> Result<(), TensorError> {
    if t.dtype != dtype as i32 {
        return Err(TensorError::Dtype {
            field: field.to_string(),
            expected: match dtype {
                Dtype::U8 => "u8",
                Dtype::F32 => "f32",
                Dtype::I64 => "i64",
                Dtype::Unspecified => "unspecified",
            },
            got: dtype_name(t.dtype),
        });
    }
    check_byte_length(t, field)
}

/// Checks that `bytes` is exactly `product(shape) * size(dtype)` long (dtype known).
pub fn check_byte_length(t: &Tensor, field: &str) -> Result<(), TensorError> {
    let Some(d) = dtype_from_proto(t.dtype) else {
        return Err(TensorError::Dtype {
            field: field.to_string(),
            expected: "u8, f32 or i64",
            got: dtype_name(t.dtype),
        });
    };
    let n = numel(&t.shape).ok_or_else(|| TensorError::Overflow {
        field: field.to_string(),
        shape: t.shape.clone(),
    })?;
    let expected = n
        .checked_mul(d.size() as u64)
        .ok_or_else(|| TensorError::Overflow {
            field: field.to_string(),
            shape: t.shape.clone(),
        })?;
    if expected != t.bytes.len() as u64 {
        return Err(TensorError::ByteLength(ByteLength {
            field: field.to_string(),
            shape: t.shape.clone(),
            dtype: sim_dtype_name(d),
            expected,
            got: t.bytes.len() as u64,
        }));
    }
    Ok(())
}

/// The elements of a u8 tensor.
pub fn to_u8(t: &Tensor, field: &str) -> Result<Vec<u8>, TensorError> {
    expect(t, field, Dtype::U8)?;
    Ok(t.bytes.to_vec())
}

/// The elements of an f32 tensor.
pub fn to_f32(t: &Tensor, field: &str) -> Result<Vec<f32>, TensorError> {
    expect(t, field, Dtype::F32)?;
    Ok(t.bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// The elements of an i64 tensor.
pub fn to_i64(t: &Tensor, field: &str) -> Result<Vec<i64>, TensorError> {
    expect(t, field, Dtype::I64)?;
    Ok(t.bytes
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect())
}

/// A simulator buffer from a tensor of the given dtype.
pub fn to_buffer(t: &Tensor, field: &str, dtype: DType) -> Result<Buffer, TensorError> {
    Ok(match dtype {
        DType::U8 => Buffer::U8(to_u8(t, field)?),
        DType::F32 => Buffer::F32(to_f32(t, field)?),
        DType::I64 => Buffer::I64(to_i64(t, field)?),
    })
}

/// The observations of a vector env as named tensors, `[num_envs, ...field shape]`
/// each, in spec order.
pub fn obs_batch_to_tensors(batch: &ObsBatch) -> Result<Vec<NamedTensor>, TensorError> {
    batch
        .spec
        .fields
        .iter()
        .zip(&batch.buffers)
        .map(|(f, b)| {
            let mut shape = vec![batch.num_envs];
            shape.extend_from_slice(&f.shape);
            let tensor = from_buffer(&shape, b).map_err(|e| with_field(e, &f.name))?;
            Ok(NamedTensor {
                name: f.name.clone(),
                tensor: Some(tensor),
            })
        })
        .collect()
}

/// Puts a field name into an error made without one.
pub(crate) fn with_field(e: TensorError, name: &str) -> TensorError {
    match e {
        TensorError::Numel {
            shape,
            expected,
            got,
            ..
        } => TensorError::Numel {
            field: name.to_string(),
            shape,
            expected,
            got,
        },
        TensorError::Overflow { shape, .. } => TensorError::Overflow {
            field: name.to_string(),
            shape,
        },
        other => other,
    }
}

/// Packs frames into an `ObservationWindow` (what an actor or a test sends to the
/// teacher): `n` frames of `resolution` px — `rgb` u8 [n, R, R, 3], `depth` f32
/// [n, R, R, 1], `semantic` u8 [n, R, R] — with `n` = the number of actions.
pub fn observation_window(
    resolution: usize,
    rgb: &[u8],
    depth: &[f32],
    semantic: &[u8],
    actions: &[i64],
    mode: crate::v1::WindowMode,
) -> Result<crate::v1::ObservationWindow, TensorError> {
    let (n, r) = (actions.len(), resolution);
    let named = |name: &str, t| NamedTensor {
        name: name.into(),
        tensor: Some(t),
    };
    Ok(crate::v1::ObservationWindow {
        frames: vec![
            named(names::RGB, from_u8(&[n, r, r, 3], rgb)?),
            named(names::DEPTH, from_f32(&[n, r, r, 1], depth)?),
            named(names::SEMANTIC, from_u8(&[n, r, r], semantic)?),
        ],
        actions: Some(from_i64(&[n], actions)?),
        mode: mode as i32,
        frame_mask: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use descrl_sim::obs::{FieldSpec, ObsSpec};

    #[test]
    fn f32_and_i64_round_trip_little_endian() {
        let t = from_f32(&[2], &[1.5, -2.0]).unwrap();
        assert_eq!(&t.bytes[..4], &1.5f32.to_le_bytes());
        assert_eq!(to_f32(&t, "x").unwrap(), vec![1.5, -2.0]);
        let t = from_i64(&[1, 3], &[-1, 0, i64::MAX]).unwrap();
        assert_eq!(t.bytes.len(), 24);
        assert_eq!(to_i64(&t, "a").unwrap(), vec![-1, 0, i64::MAX]);
        let t = from_bool(&[3], &[true, false, true]).unwrap();
        assert_eq!(to_u8(&t, "d").unwrap(), vec![1, 0, 1]);
    }

    #[test]
    fn wrong_element_count_is_refused() {
        let e = from_f32(&[2, 2], &[0.0; 3]).unwrap_err();
        assert!(
            e.to_string().contains("holds 4 elements, the data has 3"),
            "{e}"
        );
    }

    #[test]
    fn reading_another_dtype_names_both() {
        let t = from_u8(&[2], &[1, 2]).unwrap();
        let e = to_f32(&t, "depth").unwrap_err();
        assert_eq!(e.to_string(), "tensor `depth`: expected dtype f32, got u8");
    }

    #[test]
    fn short_bytes_are_refused() {
        let mut t = from_f32(&[4], &[0.0; 4]).unwrap();
        t.bytes = t.bytes.slice(..15);
        let e = to_f32(&t, "v").unwrap_err();
        assert_eq!(
            e.to_string(),
            "tensor `v`: shape [4] of f32 needs 16 bytes, got 15"
        );
    }

    #[test]
    fn overflowing_shape_is_refused() {
        let t = Tensor {
            dtype: Dtype::U8 as i32,
            shape: vec![u64::MAX, 2],
            bytes: Bytes::new(),
        };
        assert!(matches!(
            check_byte_length(&t, "x"),
            Err(TensorError::Overflow { .. })
        ));
    }

    #[test]
    fn obs_batch_round_trips() {
        let spec = ObsSpec {
            fields: vec![
                FieldSpec::new("rgb", &[2, 2, 3], DType::U8, false, ""),
                FieldSpec::new("pose", &[4], DType::F32, false, ""),
            ],
        };
        let mut batch = ObsBatch::new(spec, 2);
        if let Buffer::F32(v) = &mut batch.buffers[1] {
            v[5] = 7.0;
        }
        let ts = obs_batch_to_tensors(&batch).unwrap();
        assert_eq!(ts[0].name, "rgb");
        let rgb = ts[0].tensor.as_ref().unwrap();
        assert_eq!(rgb.shape, vec![2, 2, 2, 3]);
        let pose = to_buffer(ts[1].tensor.as_ref().unwrap(), "pose", DType::F32).unwrap();
        assert_eq!(pose, batch.buffers[1]);
    }
}
