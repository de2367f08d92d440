"""The super-twisting law's hand-written adjoint (`jaxquad.st_adjoint`) against JAX's derivative
of `controllers.super_twisting`'s update, in float64."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad import controllers as C
from jaxquad import dynamics, so3, st_adjoint
from jaxquad import rollout as ro
from jaxquad.trajectories import Reference

DT = 5e-3


def _case(seed: int, scale: float):
    """A random state, reference and controller state; `scale` sets the tracking error (small:
    u_n inside its limits; large: saturated by the tilt or the thrust bound)."""
    k = jax.random.split(jax.random.key(seed), 10)
    n = lambda i, s=1.0: s * jax.random.normal(k[i], (3,), jnp.float64)  # noqa: E731
    x = dynamics.State(p=n(0, scale), v=n(1, scale), R=so3.exp(n(2, 0.3)), Omega=n(3),
                       rotor=jnp.full((4,), 2.0, jnp.float64))
    ref = Reference(p=n(4, scale), v=n(5, max(scale, 0.3)), a=n(6, scale),
                    j=jnp.zeros(3, jnp.float64), yaw=jnp.float64(0.4 * seed), yaw_rate=0.0)
    cs = C._STState(w_n=n(7, 0.5 * scale), w_a=n(8), R_d=so3.exp(n(9, 0.1)),
                    Omega_d=jnp.zeros(3, jnp.float64))
    return x, ref, cs


def _gains(i: int) -> C.STGains:
    """The defaults, or per-axis gains with coefficients set apart from the paper's rule."""
    if i % 2 == 0:
        return C.STGains()
    return C.STGains(k_n=jnp.array([2.0, 3.0, 4.0]), H_a=jnp.array([20.0, 30, 40]), c_n=1.0,
                     b_a=jnp.float64(25.0), sharp_a=jnp.array([15.0, 20, 25]))


def _ct(y, seed):
    """Random cotangents for the outputs y (or their shapes)."""
    leaves, tree = jax.tree_util.tree_flatten(y)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return tree.unflatten([jax.random.normal(kk, a.shape, a.dtype)
                           if jnp.issubdtype(a.dtype, jnp.floating)
                           else np.zeros(a.shape, jax.dtypes.float0)
                           for kk, a in zip(keys, leaves)])


def _compare(con, params, cases):
    """`con.hand_update` against JAX's derivative of `con.update` on each (gains, controller
    state, state, reference): values to 1e-12, every input's cotangent to 1e-9, for random
    cotangents on every output.  Returns the saturation flags."""
    def plain(g, cs, x, ref):
        return con.update(g, params, cs, x, ref, DT)

    def hand(g, cs, x, ref):
        return con.hand_update(g, params, cs, x, ref, DT)

    @jax.jit
    def both(args, ct):  # values and every input's cotangent, each way
        (want, pull_want), (got, pull_got) = jax.vjp(plain, *args), jax.vjp(hand, *args)
        return want, got, pull_want(ct), pull_got(ct)

    saturated = []
    for seed, args in enumerate(cases):
        want, got, ct_want, ct_got = both(args, _ct(jax.eval_shape(plain, *args), seed))
        for u, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(u, w, rtol=1e-12, atol=1e-12)
        for u, w in zip(jax.tree_util.tree_leaves(ct_got), jax.tree_util.tree_leaves(ct_want)):
            np.testing.assert_allclose(u, w, rtol=1e-9, atol=1e-11)
        saturated.append(bool(want[1].un_saturated))
    return saturated


@pytest.mark.parametrize("heading,anti_windup,per_axis", [("tangent", True, False),
                                                          ("fixed", False, True)])
def test_hand_adjoint_matches_jax_vjp_in_float64(x64, heading, anti_windup, per_axis):
    """Over tracking errors from 1 mm (unsaturated) to 30 m (saturated), scalar and per-axis
    gains, both headings, anti-windup on and off (one compiled comparison each)."""
    con = C.super_twisting(heading=heading, anti_windup=anti_windup)
    cases = []
    for seed, scale in enumerate([1e-3, 1e-2, 0.1, 0.3, 3.0, 30.0] * 2):
        x, ref, cs = _case(seed, scale)
        cases.append((_gains(int(per_axis)), cs, x, ref))
    saturated = _compare(con, ro.default_params(jnp.float64), cases)
    assert any(saturated) and not all(saturated)  # both sides of the guard


