"""MiniWorld (the PyPI `miniworld`) as an RGB-D env for the Simulator service.

`make(env_id)` builds a MiniWorld env that renders headless (pyglet's EGL path on
Mesa, no display) and observes `{"depth": f32 [H, W, 1], "rgb": u8 [H, W, 3]}`: the camera image
MiniWorld gives, and its depth map of the same view in metres / `max_depth` (10 m),
clipped to [0, 1], as the embedded simulator's depth (and Habitat's) is. Those are the
names and layouts the navigation policy's visual encoder reads, so a run config with
`env.task = "external"` and these two fields trains on it (`configs/miniworld.toml`).

`python -m descrl.miniworld --env MiniWorld-OneRoom-v0 --num-envs 4 --addr
127.0.0.1:50081` serves it; instead, `--random 200` scores the uniform random
policy on it, `--eval RUN --episodes 100` a trained checkpoint's policy (run in numpy
by `descrl.policy`), and `--bench 500` times a step of its envs in process against
the same envs behind a server in another process.
"""

import numpy as np

# The task name the servers give (`SpecResponse.task`); the run config's
# `env.external.name` must say the same.
TASK = "miniworld"
# Depth is divided by this and clipped to [0, 1].
MAX_DEPTH_M = 10.0


def _headless():
    import pyglet

    pyglet.options["headless"] = True


def rgbd_wrapper_class():
    import gymnasium as gym

    class RgbdObservation(gym.ObservationWrapper):
        """MiniWorld's camera image plus its depth map, as a Dict of two Boxes."""

        def __init__(self, env, max_depth=MAX_DEPTH_M):
            super().__init__(env)
            if not max_depth > 0:
                raise ValueError(f"max_depth = {max_depth}: must be > 0 (metres)")
            self.max_depth = float(max_depth)
            h, w, _ = env.observation_space.shape
            self.observation_space = gym.spaces.Dict(
                {
                    "depth": gym.spaces.Box(0.0, 1.0, shape=(h, w, 1), dtype=np.float32),
                    "rgb": gym.spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8),
                }
            )

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            # MiniWorld's navigation tasks end early only on reaching the goal.
            info = dict(info, success=bool(terminated))
            return self.observation(obs), reward, terminated, truncated, info

        def observation(self, obs):
            depth = np.asarray(self.env.unwrapped.render_depth(), dtype=np.float32) / self.max_depth
            return {"depth": np.clip(depth, 0.0, 1.0), "rgb": np.asarray(obs, dtype=np.uint8)}

    return RgbdObservation


def make(env_id="MiniWorld-OneRoom-v0", **kwargs):
    """A headless MiniWorld env with RGB-D observations."""
    import contextlib
    import sys

    _headless()
    import gymnasium as gym
    import miniworld  # noqa: F401  (registers the MiniWorld-* ids)

    # MiniWorld prints its OpenGL set-up ("Falling back to num_samples=4") on stdout,
    # where this module's JSON lines go.
    with contextlib.redirect_stdout(sys.stderr):
        env = gym.make(env_id, **kwargs)
    return rgbd_wrapper_class()(env)


