"""Vehicle identification: fit `VehicleParams` fields to a recorded flight.

The flight's logged rotor commands drive the open-loop dynamics (`dynamics.substeps`, the
simulator's own equations), and the fit asks which vehicle makes them produce the logged
positions, velocities, attitudes and body rates.  An open-loop quadrotor is unstable, so the
log is cut into short windows (multiple shooting): each window starts from the logged state
and is flown for `window_s` seconds only.

The unknowns:

- the chosen fields, each as a log factor on the starting vehicle (value = start exp(theta)):
  positive by construction and compared in relative terms.  The inertia is scaled as
  S J S with S = diag(exp(theta / 2)), which keeps it symmetric positive definite;
- nuisance parameters: a constant wind (3,) NED m/s, added to the log's wind columns, and a
  constant body-rate bias (3,) rad/s of the logged rates;
- each window's initial state (position, velocity, attitude, rates), tied to its logged
  value by that signal's noise: the logged start is a measurement, not the truth.

The objective is a weighted least squares: every residual divided by its signal's noise
(`Noise`), plus a Gaussian prior of width `prior` on each log factor (and a broad one on the
nuisance parameters) that keeps directions the flight does not excite at the starting
vehicle.  An optax optimizer (L-BFGS by default) takes the first steps on all the unknowns
at once; a Gauss-Newton refinement (Levenberg-Marquardt damping, the windows' initial states
eliminated by their Schur complement) then converges it, re-estimates each signal's noise
from the residuals, and gives the curvature: the inverse of the reduced Gauss-Newton matrix
is the covariance of the estimates.

Use `identify` from Python, `jaxquad identify LOG --out DIR` from the shell (docs/identify.md).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from jaxquad.errors import JaxquadError
from jaxquad.math import so3
from jaxquad.model import dynamics
from jaxquad.model.params import VehicleParams

__all__ = ["FITTABLE", "DEFAULT_FIT", "SIGNALS", "Noise", "Settings", "Windows", "Fit",
           "windows", "identify", "parse_fit", "check_thrust_units", "recorded_flight"]

#: The fields that can be fitted, with the shape of their log factor.
FITTABLE = {"mass": (), "inertia": (3,), "arm": (), "thrust_coeff": (), "torque_coeff": (),
            "motor_tau": (), "rotor_inertia": (), "drag_area": ()}
DEFAULT_FIT = ("mass", "inertia", "drag_area", "thrust_coeff", "torque_coeff", "motor_tau")
SIGNALS = ("position", "velocity", "attitude", "rates")
_UNITS = {"position": "m", "velocity": "m/s", "attitude": "rad", "rates": "rad/s"}

# Where the starting vehicle has ideal motors, a fitted motor_tau starts here: the lag's term
# is left out of the model of a vehicle whose motor_tau is exactly zero (`Structure`).
MOTOR_TAU_START = 0.02  # s
# The nuisance parameters' prior widths: broad, they only fix what the flight leaves free.
_WIND_PRIOR = 5.0       # m/s
_BIAS_PRIOR = 0.1       # rad/s
# Largest physics step: a log's sample period is flown in substeps no longer than this.
MAX_PHYSICS_DT = 1e-3   # s
# The rotors' thrusts are not logged: the motor lag is run on the log's commands from each
# segment's start, where the thrust is taken to be the command.  Windows start this long after
# a segment's start, where that first guess has decayed by exp(-MOTOR_SETTLE_S / tau)
# (e^-8 for tau = 30 ms).
MOTOR_SETTLE_S = 0.25   # s


class Noise(NamedTuple):
    """One standard deviation of each logged signal's error (the residuals' weights)."""

    position: float = 1e-3   # m
    velocity: float = 1e-2   # m/s
    attitude: float = 3.5e-3  # rad
    rates: float = 1e-2      # rad/s


@dataclasses.dataclass(frozen=True)
class Settings:
    """How to fit.

    Attributes:
      fit: the `FITTABLE` fields to fit (the others stay at the starting vehicle's values).
      window_s: length of each multiple-shooting window, s.
      iterations: steps of the optax optimizer (0: the Gauss-Newton refinement alone).
      optimizer: "lbfgs" (`optax.lbfgs` with a backtracking line search), or any other
        optax optimizer by name, built as `optax.<name>(learning_rate)`; it steps in units
        of each unknown's prior width (the windows' states: of their noise).
      learning_rate: that optimizer's learning rate (not used by "lbfgs").
      refine: at most this many Gauss-Newton iterations after it.
      prior: one standard deviation of each fitted log factor around the starting vehicle
        (log(2): a factor of 2).
      noise: the signals' noise, the residuals' first weights (then re-estimated).
      poorly_determined: a field whose relative standard error exceeds this is reported as
        poorly determined by the flight.
    """

    fit: tuple[str, ...] = DEFAULT_FIT
    window_s: float = 0.5
    iterations: int = 10
    learning_rate: float = 0.05
    optimizer: str = "lbfgs"
    refine: int = 20
    prior: float = math.log(2.0)
    noise: Noise = Noise()
    poorly_determined: float = 0.05

    def __post_init__(self) -> None:
        object.__setattr__(self, "fit", parse_fit(self.fit))
        for name in ("window_s", "learning_rate", "prior", "poorly_determined"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise JaxquadError(f"identify: {name} must be a finite number > 0 (got {v!r})")
        for name in ("iterations", "refine"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise JaxquadError(f"identify: {name} must be an integer >= 0 (got {v!r})")
        if not callable(getattr(optax, self.optimizer, None)):
            raise JaxquadError(f"identify: optax has no optimizer {self.optimizer!r}")
        if any(not (math.isfinite(s) and s > 0) for s in self.noise):
            raise JaxquadError(f"identify: every noise must be finite and > 0 (got "
                               f"{dict(self.noise._asdict())})")


def parse_fit(fit: Any) -> tuple[str, ...]:
    """The fields to fit, from a tuple of names or a comma-separated string (checked)."""
    names = [s.strip() for s in fit.split(",")] if isinstance(fit, str) else list(fit)
    bad = [n for n in names if n not in FITTABLE]
    if bad or not names:
        raise JaxquadError(f"--fit: unknown field(s) {', '.join(map(repr, bad)) or '(none)'}; "
                           f"choose from {', '.join(FITTABLE)}")
    if len(set(names)) != len(names):
        raise JaxquadError(f"--fit names a field twice: {','.join(names)}")
    return tuple(names)


class Windows(NamedTuple):
    """The multiple-shooting windows of a log (W windows of L samples).

    Attributes:
      start: (W,) index of each window's first sample in the log.
      p0, v0: (W, 3) logged position (NED, m) and velocity (m/s) at the window's start.
      R0: (W, 3, 3) logged attitude there, body FRD -> NED.
      W0: (W, 3) logged body rates there, rad/s.
      f: (W, L, 4) the commanded rotor thrusts, N, each held over one sample period.
      wind: (W, L, 3) the log's wind (zero without wind columns), NED m/s.
      p, v, R, Omega: the logged signals at the window's samples 1..L.
    """

    start: Any
    p0: Any
    v0: Any
    R0: Any
    W0: Any
    f: Any
    wind: Any
    p: Any
    v: Any
    R: Any
    Omega: Any


def windows(log: Any, window_s: float, settle_s: float = 0.0) -> tuple[Windows, int]:
    """Cut a `flightlog.FlightLog` into windows of round(window_s / dt) samples.

    A window never spans two segments; each segment's first round(settle_s / dt) samples and
    its rest shorter than a window are left out.

    Returns:
      (`Windows` as float64 numpy arrays, the number of samples left out).

    Raises:
      JaxquadError: no segment holds one window.
    """
    L = max(1, int(round(window_s / log.dt)))
    skip = int(round(settle_s / log.dt))
    starts, left = [], 0
    for s in np.unique(log.segment):
        rows = np.flatnonzero(log.segment == s)[skip:]
        n = max(0, (len(rows) - 1) // L)  # a window of L periods uses L + 1 samples
        starts += [rows[0] + i * L for i in range(n)]
        left += skip + len(rows) - n * L - (1 if n else 0)
    if not starts:
        raise JaxquadError(f"identify: no segment of the log is {(L + skip) * log.dt:g} s "
                           f"long (one window, after the motors' settling); give a shorter "
                           f"--window")
    st = np.asarray(starts)
    idx = st[:, None] + np.arange(1, L + 1)[None, :]
    cmd = st[:, None] + np.arange(L)[None, :]
    wind = np.zeros((len(log.t), 3)) if log.wind is None else np.asarray(log.wind)
    f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    return Windows(st, f64(log.p[st]), f64(log.v[st]), f64(log.R[st]), f64(log.Omega[st]),
                   f64(log.f[cmd]), f64(wind[cmd]), f64(log.p[idx]), f64(log.v[idx]),
                   f64(log.R[idx]), f64(log.Omega[idx])), left


# --- the model of a window -----------------------------------------------------------------


def start_vehicle(start: VehicleParams, fit: tuple[str, ...]) -> VehicleParams:
    """The vehicle the factors scale: `start` in float64, with motor_tau = `MOTOR_TAU_START`
    where it is fitted and the start has ideal motors."""
    v = start.astype(jnp.float64)
    if "motor_tau" in fit and float(v.motor_tau) == 0.0:
        v = v.replace(motor_tau=jnp.asarray(MOTOR_TAU_START, jnp.float64))
    return v


def vehicle(base: VehicleParams, theta: dict) -> VehicleParams:
    """`base` scaled by exp(theta) field by field (inertia: S J S, S = diag(exp(theta / 2)))."""
    factors = {}
    for name, th in theta.items():
        if name == "inertia":
            s = jnp.exp(0.5 * th)
            factors[name] = s[:, None] * s[None, :]
        else:
            factors[name] = jnp.exp(th)
    return base.scaled(**factors)


def _zeros(fit: tuple[str, ...]) -> dict:
    """The unknowns at the starting vehicle: log factors 0, no wind, no bias."""
    theta = {n: jnp.zeros(FITTABLE[n], jnp.float64) for n in fit}
    return {"theta": theta, "wind": jnp.zeros(3, jnp.float64),
            "gyro_bias": jnp.zeros(3, jnp.float64)}


def _rotor_states(params: VehicleParams, f: Any, first: Any, dt: float) -> Any:
    """The rotors' thrusts (N, 4) at every sample: the motor lag (`dynamics.motor_response`)
    run over the whole log on its commands, from the command itself at each segment's first
    sample (`first`, (N,) bool)."""
    def body(r, inp):
        fk, new = inp
        r = jnp.where(new, fk, r)
        end, _ = dynamics.motor_response(params, r, fk, dt)
        return end, r

    _, rotors = jax.lax.scan(body, f[0], (f, first))
    return rotors


def _fly(params: VehicleParams, u: dict, win: Windows, dx, rotor0, dt: float, n_sub: int):
    """One window flown open loop on its commands from its (corrected) logged start.

    dx (12,): the window's initial-state correction (position, velocity, attitude as a body
    rotation vector, rates); rotor0 (4,): the rotors' thrusts at its start; u: the unknowns
    (`_zeros`' layout), of which the wind and the gyro bias are used here.

    Returns:
      `dynamics.State` with (L, ...) leaves: the model's state at samples 1..L, its rates as
      the gyro would read them (bias added).
    """
    bias = u["gyro_bias"]
    s0 = dynamics.State(win.p0 + dx[0:3], win.v0 + dx[3:6], win.R0 @ so3.exp(dx[6:9]),
                        win.W0 - bias + dx[9:12], rotor0)
    zero = jnp.zeros(3, jnp.float64)

    def body(s, inp):
        fk, wk = inp
        exo = dynamics.Exogenous(wk + u["wind"], zero, zero)
        s = dynamics.substeps(params, s, fk, lambda t, p: exo, 0.0, dt / n_sub, n_sub)
        return s, s

    _, traj = jax.lax.scan(body, s0, (win.f, win.wind))
    return traj._replace(Omega=traj.Omega + bias)


def _window(base, z_unravel, z, win: Windows, dx, rotor0, sigma, dt, n_sub):
    """One window's weighted residuals, (L + 1) x 12: the first row its initial state's (the
    logged initial state as a measurement), then (model - log) / noise per sample; and the
    `dynamics.State` the model flew there (`_fly`)."""
    u = z_unravel(z)
    traj = _fly(vehicle(base, u["theta"]), u, win, dx, rotor0, dt, n_sub)
    att = jax.vmap(lambda Rm, R: so3.skew_vee(Rm.T @ R))(win.R, traj.R)
    rows = jnp.concatenate([(traj.p - win.p) / sigma[0], (traj.v - win.v) / sigma[1],
                            att / sigma[2], (traj.Omega - win.Omega) / sigma[3]], axis=1)
    first = dx / jnp.repeat(sigma, 3)
    return jnp.concatenate([first[None, :], rows], axis=0), traj


def _residuals(base, z_unravel, z, win: Windows, dx, rotor0, sigma, dt, n_sub):
    """One window's weighted residuals (`_window`)."""
    return _window(base, z_unravel, z, win, dx, rotor0, sigma, dt, n_sub)[0]


class _Problem(NamedTuple):
    """Everything the objective needs, fixed for one fit (closed over by the jitted parts)."""

    base: VehicleParams
    unravel: Callable
    prior_scale: Any  # (P,) prior standard deviation of each unknown
    first: Any        # (N,) bool: a segment's first sample
    f_all: Any        # (N, 4) the log's commands
    dt: float
    n_sub: int


def _rotor0(pb: _Problem, z, win: Windows):
    params = vehicle(pb.base, pb.unravel(z)["theta"])
    return _rotor_states(params, pb.f_all, pb.first, pb.dt)[win.start]


def _fitted(pb: _Problem, z, win: Windows, dx, sigma):
    """Every window's weighted residuals (W, L + 1, 12) and the model's p, v, R, Omega there
    ((W, L, ...) each)."""
    r0 = _rotor0(pb, z, win)
    res, traj = jax.vmap(lambda w, d, r: _window(pb.base, pb.unravel, z, w, d, r, sigma, pb.dt,
                                                 pb.n_sub))(win, dx, r0)
    return res, (traj.p, traj.v, traj.R, traj.Omega)


def _all_residuals(pb: _Problem, z, win: Windows, dx, sigma):
    """Every window's weighted residuals (W, L + 1, 12) (`_fitted`)."""
    return _fitted(pb, z, win, dx, sigma)[0]


def _objective(r, z, prior_scale, xp: Any = jnp):
    """0.5 (sum of the squared weighted residuals r + the prior's on the unknowns z); xp is
    jnp or np (the refinement evaluates it from a residuals program's output)."""
    return 0.5 * (xp.sum(r * r) + xp.sum((z / prior_scale) ** 2))


def _cost(pb: _Problem, z, win: Windows, dx, sigma):
    """The objective at (z, dx)."""
    return _objective(_all_residuals(pb, z, win, dx, sigma), z, pb.prior_scale)


def _normal_equations(pb: _Problem, z, win: Windows, dx, sigma):
    """The Gauss-Newton system of the unknowns z and each window's dx (12,)."""
    r0 = jax.lax.stop_gradient(_rotor0(pb, z, win))

    def one(w, d, r):
        fn = lambda zz, dd, rr: _residuals(pb.base, pb.unravel, zz, w, dd, rr, sigma,  # noqa
                                           pb.dt, pb.n_sub).reshape(-1)
        res = fn(z, d, r)
        Jz, Jx, Jr = jax.jacfwd(fn, argnums=(0, 1, 2))(z, d, r)
        return res, Jz, Jx, Jr

    res, Jz, Jx, Jr = jax.vmap(one)(win, dx, r0)
    # the rotors' start depends on z through the motor lag over the log
    dr = jax.jacfwd(lambda zz: _rotor0(pb, zz, win))(z)  # (W, 4, P)
    Jz = Jz + jnp.einsum("wmr,wrp->wmp", Jr, dr)
    prec = 1.0 / pb.prior_scale ** 2
    Hzz = jnp.einsum("wmi,wmj->ij", Jz, Jz) + jnp.diag(prec)
    Hxz = jnp.einsum("wmi,wmj->wij", Jx, Jz)
    Hxx = jnp.einsum("wmi,wmj->wij", Jx, Jx)
    gz = jnp.einsum("wmi,wm->i", Jz, res) + prec * z
    gx = jnp.einsum("wmi,wm->wi", Jx, res)
    return Hzz, Hxz, Hxx, gz, gx


def _system(pb: _Problem, z, win: Windows, dx, sigma):
    """The reduced Gauss-Newton system: the windows' initial states eliminated by their Schur
    complement.  Returns (S, rhs, Hxx^-1, Hxz, gx): S dz = -rhs, then
    dx = -Hxx^-1 (gx + Hxz dz) window by window."""
    Hzz, Hxz, Hxx, gz, gx = _normal_equations(pb, z, win, dx, sigma)
    Hxx_inv = jnp.linalg.inv(Hxx)
    S = Hzz - jnp.einsum("wip,wij,wjq->pq", Hxz, Hxx_inv, Hxz)
    rhs = gz - jnp.einsum("wip,wij,wj->p", Hxz, Hxx_inv, gx)
    return 0.5 * (S + S.T), rhs, Hxx_inv, Hxz, gx


class Fit(NamedTuple):
    """The result of `identify`.

    Attributes:
      params: the fitted `VehicleParams` (float64).
      estimates: {field: value}; the inertia as its diagonal (3,), kg m^2.
      standard_errors: {field: one standard deviation} from the curvature, same units.
      wind, wind_se: the constant wind (3,) NED m/s and its standard errors.
      gyro_bias, gyro_bias_se: the body-rate bias (3,) rad/s and its standard errors.
      correlation: {(field_a, field_b): correlation} of the fitted fields' log factors.
      poorly_determined: {field: why}.
      residuals: {signal: RMS per axis (3,)} after the fit, in its unit (`SIGNALS`).
      noise: the re-estimated `Noise`.
      history: [(iteration, cost)] of the optimizer and the refinement.
      windows: the number of windows; window_s: their length, s; left_out: samples not fitted;
        window_starts: (W,) each window's first sample in the log.
      prediction: the fitted model's signals over every window (`Windows`-like arrays, for
        the figure): p, v, R, Omega (W, L, ...).
    """

    params: VehicleParams
    estimates: dict
    standard_errors: dict
    wind: Any
    wind_se: Any
    gyro_bias: Any
    gyro_bias_se: Any
    correlation: dict
    poorly_determined: dict
    residuals: dict
    noise: Noise
    history: list
    windows: int
    window_s: float
    left_out: int
    window_starts: Any
    prediction: Any


def _value(params: VehicleParams, name: str) -> np.ndarray:
    v = np.asarray(getattr(params, name), dtype=np.float64)
    return np.diag(v).copy() if name == "inertia" else v


def _why(name: str, k: slice, cov, prior_var, corr_names, corr, threshold) -> str | None:
    """Why a field is poorly determined by the flight, or None when it is not."""
    var = np.diag(cov)[k]
    rel = float(np.sqrt(np.max(var)))  # a log factor's SE is the relative SE
    if rel <= threshold:
        return None
    if np.max(var) > 0.25 * prior_var:
        return (f"the flight barely excites it: its standard error ({rel * 100:.0f} %) is "
                f"over half the prior's ({math.sqrt(prior_var) * 100:.0f} %), so the start "
                "value holds it")
    partners = [(abs(c), other) for (a, other), c in zip(corr_names, corr)
                if a == name and other != name]
    if partners:
        c, other = max(partners)
        if c > 0.9:
            return (f"correlated with {other} (|rho| = {c:.2f}): the flight determines their "
                    f"combination, not each one ({rel * 100:.1f} % standard error)")
    return f"determined only to {rel * 100:.1f} % (one standard error)"


def identify(log: Any, start: VehicleParams, settings: Settings = Settings(), *,
             progress: bool | Callable[[int, float], None] | None = None,
             state: Any = None, checkpoint: Callable[[int, Any], None] | None = None,
             checkpoint_every: int = 25) -> Fit:
    """Fit `settings.fit` of a vehicle to a flight log.

    Runs in float64 (inside `jax.enable_x64`), whatever the session's default.

    Args:
      log: a `jaxquad.io.flightlog.FlightLog` (NED, FRD, commanded thrusts in N).
      start: the starting vehicle: the fit's first guess, the prior's centre and the values of
        every field not fitted.
      settings: `Settings`.
      progress: True for a progress bar over the optimizer's steps, or a function called as
        progress(iteration, cost) after each step; None or False: quiet.
      state: (iteration, x, optimizer state's leaves, history) to continue from, as
        `checkpoint` was given them, or None.
      checkpoint: called as checkpoint(iteration, state) every `checkpoint_every` optimizer
        steps, with numpy arrays: continuing from that state gives the uninterrupted fit.

    Returns:
      `Fit`.

    Raises:
      JaxquadError: a log that cannot be fitted (no window, thrusts that cannot be N), or a
        fit that does not stay finite.
    """
    bar = None
    if progress is True:  # a text (or notebook) bar over the optimizer's steps
        from jaxquad.io.progress import progress_bar

        bar = progress_bar(total=settings.iterations, initial=0 if state is None else
                           int(state[0]), desc="identify", unit="it", dynamic_ncols=True)

        def progress(it: int, cost: float) -> None:
            bar.set_postfix(cost=f"{cost:.4g}")
            bar.update(1)
    elif progress is False:
        progress = None
    try:
        with jax.enable_x64(True):
            return _identify(log, start, settings, progress, state, checkpoint,
                             checkpoint_every)
    finally:
        if bar is not None:
            bar.close()


def check_thrust_units(log: Any, start: VehicleParams) -> None:
    """Refuse commanded thrusts that cannot be newtons for this vehicle.

    Over a flight that stays aloft the summed thrust averages about the weight: a mean that is
    not within a factor 3 of m g is a thrust in other units (mass-normalised, a fraction of
    full thrust, grams) or a log of another vehicle.
    """
    total = np.sum(np.asarray(log.f, dtype=np.float64), axis=1)
    mean, weight = float(np.mean(total)), float(start.mass * start.gravity)
    if not weight / 3 <= mean <= 3 * weight:
        row = int(np.argmax(np.abs(total - weight)))
        raise JaxquadError(
            f"flight log: columns f1..f4 sum to {mean:.4g} N on average (row {row + 2}: "
            f"{total[row]:.4g} N), but the vehicle weighs {weight:.4g} N: thrusts in N are "
            "needed (not mass-normalised, not a fraction of full thrust), or --vehicle names "
            "another vehicle")


class _Data(NamedTuple):
    """The arrays of one fit (arguments of its compiled programs, so that a log of the same
    shape reuses them): the starting vehicle, the prior's widths (P,), each sample's
    segment-start flag (N,) and the log's commands (N, 4)."""

    base: VehicleParams
    scale: Any
    first: Any
    f_all: Any


_STATIC = ("fit", "dt", "n_sub")


def _problem(data: _Data, fit: tuple[str, ...], dt: float, n_sub: int) -> _Problem:
    return _Problem(data.base, ravel_pytree(_zeros(fit))[1], data.scale, data.first,
                    data.f_all, dt, n_sub)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _residuals_program(data, win, z, dx, sigma, *, fit, dt, n_sub):
    # the model's states too: the refinement's costs and the fit's prediction, one program
    return _fitted(_problem(data, fit, dt, n_sub), z, win, dx, sigma)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _system_program(data, win, z, dx, sigma, *, fit, dt, n_sub):
    return _system(_problem(data, fit, dt, n_sub), z, win, dx, sigma)


def _split(x, x_scale, W: int):
    """The optimizer's scaled vector x as (z, dx (W, 12))."""
    n_z = x.shape[0] - 12 * W
    return x[:n_z] * x_scale[:n_z], (x[n_z:] * x_scale[n_z:]).reshape(W, 12)


@functools.partial(jax.jit, static_argnames=_STATIC + ("optimizer", "learning_rate"))
def _optimizer_step(data, win, sigma, x_scale, x, opt_state, *, fit, dt, n_sub, optimizer,
                    learning_rate):
    """One optax step on x: the unknowns and the windows' initial states together, in units
    of their prior widths and noises (`x_scale`), so that a step means the same in every
    direction; the objective per residual."""
    pb = _problem(data, fit, dt, n_sub)
    W = win.p0.shape[0]
    n_res = W * (win.p.shape[1] + 1) * 12

    def objective(x):
        z, dx = _split(x, x_scale, W)
        return _cost(pb, z, win, dx, sigma) / n_res

    opt = _optimizer(optimizer, learning_rate)
    # One reverse-mode program per step; the line search evaluates values only (its own
    # gradients would compile the reverse program a second time, inside its loop).
    c, g = jax.value_and_grad(objective)(x)
    upd, opt_state = opt.update(g, opt_state, x, value=c, grad=g, value_fn=objective)
    return optax.apply_updates(x, upd), opt_state, c


def _identify(log, start, settings: Settings, progress, state, checkpoint, every) -> Fit:
    check_thrust_units(log, start)
    settle = MOTOR_SETTLE_S if ("motor_tau" in settings.fit or float(start.motor_tau) > 0) \
        else 0.0
    win_np, left = windows(log, settings.window_s, settle)
    win = jax.tree_util.tree_map(jnp.asarray, win_np)
    base = start_vehicle(start, settings.fit)
    z0, unravel = ravel_pytree(_zeros(settings.fit))
    scale = ravel_pytree({"theta": {n: jnp.full(FITTABLE[n], settings.prior) for n in
                                    settings.fit},
                          "wind": jnp.full(3, _WIND_PRIOR),
                          "gyro_bias": jnp.full(3, _BIAS_PRIOR)})[0]
    scale_np = np.asarray(scale)
    n_sub = max(1, int(math.ceil(log.dt / MAX_PHYSICS_DT - 1e-9)))
    seg = np.asarray(log.segment)
    first = np.concatenate([[True], seg[1:] != seg[:-1]])
    data = _Data(base, scale, jnp.asarray(first),
                 jnp.asarray(np.asarray(log.f, dtype=np.float64)))
    static = {"fit": settings.fit, "dt": float(log.dt), "n_sub": n_sub}
    pb = _problem(data, **static)
    sigma = jnp.asarray(tuple(settings.noise), jnp.float64)
    W = win.p0.shape[0]
    n_res = W * (win.p.shape[1] + 1) * 12

    # 1. the optax optimizer
    x_scale = jnp.concatenate([scale, jnp.tile(jnp.repeat(sigma, 3), W)])
    opt = _optimizer(settings.optimizer, settings.learning_rate)
    x0 = jnp.zeros(z0.shape[0] + 12 * W, jnp.float64)
    # strongly typed like the state a step returns (optax's line search starts a weak int),
    # so that the first step's program serves every later one
    opt_state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=a.dtype), opt.init(x0))
    it, x, history = 0, x0, []
    if state is not None:  # a checkpoint's (iteration, x, optimizer state's leaves, history)
        leaves, treedef = jax.tree_util.tree_flatten(opt_state)
        it, x, saved, history = state
        history = [(int(i), float(c)) for i, c in history]
        x = jnp.asarray(x, jnp.float64)
        if x.shape != x0.shape or len(saved) != len(leaves):
            raise JaxquadError("identify: the checkpoint is of another log or other settings "
                               "(its unknowns do not match); run without --resume")
        opt_state = jax.tree_util.tree_unflatten(
            treedef, [jnp.asarray(a, dtype=b.dtype) for a, b in zip(saved, leaves)])
        it = int(it)
    while it < settings.iterations:
        x_new, opt_state_new, c = _optimizer_step(
            data, win, sigma, x_scale, x, opt_state, optimizer=settings.optimizer,
            learning_rate=settings.learning_rate, **static)
        if not bool(jnp.all(jnp.isfinite(x_new))):
            raise JaxquadError(f"identify: the optimizer left the finite values at iteration "
                               f"{it + 1}; try a smaller learning rate or a shorter --window")
        x, opt_state, it = x_new, opt_state_new, it + 1
        history.append((it, float(c)))
        if progress is not None:
            progress(it, float(c))
        if checkpoint is not None and it % every == 0 and it < settings.iterations:
            checkpoint(it, (it, np.asarray(x),
                            [np.asarray(a) for a in jax.tree_util.tree_leaves(opt_state)],
                            list(history)))
    z, dx0 = _split(x, x_scale, W)

    # 2. Gauss-Newton with the windows' initial states; the noise re-estimated once converged
    def system(z, dx, s):
        return _system_program(data, win, z, dx, s, **static)

    def resid(z, dx, s):
        return _residuals_program(data, win, z, dx, s, **static)[0]

    def cost(z, dx, s):  # `_cost` from the residuals' program (one compile less)
        return float(_objective(np.asarray(resid(z, dx, s)), np.asarray(z), scale_np, np))

    def refine(z, dx, s, n):
        lam, c = 1e-3, float(cost(z, dx, s))
        for _ in range(n):
            S, rhs, Hxx_inv, Hxz, gx = system(z, dx, s)
            improved = done = False
            while lam < 1e8:  # Levenberg-Marquardt: damp until the step lowers the cost
                dz = -jnp.linalg.solve(S + lam * jnp.diag(jnp.diag(S)), rhs)
                ddx = -jnp.einsum("wij,wj->wi", Hxx_inv, gx + jnp.einsum("wip,p->wi", Hxz, dz))
                c_new = float(cost(z + dz, dx + ddx, s))
                if math.isfinite(c_new) and c_new < c:
                    z, dx, improved = z + dz, dx + ddx, True
                    done = c - c_new < 1e-10 * c
                    c, lam = c_new, max(lam / 10, 1e-9)
                    break
                lam *= 10
            history.append((len(history) + 1, c / n_res))
            if not improved or done:
                break
        return z, dx

    z, dx = refine(z, dx0, sigma, settings.refine)
    r = np.asarray(resid(z, dx, sigma)) * np.repeat(np.asarray(sigma), 3)
    sigma = jnp.asarray([math.sqrt(float(np.mean(r[:, :, 3 * i:3 * i + 3] ** 2)))
                         for i in range(4)], jnp.float64)
    z, dx = refine(z, dx, sigma, settings.refine)

    # 3. the curvature: covariance of the unknowns, the windows' states eliminated
    S = system(z, dx, sigma)[0]
    cov = np.linalg.inv(np.asarray(S))
    if not np.all(np.isfinite(cov)) or not np.all(np.isfinite(np.asarray(z))):
        raise JaxquadError("identify: the fit did not stay finite; try a shorter --window")
    res, pred = jax.tree_util.tree_map(np.asarray,
                                       _residuals_program(data, win, z, dx, sigma, **static))
    return _result(pb, settings, z, dx, sigma, cov, left, history, res, pred, win_np.start)


