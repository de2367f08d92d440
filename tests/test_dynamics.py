import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.model import dynamics as D
from jaxquad.math import so3
from jaxquad.errors import JaxquadError
from jaxquad.model.params import ardrone2

step_jit = jax.jit(D.step, static_argnames="integrator")
rollout = jax.jit(D.rollout_open_loop, static_argnames="integrator")

# Every float64 open-loop check below flies this many steps: a scan's length is part of the
# compiled program, so one program per integrator serves them all (a check over fewer steps, or
# up to another final time, reads the first states of the trajectory).
STEPS = 10_000


def _fly(p, s0, cmd, dt, integ):
    """STEPS open-loop steps of `dt` s from `s0` under the constant rotor command `cmd` (4,) N:
    the stacked states (leading axis STEPS).  The arrays are passed with their dtypes made
    strong (a weakly typed one, from a Python number, is another program's argument)."""
    strong = lambda x: jnp.asarray(x, jnp.result_type(x))  # noqa: E731
    return rollout(p, jax.tree_util.tree_map(strong, s0), jnp.tile(strong(cmd), (STEPS, 1)),
                   dt, integ)


def test_params_validation_messages():
    for kw, word in [(dict(mass=-1.0), "mass"), (dict(mass=float("nan")), "mass"),
                     (dict(inertia=np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1.0]])), "symmetric"),
                     (dict(inertia=np.diag([1.0, -1.0, 1.0])), "positive definite"),
                     (dict(f_min=2.0, f_max=1.0), "f_max"), (dict(motor_tau=-0.01), "motor_tau"),
                     (dict(tilt_max=2.0), "tilt_max")]:
        with pytest.raises(JaxquadError, match=word):
            ardrone2(**kw)
    with pytest.raises(JaxquadError, match="unknown vehicle parameter"):
        ardrone2(wingspan=1.0)
    # accepted before and failed in the first physics call (a str, None, a bool)
    for bad in ("0.42", None, True, [0.4, "a"]):
        with pytest.raises(JaxquadError, match="mass: must be a number or an array"):
            ardrone2(mass=bad)
    # nested lists (an AttributeError in the physics) are arrays, and fly
    J = [[2.2376e-3, 0, 0], [0, 2.9852e-3, 0], [0, 0, 4.8037e-3]]
    q = ardrone2(inertia=J, aero_moment=[0.0, 0.0, 1e-4])
    assert isinstance(q.inertia, np.ndarray) and q.inertia.shape == (3, 3)
    np.testing.assert_array_equal(D.wrench(q, jnp.ones(4))[0], D.wrench(ardrone2(), jnp.ones(4))[0])
    p = ardrone2(mass=0.4)
    assert p.mass == 0.4 and p.replace(arm=0.2).arm == 0.2
    with pytest.raises(JaxquadError):
        p.replace(arm=-0.2)
    # JAX may rebuild the pytree with any leaves (vmap axis specs): no validation there
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x)] * 2), p)
    m = jax.vmap(lambda q: q.mass, in_axes=(jax.tree_util.tree_map(lambda _: 0, p),))(stacked)
    assert m.shape == (2,)


def test_hover_is_an_equilibrium(x64):
    p = ardrone2()
    s0 = D.hover_state(p, yaw=0.7)
    cmd = jnp.full(4, p.weight / 4)
    for integ in D.INTEGRATORS:
        traj = _fly(p, s0, cmd, 1e-3, integ)
        assert np.abs(traj.p - s0.p).max() < 1e-9
        assert np.abs(traj.R - s0.R).max() < 1e-9
        assert np.abs(traj.Omega).max() < 1e-12


def test_free_fall_and_constant_thrust_closed_form(x64):
    p = ardrone2(drag_area=0.0)
    s0 = D.hover_state(p)
    n, dt = 2000, 1e-3
    t = dt * np.arange(1, n + 1)
    for thrust in [0.0, 1.3 * p.weight]:
        cmd = jnp.full(4, thrust / 4)
        a = p.gravity - thrust / p.mass  # along +z (down)
        k = np.arange(1, n + 1)
        # RK4 is exact for a constant acceleration; semi-implicit Euler gives a dt^2 k(k+1)/2
        for integ, expected in [("rk4", 0.5 * a * t**2), ("euler", 0.5 * a * dt**2 * k * (k + 1))]:
            traj = _fly(p, s0, cmd, dt, integ)
            np.testing.assert_allclose(traj.p[:n, 2], -1.5 + expected, atol=1e-10)
            np.testing.assert_allclose(traj.v[:n, 2], a * t, atol=1e-9)


def _torque_free_params():
    # asymmetric body, no drag, no rotor effects: a free rigid body once rotors are off
    return ardrone2(rotor_inertia=0.0, drag_area=0.0, gravity=1e-300)


