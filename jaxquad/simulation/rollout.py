"""Closed-loop rollout: reference -> controller -> mixer/saturation -> disturbance -> integrator.

One data path for everything (CLI, notebooks, Monte Carlo, tuner):

    cfg = RolloutConfig(scenario, controller, ...)        # what is simulated: static, hashable
    log, metrics = rollout(cfg, gains, params, draw)      # pure; jit / vmap / grad it
    log, metrics = rollout_batch(cfg, gains, params, draws)  # a batch, laid out for speed

The control law runs every `control_dt` (default 5 ms, 200 Hz) and its rotor command is held
over `control_dt / dt` physics steps (default dt = 1 ms, 1 kHz) under one `lax.scan` over control
steps.  How it is computed is chosen here, not by the caller: the physics in component form
(`dynamics`), the terms the vehicle makes zero left out (`VehicleParams.structure`), batches
in batch-last blocks spread over the devices (`rollout_batch`), and reverse-mode memory as the
config's `CheckpointAdjoint` says.  `simulate` and `simulate_batch` are the jitted conveniences.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad.control import controllers as ctl
from jaxquad.model import dynamics
from jaxquad.control import guidance
from jaxquad.simulation import metrics
from jaxquad.math import so3
from jaxquad.simulation import scenarios as scn
from jaxquad.simulation import sensing as sen
from jaxquad.errors import JaxquadError
from jaxquad.io.progress import compiling
from jaxquad.math.fence import make_fence
from jaxquad.model.params import VehicleParams, ardrone2, check_params, stack_params
from jaxquad.math.pytree import tie_to
from jaxquad.control.trajectories import Reference
from jaxquad.math.vec import EXP_SMALL_MAX

__all__ = ["RolloutConfig", "CheckpointAdjoint", "Log", "Result", "rollout", "rollout_batch",
           "run", "initial_state", "simulate", "simulate_batch", "sample_draws",
           "default_params", "control_step", "initial_carry", "START_TANGENT_SPEED",
           "BATCH_CHUNK"]


@dataclasses.dataclass(frozen=True)
class CheckpointAdjoint:
    """How a reverse-mode gradient through a rollout trades memory for recomputation.

    A gradient stores what the backward pass needs of each control step.  Under
    `jax.checkpoint` it stores only the step's carry (~40 floats per vehicle) and recomputes
    the rest in the backward pass; over chunks of steps it stores one carry per chunk, so that
    memory grows as the square root of the horizon.  `steps` and `chunk` change memory and
    speed only: the values and gradients are the same for every choice.

    `truncate` changes the derivative itself: every `truncate` control steps the flight's
    state (vehicle, controller, estimator) is taken as given, so that a gain's effect on the
    cost is followed through at most one window of the flight.  Where the closed loop
    amplifies perturbations over the horizon (noisy sensing, long flights), the exact
    gradient grows without bound and overflows; the truncated one stays the sum of each
    window's sensitivities (truncated backpropagation through time).  It applies to forward
    and reverse mode alike; a rollout's values are unchanged.

    Attributes:
      steps: checkpoint every control step (memory linear in the horizon, ~1 MB per
        simulated second per 32 vehicles).
      chunk: if > 0, checkpoint chunks of about this many control steps as well (the largest
        divisor of the step count not above it); with `steps=False` the fastest choice for
        hundreds of vehicles.
      truncate: if > 0, the derivative's window in control steps (0: the exact derivative).
    """

    steps: bool = True
    chunk: int = 0
    truncate: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.steps, (bool, np.bool_)):
            raise JaxquadError(f"CheckpointAdjoint.steps must be True or False (got "
                               f"{self.steps!r})")
        if isinstance(self.chunk, bool) or not isinstance(self.chunk, (int, np.integer)) \
                or self.chunk < 0:
            raise JaxquadError(f"CheckpointAdjoint.chunk must be an integer >= 0 (got "
                               f"{self.chunk!r})")
        if isinstance(self.truncate, bool) or not isinstance(self.truncate, (int, np.integer)) \
                or self.truncate < 0:
            raise JaxquadError(f"CheckpointAdjoint.truncate must be an integer >= 0 (got "
                               f"{self.truncate!r})")
        object.__setattr__(self, "chunk", int(self.chunk))
        object.__setattr__(self, "steps", bool(self.steps))
        object.__setattr__(self, "truncate", int(self.truncate))

    def chunk_for(self, n_control: int) -> int:
        """Control steps per checkpointed chunk of an n_control-step flight (0: no chunks)."""
        if self.chunk <= 0:
            return 0
        return max(d for d in range(1, min(self.chunk, n_control) + 1) if n_control % d == 0)


# What replaced each RolloutConfig option that no longer exists.
_REMOVED = {
    "physics": "the physics layout is chosen from the batch (rollout_batch)",
    "aerodynamics": "the exact model is chosen from the vehicle (VehicleParams.structure)",
    "inertia": "the exact model is chosen from the vehicle (VehicleParams.structure)",
    "motors": "the exact model is chosen from the vehicle (VehicleParams.structure)",
    "unroll_substeps": "the substeps always run as a loop",
    "remat_chunk": "adjoint=CheckpointAdjoint(chunk=...)",
    "remat_steps": "adjoint=CheckpointAdjoint(steps=...)",
    "measure": "rollout(..., metrics=...)",
}


@dataclasses.dataclass(frozen=True, init=False)
class RolloutConfig:
    """What a rollout simulates (static, hashable: a new value means a new compilation).

    Attributes:
      scenario: a `scenarios.Scenario`.
      controller: a `controllers.Controller`.
      duration: s (None: the scenario's); as `scenarios.with_duration`, the metrics'
        transient is capped at half of it and Gaussian gusts moved into the flight.
      dt: physics step, s (1 kHz by default).
      control_dt: control period, s (200 Hz); a whole multiple of dt.
      integrator: "rk4" (RKMK-4) or "euler" (semi-implicit Euler with exp).
      log: return the per-control-step `Log` (False: metrics only, for batched studies).
      adjoint: a `CheckpointAdjoint`: how a reverse-mode gradient stores and recomputes.
      sensing: what the controller reads (`jaxquad.simulation.sensing`): None or "perfect"
        (the true state; stored as None), a preset name, a TOML file or a `sensing.Sensing`.
        With sensing the rollout's draw is a `sensing.SensedDraw` (the disturbance draw and
        the flight's `sensing.SensingDraw`).
    """

    scenario: Any
    controller: Any
    duration: float | None
    dt: float
    control_dt: float
    integrator: str
    log: bool
    adjoint: CheckpointAdjoint
    sensing: Any

    def __init__(self, scenario, controller, duration=None, dt=1e-3, control_dt=5e-3,
                 integrator="rk4", log=True, adjoint=None, sensing=None, **removed):
        if removed:
            name = sorted(removed)[0]
            if name in _REMOVED:
                raise JaxquadError(f"RolloutConfig has no option {name!r}: "
                                   f"{_REMOVED[name]}")
            raise JaxquadError(f"RolloutConfig has no option {name!r}")
        adjoint = CheckpointAdjoint() if adjoint is None else adjoint
        if not isinstance(adjoint, CheckpointAdjoint):
            raise JaxquadError(f"adjoint must be a CheckpointAdjoint (got "
                               f"{type(adjoint).__name__})")
        for k, v in dict(scenario=scenario, controller=controller, duration=duration, dt=dt,
                         control_dt=control_dt, integrator=integrator, log=log,
                         adjoint=adjoint, sensing=sen.resolve(sensing)).items():
            object.__setattr__(self, k, v)
        self._check()

    def _check(self) -> None:
        if not (0 < self.dt < math.inf and 0 < self.control_dt < math.inf):  # NaN fails too
            raise JaxquadError(f"dt and control_dt must be finite and > 0 (got {self.dt}, "
                               f"{self.control_dt})")
        r = self.control_dt / self.dt
        if abs(r - round(r)) > 1e-6 or round(r) < 1:
            raise JaxquadError(f"control_dt ({self.control_dt}) must be a whole multiple of dt "
                               f"({self.dt})")
        if self.integrator not in dynamics.INTEGRATORS:
            raise JaxquadError(f"unknown integrator {self.integrator!r}; choose one of "
                               f"{', '.join(dynamics.INTEGRATORS)}")
        if not 0 < self.total_time < math.inf:
            raise JaxquadError(f"duration must be finite and > 0 (got {self.total_time})")
        if self.duration is not None and self.duration != self.scenario.duration:
            # the metrics' transient capped at half the flight, gusts moved in
            object.__setattr__(self, "scenario", scn.with_duration(self.scenario,
                                                                   self.duration))
        if self.n_control < 1:
            raise JaxquadError(f"duration {self.total_time} s is shorter than one control step "
                               f"({self.control_dt} s)")
        if self.sensing is not None:
            sen.check_rates(self.sensing, self.dt, self.control_dt)

    def replace(self, **changes) -> "RolloutConfig":
        """A copy with some fields changed (validated)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        return RolloutConfig(**fields)

    @property
    def total_time(self) -> float:
        """The flight's length, s."""
        return float(self.scenario.duration if self.duration is None else self.duration)

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return int(round(self.control_dt / self.dt))

    @property
    def n_control(self) -> int:
        """Control steps in the flight."""
        return int(round(self.total_time / self.control_dt))


class Log(NamedTuple):
    """Time series at the control rate (leading axis: control steps; batch axes before it).

    Each entry is taken at the start of a control step: the true state, and the command the
    controller then held over the step's physics substeps.

    t (s); p, v (3,) NED, m and m/s; R, R_d (3, 3) body FRD -> NED; Omega, Omega_d (3,) body,
    rad/s; ref (`Reference`, NED); s_n (3,) m/s and s_a (3,) rad/s, the sliding variables (or
    a baseline's error combinations); u_n (3,) m/s^2 NED, u_a (3,) rad/s^2 body; thrust (N,
    the command); rotor (4,) rotor thrusts after clipping to [f_min, f_max], the ones the
    physics flies (N; the commanded, unclipped thrusts are not logged); yaw (rad); wind (3,) NED
    m/s, at the vehicle; sat_rotor () bool, one flag per step: some rotor was clipped; sat_un
    () bool: u_n saturated by the Theorem 1 guard; seen: with sensing (`RolloutConfig.sensing`)
    a `sensing.Seen`, what the controller read (its estimate or the measurements), else None.
    With a command link, `rotor` is what the vehicle flies (the delayed command).
    """

    t: Array
    p: Array
    v: Array
    R: Array
    R_d: Array
    Omega: Array
    Omega_d: Array
    ref: Reference
    s_n: Array
    s_a: Array
    u_n: Array
    u_a: Array
    thrust: Array
    rotor: Array
    yaw: Array
    wind: Array
    sat_rotor: Array
    sat_un: Array
    seen: Any = None


class Result(NamedTuple):
    """`log` (None when not requested) and `metrics` of one or a batch of runs.

    From `simulate` and `simulate_batch` the metrics are `metrics.finalize`d: a failed run's
    scores are NaN.  From `rollout`, `rollout_batch` and `run` they are the objective's form:
    finite, a failed run's scores measured up to its `fail_time` (0 if it failed before the
    transient's end), to be told apart by `failed` (`metrics.Metrics`).
    """

    log: Log | None
    metrics: metrics.Metrics


def default_params(dtype=None) -> VehicleParams:
    """The AR.Drone 2.0 preset as arrays of the default float dtype."""
    return ardrone2().astype(dtype or jnp.zeros(()).dtype)


def initial_state(scenario, params: VehicleParams, dtype=None,
                  heading: str = "tangent") -> dynamics.State:
    """Initial state: at rest at the reference's start plus the scenario's offset, facing the
    way the controller's guidance frame will (heading "tangent": the path tangent from
    `START_TANGENT_SPEED` up, below it `guidance.heading_vector`'s blend into the reference yaw,
    the yaw itself at hover; "fixed": the reference yaw), with the scenario's attitude error.

    Args:
      scenario: a `Scenario` (its trajectory at t = 0, `initial_offset` (3,) m NED and
        `initial_attitude_error` (3,) rad, a rotation vector applied body-side:
        R = R_yaw exp(hat(err))).
      params: `VehicleParams` (the rotors start at hover thrust).
      dtype: float dtype of the state (default: JAX's default float).
      heading: "tangent" or "fixed", as the controller's `Controller.heading`.

    Returns a `dynamics.State` (p, v NED; R body FRD -> NED; Omega body; rotor forces, N).
    """
    dtype = dtype or jnp.zeros(()).dtype
    ref = scenario.trajectory(jnp.zeros((), dtype))
    # The guidance frame's own heading, its hover blend included, on a slow path: a plain
    # tangent started a 9 mm/s circle 79 deg off R_d.  From START_TANGENT_SPEED up the tangent
    # itself, as the presets' recorded results were flown (the blend leans it < 0.9 deg there;
    # a 0.2 deg change in the helix's start moved the ZN flight experiment's Ku by 8 %).
    h = guidance.heading_vector(ref.v, ref.yaw, heading)
    speed = jnp.hypot(ref.v[0], ref.v[1])
    tangent = heading != "fixed"
    yaw = jnp.where(tangent & (speed >= START_TANGENT_SPEED), jnp.arctan2(ref.v[1], ref.v[0]),
                    jnp.arctan2(h[1], h[0]))
    R = so3.from_euler_zyx(yaw, jnp.zeros((), dtype), jnp.zeros((), dtype))
    R = so3.matmul(R, so3.exp(jnp.asarray(scenario.initial_attitude_error, dtype)))
    f0 = jnp.full(4, params.mass * params.gravity / 4.0, dtype)
    return dynamics.State(p=ref.p + jnp.asarray(scenario.initial_offset, dtype),
                          v=jnp.zeros(3, dtype), R=R, Omega=jnp.zeros(3, dtype), rotor=f0)


START_TANGENT_SPEED = 0.2  # m/s: `initial_state` faces the plain tangent from this path speed


def _finite(state: dynamics.State, batch_last: bool = False) -> Array:
    """Whether every entry of the state is finite: one flag, or one per vehicle (B,) when the
    leaves are batch-last."""
    def per_run(x):
        return jnp.all(jnp.isfinite(x), axis=tuple(range(x.ndim - 1)) if batch_last else None)

    return jnp.all(jnp.stack([per_run(x) for x in state]), axis=0)


def initial_carry(cfg: RolloutConfig, gains: Any, params: VehicleParams,
                  state0: dynamics.State | None = None, draw: Any = None) -> tuple:
    """(state, controller state, metrics accumulator) before the first control step of one
    vehicle (the carry `control_step` advances); with sensing, the `sensing.ChainState` of
    `draw` (a `sensing.SensedDraw`) after them."""
    dtype = jnp.zeros(()).dtype
    x0 = (initial_state(cfg.scenario, params, dtype, cfg.controller.heading)
          if state0 is None else state0)
    c0 = cfg.controller.init(gains, params, x0, cfg.scenario.trajectory(jnp.zeros((), dtype)))
    if cfg.sensing is not None:
        return x0, c0, metrics.init(x0.rotor), sen.init(cfg.sensing, cfg.control_dt,
                                                        draw.sensing, x0)
    return x0, c0, metrics.init(x0.rotor)


def _disturbance(fam: Any, draw: Any, batch_last: bool) -> tuple[Callable, Callable]:
    """(wind(t, p), exogenous(t, p)) of one draw, or of a batch-last block of draws: called
    directly for a family that evaluates blocks (`Disturbance.batch_last`, the built-in ones),
    else under a vmap over the last axis."""
    def exo(d, t, p):
        return dynamics.Exogenous(fam.wind(d, t, p), fam.force(d, t, p), fam.torque(d, t, p))

    # getattr: a scenario's family may be any object with the three methods
    if not batch_last or getattr(fam, "batch_last", False):
        return (lambda t, p: fam.wind(draw, t, p)), (lambda t, p: exo(draw, t, p))
    over = functools.partial(jax.vmap, in_axes=(-1, None, -1), out_axes=-1)
    return ((lambda t, p: over(fam.wind)(draw, t, p)),
            (lambda t, p: over(exo)(draw, t, p)))


def _control_law(cfg: RolloutConfig, gains, params, cs, x, ref, batch_last: bool, fence):
    """The controller's update for one vehicle or a batch-last block; returns (controller
    state, output, the reference with the block's last axis where batch-last)."""
    con, dtc = cfg.controller, cfg.control_dt
    upd = functools.partial(con.update, fence=fence) if con.takes_fence else con.update
    if not batch_last:
        cs, out = upd(gains, params, cs, x, ref, dtc)
    elif con.batch_last:  # one reference: a last axis of 1 broadcasts
        ref = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[..., None], ref)
        cs, out = upd(gains, params, cs, x, ref, dtc)
    else:  # a one-vehicle-only controller: vmapped over the block's last axis
        n = x.p.shape[-1]
        p_n = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, a.shape[:-1] + (n,)), params)
        cs, out = jax.vmap(upd, in_axes=(-1, -1, -1, -1, None, None), out_axes=-1)(
            gains, p_n, cs, x, ref, dtc)
        ref = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[..., None], ref)
    return cs, out, ref


