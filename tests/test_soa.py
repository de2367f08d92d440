"""The structure-of-arrays physics (`jaxquad.soa`) against the reference `dynamics.step`."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxquad import controllers as C
from jaxquad import disturbances as D
from jaxquad import dynamics, so3, soa
from jaxquad import rollout as ro
from jaxquad import scenarios as scn
from jaxquad.errors import JaxquadError
from jaxquad.params import ardrone2

vec = st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)


@settings(max_examples=30, deadline=None)
@given(vec, vec, st.lists(st.floats(-2.0, 2.0), min_size=9, max_size=9))
def test_vec3_mat3_algebra_matches_so3(a, b, m):
    a, b, M = np.array(a), np.array(b), np.array(m).reshape(3, 3)
    A, B, MM = soa.Vec3.of(a), soa.Vec3.of(b), soa.Mat3.of(M)
    np.testing.assert_allclose(A.cross(B).array(), np.cross(a, b), atol=1e-6)
    np.testing.assert_allclose(A.dot(B), a @ b, atol=1e-6)
    np.testing.assert_allclose((MM @ A).array(), M @ a, atol=1e-5)
    np.testing.assert_allclose((MM @ MM).array(), M @ M, atol=1e-5)
    np.testing.assert_allclose((2.0 * A - B + A).array(), 3 * a - b, atol=1e-6)
    np.testing.assert_allclose(soa.exp_small(A).array(), so3.exp_small(jnp.asarray(a)),
                               atol=1e-6)
    np.testing.assert_allclose(soa._exp_small_e3(A).array(),
                               np.asarray(so3.exp_small(jnp.asarray(a)))[:, 2], atol=1e-6)


def test_exp_coefficients_and_their_given_derivative_match_the_closed_forms(x64):
    # float64: the 8-term series; its truncation is below 1e-15 for |w| <= 1 rad
    t = np.linspace(0.01, 1.0, 25)
    x = jnp.asarray(t * t)
    a, b = soa._exp_coefficients(x)
    np.testing.assert_allclose(a, np.sin(t) / t, rtol=1e-13)
    one_minus_cos = 2 * np.sin(t / 2) ** 2  # without the cancellation of 1 - cos(t)
    np.testing.assert_allclose(b, one_minus_cos / t**2, rtol=1e-13)
    da_dx = (t * np.cos(t) - np.sin(t)) / (2 * t**3)  # d/dx = d/dt / (2 t)
    db_dx = (t * np.sin(t) - 2 * one_minus_cos) / (2 * t**4)
    ones = jnp.ones_like(x)
    _, (ta, tb) = jax.jvp(soa._exp_coefficients, (x,), (ones,))
    np.testing.assert_allclose(ta, da_dx, rtol=1e-9)
    np.testing.assert_allclose(tb, db_dx, rtol=1e-9)
    # reverse mode transposes the given tangent
    def weighted(x):
        a, b = soa._exp_coefficients(x)
        return jnp.sum(a + 3.0 * b)

    np.testing.assert_allclose(jax.grad(weighted)(x), da_dx + 3.0 * db_dx, rtol=1e-9)
    # and at 0 (hover, no turn) the derivatives are the series' first terms
    _, (ta0, tb0) = jax.jvp(soa._exp_coefficients, (jnp.zeros(()),), (jnp.ones(()),))
    np.testing.assert_allclose([ta0, tb0], [-1 / 6, -1 / 24], rtol=1e-15)


def test_jacobian_series_matches_the_closed_forms(x64):
    """The coefficients of SO(3)'s right Jacobian that the hand adjoint uses, and J_r itself:
    exp(hat(u + e du)) = exp(hat(u)) exp(hat(e J_r(u) du)) + O(e^2)."""
    t = np.linspace(0.01, 1.0, 25)
    b, c = soa._jacobian_series(jnp.asarray(t * t))
    np.testing.assert_allclose(b, 2 * np.sin(t / 2) ** 2 / t**2, rtol=1e-13)
    np.testing.assert_allclose(c, (t - np.sin(t)) / t**3, rtol=1e-9)  # cancellation in the ref
    u, du = jnp.array([0.3, -0.5, 0.7]), jnp.array([0.2, 0.1, -0.4])
    b, c = soa._jacobian_series(u @ u)
    jr_du = du - b * jnp.cross(u, du) + c * jnp.cross(u, jnp.cross(u, du))
    _, dE = jax.jvp(so3.exp, (u,), (du,))
    np.testing.assert_allclose(dE, so3.exp(u) @ so3.hat(jr_du), atol=1e-13)


def _vehicle(tilted_inertia: bool, motor_tau: float, lift: bool):
    kw = {"motor_tau": motor_tau}
    if tilted_inertia:  # products of inertia: the "full" path must use all of J
        J = np.diag([2.2e-3, 3.0e-3, 4.8e-3])
        J[0, 1] = J[1, 0] = 2e-4
        J[0, 2] = J[2, 0] = -1e-4
        kw["inertia"] = J
    if lift:
        kw.update(lift_area=0.02, side_area=0.01, aero_moment=np.array([1e-4, 2e-4, 1e-4]))
    return ardrone2(**kw)


def _exogenous(t, p):  # wind, force and torque varying in time and space
    return dynamics.Exogenous(
        wind=jnp.stack([1.5 * jnp.sin(3.0 * t), 0.5 + p[0], -0.3 * p[2]]),
        force=jnp.stack([0.05 * jnp.cos(t), -0.02, 0.01 * p[1]]),
        torque=jnp.stack([1e-4 * jnp.sin(t), -2e-4, 5e-5 * p[0]]))


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("tilted,tau,lift", [(False, 0.0, False), (True, 0.02, True)])
def test_substeps_match_the_reference_step_in_float64(x64, integrator, tilted, tau, lift):
    params = _vehicle(tilted, tau, lift).astype(jnp.float64)
    R = so3.exp(jnp.array([0.3, -0.2, 1.0]))
    x0 = dynamics.State(p=jnp.array([0.2, -0.1, -1.5]), v=jnp.array([0.4, -0.3, 0.1]), R=R,
                        Omega=jnp.array([0.8, -1.1, 0.5]), rotor=jnp.array([1.0, 1.1, 0.9, 1.05]))
    cmd = jnp.array([1.2, 0.9, 1.0, 1.1])
    dt, n, t0 = 1e-3, 5, 0.37
    aero = "full" if lift else "drag"
    ref = x0
    for i in range(n):
        ref = dynamics.step(params, ref, cmd, _exogenous(t0 + i * dt, ref.p), dt, integrator,
                            renormalize=False, aero=aero)
    inertias = ["full"] if tilted else ["full", "diagonal"]
    motor_models = ["lag"] if tau else ["lag", "ideal"]
    for inertia in inertias:
        for unroll in (False, True):
            for motors in motor_models:
                got = soa.substeps(params, x0, cmd, _exogenous, t0, dt, n, integrator, aero,
                                   inertia, unroll=unroll, motors=motors)
                for a, b in zip(got, ref):
                    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
    # ... and the state really moved (the comparison is not between two copies of x0)
    assert float(jnp.max(jnp.abs(ref.Omega - x0.Omega))) > 1e-3


def test_substeps_need_a_known_inertia_and_motor_model():
    p = ro.default_params()
    x0 = dynamics.hover_state(p)
    with pytest.raises(ValueError, match="unknown inertia model"):
        soa.substeps(p, x0, x0.rotor, lambda t, q: dynamics.Exogenous.zero(), 0.0, 1e-3, 2,
                     inertia="sparse")
    with pytest.raises(ValueError, match="unknown motor model"):
        soa.substeps(p, x0, x0.rotor, lambda t, q: dynamics.Exogenous.zero(), 0.0, 1e-3, 2,
                     motors="instant")


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_rollout_trajectories_match_the_reference_path(integrator):
    sc = scn.get("circle", wind="persistent", duration=2.0)
    p = ro.default_params()
    draws = ro.sample_draws(sc.disturbance, jax.random.key(3), 4)
    cfg = ro.RolloutConfig(sc, C.make("st"), integrator=integrator, physics="soa",
                           **dynamics.exact_models(p))
    assert (cfg.inertia, cfg.aerodynamics) == ("diagonal", "drag")
    fast = ro.rollout_batch(cfg, C.STGains(), p, draws)
    ref = ro.rollout_batch(dataclasses.replace(cfg, physics="reference"), C.STGains(), p, draws)
    # float32 over 400 control steps of a chattering closed loop (measured: 2e-7 m, 1e-5 rad/s)
    np.testing.assert_allclose(fast.log.p, ref.log.p, atol=2e-6)
    np.testing.assert_allclose(fast.log.R, ref.log.R, atol=1e-5)
    np.testing.assert_allclose(fast.log.Omega, ref.log.Omega, atol=2e-4)
    np.testing.assert_allclose(fast.metrics.rmse_m, ref.metrics.rmse_m, rtol=1e-3)


def test_gradient_through_the_soa_physics_matches_the_reference(x64):
    sc = scn.get("circle", wind="persistent", duration=0.2)
    p = ro.default_params(jnp.float64)
    draw = sc.disturbance.nominal()
    g0 = C.STGains()

    def loss(cfg, scale):
        g = dataclasses.replace(g0, k_n=g0.k_n * scale[0], H_a=g0.H_a * scale[1])
        return ro.rollout(cfg, g, p, draw).metrics.mse_m2

    cfg = ro.RolloutConfig(sc, C.make("st"), integrator="rk4", log=False, physics="soa",
                           **dynamics.exact_models(p))
    ones = jnp.ones(2)
    fast = jax.jacfwd(lambda s: loss(cfg, s))(ones)
    ref = jax.jacfwd(lambda s: loss(dataclasses.replace(cfg, physics="reference"), s))(ones)
    np.testing.assert_allclose(fast, ref, rtol=1e-7)
    np.testing.assert_allclose(jax.grad(lambda s: loss(cfg, s))(ones), ref, rtol=1e-7)
    assert np.all(np.abs(np.asarray(ref)) > 0)


def _random_state(key, dtype=jnp.float64):
    k = jax.random.split(key, 5)
    return dynamics.State(p=jnp.array([0.2, -0.1, -1.5]) + 0.1 * jax.random.normal(k[0], (3,)),
                          v=jax.random.normal(k[1], (3,)),
                          R=so3.exp(jax.random.normal(k[2], (3,))),
                          Omega=2.0 * jax.random.normal(k[3], (3,)),
                          rotor=1.0 + 0.2 * jax.random.normal(k[4], (4,)))


@pytest.mark.parametrize("inertia,tau,motors", [("diagonal", 0.0, "lag"),
                                                ("diagonal", 0.0, "ideal"),
                                                ("full", 0.02, "lag")])
def test_hand_adjoint_matches_jax_vjp_in_float64(x64, inertia, tau, motors):
    """The hand-written adjoint of the Euler substeps against JAX's derivative of the same
    function: random states and cotangents, a disturbance that depends on time and position
    (so the position's cotangent goes through it) and on a parameter that is differentiated.
    The hand adjoint takes the attitude's cotangent on SO(3): R's is the tangent part of JAX's
    (the same mu = vee(G R^T - R G^T)), and tangent itself; every other one is JAX's."""
    params = _vehicle(inertia == "full", tau, False).astype(jnp.float64)
    dt, n, t0 = 1e-3, 5, 0.37

    def exo_of(a):  # a scales the wind and the force: a differentiated disturbance parameter
        return lambda t, p: jax.tree_util.tree_map(lambda x: a * x, _exogenous(t, p))

    def run(adjoint, x, cmd, a):
        return soa.substeps(params, x, cmd, exo_of(a), t0, dt, n, "euler", "drag", inertia,
                            adjoint=adjoint, motors=motors)

    cmd, a = jnp.array([1.2, 0.2, 1.0, 1.1]), jnp.float64(1.3)
    for seed in range(3):
        x = _random_state(jax.random.key(seed))
        y_jax, pull_jax = jax.vjp(lambda *args: run("jax", *args), x, cmd, a)
        y_hand, pull_hand = jax.vjp(lambda *args: run("hand", *args), x, cmd, a)
        for u, w in zip(y_hand, y_jax):
            np.testing.assert_allclose(u, w, rtol=1e-13, atol=1e-14)
        ct = jax.tree_util.tree_map(
            lambda l: jax.random.normal(jax.random.key(10 + seed), l.shape, l.dtype), y_jax)
        want, got = pull_jax(ct), pull_hand(ct)
        R = soa.Mat3.of(x.R)
        mu_want, mu_got = (soa._angular_cotangent(soa.Mat3.of(c[0].R), R).array()
                           for c in (want, got))
        np.testing.assert_allclose(mu_got, mu_want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(got[0].R @ x.R.T, -(got[0].R @ x.R.T).T, atol=1e-12)
        # R's cotangent is live (it feeds the angular velocity's and the others)
        assert float(jnp.max(jnp.abs(mu_want))) > 1e-2
        strip = lambda c: (c[0]._replace(R=None), c[1], c[2])  # noqa: E731
        for u, w in zip(jax.tree_util.tree_leaves(strip(got)),
                        jax.tree_util.tree_leaves(strip(want))):
            np.testing.assert_allclose(u, w, rtol=1e-10, atol=1e-12)
        assert float(jnp.max(jnp.abs(want[0].p))) > 1e-3  # the position's cotangent is live
        assert float(jnp.max(jnp.abs(want[1]))) > 1e-3  # and the command's
    # the primal of the hand form (no derivative taken) is the plain loop itself
    for u, w in zip(run("hand", x, cmd, a), run("jax", x, cmd, a)):
        np.testing.assert_array_equal(u, w)


def test_hand_adjoint_refuses_what_it_does_not_differentiate(x64):
    params = ro.default_params(jnp.float64)
    x0 = dynamics.hover_state(params)
    zero = lambda t, q: dynamics.Exogenous.zero(jnp.float64)  # noqa: E731

    def run(mass, adjoint="hand", integrator="euler"):
        p = dataclasses.replace(params, mass=mass)
        return soa.substeps(p, x0, x0.rotor, zero, 0.0, 1e-3, 2, integrator, "drag",
                            adjoint=adjoint).v[2]

    with pytest.raises(ValueError, match="not the vehicle parameters"):
        jax.grad(run)(params.mass)
    assert np.isfinite(jax.grad(lambda m: run(m, "jax"))(params.mass))
    with pytest.raises(ValueError, match="integrator 'euler' and aero 'drag'"):
        run(params.mass, integrator="rk4")
    with pytest.raises(ValueError, match="unknown adjoint"):
        run(params.mass, adjoint="manual")
    with pytest.raises(JaxquadError, match="unknown adjoint"):
        ro.RolloutConfig(scn.get("circle"), C.make("st"), adjoint="manual")


def test_rollout_gradient_with_the_hand_adjoint_matches_jax(x64):
    """The tuner's reverse-mode gradient (every control step checkpointed, or chunks of them)
    with the physics' and the control law's hand-written adjoints (`soa`, `st_adjoint`),
    against JAX's derivative of the same rollout, all four gains."""
    sc = scn.get("circle-fan", duration=0.3)  # the fan's gust depends on the position
    p = ro.default_params(jnp.float64)
    draws = ro.sample_draws(sc.disturbance, jax.random.key(5), 2)
    g0 = C.STGains()
    cfg = ro.RolloutConfig(sc, C.make("st"), integrator="euler", log=False, physics="soa",
                           remat_steps=True, **dynamics.exact_models(p))

    def loss(cfg, s):
        g = dataclasses.replace(g0, k_n=g0.k_n * s[0], k_a=g0.k_a * s[1], H_n=g0.H_n * s[2],
                                H_a=g0.H_a * s[3])
        return jnp.mean(ro.rollout_batch(cfg, g, p, draws).metrics.mse_m2)

    ones = jnp.ones(4)
    ref = jax.grad(lambda s: loss(cfg, s))(ones)
    assert np.all(np.abs(np.asarray(ref)) > 0)
    assert "custom_vjp_call" not in str(jax.make_jaxpr(lambda s: loss(cfg, s))(ones))
    for remat in ({}, {"remat_steps": False, "remat_chunk": 12}):
        hand_cfg = dataclasses.replace(cfg, adjoint="hand", **remat)
        # the comparison is of two derivatives: the hand adjoints (custom_vjps) are in the
        # rollout that asks for them, and only there
        assert "custom_vjp_call" in str(jax.make_jaxpr(lambda s: loss(hand_cfg, s))(ones))
        hand = jax.grad(lambda s: loss(hand_cfg, s))(ones)
        np.testing.assert_allclose(hand, ref, rtol=1e-9)


def test_inertia_and_motor_model_choice_and_their_guards():
    assert dynamics.inertia_model(ardrone2()) == "diagonal"
    tilted = _vehicle(True, 0.0, False).astype(jnp.float32)
    assert dynamics.inertia_model(tilted) == "full"
    assert dynamics.exact_models(ardrone2(lift_area=0.01)) == {"aerodynamics": "full",
                                                               "inertia": "diagonal",
                                                               "motors": "ideal"}
    lagging = ardrone2(motor_tau=0.02)
    assert dynamics.motor_model(lagging) == "lag"
    sc = scn.get("hover-fan", duration=0.05)
    cfg = ro.RolloutConfig(sc, C.make("st"), inertia="diagonal")
    with pytest.raises(JaxquadError, match="inertia='diagonal' ignores"):
        ro.rollout(cfg, C.STGains(), tilted, sc.disturbance.nominal())
    with pytest.raises(JaxquadError, match="unknown inertia model"):
        ro.RolloutConfig(sc, C.make("st"), inertia="sparse")
    cfg = ro.RolloutConfig(sc, C.make("st"), motors="ideal")
    with pytest.raises(JaxquadError, match="motors='ideal' ignores"):
        ro.rollout(cfg, C.STGains(), lagging, sc.disturbance.nominal())
    with pytest.raises(JaxquadError, match="unknown motor model"):
        ro.RolloutConfig(sc, C.make("st"), motors="instant")
    with pytest.raises(JaxquadError, match="unknown physics implementation"):
        ro.RolloutConfig(sc, C.make("st"), physics="fast")


# (scenario, wind, controller, its options, integrator, per-run gains / vehicles / states)
BATCH_LAST_CASES = [
    ("circle", "persistent", "st", {}, "euler", False),
    ("circle", "gust", "st", {"surface": "paper"}, "rk4", True),
    ("lemniscate", "fan", "st", {"rates": "jvp", "heading": "fixed"}, "euler", True),
    ("hover-fan", None, "smc", {}, "rk4", False),
    ("circle", "dryden", "pd", {}, "euler", True),
    # a constant wind is a family (by name it would be ConstantWind's zero default)
    ("lemniscate", D.ConstantWind(velocity=(1.5, -1.0, 0.2), speed_spread=0.3,
                                  direction_spread=0.5), "lee", {}, "rk4", True),
]


@pytest.mark.parametrize("name,wind,con,options,integrator,per_run", BATCH_LAST_CASES)
def test_batch_last_block_matches_vmapped_rollouts_in_float64(x64, name, wind, con, options,
                                                              integrator, per_run):
    """`rollout_batch`'s soa blocks run batch-last (`_rollout_block`): the same flights, logs
    and metrics as `jax.vmap(rollout)` on the same physics, for every controller and disturbance
    family, with shared or per-run gains, vehicles and initial states; 3 runs, padded to
    `BLOCK_MIN` (so that a stray one-vehicle (3,) constant would raise, not broadcast)."""
    sc = scn.get(name, wind=wind, duration=1.0) if wind else scn.get(name, duration=1.0)
    controller = C.make(con, **options)
    p = ro.default_params(jnp.float64)
    cfg = ro.RolloutConfig(sc, controller, integrator=integrator, physics="soa",
                           **dynamics.exact_models(p))
    n = 3
    draws = ro.sample_draws(sc.disturbance, jax.random.key(5), n)
    gains = controller.default_gains()
    axes, state0 = (None, None), None
    if per_run:
        scale = jnp.linspace(0.8, 1.2, n)
        gains = jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float64) * scale.reshape((n,) + (1,) * jnp.ndim(a)),
            gains)
        p = jax.tree_util.tree_map(lambda a: jnp.stack([a] * n), p)
        p = p.replace(mass=p.mass * jnp.array([1.0, 1.1, 0.9]))
        x0 = ro.initial_state(sc, ro.default_params(jnp.float64), jnp.float64,
                              controller.heading)
        state0 = jax.tree_util.tree_map(lambda a: jnp.stack([a] * n), x0)
        state0 = state0._replace(p=state0.p + jnp.array([[0.0, 0.0, 0.0], [0.05, 0.0, -0.02],
                                                         [0.0, -0.03, 0.0]]))
        axes = (0, 0)
    block = ro.rollout_batch(cfg, gains, p, draws, axes, state0, devices=None)
    vmapped = jax.vmap(ro.rollout, in_axes=(None, axes[0], axes[1], 0, None if state0 is None
                                            else 0))(cfg, gains, p, draws, state0)
    assert block.log.p.shape == (n, cfg.n_control, 3)
    assert jax.tree_util.tree_structure(block) == jax.tree_util.tree_structure(vmapped)
    for a, b in zip(jax.tree_util.tree_leaves(block), jax.tree_util.tree_leaves(vmapped)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64),
                                   rtol=1e-9, atol=1e-9)
    assert float(np.ptp(np.asarray(block.metrics.rmse_m))) > 0  # the runs differ


