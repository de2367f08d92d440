"""jaxquad: a differentiable JAX simulator and gain tuner for quadrotor navigation on SE(3)."""

from . import dynamics, params, so3
from .dynamics import Exogenous, State
from .errors import JaxquadError
from .params import VehicleParams, ardrone2

__version__ = "0.1.0"

__all__ = [
    "dynamics", "params", "so3",
    "State", "Exogenous", "VehicleParams", "ardrone2", "JaxquadError",
]
