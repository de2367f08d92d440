"""Tests of jaxquad.model.disturbances: the paper's formulas, statistics, purity and NaN-safe gradients.

Each check runs as few `jit`s as it can (one per family where possible): on a small CPU the
compilations, not the arithmetic, are what cost time.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxquad.model import disturbances as D
from jaxquad.simulation import scenarios as scn
from jaxquad.math import so3
from jaxquad.errors import JaxquadError

FAN = D.FanJet()
FAN_POS = np.asarray(FAN.position)

# Every family with a random draw (ConstantWind needs a spread to be random).
RANDOM_FAMILIES = {
    "constant": D.ConstantWind(velocity=(2.0, -1.0, 0.5), speed_spread=0.3, direction_spread=0.5),
    "persistent": D.PersistentWind(),
    "gust": D.GaussianGusts(n_gusts=3, independent_axes=True),
    "fan": D.FanJet(gusting=0.5),
    "dryden": D.Dryden(mean_speed=2.0),
    "combined": D.Combined((D.PersistentWind(), D.GaussianGusts(), D.NoWind())),
}
# Combined is a plain sum of its parts' terms: its gradients are finite when theirs are.
GRAD_FAMILIES = {"none": D.NoWind(),
                 **{k: v for k, v in RANDOM_FAMILIES.items() if k != "combined"}}

# Positions (m, NED) where gradients must be finite: origin, the fan itself, just behind it and
# in front of it, the flight area, far away; times (s) where terms vanish or peak (t = 1.25:
# sin(0.8 pi t) = 0; t = 5: the nominal gust centre; t = 1e4: gusts underflow to 0).
POINTS = np.array([[0.0, 0.0, -1.5], FAN_POS, FAN_POS + [0.0, 0.1, 0.0],
                   FAN_POS + [0.0, 0.3, 0.0], FAN_POS - [0.0, 0.1, 0.0], [0.0, 1.5, -1.5],
                   [1.5, 0.0, -1.5], [30.0, -40.0, 5.0]], dtype=np.float32)
TIMES = np.array([0.0, 1.25, 2.5, 5.0, 7.3, 1e4], dtype=np.float32)


def _paper_wind(t):
    t = np.asarray(t, dtype=np.float64)
    return (np.sin(0.8 * np.pi * t) + np.cos(0.2 * np.pi * t) + np.sin(0.4 * np.pi * t)
            + np.cos(0.6 * np.pi * t))


def _keys(n, seed=0):
    return jax.random.split(jax.random.PRNGKey(seed), n)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y))
                                      for x, y in zip(la, lb))


@functools.cache
def _wind(family):
    """jit(family.wind): eager calls would compile every primitive separately (slow tests)."""
    return jax.jit(family.wind)


@functools.cache
def _grid(family):
    """jit of the wind for one draw over times (n_t,) and points (n_p, 3): (n_t, n_p, 3)."""
    f = jax.vmap(family.wind, (None, None, 0))
    return jax.jit(jax.vmap(f, (None, 0, None)))


@functools.cache
def _batch_grid(family):
    """jit of vmap(sample) over keys, then the wind over times and points: (n_k, n_t, n_p, 3)."""
    def f(keys, ts, ps):
        draws = jax.vmap(family.sample)(keys)
        return draws, jax.vmap(_grid(family).__wrapped__, (0, None, None))(draws, ts, ps)
    return jax.jit(f)


# --- the paper's formulas -----------------------------------------------------------------------


def test_persistent_nominal_is_the_paper_formula_float64():
    with jax.enable_x64(True):
        fam = D.PersistentWind()
        t = np.linspace(0.0, 60.0, 1201)
        w = np.asarray(jax.jit(jax.vmap(lambda s: fam.wind(fam.nominal(), s, jnp.zeros(3))))(t))
        assert w.dtype == np.float64
        ref = _paper_wind(t)
        np.testing.assert_allclose(w[:, 0], ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(w[:, 1], ref, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(w[:, 2], 0.0)
    # No x64 leak out of the context.
    assert jnp.zeros(1).dtype == jnp.float32


def test_persistent_float32_and_options():
    fam = D.PersistentWind(axes=(0.0, 1.0, 1.0), scale=2.0, random_phase=False)
    w = np.asarray(_wind(fam)(fam.nominal(), 3.7, jnp.zeros(3)))
    assert w.dtype == np.float32
    np.testing.assert_allclose(w, [0.0, 2 * _paper_wind(3.7), 2 * _paper_wind(3.7)], atol=1e-5)
    # random_phase=False: every sample is the nominal draw.
    assert _leaves_equal(fam.sample(jax.random.PRNGKey(3)), fam.nominal())


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 100.0), st.integers(0, 2**31 - 1))
def test_persistent_sample_is_bounded_and_phases_in_range(t, seed):
    fam = D.PersistentWind()
    d, w = _batch_grid(fam)(jax.random.PRNGKey(seed)[None], jnp.asarray([t]), jnp.zeros((1, 3)))
    phase = np.asarray(d.phase)
    assert phase.shape == (1, 3, 4) and np.all((phase >= 0) & (phase < 2 * np.pi))
    w = np.asarray(w)[0, 0, 0]
    assert np.all(np.abs(w[:2]) <= 4.0 + 1e-5) and w[2] == 0.0


def test_gust_nominal_peaks_equal_the_amplitudes():
    fam = D.GaussianGusts()
    d = fam.nominal()
    np.testing.assert_array_equal(np.asarray(d.t0), [[10.0, 10.0, 10.0]])
    t = np.concatenate([np.linspace(0.0, 20.0, 4001), [1e4]])  # includes t = 10.0 exactly
    w = np.asarray(_grid(fam)(d, t, jnp.zeros((1, 3))))[:, 0]
    peak = w[t == 10.0][0]
    np.testing.assert_allclose(peak, [2.5, 2.5, 1.5], rtol=1e-6)
    np.testing.assert_allclose(w.max(axis=0), [2.5, 2.5, 1.5], rtol=1e-6)
    assert np.all(t[w.argmax(axis=0)] == 10.0)
    # Far from the centre (> 7 widths; the nominal sigma is 0.65 s) the gust is ~0.
    far = np.abs(t - 10.0) > 7 * 0.65
    assert np.all(np.abs(w[far]) < 1e-9) and np.all(w[-1] == 0.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_gust_samples_respect_window_width_sign_and_amplitude(seed):
    fam = D.GaussianGusts()
    d = _one_gust_sample(jax.random.PRNGKey(seed))
    t0, sig, sgn = (np.asarray(x) for x in d)
    assert np.all((t0 >= 7.0) & (t0 <= 13.0)) and np.all((sig >= 0.3) & (sig <= 1.0))
    assert set(np.unique(sgn)) <= {-1.0, 1.0}
    # One event: all axes share centre and width; the peak is +-amplitude exactly.
    assert np.all(t0 == t0[0, 0]) and np.all(sig == sig[0, 0])
    np.testing.assert_allclose(np.asarray(_wind(fam)(d, t0[0, 0], jnp.zeros(3))),
                               sgn[0] * np.array([2.5, 2.5, 1.5]), rtol=1e-6)


_one_gust_sample = jax.jit(D.GaussianGusts().sample)


def test_gust_signs_are_random_and_balanced():
    """random_sign: over many draws both signs occur, about half each (a sign fixed at +1
    passes the per-draw checks above)."""
    sgn = np.asarray(jax.vmap(_one_gust_sample)(jax.random.split(jax.random.key(3), 400))[2])
    frac = float(np.mean(sgn[:, 0, 0] < 0))
    assert 0.4 < frac < 0.6, frac


@pytest.mark.parametrize("name", scn.names())
def test_default_gusts_fall_inside_every_presets_measured_window(name):
    """`--wind gust` on any preset: every sampled gust (centre +- 2 of the widest sigmas) lies
    after the scenario's metric transient and before its end, so the metrics measure it."""
    sc = scn.get(name, wind="gust")
    fam = sc.disturbance
    (t_lo, t_hi), w_hi = fam.t_window, fam.width[1]
    assert t_lo - 2 * w_hi >= sc.transient, (t_lo, sc.transient)
    assert t_hi + 2 * w_hi <= sc.duration, (t_hi, sc.duration)
    # a shortened flight keeps its gusts: their centres move into its measured part
    for d in (2.0, 6.0, 12.0):
        short = scn.get(name, wind="gust", duration=d)
        lo, hi = short.disturbance.t_window
        assert short.transient <= lo < hi <= d, (d, short.transient, lo, hi)