def test_batch_last_block_vmaps_a_one_vehicle_controller(x64):
    """A controller that does not declare `batch_last` (a user's, written for one vehicle) sees
    one vehicle's arrays in a batch-last block, and flies as under `jax.vmap(rollout)`."""
    st = C.make("st")

    def update(gains, params, cs, state, ref, dt):
        assert state.p.shape == (3,) and state.R.shape == (3, 3) and ref.p.shape == (3,)
        assert params.inertia.shape == (3, 3)
        return st.update(gains, params, cs, state, ref, dt)

    mine = C.Controller(st.init, update, st.default_gains, "mine", st.heading)
    assert st.batch_last and not mine.batch_last
    sc = scn.get("circle", wind="persistent", duration=0.5)
    p = ro.default_params(jnp.float64)
    cfg = ro.RolloutConfig(sc, mine, integrator="euler", physics="soa",
                           **dynamics.exact_models(p))
    draws = ro.sample_draws(sc.disturbance, jax.random.key(2), 5)
    block = ro.rollout_batch(cfg, st.default_gains(), p, draws, devices=None)
    vmapped = jax.vmap(lambda d: ro.rollout(cfg, st.default_gains(), p, d))(draws)
    for a, b in zip(jax.tree_util.tree_leaves(block), jax.tree_util.tree_leaves(vmapped)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64),
                                   rtol=1e-9, atol=1e-9)


