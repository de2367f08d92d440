"""Ziegler-Nichols tuning of the PD baseline, by closed-loop simulation (paper §3.4).

The ultimate-gain experiment needs a loop that a P controller can bring to sustained
oscillation.  A P controller on an angle or a position of a quadrotor cannot: those plants are
double integrators (plus lag), unstable for every gain, so no ultimate gain exists.  The rate
loops (body rate, translational velocity) are integrators plus lag and do have one.  We therefore
run the ZN experiment on each rate loop and use the ZN *PI* rule there, K = 0.45 Ku, Ti = Tu/1.2,
which is exactly a PD on the angle / position (the integral of the rate error is the angle /
position error): kd = 0.45 Ku, kp = kd * 1.2 / Tu.  The attitude loop is tuned first (roll
axis, the same gains on all three), then the velocity loop with that attitude PD closed.

`tune()` returns the gains and the numbers it found (Ku, Tu per loop).  Measured for the
AR.Drone 2.0 preset at 1 kHz / 200 Hz with ideal motors: Ku_rate = 400 1/s (= 2 / control_dt,
the sampled loop's own limit), Tu_rate = 0.01 s, Ku_vel = 124 1/s, Tu_vel = 1.38 s, giving
kp_a = 21600, kd_a = 180, kp_n = 48.7, kd_n = 56 -- a PD that fails in closed loop.  With a
20 ms motor lag the numbers change (Ku_rate 417, Tu_rate 0.045 s) but the PD still fails.  So
`controllers.PDGains` keeps hand-set defaults; this is an open problem, not a solved one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics, so3
from .guidance import guidance_frame, limits, saturate_un
from .params import VehicleParams, ardrone2

__all__ = ["ZNResult", "tune", "oscillation_growth"]


class ZNResult(NamedTuple):
    """Ultimate gains and periods found, and the PD gains they give."""

    Ku_rate: float    # 1/s (body-rate loop, angular acceleration per rad/s of rate error)
    Tu_rate: float    # s
    Ku_vel: float     # 1/s (velocity loop, m/s^2 per m/s)
    Tu_vel: float     # s
    kp_a: float
    kd_a: float
    kp_n: float
    kd_n: float


def _rate_loop(params, K, dt, control_dt, n_control):
    """Roll-rate P loop from a 0.2 rad/s step: returns the roll-rate error series."""
    nsub = int(round(control_dt / dt))
    x0 = dynamics.hover_state(params)
    ref = 0.002  # small: rotor clipping must not bound a growing oscillation

    def body(x, _):
        e = ref - x.Omega[0]
        u_a = jnp.stack([K * e, -K * x.Omega[1], -K * x.Omega[2]])
        tau = so3.cross(x.Omega, so3.matvec(params.inertia, x.Omega)) + so3.matvec(
            params.inertia, u_a)
        f, _ = dynamics.saturate(params, dynamics.allocate(params, params.weight, tau))
        for i in range(nsub):
            x = dynamics.step(params, x, f, None, dt, "rk4", renormalize=(i == nsub - 1))
        return x, e

    return jax.lax.scan(body, x0, None, length=n_control)[1]


def _vel_loop(params, K, kp_a, kd_a, dt, control_dt, n_control):
    """North-velocity P loop (attitude PD closed) from a 0.3 m/s step: velocity error series."""
    nsub = int(round(control_dt / dt))
    x0 = dynamics.hover_state(params)
    g = params.gravity
    lim = limits(params)
    ref = jnp.array([0.005, 0.0, 0.0])  # small: no saturation
    e1 = jnp.array([1.0, 0.0, 0.0])

    def body(x, _):
        ev = ref - x.v
        u_n, _ = saturate_un(K * ev, g, lim)
        R_d = guidance_frame(u_n, g, e1)
        e_R = -so3.skew_vee(so3.matTmul(x.R, R_d))
        u_a = -kp_a * e_R - kd_a * x.Omega
        tau = so3.cross(x.Omega, so3.matvec(params.inertia, x.Omega)) + so3.matvec(
            params.inertia, u_a)
        Re3 = x.R[:, 2]
        T = params.mass * jnp.maximum(so3.dot(g * jnp.array([0.0, 0.0, 1.0]) - u_n, Re3), 0.0)
        f, _ = dynamics.saturate(params, dynamics.allocate(params, T, tau))
        for i in range(nsub):
            x = dynamics.step(params, x, f, None, dt, "rk4", renormalize=(i == nsub - 1))
        return x, ev[0]

    return jax.lax.scan(body, x0, None, length=n_control)[1]


def oscillation_growth(err: np.ndarray) -> float:
    """Largest error in the second half of a step response over the initial error
    (> 1: the oscillation grew, < 1: it decayed).  Measured against the initial step rather
    than between late windows because a growing oscillation soon saturates the rotors, which
    would then look sustained."""
    n = len(err)
    return float(np.abs(err[n // 2:]).max() / max(abs(float(err[0])), 1e-12))


def _period(err: np.ndarray, dt: float) -> float:
    e = err[len(err) // 3:] - np.mean(err[len(err) // 3:])
    crossings = np.nonzero(np.diff(np.signbit(e)))[0]
    if len(crossings) < 3:
        return float("nan")
    return float(2.0 * np.mean(np.diff(crossings)) * dt)


def _ultimate(sim, k_lo: float, k_hi: float, dt: float, iters: int = 40) -> tuple[float, float]:
    """Bisection (in log K) for the gain at which the oscillation neither grows nor decays."""
    for _ in range(iters):
        k = float(np.sqrt(k_lo * k_hi))
        growth = oscillation_growth(np.asarray(sim(k)))
        if not np.isfinite(growth) or growth > 1.0:
            k_hi = k
        else:
            k_lo = k
    Ku = float(np.sqrt(k_lo * k_hi))
    return Ku, _period(np.asarray(sim(Ku)), dt)


def tune(params: VehicleParams | None = None, dt: float = 1e-3, control_dt: float = 5e-3,
         duration: float = 2.0) -> ZNResult:
    """Run the Ziegler-Nichols procedure on the simulated vehicle (see the module docstring)."""
    params = ardrone2() if params is None else params
    n = int(round(duration / control_dt))
    rate = jax.jit(lambda K: _rate_loop(params, K, dt, control_dt, n))
    Ku_r, Tu_r = _ultimate(rate, 1.0, 4.0 / control_dt, control_dt)
    kd_a = 0.45 * Ku_r
    kp_a = kd_a * 1.2 / Tu_r
    n_v = int(round(4 * duration / control_dt))
    vel = jax.jit(lambda K: _vel_loop(params, K, kp_a, kd_a, dt, control_dt, n_v))
    Ku_v, Tu_v = _ultimate(vel, 0.1, 200.0, control_dt)
    kd_n = 0.45 * Ku_v
    kp_n = kd_n * 1.2 / Tu_v
    return ZNResult(Ku_r, Tu_r, Ku_v, Tu_v, kp_a, kd_a, kp_n, kd_n)
