"""DescRL checkpoints in Python: the weights as numpy arrays (or torch tensors), the run
config, and what network they are for.

Three kinds of directory hold weights, and `load` takes any of them:

- a learner checkpoint, `RUN/checkpoints/ckpt-XXXXXXXX/`: `model.safetensors`,
  `optimizer.safetensors`, `state.json` (counters, the run config as TOML, a CRC-32 of
  each file) and `model.json`;
- a run directory `RUN/`: its newest checkpoint whose files match their CRCs (as the
  learner's `--resume` picks it);
- a `descrl-learner pretrain` output: `model.safetensors`, `pretrain.json` (the run
  config, the model's CRC-32) and `model.json`.

`model.json` says what network the weights are for, with every preset resolved
(`kind`, `num_actions`, `obs_spec`, `state`, and `mlp` or `policy`); learners and
`pretrain` write it beside the weights, and `descrl-learner probe --checkpoint DIR
--out DIR2` writes one for a directory that lacks it. `Checkpoint.policy()` builds the
numpy forward pass of `descrl.policy` from it.

Safetensors are read here with numpy alone (the format is an 8-byte little-endian
header length, a JSON header of `{name: {dtype, shape, data_offsets}}`, then the raw
little-endian bytes); every header is checked against the file before anything is
read, and a file that does not add up is refused with what was wrong.
"""

from __future__ import annotations

import json
import os
import re
import struct
import tomllib
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MODEL = "model.safetensors"
MODEL_JSON = "model.json"
STATE = "state.json"
PRETRAIN = "pretrain.json"
CHECKPOINT_FORMAT = "descrl-checkpoint/1"
MODEL_FORMAT = "descrl-model/1"
# The largest header a reader accepts (the learner's are a few kB).
MAX_HEADER_BYTES = 100 << 20

_DTYPES = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_CKPT = re.compile(r"^ckpt-(\d{8})$")


class CheckpointError(ValueError):
    """A directory or file that is not a readable DescRL checkpoint; the message says
    which file and what was wrong."""


