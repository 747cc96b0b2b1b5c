"""A simulator of the user's own (a gymnasium env with RGB-D observations, served from
Python) trained by descrl-actor and descrl-learner with `env.task = "external"`: the
learner builds the navigation policy from the config's `env.external` alone, the
actor checks the server against it, and PPO learns the env's task. Needs the built
Rust binaries (DESCRL_BIN_DIR)."""

import json
import subprocess
import time

import gymnasium as gym
import numpy as np
import pytest

from descrl import checkpoint
from descrl.sim import serve_gymnasium
from helpers import binary, free_port, needs_bins

H, W = 12, 16


class Colours(gym.Env):
    """One step per episode: the frame is one of three colours, and the action of
    the same index pays 1. Random play earns 1/3 on average."""

    def __init__(self):
        self.observation_space = gym.spaces.Dict(
            {
                "depth": gym.spaces.Box(0.0, 1.0, shape=(H, W, 1), dtype=np.float32),
                "rgb": gym.spaces.Box(0, 255, shape=(H, W, 3), dtype=np.uint8),
            }
        )
        self.action_space = gym.spaces.Discrete(3)
        self.colour = 0

    def _obs(self):
        rgb = np.zeros((H, W, 3), dtype=np.uint8)
        rgb[..., self.colour] = 255
        depth = np.full((H, W, 1), 0.25 * (1 + self.colour), dtype=np.float32)
        return {"depth": depth, "rgb": rgb}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.colour = int(self.np_random.integers(3))
        return self._obs(), {}

    def step(self, action):
        reward = float(action == self.colour)
        return self._obs(), reward, True, False, {"success": reward}


def config_text(fields):
    return f"""
[run]
name = "colours"
seed = 3
total_env_steps = 12288

[env]
task = "external"
backend = "remote"

[env.external]
name = "colours"
num_actions = 3
fields = {fields}

[model]
kind = "policy"
preset = "tiny"

[model.preset_overrides.memory]
kind = "gru"
[model.preset_overrides.audio]
enabled = false
[model.preset_overrides.action]
enabled = false
[model.preset_overrides.goal_descriptor]
enabled = false
[model.preset_overrides.ad_predictor]
enabled = false

[ppo]
ce_coef = 0.0
lr = 1e-3
entropy_coef = 0.03
epochs = 4
minibatches = 2

[actor]
num_envs = 4
segment_steps = 32
max_segments_per_version = 2

[learner]
segments_per_update = 1
checkpoint_every = 0

[eval]
every = 0
"""


FIELDS = '[{name = "depth", dtype = "f32", shape = [12, 16, 1]}, {name = "rgb", dtype = "u8", shape = [12, 16, 3]}]'


def start_learner(cfg, run_dir):
    port, mport = free_port(), free_port()
    log = open(run_dir / "learner.log", "w")
    proc = subprocess.Popen(
        [binary("descrl-learner"), "train", "--config", str(cfg), "--run-dir", str(run_dir),
         "--grpc-addr", f"127.0.0.1:{port}", "--metrics-addr", f"127.0.0.1:{mport}",
         "--shm-prefix", f"descrl-test/{port}"],
        stdout=subprocess.DEVNULL, stderr=log,
    )
    deadline = time.time() + 60
    while "serving gRPC on" not in (run_dir / "learner.log").read_text():
        if proc.poll() is not None or time.time() > deadline:
            proc.kill()
            proc.wait()
            raise AssertionError("the learner did not start:\n" + (run_dir / "learner.log").read_text())
        time.sleep(0.1)
    return proc, port


def start_actor(port, sim_port, run_dir, name="a0"):
    log = open(run_dir / f"{name}.log", "w")
    return subprocess.Popen(
        [binary("descrl-actor"), "--learner", f"http://127.0.0.1:{port}", "--transport", "grpc",
         "--name", name, "--index", "0", "--metrics-addr", f"127.0.0.1:{free_port()}",
         "--sim", f"127.0.0.1:{sim_port}"],
        stdout=subprocess.DEVNULL, stderr=log,
    )


@needs_bins
def test_an_external_rgbd_simulator_served_from_python_is_learned(tmp_path):
    server, sim_port = serve_gymnasium(Colours, "127.0.0.1:0", num_envs=4, task="colours", seed=5, wait=False)
    cfg = tmp_path / "colours.toml"
    cfg.write_text(config_text(FIELDS))
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    learner, port = start_learner(cfg, run_dir)
    actor = start_actor(port, sim_port, run_dir)
    try:
        assert learner.wait(timeout=600) == 0, (run_dir / "learner.log").read_text()
    finally:
        actor.kill()
        actor.wait()
        learner.kill()
        server.stop(None)
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["env_steps"] >= 12288, s
    # Random play returns 1/3; the policy reads the colour from its visual encoder.
    assert s["mean_return_20"] >= 0.7, s
    # The checkpoint reads in Python, with the declared spec and 3 actions.
    ck = checkpoint.load(run_dir)
    assert ck.config["env"]["task"] == "external"
    assert ck.model["num_actions"] == 3
    assert [f["name"] for f in ck.model["obs_spec"]] == ["depth", "rgb"]
    # Its policy, run in numpy on one frame of each colour, mostly picks that colour.
    env = Colours()
    frames = []
    for c in range(3):
        env.colour = c
        frames.append(env._obs())
    obs = {k: np.stack([f[k] for f in frames])[None] for k in ("depth", "rgb")}
    probs = ck.policy().probs(obs)
    assert probs.shape == (3, 3)
    assert (probs.argmax(axis=1) == [0, 1, 2]).all() and probs.diagonal().min() > 0.5, probs


@needs_bins
def test_an_actor_refuses_a_server_that_observes_other_than_the_config_declares(tmp_path):
    server, sim_port = serve_gymnasium(Colours, "127.0.0.1:0", num_envs=4, task="colours", wait=False)
    cfg = tmp_path / "colours.toml"
    # The config says the frames are 24 × 16.
    cfg.write_text(config_text(FIELDS.replace("[12, 16, 1]", "[24, 16, 1]").replace("[12, 16, 3]", "[24, 16, 3]")))
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    learner, port = start_learner(cfg, run_dir)
    actor = start_actor(port, sim_port, run_dir)
    try:
        code = actor.wait(timeout=120)
        log = (run_dir / "a0.log").read_text()
        assert code != 0, log
        assert "depth F32 [12, 16, 1]" in log and "depth F32 [24, 16, 1]" in log, log
        # The learner is untouched by the actor's refusal.
        assert learner.poll() is None
    finally:
        actor.kill()
        learner.kill()
        learner.wait()
        server.stop(None)