def play(env_id, episodes, seed=0, policy=None):
    """(returns, lengths, successes) over `episodes` (episode k from seed `seed + k`):
    of the uniform random policy, or of `policy` (a `descrl.policy.Policy`, GRU or
    MLP, its actions sampled as the actors sample them)."""
    env = make(env_id)
    rng = np.random.default_rng(seed)
    n_actions = env.action_space.n
    returns, lengths, successes = [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        state, start = None, True
        ret, n, done, term = 0.0, 0, False, False
        while not done:
            if policy is None:
                a = int(rng.integers(n_actions))
            else:
                probs, state = policy.step({f: v[None] for f, v in obs.items()}, state, np.array([start]))
                a = int(rng.choice(n_actions, p=probs[0] / probs[0].sum()))
                start = False
            obs, r, term, trunc, _ = env.step(a)
            ret, n, done = ret + r, n + 1, term or trunc
        returns.append(ret)
        lengths.append(n)
        successes.append(float(term))
    env.close()
    return np.array(returns), np.array(lengths), np.array(successes)


def bench(env_id, num_envs, steps, addr, seed=0):
    """Env steps/s of `num_envs` envs stepped `steps` times with random actions: in
    this process, and over the Simulator service from a server in another process."""
    import subprocess
    import sys
    import time

    from descrl.sim import SimClient

    rng = np.random.default_rng(seed)
    envs = [make(env_id) for _ in range(num_envs)]
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
    t0 = time.perf_counter()
    for _ in range(steps):
        for e in envs:
            _, _, term, trunc, _ = e.step(int(rng.integers(e.action_space.n)))
            if term or trunc:
                e.reset()
    in_process = steps * num_envs / (time.perf_counter() - t0)
    for e in envs:
        e.close()
    server = subprocess.Popen(
        [sys.executable, "-m", "descrl.miniworld", "--env", env_id, "--num-envs", str(num_envs),
         "--addr", addr, "--seed", str(seed)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        client = SimClient(addr, timeout_s=120.0)
        client.reset(seed=seed)
        n = client.num_actions
        t0 = time.perf_counter()
        for _ in range(steps):
            client.step(rng.integers(0, n, size=num_envs))
        served = steps * num_envs / (time.perf_counter() - t0)
        client.close()
    finally:
        server.terminate()
        server.wait()
    return {"env": env_id, "num_envs": num_envs, "steps_per_env": steps,
            "in_process_env_steps_per_s": round(in_process, 1),
            "served_env_steps_per_s": round(served, 1),
            "served_over_in_process": round(served / in_process, 3)}


def main(argv=None):
    import argparse
    import json

    from descrl.sim import serve_gymnasium

    p = argparse.ArgumentParser(description="Serve MiniWorld with RGB-D as a descrl.v1.Simulator.")
    p.add_argument("--env", default="MiniWorld-OneRoom-v0", help="MiniWorld env id")
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--addr", default="127.0.0.1:50081")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--random", type=int, default=0, metavar="EPISODES", help="score the random policy instead of serving")
    p.add_argument("--bench", type=int, default=0, metavar="STEPS", help="time steps in process and over the service instead of serving")
    p.add_argument("--eval", metavar="RUN", help="play a checkpoint's policy (a run dir or ckpt dir) in numpy instead of serving")
    p.add_argument("--episodes", type=int, default=100, help="episodes of --eval")
    a = p.parse_args(argv)
    if a.eval:
        from descrl import checkpoint

        ck = checkpoint.load(a.eval)
        r, n, s = play(a.env, a.episodes, seed=a.seed or 0, policy=ck.policy())
        print(json.dumps({
            "policy": "checkpoint", "checkpoint": ck.path,
            "updates": ck.counters.get("updates"), "split": "eval", "env": a.env, "episodes": a.episodes,
            "return": float(r.mean()), "sd_return": float(r.std(ddof=1)) if len(r) > 1 else 0.0,
            "success": float(s.mean()), "mean_length": float(n.mean()),
        }), flush=True)
        return
    if a.bench > 0:
        print(json.dumps(bench(a.env, a.num_envs, a.bench, a.addr, seed=a.seed or 0)), flush=True)
        return
    if a.random > 0:
        r, n, s = play(a.env, a.random, seed=a.seed or 0)
        print(json.dumps({
            "policy": "random", "split": "train", "env": a.env, "episodes": a.random,
            "return": float(r.mean()), "sd_return": float(r.std(ddof=1)) if len(r) > 1 else 0.0,
            "success": float(s.mean()), "mean_length": float(n.mean()),
        }), flush=True)
        return
    server, port = serve_gymnasium(lambda: make(a.env), a.addr, a.num_envs, TASK, seed=a.seed, wait=False)
    host = a.addr.rsplit(":", 1)[0]
    print(f"descrl.miniworld: serving {a.env} x {a.num_envs} (rgb + depth) on {host}:{port}", flush=True)
    server.wait_for_termination()


if __name__ == "__main__":
    main()
