"""The learner and teacher clients against the real services (`descrl-learner train`,
`descrl-teacher serve`, built: DESCRL_BIN_DIR), and the checkpoint loader on a
checkpoint the learner wrote."""

import os
import secrets
import socket
import subprocess
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from descrl import checkpoint
from descrl.client import Learner, Teacher, Window, WeightError
from helpers import REPO, binary, free_port, needs_bins

def _start(exe, args, port, log):
    proc = subprocess.Popen(
        [binary(exe), *args],
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    deadline = time.time() + 60
    while time.time() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"{exe} exited with {proc.returncode}: {Path(log.name).read_text()}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"{exe} did not listen on {port}: {Path(log.name).read_text()}")


@pytest.fixture
def learner(tmp_path):
    token = tmp_path / "token"
    token.write_text(secrets.token_hex(16) + "\n")
    token.chmod(0o600)
    port = free_port()
    run = tmp_path / "run"
    with open(tmp_path / "learner.log", "w") as log:
        proc = _start(
            "descrl-learner",
            [
                "train",
                "--config",
                "configs/cartpole.toml",
                "--run-dir",
                str(run),
                "--grpc-addr",
                f"127.0.0.1:{port}",
                "--no-shm",
                "--token-file",
                str(token),
            ],
            port,
            log,
        )
    yield f"127.0.0.1:{port}", str(token), run
    proc.kill()
    proc.wait()


@needs_bins
def test_learner_health_register_and_weights_with_the_runs_token(learner):
    addr, token, _ = learner
    # Without the token every call is refused before it runs.
    with pytest.raises(grpc.RpcError) as e:
        Learner(addr, token="").health()
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert "bearer token" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        Learner(addr, token="not-the-runs-token-at-all").health()
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED

    client = Learner(addr, token_file=token)
    health = client.health()
    assert health["serving"] and health["protocol_version"] == 1 and health["updates"] == 0
    reg = client.register(name="pytest")
    assert reg.actor_id > 0 and len(reg.session_key) == 32
    assert reg.config()["env"]["task"] == "cartpole"
    assert reg.num_envs == reg.config()["actor"]["num_envs"] and reg.segment_steps == 128
    assert [(f["name"], f["shape"], f["dtype"]) for f in reg.obs_spec] == [("state", [4], "f32")]

    version, weights = next(client.watch_weights(timeout_s=30))
    assert version >= 1
    # The weights are the run's MLP, by the names of model.safetensors.
    assert weights["actor.l0.weight"].shape == (64, 4) and weights["actor.head.weight"].shape == (2, 64)
    assert weights["critic.head.weight"].shape == (1, 64)
    assert all(w.dtype == np.float32 and np.isfinite(w).all() for w in weights.values())

    # Another registration's session is not this actor's: refused.
    other = Learner(addr, token_file=token)
    other.registration = client.register(name="second")
    other.registration.session_key = "0" * 32
    with pytest.raises(grpc.RpcError) as e:
        next(other.watch_weights(timeout_s=10))
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    # And the learner still serves.
    assert client.health()["serving"]


def test_weight_chunks_that_do_not_add_up_are_refused():
    from descrl.v1 import learner_pb2

    class Stub:
        def __init__(self, chunks):
            self.chunks = chunks

        def WatchWeights(self, req, timeout=None, metadata=None):
            return iter(self.chunks)

    def chunk(**kw):
        base = dict(version=3, chunk_index=0, total_chunks=1, total_bytes=4, bytes=b"abcd", checksum=0, format="safetensors")
        base.update(kw)
        return learner_pb2.WeightChunk(**base)

    cases = [
        ([chunk()], "CRC-32"),
        ([chunk(total_chunks=2, total_bytes=8), chunk(chunk_index=2, total_chunks=2, total_bytes=8)], "came after"),
        ([chunk(total_bytes=5)], "4 bytes, the chunks say 5"),
        ([chunk(total_chunks=0)], "0 chunks"),
    ]
    for chunks, says in cases:
        client = Learner.__new__(Learner)
        client.stub, client.metadata = Stub(chunks), []
        client.registration = type("R", (), {"actor_id": 1, "session_key": "k"})()
        with pytest.raises(WeightError, match=says):
            next(client.watch_weights())


@pytest.fixture
def teacher(tmp_path):
    port = free_port()
    with open(tmp_path / "teacher.log", "w") as log:
        proc = _start(
            "descrl-teacher",
            ["serve", "--checkpoint", "models/adgen-tiny", "--addr", f"127.0.0.1:{port}"],
            port,
            log,
        )
    yield f"127.0.0.1:{port}"
    proc.kill()
    proc.wait()


def _window(seed, w=8):
    rng = np.random.default_rng(seed)
    frames = {
        "rgb": rng.integers(0, 256, size=(w, 32, 32, 3), dtype=np.uint8),
        "depth": rng.random((w, 32, 32, 1), dtype=np.float32),
        "semantic": rng.integers(0, 20, size=(w, 32, 32), dtype=np.uint8),
    }
    return Window(frames, rng.integers(1, 4, size=w), "past")


@needs_bins
def test_teacher_describes_windows_and_refuses_bad_ones(teacher):
    client = Teacher(teacher)
    d = client.describe(_window(1))
    assert d.text and d.backend == "adgenerator" and d.token_ids[-1] == 2  # EOS
    # Greedy decoding is deterministic; sampling with a seed is reproducible.
    assert client.describe(_window(1)).text == d.text
    a = client.describe(_window(1), decoding="top_k", top_k=10, temperature=2.0, seed=5)
    assert client.describe(_window(1), decoding="top_k", top_k=10, temperature=2.0, seed=5).text == a.text
    soft = client.describe(_window(2), soft_top_k=3)
    assert soft.soft_ids.shape[1] == 3 and (soft.soft_probs.sum(-1) <= 1 + 1e-5).all()

    labels = client.label([_window(s) for s in range(5)])
    assert len(labels) == 5 and all(l.text for l in labels)
    assert labels[1].text == client.describe(_window(1)).text

    bad = _window(3)
    bad.frames["depth"] = bad.frames["depth"][:, :16]
    with pytest.raises(grpc.RpcError) as e:
        client.describe(bad)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "depth" in e.value.details(), e.value.details()
    # The teacher still serves.
    assert client.describe(_window(1)).text == d.text
    with pytest.raises(ValueError, match="allowed are past, future, past_future"):
        client.describe(Window(_window(1).frames, np.ones(8), "sideways"))


def _write_safetensors(path, tensors):
    import json
    import struct

    header, body = {}, b""
    for name, a in tensors.items():
        raw = np.ascontiguousarray(a).tobytes()
        header[name] = {"dtype": {"float32": "F32", "int64": "I64"}[str(a.dtype)], "shape": list(a.shape), "data_offsets": [len(body), len(body) + len(raw)]}
        body += raw
    h = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(h)) + h + body)