def test_gust_options():
    fam = D.GaussianGusts(n_gusts=4, random_sign=False, independent_axes=True)
    d = jax.jit(jax.vmap(fam.sample))(_keys(64))
    assert d.t0.shape == (64, 4, 3)
    assert np.all(np.asarray(d.sign) == 1.0)
    # Independent axes: centres differ between axes.
    assert np.any(np.asarray(d.t0[:, :, 0]) != np.asarray(d.t0[:, :, 1]))
    nom = fam.nominal()
    np.testing.assert_allclose(np.asarray(nom.t0[:, 0]), [7.75, 9.25, 10.75, 12.25], rtol=1e-6)


# --- draws: purity, batching, jit, gradients ----------------------------------------------------


@pytest.mark.parametrize("name", sorted(RANDOM_FAMILIES))
def test_same_key_same_draw_different_keys_differ(name):
    fam = RANDOM_FAMILIES[name]
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    draws, w = _batch_grid(fam)(keys, TIMES[:5], POINTS)
    a, b, c = (_take(draws, i) for i in range(3))
    assert _leaves_equal(a, b)  # bit-identical
    assert not _leaves_equal(a, c)
    w = np.asarray(w)
    assert np.array_equal(w[0], w[1]) and not np.array_equal(w[0], w[2])


