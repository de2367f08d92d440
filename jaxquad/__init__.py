"""jaxquad: a differentiable JAX simulator and gain tuner for quadrotor navigation on SE(3).

The package is layered, each layer importing only those below it:

- `jaxquad.math`: SO(3), 3-vectors in component form, pytree helpers, XLA fences;
- `jaxquad.model`: vehicle parameters, the Newton-Euler dynamics, disturbances;
- `jaxquad.control`: references, the guidance frame, the controllers;
- `jaxquad.simulation`: scenarios, the closed-loop rollout, metrics, devices;
- `jaxquad.studies`: Monte Carlo studies, the paper's comparison and figures,
  Ziegler-Nichols, benchmarks;
- `jaxquad.cli`: the command line (with `jaxquad.io`: files, config schemas, caches).

The names below are the public API; the modules most used are also reachable here
(`jaxquad.controllers`, `jaxquad.scenarios`, `jaxquad.dynamics`, ...).
"""

from jaxquad.control import controllers, guidance, trajectories
from jaxquad.errors import JaxquadError
from jaxquad.math import so3
from jaxquad.model import disturbances, dynamics, params
from jaxquad.model.dynamics import Exogenous, State
from jaxquad.model.params import VehicleParams, ardrone2
from jaxquad.simulation import metrics, scenarios
from jaxquad.simulation.rollout import (CheckpointAdjoint, Result, RolloutConfig, rollout,
                                        rollout_batch, simulate, simulate_batch)

__version__ = "0.1.0"

__all__ = [
    "controllers", "disturbances", "dynamics", "guidance", "metrics", "params", "scenarios",
    "so3", "trajectories",
    "simulate", "simulate_batch", "rollout", "rollout_batch", "RolloutConfig",
    "CheckpointAdjoint", "Result", "State", "Exogenous", "VehicleParams", "ardrone2",
    "JaxquadError",
]