def _optimizer(name: str, learning_rate: float) -> Any:
    """The optax optimizer: L-BFGS with a backtracking line search (no learning rate), or
    any other by name with `learning_rate`, wrapped so that both take the same update
    arguments."""
    if name == "lbfgs":
        return optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=20))
    return optax.with_extra_args_support(getattr(optax, name)(learning_rate))


def _result(pb, settings, z, dx, sigma, cov, left, history, res, pred, starts) -> Fit:
    u = pb.unravel(z)
    # numpy float64 leaves: the fit's values outside the float64 context too
    params = jax.tree_util.tree_map(np.asarray, vehicle(pb.base, u["theta"]))
    # positions of each unknown in z
    layout = pb.unravel(jnp.arange(z.shape[0], dtype=jnp.float64))
    estimates, ses, why = {}, {}, {}
    corr_names, corr = [], []
    sd = np.sqrt(np.diag(cov))
    C = cov / np.outer(sd, sd)
    index = {n: np.asarray(layout["theta"][n], dtype=int).reshape(-1) for n in settings.fit}
    for a in settings.fit:
        for b in settings.fit:
            corr_names.append((a, b))
            ia, ib = index[a], index[b]
            block = C[np.ix_(ia, ib)]
            if a == b:
                off = block[~np.eye(len(ia), dtype=bool)]
                corr.append(float(np.max(np.abs(off))) if off.size else 1.0)
            else:
                corr.append(float(block.flat[np.argmax(np.abs(block))]))
    for n in settings.fit:
        val = _value(params, n)
        k = index[n]
        estimates[n] = val
        ses[n] = val * np.sqrt(np.diag(cov)[k]).reshape(val.shape)  # delta method on exp
        w = _why(n, k, cov, settings.prior ** 2,
                 [c for c in corr_names if c[0] != c[1]],
                 [c for c, nm in zip(corr, corr_names) if nm[0] != nm[1]],
                 settings.poorly_determined)
        if w is not None:
            why[n] = w
    iw = np.asarray(layout["wind"], dtype=int)
    ib = np.asarray(layout["gyro_bias"], dtype=int)
    r = res[:, 1:, :] * np.repeat(np.asarray(sigma), 3)
    residuals = {s: np.sqrt(np.mean(r[:, :, 3 * i:3 * i + 3] ** 2, axis=(0, 1)))
                 for i, s in enumerate(SIGNALS)}
    return Fit(params, estimates, ses, np.asarray(u["wind"]), sd[iw],
               np.asarray(u["gyro_bias"]), sd[ib],
               {(a, b): c for (a, b), c in zip(corr_names, corr) if a < b},
               why, residuals, Noise(*map(float, sigma)), history, int(len(starts)),
               float(settings.window_s), int(left), np.asarray(starts), pred)


