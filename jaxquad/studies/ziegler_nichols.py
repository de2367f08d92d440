"""Ziegler-Nichols tuning of the PD baseline, by closed-loop simulation (paper §3.4).

Why a cascade.  The ultimate-gain experiment needs a loop that a P controller brings to a
sustained oscillation.  A P controller on an angle or a position of a quadrotor cannot: those
plants are double integrators (plus lag), unstable for every P gain, so no ultimate gain exists.
The procedure used in practice for multirotors is the classic one applied loop by loop, inner
loop first, each loop an integrator (plus the lags of the loops inside it) under P control:

1. body-rate loop, u_a = K (Omega_ref - Omega) (rad/s^2 per rad/s): raise K until a sustained
   oscillation -> Ku_rate, Tu_rate; set K_rate by the ZN rule;
2. with that rate loop closed, the angle loop, Omega_ref = K (eta_ref - eta) (the same ZYX Euler
   errors as `controllers.pd`) -> Ku_att, Tu_att; K_att by the rule.  The cascade
   P(angle) -> P(rate) is exactly the PD on the angle of `controllers.pd`:
   u_a = K_rate K_att e_eta - K_rate Omega, i.e. kp_a = K_rate K_att, kd_a = K_rate;
3. with the attitude PD closed, the velocity loop u_n = K (v_ref - v) (`controllers.pd` with
   kp_n = 0, kd_n = K) -> Ku_vel; K_vel by the rule;
4. with that velocity loop closed, the position loop v_ref = K (p_ref - p), i.e. kp_n =
   K_vel K, kd_n = K_vel -> Ku_pos; K_pos by the rule; kp_n = K_vel K_pos, kd_n = K_vel.

Rules.  Attitude loops: the classic ZN *P* rule, K = 0.5 Ku (`ZN_P_RULE`): each loop of the
cascade is a P loop, and the product of the P gains is the PD that the paper compares against;
the ZN PD rule (Kp = 0.8 Ku, Td = Tu/8) per loop would put a derivative on the rate loop (an
angular acceleration feedback) and on the velocity loop, which the PD baseline does not have.
The roll axis is tuned and its gains used on all three attitude axes (u_a is an angular
acceleration, so the inertia is normalised out).  Navigation: the position loop, the outermost,
takes the same P rule 0.5 Ku; the velocity loop takes the proportional gain of the ZN "no
overshoot" variant, K = 0.2 Ku (`ZN_VEL_RULE`; the P part of its PID row 0.2 Ku, Tu/2, Tu/3),
a gain margin of 5 instead of 2.  Why: the attitude loops are linear at flight amplitudes, and
a margin of 2 on the rate loop survives closing the angle loop around it; the velocity loop is
strongly nonlinear at the scenarios' amplitudes (tilt limit, thrust and rotor saturation), and
a margin of 2 there does not survive closing the position loop.  The outermost loop has no loop
closed around it, so its margin need not be kept for one, and 0.5 Ku is the rule there.  Both
rules need Ku only (no Tu), which matters here (below).  The choice of rule per loop was made
with the three comparison cases in view; it is the one departure from a uniform rule.

Loop delays.  The attitude experiments run on the simulated vehicle with the delays a real ZN
experiment on a 200 Hz digital loop sees: the zero-order hold, and the one-period transport
delay (sample, compute, actuate: the rotor command computed at step k acts from step k+1).  The
AR.Drone 2.0 preset has ideal motors (motor_tau = 0), so there is no motor lag.  Without the
transport delay the rate loop's ultimate gain is the hold's own limit 2 / control_dt = 400 (Tu =
2 control_dt), the angle loop's 400 again (Tu = 0.02 s), and the P-rule PD (kp_a ~ 40000, kd_a =
200) is dead-beat on paper and saturates the rotors in flight; the flight loop of
`jaxquad.simulate` has no transport delay, so tuning with it leaves the gain margin that the
idealised loop needs.  (The navigation experiments below run on that flight loop as it is.)

Navigation experiments on the flight loop.  ZN's Ku is meant to be found on the real plant, at
the operating amplitude.  A small-step experiment (`loop_sims`, 5 mm/s and 5 mm hover steps)
gives velocity Ku = 42.9, Tu = 0.077 s but no clean position Ku (growth not monotone in K), and
its P-rule gains kp_n = 134.9, kd_n = 21.5 fail every comparison case within 0.6 s: at the
scenarios' initial conditions (at rest, 0.3 m off a helix moving at 0.31 m/s) u_n saturates, R_d jumps by the tilt limit and the rotors saturate.  So `tune()` runs loops 3-4 on
the flight itself (`flight_sims`): the first `NAV_DURATION` s of `NAV_SCENARIO` through
`jaxquad.simulation.rollout` (the compared controller `controllers.pd`, fd desired rates, 1 kHz euler /
200 Hz, every saturation), a 0.31 m/s velocity step and a 0.47 m position step.  Instability
there is the growth of the speed error |v - v_ref| (`oscillation_growth` > 1), for the position
loop too: a slow but stable position loop lags the moving reference, which inflates the
position error but not the speed error.  Above Ku the loop does not oscillate: the rotors latch
into saturation and the speed error grows steadily, so Tu is not defined (nan) and only rules
that need Ku alone apply.  Near Ku the large-signal loop has stable islands above the first
unstable gain, where a bisection over a bracket lands on a gain that depends on the bracket, so
the search raises K in 2 % steps from below until the first unstable gain and bisects that
step, as the procedure is run by hand (`_ultimate_flight`).

Numbers (AR.Drone 2.0 preset, `tune()`):
  rate     Ku = 200.0 rad/s^2 per rad/s, Tu = 0.030 s  -> K_rate = 0.5 Ku = 100.0
  angle    Ku = 94.6 rad/s per rad,      Tu = 0.050 s  -> K_att  = 0.5 Ku = 47.3
           => kp_a = 4730.6 1/s^2, kd_a = 100.0 1/s
  velocity Ku = 21.78 m/s^2 per m/s (Tu: none, latch) -> K_vel = 0.2 Ku = 4.356
  position Ku = 0.964 m/s per m (Tu: none, latch)     -> K_pos = 0.5 Ku = 0.482
           => kp_n = 2.100 1/s^2, kd_n = 4.356 1/s
  (the `PDGains` defaults; they fly sim-nominal, sim-gust and sim-wind).
The navigation numbers depend on the experiment: rk4 instead of euler gives Ku 21.84 / 0.939
(velocity / position), 6 s instead of 4 s 21.78 / 1.098, the start of sim-wind instead of
sim-nominal 14.78 / 1.85 (the wind adds to the step), i.e. kp_n 2.05-2.73, kd_n 2.96-4.37; and
the position loop's Ku moves by percents with the sixth digit of the attitude gains.

Why not the classic ZN PD rule (Kp = 0.8 Ku, Td = Tu/8) on the navigation loops.  It needs
Tu, which the flight experiment does not have (latch, above).  A relay experiment
(`relay_position`: the position loop around the closed velocity loop, hovering) does give a
limit cycle, but the loop is far from linear: relay amplitude 0.01 / 0.02 / 0.05 / 0.1 / 0.3 /
0.5 m/s gives Ku = 84.3 / 52.5 / 38.8 / 29.4 / 20.4 / 9.7 and Tu = 0.32 / 0.43 / 0.50 / 0.58 /
0.75 s / none.  At the flight's own speed (`CLASSIC_RELAY_AMPLITUDE`, 0.3 m/s) the classic PD
rule on the position loop (`classic_pd_from_cascade`) gives `CLASSIC_PD_NAV`, kp_n = 71.2,
kd_n = 11.0, and with them the PD loses the vehicle in all three comparison cases
(`jaxquad compare` flies them as its "pd-classic" row), with either attitude rule, with exact
desired rates (`rates="jvp"`) and with a softer yaw loop too (the yaw torque is the first
demand to saturate the rotors, and the clipped mixer then loses roll and pitch).  So the
navigation gains keep the Ku-only rules.  (The classic
PD rule on the angle loop alone, Ku = 94.6, Tu = 0.050 s: kp_a = 7568, kd_a = 147.3, with the
`PDGains` navigation gains, does fly, with more chattering; the defaults keep one rule, the P
rule, on every attitude loop.)

Attitude ultimate gains are found by bisection in log K on `oscillation_growth` of a small step
response (small enough that rotors and tilt do not saturate: the attitude loops are linear in
flight too).  Its criterion, the late error grown past the initial step, sits slightly above
the onset of a sustained oscillation when the marginal cycle is smaller than the step: for the
angle loop it returns 94.61 where the exact discrete-time limit (200 Hz hold, one-period delay,
K_rate = 100) is 94.43, 0.2 % (the rate loop's 200.0 is exact).  `tune()` returns every
Ku, Tu and the gains (`ZNResult`); `tune_attitude()` runs the first two loops only,
`tune_navigation()` the last two.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.model import dynamics
from jaxquad.math import so3
from jaxquad.errors import JaxquadError
from jaxquad.model.params import VehicleParams, ardrone2
from jaxquad.control.trajectories import Reference

__all__ = ["ZNResult", "tune", "tune_attitude", "tune_navigation", "oscillation_growth",
           "ZN_P_RULE", "ZN_VEL_RULE", "loop_sims", "flight_sims", "relay_position",
           "classic_pd_from_cascade", "CLASSIC_RELAY_AMPLITUDE", "CLASSIC_PD_NAV"]

ZN_P_RULE = 0.5  # classic Ziegler-Nichols P rule: K = 0.5 Ku (attitude loops)
ZN_VEL_RULE = 0.2  # Ziegler-Nichols "no overshoot" proportional gain K = 0.2 Ku (velocity loop)
NAV_SCENARIO = "sim-nominal"  # the flight whose start is the navigation loops' experiment
NAV_DURATION = 4.0  # s of it
# The classic ZN PD rule on the position loop, from the relay experiment at the flight's own
# speed: relay_position(CLASSIC_RELAY_AMPLITUDE) -> classic_pd_from_cascade(K_vel, Ku, Tu),
# rounded (a test reproduces them).  It loses the vehicle: `jaxquad compare` shows it.
CLASSIC_RELAY_AMPLITUDE = 0.3  # m/s
CLASSIC_PD_NAV = {"kp_n": 71.2, "kd_n": 11.0}

# The small-step experiments' step sizes (`loop_sims`' amp): rate rad/s, angle rad, velocity
# m/s, position m.
STEPS = (0.002, 0.002, 0.005, 0.005)


class ZNResult(NamedTuple):
    """Ultimate gains and periods found per loop, and the PD gains they give."""

    Ku_rate: float    # rad/s^2 per rad/s (body-rate loop)
    Tu_rate: float    # s
    Ku_att: float     # rad/s per rad (angle loop, rate loop closed)
    Tu_att: float     # s
    Ku_vel: float     # m/s^2 per m/s (velocity loop, attitude loop closed; flight experiment)
    Tu_vel: float     # s (nan: no limit cycle at Ku, a saturation latch)
    Ku_pos: float     # m/s per m (position loop, velocity loop closed)
    Tu_pos: float     # s (nan, likewise)
    kp_a: float
    kd_a: float
    kp_n: float
    kd_n: float


def _apply(params, carry, thrust, u_a, dt, nsub):
    """Torque law of the baselines, mixer, rotor saturation, then `nsub` physics steps with the
    rotor command of the *previous* control step held (ZOH plus the one-period transport delay
    of a digital loop: sample, compute, actuate).  carry = (state, previous rotor command)."""
    x, f_prev = carry
    tau = so3.cross(x.Omega, so3.matvec(params.inertia, x.Omega)) + so3.matvec(
        params.inertia, u_a)
    f, _ = dynamics.saturate(params, dynamics.allocate(params, thrust, tau))
    return _physics(params, x, f_prev, dt, nsub), f


def _physics(params, x, f, dt, nsub):
    """`nsub` RK4 physics steps of dt s with the rotor forces f (4,) N held; the state is
    re-orthonormalised on the last one."""
    for i in range(nsub):
        x = dynamics.step(params, x, f, None, dt, "rk4", renormalize=(i == nsub - 1))
    return x


def _x0(params):
    """The experiments' initial carry: hover, and the hover rotor command as the previous one."""
    x = dynamics.hover_state(params)
    return x, x.rotor


