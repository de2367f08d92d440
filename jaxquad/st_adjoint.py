"""The super-twisting control law with its adjoint written out (reverse mode).

`controllers.super_twisting`'s update for the corrected surface and the finite-difference
desired rates (the defaults), as one `jax.custom_vjp`: its forward pass keeps ~45 values per
step (the sliding variables, their tanh and square roots, the guard's branch and bounds, the
guidance frame's unit vectors and norms, R^T R_d) and its backward pass runs the adjoint
equations of `_law_bwd` on them, elementwise.  JAX's own derivative of the same law stacked
126 arrays per control step in a chunk-checkpointed gradient.  Measured at 256 draws x 30 s
with chunks of 12 control steps: 0.90x the gradient's time, compiled in 10.5-11 s against
12.7-13.9 s; with every step checkpointed, the same time (BENCHMARKS.md, session 27).

The rollout uses it with `RolloutConfig.adjoint="hand"`, as it does the physics' own
(`soa.substeps`); it differentiates the gains, the state, the controller state and the
reference, not the vehicle parameters (a gradient with respect to those raises: use "jax").
`_forward` is the same arithmetic as `controllers.super_twisting`, `guidance.saturate_un` and
`guidance.guidance_frame`, written out to keep its intermediates; tests/test_st_adjoint.py
holds the two to 1e-12 (values) and 1e-9 (every cotangent) in float64.

Every function takes one vehicle's (3,) vectors and (3, 3) matrices, or component-first blocks
((3, B), (3, 3, B)) as `so3`'s helpers do; gains are scalars or per-axis (3,) (a trailing B in
a block).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from . import so3, soa
from .controllers import ControlOutput, _sqrt_abs, _STState
from .guidance import heading_vector, limits, no_fence

__all__ = ["update"]


class _Gains(NamedTuple):  # the differentiable coefficients of the law
    k_n: Array
    k_a: Array
    c_n: Array
    b_n: Array
    c_a: Array
    b_a: Array
    sharp_n: Array
    sharp_a: Array


class _Consts(NamedTuple):  # from the vehicle (not differentiated)
    g: Array
    m: Array
    J: Array
    tan_tilt: Array
    f_lo: Array
    f_hi: Array


def _unit(a: Array, fallback: Array) -> tuple[Array, Array, Array]:
    """`so3.normalize` and its branch: (unit, |a| (0 where it fell back), a was used)."""
    u, n = so3.normalize(a, fallback)
    return u, n, n > 0


def _unit_T(u: Array, n: Array, ok: Array, ct: Array) -> Array:
    """The cotangent of a in u = a / |a| from that of u (0 where u fell back)."""
    return jnp.where(ok, (ct - u * so3.dot(u, ct)) / jnp.where(ok, n, 1.0), 0.0)


def _d_sqrt_abs(s: Array, r: Array) -> Array:
    """d |s|^(1/2) / ds = sign(s) / (2 |s|^(1/2)), 0 at s = 0 (as JAX differentiates it)."""
    return jnp.where(r > 0, jnp.sign(s) * 0.5 / jnp.where(r > 0, r, 1.0), 0.0)


def _cross_T(a: Array, b: Array, ct: Array) -> tuple[Array, Array]:
    """Cotangents of a and b in y = a x b: (b x ct, ct x a)."""
    return so3.cross(b, ct), so3.cross(ct, a)


def _skew_vee_T(ct: Array) -> Array:
    """The cotangent (3, 3) of A in `so3.skew_vee(A)` from that of its (3,) value: hat(ct) / 2."""
    return so3.hat(0.5 * ct)


def _outer(a: Array, b: Array) -> Array:
    """a b^T for component-first vectors: one broadcast multiply."""
    return a[:, None] * b[None]


def _unbroadcast(ct: Array, like: Array) -> Array:
    """`ct` summed down to the shape of `like` (a gain broadcast against vectors)."""
    shape = jnp.shape(like)
    ct = jnp.sum(ct, axis=tuple(range(ct.ndim - len(shape)))) if ct.ndim > len(shape) else ct
    axes = tuple(i for i, (a, b) in enumerate(zip(ct.shape, shape)) if b == 1 and a != 1)
    return jnp.sum(ct, axis=axes, keepdims=True) if axes else ct


def _forward(k: _Gains, c: _Consts, x: tuple, cs: tuple, r: tuple, one, dt: float,
             anti_windup: bool, fenced: bool = True):
    """The law (`controllers.super_twisting`'s update, corrected surface, rates "fd") and the
    values its adjoint reads (`fenced`: with its fences, `soa._fence`)."""
    fence = functools.partial(soa._fence, one=one) if fenced else no_fence
    p, v, R, W = x
    w_n, w_a, R_prev = cs
    rp, rv, ra, h = r
    g = c.g
    # position (eqs. 17-23, DESIGN §3d)
    e_p, e_v = p - rp, v - rv
    s_n = fence(e_v + k.k_n * e_p)
    th_n = jnp.tanh(k.sharp_n * s_n)
    r_n = _sqrt_abs(s_n)
    u = ra - k.k_n * e_v - k.c_n * r_n * th_n + w_n
    # the Theorem 1 guard (`guidance.saturate_un`)
    ux, uy, uz = so3.components(u)
    Fz = g - uz
    Fz_s = jnp.clip(Fz, c.f_lo, c.f_hi)
    h_sq = ux * ux + uy * uy
    h_tilt = Fz_s * c.tan_tilt
    room = jnp.maximum(c.f_hi * c.f_hi - Fz_s * Fz_s, 0.0)
    h_thrust = jnp.where(room > 0, jnp.sqrt(jnp.where(room > 0, room, 1.0)), 0.0)
    tilt_bound = h_tilt <= h_thrust
    h_max = jnp.minimum(h_tilt, h_thrust)
    big = h_sq > h_max * h_max
    hh = jnp.sqrt(jnp.where(big, h_sq, 1.0))
    scale = jnp.where(big, h_max / hh, 1.0)
    clipped = Fz_s != Fz
    u_n = jnp.stack([jnp.where(big, ux * scale, ux), jnp.where(big, uy * scale, uy),
                     jnp.where(clipped, g - Fz_s, uz)])
    sat = big | clipped
    # the guidance frame (eqs. 12-14, DESIGN §3c; `guidance.guidance_frame`)
    z, o = jnp.zeros_like(g), jnp.ones_like(g)
    e1, e2, e3 = (jnp.stack([o, z, z]), jnp.stack([z, o, z]), jnp.stack([z, z, o]))
    F = e3 * g - u_n
    n_g, nF, okF = _unit(F, e3)
    n_g = fence(n_g)
    b_alt, n_alt, ok_alt = _unit(so3.cross(n_g, e1), e2)
    b_raw = so3.cross(n_g, h)
    ok = so3.dot(b_raw, b_raw) > 1e-6 * so3.dot(h, h)
    b_n, n_b, ok_b = _unit(jnp.where(ok, b_raw, b_alt), b_alt)
    b_g = fence(jnp.where(ok, b_n, b_alt))
    f_g = so3.cross(b_g, n_g)
    R_d = so3.from_columns(f_g, b_g, n_g)
    Omega_d = fence(so3.skew_vee(so3.matTmul(R_prev, R_d)) / dt)  # the paper's §4 difference
    dw_n = -k.b_n * th_n
    if anti_windup:
        dw_n = jnp.where(sat, 0.0, dw_n)
    w_n1 = w_n + dt * dw_n
    # attitude (eqs. 25-30 as corrected in DESIGN §3b)
    Q = fence(so3.matTmul(R, R_d))
    e_R = -so3.skew_vee(Q)
    QO = so3.matvec(Q, Omega_d)
    e_W = W - QO
    s_a = fence(e_W + k.k_a * e_R)
    C_eW = 0.5 * (so3.trace(Q) * e_W - so3.matvec(Q, e_W))
    th_a = jnp.tanh(k.sharp_a * s_a)
    r_a = _sqrt_abs(s_a)
    u_a = fence(-so3.cross(W, QO) - k.k_a * C_eW - k.c_a * r_a * th_a + w_a)
    w_a1 = w_a - dt * k.b_a * th_a
    JW = so3.matvec(c.J, W)
    torque = so3.cross(W, JW) + so3.matvec(c.J, u_a)
    Re3 = so3.column(R, 2)
    d = so3.dot(F, Re3)
    thrust = c.m * jnp.maximum(d, 0.0)
    outs = (w_n1, w_a1, R_d, Omega_d, thrust, torque, u_n, u_a, s_n, s_a, sat)
    res = _Res(k, c, x, R_prev, r, (e_p, e_v, s_n, th_n, r_n), (ux, uy, Fz_s, tilt_bound, big,
               hh, h_max, clipped, room, h_thrust, sat), (F, n_g, nF, okF, b_alt, n_alt, ok_alt,
               ok, b_n, n_b, ok_b, b_g), (Q, Omega_d, e_R, e_W, s_a, th_a, r_a, C_eW), d, one)
    return outs, res


class _Res(NamedTuple):
    k: _Gains
    c: _Consts
    x: tuple
    R_prev: Array
    r: tuple
    pos: tuple
    guard: tuple
    frame: tuple
    att: tuple
    d: Array
    one: Array


@functools.partial(jax.custom_vjp, nondiff_argnums=(6, 7))
def _law(k, c, x, cs, r, one, dt, anti_windup):
    """The law's outputs (`_forward`): k `_Gains`, c `_Consts`, x (p, v, R, Omega), cs (w_n,
    w_a, R_d of the last step), r (p_d, v_d, a_d, heading h), one a run-time 1 (the fences),
    dt the control period (s, static), anti_windup (static)."""
    # a plain rollout needs no fences (`soa.grad_fence`)
    return _forward(k, c, x, cs, r, one, dt, anti_windup, fenced=False)[0]


def _law_fwd(k, c, x, cs, r, one, dt, anti_windup):
    if any(a.perturbed for a in jax.tree_util.tree_leaves(c, is_leaf=_is_primal)):
        raise ValueError("adjoint='hand' differentiates the gains, the state and the reference, "
                         "not the vehicle parameters; use adjoint='jax'")
    k, c, x, cs, r, one = jax.tree_util.tree_map(
        lambda a: a.value, (k, c, x, cs, r, one), is_leaf=_is_primal)
    return _forward(k, c, x, cs, r, one, dt, anti_windup)


def _is_primal(a) -> bool:
    return isinstance(a, jax.custom_derivatives.CustomVJPPrimal)


def _law_bwd(dt, anti_windup, res: _Res, ct):
    zero_t = jax.custom_derivatives.SymbolicZero
    ct = [None if isinstance(a, zero_t) else a for a in ct]
    (ct_wn1, ct_wa1, ct_Rd, ct_Od, ct_T, ct_tau, ct_un, ct_ua, ct_sn, ct_sa, _) = ct
    k, c, (p, v, R, W), R_prev, (rp, rv, ra, h), pos, guard, frame, att, d, one = res
    e_p, e_v, s_n, th_n, r_n = pos
    ux, uy, Fz_s, tilt_bound, big, hh, h_max, clipped, room, h_thrust, sat = guard
    F, n_g, nF, okF, b_alt, n_alt, ok_alt, ok, b_n, n_b, ok_b, b_g = frame
    Q, Omega_d, e_R, e_W, s_a, th_a, r_a, C_eW = att
    fence = functools.partial(soa._fence, one=one)
    zv = jnp.zeros_like(p)

    def z(a, like):
        return jnp.zeros_like(like) if a is None else a

    ct_wn1, ct_wa1, ct_un, ct_ua = (z(a, zv) for a in (ct_wn1, ct_wa1, ct_un, ct_ua))
    ct_sn, ct_sa, ct_tau, ct_Od = (z(a, zv) for a in (ct_sn, ct_sa, ct_tau, ct_Od))
    ct_Rd = z(ct_Rd, R)
    ct_T = z(ct_T, d)
    # thrust = m max(F . R e3, 0)
    ct_d = jnp.where(d > 0, c.m * ct_T, 0.0)
    ct_F = ct_d * so3.column(R, 2)
    zc = jnp.zeros_like(F)
    ct_R = so3.from_columns(zc, zc, ct_d * F)
    # torque = W x J W + J u_a
    ct_ua = fence(ct_ua + so3.matTvec(c.J, ct_tau))
    JW = so3.matvec(c.J, W)
    a_W, a_JW = _cross_T(W, JW, ct_tau)
    ct_W = a_W + so3.matTvec(c.J, a_JW)
    # w_a+ = w_a - dt b_a tanh(k s_a);  u_a = -W x QO - k_a C e_W - c_a r_a th_a + w_a
    ct_wa = ct_wa1 + ct_ua
    ct_ba = -dt * th_a * ct_wa1
    ct_tha = -dt * k.b_a * ct_wa1 - k.c_a * r_a * ct_ua
    ct_ka = -C_eW * ct_ua
    ct_CeW = -k.k_a * ct_ua
    ct_ca = -r_a * th_a * ct_ua
    ct_ra = -k.c_a * th_a * ct_ua
    sech_a = 1.0 - th_a * th_a
    ct_sa = fence(ct_sa + ct_tha * k.sharp_a * sech_a + ct_ra * _d_sqrt_abs(s_a, r_a))
    ct_sha = ct_tha * s_a * sech_a
    QO = so3.matvec(Q, Omega_d)
    ff_W, ct_QO = _cross_T(W, QO, -ct_ua)
    ct_W = ct_W + ff_W
    # s_a = e_W + k_a e_R
    ct_eW = ct_sa
    ct_eR = k.k_a * ct_sa
    ct_ka = ct_ka + e_R * ct_sa
    # C e_W = (tr(Q) e_W - Q e_W) / 2
    ct_eW = ct_eW + 0.5 * (so3.trace(Q) * ct_CeW - so3.matTvec(Q, ct_CeW))
    eye = jnp.eye(3, dtype=Q.dtype).reshape((3, 3) + (1,) * (Q.ndim - 2))
    ct_Q = 0.5 * (so3.dot(ct_CeW, e_W) * eye - _outer(ct_CeW, e_W))
    # e_W = W - Q Omega_d;  e_R = -skew_vee(Q)
    ct_W = fence(ct_W + ct_eW)
    ct_QO = ct_QO - ct_eW
    ct_Q = fence(ct_Q + _outer(ct_QO, Omega_d) - _skew_vee_T(ct_eR))
    ct_Od = ct_Od + so3.matTvec(Q, ct_QO)
    # Q = R^T R_d
    R_d = so3.from_columns(so3.cross(b_g, n_g), b_g, n_g)
    ct_R = ct_R + so3.matmulT(R_d, ct_Q)
    ct_Rd = ct_Rd + so3.matmul(R, ct_Q)
    # w_n+ = w_n + dt dw_n, dw_n = -b_n tanh(k s_n) (0 while saturated, anti-windup)
    ct_dw = dt * ct_wn1
    if anti_windup:
        ct_dw = jnp.where(sat, 0.0, ct_dw)
    ct_bn = -th_n * ct_dw
    ct_thn = -k.b_n * ct_dw
    # Omega_d = skew_vee(R_prev^T R_d) / dt
    ct_A = fence(_skew_vee_T(ct_Od / dt))
    ct_Rprev = so3.matmulT(R_d, ct_A)
    ct_Rd = fence(ct_Rd + so3.matmul(R_prev, ct_A))
    # R_d = [f b n], f = b x n
    ct_f, ct_b, ct_n = (so3.column(ct_Rd, j) for j in range(3))
    a_b, a_n = _cross_T(b_g, n_g, ct_f)
    ct_b, ct_n = ct_b + a_b, ct_n + a_n
    # b = b_raw / |b_raw| where ok, else b_alt = unit(n x e1)
    ct_braw = _unit_T(b_n, n_b, ok_b & ok, ct_b)
    n_h, ct_h = _cross_T(n_g, h, ct_braw)
    ct_c = _unit_T(b_alt, n_alt, ok_alt, jnp.where(ok & ok_b, 0.0, ct_b))
    c0, c1, c2 = so3.components(ct_c)  # n x e1 = (0, n_z, -n_y)
    ct_n = ct_n + n_h + jnp.stack([jnp.zeros_like(c0), -c2, c1])
    # n = F / |F|
    ct_F = fence(ct_F + _unit_T(n_g, nF, okF, ct_n))
    # F = g e3 - u_n, then the guard
    cux, cuy, cuz = so3.components(ct_un - ct_F)
    ctx_h = jnp.where(big, h_max / hh, 0.0)  # d(h_max u_xy / |u_xy|): the radial part removed
    ex, ey = ux / hh, uy / hh
    radial = ex * cux + ey * cuy
    ct_hmax = jnp.where(big, radial, 0.0)
    ct_ux = jnp.where(big, ctx_h * (cux - ex * radial), cux)
    ct_uy = jnp.where(big, ctx_h * (cuy - ey * radial), cuy)
    d_hmax = jnp.where(tilt_bound, c.tan_tilt,
                       jnp.where(room > 0, -Fz_s / jnp.where(room > 0, h_thrust, 1.0), 0.0))
    ct_Fzs = ct_hmax * d_hmax
    ct_uz = jnp.where(clipped, 0.0, cuz - ct_Fzs)
    ct_u = jnp.stack([ct_ux, ct_uy, ct_uz])
    # u = a_d - k_n e_v - c_n r_n th_n + w_n
    ct_wn = ct_wn1 + ct_u
    ct_kn = -e_v * ct_u
    ct_ev = -k.k_n * ct_u
    ct_cn = -r_n * th_n * ct_u
    ct_thn = ct_thn - k.c_n * r_n * ct_u
    ct_rn = -k.c_n * th_n * ct_u
    sech_n = 1.0 - th_n * th_n
    ct_sn = ct_sn + ct_thn * k.sharp_n * sech_n + ct_rn * _d_sqrt_abs(s_n, r_n)
    ct_shn = ct_thn * s_n * sech_n
    # s_n = e_v + k_n e_p
    ct_ev = ct_ev + ct_sn
    ct_ep = k.k_n * ct_sn
    ct_kn = ct_kn + e_p * ct_sn
    ct_k = _Gains(*(_unbroadcast(a, g) for a, g in zip(
        (ct_kn, ct_ka, ct_cn, ct_bn, ct_ca, ct_ba, ct_shn, ct_sha), k)))
    ct_x = (ct_ep, ct_ev, ct_R, ct_W)
    ct_cs = (ct_wn, ct_wa, ct_Rprev)
    # the reference is shared by a block (a last axis of 1)
    ct_r = tuple(_unbroadcast(a, b) for a, b in zip((-ct_ep, -ct_ev, ct_u, ct_h), (rp, rv, ra, h)))
    return ct_k, None, ct_x, ct_cs, ct_r, None


_law.defvjp(_law_fwd, _law_bwd, symbolic_zeros=True)


def _coefficients(gains, params) -> tuple[_Gains, _Consts]:
    """The law's `_Gains` from `controllers.STGains` (c and b by the paper's rule where unset)
    and its `_Consts` from the vehicle (`guidance.limits`)."""
    c_n, b_n, c_a, b_a = gains.coefficients()
    k = _Gains(*(jnp.asarray(a) for a in (gains.k_n, gains.k_a, c_n, b_n, c_a, b_a,
                                            gains.sharp_n, gains.sharp_a)))
    lim = limits(params)
    c = _Consts(params.gravity, params.mass, params.inertia, jnp.tan(lim.tilt_max),
                lim.f_vertical_min, lim.f_max)
    return k, c


def update(gains, params, cs, state, ref, dt, anti_windup: bool, heading: str,
           fence=no_fence) -> tuple[Any, Any]:
    """`super_twisting(surface="corrected", rates="fd")`'s update, with the hand-written
    adjoint; the same arguments and results (`controllers.Controller`)."""
    k, c = _coefficients(gains, params)
    one = getattr(fence, "keywords", {}).get("one", None)
    one = jnp.ones((), state.p.dtype) if one is None else one
    h = heading_vector(ref.v, jnp.asarray(ref.yaw), heading)
    w_n1, w_a1, R_d, Omega_d, thrust, torque, u_n, u_a, s_n, s_a, sat = _law(
        k, c, (state.p, state.v, state.R, state.Omega), (cs.w_n, cs.w_a, cs.R_d),
        (ref.p, ref.v, ref.a, h), one, float(dt), anti_windup)
    out = ControlOutput(thrust=thrust, torque=torque, u_n=u_n, u_a=u_a, s_n=s_n, s_a=s_a,
                        R_d=R_d, Omega_d=Omega_d, un_saturated=sat)
    return _STState(w_n=w_n1, w_a=w_a1, R_d=R_d, Omega_d=Omega_d), out
