"""The rollout's physics substeps in structure-of-arrays form: every 3-vector a triple of scalars.

`dynamics.step` is the reference implementation, written with (3,) and (3, 3) arrays.  Under
`vmap` those become (B, 3) and (B, 3, 3) arrays, and XLA:CPU splits each physics step into a
dozen loops of different shapes whose intermediates go through memory.  Here the same equations
are written with `Vec3` / `Mat3`, pytrees of scalar leaves, so under `vmap` every value is a
(B,) array -- a batch-last structure of arrays -- and every loop XLA makes of a physics step
has one shape and reads only (B,) arrays.  Same equations, same order of integration, same
results to float rounding (tests compare the two).  `rollout_batch` takes this path for vmapped
blocks of at least `rollout.SOA_MIN_BATCH` vehicles (`RolloutConfig.physics = "auto"`); for one
vehicle or a narrow block the reference's fewer, wider loops are faster.

Only the hot loop lives here: the substeps of one control period with the rotor command held
(`substeps`).  The control law, the metrics and everything else stay on arrays.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from . import dynamics, so3
from ._pytree import tie_to
from .params import VehicleParams

__all__ = ["Vec3", "Mat3", "substeps", "exp_small"]


class _Parts:
    """A pytree node of three named parts (`__slots__`), each a leaf or a node."""

    __slots__ = ()

    def __init__(self, a, b, c):
        for name, value in zip(self.__slots__, (a, b, c)):
            setattr(self, name, value)

    def tree_flatten(self):
        return tuple(getattr(self, name) for name in self.__slots__), None

    @classmethod
    def tree_unflatten(cls, _, leaves):
        return cls(*leaves)


@jax.tree_util.register_pytree_node_class
class Vec3(_Parts):
    """A 3-vector as three scalars (x, y, z): under `vmap`, three (B,) arrays."""

    __slots__ = ("x", "y", "z")

    @classmethod
    def of(cls, a: Array) -> "Vec3":
        """From a (3,) array."""
        return cls(*so3.components(a))

    def array(self) -> Array:
        """As a (3,) array."""
        return jnp.stack(jnp.broadcast_arrays(self.x, self.y, self.z))

    def __add__(self, o: "Vec3") -> "Vec3":
        return Vec3(self.x + o.x, self.y + o.y, self.z + o.z)

    def __sub__(self, o: "Vec3") -> "Vec3":
        return Vec3(self.x - o.x, self.y - o.y, self.z - o.z)

    def __neg__(self) -> "Vec3":
        return Vec3(-self.x, -self.y, -self.z)

    def __rmul__(self, s) -> "Vec3":  # scalar * vector
        return Vec3(s * self.x, s * self.y, s * self.z)

    def dot(self, o: "Vec3"):
        return self.x * o.x + self.y * o.y + self.z * o.z

    def cross(self, o: "Vec3") -> "Vec3":
        return Vec3(self.y * o.z - self.z * o.y, self.z * o.x - self.x * o.z,
                    self.x * o.y - self.y * o.x)


@jax.tree_util.register_pytree_node_class
class Mat3(_Parts):
    """A 3x3 matrix as three rows of `Vec3` (row-major, like the (3, 3) arrays elsewhere)."""

    __slots__ = ("r0", "r1", "r2")

    @classmethod
    def of(cls, A: Array) -> "Mat3":
        """From a (3, 3) array."""
        return cls(*(Vec3(*row) for row in so3.entries(A)))

    def array(self) -> Array:
        """As a (3, 3) array."""
        return jnp.stack([self.r0.array(), self.r1.array(), self.r2.array()])

    def col(self, j: int) -> Vec3:
        pick = ("x", "y", "z")[j]
        return Vec3(getattr(self.r0, pick), getattr(self.r1, pick), getattr(self.r2, pick))

    def __matmul__(self, o):
        """Matrix times `Vec3`, or matrix times `Mat3`."""
        if isinstance(o, Vec3):
            return Vec3(self.r0.dot(o), self.r1.dot(o), self.r2.dot(o))
        c0, c1, c2 = o.col(0), o.col(1), o.col(2)
        return Mat3(*(Vec3(r.dot(c0), r.dot(c1), r.dot(c2)) for r in (self.r0, self.r1, self.r2)))


def _exp_series(x):
    """(A, B, dA/dx, dB/dx) of `_exp_coefficients`: Horner's rule and its derivative."""
    terms = 4 if jnp.result_type(x) == jnp.float32 else 8
    a = b = jnp.ones_like(x)
    da = db = jnp.zeros_like(x)
    for k in range(terms, 0, -1):
        ca, cb = (2 * k) * (2 * k + 1), (2 * k + 1) * (2 * k + 2)
        da, db = -(a + x * da) / ca, -(b + x * db) / cb
        a, b = 1.0 - x * a / ca, 1.0 - x * b / cb
    return a, 0.5 * b, da, 0.5 * db