def _energy_momentum(p, traj):
    J = np.asarray(p.inertia)
    W = np.asarray(traj.Omega)
    E = 0.5 * np.einsum("ni,ij,nj->n", W, J, W)
    # spatial angular momentum R J Omega is conserved; its norm equals |J Omega|
    L = np.linalg.norm(np.einsum("ij,nj->ni", J, W), axis=1)
    return E, L


def test_torque_free_body_conserves_energy_and_momentum(x64):
    p = _torque_free_params()
    s0 = D.hover_state(p)._replace(Omega=jnp.array([3.0, 0.5, -2.0]), rotor=jnp.zeros(4))
    traj = _fly(p, s0, jnp.zeros(4), 1e-3, "rk4")
    E, L = _energy_momentum(p, traj)
    assert np.abs(E / E[0] - 1).max() < 1e-8
    assert np.abs(L / L[0] - 1).max() < 1e-8
    # the spatial angular momentum vector itself is constant
    Ls = np.einsum("nij,jk,nk->ni", np.asarray(traj.R), np.asarray(p.inertia), np.asarray(traj.Omega))
    assert np.abs(Ls - Ls[0]).max() / np.linalg.norm(Ls[0]) < 1e-8


def test_rk4_convergence_order(x64):
    p = _torque_free_params().replace(gravity=9.8)
    s0 = D.hover_state(p)._replace(Omega=jnp.array([4.0, -1.0, 2.5]), v=jnp.array([1.0, 0.0, 0.0]),
                                   rotor=jnp.full(4, 0.9))
    T = 1.0
    # uneven rotor thrusts: tumbling with thrust and torque
    cmd = jnp.array([0.8, 1.1, 0.95, 1.05])

    def final(n):
        # the state after n steps of T / n (the steps past it are not read)
        tr = _fly(p, s0, cmd, T / n, "rk4")
        return np.concatenate([np.asarray(tr.p[n - 1]), np.asarray(tr.R[n - 1]).ravel()])

    ref = final(4096)
    ns = [32, 64, 128]
    errs = [np.abs(final(n) - ref).max() for n in ns]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.5) & (orders < 4.5)), (errs, orders)


def test_so3_stays_orthonormal_float32_million_steps():
    p = _torque_free_params().astype(jnp.float32)
    s0 = D.hover_state(p, dtype=jnp.float32)._replace(
        Omega=jnp.array([3.0, 0.5, -2.0], jnp.float32), rotor=jnp.zeros(4, jnp.float32))

    @jax.jit
    def run(s):
        def body(s, _):
            return D.step(p, s, jnp.zeros(4, jnp.float32), None, 1e-3, "euler"), None
        return jax.lax.scan(body, s, None, length=1_000_000)[0]

    s = run(s0)
    err, det = so3.orthogonality_error(s.R)
    assert s.R.dtype == jnp.float32
    assert err < 1e-5 and det < 1e-5, (err, det)


def test_mixing_roundtrip_and_clipping(x64):
    p = ardrone2()
    rng = np.random.default_rng(0)
    for _ in range(50):
        f = rng.uniform(0.1, 1.5, 4)
        T, tau = D.wrench(p, jnp.array(f))
        np.testing.assert_allclose(D.allocate(p, T, tau), f, atol=1e-12)
        fc, sat = D.saturate(p, jnp.array(f))
        assert not sat and np.all(fc == f)
    f = D.allocate(p, 6.0, jnp.array([0.0, 0.0, 0.0]))  # 1.5 N each: inside
    assert not D.saturate(p, f)[1]
    f = D.allocate(p, 4.0, jnp.array([0.5, 0.0, 0.0]))
    fc, sat = D.saturate(p, f)
    assert sat and fc.min() >= p.f_min and fc.max() <= p.f_max
    # mixing sense (docs/conventions.md): rotors 3, 4 in front give +pitch, 2, 4 on the left give +roll
    _, tau = D.wrench(p, jnp.array([0.0, 0.0, 1.0, 1.0]))
    assert tau[1] > 0 and abs(tau[0]) < 1e-15
    _, tau = D.wrench(p, jnp.array([0.0, 1.0, 0.0, 1.0]))
    assert tau[0] > 0 and abs(tau[1]) < 1e-15


