"""Properties of the reference trajectories (jaxquad.control.trajectories)."""

from __future__ import annotations

import contextlib
import math

import jax
import jax.experimental
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from jaxquad.control import trajectories as tr
from jaxquad.errors import JaxquadError


def x64():
    """Scoped float64 (never leaked globally); the API moved between JAX versions."""
    legacy = getattr(jax.experimental, "enable_x64", None)
    if legacy is not None:
        return legacy()
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    return contextlib.nullcontext()  # pragma: no cover


WAYPOINTS = tr.Waypoints(points=((0.0, 0.0, -1.0), (2.0, 1.0, -1.5), (2.0, -1.0, -2.0),
                                 (0.0, 0.0, -1.0)),
                         times=(1.0, 4.0, 6.5, 10.0), yaw=0.3)


def _poly(t):
    return jnp.stack([t**3, 2.0 * t**2 - t, 5.0 - 0.25 * t**4])


POLY = tr.FromFunction(_poly, yaw_fn=lambda t: 0.1 * t)

ALL = {
    "hover": tr.Hover(position=(0.5, -0.2, -1.5), yaw=0.4),
    "circle": tr.Circle(),
    "circle_cw": tr.Circle(radius=2.0, period=10.0, center=(1.0, -2.0), phase=0.7,
                           clockwise=True),
    "lemniscate": tr.Lemniscate(),
    "helix": tr.Helix(),
    "waypoints": WAYPOINTS,
    "function": tr.FromFunction(lambda t: jnp.stack([jnp.sin(t), jnp.cos(0.5 * t), t * t])),
}


# One compiled (vmapped) evaluation per trajectory, shared by all tests: the times are padded
# to one length, the densest grid below (`_headings`), since every length is another program.
N_EVAL = 80_001
_EVAL = {}


def evaluate_padded(traj, ts):
    """jit(vmap(traj)) at the float32 times `ts` (n,), n <= N_EVAL, padded with copies of the
    last one: the Reference, its leaves with a leading axis N_EVAL (jax arrays)."""
    ts = np.asarray(ts, np.float32)
    if traj not in _EVAL:
        _EVAL[traj] = jax.jit(jax.vmap(traj))
    return _EVAL[traj](np.pad(ts, (0, N_EVAL - ts.shape[0]), mode="edge"))


def evaluate(traj, ts):
    """`traj` at the float32 times `ts` (n,), n <= N_EVAL: the Reference, its leaves numpy
    arrays with a leading axis n."""
    n = np.shape(ts)[0]
    return jax.tree.map(lambda x: np.asarray(x)[:n], evaluate_padded(traj, ts))


# --- circle -----------------------------------------------------------------------------------


def test_circle_geometry_matches_paper():
    c = tr.Circle()
    ts = jnp.linspace(0.0, 50.0, 1001)
    r = evaluate(c, ts)
    p, v, a = np.asarray(r.p), np.asarray(r.v), np.asarray(r.a)
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1]), 1.5, atol=1e-5)  # radius
    np.testing.assert_allclose(p[:, 2], -1.5, atol=0)  # altitude 1.5 m, NED
    speed = np.linalg.norm(v, axis=1)
    np.testing.assert_allclose(speed, 2 * math.pi * 1.5 / 25.0, rtol=1e-5)
    assert abs(speed[0] - 0.377) < 5e-4 and abs(c.speed - 0.377) < 5e-4
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), speed**2 / 1.5, rtol=1e-4)  # v^2/r
    # Centripetal: a points to the centre.
    np.testing.assert_allclose(a[:, :2], -(2 * math.pi / 25.0) ** 2 * p[:, :2], atol=1e-6)
    assert c.period == 25.0 and c.duration_hint == 25.0


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 200.0))
def test_circle_period(t):
    with x64():
        c = tr.Circle()
        t = jnp.float64(t)
        np.testing.assert_allclose(c.position(t + c.period), c.position(t), atol=1e-9)