def control_step(cfg: RolloutConfig, inputs: tuple, carry: tuple, k: Array,
                 sums: frozenset[str] | None = None, batch_last: bool = False):
    """One control period: reference, control law, mixer, then `cfg.substeps` physics steps.

    Args:
      cfg: static `RolloutConfig`.
      inputs: (gains, params, draw), constant over the flight.
      carry: (State, controller state, metrics Accumulator), and the `sensing.ChainState` with
        sensing (`initial_carry`).
      k: the control-step index (int scalar).
      sums: the metric sums to accumulate (`metrics.sums_for`; None: all).
      batch_last: the inputs and carry are a block of vehicles, batch-last (`rollout_batch`):
        (3, B) vectors and (3, 3, B) matrices.

    Returns:
      (next carry, `Log` entry or None).
    """
    gains, params, draw = inputs
    sensed = cfg.sensing is not None
    if sensed:
        draw, s_draw = draw
    sc = cfg.scenario
    dtype = jnp.zeros(()).dtype
    dt = cfg.dt
    x, cs, acc = carry[:3]
    t = k.astype(dtype) * cfg.control_dt
    ref = sc.trajectory(t)
    wind, exogenous = _disturbance(sc.disturbance, draw, batch_last)
    # the step's shared values computed once (`jaxquad.math.fence`)
    fence = make_fence((k < cfg.n_control).astype(dtype))
    x = fence(x)
    seen = x
    if sensed:  # the controller reads the sensing chain's output, not the true state
        chain, seen = sen.observe(cfg.sensing, cfg.control_dt, s_draw, carry[3], x, k,
                                  params.gravity, fence)
        seen = fence(seen)
    cs, out, ref = _control_law(cfg, gains, params, cs, seen, ref, batch_last, fence)
    out = fence(out)
    f_cmd = dynamics.allocate(params, out.thrust, out.torque)
    f_sat, sat_rotor = dynamics.saturate(params, f_cmd)
    f_cmd, f_sat = fence((f_cmd, f_sat))
    f_fly = f_sat
    if sensed:
        chain, f_fly = sen.command(cfg.sensing, cfg.control_dt, s_draw, chain, k, out.u_n,
                                   f_sat)
    x_new = dynamics.substeps(params, x, f_fly, exogenous, t, dt, cfg.substeps, cfg.integrator)
    x_new = x_new._replace(R=so3.reorthonormalize_rotation(x_new.R))
    # A run beyond the integrators' attitude range (|Omega| dt > 1 rad) is a tumbling vehicle:
    # counted as failed like a non-finite one.
    finite = _finite(x_new, batch_last) & (so3.dot(x_new.Omega, x_new.Omega) * dt * dt
                                           <= EXP_SMALL_MAX ** 2)
    acc = metrics.accumulate(acc, t=t, counting=t >= sc.transient, p=x.p, p_d=ref.p,
                             v_d=ref.v, R=x.R, R_d=out.R_d, f_cmd=f_cmd, f_sat=f_sat,
                             saturated=sat_rotor | out.un_saturated, finite=finite, sums=sums)
    # A failed run is frozen at its last finite state (no NaN/Inf reaches the gradient).
    x_next = jax.tree_util.tree_map(lambda a, b: jnp.where(acc.failed, a, b), x, x_new)
    ys = None
    if cfg.log:
        ys = Log(t=t, p=x.p, v=x.v, R=x.R, R_d=out.R_d, Omega=x.Omega, Omega_d=out.Omega_d,
                 ref=ref, s_n=out.s_n, s_a=out.s_a, u_n=out.u_n, u_a=out.u_a,
                 thrust=out.thrust, rotor=f_fly, yaw=jnp.arctan2(x.R[1, 0], x.R[0, 0]),
                 wind=wind(t, x.p), sat_rotor=sat_rotor, sat_un=out.un_saturated,
                 seen=sen.Seen(seen.p, seen.v, seen.R, seen.Omega) if sensed else None)
        if batch_last:  # every entry per vehicle, the shared time and reference too
            n = x.p.shape[-1]
            ys = ys._replace(t=jnp.broadcast_to(t, (n,)), ref=jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(a, a.shape[:-1] + (n,)), ref))
    if sensed:
        return (x_next, cs, acc, chain), ys
    return (x_next, cs, acc), ys