# --- a flight to identify from, for checks and examples ---------------------------------------

# Waypoints of the exciting flight's second half (NED, m): climbs, descents and turns in x-y,
# legs of `_LEG_S` held at a fixed heading (a tangent heading's turns at the waypoints would
# saturate a heavy vehicle's rotors).
_WAYPOINTS = ((0.0, 0.0, -1.5), (1.5, 0.5, -2.0), (-1.0, 1.0, -1.2), (0.5, -1.0, -1.8),
              (-1.2, -0.6, -1.4), (1.0, 1.2, -1.6))
_LEG_S = 2.5


def recorded_flight(params: VehicleParams, duration: float = 60.0, *, hover: bool = False,
                    noise: Noise = Noise(), seed: int = 0):
    """A simulated flight log of a vehicle, as a motion-capture system would record it.

    The super-twisting controller with the vehicle's default gains flies, for half of
    `duration` each, the lemniscate (tangent heading) and then straight legs between
    waypoints (fixed heading, `_LEG_S` per leg), with 1 s unrecorded between them (two
    segments); with `hover` it holds a hover at 1.5 m instead, twice.  No wind.  The log
    holds the true thrusts flown (after clipping) and the true states plus Gaussian noise of
    the standard deviations `noise` (the attitude as a random body rotation of that angle
    per axis).

    Args:
      params: the vehicle flown (its values are what identification should recover).
      duration: seconds recorded, split in two equal segments.
      hover: fly two hovers (a flight that excites no rotation) instead.
      noise: the sensing noise added.
      seed: the noise draw.

    Returns:
      A `jaxquad.io.flightlog.FlightLog`, sampled at the control rate (5 ms).
    """
    from jaxquad.control import controllers as ctl
    from jaxquad.control import trajectories as tr
    from jaxquad.io.flightlog import from_simulation_log
    from jaxquad.simulation import scenarios as scn
    from jaxquad.simulation.rollout import simulate

    half = duration / 2
    if hover:
        sc = scn.get("hover-fan", wind="none", duration=half)
        flights = [(sc, ctl.make("st")), (sc, ctl.make("st"))]
    else:
        n = max(2, int(half / _LEG_S))
        pts = tuple(_WAYPOINTS[i % len(_WAYPOINTS)] for i in range(n)) + (_WAYPOINTS[0],)
        legs = tr.Waypoints(points=pts, times=tuple(i * half / n for i in range(n + 1)),
                            yaw=0.0)
        lem = scn.get("lemniscate", duration=half)
        flights = [(lem, ctl.make("st")),
                   (scn.Scenario("waypoints", legs, lem.disturbance, half, min(1.0, half / 2)),
                    ctl.make("st", heading="fixed"))]
    rng = np.random.default_rng(seed)
    parts = []
    for i, (sc, con) in enumerate(flights):
        res = simulate(sc, con, ctl.vehicle_gains(con, params), params, log=True)
        if bool(res.metrics.failed):
            raise JaxquadError(f"recorded_flight: the vehicle was lost on {sc.name} at "
                               f"{float(res.metrics.fail_time):.2f} s")
        lg = jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.float64), res.log)
        n = len(lg.t)
        turn = np.asarray(jax.vmap(so3.exp)(jnp.asarray(rng.normal(0, noise.attitude, (n, 3)))),
                          dtype=np.float64)
        parts.append({"t": lg.t + i * (half + 1.0),
                      "p": lg.p + rng.normal(0, noise.position, (n, 3)),
                      "v": lg.v + rng.normal(0, noise.velocity, (n, 3)),
                      "R": lg.R @ turn,
                      "Omega": lg.Omega + rng.normal(0, noise.rates, (n, 3)),
                      "rotor": lg.rotor})
    return from_simulation_log({k: np.concatenate([p[k] for p in parts]) for k in parts[0]})