def test_safetensors_reader_round_trips_and_refuses_damage(tmp_path):
    a = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "y": np.array([-1, 7], dtype=np.int64)}
    p = tmp_path / "t.safetensors"
    _write_safetensors(p, a)
    got = checkpoint.read_safetensors(p)
    assert set(got) == {"x", "y"}
    np.testing.assert_array_equal(got["x"], a["x"])
    np.testing.assert_array_equal(got["y"], a["y"])
    data = p.read_bytes()
    for bad, says in [
        (data[:5], "shorter than the 8-byte header length"),
        ((10**9).to_bytes(8, "little") + data[8:], "does not fit the file"),
        (data[:-4], "do not match its size"),
        (data[:8] + b"{" * (len(data) - 8), "not JSON"),
    ]:
        with pytest.raises(checkpoint.CheckpointError, match=says):
            checkpoint.parse_safetensors(bad)


@needs_bins
def test_a_learner_checkpoint_loads_and_damage_is_caught(tmp_path):
    """A short real CartPole run writes checkpoints; the loader reads the newest, its
    model.json describes the network, and a damaged file is refused by its CRC."""
    run = tmp_path / "run"
    out = subprocess.run(
        [
            binary("descrl-learner"),
            "sync",
            "--config",
            "configs/cartpole.toml",
            "--run-dir",
            str(run),
            "--total-env-steps",
            "2048",
            "--set",
            "learner.checkpoint_every=1",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    found = checkpoint.checkpoints(run)
    assert len(found) >= 2
    ck = checkpoint.load(run)
    assert ck.path == found[-1] and ck.updates >= 1
    assert ck.model["kind"] == "mlp" and ck.model["num_actions"] == 2
    assert ck.model["mlp"] == {"input": "state", "hidden": [64, 64], "activation": "tanh"}
    assert ck.config["env"]["task"] == "cartpole"
    assert ck.weights["actor.l0.weight"].shape == (64, 4)
    # A flipped byte in the newest checkpoint's weights: refused, the one before is used.
    newest = Path(found[-1]) / "model.safetensors"
    data = bytearray(newest.read_bytes())
    data[-1] ^= 0xFF
    newest.write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match="CRC-32"):
        checkpoint.load(found[-1])
    assert checkpoint.load(run).path == found[-2]
    with pytest.raises(checkpoint.CheckpointError, match="not a directory"):
        checkpoint.load(tmp_path / "nowhere")
    with pytest.raises(checkpoint.CheckpointError, match="neither a learner checkpoint"):
        checkpoint.load(tmp_path)
