"""Clients of the learner's and the teacher's gRPC services.

- `Learner(addr)`: `health()`, `register(...)` (an actor's hello: id, session key, the
  run config and observation spec), and `watch_weights(...)`, which yields every new
  policy version as `(version, weights)` with the chunks put together and their CRC-32
  checked (`weights` is a dict of numpy arrays by variable name, the names of
  `model.safetensors`: `descrl.policy.Policy(weights, model)` runs them).
- `Teacher(addr)`: `describe(frames, actions, ...)`, the description of one window of
  observations, and `label(windows)`, many at once over the `Label` stream.

Addresses are `host:port` (plaintext: the services allow it on loopback only) or
`https://host:port` (TLS, trusting `tls_ca`, e.g. the `ca.pem` of `descrl-learner
certs`; `tls_cert`/`tls_key` for mutual TLS). The run's token is sent on every call as
`authorization: Bearer <token>`: `token=`, else the file `token_file=`, else the
environment's `DESCRL_TOKEN_FILE` or `DESCRL_TOKEN`, as the Rust clients take it.
Errors of the services come back as `grpc.RpcError` with the service's message; a
weight blob that does not add up raises `WeightError`.
"""

from __future__ import annotations

import os
import socket
import zlib
from dataclasses import dataclass
from typing import Iterable, Iterator

import grpc
import numpy as np

from descrl.checkpoint import parse_safetensors
from descrl.tensor import to_numpy, to_tensor
from descrl.v1 import (
    learner_pb2,
    learner_pb2_grpc,
    tensor_pb2,
    teacher_pb2,
    teacher_pb2_grpc,
)

# The learner's `descrl_proto::PROTOCOL_VERSION` this package speaks.
PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 256 << 20
# The largest weight blob `watch_weights` puts together.
MAX_WEIGHT_BYTES = 1 << 30
ACTOR_ID_KEY = "x-descrl-actor-id"
SESSION_KEY = "x-descrl-session"

_MODES = {
    "past": teacher_pb2.WINDOW_MODE_PAST,
    "future": teacher_pb2.WINDOW_MODE_FUTURE,
    "past_future": teacher_pb2.WINDOW_MODE_PAST_FUTURE,
}
_DECODINGS = {
    "greedy": teacher_pb2.DECODING_GREEDY,
    "top_k": teacher_pb2.DECODING_TOP_K,
    "top_p": teacher_pb2.DECODING_TOP_P,
}
_PLANES = {"grpc": learner_pb2.DATA_PLANE_GRPC, "shm": learner_pb2.DATA_PLANE_SHM}


class WeightError(ValueError):
    """A weight version whose chunks do not make a whole, checked blob."""


def _token(token: str | None, token_file: str | None) -> str | None:
    if token is not None:
        return token.strip()
    path = token_file or os.environ.get("DESCRL_TOKEN_FILE")
    if path:
        with open(path, encoding="utf-8") as f:
            return f.read().strip()
    env = os.environ.get("DESCRL_TOKEN")
    return env.strip() if env else None


def _read(path: str | None) -> bytes | None:
    if path is None:
        return None
    with open(path, "rb") as f:
        return f.read()


def channel(
    addr: str,
    token: str | None = None,
    token_file: str | None = None,
    tls_ca: str | None = None,
    tls_cert: str | None = None,
    tls_key: str | None = None,
) -> tuple[grpc.Channel, list[tuple[str, str]]]:
    """A channel to `addr` and the metadata every call carries (the token)."""
    options = [
        ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
        ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ]
    for scheme in ("http://", "https://"):
        if addr.startswith(scheme):
            target = addr[len(scheme) :]
            break
    else:
        target = addr
    if addr.startswith("https://"):
        if (tls_cert is None) != (tls_key is None):
            raise ValueError("tls_cert and tls_key go together (mutual TLS): give both or neither")
        creds = grpc.ssl_channel_credentials(
            root_certificates=_read(tls_ca), private_key=_read(tls_key), certificate_chain=_read(tls_cert)
        )
        ch = grpc.secure_channel(target, creds, options=options)
    else:
        if tls_ca or tls_cert:
            raise ValueError(f"{addr}: TLS options given for a plaintext address (use https://{target})")
        ch = grpc.insecure_channel(target, options=options)
    tok = _token(token, token_file)
    return ch, ([("authorization", f"Bearer {tok}")] if tok else [])


@dataclass
class Registration:
    """What `Learner.register` got: the actor's id and session, the run it joined."""

    actor_id: int
    session_key: str
    run_config: str
    config_format: str
    obs_spec: list[dict]
    segment_steps: int
    num_envs: int
    policy_version: int
    shm_prefix: str = ""

    def config(self) -> dict:
        """The run config, parsed."""
        if self.config_format == "toml":
            import tomllib

            return tomllib.loads(self.run_config)
        import json

        return json.loads(self.run_config)