def test_hand_adjoint_of_each_branch_of_the_guard(x64):
    """u_n set by the reference's acceleration (tracking errors of 1 mm) into each branch of
    the Theorem 1 guard (`guidance.saturate_un`): inside the limits, the tilt bound and the
    thrust bound with the vertical part inside its range, and the vertical part clipped."""
    con = C.super_twisting()
    params = ro.default_params(jnp.float64)
    lim = C.limits(params)
    k, c = st_adjoint._coefficients(_gains(0), params)
    g, f_hi, tan = float(params.gravity), float(lim.f_max), float(np.tan(lim.tilt_max))
    # (a_d, expected (big, clipped, tilt-bound)); F = g e3 - u_n, u_n ~ a_d
    fz_thrust = 0.95 * f_hi
    h_thrust = float(np.sqrt(f_hi ** 2 - fz_thrust ** 2))
    picks = [((0.3, -0.2, 0.5), (False, False, True)),
             ((1.4 * g * tan, 0.3, 0.0), (True, False, True)),
             ((1.3 * h_thrust, 0.2, g - fz_thrust), (True, False, False)),
             ((2.0, 1.0, g - 0.5 * float(lim.f_vertical_min)), (True, True, True))]
    cases = []
    for seed, (a_d, _) in enumerate(picks):
        x, ref, cs = _case(20 + seed, 1e-3)
        ref = ref._replace(a=jnp.array(a_d))
        x = x._replace(p=ref.p + x.p, v=ref.v + x.v)  # errors of ~1 mm, ~1 mm/s
        cs = cs._replace(w_n=jnp.zeros(3))
        cases.append((_gains(0), cs, x, ref))
        h = C.heading_vector(ref.v, ref.yaw, "tangent")
        res = st_adjoint._forward(k, c, (x.p, x.v, x.R, x.Omega), (cs.w_n, cs.w_a, cs.R_d),
                                  (ref.p, ref.v, ref.a, h), jnp.float64(1.0), DT, True)[1]
        big, clipped, tilt_bound = (bool(res.guard[i]) for i in (4, 7, 3))
        assert (big, clipped, tilt_bound) == picks[seed][1]
    assert _compare(con, params, cases) == [False, True, True, True]


def test_hand_adjoint_of_the_heading_fallback(x64):
    """A heading parallel to the thrust axis n_g, where the guidance frame's b_g falls back to
    n_g x e1 (`guidance_frame`): that branch and its derivative."""
    params = ro.default_params(jnp.float64)
    x, ref, cs = _case(3, 1e-2)
    k, c = st_adjoint._coefficients(C.STGains(), params)
    one = jnp.float64(1.0)
    xs, css = (x.p, x.v, x.R, x.Omega), (cs.w_n, cs.w_a, cs.R_d)
    r = (ref.p, ref.v, ref.a, jnp.array([1.0, 0.0, 0.0]))
    n_g = st_adjoint._forward(k, c, xs, css, r, one, DT, True)[1].frame[1]
    r = r[:3] + (2.0 * n_g,)  # h along n_g: n_g x h vanishes
    assert not bool(st_adjoint._forward(k, c, xs, css, r, one, DT, True)[1].frame[7])

    def hand(k, x, cs, r):
        return st_adjoint._law(k, c, x, cs, r, one, DT, True)

    def plain(k, x, cs, r):
        return st_adjoint._forward(k, c, x, cs, r, one, DT, True)[0]

    @jax.jit
    def both(args, ct):
        (want, pull_want), (got, pull_got) = jax.vjp(plain, *args), jax.vjp(hand, *args)
        return want, got, pull_want(ct), pull_got(ct)

    args = (k, xs, css, r)
    want, got, ct_want, ct_got = both(args, _ct(jax.eval_shape(plain, *args), 7))
    for u, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(u, w, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(so3.matTmul(got[2], got[2]), np.eye(3), atol=1e-12)
    for u, w in zip(jax.tree_util.tree_leaves(ct_got), jax.tree_util.tree_leaves(ct_want)):
        np.testing.assert_allclose(u, w, rtol=1e-9, atol=1e-11)


def test_hand_update_is_offered_where_it_applies():
    assert C.super_twisting().hand_update is not None
    assert C.super_twisting(heading="fixed", anti_windup=False).hand_update is not None
    assert C.super_twisting(rates="jvp").hand_update is None
    assert C.super_twisting(surface="paper").hand_update is None
    assert all(C.make(n).hand_update is None for n in ("pd", "smc", "lee"))


def test_hand_adjoint_refuses_a_vehicle_derivative(x64):
    con = C.super_twisting()
    params = ro.default_params(jnp.float64)
    x, ref, cs = _case(0, 0.1)

    def thrust(mass, update):
        p = dataclasses.replace(params, mass=mass)
        return update(con.default_gains(), p, cs, x, ref, DT)[1].thrust

    assert np.isfinite(jax.grad(thrust)(params.mass, con.update))
    with pytest.raises(ValueError, match="not the vehicle parameters"):
        jax.grad(thrust)(params.mass, con.hand_update)
