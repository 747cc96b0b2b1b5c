"""The Python side of the Simulator service: gymnasium envs served and stepped, bad
requests refused with the field named while the server keeps serving, and (when the
Rust binaries are built: DESCRL_BIN_DIR) `descrl-sim serve` stepped from Python."""

import subprocess

import grpc
import gymnasium as gym
import numpy as np
import pytest

from descrl.sim import RemoteEnv, SimClient, serve_gymnasium
from descrl.tensor import to_tensor
from descrl.v1 import simulator_pb2, tensor_pb2
from helpers import binary, free_port, needs_bins


@pytest.fixture
def cartpole():
    server, port = serve_gymnasium(lambda: gym.make("CartPole-v1"), "127.0.0.1:0", num_envs=3, seed=7, wait=False)
    yield f"127.0.0.1:{port}"
    server.stop(None)


def test_served_gymnasium_envs_step_as_gymnasium_does(cartpole):
    client = SimClient(cartpole)
    assert (client.num_envs, client.num_actions, client.spec.task) == (3, 2, "cartpole")
    assert client.spec.instance != 0
    field = client.spec.obs_spec.fields[0]
    assert (field.name, list(field.shape), field.dtype) == ("state", [4], tensor_pb2.DTYPE_F32)
    obs = client.reset(seed=7)
    # The same envs stepped here give the same numbers.
    local = [gym.make("CartPole-v1") for _ in range(3)]
    want = np.stack([e.reset(seed=7 + i)[0] for i, e in enumerate(local)])
    np.testing.assert_array_equal(obs["state"], want.astype(np.float32))
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(200):
        a = rng.integers(0, 2, size=3)
        obs, r, term, trunc, infos = client.step(a)
        for i, e in enumerate(local):
            o, rr, t, tr, _ = e.step(int(a[i]))
            assert r[i] == rr and term[i] == t and trunc[i] == tr
            if t or tr:
                assert infos[i]["length"] > 0 and infos[i]["return"] == infos[i]["length"]
                ended += 1
                o, _ = e.reset()
            if not (t or tr):
                np.testing.assert_allclose(obs["state"][i], o, rtol=0, atol=1e-6)
    assert ended > 0


def test_bad_requests_are_refused_with_the_field_named_and_the_server_keeps_serving(cartpole):
    client = SimClient(cartpole)
    bad = [
        (to_tensor(np.array([0, 1, 5])), "action 5 is out of range: allowed actions are 0..2"),
        (to_tensor(np.array([0, 1])), "shape [2]: send shape [3]"),
        (to_tensor(np.array([0.0, 1.0, 0.0], dtype=np.float32)), "expected dtype i64, got f32"),
    ]
    for actions, says in bad:
        with pytest.raises(grpc.RpcError) as e:
            client.stub.Step(simulator_pb2.StepRequest(actions=actions))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert says in e.value.details(), e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        client.stub.Step(simulator_pb2.StepRequest())
    assert "StepRequest.actions is missing" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        client.reset([1, 9])
    assert "env_indices: env 9 does not exist: this server has envs 0..3" in e.value.details()
    obs, r, *_ = client.step([0, 1, 0])
    assert obs["state"].shape == (3, 4) and r.shape == (3,)


@needs_bins
def test_descrl_sim_serve_stepped_from_python_as_a_gymnasium_env():
    port = free_port()
    exe = binary("descrl-sim")
    proc = subprocess.Popen(
        [exe, "serve", "--task", "savnav", "--num-envs", "1", "--privileged", "--addr", f"127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert "listening on" in proc.stdout.readline()
        env = RemoteEnv(f"127.0.0.1:{port}")
        assert env.action_space.n == 4
        assert {"pose", "prev_action", "oracle_action", "point_goal"} <= set(env.observation_space.spaces)
        obs, _ = env.reset(seed=3)
        # The oracle's action, followed, reaches the goal: SAVNav works from Python.
        for _ in range(200):
            obs, r, term, trunc, info = env.step(int(obs["oracle_action"][0]))
            if term or trunc:
                break
        assert term and info["success"] == 1.0, info
        with pytest.raises(grpc.RpcError) as e:
            env.client.step([7])
        assert "action 7 is out of range" in e.value.details()
        env.close()
    finally:
        proc.kill()
        proc.wait()