def _rate_loop(params, K, dt, control_dt, n_control, ref=0.002):
    """Roll-rate P loop from a rate step `ref` (rad/s): returns the roll-rate error series."""
    nsub = int(round(control_dt / dt))

    def body(c, _):
        x = c[0]
        e = ref - x.Omega[0]
        u_a = jnp.stack([K * e, -K * x.Omega[1], -K * x.Omega[2]])
        return _apply(params, c, params.weight, u_a, dt, nsub), e

    return jax.lax.scan(body, _x0(params), None, length=n_control)[1]


def _att_loop(params, K_rate, K, dt, control_dt, n_control, ref=0.002):
    """Roll-angle P loop (Omega_ref = K e_eta) around the closed rate loop, from a roll step
    `ref` (rad): roll error series."""
    nsub = int(round(control_dt / dt))

    def body(c, _):
        x = c[0]
        eta = so3.euler_zyx(x.R)  # (yaw, pitch, roll)
        e = jnp.stack([ref - eta[2], -eta[1], -eta[0]])
        u_a = K_rate * (K * e - x.Omega)
        return _apply(params, c, params.weight, u_a, dt, nsub), e[0]

    return jax.lax.scan(body, _x0(params), None, length=n_control)[1]


class _Gains(NamedTuple):  # PD gains without PDGains' kp_n > 0 check (the velocity experiment)
    kp_n: float
    kd_n: float
    kp_a: float
    kd_a: float