def _flight(cfg: RolloutConfig, inputs: tuple, carry0: tuple, sums, batch_last: bool = False
            ) -> Result:
    """The scan over control steps from `carry0`, for one vehicle or a batch-last block; its
    log has the control steps on the leading axis."""
    # Tied to every input: under jax.jvp / grad the carry's tangents, and under a vmap its
    # batch axis, are there from the first step, so the scan body is differentiated and
    # batched once, not twice (`tie_to`).
    x0, c0, acc0, *chain0 = tie_to(inputs, carry0)
    # settled after the tie: sums without a derivative start without a tangent (and batched)
    carry0 = (x0, c0, metrics.settle(acc0, sums), *chain0)
    step = functools.partial(control_step, cfg, inputs, sums=sums, batch_last=batch_last)
    if cfg.adjoint.truncate:
        step = _truncated(step, cfg.adjoint.truncate)
    if cfg.adjoint.steps:
        # prevent_cse=False: under lax.scan, CSE cannot merge the recomputation away
        step = jax.checkpoint(step, prevent_cse=False)
    n, c = cfg.n_control, cfg.adjoint.chunk_for(cfg.n_control)
    if c:
        @functools.partial(jax.checkpoint, prevent_cse=False)
        def chunk(carry, ks):
            return jax.lax.scan(step, carry, ks)

        carry, log = jax.lax.scan(chunk, carry0, jnp.arange(n).reshape(n // c, c))
        if log is not None:
            log = jax.tree_util.tree_map(lambda a: a.reshape((n,) + a.shape[2:]), log)
    else:
        carry, log = jax.lax.scan(step, carry0, jnp.arange(n))
    return Result(log, metrics.summarize(carry[2], cfg.control_dt, sums))


def _truncated(step: Callable, window: int) -> Callable:
    """`step` whose carried state (all but the metrics' sums) has no derivative at the start
    of every `window`-th control step after the first (`CheckpointAdjoint.truncate`)."""
    def cut(flag, a):
        if not jnp.issubdtype(a.dtype, jnp.inexact):
            return a
        return jnp.where(flag, jax.lax.stop_gradient(a), a)

    def truncated(carry, k):
        x, cs, acc, *chain = carry
        flag = (k > 0) & (k % window == 0)
        x, cs, chain = jax.tree_util.tree_map(functools.partial(cut, flag), (x, cs, chain))
        return step((x, cs, acc, *chain), k)

    return truncated


def _check_draw(cfg: RolloutConfig, draw: Any) -> None:
    """A draw of the config's kind: a `sensing.SensedDraw` with sensing, a disturbance draw
    without (a one-line error otherwise, rather than a failed unpacking in the trace)."""
    sensed = isinstance(draw, sen.SensedDraw)
    if cfg.sensing is not None and not sensed:
        raise JaxquadError("with sensing, the rollout's draw is a sensing.SensedDraw "
                           "(the disturbance draw and sensing.sample(cfg.sensing, key))")
    if cfg.sensing is None and sensed:
        raise JaxquadError("a sensing.SensedDraw needs a RolloutConfig with sensing")


def _sums(names) -> frozenset[str] | None:
    if names is None:
        return None
    return metrics.sums_for((names,) if isinstance(names, str) else tuple(names))


def rollout(cfg: RolloutConfig, gains: Any, params: VehicleParams, draw: Any,
            state0: dynamics.State | None = None, *, metrics=None) -> Result:
    """Simulate one closed-loop flight.

    Args:
      cfg: static `RolloutConfig`.
      gains: the controller's gains pytree (differentiable leaves).
      params: `VehicleParams`.
      draw: a disturbance draw of `cfg.scenario.disturbance` (`sample(key)` or `nominal()`);
        with sensing a `sensing.SensedDraw` of one and a `sensing.SensingDraw`.
      state0: initial `State` (default: `initial_state`).
      metrics: the `metrics.Metrics` fields to compute (the others come out NaN); None: all.
        A gradient then carries no tangents for the others.

    Returns:
      `Result(log, metrics)`; `log` is None when cfg.log is False.  The metrics are the
      objective's form: finite, a failed run's scores measured up to its failure (0 when it
      failed before the transient's end; `metrics.Metrics`): tell it by `failed`, or apply
      `metrics.finalize` (NaN scores) for what a user reads, as `simulate` does.

    Raises:
      JaxquadError: concrete gains or parameters that break their rules
        (`controllers.check_gains`, `params.check_params`; traced ones are not checked), or
        a draw not of the config's kind (a `sensing.SensedDraw` exactly with sensing).
    """
    ctl.check_gains(gains)
    check_params(params)
    _check_draw(cfg, draw)
    return _flight(cfg, (gains, params, draw), initial_carry(cfg, gains, params, state0, draw),
                   _sums(metrics))


# A batch-last block has at least this many vehicles (padded): one AVX2 vector of float32, and
# never 3 or 4, so that a one-vehicle (3,) or (4,) constant cannot broadcast silently against
# the vehicle axis (with any other width that mistake raises).
BLOCK_MIN = 8
# Narrower batches run as a vmap of the one-vehicle rollout: padding them to a block costs more
# than the block's layout gains.
_BLOCK_FROM = 4


def _rollout_block(cfg: RolloutConfig, gains: Any, params: VehicleParams, draws: Any,
                   axes: tuple, state0: dynamics.State | None, sums) -> Result:
    """`jax.vmap(rollout)` of one block computed batch-last: every leaf of the inputs and the
    carry gets the vehicles on its last axis, so the one-vehicle control law runs on (3, B)
    vectors and (3, 3, B) matrices (`so3` reads components along the first axes) and the
    physics on (B,) components.  Under `vmap` the same values are (B, 3) and (B, 3, 3), whose
    entries XLA:CPU reads with strides; batch-last, each is a contiguous row.  The same values
    to float rounding.

    Unbatched gains are broadcast over the block, so that a reverse-mode gradient accumulates
    one cotangent per vehicle in its loop and sums them once, after it.
    """
    g_ax, p_ax = axes
    s_ax = None if state0 is None else 0
    n = jax.tree_util.tree_leaves(draws)[0].shape[0]
    width = max(n, BLOCK_MIN)

    def pad(tree, batched):
        return (jax.tree_util.tree_map(lambda a: _pad(a, width), tree) if batched and tree
                is not None else tree)

    gains, params, state0 = pad(gains, g_ax == 0), pad(params, p_ax == 0), pad(state0, True)
    draws = pad(draws, True)
    carry0 = jax.vmap(lambda g, p, d, s0: initial_carry(cfg, g, p, s0, d),
                      in_axes=(g_ax, p_ax, 0, s_ax))(gains, params, draws, state0)

    def last(tree):  # leading batch axis -> last
        return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), tree)

    def first(tree):  # and back
        return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0)[:n], tree)

    tmap = jax.tree_util.tree_map
    g = last(gains) if g_ax == 0 else tmap(
        lambda a: jnp.broadcast_to(jnp.asarray(a)[..., None], jnp.shape(a) + (width,)), gains)
    p = last(params) if p_ax == 0 else tmap(lambda a: jnp.asarray(a)[..., None], params)
    log, m = _flight(cfg, (g, p, last(draws)), last(carry0), sums, batch_last=True)
    return Result(None if log is None else first(log), first(m))


