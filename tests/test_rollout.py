import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.control import controllers as C
from jaxquad.simulation import metrics as M
from jaxquad.simulation import rollout as ro
from jaxquad.simulation import scenarios as scn
from jaxquad.errors import JaxquadError


def test_circle_tracking_numbers():
    """The circle's tracking after the 5 s transient, within 3x of what it flies: RMSE 0.0145
    mm, the yaw 0.13 deg off the path tangent; in the persistent wind RMSE 1.09 mm, the largest
    error 1.9 mm, no saturation."""
    m = ro.simulate("circle", duration=15.0).metrics
    assert float(m.rmse_m) < 4.5e-5 and 0.05 < float(m.heading_error_max_deg) < 0.4
    m = ro.simulate("circle", wind="persistent", duration=15.0).metrics
    assert 3e-4 < float(m.rmse_m) < 3.3e-3
    assert float(np.max(m.max_abs_error_m)) < 5.7e-3
    assert float(m.saturation_fraction) == 0.0


def test_log_fields_and_shapes():
    res = ro.simulate("sim-wind", duration=2.0)
    n = 400
    L = res.log
    assert L.t.shape == (n,) and L.p.shape == (n, 3) and L.R.shape == (n, 3, 3)
    assert L.rotor.shape == (n, 4) and L.ref.p.shape == (n, 3) and L.wind.shape == (n, 3)
    np.testing.assert_allclose(L.t[1] - L.t[0], 0.005, rtol=1e-5)
    assert np.all(np.isfinite(L.p))
    # the logged wind is the paper's persistent wind
    t = np.asarray(L.t)
    v = np.sin(0.8 * np.pi * t) + np.cos(0.2 * np.pi * t) + np.sin(0.4 * np.pi * t) + np.cos(
        0.6 * np.pi * t)
    np.testing.assert_allclose(L.wind[:, 0], v, atol=1e-5)


# The batched flights of this file: 4 circles in the persistent wind, 1 s (one compiled program
# per gain / vehicle layout, shared by the tests below)
BATCH = dict(n=4, wind="persistent", duration=1.0)


def test_batch_over_keys_and_gains():
    res = ro.simulate_batch("circle", "st", key=jax.random.key(1), **BATCH)
    assert res.metrics.rmse_m.shape == (4,)
    assert np.all(np.isfinite(res.metrics.rmse_m))
    assert len(set(np.round(np.asarray(res.metrics.rmse_m), 7))) == 4  # different draws
    gains = jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x)] * 4), C.STGains())
    res2 = ro.simulate_batch("circle", "st", gains=gains, key=jax.random.key(1),
                             batch_gains=True, **BATCH)
    np.testing.assert_allclose(res2.metrics.rmse_m, res.metrics.rmse_m, rtol=1e-4)


def test_per_run_gains_every_form_gives_the_runs_of_those_gains():
    """batch_gains=True: a {name: values} dict, a list of dicts, a list of pytrees and a
    stacked pytree are one batch; run i is the flight of gains i (against a batch sharing gains
    i over the same draws); a scalar gain broadcasts against per-axis values."""
    kw = dict(key=jax.random.key(2), **BATCH)
    ks = [1.0, 2.0, 3.0, 4.0]
    forms = [{"k_n": np.array(ks), "H_a": 25.0}, [{"k_n": k, "H_a": 25.0} for k in ks],
             [C.STGains(k_n=k, H_a=25.0) for k in ks],
             C.stack_gains([C.STGains(k_n=k, H_a=25.0) for k in ks])]
    rm = [np.asarray(ro.simulate_batch("circle", gains=g, batch_gains=True, **kw).metrics.rmse_m)
          for g in forms]
    for r in rm[1:]:
        np.testing.assert_array_equal(r, rm[0])
    for i, k in enumerate(ks):
        shared = ro.simulate_batch("circle", gains={"k_n": k, "H_a": 25.0}, **kw).metrics.rmse_m
        np.testing.assert_allclose(rm[0][i], np.asarray(shared)[i], rtol=1e-5)
    assert len(set(rm[0].tolist())) == 4
    st = C.stack_gains([C.STGains(k_n=1.0), C.STGains(k_n=[1.0, 2.0, 3.0])])
    assert st.k_n.shape == (2, 3) and st.H_n.shape == (2,) and st.c_n is None
    np.testing.assert_array_equal(st.k_n[0], [1.0, 1.0, 1.0])
    params = [ro.default_params()] * 4
    a = ro.simulate_batch("circle", params=params, batch_params=True, **kw).metrics.rmse_m
    np.testing.assert_allclose(a, ro.simulate_batch("circle", **kw).metrics.rmse_m, rtol=1e-5)


