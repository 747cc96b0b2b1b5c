"""`descrl.policy` against the Rust policy: for every network the shipped configs build,
a real checkpoint (a few-second `descrl-learner sync` run, or the shipped PT output
models/pdescrl-tiny-pt) is run by `descrl-learner probe` on real observations, and the
numpy forward pass on the same observations, start state and weights gives the same
action probabilities (to 1e-5) and values (to 1e-4).

Needs the Rust binaries (DESCRL_BIN_DIR, as scripts/test sets it); the config checks
at the end do not."""

import glob
import json
import os
import subprocess

import numpy as np
import pytest

from descrl.checkpoint import read_safetensors
from descrl.policy import Policy, softmax
from helpers import REPO, binary, needs_bins

CONFIGS = os.path.join(REPO, "configs")

# Small runs: one PPO update of 2 segments × 2 envs × 8 steps on 2 scenes.
SMALL = ["--set", "eval.every=0", "--set", "actor.num_envs=2", "--set", "actor.segment_steps=8", "--set", "env.num_scenes=2"]
SMT = ["--set", 'model.preset_overrides.memory.kind="smt"']

# name -> (config, extra sync flags) of a run to train, or (config, None) for the PT output.
NETWORKS = {
    # configs/cartpole.toml: the MLP.
    "mlp": ("cartpole.toml", ["--set", "eval.every=0", "--set", "actor.segment_steps=32"]),
    # configs/savnav-tiny.toml: GRU memory, savi_resnet on depth, audio, action.
    "gru": ("savnav-tiny.toml", SMALL),
    # The SAVi baseline at stage 1: the SMT with memory 1.
    "smt-memory-1": ("savnav-tiny.toml", SMALL + SMT + ["--set", "model.preset_overrides.memory.memory_size=1"]),
    # configs/pdescrl-tiny.toml on the shipped PT weights: the SMT over the last 16 steps.
    "smt-memory-16": ("pdescrl-tiny.toml", None),
    # Not a shipped config, the code paths beside them: AV-Nav's CNN on RGB-D frames
    # resized from 48 to 40 px, a 2-layer GRU.
    "gru-av-nav-rgbd-resized": (
        "savnav-tiny.toml",
        SMALL
        + [
            "--set", 'model.preset_overrides.visual.kind="av_nav"',
            "--set", "model.preset_overrides.visual.input_size=40",
            "--set", "env.obs.sensors.camera.resolution=48",
            "--set", "model.preset_overrides.visual.use_rgb=true",
            "--set", "env.obs.sensors.rgb=true",
            "--set", "model.preset_overrides.memory.gru_layers=2",
        ],
    ),
}


def learner(*args, check=True):
    exe = binary("descrl-learner")
    out = subprocess.run([exe, *args], capture_output=True, text=True, timeout=300)
    if check and out.returncode != 0:
        raise AssertionError(f"descrl-learner {' '.join(args)} failed ({out.returncode}):\n{out.stderr[-4000:]}")
    return out


@pytest.fixture(scope="module", params=list(NETWORKS))
def probed(request, tmp_path_factory):
    """(name, probe outputs, model.json, weights) of one network."""
    name = request.param
    config, run_flags = NETWORKS[name]
    tmp = tmp_path_factory.mktemp(name)
    probe_out = str(tmp / "probe")
    if run_flags is None:
        weights_dir = os.path.join(REPO, "models", "pdescrl-tiny-pt")
        # The PT weights were trained with memory 1; the run that starts from them
        # (configs/pdescrl-tiny.toml) has 16. The network's variables are the same.
        learner("probe", "--checkpoint", weights_dir, "--config", os.path.join(CONFIGS, config),
                "--set", "env.num_scenes=2", "--out", probe_out, "--envs", "2", "--steps", "20")
    else:
        run = str(tmp / "run")
        learner("sync", "--config", os.path.join(CONFIGS, config), "--run-dir", run,
                "--total-env-steps", "32", *run_flags)
        learner("probe", "--checkpoint", run, "--out", probe_out, "--envs", "3", "--steps", "8")
        weights_dir = sorted(glob.glob(os.path.join(run, "checkpoints", "ckpt-*")))[-1]
    probe = read_safetensors(os.path.join(probe_out, "probe.safetensors"))
    with open(os.path.join(probe_out, "model.json"), encoding="utf-8") as f:
        model = json.load(f)
    weights = read_safetensors(os.path.join(weights_dir, "model.safetensors"))
    return name, probe, model, weights