BATCH_CHUNK = 256  # vehicles per block in rollout_batch: a block's working set stays in cache


def rollout_batch(cfg: RolloutConfig, gains: Any, params: VehicleParams, draws: Any,
                  axes: tuple = (None, None), state0: dynamics.State | None = None,
                  chunk: int | None = None, devices: Any = "all", *, metrics=None) -> Result:
    """Simulate a batch of flights: `jax.vmap(rollout)` over draws (and gains / params), to
    float rounding, computed in batch-last blocks spread over the devices.

    Args:
      cfg: static `RolloutConfig`.
      gains, params: one set for all, or with a leading batch axis where `axes` says 0.
      draws: disturbance draws with a leading batch axis B (with sensing `sensing.SensedDraw`s:
        both parts with the leading axis).
      axes: (gains axis, params axis), each None or 0.
      state0: initial states with a leading axis B (default: `initial_state` of each).
      chunk: vehicles per block (default `BATCH_CHUNK`); a larger batch runs as a `lax.map`
        over blocks (padded).
      devices: "all" (default) splits the batch evenly over every device of the default
        backend with `shard_map` (padded to a multiple of their count), None runs it on one;
        a list of devices uses those.  On a CPU the `jaxquad` command line makes one device
        per core: XLA:CPU runs one device's program on one core.
      metrics: as in `rollout`.

    Returns:
      `Result` whose leaves have a leading axis B (log: (B, steps, ...)); its metrics in the
      objective's form, as `rollout`'s.

    Raises:
      JaxquadError: concrete gains or parameters that break their rules, as in `rollout`.
    """
    ctl.check_gains(gains, batched=axes[0] == 0)
    check_params(params)
    _check_draw(cfg, draws)
    sums = _sums(metrics)
    n = jax.tree_util.tree_leaves(draws)[0].shape[0]
    devs = _devices(devices)
    if len(devs) > 1 and n >= len(devs):
        return _sharded_batch(cfg, gains, params, draws, axes, state0, chunk, devs, n, sums)
    return _local_batch(cfg, gains, params, draws, axes, state0, chunk, n, sums)