def test_typed_keys():
    fam = D.PersistentWind()
    f = jax.jit(jax.vmap(fam.sample))
    a = f(jax.random.split(jax.random.key(1), 2))
    assert not _leaves_equal(_take(a, 0), _take(a, 1))


@pytest.mark.parametrize("name", sorted(GRAD_FAMILIES))
def test_vmap_jit_grad_finite(name):
    fam = GRAD_FAMILIES[name]
    # Jacobians w.r.t. t and p (forward mode) and the reverse-mode gradient of a scalar of the
    # wind (what the tuner uses), at the special points/times.
    jac = jax.jacfwd(fam.wind, argnums=(1, 2))
    c = jnp.asarray([1.0, -2.0, 3.0])
    grad = jax.grad(lambda d, tt, pp: so3.dot(c, fam.wind(d, tt, pp)), argnums=(1, 2))

    def both(d, tt, pp):
        return jac(d, tt, pp), grad(d, tt, pp)

    both = jax.vmap(jax.vmap(both, (None, None, 0)), (None, 0, None))

    @jax.jit
    def run(keys, t, p):
        draws = jax.vmap(fam.sample)(keys)
        over = lambda m: jax.vmap(m, (0, None, None))(draws, t, p)  # noqa: E731
        d4 = jax.tree_util.tree_map(lambda n, s: jnp.concatenate([n[None], s[:3]]),
                                    fam.nominal(), draws)
        derivs = jax.vmap(both, (0, None, None))(d4, jnp.asarray(TIMES), jnp.asarray(POINTS))
        return (over(fam.wind), over(fam.force), over(fam.torque)), fam.wind(
            _take(draws, 5), t, p), derivs

    outs, w5, ((jt, jp), (gt, gp)) = run(_keys(64), jnp.asarray(2.5), jnp.asarray([0.3, 1.2, -1.5]))
    for out in outs:
        assert out.shape == (64, 3) and out.dtype == jnp.float32
        assert np.all(np.isfinite(np.asarray(out)))
    # Batched = one draw alone, up to XLA's reassociation.
    np.testing.assert_allclose(np.asarray(outs[0][5]), np.asarray(w5), rtol=1e-5, atol=1e-6)
    assert jt.shape == (4, len(TIMES), len(POINTS), 3)
    assert jp.shape == (4, len(TIMES), len(POINTS), 3, 3)
    for g in (jt, jp, gt, gp):
        assert np.all(np.isfinite(np.asarray(g)))


