"""DescRL from Python.

- `descrl.sim.serve_gymnasium(env_fn, addr)`: any gymnasium env with a discrete action
  space, N copies stepped in lock-step, served as a `descrl.v1.Simulator`, so
  `descrl-actor` (with `env.backend = "remote"`) trains on it.
- `descrl.sim.SimClient` / `descrl.sim.RemoteEnv`: step a `Simulator` server (e.g.
  `descrl-sim serve`) from Python, batched or as a gymnasium env.
- `descrl.tensor`: the wire tensors as numpy arrays.
"""

__version__ = "0.1.0"
