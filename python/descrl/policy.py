"""The forward pass of a DescRL network in numpy: what `Agent::forward`
(rl/src/agent.rs) computes at inference (no dropout), from the checkpoint's weights
(by their safetensors names) and its `model.json`, in float64 throughout.

Covered, as the shipped configs build them:

- `kind = "mlp"` (configs/cartpole.toml): separate actor and critic MLPs with tanh,
  on the one f32 vector field `model["mlp"]["input"]`.
- `kind = "policy"`, the navigation policy of `descrl-model`:
  - visual encoder `av_nav` (SimpleCNN: 8×8/4, 4×4/2, 3×3/1 convolutions, ReLU,
    linear, ReLU) or `savi_resnet` (3×3/2 stem with GroupNorm, three basic blocks,
    global average pooling, linear, ReLU), on depth and/or RGB (u8 scaled by 1/255),
    centre-cropped to a square and bilinearly resized (align_corners = False) to
    `visual.input_size`;
  - the audio CNN on the spectrogram (5×5/2, 3×3/2, 3×3/1, linear, ReLU), the
    previous-action embedding, the `category` one-hot;
  - memory `gru` (libtorch's GRU, gates r, z, n, any number of layers, the state
    zeroed where `not_done` is 0) or `smt`: memory size 1 (every step alone), or
    M > 1 over a segment from the cached entries of the M - 1 steps before it (the
    `smt_memory` state), each step seeing the valid entries of its own episode;
    SMT's relative-pose encoding; the pre-norm transformer encoder layers;
  - the decoder stack's policy pass (shared layers with the RL task embedding, then
    the policy's own layers, cross-attending to the memory) and the actor and critic.

Not covered (a `ValueError` names the switch): SAVi's goal descriptor
(`goal_descriptor.enabled`), the VLN agents' instruction encoder (`instruction.enabled`)
and the LSTM memory (`memory.kind = "lstm"`). The ADPredictor and the auxiliary heads are not needed for
actions and values and are not run.

Shapes are time-major like the Rust side: observations `[T, B, ...]`, `not_done
[T, B]`, the state `[L, B, H]` (the GRU's layers, or the SMT's M - 1 cached entries),
outputs `[T·B, ...]` with sample `t·B + b`.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

# The layer and group norms' epsilon (torch's default, as the Rust layers use).
NORM_EPS = 1e-5

__all__ = ["Policy", "softmax"]


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    z = x - x.max(axis=axis, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=axis, keepdims=True)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


class _Weights:
    """The weights as float64, with errors that name the missing variable."""

    def __init__(self, weights: Mapping[str, np.ndarray]):
        self._w = weights
        self._cache: dict[str, np.ndarray] = {}

    def __contains__(self, name: str) -> bool:
        return name in self._w

    def __call__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            if name not in self._w:
                near = sorted(k for k in self._w if k.rsplit(".", 1)[0] == name.rsplit(".", 1)[0])
                hint = f" (that layer has {near})" if near else ""
                raise ValueError(f"weights: variable {name!r} missing{hint}")
            self._cache[name] = np.asarray(self._w[name], dtype=np.float64)
        return self._cache[name]

    def linear(self, prefix: str, x: np.ndarray) -> np.ndarray:
        return x @ self(f"{prefix}.weight").T + self(f"{prefix}.bias")


def _conv2d(x: np.ndarray, w: np.ndarray, b: np.ndarray | None, stride: int, padding: int) -> np.ndarray:
    """`x [N, C, H, W]` with `w [O, C, k, k]` (cross-correlation, as torch)."""
    if padding:
        x = np.pad(x, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    o, c, kh, kw = w.shape
    if x.shape[1] != c:
        raise ValueError(f"conv: input has {x.shape[1]} channels, the weight {c}")
    win = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(2, 3))[:, :, ::stride, ::stride]
    # win [N, C, Ho, Wo, kh, kw] · w [O, C, kh, kw] -> [N, Ho, Wo, O]
    y = np.tensordot(win, w, axes=([1, 4, 5], [1, 2, 3])).transpose(0, 3, 1, 2)
    return y + b.reshape(1, -1, 1, 1) if b is not None else y


def _group_norm(x: np.ndarray, groups: int, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    n, c = x.shape[:2]
    g = x.reshape(n, groups, -1)
    mean = g.mean(axis=2, keepdims=True)
    var = g.var(axis=2, keepdims=True)
    g = (g - mean) / np.sqrt(var + NORM_EPS)
    shape = (1, c) + (1,) * (x.ndim - 2)
    return g.reshape(x.shape) * w.reshape(shape) + b.reshape(shape)


def _layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    mean = x.mean(axis=-1, keepdims=True)
    var = x.var(axis=-1, keepdims=True)
    return (x - mean) / np.sqrt(var + NORM_EPS) * w + b


def _resize_axis(x: np.ndarray, axis: int, size: int) -> np.ndarray:
    """Linear interpolation along `axis` to `size` as torch's bilinear upsampling
    (align_corners = False, no antialiasing): source index (i + 0.5)·in/out - 0.5,
    clamped at 0."""
    n = x.shape[axis]
    if n == size:
        return x
    scale = n / size
    src = np.maximum((np.arange(size) + 0.5) * scale - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    lam = src - i0
    shape = [1] * x.ndim
    shape[axis] = size
    lam = lam.reshape(shape)
    return np.take(x, i0, axis=axis) * (1.0 - lam) + np.take(x, i1, axis=axis) * lam


def _square_resize(x: np.ndarray, size: int) -> np.ndarray:
    """`x [N, C, H, W]` cropped to its centre square, resized to `size × size`."""
    h, w = x.shape[2:]
    side = min(h, w)
    if h != w:
        x = x[:, :, (h - side) // 2 : (h - side) // 2 + side, (w - side) // 2 : (w - side) // 2 + side]
    if side == size:
        return x
    return _resize_axis(_resize_axis(x, 2, size), 3, size)


def _attention(
    wt: _Weights, prefix: str, heads: int, query: np.ndarray, kv: np.ndarray, key_mask: np.ndarray | None
) -> np.ndarray:
    """Multi-head attention of `query [N, Lq, D]` to `kv [N, Lk, D]`; `key_mask [N, Lk]`
    bool (True = may be attended to)."""
    n, lq, d = query.shape
    lk = kv.shape[1]
    dh = d // heads

    def split(t: np.ndarray, length: int) -> np.ndarray:
        return t.reshape(n, length, heads, dh).transpose(0, 2, 1, 3)

    q = split(wt.linear(f"{prefix}.q", query), lq)
    k = split(wt.linear(f"{prefix}.k", kv), lk)
    v = split(wt.linear(f"{prefix}.v", kv), lk)
    scores = q @ k.transpose(0, 1, 3, 2) / np.sqrt(dh)
    if key_mask is not None:
        scores = np.where(key_mask[:, None, None, :], scores, -np.inf)
    out = softmax(scores, axis=-1) @ v
    return wt.linear(f"{prefix}.o", out.transpose(0, 2, 1, 3).reshape(n, lq, d))


def _feed_forward(wt: _Weights, prefix: str, x: np.ndarray) -> np.ndarray:
    return wt.linear(f"{prefix}.l2", _relu(wt.linear(f"{prefix}.l1", x)))


def _encoder_layer(wt: _Weights, p: str, heads: int, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    h = _layer_norm(x, wt(f"{p}.norm1.weight"), wt(f"{p}.norm1.bias"))
    x = x + _attention(wt, f"{p}.attn", heads, h, h, mask)
    h = _layer_norm(x, wt(f"{p}.norm2.weight"), wt(f"{p}.norm2.bias"))
    return x + _feed_forward(wt, f"{p}.ff", h)


def _decoder_layer(
    wt: _Weights, p: str, heads: int, x: np.ndarray, memory: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    h = _layer_norm(x, wt(f"{p}.norm1.weight"), wt(f"{p}.norm1.bias"))
    x = x + _attention(wt, f"{p}.self_attn", heads, h, h, None)
    h = _layer_norm(x, wt(f"{p}.norm2.weight"), wt(f"{p}.norm2.bias"))
    x = x + _attention(wt, f"{p}.cross_attn", heads, h, memory, mask)
    h = _layer_norm(x, wt(f"{p}.norm3.weight"), wt(f"{p}.norm3.bias"))
    return x + _feed_forward(wt, f"{p}.ff", h)


def _relative_pose(poses: np.ndarray, current: np.ndarray) -> np.ndarray:
    """`poses [N, M, 4]` (x, y, heading, t) read at `current [N, 4]` -> `[N, M, 5]`:
    the displacement in the current frame, cos and sin of the heading change, exp(-Δt)."""
    c = current[:, None, :]
    dx = poses[..., 0] - c[..., 0]
    dy = poses[..., 1] - c[..., 1]
    th = c[..., 2]
    cos, sin = np.cos(th), np.sin(th)
    x = dx * cos + dy * sin
    y = -dx * sin + dy * cos
    dth = poses[..., 2] - th
    dt = np.maximum(c[..., 3] - poses[..., 3], 0.0)
    return np.stack([x, y, np.cos(dth), np.sin(dth), np.exp(-dt)], axis=2)


def _leading(obs: Mapping[str, np.ndarray]) -> tuple[int, int]:
    if not obs:
        raise ValueError("observations: no fields")
    first = next(iter(obs.values()))
    if np.ndim(first) < 2:
        raise ValueError(f"observations: fields must be [T, B, ...], got shape {np.shape(first)}")
    return int(first.shape[0]), int(first.shape[1])


class Policy:
    """A network of `model.json` with its weights; `forward` runs it.

    `weights`: name -> array (the safetensors of a checkpoint, e.g.
    `descrl.checkpoint.read_safetensors`); `model`: the parsed `model.json`.
    Unsupported config features raise `ValueError` here, before any forward pass.
    """

    def __init__(self, weights: Mapping[str, np.ndarray], model: Mapping[str, Any]):
        fmt = model.get("format")
        if fmt != "descrl-model/1":
            raise ValueError(f"model.json: format {fmt!r}, this reader knows 'descrl-model/1'")
        self.model = model
        self.kind = model.get("kind")
        self.num_actions = int(model["num_actions"])
        self.w = _Weights(weights)
        self.obs_spec = {f["name"]: f for f in model.get("obs_spec", [])}
        if self.kind == "mlp":
            m = model["mlp"]
            if m.get("activation", "tanh") != "tanh":
                raise ValueError(f"mlp.activation = {m.get('activation')!r}: only tanh is supported")
            self.input = m["input"]
            self.hidden = list(m["hidden"])
            self.w("actor.head.weight")
            self.w("critic.head.weight")
        elif self.kind == "policy":
            self._init_policy(model["policy"])
        else:
            raise ValueError(f"model.json: kind {self.kind!r}; supported are 'mlp' and 'policy'")

    # ---------------------------------------------------------------- set-up

    def _init_policy(self, c: Mapping[str, Any]) -> None:
        self.c = c
        if c["goal_descriptor"]["enabled"]:
            raise ValueError(
                "policy.goal_descriptor.enabled = true: SAVi's goal descriptor is not implemented "
                "in descrl.policy (its belief feeds the policy, so the outputs would be wrong)"
            )
        if c.get("instruction", {}).get("enabled"):
            raise ValueError(
                "policy.instruction.enabled = true: the VLN instruction encoder is not implemented "
                "in descrl.policy (its words feed the policy, so the outputs would be wrong)"
            )
        if int(c["num_actions"]) != self.num_actions:
            raise ValueError(f"policy.num_actions = {c['num_actions']} but model.json num_actions = {self.num_actions}")
        vis = c["visual"]
        self.use_rgb, self.use_depth = bool(vis["use_rgb"]), bool(vis["use_depth"])
        self.visual = self.use_rgb or self.use_depth
        if self.visual and vis["kind"] not in ("av_nav", "savi_resnet"):
            raise ValueError(f"policy.visual.kind = {vis['kind']!r}: supported are av_nav and savi_resnet")
        self.audio = bool(c["audio"]["enabled"])
        self.action = bool(c["action"]["enabled"])
        self.use_category = bool(c["use_category"])
        self.step_dim = (
            (int(vis["out_dim"]) if self.visual else 0)
            + (int(c["audio"]["out_dim"]) if self.audio else 0)
            + (int(c["action"]["dim"]) if self.action else 0)
            + (int(c["num_categories"]) if self.use_category else 0)
        )
        mem = c["memory"]
        self.memory = mem["kind"]
        if self.memory not in ("gru", "smt"):
            raise ValueError(f"policy.memory.kind = {self.memory!r}: supported are gru and smt")
        self.memory_size = int(mem["memory_size"])
        self.heads = int(c["attention"]["heads"])
        self.d_model = int(c["attention"]["d_model"])
        if self.memory == "gru":
            self.gru_layers = int(mem["gru_layers"])
        else:
            self.encoder_layers = int(mem["encoder_layers"])
            self.pose = bool(c["pose"]["enabled"])
        dec = c["decoder"]
        self.decoder_layers = [f"decoder.shared{i}" for i in range(int(dec["shared_layers"]))] + [
            f"decoder.policy{i}" for i in range(int(dec["policy_layers"]))
        ]
        self.task_embedding = bool(dec["task_embedding"]) and int(dec["shared_layers"]) > 0
        # Every variable the pass reads is there (and has the width the config says).
        self.w("actor.weight")
        self.w("critic.weight")
        if self.task_embedding:
            self.w("decoder.task_embedding_rl")

    @property
    def entry_dim(self) -> int:
        """Width of one SMT memory entry: step features, pose (4), valid (1)."""
        return self.step_dim + 5

    # ---------------------------------------------------------------- forward

    def forward(
        self,
        obs: Mapping[str, np.ndarray],
        state: np.ndarray | None = None,
        not_done: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Logits `[T·B, A]` and values `[T·B]` of observations `[T, B, ...]` (float64).

        `state`: the start state `[L, B, H]` (GRU: zeros when None; SMT memory > 1:
        required, the M - 1 cached entries, zeros = none); `not_done [T, B]`: 0 where
        an episode starts at the step (default: all 1)."""
        t, b = _leading(obs)
        nd = np.ones((t, b)) if not_done is None else np.asarray(not_done, dtype=np.float64)
        if nd.shape != (t, b):
            raise ValueError(f"not_done: shape {nd.shape}, expected {(t, b)}")
        if self.kind == "mlp":
            x = self._field(obs, self.input).reshape(t * b, -1)
            return self._mlp("actor", x), self._mlp("critic", x)[:, 0]
        flat = {k: np.asarray(v).reshape((t * b,) + np.shape(v)[2:]) for k, v in obs.items()}
        if self.memory == "gru":
            return self._gru_forward(flat, state, nd, t, b)[:2]
        if self.memory_size > 1:
            return self._smt_segment(flat, state, nd, t, b)
        entries = self._entries(flat)
        return self._smt_window(entries[:, None, :], np.ones((t * b, 1), dtype=bool))

    def probs(
        self,
        obs: Mapping[str, np.ndarray],
        state: np.ndarray | None = None,
        not_done: np.ndarray | None = None,
    ) -> np.ndarray:
        """Action probabilities `[T·B, A]`: the softmax of `forward`'s logits."""
        return softmax(self.forward(obs, state, not_done)[0])

    def step(
        self,
        obs: Mapping[str, np.ndarray],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One step of B envs, for acting in an env: `obs` fields `[B, ...]`, `state`
        the previous step's (`[L, B, H]`; None: zeros), `episode_start [B]` true where
        an episode begins (its state is cleared). Returns the action probabilities
        `[B, A]` and the state to pass next time. MLP and GRU policies (an SMT policy
        acts from its window of past steps: `forward`)."""
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}
        t, b = _leading(batch)
        nd = np.ones((t, b)) if episode_start is None else 1.0 - np.asarray(episode_start, dtype=np.float64)[None]
        if self.kind == "mlp":
            return self.probs(batch), None
        if self.memory != "gru":
            raise ValueError(f"step() runs MLP and GRU policies; this one's memory is {self.memory!r}: use forward() over its window")
        flat = {k: v.reshape((b,) + v.shape[2:]) for k, v in batch.items()}
        logits, _, h = self._gru_forward(flat, state, nd, t, b)
        return softmax(logits), h

    def _field(self, obs: Mapping[str, np.ndarray], name: str) -> np.ndarray:
        if name not in obs:
            raise ValueError(f"observations: field {name!r} missing (have {sorted(obs)})")
        return np.asarray(obs[name])

    def _mlp(self, prefix: str, x: np.ndarray) -> np.ndarray:
        h = np.asarray(x, dtype=np.float64)
        for i in range(len(self.hidden)):
            h = np.tanh(self.w.linear(f"{prefix}.l{i}", h))
        return self.w.linear(f"{prefix}.head", h)

    # Encoders ------------------------------------------------------------

    def _visual(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        parts = []
        if self.use_rgb:
            parts.append(self._field(obs, "rgb").astype(np.float64) / 255.0)
        if self.use_depth:
            parts.append(self._field(obs, "depth").astype(np.float64))
        frames = np.concatenate(parts, axis=-1)
        if frames.ndim != 4:
            raise ValueError(f"rgb/depth: frames must be [N, H, W, C], got {frames.shape}")
        vis = self.c["visual"]
        x = _square_resize(frames.transpose(0, 3, 1, 2), int(vis["input_size"]))
        w, p = self.w, "encoder.visual"
        if vis["kind"] == "av_nav":
            for i, s in enumerate((4, 2, 1)):
                x = _relu(_conv2d(x, w(f"{p}.conv{i}.weight"), w(f"{p}.conv{i}.bias"), s, 0))
            h = x.reshape(x.shape[0], -1)
        else:
            g = int(vis["groups"])

            def gn(name: str, y: np.ndarray) -> np.ndarray:
                return _group_norm(y, g, w(f"{name}.weight"), w(f"{name}.bias"))

            h = _relu(gn(f"{p}.stem_gn", _conv2d(x, w(f"{p}.stem.weight"), None, 2, 1)))
            for i, stride in enumerate((1, 2, 2)):
                q = f"{p}.block{i}"
                y = _relu(gn(f"{q}.g1", _conv2d(h, w(f"{q}.c1.weight"), None, stride, 1)))
                y = gn(f"{q}.g2", _conv2d(y, w(f"{q}.c2.weight"), None, 1, 1))
                if f"{q}.down.weight" in w:
                    skip = gn(f"{q}.down_gn", _conv2d(h, w(f"{q}.down.weight"), None, stride, 0))
                else:
                    skip = h
                h = _relu(y + skip)
            h = h.mean(axis=(2, 3))
        return _relu(self.w.linear(f"{p}.fc", h))

    def _audio(self, spectrogram: np.ndarray) -> np.ndarray:
        x = np.asarray(spectrogram, dtype=np.float64)
        if x.ndim != 4:
            raise ValueError(f"spectrogram: must be [N, C, F, T], got {x.shape}")
        w, p = self.w, "encoder.audio"
        for i, s in enumerate((2, 2, 1)):
            x = _relu(_conv2d(x, w(f"{p}.conv{i}.weight"), w(f"{p}.conv{i}.bias"), s, 0))
        return _relu(self.w.linear(f"{p}.fc", x.reshape(x.shape[0], -1)))

    def _step_features(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        parts = []
        if self.visual:
            parts.append(self._visual(obs))
        if self.audio:
            parts.append(self._audio(self._field(obs, "spectrogram")))
        if self.action:
            a = np.clip(self._field(obs, "prev_action").reshape(-1).astype(np.int64), 0, self.num_actions)
            parts.append(self.w("encoder.action.emb.weight")[a])
        if self.use_category:
            parts.append(self._field(obs, "category").astype(np.float64).reshape(-1, int(self.c["num_categories"])))
        feats = np.concatenate(parts, axis=1)
        if feats.shape[1] != self.step_dim:
            raise ValueError(f"step features: width {feats.shape[1]}, the config says {self.step_dim}")
        return feats

    # Memory and heads ------------------------------------------------------

    def _heads(self, query: np.ndarray, context: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The decoder stack's policy pass over `context [N, S, D]` from `query [N, D]`,
        then the actor and the critic."""
        h = query[:, None, :]
        if self.task_embedding:
            h = h + self.w("decoder.task_embedding_rl")
        for p in self.decoder_layers:
            h = _decoder_layer(self.w, p, self.heads, h, context, mask)
        f = h[:, 0, :]
        return self.w.linear("actor", f), self.w.linear("critic", f)[:, 0]

    def _gru_forward(self, obs, state, nd, t, b):
        feats = self._step_features(obs).reshape(t, b, -1)
        layers, hidden = self.gru_layers, self.d_model
        h = np.zeros((layers, b, hidden)) if state is None else np.asarray(state, dtype=np.float64).copy()
        if h.shape != (layers, b, hidden):
            raise ValueError(f"state (gru_h): shape {h.shape}, expected {(layers, b, hidden)}")
        outs = []
        w = self.w
        for i in range(t):
            h = h * nd[i][None, :, None]
            x = feats[i]
            new = []
            for l in range(layers):
                gi = x @ w(f"memory.gru.weight_ih_l{l}").T + w(f"memory.gru.bias_ih_l{l}")
                gh = h[l] @ w(f"memory.gru.weight_hh_l{l}").T + w(f"memory.gru.bias_hh_l{l}")
                ir, iz, in_ = np.split(gi, 3, axis=1)
                hr, hz, hn = np.split(gh, 3, axis=1)
                r = _sigmoid(ir + hr)
                z = _sigmoid(iz + hz)
                n = np.tanh(in_ + r * hn)
                x = (1.0 - z) * n + z * h[l]
                new.append(x)
            h = np.stack(new, 0)
            outs.append(x)
        q = np.stack(outs, 0).reshape(t * b, hidden)
        logits, values = self._heads(q, q[:, None, :], np.ones((t * b, 1), dtype=bool))
        return logits, values, h

    def _entries(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Memory entries `[N, E]`: step features, pose (zeros without the field), 1."""
        feats = self._step_features(obs)
        n = feats.shape[0]
        pose = np.asarray(obs["pose"], dtype=np.float64).reshape(n, 4) if "pose" in obs else np.zeros((n, 4))
        return np.concatenate([feats, pose, np.ones((n, 1))], axis=1)

    def _smt_window(self, window: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The SMT, the decoder stack and the heads over windows `[N, M, E]` whose last
        entry is the current step; `mask [N, M]` bool."""
        f = self.step_dim
        feats, poses = window[:, :, :f], window[:, :, f : f + 4]
        m = window.shape[1]
        x = feats
        if self.pose:
            rel = _relative_pose(poses, poses[:, m - 1])
            x = np.concatenate([feats, self.w.linear("memory.pose.lin", rel)], axis=2)
        e = self.w.linear("memory.proj", x)
        query = e[:, m - 1]
        for i in range(self.encoder_layers):
            e = _encoder_layer(self.w, f"memory.encoder{i}", self.heads, e, mask)
        return self._heads(query, e, mask)

    def _smt_segment(self, obs, state, nd, t, b):
        m, e = self.memory_size, self.entry_dim
        if state is None:
            raise ValueError(f"state (smt_memory): the SMT with memory {m} needs the cached entries [{m - 1}, {b}, {e}]")
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (m - 1, b, e):
            raise ValueError(f"state (smt_memory): shape {state.shape}, expected {(m - 1, b, e)}")
        seq = np.concatenate([state, self._entries(obs).reshape(t, b, e)], axis=0)  # [M-1+T, B, E]
        valid = seq[..., self.step_dim + 4] > 0.5
        starts = (nd < 0.5).astype(np.int64)
        episode = np.concatenate([np.zeros((m - 1, b), dtype=np.int64), np.cumsum(starts, axis=0)], axis=0)
        idx = np.arange(t)[:, None] + np.arange(m)[None, :]  # [T, M]: positions of step t's window
        window = seq[idx].transpose(0, 2, 1, 3).reshape(t * b, m, e)  # [T, M, B, E] -> [T·B, M, E]
        own = episode[m - 1 :][:, None, :]  # [T, 1, B]
        mask = (valid[idx] & (episode[idx] == own)).transpose(0, 2, 1).reshape(t * b, m)
        return self._smt_window(window, mask)