@pytest.mark.parametrize("call, match", [
    (dict(gains=[C.STGains()] * 2, batch_gains=True), "2 per-run values for n = 3"),
    (dict(gains=C.stack_gains([C.STGains()] * 2), batch_gains=True),
     r"gains\.k_n has a leading axis of 2; .* n = 3"),
    (dict(batch_gains=True), "needs per-run gains"),
    (dict(gains={"k_n": [1.0, 2.0, 3.0]}, batch_gains=True), "ambiguous"),
    (dict(gains=[C.STGains(c_n=1.0), C.STGains(), C.STGains()], batch_gains=True),
     "c_n is None .* in some runs"),
    (dict(gains=[C.STGains(), C.PDGains(), C.STGains()], batch_gains=True),
     r"gains\[1\] is a PDGains"),
    (dict(gains=C.PDGains()), "PDGains but the st-corrected controller takes STGains"),
    (dict(gains={"k_n": [1.0, -2.0, 3.0, 4.0]}, batch_gains=True, n=4), "k_n must be > 0"),
    (dict(params=ro.default_params(), batch_params=True), "params.mass has a scalar"),
    (dict(params=[ro.default_params(), {}, ro.default_params()], batch_params=True),
     r"params\[1\] must be a VehicleParams"),
    (dict(params={"mass": 1.0}), "params must be a VehicleParams"),
    (dict(n=0), "n must be a positive integer"),
])
def test_simulate_batch_bad_per_run_inputs_are_one_line_errors(call, match):
    kw = dict(key=jax.random.key(2), n=3, duration=0.05) | call
    with pytest.raises(JaxquadError, match=match):
        ro.simulate_batch("circle", **kw)


def test_same_key_same_result_and_no_retrace():
    k = jax.random.key(3)
    a = ro.simulate("sim-wind", key=k, duration=2.0).metrics  # test_log_fields_and_shapes' program
    size = ro.run._cache_size()
    b = ro.simulate("sim-wind", key=k, duration=2.0).metrics
    assert ro.run._cache_size() == size  # the second call did not compile again
    np.testing.assert_array_equal(np.asarray(a.rmse_m), np.asarray(b.rmse_m))


def test_failure_is_flagged_and_metrics_stay_finite():
    # the literal paper surface from a 60 deg error flips the vehicle: flagged; the objective's
    # metrics (rollout, run) finite, simulate's scores NaN (a lost vehicle has no score)
    sc = scn.get("hover-fan", wind="none", duration=6.0).replace(
        initial_attitude_error=(1.0, 0.0, 0.0), transient=0.0)
    con = C.super_twisting(surface="paper")
    m = ro.simulate(sc, con).metrics
    assert bool(m.failed)
    assert 0.12 < float(m.fail_time) < 0.48  # lost at 0.24 s
    assert all(np.all(np.isnan(np.asarray(getattr(m, k)))) for k in M.SCORES)
    raw = ro.run(ro.RolloutConfig(sc, con), C.STGains(), ro.default_params(),
                 sc.disturbance.nominal()).metrics  # the same program
    assert float(raw.fail_time) == float(m.fail_time)
    for name, x in zip(raw._fields, raw):
        assert np.all(np.isfinite(np.asarray(x))), (name, x)


def test_gradient_through_rollout_is_finite():
    sc = scn.get("circle", wind="persistent", duration=0.5)
    cfg = ro.RolloutConfig(sc, C.super_twisting(), log=False, integrator="euler")
    p = ro.default_params()
    draw = sc.disturbance.nominal()

    def loss(g):
        return ro.rollout(cfg, g, p, draw).metrics.mse_m2

    g = jax.jit(jax.grad(loss))(C.STGains())
    leaves = jax.tree_util.tree_leaves(g)
    assert len(leaves) == 6 and all(np.isfinite(float(x)) for x in leaves)
    # and it reaches the gains: a stopped derivative would be finite too (all zeros)
    assert float(g.k_n) != 0.0 and float(g.H_n) != 0.0