def _nav_loop(params, gains, ref_p, ref_v, dt, control_dt, n_control, pos):
    """`controllers.pd` itself in closed loop on a small north step, from hover.

    Args:
      params: the vehicle.
      gains: the PD gains (`_Gains`).
      ref_p, ref_v: (3,) the step: position offset, m, and reference velocity, m/s (NED).
      dt, control_dt: physics and control steps, s.
      n_control: control steps to simulate.
      pos: True for the position error, False for the velocity error.

    Returns:
      (n_control,) north position (m) or velocity (m/s) error series.
    """
    from jaxquad.control.controllers import pd

    con = pd()
    nsub = int(round(control_dt / dt))
    x0 = dynamics.hover_state(params)
    z = jnp.zeros(3)
    ref = Reference(x0.p + jnp.asarray(ref_p), jnp.asarray(ref_v), z, z, jnp.zeros(()))
    c0 = con.init(gains, params, x0, ref)

    def body(carry, _):
        x, f_prev, cs = carry
        cs, out = con.update(gains, params, cs, x, ref, control_dt)
        err = (ref.p[0] - x.p[0]) if pos else (ref.v[0] - x.v[0])
        f, _ = dynamics.saturate(params, dynamics.allocate(params, out.thrust, out.torque))
        return (_physics(params, x, f_prev, dt, nsub), f, cs), err

    return jax.lax.scan(body, (x0, x0.rotor, c0), None, length=n_control)[1]