@dataclass
class Description:
    """A teacher's description of one window."""

    token_ids: list[int]
    text: str
    backend: str
    # Top-k soft targets per position, when asked for: ids [L, K] i64, probs [L, K] f32.
    soft_ids: np.ndarray | None = None
    soft_probs: np.ndarray | None = None


@dataclass
class Window:
    """One window of observations for the teacher: frame fields `[W, ...]`, the action
    at each frame `[W]`, which frames these are, and which are padding (0)."""

    frames: dict[str, np.ndarray]
    actions: np.ndarray
    mode: str = "past"
    frame_mask: np.ndarray | None = None

    def to_proto(self) -> teacher_pb2.ObservationWindow:
        if self.mode not in _MODES:
            raise ValueError(f"window mode {self.mode!r}: allowed are {', '.join(_MODES)}")
        actions = np.asarray(self.actions)
        w = actions.shape[0] if actions.ndim == 1 else -1
        if w < 1:
            raise ValueError(f"actions has shape {list(actions.shape)}: needs [W] with W >= 1")
        frames = []
        for name, a in sorted(self.frames.items()):
            a = np.asarray(a)
            if a.ndim < 1 or a.shape[0] != w:
                raise ValueError(f"frame field {name!r} has shape {list(a.shape)}: needs [W = {w}, ...]")
            frames.append(tensor_pb2.NamedTensor(name=name, tensor=to_tensor(a)))
        msg = teacher_pb2.ObservationWindow(
            frames=frames, actions=to_tensor(actions, tensor_pb2.DTYPE_I64), mode=_MODES[self.mode]
        )
        if self.frame_mask is not None:
            mask = np.asarray(self.frame_mask)
            if mask.shape != (w,):
                raise ValueError(f"frame_mask has shape {list(mask.shape)}: needs [W = {w}]")
            msg.frame_mask.CopyFrom(to_tensor(mask.astype(np.uint8), tensor_pb2.DTYPE_U8))
        return msg


def _description(d: teacher_pb2.Description) -> Description:
    out = Description(token_ids=list(d.token_ids), text=d.text, backend=d.backend)
    if d.HasField("soft_targets"):
        out.soft_ids = to_numpy(d.soft_targets.ids, "soft_targets.ids", tensor_pb2.DTYPE_I64)
        out.soft_probs = to_numpy(d.soft_targets.probs, "soft_targets.probs", tensor_pb2.DTYPE_F32)
    return out


class Learner:
    """A client of the learner's service (see the module doc for addresses and tokens)."""

    def __init__(self, addr: str, timeout_s: float = 30.0, **security):
        self.channel, self.metadata = channel(addr, **security)
        self.stub = learner_pb2_grpc.LearnerStub(self.channel)
        self.timeout_s = timeout_s
        self.registration: Registration | None = None

    def health(self) -> dict:
        """Serving or not, the protocol and policy versions, updates done, uptime."""
        r = self.stub.Health(learner_pb2.HealthRequest(), timeout=self.timeout_s, metadata=self.metadata)
        return {
            "serving": r.status == learner_pb2.SERVING_STATUS_SERVING,
            "protocol_version": r.protocol_version,
            "policy_version": r.policy_version,
            "updates": r.updates,
            "uptime_s": r.uptime_s,
        }

    def register(self, name: str = "python", num_envs: int = 0, data_plane: str = "grpc") -> Registration:
        """Registers as an actor: the learner hands out an id and a session key (kept
        here for `watch_weights`) with the run config and the observation spec."""
        if data_plane not in _PLANES:
            raise ValueError(f"data_plane {data_plane!r}: allowed are {', '.join(_PLANES)}")
        from descrl import __version__

        req = learner_pb2.RegisterRequest(
            protocol_version=PROTOCOL_VERSION,
            actor_name=name,
            host=socket.gethostname(),
            num_envs=num_envs,
            data_plane=_PLANES[data_plane],
            pid=os.getpid(),
            build=f"descrl-python {__version__}",
        )
        r = self.stub.Register(req, timeout=self.timeout_s, metadata=self.metadata)
        fmt = {learner_pb2.CONFIG_FORMAT_TOML: "toml", learner_pb2.CONFIG_FORMAT_JSON: "json"}.get(
            r.config_format, "toml"
        )
        spec = [
            {
                "name": f.name,
                "shape": list(f.shape),
                "dtype": {tensor_pb2.DTYPE_U8: "u8", tensor_pb2.DTYPE_F32: "f32", tensor_pb2.DTYPE_I64: "i64"}.get(
                    f.dtype, str(f.dtype)
                ),
                "privileged": f.privileged,
            }
            for f in r.obs_spec.fields
        ]
        self.registration = Registration(
            actor_id=r.actor_id,
            session_key=r.session_key,
            run_config=r.run_config,
            config_format=fmt,
            obs_spec=spec,
            segment_steps=r.segment_steps,
            num_envs=r.num_envs,
            policy_version=r.policy_version,
            shm_prefix=r.shm_prefix,
        )
        return self.registration

    def watch_weights(self, have_version: int = 0, timeout_s: float | None = None) -> Iterator[tuple[int, dict]]:
        """The newest weights above `have_version` now, then every new version, as
        `(version, {name: array})`. Registers first if this client has not. Ends when the
        learner closes the stream; `timeout_s` bounds the whole call (None: no bound)."""
        reg = self.registration or self.register()
        metadata = self.metadata + [(ACTOR_ID_KEY, str(reg.actor_id)), (SESSION_KEY, reg.session_key)]
        stream = self.stub.WatchWeights(
            learner_pb2.WatchRequest(actor_id=reg.actor_id, have_version=have_version),
            timeout=timeout_s,
            metadata=metadata,
        )
        parts: list[bytes] = []
        current = None
        for chunk in stream:
            if chunk.chunk_index == 0:
                parts, current = [], chunk
            elif current is None or chunk.version != current.version or chunk.chunk_index != len(parts):
                raise WeightError(
                    f"chunk {chunk.chunk_index} of version {chunk.version} came after "
                    f"{len(parts)} chunks of version {current.version if current else None}"
                )
            if chunk.total_chunks < 1 or chunk.total_bytes > MAX_WEIGHT_BYTES:
                raise WeightError(
                    f"version {chunk.version}: {chunk.total_chunks} chunks of {chunk.total_bytes} bytes "
                    f"(allowed: >= 1 chunk, <= {MAX_WEIGHT_BYTES} bytes)"
                )
            parts.append(chunk.bytes)
            if len(parts) < chunk.total_chunks:
                continue
            blob = b"".join(parts)
            if len(blob) != chunk.total_bytes:
                raise WeightError(f"version {chunk.version}: {len(blob)} bytes, the chunks say {chunk.total_bytes}")
            if zlib.crc32(blob) != chunk.checksum:
                raise WeightError(
                    f"version {chunk.version}: CRC-32 {zlib.crc32(blob):#010x}, the chunks say {chunk.checksum:#010x}"
                )
            if chunk.format != "safetensors":
                raise WeightError(f"version {chunk.version}: format {chunk.format!r}, this client reads safetensors")
            yield chunk.version, parse_safetensors(blob, f"weights v{chunk.version}")
            parts, current = [], None

    def close(self):
        self.channel.close()