def test_batch_last_block_vmaps_a_one_vehicle_disturbance(x64):
    """A disturbance family written for one vehicle (here a built-in one's subclass that
    overrides `wind`, so `batch_last` is False) sees one vehicle's draw and position in a
    batch-last block, and flies as under `jax.vmap(rollout)`."""
    @dataclasses.dataclass(frozen=True)
    class Mine(D.PersistentWind):
        def wind(self, draw, t, p):
            assert draw.phase.shape == (3, 4) and p.shape == (3,)
            return super().wind(draw, t, p) + 0.1 * p

    assert not Mine.batch_last

    sc = dataclasses.replace(scn.get("circle", duration=0.5), disturbance=Mine())
    p = ro.default_params(jnp.float64)
    cfg = ro.RolloutConfig(sc, C.make("st"), integrator="euler", physics="soa",
                           **dynamics.exact_models(p))
    draws = ro.sample_draws(sc.disturbance, jax.random.key(2), 5)
    g = C.STGains()
    block = ro.rollout_batch(cfg, g, p, draws, devices=None)
    vmapped = jax.vmap(lambda d: ro.rollout(cfg, g, p, d))(draws)
    for a, b in zip(jax.tree_util.tree_leaves(block), jax.tree_util.tree_leaves(vmapped)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64),
                                   rtol=1e-9, atol=1e-9)