def test_metrics_are_those_of_the_logged_flight():
    """Every metric recomputed in float64 NumPy from the log of a flight that saturates
    (the PD in the persistent wind from the helix's start, transient 0: 8 % of the steps)."""
    import dataclasses

    sc = dataclasses.replace(scn.get("sim-wind", duration=2.0), transient=0.0)
    res = ro.simulate(sc, "pd", integrator="euler")
    m, L = res.metrics, res.log
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    e = f64(L.p) - f64(L.ref.p)
    f = f64(L.rotor)
    x0 = ro.initial_state(sc, ro.default_params(), heading=C.pd().heading)
    prev = np.vstack([f64(x0.rotor)[None], f[:-1]])
    R, Rd = f64(L.R), f64(L.R_d)
    sat = np.asarray(L.sat_rotor) | np.asarray(L.sat_un)
    vx, vy = f64(L.ref.v[:, 0]), f64(L.ref.v[:, 1])
    moving = np.hypot(vx, vy) > 0.1
    dyaw = np.angle(np.exp(1j * (f64(L.yaw) - np.arctan2(vy, vx))))
    assert not bool(m.failed) and 0.05 < sat.mean() < 0.2 and moving.all()
    want = {"rmse_m": np.sqrt(np.mean(np.sum(e ** 2, axis=1))),
            "attitude_error_mean": np.mean(0.5 * (3 - np.einsum("kij,kij->k", R, Rd))),
            "effort": np.mean(np.sum(f ** 2, axis=1)),
            "chattering_index": np.sum(np.abs(f - prev)) / (len(f) * 0.005),
            "saturation_fraction": sat.mean(),
            "heading_error_max_deg": np.degrees(np.max(np.abs(dyaw)))}
    for name, v in want.items():
        np.testing.assert_allclose(float(getattr(m, name)), v, rtol=2e-4, err_msg=name)
    np.testing.assert_allclose(f64(m.max_abs_error_m), np.max(np.abs(e), axis=0), rtol=1e-5)


def test_config_validation():
    sc = scn.get("circle")
    for kw, match in [(dict(dt=0.0), "dt and control_dt must be finite and > 0"),
                      (dict(control_dt=float("inf")), "dt and control_dt must be finite"),
                      (dict(duration=float("inf")), "duration must be finite"),
                      (dict(duration=0.002), "shorter than one control step"),
                      (dict(control_dt=0.0015), r"control_dt \(0.0015\) must be a whole multiple"),
                      (dict(integrator="verlet"), "unknown integrator 'verlet'")]:
        with pytest.raises(JaxquadError, match=match):
            ro.RolloutConfig(sc, C.super_twisting(), **kw)
    with pytest.raises(JaxquadError, match=r"unknown metric\(s\) rms;"):
        ro.rollout(ro.RolloutConfig(sc, C.super_twisting()), C.STGains(), ro.default_params(),
                   sc.disturbance.nominal(), metrics=("rmse_m", "rms"))
    # a flight shorter than the transient measured nothing and reported RMSE 0 (a perfect run):
    # the duration override caps the transient as simulate(duration=) does
    cfg = ro.RolloutConfig(scn.get("sim-nominal"), C.super_twisting(), duration=1.0,
                           log=False, integrator="euler")
    assert cfg.scenario.transient == 0.5 and cfg.total_time == 1.0
    m = ro.run(cfg, C.STGains(), ro.default_params(), cfg.scenario.disturbance.nominal())
    assert float(m.metrics.rmse_m) > 0.1  # it starts 0.47 m off the helix
    for kw, match in [(dict(duration=3.0), r"transient must be in \[0, duration = 3.0\)"),
                      (dict(transient=-1.0), "transient must be in"),
                      (dict(duration=float("nan")), "duration must be finite and > 0"),
                      (dict(initial_offset=(0.0, 0.0)),
                       "Scenario circle: initial_offset must have 3 components, got 2"),
                      (dict(initial_offset=0.3), "initial_offset must be a sequence of 3"),
                      (dict(initial_attitude_error=(float("nan"), 0, 0)),
                       r"initial_attitude_error\[0\] must be finite")]:
        with pytest.raises(JaxquadError, match=match):
            sc.replace(**kw)


def test_the_start_faces_the_guidance_frame_on_a_slow_path():
    """initial_state's yaw is the guidance frame's heading, blend included: a hard switch to the
    tangent started a 9 mm/s circle 79 deg off its first R_d."""
    import jaxquad.control.trajectories as T

    slow = scn.get("circle").replace(trajectory=T.Circle(radius=1.5, period=1000.0))
    p = ro.default_params()
    x0 = ro.initial_state(slow, p)
    con = C.super_twisting()
    cs = con.init(con.default_gains(), p, x0, slow.trajectory(0.0))
    cos = float(np.trace(np.asarray(x0.R).T @ np.asarray(cs.R_d)) - 1) / 2
    assert np.degrees(np.arccos(min(cos, 1.0))) < 0.5