class Teacher:
    """A client of the teacher's service (see the module doc for addresses and tokens)."""

    def __init__(self, addr: str, timeout_s: float = 60.0, **security):
        self.channel, self.metadata = channel(addr, **security)
        self.stub = teacher_pb2_grpc.TeacherStub(self.channel)
        self.timeout_s = timeout_s

    def describe(
        self,
        frames: dict[str, np.ndarray] | Window,
        actions: np.ndarray | None = None,
        mode: str = "past",
        frame_mask: np.ndarray | None = None,
        decoding: str = "greedy",
        top_k: int = 0,
        top_p: float = 0.0,
        temperature: float = 1.0,
        seed: int = 0,
        soft_top_k: int = 0,
    ) -> Description:
        """The description of one window (`frames` `[W, ...]` per field and `actions`
        `[W]`, or a `Window`), decoded greedily or by sampling with `seed`."""
        window = frames if isinstance(frames, Window) else Window(frames, actions, mode, frame_mask)
        if decoding not in _DECODINGS:
            raise ValueError(f"decoding {decoding!r}: allowed are {', '.join(_DECODINGS)}")
        req = teacher_pb2.DescribeRequest(
            window=window.to_proto(),
            decoding=_DECODINGS[decoding],
            top_k=top_k,
            top_p=top_p,
            temperature=temperature,
            seed=seed,
            soft_top_k=soft_top_k,
        )
        r = self.stub.Describe(req, timeout=self.timeout_s, metadata=self.metadata)
        return _description(r.description)

    def label(self, windows: Iterable[Window], soft_top_k: int = 0) -> list[Description | str]:
        """Labels many windows over one `Label` stream; per window (in order) its
        description, or the teacher's reason (a str) where it could not label it."""
        windows = list(windows)
        requests = [
            teacher_pb2.LabelRequest(request_id=i, window=w.to_proto(), soft_top_k=soft_top_k)
            for i, w in enumerate(windows)
        ]
        out: list[Description | str | None] = [None] * len(requests)
        for r in self.stub.Label(iter(requests), timeout=self.timeout_s, metadata=self.metadata):
            if r.request_id >= len(out):
                raise ValueError(f"the teacher answered request {r.request_id}, only 0..{len(out) - 1} were sent")
            out[r.request_id] = _description(r.description) if r.ok else r.error
        missing = [i for i, o in enumerate(out) if o is None]
        if missing:
            raise ValueError(f"the teacher closed the stream without answering requests {missing}")
        return out

    def close(self):
        self.channel.close()