def test_auto_physics_takes_soa_for_wide_blocks_only(monkeypatch):
    calls = []
    real = soa.substeps
    monkeypatch.setattr(soa, "substeps", lambda *a, **k: calls.append(1) or real(*a, **k))
    sc = scn.get("hover-fan", duration=0.01)
    p = ro.default_params()
    cfg = ro.RolloutConfig(sc, C.make("st"), integrator="euler", log=False)
    assert cfg.physics == "auto"
    for n, chunk, expected in ((ro.SOA_MIN_BATCH - 1, None, 0), (ro.SOA_MIN_BATCH, None, 1),
                               (2 * ro.SOA_MIN_BATCH, ro.SOA_MIN_BATCH // 2, 0)):
        calls.clear()
        draws = ro.sample_draws(sc.disturbance, jax.random.key(0), n)
        jax.eval_shape(lambda d: ro.rollout_batch(cfg, C.STGains(), p, d, chunk=chunk,
                                                  devices=None), draws)
        assert len(calls) == expected, (n, chunk)
    calls.clear()
    jax.eval_shape(lambda: ro.rollout(cfg, C.STGains(), p, sc.disturbance.nominal()))
    assert not calls  # one vehicle: the reference path
    # written-out substeps always take the reference path (soa written out is ~25x slower)
    unrolled = dataclasses.replace(cfg, unroll_substeps=True)
    draws = ro.sample_draws(sc.disturbance, jax.random.key(0), ro.SOA_MIN_BATCH)
    jax.eval_shape(lambda d: ro.rollout_batch(unrolled, C.STGains(), p, d, devices=None), draws)
    assert not calls
    assert ro.auto_physics(ro.SOA_MIN_BATCH, unroll_substeps=True) == "reference"
    with pytest.raises(JaxquadError, match="unroll_substeps=True needs physics='reference'"):
        dataclasses.replace(cfg, physics="soa", unroll_substeps=True)


def test_grad_fence_divides_only_where_jax_differentiates():
    """`soa.grad_fence`: the identity in a plain program (no division in its jaxpr), a division
    by the run-time 1 in a linearised one (the fence), the same values either way."""
    x, one = jnp.array([1.5, -2.0, 3.25]), jnp.float32(1.0)
    tree = {"x": x, "flag": jnp.array(True)}

    def f(x, one):
        return soa.grad_fence({"x": x, "flag": jnp.array(True)}, one)["x"] * 2.0

    plain = str(jax.make_jaxpr(f)(x, one))
    assert "div" not in plain
    linear = str(jax.make_jaxpr(lambda x: jax.linearize(lambda y: f(y, one), x)[1](x))(x))
    assert "div" in linear
    out = soa.grad_fence(tree, one)
    np.testing.assert_array_equal(out["x"], x)
    assert out["flag"].dtype == jnp.bool_
    y, t = jax.jvp(lambda y: f(y, one), (x,), (jnp.ones(3),))
    np.testing.assert_array_equal(y, 2.0 * x)
    np.testing.assert_array_equal(t, jnp.full(3, 2.0))
