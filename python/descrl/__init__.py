"""DescRL from Python.

- `descrl.sim.serve_gymnasium(env_fn, addr)`: any gymnasium env with a discrete action
  space, N copies stepped in lock-step, served as a `descrl.v1.Simulator`, so
  `descrl-actor` (with `env.backend = "remote"`) trains on it.
- `descrl.sim.SimClient` / `descrl.sim.RemoteEnv`: step a `Simulator` server (e.g.
  `descrl-sim serve`) from Python, batched or as a gymnasium env.
- `descrl.tensor`: the wire tensors as numpy arrays.
- `descrl.checkpoint.load(dir)`: a learner checkpoint, a run's newest good one, or a
  `pretrain` output: weights (numpy; `torch_weights()` for torch), run config,
  counters, and `model.json`, what network they are for.
- `descrl.policy.Policy(weights, model)`: that network's forward pass in numpy (the
  action probabilities and values the Rust policy gives, to ~1e-7).
- `descrl.client.Learner` / `descrl.client.Teacher`: health, register and watch the
  learner's weights; describe windows of observations with the teacher.
"""

__version__ = "0.1.0"