# The derivative is given, not traced: JAX's own tangent of the Horner loop is a chain through
# every term, and XLA copied that chain into 11 of the 30 loops of the substep's transpose
# (385 FLOPs per substep against 22 for the series itself), whereas dA/dx and dB/dx,
# computed with the series, make the tangent two products.
# Measured (one device, 128 vehicles x 2 s, separate processes alternating): XLA's FLOPs of a
# reverse-mode gradient 8.12 -> 7.35 M per vehicle, its time 89.8-99.1 -> 87.0-87.2 ms,
# forward mode 95.3-96.8 -> 91.2-91.9 ms; the rollout unchanged (its program is the same).  At
# 256 x 30 s on 2 devices (`jaxquad bench`) the ratios to a rollout moved within the noise and
# the reverse-mode gradient compiled 3-6 s faster (BENCHMARKS.md, session 14).
@jax.custom_jvp
def _exp_coefficients(x):
    """A = sin(t)/t and B = (1 - cos(t))/t^2 from x = t^2 by the series of `so3.exp_small`."""
    return _exp_series(x)[:2]


@_exp_coefficients.defjvp
def _exp_coefficients_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    a, b, da, db = _exp_series(x)
    return (a, b), (da * dx, db * dx)


def exp_small(w: Vec3) -> Mat3:
    """`so3.exp_small` in components: I + A hat(w) + B (w w^T - |w|^2 I), |w| <= 1 rad."""
    return _exp_with(w, *_exp_coefficients(w.dot(w)))


def _exp_with(w: Vec3, a, b) -> Mat3:
    """I + a hat(w) + b (w w^T - |w|^2 I): `exp_small` given its coefficients."""
    x = w.dot(w)
    bx, by, bz = b * w.x, b * w.y, b * w.z
    return Mat3(Vec3(1.0 + bx * w.x - b * x, bx * w.y - a * w.z, bx * w.z + a * w.y),
                Vec3(bx * w.y + a * w.z, 1.0 + by * w.y - b * x, by * w.z - a * w.x),
                Vec3(bx * w.z - a * w.y, by * w.z + a * w.x, 1.0 + bz * w.z - b * x))


def _exp_small_e3(w: Vec3) -> Vec3:
    """exp(hat(w)) e3, the third column of `exp_small(w)` (all the drag model needs of R)."""
    x = w.dot(w)
    a, b = _exp_coefficients(x)
    bz = b * w.z
    return Vec3(bz * w.x + a * w.y, bz * w.y - a * w.x, 1.0 + bz * w.z - b * x)


def _apply(M: Mat3 | Vec3, v: Vec3) -> Vec3:
    """M v, for a full `Mat3` or a diagonal one given as the `Vec3` of its diagonal."""
    if isinstance(M, Vec3):
        return Vec3(M.x * v.x, M.y * v.y, M.z * v.z)
    return M @ v


def _sqrt_pos(f):
    """sqrt(max(f, 0)) with a finite gradient at 0 (double where, as `dynamics.rotor_speeds`)."""
    x = jnp.maximum(f, 0.0)
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


class _Flight(NamedTuple):
    """Vehicle constants of a flight, in component form (computed once per control period)."""

    params: VehicleParams
    J: Mat3 | Vec3      # inertia; a `Vec3` of its diagonal when it is diagonal
    J_inv: Mat3 | Vec3  # its inverse, likewise
    inv_mass: Any  # 1 / m
    momentum: Any  # I_r / sqrt(k_T): rotor momentum per sqrt(N) of thrust
    decay: Any     # motor lag over a step (`dynamics.motor_coefficients`)
    mean_w: Any


class _State(NamedTuple):
    """`dynamics.State` in components."""

    p: Vec3
    v: Vec3
    R: Mat3
    Omega: Vec3
    rotor: tuple  # four scalars, N


class _Carry(NamedTuple):
    """The substep loop's carry: the attitude as R_prev exp(turn), its exp not yet applied."""

    state: _State  # with R = R_prev
    turn: Vec3
    coef: tuple    # `_exp_coefficients(|turn|^2)`


class _Forcing(NamedTuple):
    """The state-independent terms of one step (the rotors and the environment)."""

    thrust_accel: Any  # T / m
    accel: Vec3        # g e3 + exo.force / m
    torque: Vec3       # tau_a + exo.torque
    momentum: Any      # net rotor angular momentum along body e3, N m s
    wind: Vec3