def oscillation_growth(err: np.ndarray) -> float:
    """How much a step response's oscillation grew: > 1 it grew, < 1 it decayed.

    Relative to the initial step rather than between late windows because a growing
    oscillation soon saturates the rotors, which would then look sustained.

    Args:
      err: (n,) error series of a step response (err[0] the initial error).

    Returns:
      The largest |error| in the second half over |err[0]|.
    """
    n = len(err)
    return float(np.abs(err[n // 2:]).max() / max(abs(float(err[0])), 1e-12))


def _period(err: np.ndarray, dt: float) -> float:
    """The oscillation period of an error series sampled every dt s, from its mean crossings
    after the first third; nan with fewer than three crossings."""
    e = err[len(err) // 3:] - np.mean(err[len(err) // 3:])
    crossings = np.nonzero(np.diff(np.signbit(e)))[0]
    if len(crossings) < 3:
        return float("nan")
    return float(2.0 * np.mean(np.diff(crossings)) * dt)


def _ultimate(sim, k_lo: float, k_hi: float, dt: float, iters: int = 40) -> tuple[float, float]:
    """Bisection in log K for the gain at which the oscillation neither grows nor decays.

    Use it on loops whose growth is monotone in K (the small-signal attitude loops); a flight
    experiment has stable islands above its first unstable gain (`_ultimate_flight`).

    Args:
      sim: K -> error series (`loop_sims`).
      k_lo, k_hi: a bracket, stable at k_lo and unstable at k_hi.
      dt: the series' sample time, s.
      iters: bisection steps.

    Returns:
      (Ku, Tu): the ultimate gain and the period at it, s (`_period`).
    """
    for _ in range(iters):
        k = float(np.sqrt(k_lo * k_hi))
        growth = oscillation_growth(np.asarray(sim(k)))
        if not np.isfinite(growth) or growth > 1.0:
            k_hi = k
        else:
            k_lo = k
    Ku = float(np.sqrt(k_lo * k_hi))
    return Ku, _period(np.asarray(sim(Ku)), dt)


def loop_sims(params: VehicleParams | None = None, dt: float = 1e-3, control_dt: float = 5e-3,
              K_rate=None, K_att=None, K_vel=None, amp=STEPS):
    """The four small-step ZN experiments (hover), as jitted functions K -> error series, each
    with the loops inside it closed with the given gains (for tests and for `tune`).

    Args:
      params: the vehicle (default AR.Drone 2.0); dt, control_dt: physics and control steps, s.
      K_rate: the rate loop's gain, rad/s^2 per rad/s: adds "att".
      K_att: the angle loop's gain, rad/s per rad (needs K_rate): adds "vel".
      K_vel: the velocity loop's gain, m/s^2 per m/s (needs K_rate and K_att): adds "pos".
      amp: step sizes (rate rad/s, angle rad, velocity m/s, position m).

    Returns:
      {"rate": ..., "att": ..., "vel": ..., "pos": ...}, those the given gains allow.
    """
    if K_att is not None and K_rate is None or K_vel is not None and K_att is None:
        raise JaxquadError("loop_sims: K_att needs K_rate, and K_vel needs K_rate and K_att "
                           "(the loops inside each experiment)")
    params = ardrone2() if params is None else params
    n = int(round(2.0 / control_dt))
    sims = {"rate": jax.jit(lambda K: _rate_loop(params, K, dt, control_dt, n, amp[0]))}
    if K_rate is not None:
        sims["att"] = jax.jit(lambda K: _att_loop(params, K_rate, K, dt, control_dt, n, amp[1]))
    if K_att is not None:
        kp_a, kd_a = K_rate * K_att, K_rate
        sims["vel"] = jax.jit(lambda K: _nav_loop(
            params, _Gains(0.0, K, kp_a, kd_a), (0.0, 0.0, 0.0), (amp[2], 0.0, 0.0), dt,
            control_dt, 4 * n, False))
    if K_vel is not None:
        sims["pos"] = jax.jit(lambda K: _nav_loop(
            params, _Gains(K_vel * K, K_vel, kp_a, kd_a), (amp[3], 0.0, 0.0), (0.0, 0.0, 0.0),
            dt, control_dt, 8 * n, True))
    return sims


def tune_attitude(params: VehicleParams | None = None, dt: float = 1e-3,
                  control_dt: float = 5e-3, rule: float = ZN_P_RULE, iters: int = 30):
    """Loops 1-2 of the cascade (module docstring): the rate loop, then the angle loop.

    Args:
      params: the vehicle (default AR.Drone 2.0); dt, control_dt: physics and control steps, s.
      rule: K = rule Ku on both loops.
      iters: bisection steps per loop.

    Returns:
      (Ku_rate, Tu_rate, Ku_att, Tu_att, K_rate, K_att): rad/s^2 per rad/s, s, rad/s per rad,
      s, and the two gains.
    """
    s = loop_sims(params, dt, control_dt)
    Ku_r, Tu_r = _ultimate(s["rate"], 1.0, 4.0 / control_dt, control_dt, iters)
    K_r = rule * Ku_r
    s = loop_sims(params, dt, control_dt, K_rate=K_r)
    Ku_t, Tu_t = _ultimate(s["att"], 0.1, 4.0 / control_dt, control_dt, iters)
    return Ku_r, Tu_r, Ku_t, Tu_t, K_r, rule * Ku_t


def flight_sims(kp_a: float, kd_a: float, params: VehicleParams | None = None,
                K_vel: float | None = None, scenario: str = NAV_SCENARIO,
                duration: float = NAV_DURATION, dt: float = 1e-3, control_dt: float = 5e-3,
                integrator: str = "euler"):
    """The navigation ZN experiments on the flight loop itself (module docstring).

    Each flies the `scenario`'s first `duration` s through `jaxquad.simulation.rollout` with the
    `controllers.pd` controller, the attitude PD (kp_a, kd_a) and every saturation.

    Args:
      kp_a, kd_a: the attitude PD's gains, 1/s^2 and 1/s.
      params: the vehicle (default: the rollout's).
      K_vel: the velocity loop's gain, m/s^2 per m/s: adds "pos".
      scenario, duration: the flight (a preset name) and its length, s.
      dt, control_dt: physics and control steps, s.
      integrator: "euler" (the integrator of the module docstring's numbers) or "rk4" (what
        `jaxquad compare` flies).

    Returns:
      {"vel": ..., "pos": ...} (those K_vel allows): jitted functions K -> (speed error
      |v - v_ref| series, m/s; north velocity error series, m/s), with kp_n = 0, kd_n = K
      ("vel") or kp_n = K_vel K, kd_n = K_vel ("pos").
    """
    from jaxquad.control import controllers
    from jaxquad.simulation import rollout, scenarios

    sc = scenarios.get(scenario, duration=duration)
    params = rollout.default_params() if params is None else params
    cfg = rollout.RolloutConfig(sc, controllers.pd(), None, dt, control_dt, integrator, True)
    draw = sc.disturbance.nominal()

    def run(kp_n, kd_n):
        lg = rollout.rollout(cfg, _Gains(kp_n, kd_n, kp_a, kd_a), params, draw).log
        ev = lg.v - lg.ref.v
        return jnp.linalg.norm(ev, axis=-1), ev[:, 0]

    sims = {"vel": jax.jit(lambda K: run(0.0 * K, K))}
    if K_vel is not None:
        sims["pos"] = jax.jit(lambda K: run(K_vel * K, K_vel + 0.0 * K))
    return sims


def _ultimate_flight(sim, k_lo: float, k_hi: float, dt: float, iters: int,
                     ratio: float = 1.02) -> tuple[float, float]:
    """The ZN search on a flight experiment, as the procedure is run by hand.

    Raise K from k_lo by `ratio` steps until the speed error grows (`oscillation_growth` > 1),
    then bisect that last step `iters` times.  The first crossing, not a bisection over
    [k_lo, k_hi]: near the limit the large-signal loop has stable islands above the first
    unstable gain, where a bisection lands on a gain that depends on the bracket.

    Args:
      sim: K -> (speed error series, north velocity error series) (`flight_sims`).
      k_lo: the gain to start from (stable).
      k_hi: give up above it.
      dt: the series' sample time, s.
      iters: bisection steps in the last ratio step.
      ratio: the step factor of the search.

    Returns:
      (Ku, Tu): the first unstable gain (nan, nan if none up to k_hi) and the period read off
      the north velocity error there, s (nan when the loss of stability is not a limit cycle
      but a saturation latch, as on the AR.Drone preset).
    """
    def unstable(k):
        g = oscillation_growth(np.asarray(sim(k)[0]))
        return not np.isfinite(g) or g > 1.0

    k = k_lo
    while not unstable(k * ratio):
        k *= ratio
        if k > k_hi:
            return float("nan"), float("nan")
    lo, hi = k, k * ratio
    for _ in range(iters):
        mid = float(np.sqrt(lo * hi))
        lo, hi = (lo, mid) if unstable(mid) else (mid, hi)
    return float(np.sqrt(lo * hi)), _period(np.asarray(sim(hi)[1]), dt)


def tune_navigation(kp_a: float, kd_a: float, params: VehicleParams | None = None,
                    vel_rule: float = ZN_VEL_RULE, pos_rule: float = ZN_P_RULE,
                    iters: int = 12, **flight):
    """Loops 3-4 of the cascade on the flight loop (`flight_sims`; module docstring).

    Args:
      kp_a, kd_a: the attitude PD's gains (from `tune_attitude`), 1/s^2 and 1/s.
      params: the vehicle (default: the rollout's).
      vel_rule, pos_rule: K_vel = vel_rule Ku_vel, K_pos = pos_rule Ku_pos.
      iters: bisection steps of each search.
      **flight: keyword arguments of `flight_sims` (scenario, duration, dt, control_dt,
        integrator).

    Returns:
      (Ku_vel, Tu_vel, Ku_pos, Tu_pos, K_vel, K_pos): m/s^2 per m/s, s, m/s per m, s, and the
      two gains (the Tu are nan where the loop latches).
    """
    control_dt = flight.get("control_dt", 5e-3)
    s = flight_sims(kp_a, kd_a, params, **flight)
    Ku_v, Tu_v = _ultimate_flight(s["vel"], 2.0, 200.0, control_dt, iters)
    K_v = vel_rule * Ku_v
    s = flight_sims(kp_a, kd_a, params, K_vel=K_v, **flight)
    Ku_p, Tu_p = _ultimate_flight(s["pos"], 0.1, 20.0, control_dt, iters)
    return Ku_v, Tu_v, Ku_p, Tu_p, K_v, pos_rule * Ku_p


def relay_position(amplitude: float, params: VehicleParams | None = None, K_vel: float = 4.356,
                   kp_a: float = 4730.6, kd_a: float = 100.0, dt: float = 1e-3,
                   control_dt: float = 5e-3, duration: float = 12.0) -> tuple[float, float]:
    """Relay experiment (Astrom-Hagglund) on the position loop, the velocity loop closed.

    The ZN ultimate point without driving the loop unstable: hovering, the north velocity
    command is a relay v_ref = amplitude sign(p_ref - p) (m/s) around the velocity P loop
    (`controllers.pd` with kp_n = 0, kd_n = K_vel, fixed yaw) and the attitude PD (kp_a, kd_a).
    The limit cycle's half peak-to-peak a (m) of the position error and its period give
    Ku = 4 amplitude / (pi a) (m/s per m) and Tu (s).

    Args:
      amplitude: the relay's velocity command, m/s.
      params: the vehicle (default AR.Drone 2.0).
      K_vel: the velocity loop's gain, m/s^2 per m/s.
      kp_a, kd_a: the attitude PD's gains, 1/s^2 and 1/s.
      dt, control_dt: physics and control steps, s.
      duration: simulated time, s (the cycle is read off its second half).

    Returns:
      (Ku, Tu): m/s per m and s; Tu is nan when no cycle settles.
    """
    from jaxquad.control.controllers import pd

    params = ardrone2() if params is None else params
    con, nsub = pd(heading="fixed"), int(round(control_dt / dt))
    x0 = dynamics.hover_state(params)
    z = jnp.zeros(3)
    p_ref = x0.p + jnp.array([0.02, 0.0, 0.0])
    gains = _Gains(0.0, K_vel, kp_a, kd_a)
    c0 = con.init(gains, params, x0, Reference(p_ref, z, z, z, jnp.zeros(())))

    def body(carry, _):
        x, f_prev, cs = carry
        e = p_ref[0] - x.p[0]
        v_ref = jnp.stack([amplitude * jnp.sign(e), 0.0, 0.0])
        cs, out = con.update(gains, params, cs, x, Reference(p_ref, v_ref, z, z, jnp.zeros(())),
                             control_dt)
        f, _ = dynamics.saturate(params, dynamics.allocate(params, out.thrust, out.torque))
        return (_physics(params, x, f_prev, dt, nsub), f, cs), e

    n = int(round(duration / control_dt))
    err = np.asarray(jax.jit(lambda: jax.lax.scan(body, (x0, x0.rotor, c0), None, length=n)[1])())
    tail = err[n // 2:]
    a = 0.5 * float(tail.max() - tail.min())
    return 4.0 * amplitude / (np.pi * a), _period(err, control_dt)


def classic_pd_from_cascade(K_inner: float, Ku: float, Tu: float) -> tuple[float, float]:
    """The classic ZN PD rule (Kp = 0.8 Ku, Td = Tu / 8) on the outer loop of a P cascade.

    The outer command Kp (e + Td de/dt) into an inner P loop of gain K_inner gives the PD
    baseline's kp = K_inner Kp, kd = K_inner (1 + Kp Td).

    Args:
      K_inner: the inner loop's P gain.
      Ku, Tu: the outer loop's ultimate gain and period, s.

    Returns:
      (kp, kd).
    """
    Kp = 0.8 * Ku
    return K_inner * Kp, K_inner * (1.0 + Kp * Tu / 8.0)


def tune(params: VehicleParams | None = None, dt: float = 1e-3, control_dt: float = 5e-3,
         rule: float = ZN_P_RULE, vel_rule: float = ZN_VEL_RULE, iters: int = 30) -> ZNResult:
    """Run the cascade Ziegler-Nichols procedure on the simulated vehicle (module docstring).

    Args:
      params: the vehicle (default AR.Drone 2.0); dt, control_dt: physics and control steps, s.
      rule: K = rule Ku on the rate, angle and position loops (the classic P rule, 0.5).
      vel_rule: K = vel_rule Ku on the velocity loop (the "no overshoot" 0.2).
      iters: bisection steps of the attitude searches (the navigation searches keep
        `tune_navigation`'s own).

    Returns:
      `ZNResult`: every loop's Ku and Tu (nan where the loop latches instead of oscillating)
      and the PD gains kp_n (1/s^2), kd_n (1/s), kp_a (1/s^2), kd_a (1/s).
    """
    Ku_r, Tu_r, Ku_t, Tu_t, K_r, K_t = tune_attitude(params, dt, control_dt, rule, iters)
    Ku_v, Tu_v, Ku_p, Tu_p, K_v, K_p = tune_navigation(
        K_r * K_t, K_r, params, vel_rule, rule, dt=dt, control_dt=control_dt)
    return ZNResult(Ku_r, Tu_r, Ku_t, Tu_t, Ku_v, Tu_v, Ku_p, Tu_p,
                    kp_a=K_r * K_t, kd_a=K_r, kp_n=K_v * K_p, kd_n=K_v)