def _local_batch(cfg, gains, params, draws, axes, state0, chunk, n, sums) -> Result:
    """`rollout_batch` on one device."""
    g_ax, p_ax = axes
    s_ax = None if state0 is None else 0
    c = BATCH_CHUNK if chunk is None else int(chunk)
    if (n if c <= 0 else min(n, c)) >= _BLOCK_FROM:
        def run_block(gains, params, draws, state0):
            return _rollout_block(cfg, gains, params, draws, axes, state0, sums)
    else:
        run_block = jax.vmap(lambda g, p, d, s: _flight(cfg, (g, p, d),
                                                        initial_carry(cfg, g, p, s, d), sums),
                             in_axes=(g_ax, p_ax, 0, s_ax))
    if c <= 0 or n <= c:
        return run_block(gains, params, draws, state0)
    blocks = -(-n // c)

    def blocked(tree, batched: bool):
        if not batched or tree is None:
            return None
        return jax.tree_util.tree_map(
            lambda a: _pad(a, blocks * c).reshape((blocks, c) + a.shape[1:]), tree)

    xs = (blocked(gains, g_ax == 0), blocked(params, p_ax == 0), blocked(draws, True),
          blocked(state0, s_ax == 0))

    def block(x):
        g, p, d, s0 = x
        return run_block(g if g_ax == 0 else gains, p if p_ax == 0 else params, d, s0)

    out = jax.lax.map(block, xs)
    return jax.tree_util.tree_map(lambda a: a.reshape((blocks * c,) + a.shape[2:])[:n], out)


def _pad(a: Array, size: int) -> Array:
    """`a` padded along its leading axis to `size` with copies of its first row."""
    if a.shape[0] == size:
        return a
    return jnp.concatenate([a, jnp.broadcast_to(a[:1], (size - a.shape[0],) + a.shape[1:])])


def _devices(devices: Any) -> list:
    if devices is None:
        return []
    if isinstance(devices, str):
        if devices != "all":
            raise JaxquadError(f"devices must be 'all', None or a list of devices, "
                               f"not {devices!r}")
        return jax.devices()
    return list(devices)


def _sharded_batch(cfg, gains, params, draws, axes, state0, chunk, devs, n, sums) -> Result:
    """`rollout_batch` with the batch axis split over `devs` by `shard_map`: each device runs
    the one-device path on its share; nothing is communicated but the inputs and results."""
    from jax.sharding import Mesh, PartitionSpec as P

    g_ax, p_ax = axes
    nd = len(devs)
    size = -(-n // nd) * nd
    mesh = Mesh(devs, ("vehicles",))

    def spec(tree, batched):
        return jax.tree_util.tree_map(lambda _: P("vehicles") if batched else P(), tree)

    def pad(tree, batched):
        return jax.tree_util.tree_map(lambda a: _pad(a, size), tree) if batched else tree

    args = (gains, params, draws, state0)
    batched = (g_ax == 0, p_ax == 0, True, state0 is not None)
    args = tuple(pad(a, b) for a, b in zip(args, batched))

    def d_n(d):
        return jax.tree_util.tree_leaves(d)[0].shape[0]

    def local(g, p, d, s0):
        return _local_batch(cfg, g, p, d, axes, s0, chunk, d_n(d), sums)

    # check_vma=False: the single-vehicle code does not know the mesh axis, and its scans'
    # carries start from replicated values (initial states built from shared params).  The
    # out_specs is a prefix (every output leaf split along its batch axis): no extra trace.
    fn = jax.shard_map(local, mesh=mesh, in_specs=tuple(spec(a, b) for a, b in
                                                        zip(args, batched)),
                       out_specs=P("vehicles"), check_vma=False)
    out = fn(*args)
    return jax.tree_util.tree_map(lambda a: a[:n], out)


@functools.partial(jax.jit, static_argnums=0)
def run(cfg: RolloutConfig, gains: Any, params: VehicleParams, draw: Any) -> Result:
    """`rollout(cfg, gains, params, draw)` jitted (compiled once per configuration)."""
    return rollout(cfg, gains, params, draw)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _run_batch(cfg, gains, params, draws, axes):
    return rollout_batch(cfg, gains, params, draws, axes)


def sample_draws(family, key: Array, n: int | None = None):
    """n disturbance draws from `key`.

    Args:
      family: a `disturbances.Disturbance` (a scenario's `.disturbance`).
      key: a JAX PRNG key.
      n: the number of draws, or None for one draw.

    Returns the family's draw pytree, its leaves with a leading axis n (none when n is None),
    for `rollout_batch` / `rollout`.
    """
    if n is None:
        return family.sample(key)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise JaxquadError(f"n must be a positive integer (got {n!r})")
    return jax.vmap(family.sample)(jax.random.split(key, n))


def _resolve(scenario, controller, gains, params, wind, duration, batched_gains=False):
    if isinstance(scenario, str):
        sc = scn.get(scenario, wind=wind, duration=duration)
    else:  # a Scenario: the same overrides (duration was ignored here)
        sc = scenario.with_wind(wind) if wind is not None else scenario
        sc = sc if duration is None else scn.with_duration(sc, duration)
    con = ctl.make(controller) if isinstance(controller, str) else controller
    params = default_params() if params is None else params
    check_params(params)
    # the defaults for this vehicle (a motor lag changes the ST's: `controllers.vehicle_gains`)
    base = ctl.vehicle_gains(con, params)
    gains = base if gains is None else gains
    if isinstance(gains, dict):
        gains = ctl.gains_from_dict(con, gains, base)
    want = type(con.default_gains())
    if dataclasses.is_dataclass(want) and dataclasses.is_dataclass(gains) and not isinstance(
            gains, want):
        raise JaxquadError(f"gains are {type(gains).__name__} but the {con.name} controller "
                           f"takes {want.__name__}")
    ctl.check_gains(gains, batched_gains)
    return sc, con, gains, params


def _check_leading_axis(tree, n: int, what: str, one_run=None) -> None:
    """Every leaf of a per-run pytree has a leading axis n (a one-line error naming the leaf
    where one does not, instead of vmap's message about its arguments) and, where `one_run`
    (a pytree of the same structure) is given, the rest of its shape is that of one run's
    leaf."""
    single = (None if one_run is None else
              [jnp.shape(x) for x in jax.tree_util.tree_leaves(one_run)])
    for i, (path, leaf) in enumerate(jax.tree_util.tree_leaves_with_path(tree)):
        shape = jnp.shape(leaf)
        name = what + jax.tree_util.keystr(path)
        if not shape or shape[0] != n:
            got = "a scalar" if not shape else f"a leading axis of {shape[0]}"
            want = "" if single is None else f" (shape {(n,) + single[i]})"
            raise JaxquadError(f"{name} has {got}; batch_{what}=True needs one value per run, "
                               f"a leading axis of n = {n}{want}")
        if single is not None and shape[1:] != single[i]:
            raise JaxquadError(f"{name} has shape {shape}; batch_{what}=True needs shape "
                               f"{(n,) + single[i]} (one {single[i] or 'scalar'} value per "
                               f"run, n = {n})")


def _stack(trees, what: str):
    try:
        return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                                      *trees)
    except ValueError as e:  # structures differ (a None in one, a number in another)
        raise JaxquadError(f"the per-run {what} differ in which fields are set: {e}".split(
            "\n")[0]) from None


def _stack_params(items):
    for i, p in enumerate(items):
        if not isinstance(p, VehicleParams):
            raise JaxquadError(f"params[{i}] must be a VehicleParams (got {type(p).__name__})")
    return stack_params(items)


def _per_run(value, n: int, what: str, stack, one_run=None):
    """One pytree with a leading axis n from a list of n pytrees or a batched pytree (`one_run`:
    as in `_check_leading_axis`)."""
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise JaxquadError(f"{what}: {len(value)} per-run values for n = {n} runs")
        value = stack(list(value))
    elif value is None:
        raise JaxquadError(f"batch_{what}=True needs per-run {what} (got None)")
    _check_leading_axis(value, n, what, one_run)
    return value


def _per_run_params(params, n: int) -> VehicleParams:
    """Per-run `VehicleParams` (see `simulate_batch`), stacked with a leading axis n, every
    leaf one vehicle's shape after it."""
    if not isinstance(params, (list, tuple, type(None), VehicleParams)):
        raise JaxquadError(f"params must be a VehicleParams or a list of them (got "
                           f"{type(params).__name__})")
    return _per_run(params, n, "params", _stack_params, one_run=ardrone2())


def _per_run_gain_value(k: str, v, n: int):
    """A {name: values} dict's value under batch_gains=True: a numeric array with a leading
    axis n (per run), or None for a value shared by every run (a plain number, or anything
    not numeric: `gains_from_dict` then names what is wrong with it)."""
    if v is None or isinstance(v, (str, bytes, bool, np.bool_)):
        return None
    try:
        a = np.asarray(v)
    except (TypeError, ValueError):  # ragged lists
        return None
    if a.dtype.kind not in "iuf" or a.ndim == 0:
        return None
    if a.ndim == 1 and a.shape[0] == 3 and n == 3:
        raise JaxquadError(f"gain {k}: 3 values for n = 3 runs is ambiguous (per "
                           f"axis or per run?); give a list of 3 gain dicts")
    if a.shape[0] != n:
        shared = (f"a plain number, or its 3 per-axis values repeated to ({n}, 3)"
                  if a.shape == (3,) else "a plain number")
        raise JaxquadError(f"gains[{k!r}] has {a.shape[0]} value{'s' * (a.shape[0] != 1)} "
                           f"along the batch axis; batch_gains=True needs n = {n} (shape "
                           f"({n},) or ({n}, 3); a gain shared by every run is {shared})")
    if a.ndim > 2 or (a.ndim == 2 and a.shape[1] not in (1, 3)):
        raise JaxquadError(f"gains[{k!r}] has shape {a.shape}; batch_gains=True needs shape "
                           f"({n},) or ({n}, 3) (one value or 3 per-axis values per run)")
    return a


def _per_run_gains(con, gains, n: int):
    """Per-run gains of `con` (see `simulate_batch`), stacked with a leading axis n."""
    if isinstance(gains, dict) and not isinstance(gains.get("tuned"), dict):
        # {name: values}: values with a leading axis n are per run, plain numbers shared
        rows = [{} for _ in range(n)]
        for k, v in gains.items():
            a = _per_run_gain_value(k, v, n)
            for i in range(n):
                rows[i][k] = v if a is None else a[i]
        gains = rows
    if isinstance(gains, (list, tuple)):
        if len(gains) != n:
            raise JaxquadError(f"gains: {len(gains)} per-run values for n = {n} runs")
        gains = [ctl.gains_from_dict(con, g) if isinstance(g, dict) else g for g in gains]
    return _per_run(gains, n, "gains", ctl.stack_gains)


def _with_sensing(cfg: RolloutConfig, draws: Any, key: Array | None, n: int | None):
    """`draws` as the rollout takes them under `cfg.sensing`: paired with the sensing draws of
    the same run keys (`sensing.sensing_key` of each: run i of a batch draws its disturbance
    from `split(key, n)[i]`), or with the nominal sensing draw for `key` None."""
    if cfg.sensing is None:
        return draws
    spec = cfg.sensing
    if n is None:
        s = (sen.nominal(spec) if key is None else sen.sample(spec, sen.sensing_key(key)))
    else:
        s = jax.vmap(lambda k: sen.sample(spec, sen.sensing_key(k)))(jax.random.split(key, n))
    return sen.SensedDraw(draws, s)


def simulate(scenario="circle", controller="st", gains=None, params=None, key=None, *,
             wind=None, duration=None, dt=1e-3, control_dt=5e-3, integrator="rk4",
             log=True, sensing=None, progress: bool = False) -> Result:
    """Simulate one flight (jitted; compiled once per configuration).

    Args:
      scenario: a preset name (see `jaxquad scenarios`) or a `Scenario`.
      controller: "st" | "pd" | "smc" | "lee" or a `Controller`.
      gains: the controller's gains (pytree or {name: value}); None for its defaults.
      params: `VehicleParams` (default AR.Drone 2.0).
      key: PRNG key for the disturbance draw; None for the nominal (paper) draw (in
        `simulate_batch`, None means random draws from key 0 instead).
      wind: override the scenario's disturbance ("none", "persistent", "gust", "fan", ...).
      duration: fly the scenario for this long, s (None: the preset's).  As
        `scenarios.with_duration`: the metrics' transient is capped at half the flight and a
        Gaussian gust window moves inside it.
      dt, control_dt, integrator, log: see `RolloutConfig`.
      sensing: what the controller reads, as `RolloutConfig.sensing` (None: the true state).
        The sensing draw comes from `sensing.sensing_key(key)` (the disturbance from `key`
        itself), or is `sensing.nominal` for key None.
      progress: say on stderr that the flight is compiling and running, once it has taken a
        second (`jaxquad.io.progress.compiling`); the call then waits for the result.

    Returns:
      `Result(log, metrics)` of the run, its metrics `metrics.finalize`d: if the vehicle was
      lost (`failed`, at `fail_time`), every score (`metrics.SCORES`: rmse_m, max_abs_error_m,
      ...) is NaN, wherever in the flight it failed.

    Raises:
      JaxquadError: a bad name, or concrete gains or parameters that break their rules
        (`controllers.check_gains`, `params.check_params`), naming the value.

    Example:
      >>> res = simulate("circle", wind="persistent")
      >>> float(res.metrics.rmse_m)  # doctest: +SKIP
    """
    sc, con, gains, params = _resolve(scenario, controller, gains, params, wind, duration)
    cfg = RolloutConfig(sc, con, None, dt, control_dt, integrator, log, sensing=sensing)
    draw = sc.disturbance.nominal() if key is None else sc.disturbance.sample(key)
    with compiling(f"simulate {sc.name}", quiet=not progress):
        res = run(cfg, gains, params, _with_sensing(cfg, draw, key, None))
        if progress:
            jax.block_until_ready(res)
    return res._replace(metrics=metrics.finalize(res.metrics))


def simulate_batch(scenario="circle", controller="st", gains=None, params=None, key=None,
                   n: int = 64, *, wind=None, duration=None, dt=1e-3, control_dt=5e-3,
                   integrator="rk4", log=False, batch_gains=False, batch_params=False,
                   sensing=None, progress: bool = False) -> Result:
    """Simulate `n` flights over disturbance draws from `key` (vmapped, jitted).

    Args:
      scenario, controller, wind, duration, dt, control_dt, integrator: as in `simulate`.
      gains: one set for every run (pytree or {name: value}), or with batch_gains=True one
        set per run: a list of n gain pytrees or dicts, a {name: values} dict whose values
        have a leading axis n (a (n,) or (n, 3) array; a plain number is shared; any other
        shape, 3 per-axis values among them, is an error: repeat those to (n, 3)), or a gain
        pytree whose every leaf has a leading axis n (`controllers.stack_gains`).
      params: one `VehicleParams` for every run, or with batch_params=True a list of n of
        them, or one whose leaves have a leading axis n (each one vehicle's shape after it).  Each run's controller is given that
        run's true parameters (the same `params` go to the control law and to the physics): a
        batch over vehicles models no parameter error.  For a controller designed for other
        parameters than it flies, see `montecarlo.designed_for(con, model)` (the
        Monte-Carlo study's vehicle uncertainty uses it).
      key: PRNG key of the disturbance draws; None means random draws from key 0
        (`jax.random.key(0)`), not the nominal draw that `simulate` flies with key=None.
        n: the number of runs.
      log: keep the time series (B, steps, ...) as well as the metrics.
      sensing: as in `simulate`; run i's sensing draw comes from the sensing key of its key
        (`split(key, n)[i]`), so that it is `simulate(key=split(key, n)[i])`'s.

    Returns:
      `Result` whose leaves have a leading axis n, its metrics `metrics.finalize`d as in
      `simulate` (a failed run's scores NaN).

    Raises:
      JaxquadError: as `simulate`; with batch_gains / batch_params, a per-run value whose
        leading axis is not n (or whose shape after it is not one run's), naming it.
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise JaxquadError(f"n must be a positive integer (got {n!r})")
    n = int(n)
    con0 = ctl.make(controller) if isinstance(controller, str) else controller
    if batch_gains:
        gains = _per_run_gains(con0, gains, n)
    if batch_params:
        params = _per_run_params(params, n)
    sc, con, gains, params = _resolve(scenario, con0, gains, params, wind, duration,
                                      batched_gains=batch_gains)
    cfg = RolloutConfig(sc, con, None, dt, control_dt, integrator, log, sensing=sensing)
    key = jax.random.key(0) if key is None else key
    draws = _with_sensing(cfg, sample_draws(sc.disturbance, key, n), key, n)
    with compiling(f"simulate {sc.name} x {n}", quiet=not progress):
        res = _run_batch(cfg, gains, params, draws, (0 if batch_gains else None,
                                                     0 if batch_params else None))
        if progress:
            jax.block_until_ready(res)
    return res._replace(metrics=metrics.finalize(res.metrics))