def _forcing(k: _Flight, f: tuple, exo: dynamics.Exogenous) -> _Forcing:
    """Mixer (paper §2, as `dynamics.wrench`), gyroscopic momentum and exogenous terms."""
    P = k.params
    f1, f2, f3, f4 = f
    d, c = P.moment_arm, P.c_tf
    tau = Vec3(d * ((f2 + f4) - (f1 + f3)), d * ((f3 + f4) - (f1 + f2)), c * (f2 + f3 - f1 - f4))
    # spin senses (+, -, -, +), `dynamics._SPIN`
    h = k.momentum * (_sqrt_pos(f1) - _sqrt_pos(f2) - _sqrt_pos(f3) + _sqrt_pos(f4))
    force = Vec3.of(exo.force)
    im = k.inv_mass
    accel = Vec3(force.x * im, force.y * im, P.gravity + force.z * im)
    return _Forcing(((f1 + f2) + f3 + f4) * im, accel, tau + Vec3.of(exo.torque), h,
                    Vec3.of(exo.wind))


def _rates(k: _Flight, fc: _Forcing, Re3: Vec3, v: Vec3, Omega: Vec3,
           R: Callable[[], Mat3] | None) -> tuple[Vec3, Vec3]:
    """(dV/dt, dOmega/dt), equations (2) and (4) as in `dynamics.accelerations`.

    R: None for the drag model (only R e3 enters), else a function giving the full attitude
    for `dynamics.aerodynamic_force`."""
    P = k.params
    if R is None:
        rel = v - fc.wind
        # |rel| with the double where of `so3.norm` (finite gradient in still air at rest)
        sq = rel.dot(rel)
        pos = sq > 0
        speed = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
        D = (-0.5 * P.air_density * P.drag_area * speed) * rel
        M_aero = None
    else:
        D_a, M_a = dynamics.aerodynamic_force(P, R().array(), v.array(), fc.wind.array())
        D, M_aero = Vec3.of(D_a), Vec3.of(M_a)
    dv = (-fc.thrust_accel) * Re3 + fc.accel + k.inv_mass * D
    gyro = Vec3(-fc.momentum * Omega.y, fc.momentum * Omega.x, jnp.zeros_like(Omega.x))
    rhs = fc.torque - Omega.cross(_apply(k.J, Omega)) + gyro
    if M_aero is not None:
        rhs = rhs + M_aero
    return dv, _apply(k.J_inv, rhs)


def _euler(k: _Flight, s: _State, fc: _Forcing, dt, drag_only: bool) -> tuple:
    """Semi-implicit Euler with the exponential map (`dynamics._euler`).

    Returns (p, v, turn, Omega) after dt; the attitude after dt is s.R exp(hat(turn))."""
    dv, dW = _rates(k, fc, s.R.col(2), s.v, s.Omega, None if drag_only else (lambda: s.R))
    v = s.v + dt * dv
    W = s.Omega + dt * dW
    return s.p + dt * v, v, dt * W, W


def _rk4(k: _Flight, s: _State, fc: _Forcing, dt, drag_only: bool) -> tuple:
    """RKMK-4 (`dynamics._rk4`): classic RK4 on (p, v, u, Omega) with R = R0 exp(u).

    Returns (p, v, turn, Omega) after dt; the attitude after dt is R0 exp(hat(turn))."""
    R0, v0, W0 = s.R, s.v, s.Omega

    def f(u, v, W):
        if drag_only:  # R e3 = R0 exp(u) e3: one column instead of the whole product
            dv, dW = _rates(k, fc, R0 @ _exp_small_e3(u), v, W, None)
        else:
            R = R0 @ exp_small(u)
            dv, dW = _rates(k, fc, R.col(2), v, W, lambda: R)
        uw = u.cross(W)  # du/dt = dexp_inv(u, Omega), `so3.dexp_inv`
        return v, dv, W + 0.5 * uw + (1.0 / 12.0) * u.cross(uw), dW

    # stage 1 at u = 0: R = R0 and du/dt = Omega0 exactly
    dv1, dW1 = _rates(k, fc, R0.col(2), v0, W0, None if drag_only else (lambda: R0))
    k1 = (v0, dv1, W0, dW1)
    # Stages 2 and 3 (c = 1/2, weight 2) share one body in a loop of two, as in the reference.
    # Written out, XLA duplicates each stage's shared terms into many small loops: 8.4 M steps/s
    # at batch 4096 against 15.7 M with the loop (measured).
    h = 0.5 * dt

    def mid(_, ka):  # carries the last stage's (dv, du, dW) and the weighted sums
        (dv, du, dW), acc = ka
        kn = f(h * du, v0 + h * dv, W0 + h * dW)
        return kn[1:], tuple(a + (dt / 3.0) * x for a, x in zip(acc, kn))

    (dv3, du3, dW3), acc = jax.lax.fori_loop(0, 2, mid, (k1[1:], tuple((dt / 6.0) * x for x in k1)))
    k4 = f(dt * du3, v0 + dt * dv3, W0 + dt * dW3)
    dp, dv, du, dW = (a + (dt / 6.0) * x for a, x in zip(acc, k4))
    return s.p + dp, v0 + dv, du, W0 + dW