def test_circle_sense_and_center():
    # Default: from north toward east (angle increases); clockwise=True reverses the velocity.
    ccw, cw = tr.Circle(), tr.Circle(clockwise=True)
    r0, r1 = ccw(0.0), cw(0.0)
    np.testing.assert_allclose(r0.p, [1.5, 0.0, -1.5], atol=1e-6)
    np.testing.assert_allclose(r0.v, [0.0, 2 * math.pi * 1.5 / 25.0, 0.0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(r1.v, -r0.v, atol=1e-7)
    c = tr.Circle(center=(1.0, -2.0), phase=math.pi / 2)
    np.testing.assert_allclose(c.initial_position(), [1.0, -0.5, -1.5], atol=1e-6)


@pytest.mark.parametrize("traj", [ALL["circle"], ALL["circle_cw"], ALL["helix"],
                                  tr.Helix(climb_rate=-0.2, clockwise=True, phase=1.0)])
def test_closed_forms_match_autodiff(traj):
    with x64():
        ts = jnp.linspace(-3.0, 40.0, 37, dtype=jnp.float64)
        closed = jax.jit(jax.vmap(traj))(ts)
        auto = jax.jit(jax.vmap(traj.autodiff))(ts)
        for name in ("p", "v", "a", "j", "yaw"):
            np.testing.assert_allclose(getattr(closed, name), getattr(auto, name),
                                       rtol=1e-12, atol=1e-14, err_msg=name)


def test_helix_climbs():
    h = tr.Helix(climb_rate=0.1, altitude=1.0)
    r = evaluate(h, jnp.array([0.0, 10.0]))
    np.testing.assert_allclose(r.p[:, 2], [-1.0, -2.0], rtol=1e-6)  # z decreasing = climbing
    np.testing.assert_allclose(r.v[:, 2], -0.1, rtol=1e-6)
    np.testing.assert_allclose(np.hypot(r.p[:, 0], r.p[:, 1]), 1.0, rtol=1e-6)


# --- lemniscate -------------------------------------------------------------------------------


def test_lemniscate_extent_and_period():
    lem = tr.Lemniscate()
    assert abs(lem.period - 34.29) < 5e-3
    with x64():
        ts = jnp.linspace(0.0, lem.period, 20001, dtype=jnp.float64)
        p = np.asarray(jax.vmap(lem.position)(ts))
        np.testing.assert_allclose(p[-1], p[0], atol=1e-9)  # one lap
        np.testing.assert_allclose(lem.position(ts[123] + lem.period), p[123], atol=1e-9)
    # x spans +-sqrt(2) c = +-1.77 m; y +-stretch sqrt(2) c / (2 sqrt(2)) = +-0.75 m (the grid
    # holds the x extremes exactly and misses the y ones by 3e-9 m, measured)
    np.testing.assert_allclose([p[:, 0].max(), -p[:, 0].min()], math.sqrt(2) * 1.25, atol=1e-12)
    np.testing.assert_allclose([p[:, 1].max(), -p[:, 1].min()], 0.75, atol=1e-8)
    np.testing.assert_allclose(p[:, 2], -1.5)
    np.testing.assert_allclose(p[0], [0.0, 0.0, -1.5], atol=1e-12)  # starts at the crossing
    # Half a lap later it is back at the crossing (figure eight), not before.
    half = lem.period / 2
    np.testing.assert_allclose(lem.position(half)[:2], [0.0, 0.0], atol=1e-5)
    r = np.hypot(p[:, 0], p[:, 1])  # distance from the crossing over the lap
    t = np.asarray(ts)
    inner = (t > 0.02 * lem.period) & (np.abs(t - half) > 0.02 * lem.period) & (
        t < 0.98 * lem.period)
    assert r[inner].min() > 0.1, r[inner].min()


# --- derivatives against finite differences ---------------------------------------------------


def _fd_check(traj, ts, h=1e-4):
    """Central differences of p -> v, v -> a, a -> j agree with the returned derivatives."""
    n = ts.shape[0]
    both = jax.jit(jax.vmap(traj))(jnp.concatenate([ts, ts + h, ts - h]))
    r, rp, rm = (jax.tree.map(lambda x, k=k: x[k * n:(k + 1) * n], both) for k in range(3))
    for lo, hi in (("p", "v"), ("v", "a"), ("a", "j")):
        fd = (np.asarray(getattr(rp, lo)) - np.asarray(getattr(rm, lo))) / (2 * h)
        an = np.asarray(getattr(r, hi))
        scale = max(np.abs(an).max(), 1e-3)  # relative to the derivative's magnitude
        err = np.abs(fd - an).max() / scale
        assert err < 3e-8, (type(traj).__name__, hi, err)  # measured 1.3e-8 (waypoints' jerk)


@pytest.mark.parametrize("name", list(ALL))
def test_derivatives_match_finite_differences(name):
    traj = ALL[name]
    with x64():
        ts = jnp.asarray([-0.5, 0.3, 1.7, 2.9, 5.2, 7.7, 9.1, 12.0, 17.3, 31.0], jnp.float64)
        _fd_check(traj, ts)
        assert traj(ts[0]).p.dtype == jnp.float64


def test_finite_difference_check_can_fail():
    # A deliberately wrong velocity must be caught by the same check.
    class Wrong(tr.Circle):
        def __call__(self, t):
            r = super().__call__(t)
            return r._replace(v=r.v * (1 + 1e-4))

    with x64(), pytest.raises(AssertionError):
        _fd_check(Wrong(), jnp.asarray([0.3, 4.0], jnp.float64))


# --- waypoints --------------------------------------------------------------------------------


def test_waypoints_pass_through_at_rest():
    w = WAYPOINTS
    ts = jnp.asarray(w.times)
    r = evaluate(w, ts)
    np.testing.assert_allclose(r.p, np.asarray(w.points), atol=1e-6)
    for name in ("v", "a", "j"):
        np.testing.assert_allclose(getattr(r, name), 0.0, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(r.yaw, 0.3, rtol=1e-6)
    # Hold before the first time and after the last.
    r = evaluate(w, jnp.asarray([-5.0, 0.0, 10.5, 100.0]))
    np.testing.assert_allclose(r.p[:2], np.asarray([w.points[0]] * 2), atol=1e-6)
    np.testing.assert_allclose(r.p[2:], np.asarray([w.points[-1]] * 2), atol=1e-6)
    np.testing.assert_allclose(r.v, 0.0, atol=1e-7)
    assert w.duration_hint == 10.0
    np.testing.assert_allclose(w.initial_position(), w.points[0], atol=1e-6)


def test_waypoints_moving_between_points():
    w = WAYPOINTS
    mid = 0.5 * (w.times[0] + w.times[1])  # s(1/2) = 1/2: the segment midpoint
    r = jax.tree.map(lambda x: x[0], evaluate(w, jnp.asarray([mid, mid])))
    np.testing.assert_allclose(r.p, 0.5 * (np.asarray(w.points[0]) + np.asarray(w.points[1])),
                               atol=1e-6)
    # the peak speed 35/16 |dP| / dT
    np.testing.assert_allclose(np.linalg.norm(r.v), 35 / 16 * math.sqrt(5.25) / 3.0, rtol=1e-5)


# An out-and-back path: east, then back west (a 180 deg reversal), then north-west, then a
# vertical leg; a heading test over it, with the default yaw (along the legs) and a constant one.
REVERSAL = ((0.0, 0.0, -1.5), (2.0, 0.0, -1.5), (0.0, 0.0, -1.5), (-1.0, 1.0, -1.5),
            (-1.0, 1.0, -2.5))


def _headings(w, n=80001):
    """(t, reference, unwrapped tangent heading angle, |h|) on a dense grid over w's times."""
    from jaxquad.control import guidance

    ts = jnp.linspace(w.times[0], w.times[-1], n)
    r = evaluate(w, ts)
    h = np.asarray(jax.vmap(guidance.heading_vector)(r.v, r.yaw))
    return np.asarray(ts), r, np.unwrap(np.arctan2(h[:, 1], h[:, 0])), np.linalg.norm(h, axis=1)


def test_waypoints_default_yaw_follows_the_legs_and_turns_at_the_waypoints():
    w = tr.Waypoints(points=REVERSAL, times=(0.0, 4.0, 8.0, 12.0, 14.0))
    mids = jnp.asarray([2.0, 6.0, 10.0, 13.0])  # mid-leg: the leg's own direction (the climb
    # at the end keeps the last one's)
    np.testing.assert_allclose(evaluate(w, mids).yaw,
                               (0.0, math.pi, 0.75 * math.pi, 0.75 * math.pi), atol=1e-6)
    # at a waypoint, half of the turn is done: (0 + pi) / 2 and (pi + 3 pi / 4) / 2
    knots = evaluate(w, jnp.asarray([0.0, 4.0, 8.0, 12.0, 14.0, 20.0]))
    np.testing.assert_allclose(knots.yaw, [0.0, 0.5 * math.pi, 0.875 * math.pi, 0.75 * math.pi,
                                           0.75 * math.pi, 0.75 * math.pi], atol=1e-6)
    np.testing.assert_allclose(knots.yaw_rate, 0.0, atol=1e-6)
    # the yaw rate is the derivative of the yaw (jvp against a central difference)
    t, r, _, _ = _headings(w, n=2001)  # a grid coarse enough for float32 differences
    dt = t[1] - t[0]
    fd = (np.asarray(r.yaw)[2:] - np.asarray(r.yaw)[:-2]) / (2 * dt)
    np.testing.assert_allclose(np.asarray(r.yaw_rate)[1:-1], fd, atol=2e-3)  # measured 7.8e-4
    # (the turns are there to be checked): the reversal's two halves, each pi / 2 in a septic
    # step over TURN_FRACTION x 4 s = 1 s, peak at 35/16 pi/2 rad/s
    np.testing.assert_allclose(np.abs(r.yaw_rate).max(), 35 / 16 * math.pi / 2, rtol=1e-5)
    # the yaw stays within 90 deg of the horizontal motion, so the tangent heading's blend
    # v_xy + sigma e_yaw cannot vanish
    vxy = np.asarray(r.v)[:, :2]
    e_yaw = np.stack([np.cos(r.yaw), np.sin(r.yaw)], axis=1)
    assert np.min(np.sum(vxy * e_yaw, axis=1)) > -1e-5  # float32 rounding at 90 deg: -3.4e-6


def test_tangent_heading_turns_smoothly_at_a_reversal_unless_the_yaw_opposes_the_leg():
    """The default yaw keeps the tangent heading continuous through the 180 deg reversal; a
    constant yaw that opposes a leg flips it in one step (`guidance.heading_vector`)."""
    times = (0.0, 4.0, 8.0, 12.0, 14.0)
    _, _, psi, h = _headings(tr.Waypoints(points=REVERSAL, times=times))
    rate = np.abs(np.diff(psi)) / (times[-1] / (psi.size - 1))
    # |h| >= min(|v_xy|, sigma) (measured 0.0498), and at rest |h| = sigma = 0.05 m/s
    assert 0.04 < h.min() <= 0.05 + 1e-6
    # the turn happens while the speed is below ~blend_speed: ~3 x the turn angle per second
    assert rate.max() < 12.0  # measured 7.8 rad/s
    _, _, psi, h = _headings(tr.Waypoints(points=REVERSAL, times=times, yaw=0.0))
    assert h.min() < 2e-5  # the blend vanishes (measured 6.8e-6 m/s on this grid) ...
    np.testing.assert_allclose(np.abs(np.diff(psi)).max(), math.pi, atol=1e-3)  # ... and
    # the heading turns by pi in one step


def test_waypoints_turn_over_a_hold_and_a_constant_yaw_is_kept():
    up = ((0.0, 0.0, -1.0), (0.0, 0.0, -2.0), (0.0, -1.0, -2.0))
    w = tr.Waypoints(points=up, times=(0.0, 2.0, 4.0))  # a climb first: the first leg's yaw
    np.testing.assert_allclose(evaluate(w, jnp.linspace(0.0, 4.0, 9)).yaw, -0.5 * math.pi,
                               atol=1e-6)
    np.testing.assert_allclose(
        evaluate(tr.Waypoints(points=up[:2], times=(0.0, 1.0)), jnp.linspace(0.0, 1.0, 3)).yaw,
        0.0, atol=1e-7)  # never moves horizontally
    # out east, hold 2 s, back west: the whole turn during the hold, none at its ends
    hold = tr.Waypoints(points=((0.0, 0.0, -1.5), (2.0, 0.0, -1.5), (2.0, 0.0, -1.5),
                                (0.0, 0.0, -1.5)), times=(0.0, 4.0, 6.0, 10.0))
    r = evaluate(hold, jnp.asarray([3.9, 4.0, 5.0, 6.0, 6.1, 8.0]))
    np.testing.assert_allclose(r.yaw, (0.0, 0.0, 0.5 * math.pi, math.pi, math.pi, math.pi),
                               atol=1e-6)
    np.testing.assert_allclose(r.yaw_rate[2], 35 / 16 * math.pi / 2.0, rtol=1e-5)  # septic peak
    _, _, psi, _ = _headings(hold)
    rate = np.abs(np.diff(psi)) / (10.0 / (psi.size - 1))
    # the hold's own turn, no faster (measured 1.0044 x its peak: the grid's differences)
    assert rate.max() < 1.01 * 35 / 16 * math.pi / 2.0
    r = evaluate(tr.Waypoints(points=REVERSAL, times=(0.0, 4.0, 8.0, 12.0, 14.0), yaw=0.3),
                 jnp.linspace(0.0, 14.0, 15))
    np.testing.assert_allclose(r.yaw, 0.3, rtol=1e-6)
    np.testing.assert_allclose(r.yaw_rate, 0.0, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 1.0))
@example(0.9985068328612334)  # a slope rounded to -1.2e-5 in float32
def test_septic_step_monotone_and_bounded(tau):
    # float32 rounding bounds: eps times the sum of the |coefficients| of s (209) and of s'
    # (1120); over a grid of 2e5 points the errors reach a quarter of them (6.1e-6, 3.4e-5)
    eps = float(np.finfo(np.float32).eps)
    tau = float(np.float32(tau))
    s = float(tr.septic_step(jnp.float32(tau)))
    ds = float(jax.grad(tr.septic_step)(jnp.float32(tau)))
    exact = tau**4 * (35.0 + tau * (-84.0 + tau * (70.0 - 20.0 * tau)))
    slope = 140.0 * tau**3 * (1.0 - tau) ** 3  # >= 0: monotone
    assert abs(s - exact) <= 209 * eps and -209 * eps <= s <= 1 + 209 * eps
    assert abs(ds - slope) <= 1120 * eps


def test_septic_step_is_the_rest_to_rest_septic(x64):
    """s(0) = 0, s(1/2) = 1/2, s(1) = 1, its first three derivatives vanish at both ends, and
    the peak slope s'(1/2) is 35/16: the septic, not another smooth step (the quintic's is
    15/8)."""
    s = tr.septic_step
    d1 = jax.grad(s)
    d2 = jax.grad(d1)
    d3 = jax.grad(d2)
    for tau, want in ((0.0, 0.0), (0.5, 0.5), (1.0, 1.0)):
        assert abs(float(s(jnp.float64(tau))) - want) < 1e-12
    for d in (d1, d2, d3):
        for tau in (0.0, 1.0):
            assert abs(float(d(jnp.float64(tau)))) < 1e-9
    assert abs(float(d1(jnp.float64(0.5))) - 35.0 / 16.0) < 1e-12


@pytest.mark.parametrize("points, times, match", [
    (((0.0, 0.0, 0.0),), (0.0,), "at least 2 points"),  # one point
    (((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)), (0.0, 0.0),
     r"strictly increasing, got times\[0\] = 0.0 and times\[1\] = 0.0"),
    (((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0)), (0.0, 2.0, 1.0),
     r"strictly increasing, got times\[1\] = 2.0 and times\[2\] = 1.0"),  # decreasing
    (((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)), (0.0, 1.0, 2.0), "2 points but 3 times"),
    (((0.0, 0.0), (1.0, 0.0)), (0.0, 1.0), r"points\[0\] must have 3 components"),
    (((0.0, 0.0, float("nan")), (1.0, 0.0, 0.0)), (0.0, 1.0),
     r"points\[0\]\[2\] must be finite"),
])
def test_waypoints_invalid(points, times, match):
    with pytest.raises(JaxquadError, match=match):
        tr.Waypoints(points=points, times=times)


def test_invalid_parameters():
    for bad, match in ((lambda: tr.Circle(radius=-1.0), "Circle radius must be > 0"),
                       (lambda: tr.Circle(period=0.0), "Circle period must be > 0"),
                       (lambda: tr.Lemniscate(laps_per_min=0.0), "laps_per_min must be > 0"),
                       (lambda: tr.Hover(position=(0, 0)), "Hover position .*3 components"),
                       (lambda: tr.Helix(center=(0.0, 0.0, 0.0)), "Helix center .*2 comp"),
                       (lambda: tr.FromFunction(3.0), "fn must be callable")):
        with pytest.raises(JaxquadError, match=match):
            bad()


# --- user functions ---------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(st.floats(-3.0, 3.0))
def test_from_function_exact_polynomial(t):
    with x64():
        r = POLY(jnp.float64(t))
        np.testing.assert_allclose(r.p, [t**3, 2 * t**2 - t, 5 - 0.25 * t**4], rtol=1e-12,
                                   atol=1e-12)
        np.testing.assert_allclose(r.v, [3 * t**2, 4 * t - 1, -t**3], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r.a, [6 * t, 4.0, -3 * t**2], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r.j, [6.0, 0.0, -6 * t], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r.yaw, 0.1 * t, rtol=1e-12, atol=1e-15)


def test_hover_is_constant():
    hv = tr.Hover()
    r = evaluate(hv, jnp.linspace(0.0, 10.0, 4))
    np.testing.assert_allclose(r.p, [[0.0, 0.0, -1.5]] * 4)
    for name in ("v", "a", "j"):
        np.testing.assert_allclose(getattr(r, name), 0.0)
    assert tr.Hover(point=(1, 2, 3)) == tr.Hover(position=(1.0, 2.0, 3.0))


# --- jit, vmap, dtypes, registry --------------------------------------------------------------


@pytest.mark.parametrize("name", list(ALL))
def test_jit_vmap_shapes_and_dtype(name):
    traj = ALL[name]
    ts = jnp.linspace(0.0, 12.0, 7)
    full = evaluate_padded(traj, ts)
    for f in ("p", "v", "a", "j"):
        x = getattr(full, f)
        assert x.shape == (N_EVAL, 3) and x.dtype == jnp.float32, f
    assert full.yaw.shape == (N_EVAL,) and full.yaw.dtype == jnp.float32
    r = evaluate(traj, ts)
    # vmap agrees with single calls (eager).
    one = traj(ts[3])
    np.testing.assert_allclose(r.p[3], one.p, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(r.j[3], one.j, rtol=1e-4, atol=1e-5)
    assert traj(3).p.dtype == jnp.float32  # integer time -> default float


def test_static_argument_no_retrace():
    traces = []

    def f(traj, t):
        traces.append(1)
        return traj(t).p

    g = jax.jit(f, static_argnums=0)
    g(tr.Circle(radius=2.0), 1.0)
    g(tr.Circle(radius=2.0), 2.0)  # equal config, new instance: cache hit
    assert len(traces) == 1
    g(tr.Circle(radius=3.0), 2.0)
    assert len(traces) == 2


def test_scan_over_time():
    c = tr.Lemniscate()

    def step(k, _):
        t = k * 0.005
        return k + 1, c(t).p

    _, ps = jax.lax.scan(step, jnp.zeros(()), None, length=400)
    # the positions a vmap over the same times gives (measured 1.8e-7 m apart: XLA's fusion)
    want = evaluate(c, jnp.arange(400, dtype=jnp.float32) * 0.005).p
    np.testing.assert_allclose(np.asarray(ps), np.asarray(want), rtol=0, atol=1e-6)


def test_registry():
    assert set(tr.TRAJECTORIES) == {"hover", "circle", "lemniscate", "helix", "waypoints"}
    assert tr.make("circle", radius=2.0) == tr.Circle(radius=2.0)
    assert isinstance(tr.make("Lemniscate"), tr.Lemniscate)
    with pytest.raises(JaxquadError, match=r"'spiral'.*circle.*hover.*lemniscate"):
        tr.make("spiral")
    with pytest.raises(JaxquadError, match="circle"):
        tr.make("circle", radious=2.0)
    with pytest.raises(JaxquadError):
        tr.make("waypoints")  # points and times are required


def test_from_function_checks_what_its_functions_return():
    """A position function that does not return (3,), or a yaw function that does not return a
    scalar, is refused where the trajectory is built, naming the function (it failed deep in a
    rollout with an indexing error)."""
    for kw, match in ((dict(fn=lambda t: t), r"fn\(t\) must return shape \(3,\)"),
                      (dict(fn=lambda t: jnp.stack([t, t])), r"fn\(t\) must return shape"),
                      (dict(fn=lambda t: jnp.eye(3) * t), r"fn\(t\) must return shape"),
                      (dict(fn=lambda t: jnp.stack([t, t, t]), yaw_fn=lambda t: jnp.stack([t, t])),
                       r"yaw_fn\(t\) must return shape \(\)"),
                      (dict(fn=lambda t: t[0]), "fn\\(t\\) fails for a scalar t")):
        with pytest.raises(JaxquadError, match=match):
            tr.FromFunction(**kw)
    ok = tr.FromFunction(lambda t: [t, 2 * t, -1.5], yaw_fn=lambda t: 0.1 * t)  # a list is fine
    np.testing.assert_allclose(ok(jnp.float32(1.0)).p, [1.0, 2.0, -1.5])