@needs_bins
def test_numpy_policy_gives_the_rust_policys_probabilities_and_values(probed):
    name, probe, model, weights = probed
    obs = {k[len("obs."):]: v for k, v in probe.items() if k.startswith("obs.")}
    # Every field comes back in its own dtype, as the observation spec has it.
    dtypes = {"u8": np.uint8, "f32": np.float32, "i64": np.int64}
    for f in model["obs_spec"]:
        assert obs[f["name"]].dtype == dtypes[f["dtype"]], f["name"]
        assert list(obs[f["name"]].shape[2:]) == f["shape"], f["name"]
    t, b = probe["not_done"].shape
    state = probe.get("state")
    assert (state is None) == (model["state"] == []), name
    policy = Policy(weights, model)
    logits, values = policy.forward(obs, state, probe["not_done"])
    assert logits.shape == (t * b, model["num_actions"]) and values.shape == (t * b,)
    dprob = np.abs(softmax(logits) - probe["probs"]).max()
    dvalue = np.abs(values - probe["values"]).max()
    print(f"{name}: max |Δprob| {dprob:.2e}, max |Δvalue| {dvalue:.2e} over {t}×{b} steps")
    assert dprob < 1e-5, f"{name}: probabilities differ by {dprob}"
    assert dvalue < 1e-4, f"{name}: values differ by {dvalue}"
    assert np.abs(policy.probs(obs, state, probe["not_done"]) - probe["probs"]).max() < 1e-5
    # The segment does not start from a fresh state: the probe saw a GRU state, or
    # cached SMT entries, that matter.
    if name.startswith("gru"):
        assert np.abs(state).max() > 0
    # Acting one step at a time (`step`, the state carried, cleared at episode starts)
    # gives the same probabilities as the segment at once.
    if name == "mlp" or name.startswith("gru"):
        h = state
        for i in range(t):
            probs, h = policy.step({k: v[i] for k, v in obs.items()}, h, probe["not_done"][i] == 0)
            assert np.abs(probs - probe["probs"][i * b:(i + 1) * b]).max() < 1e-5, (name, i)
    if name == "smt-memory-16":
        assert (state[..., policy.step_dim + 4] > 0.5).any(), "some cached entries are valid"
        fresh, _ = policy.forward(obs, np.zeros_like(state), probe["not_done"])
        assert np.abs(softmax(fresh) - probe["probs"]).max() > 1e-4, "the cached memory changes the output"


@needs_bins
def test_probe_names_a_bad_checkpoint(tmp_path):
    out = learner("probe", "--checkpoint", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"), check=False)
    assert out.returncode != 0 and "nowhere" in out.stderr and "no such directory" in out.stderr, out.stderr
    # A directory with weights but no config asks for one.
    empty = tmp_path / "empty"
    empty.mkdir()
    out = learner("probe", "--checkpoint", str(empty), "--out", str(tmp_path / "o"), check=False)
    assert out.returncode != 0 and "empty" in out.stderr, out.stderr


def test_unsupported_networks_are_refused_with_the_switch_named():
    base = {"format": "descrl-model/1", "num_actions": 4}
    with pytest.raises(ValueError, match="goal_descriptor.enabled"):
        Policy({}, {**base, "kind": "policy", "policy": {"goal_descriptor": {"enabled": True}}})
    with pytest.raises(ValueError, match="kind 'transformer'"):
        Policy({}, {**base, "kind": "transformer"})
    with pytest.raises(ValueError, match="format"):
        Policy({}, {**base, "format": "descrl-model/2", "kind": "mlp"})
    with pytest.raises(ValueError, match="actor.head.weight"):
        Policy({}, {**base, "kind": "mlp", "mlp": {"input": "state", "hidden": [4], "activation": "tanh"}})