def test_drag_pushes_along_relative_wind(x64):
    p = ardrone2()
    R = so3.from_euler_zyx(0.3, 0.1, -0.2)
    v, wind = jnp.array([1.0, -0.5, 0.2]), jnp.array([3.0, 1.0, 0.0])
    F, M = D.aerodynamic_force(p, R, v, wind)
    rel = np.asarray(wind - v)
    np.testing.assert_allclose(F, 0.5 * p.air_density * p.drag_area * np.linalg.norm(rel) * rel,
                               rtol=1e-12)
    assert np.all(M == 0)
    # finite gradient at zero airspeed, with side force and lift switched on
    q = p.replace(side_area=0.01, lift_area=0.02, aero_moment=np.array([1e-3, 1e-3, 1e-3]))
    g = jax.grad(lambda vv: D.aerodynamic_force(q, R, vv, wind)[0].sum())(wind)
    assert np.all(np.isfinite(g))
    # purely lateral relative wind (sideslip 90 deg): asin' would be infinite there
    lateral = wind - so3.matvec(R, jnp.array([0.0, 2.0, 0.0]))
    for coeffs in [p, q]:
        g = jax.grad(lambda vv: D.aerodynamic_force(coeffs, R, vv, wind)[0].sum())(lateral)
        assert np.all(np.isfinite(g))


def test_motor_lag(x64):
    p = ardrone2(motor_tau=0.02)
    end, mean = D.motor_response(p, jnp.zeros(4), jnp.ones(4), 0.02)
    np.testing.assert_allclose(end, 1 - np.exp(-1), rtol=1e-12)
    np.testing.assert_allclose(mean, 1 - (1 - np.exp(-1)), rtol=1e-12)
    # float32, steps much shorter than the lag: the mean weight stays in (0, 1] (1 - exp(-x)
    # cancelled and gave 1.0014 at dt / tau = 5e-6, a mean thrust past the command)
    for tau, dt in ((0.2, 1e-5), (0.02, 1e-7), (0.05, 1e-4)):
        decay, w = D.motor_coefficients(ardrone2(motor_tau=tau), jnp.float32(dt))
        x = dt / tau
        np.testing.assert_allclose(float(w), -np.expm1(-x) / x, rtol=1e-6)
        np.testing.assert_allclose(float(decay), np.exp(-x), rtol=1e-6)
        assert 0 < float(w) <= 1
    end0, mean0 = D.motor_response(ardrone2(), jnp.zeros(4), jnp.ones(4), 0.001)
    assert np.all(end0 == 1) and np.all(mean0 == 1)
    g = jax.grad(lambda tau: D.motor_response(ardrone2(motor_tau=tau), jnp.zeros(4),
                                              jnp.ones(4), 1e-3)[0].sum())(0.0)
    assert np.isfinite(g)


def test_gyroscopic_moment_vanishes_when_balanced(x64):
    p = ardrone2()
    W = jnp.array([0.5, -0.3, 0.1])
    assert np.abs(D.gyroscopic_moment(p, W, jnp.full(4, 1.0))).max() < 1e-15
    f = np.array([1.2, 1.0, 1.0, 1.2])  # rotors 1, 4 (spin +e3, the yaw mixing's) faster
    g = D.gyroscopic_moment(p, W, jnp.asarray(f))
    # -Omega x (I_r sum_i sigma_i omega_i e3), omega_i = sqrt(f_i / k_T), sigma = (+, -, -, +)
    h = float(p.rotor_inertia) * np.sum(np.array([1, -1, -1, 1]) * np.sqrt(
        f / float(p.thrust_coeff)))
    assert h > 0
    np.testing.assert_allclose(np.asarray(g), -np.cross(np.asarray(W), [0.0, 0.0, h]),
                               rtol=1e-12, atol=1e-18)


def test_jit_vmap_grad_open_loop(x64):
    """The open-loop rollout under jit, vmap and grad: the vmapped values are the flights one by
    one, and the gradient is the central difference (float64)."""
    p = ardrone2()
    s0 = D.hover_state(p)
    cmds = jnp.tile(jnp.array([1.0, 1.05, 1.0, 1.05]), (1000, 1))

    def loss(scale, wind):
        exo = D.Exogenous(wind, jnp.zeros(3), jnp.zeros(3))
        tr = D.rollout_open_loop(p, s0, cmds * scale, 1e-3, "rk4", exo)
        return jnp.sum(tr.p[-1] ** 2) + jnp.sum(tr.R[-1])

    winds = jax.random.normal(jax.random.key(0), (64, 3))
    vals = jax.jit(jax.vmap(loss, in_axes=(None, 0)))(1.0, winds)
    one = jax.jit(loss)
    for i in (0, 1, 63):
        np.testing.assert_allclose(vals[i], one(1.0, winds[i]), rtol=1e-12)
    assert np.ptp(np.asarray(vals)) > 0.2  # the winds change the flight (a spread of 0.69)
    g = jax.jit(jax.grad(loss))(1.0, winds[0])
    h = 1e-5
    fd = (one(1.0 + h, winds[0]) - one(1.0 - h, winds[0])) / (2 * h)
    # 8.19 for this wind; the difference quotient agrees to 5.8e-11
    assert 4.0 < float(g) < 16.0
    np.testing.assert_allclose(g, fd, rtol=2e-10)