def parse_safetensors(data: bytes, name: str = "<bytes>") -> dict[str, np.ndarray]:
    """The tensors of safetensors bytes `data`, by name (arrays are copies, writable)."""
    if len(data) < 8:
        raise CheckpointError(f"{name}: {len(data)} bytes, shorter than the 8-byte header length")
    (n,) = struct.unpack("<Q", data[:8])
    if n > MAX_HEADER_BYTES or 8 + n > len(data):
        raise CheckpointError(f"{name}: header length {n} does not fit the file ({len(data)} bytes)")
    try:
        header = json.loads(data[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{name}: the header is not JSON: {e}") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{name}: the header is not a JSON object")
    body = memoryview(data)[8 + n :]
    out = {}
    for key, meta in header.items():
        if key == "__metadata__":
            continue
        try:
            dtype = _DTYPES[meta["dtype"]]
            shape = [int(d) for d in meta["shape"]]
            start, end = (int(o) for o in meta["data_offsets"])
        except (KeyError, TypeError, ValueError) as e:
            allowed = ", ".join(_DTYPES)
            raise CheckpointError(
                f"{name}: tensor {key!r} has a bad entry {meta!r} ({e!r}; dtypes allowed: {allowed})"
            ) from None
        count = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if min(shape, default=0) < 0 or not 0 <= start <= end <= len(body) or end - start != count * dtype.itemsize:
            raise CheckpointError(
                f"{name}: tensor {key!r} ({meta['dtype']} {shape}) has offsets {start}..{end}, "
                f"which do not match its size or the {len(body)} data bytes"
            )
        out[key] = np.frombuffer(body[start:end], dtype=dtype).reshape(shape).copy()
    return out


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The tensors of the safetensors file at `path`, by name, as numpy arrays."""
    with open(path, "rb") as f:
        return parse_safetensors(f.read(), str(path))


def _read_json(path: str) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read it as JSON: {e}") from None


def checkpoints(run_dir: str | os.PathLike) -> list[str]:
    """The checkpoint directories of a run directory, oldest first."""
    root = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(root):
        return []
    names = sorted(n for n in os.listdir(root) if _CKPT.match(n))
    return [os.path.join(root, n) for n in names]


@dataclass
class Checkpoint:
    """What `load` read: the weights, the network description and the run config."""

    path: str
    weights: dict[str, np.ndarray]
    # model.json: kind, num_actions, obs_spec, state, mlp / policy.
    model: dict[str, Any]
    # The run config (the learner's TOML, parsed).
    config: dict[str, Any]
    # state.json's counters (updates, env_steps, ...) for a learner checkpoint, else {}.
    counters: dict[str, Any] = field(default_factory=dict)

    @property
    def updates(self) -> int | None:
        return self.counters.get("updates")

    def policy(self):
        """The network as `descrl.policy.Policy` (numpy forward pass)."""
        from descrl.policy import Policy

        return Policy(self.weights, self.model)

    def torch_weights(self, device: str = "cpu") -> dict:
        """The weights as torch tensors (needs torch installed)."""
        try:
            import torch
        except ImportError:
            raise ImportError("Checkpoint.torch_weights needs torch (pip install torch)") from None
        return {k: torch.from_numpy(v).to(device) for k, v in self.weights.items()}


def _verify(path: str, data: bytes, crc: Any, source: str) -> None:
    if crc is not None and zlib.crc32(data) != int(crc):
        raise CheckpointError(
            f"{path}: CRC-32 {zlib.crc32(data):#010x} but {source} records {int(crc):#010x}: "
            "the file is damaged or was replaced"
        )


def _load_dir(d: str) -> Checkpoint:
    weights_path = os.path.join(d, MODEL)
    counters: dict[str, Any] = {}
    if os.path.exists(os.path.join(d, STATE)):
        state = _read_json(os.path.join(d, STATE))
        if state.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(
                f"{os.path.join(d, STATE)}: format {state.get('format')!r}, this reader knows {CHECKPOINT_FORMAT!r}"
            )
        config_text, crc, source = state.get("config", ""), state.get("model_crc32"), STATE
        counters = dict(state.get("counters", {}))
    elif os.path.exists(os.path.join(d, PRETRAIN)):
        report = _read_json(os.path.join(d, PRETRAIN))
        config_text, crc, source = report.get("config", ""), report.get("model_crc32"), PRETRAIN
    else:
        raise CheckpointError(
            f"{d}: neither a learner checkpoint ({STATE}), a pretrain output ({PRETRAIN}) "
            f"nor a run directory (checkpoints/ckpt-XXXXXXXX)"
        )
    try:
        with open(weights_path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise CheckpointError(f"{weights_path}: {e}") from None
    _verify(weights_path, data, crc, source)
    model_path = os.path.join(d, MODEL_JSON)
    if not os.path.exists(model_path):
        raise CheckpointError(
            f"{model_path}: missing (learners write it with every checkpoint); "
            f"`descrl-learner probe --checkpoint {d} --out DIR` writes one into DIR"
        )
    model = _read_json(model_path)
    if model.get("format") != MODEL_FORMAT:
        raise CheckpointError(f"{model_path}: format {model.get('format')!r}, this reader knows {MODEL_FORMAT!r}")
    try:
        config = tomllib.loads(config_text)
    except tomllib.TOMLDecodeError as e:
        raise CheckpointError(f"{os.path.join(d, source)}: its run config does not parse: {e}") from None
    return Checkpoint(d, parse_safetensors(data, weights_path), model, config, counters)


def load(path: str | os.PathLike) -> Checkpoint:
    """Reads a learner checkpoint, a run directory's newest good checkpoint, or a
    pretrain output (see the module doc). Raises `CheckpointError` naming the file."""
    d = os.fspath(path)
    if not os.path.isdir(d):
        raise CheckpointError(f"{d}: not a directory")
    found = checkpoints(d)
    if not found:
        return _load_dir(d)
    errors = []
    for c in reversed(found):
        try:
            return _load_dir(c)
        except CheckpointError as e:
            errors.append(str(e))
    raise CheckpointError(f"{d}: no checkpoint reads: " + "; ".join(errors))