def test_float64_dtypes_and_gradients_match_finite_differences():
    with jax.enable_x64(True):
        h = 1e-6
        t0, p0 = 5.3, np.array([0.2, 1.1, -1.4])
        # Central differences in t and along each axis in p: (9,) times and (9, 3) points.
        ts = np.array([t0, t0 + h, t0 - h] + [t0] * 6)
        ps = np.array([p0, p0, p0] + [p0 + s * h * e for e in np.eye(3) for s in (1, -1)])
        fams = (D.PersistentWind(), D.FanJet(gusting=0.7), D.Dryden(), D.GaussianGusts())

        @jax.jit
        def run(key, ts, ps):
            out = []
            for fam in fams:
                d, nom = fam.sample(key), fam.nominal()
                out.append((d, nom, fam.wind(nom, ts[0], ps[0]),
                            jax.vmap(fam.wind, (None, 0, 0))(d, ts, ps),
                            jax.jacfwd(fam.wind, argnums=(1, 2))(d, ts[0], ps[0])))
            return out

        for d, nom, w_nom, w, (jt, jp) in run(jax.random.PRNGKey(5), ts, ps):
            for x in jax.tree_util.tree_leaves((d, nom, w_nom, w, jt, jp)):
                assert x.dtype == jnp.float64
            w = np.asarray(w)
            # the differences' rounding, ~eps |w| / h: measured at most 5.3e-9 (Dryden's)
            np.testing.assert_allclose(np.asarray(jt), (w[1] - w[2]) / (2 * h), rtol=0,
                                       atol=1.5e-8)
            fd_p = np.stack([(w[3 + 2 * i] - w[4 + 2 * i]) / (2 * h) for i in range(3)], axis=1)
            np.testing.assert_allclose(np.asarray(jp), fd_p, rtol=0, atol=1.5e-8)


def test_jit_with_family_as_static_argument_does_not_retrace():
    traces = []

    @functools.partial(jax.jit, static_argnums=0)
    def f(fam, d, t, p):
        traces.append(1)
        return fam.wind(d, t, p)

    fam = D.PersistentWind(axes=[1, 1, 0])  # a list: normalised to a tuple, hence hashable
    assert fam == D.PersistentWind() and hash(fam) == hash(D.PersistentWind())
    f(fam, fam.nominal(), 1.0, jnp.zeros(3))
    f(D.PersistentWind(), fam.nominal(), 2.0, jnp.ones(3))
    assert len(traces) == 1


@pytest.mark.parametrize("name", sorted(GRAD_FAMILIES) + ["combined"])
def test_families_evaluate_a_batch_last_block_as_vmap_does(name):
    """`Disturbance.batch_last`: the built-in families evaluate a block of draws whose leaves
    carry a trailing batch axis, at positions (3, B), as a `vmap` over the draws does."""
    fam = {**GRAD_FAMILIES, "combined": RANDOM_FAMILIES["combined"]}[name]
    assert fam.batch_last
    n = 5
    ps = jnp.asarray(POINTS[:n])  # (n, 3): the fan's own point among them

    @jax.jit
    def run(keys, t):
        draws = jax.vmap(fam.sample)(keys)
        block = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), draws)
        one = [jax.vmap(lambda d, q, m=m: getattr(fam, m)(d, t, q))(draws, ps)
               for m in ("wind", "force", "torque")]
        return one, [getattr(fam, m)(block, t, ps.T) for m in ("wind", "force", "torque")]

    for t in (0.3, 7.3):
        one, block = run(_keys(n, 3), t)
        for a, b in zip(block, one):
            assert a.shape == (3, n)
            np.testing.assert_allclose(np.asarray(a).T, np.asarray(b), rtol=1e-5, atol=1e-6)
    assert float(np.max(np.abs(np.asarray(one[0])))) > 0 or name == "none"


def test_batch_last_is_opt_in_for_other_families():
    """A family that does not declare `batch_last` (a user's, written for one vehicle) is
    vmapped by the rollout, and so is a sum with one among its parts.  A subclass of a built-in
    family that overrides an evaluation method is taken to be written for one vehicle unless it
    says otherwise; one that only changes fields keeps its base's."""
    class Mine(D.Disturbance):
        def wind(self, draw, t, p):
            return p

    class Gustier(D.GaussianGusts):  # overrides wind: one vehicle
        def wind(self, draw, t, p):
            return 2.0 * super().wind(draw, t, p)

    class Blocks(D.PersistentWind):  # overrides wind and says it takes blocks
        batch_last = True

        def torque(self, draw, t, p):
            return 0.1 * p

    class Renamed(D.PersistentWind):  # nothing overridden
        pass

    assert not D.Disturbance.batch_last and not Mine().batch_last and not Gustier().batch_last
    assert Blocks().batch_last and Renamed().batch_last
    assert not D.Combined((D.PersistentWind(), Gustier())).batch_last
    assert D.Combined((D.PersistentWind(), D.NoWind())).batch_last and D.Combined().batch_last


