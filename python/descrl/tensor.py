"""`descrl.v1.Tensor` <-> numpy: dtype, shape and little-endian row-major bytes."""

import numpy as np

from descrl.v1 import tensor_pb2

_TO_NUMPY = {
    tensor_pb2.DTYPE_U8: np.dtype("u1"),
    tensor_pb2.DTYPE_F32: np.dtype("<f4"),
    tensor_pb2.DTYPE_I64: np.dtype("<i8"),
}
_NAMES = {tensor_pb2.DTYPE_U8: "u8", tensor_pb2.DTYPE_F32: "f32", tensor_pb2.DTYPE_I64: "i64"}


class TensorError(ValueError):
    """A tensor that does not decode (what was wrong, and what is allowed)."""


def dtype_of(array_dtype):
    """The wire dtype of a numpy dtype (u8, f32, i64; bool travels as u8)."""
    d = np.dtype(array_dtype)
    if d == np.bool_ or d == np.uint8:
        return tensor_pb2.DTYPE_U8
    if d.kind == "f":
        return tensor_pb2.DTYPE_F32
    if d.kind in "iu":
        return tensor_pb2.DTYPE_I64
    raise TensorError(f"dtype {d} has no wire form: allowed are uint8/bool, float, int")


def to_tensor(array, dtype=None):
    """A wire tensor of `array` (converted to `dtype`, a wire dtype, when given)."""
    a = np.asarray(array)
    wire = dtype if dtype is not None else dtype_of(a.dtype)
    a = np.ascontiguousarray(a, dtype=_TO_NUMPY[wire])
    return tensor_pb2.Tensor(dtype=wire, shape=list(a.shape), bytes=a.tobytes())


def to_numpy(t, field="tensor", dtype=None):
    """The array of a wire tensor, checked: known dtype (or `dtype`), byte length."""
    if t.dtype not in _TO_NUMPY:
        raise TensorError(f"tensor `{field}`: dtype {t.dtype} is not one of u8, f32, i64")
    if dtype is not None and t.dtype != dtype:
        raise TensorError(f"tensor `{field}`: expected dtype {_NAMES[dtype]}, got {_NAMES[t.dtype]}")
    d = _TO_NUMPY[t.dtype]
    n = int(np.prod(t.shape, dtype=np.int64)) if len(t.shape) else 1
    if len(t.bytes) != n * d.itemsize:
        raise TensorError(
            f"tensor `{field}`: shape {list(t.shape)} of {_NAMES[t.dtype]} needs {n * d.itemsize} bytes, got {len(t.bytes)}"
        )
    return np.frombuffer(t.bytes, dtype=d).reshape(tuple(t.shape))
