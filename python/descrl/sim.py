"""The `descrl.v1.Simulator` service from Python: serve gymnasium envs, step a server.

`serve_gymnasium(env_fn, addr, num_envs)` makes `num_envs` envs with `env_fn()` and
answers GetSpec / Reset / Step for them, auto-resetting an env whose episode ended
(the observation returned is then the new episode's first, as `descrl-sim serve`
does). Observations are the fields of the env's observation space: a `Box` is one
field (`obs_name`, "state" by default, what the learner expects of CartPole), a
`Dict` of Boxes one field per key. The action space must be `Discrete`. Bad requests
(an action out of range, a wrong batch size or dtype, an env index that does not
exist) are answered INVALID_ARGUMENT with the field named; the server keeps serving.

`SimClient(addr)` steps any Simulator server in batches (numpy in, numpy out);
`RemoteEnv(addr)` is a gymnasium env over a server's env 0.
"""

import os
import threading
from concurrent import futures

import grpc
import numpy as np

from descrl.tensor import TensorError, dtype_of, to_numpy, to_tensor
from descrl.v1 import simulator_pb2, simulator_pb2_grpc, tensor_pb2

MAX_MESSAGE_BYTES = 64 << 20


def _fields_of(space, obs_name):
    """[(name, shape, wire dtype)] of a gymnasium observation space."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        return [(k, tuple(s.shape), dtype_of(s.dtype)) for k, s in space.spaces.items()]
    if isinstance(space, gym.spaces.Box):
        return [(obs_name, tuple(space.shape), dtype_of(space.dtype))]
    raise ValueError(f"observation space {space} is not a Box or a Dict of Boxes")


class GymnasiumSimulator(simulator_pb2_grpc.SimulatorServicer):
    """N gymnasium envs behind the Simulator service (one call at a time)."""

    def __init__(self, env_fn, num_envs=8, task="cartpole", obs_name="state", seed=None):
        import gymnasium as gym

        if num_envs < 1:
            raise ValueError(f"num_envs = {num_envs}: must be >= 1")
        self.envs = [env_fn() for _ in range(num_envs)]
        space = self.envs[0].action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(f"action space {space} is not Discrete: the learner's policy is categorical")
        self.num_actions = int(space.n)
        self.fields = _fields_of(self.envs[0].observation_space, obs_name)
        self.dict_obs = isinstance(self.envs[0].observation_space, gym.spaces.Dict)
        self.task = task
        self.lock = threading.Lock()
        # Non-zero and the same in every answer: a client sees a restart as a new id.
        self.instance = int.from_bytes(os.urandom(8), "little") | 1
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)
        self.obs = [None] * num_envs
        for i, env in enumerate(self.envs):
            self.obs[i], _ = env.reset(seed=None if seed is None else seed + i)

    @property
    def num_envs(self):
        return len(self.envs)

    def _observations(self):
        out = []
        for name, shape, dtype in self.fields:
            rows = [o[name] if self.dict_obs else o for o in self.obs]
            arr = np.stack([np.asarray(r).reshape(shape) for r in rows])
            out.append(tensor_pb2.NamedTensor(name=name, tensor=to_tensor(arr, dtype)))
        return out

    def GetSpec(self, request, context):
        fields = [
            tensor_pb2.FieldSpec(name=n, shape=list(s), dtype=d, doc="gymnasium observation")
            for n, s, d in self.fields
        ]
        return simulator_pb2.SpecResponse(
            obs_spec=tensor_pb2.ObsSpec(fields=fields),
            num_actions=self.num_actions,
            num_envs=self.num_envs,
            task=self.task,
            auto_reset=True,
            instance=self.instance,
        )

    def Reset(self, request, context):
        n = self.num_envs
        bad = [i for i in request.env_indices if i >= n]
        if bad:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"env_indices: env {bad[0]} does not exist: this server has envs 0..{n}",
            )
        seed = request.seed if request.HasField("seed") else None
        with self.lock:
            for i in list(request.env_indices) or range(n):
                self.obs[i], _ = self.envs[i].reset(seed=None if seed is None else seed + i)
                self.returns[i], self.lengths[i] = 0.0, 0
            return simulator_pb2.ResetResponse(observations=self._observations(), instance=self.instance)

    def Step(self, request, context):
        n = self.num_envs
        if not request.HasField("actions"):
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"StepRequest.actions is missing: send an i64 tensor of shape [{n}]",
            )
        try:
            actions = to_numpy(request.actions, "actions", tensor_pb2.DTYPE_I64)
        except TensorError as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        if actions.shape != (n,):
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"StepRequest.actions has shape {list(actions.shape)}: send shape [{n}], one action per env",
            )
        out_of_range = [int(a) for a in actions if not 0 <= a < self.num_actions]
        if out_of_range:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"action {out_of_range[0]} is out of range: allowed actions are 0..{self.num_actions}",
            )
        rewards = np.zeros(n, dtype=np.float32)
        terminated = np.zeros(n, dtype=np.uint8)
        truncated = np.zeros(n, dtype=np.uint8)
        infos = []
        with self.lock:
            for i, (env, a) in enumerate(zip(self.envs, actions)):
                obs, r, term, trunc, info = env.step(int(a))
                rewards[i], terminated[i], truncated[i] = r, term, trunc
                self.returns[i] += r
                self.lengths[i] += 1
                if term or trunc:
                    metrics = {"return": float(self.returns[i]), "length": float(self.lengths[i])}
                    for key in ("success", "is_success"):
                        if key in info:
                            metrics["success"] = float(info[key])
                    infos.append(simulator_pb2.EnvInfo(env=i, metrics=metrics))
                    obs, _ = env.reset()
                    self.returns[i], self.lengths[i] = 0.0, 0
                self.obs[i] = obs
            return simulator_pb2.StepResponse(
                observations=self._observations(),
                rewards=to_tensor(rewards),
                terminated=to_tensor(terminated),
                truncated=to_tensor(truncated),
                infos=infos,
                instance=self.instance,
            )


def serve_gymnasium(
    env_fn, addr="127.0.0.1:50071", num_envs=8, task="cartpole", obs_name="state", seed=None, wait=True
):
    """Serves `num_envs` envs of `env_fn()` on `addr` ("host:port"; port 0 picks one).

    Returns `(server, port)`; with `wait=True` blocks until the server stops.
    """
    sim = GymnasiumSimulator(env_fn, num_envs=num_envs, task=task, obs_name=obs_name, seed=seed)
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=4),
        options=[
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
        ],
    )
    simulator_pb2_grpc.add_SimulatorServicer_to_server(sim, server)
    port = server.add_insecure_port(addr)
    if port == 0:
        raise OSError(f"cannot listen on {addr}")
    server.start()
    if wait:
        server.wait_for_termination()
    return server, port


class SimClient:
    """A client of one Simulator server: batched reset and step over numpy arrays."""

    def __init__(self, addr, timeout_s=30.0):
        self.channel = grpc.insecure_channel(
            addr.removeprefix("http://"),
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
                ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ],
        )
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)
        self.stub = simulator_pb2_grpc.SimulatorStub(self.channel)
        self.spec = self.stub.GetSpec(simulator_pb2.SpecRequest())
        self.num_envs = self.spec.num_envs
        self.num_actions = self.spec.num_actions

    def _obs(self, tensors):
        return {t.name: to_numpy(t.tensor, t.name) for t in tensors}

    def reset(self, env_indices=(), seed=None):
        """Observations of all envs after resetting `env_indices` (all when empty)."""
        req = simulator_pb2.ResetRequest(env_indices=list(env_indices))
        if seed is not None:
            req.seed = seed
        return self._obs(self.stub.Reset(req).observations)

    def step(self, actions):
        """`(obs, rewards, terminated, truncated, infos)` for one action per env;
        `infos` maps each env whose episode ended to its metrics."""
        reply = self.stub.Step(simulator_pb2.StepRequest(actions=to_tensor(np.asarray(actions), tensor_pb2.DTYPE_I64)))
        infos = {i.env: dict(i.metrics) for i in reply.infos}
        return (
            self._obs(reply.observations),
            to_numpy(reply.rewards, "rewards"),
            to_numpy(reply.terminated, "terminated").astype(bool),
            to_numpy(reply.truncated, "truncated").astype(bool),
            infos,
        )

    def close(self):
        self.channel.close()


def _remote_env_class():
    import gymnasium as gym

    class RemoteEnv(gym.Env):
        """A gymnasium env over env 0 of a Simulator server (a server of one env is
        the usual case; the others step with action 0). Observations are a Dict of the
        server's fields; the server resets an ended episode itself, so `step` returns
        the final step's reward and flags and the next `reset` returns the new
        episode's first observation."""

        def __init__(self, addr):
            self.client = SimClient(addr)
            spaces = {}
            for f in self.client.spec.obs_spec.fields:
                dt = {tensor_pb2.DTYPE_U8: np.uint8, tensor_pb2.DTYPE_F32: np.float32, tensor_pb2.DTYPE_I64: np.int64}[f.dtype]
                lo, hi = (0, 255) if dt is np.uint8 else (-np.inf, np.inf)
                if dt is np.int64:
                    lo, hi = np.iinfo(np.int64).min, np.iinfo(np.int64).max
                spaces[f.name] = gym.spaces.Box(lo, hi, shape=tuple(f.shape), dtype=dt)
            self.observation_space = gym.spaces.Dict(spaces)
            self.action_space = gym.spaces.Discrete(self.client.num_actions)
            self._next = None

        def _first(self, obs):
            return {k: v[0] for k, v in obs.items()}

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            if self._next is not None and seed is None:
                obs, self._next = self._next, None
                return obs, {}
            self._next = None
            return self._first(self.client.reset([0], seed)), {}

        def step(self, action):
            actions = np.zeros(self.client.num_envs, dtype=np.int64)
            actions[0] = action
            obs, r, term, trunc, infos = self.client.step(actions)
            first = self._first(obs)
            if term[0] or trunc[0]:
                self._next = first
            return first, float(r[0]), bool(term[0]), bool(trunc[0]), infos.get(0, {})

        def close(self):
            self.client.close()

    return RemoteEnv


def __getattr__(name):
    # gymnasium is an optional dependency: RemoteEnv needs it, SimClient does not.
    if name == "RemoteEnv":
        return _remote_env_class()
    raise AttributeError(name)


def main(argv=None):
    """`python -m descrl.sim --env CartPole-v1 --num-envs 2 --addr 127.0.0.1:50071`"""
    import argparse

    import gymnasium as gym

    p = argparse.ArgumentParser(description="Serve a gymnasium env as a descrl.v1.Simulator.")
    p.add_argument("--env", default="CartPole-v1", help="gymnasium env id")
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--addr", default="127.0.0.1:50071")
    p.add_argument("--task", default="cartpole", help="the task name the learner's run config has")
    p.add_argument("--obs-name", default="state", help="field name of a Box observation")
    p.add_argument("--seed", type=int, default=None)
    a = p.parse_args(argv)
    server, port = serve_gymnasium(
        lambda: gym.make(a.env), a.addr, a.num_envs, a.task, a.obs_name, a.seed, wait=False
    )
    host = a.addr.rsplit(":", 1)[0]
    print(f"descrl.sim: serving {a.env} x {a.num_envs} on {host}:{port}", flush=True)
    server.wait_for_termination()


if __name__ == "__main__":
    main()