def test_combined_is_the_sum_of_its_parts():
    parts = (D.PersistentWind(), D.GaussianGusts(), D.ConstantWind((1.0, 0.0, 0.0)), FAN)
    fam = D.Combined(parts)

    @jax.jit
    def run(key, t, p):
        d = fam.sample(key)
        return d, fam.wind(d, t, p), [part.wind(dp, t, p) for part, dp in zip(parts, d)]

    d, w, ws = run(jax.random.PRNGKey(7), 4.4, jnp.asarray([0.1, 0.9, -1.6]))
    assert isinstance(d, tuple) and len(d) == 4
    np.testing.assert_allclose(np.asarray(w), sum(np.asarray(x) for x in ws), rtol=1e-6,
                               atol=1e-6)
    assert _leaves_equal(fam.nominal(), tuple(part.nominal() for part in parts))
    # the parts draw from independent keys: two copies of one family draw differently
    a, b = D.Combined((D.GaussianGusts(), D.GaussianGusts())).sample(jax.random.PRNGKey(7))
    assert not _leaves_equal(a, b)


def test_constant_wind():
    fam = D.ConstantWind(velocity=(3.0, 4.0, -1.0))
    np.testing.assert_array_equal(np.asarray(fam.wind(fam.nominal(), 9.0, jnp.ones(3))),
                                  [3.0, 4.0, -1.0])
    # Default spreads are 0: samples equal the nominal.
    assert _leaves_equal(fam.sample(jax.random.PRNGKey(0)), fam.nominal())
    spread = D.ConstantWind(velocity=(3.0, 4.0, -1.0), speed_spread=0.2, direction_spread=0.3)
    v = np.asarray(jax.jit(jax.vmap(spread.sample))(_keys(256)))
    scale = np.hypot(v[:, 0], v[:, 1]) / 5.0
    assert np.all((scale >= 0.8 - 1e-6) & (scale <= 1.2 + 1e-6)) and np.ptp(scale) > 0.2
    np.testing.assert_allclose(v[:, 2], -scale, rtol=1e-5)
    yaw = np.arctan2(v[:, 1], v[:, 0]) - np.arctan2(4.0, 3.0)
    assert np.all(np.abs(yaw) <= 0.3 + 1e-6) and np.ptp(yaw) > 0.3


# --- the fan ------------------------------------------------------------------------------------

_fan_mean = jax.jit(jax.vmap(FAN.mean_speed))