# The flight that flips: the literal paper surface from a 60 deg attitude error, on the fan's
# hover; it fails at 0.24 s, inside these 0.5 s
def _flipping(duration=0.5):
    return scn.get("hover-fan", wind="none", duration=duration).replace(
        initial_attitude_error=(1.0, 0.0, 0.0), transient=0.0)


def test_a_run_measuring_some_metrics_gives_their_values_and_nan_for_the_rest():
    """rollout(..., metrics=): the measured metrics (and the failure flag and time, always)
    equal a full run's, on a run that fails mid-flight; the others are NaN."""
    sc = _flipping()
    con, p, draw = C.super_twisting(surface="paper"), ro.default_params(), sc.disturbance.nominal()
    measured = ("mse_m2", "chattering_index")

    def run(measure):
        cfg = ro.RolloutConfig(sc, con, log=False, integrator="euler")
        return jax.jit(lambda g: ro.rollout(cfg, g, p, draw, metrics=measure).metrics)(
            C.STGains())

    full, part = run(None), run(measured)
    assert bool(full.failed) and 0.1 < float(full.fail_time) < 0.4
    for name in M.Metrics._fields:
        a, b = np.asarray(getattr(full, name)), np.asarray(getattr(part, name))
        if name in measured + ("rmse_m", "failed", "fail_time"):  # rmse: the MSE's sum
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            assert np.all(np.isnan(b)) and np.all(np.isfinite(a)), name


def test_attitude_error_metric():
    R = jnp.eye(3)
    assert float(M.attitude_error(R, R)) == 0.0
    Rz = jnp.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    assert float(M.attitude_error(R, Rz)) == 2.0


def test_blocked_batch_matches_one_vmap():
    """rollout_batch in padded blocks (lax.map over vmapped blocks) flies the same runs as one
    vmap over the whole batch, also with per-run gains, and keeps the batch order."""
    sc = scn.get("circle", wind="persistent", duration=0.5)
    con = C.make("st")
    cfg = ro.RolloutConfig(sc, con, integrator="euler", log=False)
    g, p = con.default_gains(), ro.default_params()
    draws = ro.sample_draws(sc.disturbance, jax.random.key(3), 37)
    scale = jnp.linspace(0.5, 2.0, 37)  # every gain of run i times scale[i]

    def per_run(s):
        return jax.tree_util.tree_map(lambda x: s * jnp.broadcast_to(x, (37,)), g)

    def batch(chunk, axes):
        return jax.jit(lambda gg, d: ro.rollout_batch(cfg, gg, p, d, axes, chunk=chunk).metrics)

    one = batch(0, (0, None))  # one vmap, per-run gains: the reference for both blocked runs
    for gains, axes, ref in ((g, (None, None), per_run(jnp.ones(37))),
                             (per_run(scale), (0, None), per_run(scale))):
        want, blocked = one(ref, draws), batch(8, axes)(gains, draws)
        for a, b in zip(want, blocked):
            assert a.shape == b.shape and a.shape[0] == 37
            # float32: different batch shapes compile to differently vectorized code
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-7)
    # per-run gains really differ run by run (so the block order is tested)
    assert float(jnp.std(want.rmse_m)) > 0


def test_tie_to_keeps_values_exact_and_compiles_away():
    """`tie_to` (the rollout's initial carry, the soa substeps' carry) changes no value, even
    for a non-finite input, nor an integer's or a flag's, has an exactly zero derivative,
    batches every leaf under a vmap over its inputs (so a scan body is batched once), and XLA
    removes it."""
    from jaxquad.math.pytree import tie_to

    tree = (jnp.array([1.0, -2.0, 3.0]), jnp.arange(2), jnp.float32(0.5), jnp.array(True))

    def traced(g):  # under the vmap a leaf left unbatched would stay a constant
        out = tie_to(g, tree)
        assert all(isinstance(a, jax.core.Tracer) for a in out)
        return out

    batched = jax.vmap(traced)(jnp.ones((5, 2)))
    for a, b in zip(batched, tree):
        assert a.shape == (5,) + b.shape and a.dtype == b.dtype
        assert np.array_equal(np.asarray(a), np.broadcast_to(np.asarray(b), a.shape))
    for g in (1.5, jnp.inf, jnp.nan):
        out = tie_to({"k": jnp.float32(g), "n": 3}, tree)
        for a, b in zip(out, tree):
            assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    _, tangents = jax.jvp(lambda g: tie_to(g, tree[0]), (jnp.float32(2.0),),
                          (jnp.float32(1.0),))
    assert np.array_equal(np.asarray(tangents), np.zeros(3))
    hlo = jax.jit(lambda g, x: tie_to(g, x)).lower(1.0, tree[0]).compile().as_text()
    assert "select" not in hlo and "reduce" not in hlo
    assert tie_to(jnp.arange(3), tree) is tree  # no float input: nothing to tie to
    # a PRNG key (a sensing-noise carry) has no value to tie: it passes through
    key = jax.random.key(7)
    out = jax.vmap(lambda g: tie_to(g, key))(jnp.ones((2, 1)))
    assert np.array_equal(jax.random.key_data(out), np.broadcast_to(jax.random.key_data(key),
                                                                    (2, 2)))