_STEPPERS = {"euler": _euler, "rk4": _rk4}


def substeps(params: VehicleParams, state: dynamics.State, command: Array,
             exogenous: Callable[[Array, Array], dynamics.Exogenous], t0, dt, n: int,
             integrator: str = "euler", aero: str = "drag", inertia: str = "full",
             motor: tuple | None = None, unroll: bool = False) -> dynamics.State:
    """n physics steps of one vehicle with the rotor command held (no renormalisation).

    The same as n calls of `dynamics.step(..., renormalize=False)`, written in components.

    Args:
      params: `VehicleParams`.
      state: `dynamics.State` at t0.
      command: (4,) rotor thrusts, N, already clipped to [f_min, f_max].
      exogenous: (t, p (3,)) -> `dynamics.Exogenous` at time t and position p.
      t0: time of the first step, s; dt: step, s; n: number of steps (static).
      integrator: "euler" or "rk4" (static).
      aero: "drag" or "full" (static; `dynamics.AERO_MODELS`).
      inertia: "full" or "diagonal" (static; `dynamics.INERTIA_MODELS`): "diagonal" uses only
        the diagonal of params.inertia, exact when it is diagonal, and lets every component of
        dOmega/dt be computed on its own (measured 14 % faster RK4 at batch 4096).
      motor: `dynamics.motor_coefficients(params, dt)` if already computed.
      unroll: write the n steps out in the graph instead of a loop (RK4 keeps its loop over
        stages 2-3).  For tests only: XLA:CPU fuses the written-out steps into each other and
        duplicates their work (5 steps at batch 256: 25x slower than the loop, measured), so
        the rollout never asks for it.

    Returns:
      The `dynamics.State` after n steps.
    """
    decay, mean_w = dynamics.motor_coefficients(params, dt) if motor is None else motor
    J = params.inertia
    if inertia == "diagonal":
        Jd = [row[i] for i, row in enumerate(so3.entries(J))]
        J_, J_inv = Vec3(*Jd), Vec3(*(1.0 / j for j in Jd))
    elif inertia == "full":
        J_, J_inv = Mat3.of(J), Mat3.of(so3.inverse(J))
    else:
        raise ValueError(f"unknown inertia model {inertia!r}; use 'full' or 'diagonal'")
    k = _Flight(params, J_, J_inv, 1.0 / params.mass,
                params.rotor_inertia * jax.lax.rsqrt(params.thrust_coeff), decay, mean_w)
    cmd = tuple(so3.components(command))
    step = _STEPPERS[integrator]

    def body(i, s: _State) -> tuple[_State, Vec3]:  # one step; R = R0 until `turn` is applied
        exo = exogenous(t0 + i * dt, s.p.array())
        # exact first-order motor lag (`dynamics.motor_response`): end value and step mean
        rotor = tuple(c + (r - c) * k.decay for r, c in zip(s.rotor, cmd))
        f = tuple(c + (r - c) * k.mean_w for r, c in zip(s.rotor, cmd))
        p, v, turn, W = step(k, s, _forcing(k, f, exo), dt, aero == "drag")
        return _State(p, v, s.R, W, rotor), turn

    s = _State(Vec3.of(state.p), Vec3.of(state.v), Mat3.of(state.R), Vec3.of(state.Omega),
               tuple(so3.components(state.rotor)))
    # Each step's rotation R0 -> R0 exp(turn) is applied at the start of the next one, from the
    # carried turn and its exp coefficients: XLA then reads the coefficients from memory in
    # each of the nine loops that compute an entry of R instead of recomputing their series in
    # each (RK4 at batch 4096: 19.5 -> 20.4 M steps/s, measured; Euler unchanged).
    def deferred(i, c: _Carry) -> _Carry:
        s, turn = body(i, c.state._replace(R=c.state.R @ _exp_with(c.turn, *c.coef)))
        return _Carry(s, turn, _exp_coefficients(turn.dot(turn)))

    z = jnp.zeros_like(s.p.x)
    c = _Carry(s, Vec3(z, z, z), (z + 1.0, z + 0.5))  # exp of a zero turn: I exactly
    c = tie_to((state, command), c)  # tangents nonzero from the start (`tie_to`)
    if unroll:
        for i in range(n):
            c = deferred(i, c)
    else:
        c = jax.lax.fori_loop(0, n, deferred, c)
    s = c.state._replace(R=c.state.R @ _exp_with(c.turn, *c.coef))
    return dynamics.State(s.p.array(), s.v.array(), s.R.array(), s.Omega.array(),
                          jnp.stack(s.rotor))