def test_fan_calibration_in_the_flight_area():
    assert FAN.direction == pytest.approx((0.0, -1.0, 0.0))
    assert FAN.exit_speed == pytest.approx(6.33, abs=0.01)
    # On the jet axis across the flight area (y from +1.5, fan side, to -1.5) at 1.5 m altitude,
    # the flight disk on a grid, and the circle's sides (1.5 m off the axis): one call.
    y = np.linspace(1.5, -1.5, 61)
    axis_pts = np.stack([0 * y, y, -1.5 + 0 * y], axis=1)
    g = np.linspace(-1.5, 1.5, 41)
    X, Y = np.meshgrid(g, g)
    inside = X**2 + Y**2 <= 1.5**2 + 1e-9
    disk_pts = np.stack([X[inside], Y[inside], -1.5 + 0 * X[inside]], axis=1)
    side_pts = np.array([[1.5, 0.0, -1.5], [-1.5, 0.0, -1.5]])
    speeds = np.asarray(_fan_mean(jnp.asarray(np.concatenate([axis_pts, disk_pts, side_pts]))))
    axis, disk, side = speeds[:61], speeds[61:-2], speeds[-2:]
    assert axis[0] == pytest.approx(6.0, rel=1e-4)  # v_max at the fan-side edge
    assert axis[30] == pytest.approx(4.78, abs=0.02)  # the hover point (origin)
    assert axis[-1] == pytest.approx(3.62, abs=0.02)
    assert np.all((axis >= 3.5) & (axis <= 6.0 + 1e-4))
    assert np.all(np.diff(axis) < 0)  # decays away from the fan
    assert disk.max() == pytest.approx(6.0, rel=1e-3)  # nowhere in the flight area above v_max
    # the circle's sides, 1.5 m off the axis 3.6 m from the fan: the Gaussian profile of std
    # b = 0.3 + 0.08 x 3.6 m on the axial speed there, far below 1 m/s
    b = 0.3 + 0.08 * 3.6
    want = FAN.exit_speed * (1 + (3.6 / 3.0) ** 4) ** -0.25 * math.exp(-1.5**2 / (2 * b * b))
    np.testing.assert_allclose(side, want, rtol=1e-5)  # measured 1e-7 (float32)
    assert want < 1.0
    # The instantaneous wind at the hover point blows along -y, turbulence 15 % rms.
    _, w = _batch_grid(FAN)(_keys(256), jnp.linspace(0.0, 20.0, 41),
                            jnp.asarray([[0.0, 0.0, -1.5]]))
    wy = np.asarray(w)[..., 1].ravel()
    assert -wy.mean() == pytest.approx(4.78, rel=0.03)
    assert wy.std() == pytest.approx(0.15 * 4.78, rel=0.02)  # measured 0.2 % off
    assert -wy.min() < 7.0  # turbulent peaks at the hover point stay near "up to 6 m/s"


def test_fan_decays_with_distance_and_off_axis_and_is_zero_behind():
    s = np.linspace(0.5, 20.0, 80)
    on_axis_pts = FAN_POS + np.outer(s, [0.0, -1.0, 0.0])
    r = np.linspace(0.0, 3.0, 31)
    off_pts = FAN_POS + np.array([0.0, -3.0, 0.0]) + np.outer(r, [0.6, 0.0, 0.8])
    behind_pts = FAN_POS + np.outer(np.linspace(0.31, 5.0, 10), [0.0, 1.0, 0.0])
    speeds = np.asarray(_fan_mean(jnp.asarray(
        np.concatenate([on_axis_pts, off_pts, behind_pts, FAN_POS[None]]))))
    on_axis, off, behind, at_fan = speeds[:80], speeds[80:111], speeds[111:121], speeds[121]
    assert np.all(np.diff(on_axis) < 0)
    # on the axis the potential core joins the 1/s decay: U_e (1 + (s / L_c)^4)^(-1/4)
    np.testing.assert_allclose(on_axis, FAN.exit_speed * (1 + (s / 3.0) ** 4) ** -0.25,
                               rtol=1e-5)  # measured 1.7e-7
    # Far field: 1/s decay (round jet).
    np.testing.assert_allclose(on_axis[-1] * s[-1] / (on_axis[-10] * s[-10]), 1.0,
                               atol=2e-4)  # measured 7.6e-5 off at 18-20 m
    # off the axis (3 m from the fan, where b = 0.3 + 0.08 x 3 m) the profile is a Gaussian
    b = 0.3 + 0.08 * 3.0
    np.testing.assert_allclose(off / off[0], np.exp(-r**2 / (2 * b * b)), rtol=1e-5)  # 1.9e-6
    np.testing.assert_array_equal(behind, 0.0)
    assert at_fan == pytest.approx(FAN.exit_speed, rel=1e-6)


_fan_jac = jax.jit(jax.jacrev(FAN.wind, argnums=(1, 2)))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3), st.floats(0.0, 50.0))
def test_fan_gradient_finite_near_the_fan(offset, t):
    # Points in a 1 m box around the fan (behind, on the axis, at the outlet).
    p = jnp.asarray(FAN_POS + np.asarray(offset), dtype=jnp.float32)
    jt, jp = _fan_jac(FAN.nominal(), jnp.asarray(t, jnp.float32), p)
    assert np.all(np.isfinite(np.asarray(jt))) and np.all(np.isfinite(np.asarray(jp)))