def test_failure_proximity_is_zero_in_clean_flight_and_smooth_toward_a_failure():
    """The smooth part of the failure penalty: 0 for a clean run; for a run that flips (the
    literal paper surface from 60 deg) positive, with a finite, nonzero derivative in the gains
    where the failure flag has none; `failure_margin` is 0 inside its margins and C^1 at them."""
    # the circle's 2 s Euler flight, the CLI tests' too (test_cli, test_reliability)
    clean = ro.simulate("circle", duration=2.0, integrator="euler").metrics
    assert float(clean.failure_proximity) == 0.0 and not bool(clean.failed)

    cfg = ro.RolloutConfig(_flipping(), C.super_twisting(surface="paper"), log=False,
                           integrator="euler")
    p, draw = ro.default_params(), cfg.scenario.disturbance.nominal()

    def smooth_and_flag(k_a):  # reverse mode, both rows in one program, the metrics beside
        m = ro.rollout(cfg, C.STGains(k_a=k_a), p, draw).metrics
        return jnp.stack([m.failure_proximity, m.failed.astype(jnp.float32)]), m

    (g, g_failed), m = jax.jit(jax.jacrev(smooth_and_flag, has_aux=True))(8.0)
    assert bool(m.failed) and float(m.failure_proximity) > 0.0
    assert np.isfinite(float(g)) and float(g) != 0.0
    assert float(g_failed) == 0.0

    E2, c = M.FAILURE_ERROR_M ** 2, M.MARGIN_COS_TILT
    inside = M.failure_margin(jnp.asarray([0.0, 0.2 * E2, 0.25 * E2]), jnp.asarray([1.0, 0.7, c]))
    np.testing.assert_array_equal(inside, 0.0)
    np.testing.assert_allclose(M.failure_margin(jnp.float32(0.36 * E2), jnp.float32(0.0)),
                               (0.36 - 0.25) ** 2 + c ** 2, rtol=1e-5)
    d = jax.grad(M.failure_margin, argnums=(0, 1))(jnp.float32(0.25 * E2), jnp.float32(c))
    np.testing.assert_array_equal(d, [0.0, 0.0])  # C^1 at the margins


def test_simulate_overrides_apply_to_scenario_objects_and_the_start_faces_the_heading():
    """duration= reaches a Scenario object as it does a preset name (it was ignored), wind=
    takes a disturbance family with a preset name too, and the initial yaw is the one the
    controller's heading mode asks for (heading="fixed" started 90 deg off on the circle)."""
    from jaxquad.model import disturbances as D

    # the circle's 2 s Euler flight of test_failure_proximity_... (the same program)
    obj = scn.get("circle").replace(duration=3.0, transient=1.0)
    assert ro.simulate(obj, duration=2.0, integrator="euler").log.t.shape == (400,)
    with pytest.raises(JaxquadError, match="duration must be a positive number"):
        ro.simulate(obj, duration=-1.0)
    assert ro.simulate("circle", wind=D.NoWind(), duration=2.0,
                       integrator="euler").log.t.shape == (400,)
    assert C.make("st").heading == "tangent"  # "st" as named: the program flown above
    # the largest yaw rate: 0.30 rad/s measured along the tangent, 0.049 rad/s with a fixed yaw
    for con, yaw0, rate in (("st", np.pi / 2, 0.5), (C.make("st", heading="fixed"), 0.0, 0.15)):
        log = ro.simulate("circle", con, duration=2.0, integrator="euler").log
        np.testing.assert_allclose(float(log.yaw[0]), yaw0, atol=1e-6)
        assert float(np.abs(np.asarray(log.Omega)[:, 2]).max()) < rate, con


def test_the_package_exposes_simulate_and_its_modules():
    """Issue 3 names `jaxquad.simulate(...)`: the package exports it and the batched form."""
    import jaxquad

    assert jaxquad.simulate is ro.simulate and jaxquad.simulate_batch is ro.simulate_batch
    for name in jaxquad.__all__:
        assert getattr(jaxquad, name) is not None, name
