"""jaxquad: a differentiable JAX simulator and gain tuner for quadrotor navigation on SE(3)."""

from . import (controllers, disturbances, dynamics, guidance, metrics, params, rollout,
               scenarios, so3, trajectories)
from .dynamics import Exogenous, State
from .errors import JaxquadError
from .params import VehicleParams, ardrone2
from .rollout import (CheckpointAdjoint, Result, RolloutConfig, rollout_batch, simulate,
                      simulate_batch)

__version__ = "0.1.0"

__all__ = [
    "controllers", "disturbances", "dynamics", "guidance", "metrics", "params", "rollout",
    "scenarios", "so3", "trajectories",
    "simulate", "simulate_batch", "rollout_batch", "RolloutConfig", "CheckpointAdjoint", "Result",
    "State", "Exogenous", "VehicleParams", "ardrone2", "JaxquadError",
]