def test_fan_custom_direction_and_gusting():
    fan = D.FanJet(position=(2.0, 0.0, -1.0), direction=(-2.0, 0.0, 0.0), gusting=1.0,
                   turbulence=0.0, gust_period=4.0)
    assert fan.direction == (-1.0, 0.0, 0.0)
    # Gust phase 0: envelope 1 - (1 + sin(2 pi t / 4)) / 2: fully on at t = 3, off at t = 1.
    w = np.asarray(_grid(fan)(fan.nominal(), jnp.asarray([3.0, 1.0]),
                              jnp.asarray([[0.0, 0.0, -1.0]])))[:, 0]
    assert w[0, 0] < -1.0 and np.allclose(w[0, 1:], 0.0)
    np.testing.assert_allclose(w[1], 0.0, atol=1e-6)


# --- Dryden -------------------------------------------------------------------------------------


def test_dryden_parameters_mil_f_8785c():
    dr = D.Dryden()
    h_ft = 1.5 / 0.3048
    lu = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2 * 0.3048
    assert dr.length_scales == pytest.approx((lu, lu, 1.5))
    assert dr.length_scales[0] == pytest.approx(11.66, abs=0.01)
    sw = 0.1 * 15 * 0.514444
    assert dr.sigmas == pytest.approx((sw / 0.18105 ** 0.4,) * 2 + (sw,), rel=1e-4)
    assert D.Dryden(intensity="severe").sigmas[2] == pytest.approx(3 * sw)
    assert D.Dryden(w20=10.0).sigmas[2] == pytest.approx(1.0)


def test_dryden_variance_and_correlation_match_the_spectra():
    dr = D.Dryden()
    su, sv, sw = dr.sigmas
    lu, _, lw = dr.length_scales
    V = dr.airspeed
    # Times: three for the variance; then lags L_u / V and L_w / V after the first one.
    times = np.array([1.0, 3.7, 20.0, 1.0 + lu / V, 1.0 + lw / V], dtype=np.float32)
    _, w = _batch_grid(dr)(_keys(4000, seed=11), times, jnp.asarray([[0.4, -0.3, -1.5]]))
    w = np.asarray(w)[:, :, 0]  # (draws, times, 3)
    var = (w[:, :3] ** 2).mean(axis=(0, 1))  # zero-mean field (no mean wind)
    np.testing.assert_allclose(var, [su**2, sv**2, sw**2], rtol=0.15)
    assert np.abs(w.mean(axis=(0, 1))).max() < 0.1 * sw
    # Ensemble correlation at a separation of one length scale: the Dryden spectra give
    # R_u(L_u) = e^-1 sigma_u^2 and R_w(L_w) = e^-1 / 2 sigma_w^2.
    corr_u = (w[:, 0, 0] * w[:, 3, 0]).mean() / su**2
    corr_w = (w[:, 0, 2] * w[:, 4, 2]).mean() / sw**2
    assert corr_u == pytest.approx(math.exp(-1), abs=0.06)
    assert corr_w == pytest.approx(0.5 * math.exp(-1), abs=0.06)


def test_dryden_frozen_field_axes_and_mean_wind():
    dr = D.Dryden(heading=math.pi / 2, mean_speed=3.0)  # wind toward east (+y)
    V = dr.airspeed
    # Frozen field: moving with the wind by V dt gives the same turbulence.
    t = np.concatenate([[1.0, 1.5], np.linspace(0.0, 600.0, 6001)]).astype(np.float32)
    p = jnp.asarray([[0.0, 0.0, -1.5], [0.0, 0.5 * V, -1.5]])
    w = np.asarray(_grid(dr)(jax.jit(dr.sample)(jax.random.PRNGKey(0)), t, p))
    np.testing.assert_allclose(w[0, 0], w[1, 1], rtol=1e-4, atol=1e-5)
    assert w[2:, 0, 1].mean() == pytest.approx(3.0, abs=0.5)


def test_dryden_components_and_their_rotation_to_ned():
    """At heading 0 the wind is the spectral sums themselves: u (plus the mean wind) along
    north, v along e3 x e = east, w down; at any other heading h it is that wind turned by h
    about the vertical, at the turned point (the test above, at pi/2, cannot tell a reflection
    or the sign of v from the right rotation)."""
    base = D.Dryden(mean_speed=2.0)
    draw = jax.jit(base.sample)(jax.random.PRNGKey(3))
    t = np.array([0.0, 0.7, 2.3], dtype=np.float32)
    p0 = np.random.default_rng(0).uniform(-3.0, 3.0, size=(5, 3)).astype(np.float32)
    w0 = np.asarray(_grid(base)(draw, t, jnp.asarray(p0)), dtype=float)  # (times, points, 3)
    xi = p0[None, :, 0].astype(float) - base.airspeed * t[:, None].astype(float)
    amp = np.asarray(base.sigmas) * math.sqrt(2.0 / base.n_modes)
    sums = amp * np.cos(np.asarray(draw.omega, float) * xi[..., None, None]
                        + np.asarray(draw.phase, float)).sum(axis=-1)
    sums[..., 0] += base.mean_speed
    np.testing.assert_allclose(w0, sums, rtol=0, atol=1e-4)
    for h in (0.7, -2.2):
        c, s = math.cos(h), math.sin(h)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        turned = D.Dryden(mean_speed=2.0, heading=h)
        wh = np.asarray(_grid(turned)(draw, t, jnp.asarray((p0 @ R.T).astype(np.float32))))
        np.testing.assert_allclose(wh, w0 @ R.T, rtol=0, atol=1e-4, err_msg=f"heading {h}")


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 0.999))
def test_dryden_transverse_inverse_cdf(q):
    x = float(_inv_cdf(jnp.asarray(q, dtype=jnp.float32)))
    assert D._cdf_trans(x) == pytest.approx(q, abs=1e-5)


_inv_cdf = jax.jit(D._inv_cdf_trans)


# --- registry and validation --------------------------------------------------------------------


def test_registry_and_make():
    assert set(D.FAMILIES) == {"none", "persistent", "gust", "fan", "dryden", "constant"}
    for name, cls in D.FAMILIES.items():
        fam = D.make(name)
        assert type(fam) is cls and hash(fam) == hash(D.make(name))
    assert D.make("gust", n_gusts=2).n_gusts == 2
    with pytest.raises(JaxquadError, match=r"unknown disturbance 'tornado'.*dryden.*persistent"):
        D.make("tornado")
    with pytest.raises(JaxquadError, match="amplitud"):
        D.make("gust", amplitud=(1, 1, 1))


@pytest.mark.parametrize("build, match", [
    (lambda: D.GaussianGusts(width=(0.0, 1.0)), r"GaussianGusts\.width .*low > 0"),
    (lambda: D.GaussianGusts(t_window=(8.0, 2.0)), r"GaussianGusts\.t_window .*low <= high"),
    (lambda: D.GaussianGusts(n_gusts=0), r"GaussianGusts\.n_gusts .*>= 1"),
    (lambda: D.GaussianGusts(amplitude=(1.0, 2.0)), r"GaussianGusts\.amplitude .*3 entries"),
    (lambda: D.PersistentWind(scale=float("nan")), r"PersistentWind\.scale .*finite"),
    (lambda: D.FanJet(direction=(0.0, 0.0, 0.0)), r"FanJet\.direction .*nonzero"),
    (lambda: D.FanJet(position=(0.0, 0.0, -1.0)), r"FanJet: .*vertical axis"),
    (lambda: D.FanJet(gusting=1.5), r"FanJet\.gusting .*\[0, 1\]"),
    (lambda: D.FanJet(core_radius=0.0), r"FanJet\.core_radius .*> 0"),
    (lambda: D.Dryden(intensity="hurricane"), r"Dryden\.intensity .*light, moderate"),
    (lambda: D.Dryden(airspeed=0.0), r"Dryden\.airspeed .*> 0"),
    (lambda: D.Dryden(altitude_m=1000.0), r"Dryden\.altitude_m .*at most 304.8 m"),
    (lambda: D.ConstantWind(velocity="fast"), r"ConstantWind\.velocity .*numbers"),
    (lambda: D.Combined((D.NoWind(), "wind")), r"Combined\.parts .*'wind'"),
])
def test_invalid_configurations_raise(build, match):
    with pytest.raises(JaxquadError, match=match):
        build()
