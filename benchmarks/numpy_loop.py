"""Plain-NumPy baseline of the benchmark closed loop, written the way a user would by hand.

One vehicle, a Python ``for`` loop, float64 NumPy scalars and (3,) / (3, 3) arrays.  It is a
line-by-line port (no JAX, no jaxquad import) of what ``jaxquad.simulation.rollout.simulate("circle", "st",
wind="persistent", integrator="euler")`` runs:

* reference: ``trajectories.Circle(radius=1.5, period=25, altitude=1.5)`` in closed form;
* initial state (``rollout.initial_state``): at rest on the path start, facing the tangent,
  rotors at m g / 4;
* controller: ``controllers.super_twisting()`` with its defaults (surface "corrected", rates
  "fd", heading "tangent", anti-windup) and the default ``STGains``, at 200 Hz;
* guidance: ``guidance.saturate_un`` / ``heading_vector`` / ``guidance_frame``;
* mixer: ``dynamics.allocate`` then ``saturate`` (clip to [f_min, f_max]); the command is held
  over 5 physics steps of 1 ms;
* physics (``dynamics.step`` with ``integrator="euler"``): first-order motor lag, aerodynamic
  force (drag, side force, lift, moments), rotor gyroscopic moment, semi-implicit Euler with the
  exponential map, and one Newton-Schulz re-orthonormalization per control step (after the 5
  substeps, as the rollout's inner loop does);
* disturbance: ``disturbances.PersistentWind`` with its nominal draw (zero phases);
* metric: position RMSE after the transient (``metrics.accumulate`` / ``summarize``), with a
  failed run frozen and no longer counted, as in the rollout.

Arithmetic follows jaxquad's component forms (``so3.dot`` etc. sum left to right) so the two
agree to rounding; see ``tests/test_numpy_baseline.py``.

    >>> out = simulate(2.0)
    >>> out["p"].shape, out["steps"]
    ((400, 3), 2000)
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["DEFAULT_PARAMS", "GAINS", "simulate", "steps_per_second"]

# The AR.Drone 2.0 preset (jaxquad.model.params.ardrone2); the test checks these against it.
DEFAULT_PARAMS: dict = {
    "mass": 0.42,
    "inertia": np.diag([2.2376e-3, 2.9852e-3, 4.8037e-3]),
    "arm": 0.1785,
    "thrust_coeff": 8.048e-6,
    "torque_coeff": 2.423e-7,
    "f_min": 0.0,
    "f_max": 1.6,
    "motor_tau": 0.0,
    "rotor_inertia": 2e-5,
    "drag_area": 0.0151,
    "side_area": 0.0,
    "lift_area": 0.0,
    "aero_moment": np.zeros(3),
    "air_density": 1.225,
    "gravity": 9.80665,
    "tilt_max": 0.5,
}

# Default super-twisting gains (jaxquad.control.controllers.STGains); c = 1.5 sqrt(H), b = 1.1 H.
GAINS: dict = {"k_n": 2.5, "H_n": 4.0, "k_a": 8.0, "H_a": 30.0, "sharp_n": 20.0,
               "sharp_a": 20.0}

# Scenario "circle" (jaxquad.simulation.scenarios) and its timing.
RADIUS, PERIOD, ALTITUDE, PATH_YAW = 1.5, 25.0, 1.5, 0.0
DT, CONTROL_DT, SUBSTEPS = 1e-3, 5e-3, 5
SCENARIO_TRANSIENT = 5.0
FAILURE_ERROR_M = 5.0

# PersistentWind: sum of four sines per axis, gains (1, 1, 0) on the NED axes.
WIND_OMEGA = np.array([0.8 * math.pi, 0.2 * math.pi, 0.4 * math.pi, 0.6 * math.pi])
WIND_OFFSET = np.array([0.0, 0.5 * math.pi, 0.0, 0.5 * math.pi])
WIND_AXES = np.array([1.0, 1.0, 0.0])
WIND_SCALE = 1.0

_SMALL_SQ = 1e-3  # so3.exp: Taylor series below this squared angle
I3 = np.eye(3)


# --- small vector / matrix helpers (left-to-right sums, like jaxquad.math.so3) ------------------------

def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def matvec(A, v):
    return A[:, 0] * v[0] + A[:, 1] * v[1] + A[:, 2] * v[2]


def matTvec(A, v):
    return A[0] * v[0] + A[1] * v[1] + A[2] * v[2]


def matmul(A, B):
    return np.outer(A[:, 0], B[0]) + np.outer(A[:, 1], B[1]) + np.outer(A[:, 2], B[2])


def matTmul(A, B):
    return np.outer(A[0], B[0]) + np.outer(A[1], B[1]) + np.outer(A[2], B[2])


def skew_vee(A):
    return 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])


def normalize(a, fallback):
    sq = dot(a, a)
    if sq > 1e-18:
        return a / math.sqrt(sq)
    return fallback


def so3_exp(w):
    """exp(hat(w)) by Rodrigues, with the same Taylor branch as so3.exp."""
    x = dot(w, w)
    if x < _SMALL_SQ:
        a = 1.0 - x / 6.0 * (1.0 - x / 20.0 * (1.0 - x / 42.0))
        b = 0.5 * (1.0 - x / 12.0 * (1.0 - x / 30.0 * (1.0 - x / 56.0)))
    else:
        t = math.sqrt(x)
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / x
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    W2 = np.outer(w, w) - x * I3
    return I3 + a * W + b * W2


def inverse3(A):
    """Adjugate inverse (as so3.inverse), so J^-1 rounds the same way."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    inv = np.array([
        [c00, A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2], A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]],
        [c01, A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0], A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]],
        [c02, A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1], A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]],
    ])
    return inv / det


# --- the closed loop ------------------------------------------------------------------------------

def reference(t):
    """Circle reference (p, v, a) at time t (closed form, as trajectories._orbit)."""
    om = 2.0 * math.pi / PERIOD
    th = om * t
    c, s = math.cos(th), math.sin(th)
    rc, rs = RADIUS * c, RADIUS * s
    w2 = om * om
    vx, vy = -om * rs, om * rc
    return (np.array([rc, rs, -ALTITUDE]), np.array([vx, vy, 0.0]),
            np.array([-w2 * rc, -w2 * rs, 0.0]))


def wind(t):
    """PersistentWind nominal draw: (3,) m/s NED at time t."""
    v = float(np.sum(np.sin(WIND_OMEGA * t + WIND_OFFSET)))
    return WIND_SCALE * WIND_AXES * v


def simulate(duration: float, params: dict | None = None) -> dict:
    """Fly the circle in the persistent wind with the super-twisting controller.

    Args:
      duration: s (a whole number of 5 ms control steps is flown).
      params: vehicle parameters overriding `DEFAULT_PARAMS` (same names as VehicleParams).

    Returns:
      {"p": (n_control, 3) positions before each control step, "t": (n_control,) s,
       "rmse_m": position RMSE after the transient (min(5 s, duration / 2)), "failed": bool,
       "steps": physics steps taken}.
    """
    P = dict(DEFAULT_PARAMS)
    if params:
        unknown = set(params) - set(P)
        if unknown:
            raise ValueError(f"unknown vehicle parameter(s): {', '.join(sorted(unknown))}")
        P.update(params)
    m, g = float(P["mass"]), float(P["gravity"])
    J = np.asarray(P["inertia"], dtype=float)
    J_inv = inverse3(J)
    d = P["arm"] * math.sqrt(0.5)
    c_tf = P["torque_coeff"] / P["thrust_coeff"]
    k_T, f_min, f_max = P["thrust_coeff"], P["f_min"], P["f_max"]
    tau_m, I_r = P["motor_tau"], P["rotor_inertia"]
    rho, CdA, CyA, ClA = P["air_density"], P["drag_area"], P["side_area"], P["lift_area"]
    aero_M = np.asarray(P["aero_moment"], dtype=float)
    # guidance.limits
    fz_min = 0.15 * g
    F_max = 0.9 * 4.0 * f_max / m
    tan_tilt = math.tan(P["tilt_max"])
    # gains
    k_n, k_a = GAINS["k_n"], GAINS["k_a"]
    sh_n, sh_a = GAINS["sharp_n"], GAINS["sharp_a"]
    c_n, b_n = 1.5 * math.sqrt(GAINS["H_n"]), 1.1 * GAINS["H_n"]
    c_a, b_a = 1.5 * math.sqrt(GAINS["H_a"]), 1.1 * GAINS["H_a"]
    # motor lag over one physics step (exact first-order response)
    if tau_m > 0:
        m_w = -math.expm1(-DT / tau_m)  # as dynamics.motor_coefficients
        decay, mean_w = 1.0 - m_w, tau_m / DT * m_w
    else:
        decay = mean_w = 0.0
    e3g = np.array([0.0, 0.0, g])
    e1, e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    e_yaw = np.array([math.cos(PATH_YAW), math.sin(PATH_YAW), 0.0])
    blend2 = 0.05 * 0.05

    def st_term(s, w, c, sharp):
        return -c * np.sqrt(np.abs(s)) * np.tanh(sharp * s) + w

    def desired_frame(p, v, p_d, v_d, a_d, w_n):
        """u_n (saturated), saturated flag and R_d = [f_g b_g n_g]."""
        e_v = v - v_d
        s_n = e_v + k_n * (p - p_d)
        u = a_d - k_n * e_v + st_term(s_n, w_n, c_n, sh_n)
        # guidance.saturate_un
        Fz = g - u[2]
        Fz_s = min(max(Fz, fz_min), F_max)
        h_sq = u[0] * u[0] + u[1] * u[1]
        h_max = min(Fz_s * tan_tilt, math.sqrt(max(F_max * F_max - Fz_s * Fz_s, 0.0)))
        big = h_sq > h_max * h_max
        clipped = Fz_s != Fz
        if big or clipped:
            u = u.copy()
            if big:
                scale = h_max / math.sqrt(h_sq)
                u[0] *= scale
                u[1] *= scale
            if clipped:
                u[2] = g - Fz_s
        # guidance.heading_vector ("tangent") and guidance_frame
        sigma = 0.05 * blend2 / (blend2 + v_d[0] * v_d[0] + v_d[1] * v_d[1])
        h = np.array([v_d[0], v_d[1], 0.0]) + sigma * e_yaw
        n_g = normalize(e3g - u, np.array([0.0, 0.0, 1.0]))
        b_g = normalize(cross(n_g, h), None)
        if b_g is None:
            b_g = normalize(cross(n_g, e1), e2)
        f_g = cross(b_g, n_g)
        return u, big or clipped, np.column_stack([f_g, b_g, n_g])

    # --- initial state (rollout.initial_state) and controller state (init) ---
    p_d, v_d, a_d = reference(0.0)
    speed = math.hypot(v_d[0], v_d[1])
    if speed >= 0.2:  # rollout.START_TANGENT_SPEED: the tangent
        yaw = math.atan2(v_d[1], v_d[0])
    else:  # below it the guidance frame's heading, blend included
        sigma = 0.05 * blend2 / (blend2 + speed * speed)
        yaw = math.atan2(v_d[1] + sigma * e_yaw[1], v_d[0] + sigma * e_yaw[0])
    cy, sy = math.cos(yaw), math.sin(yaw)
    R = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    p, v, Omega = p_d.copy(), np.zeros(3), np.zeros(3)
    rotor = np.full(4, m * g / 4.0)
    w_n, w_a = np.zeros(3), np.zeros(3)
    _, _, R_d_prev = desired_frame(p, v, p_d, v_d, a_d, w_n)

    n = int(round(duration / CONTROL_DT))
    transient = min(SCENARIO_TRANSIENT, 0.5 * duration)
    log_p = np.empty((n, 3))
    sq_err, count, failed, taken = 0.0, 0, False, n
    for k in range(n):
        t = k * CONTROL_DT
        p_d, v_d, a_d = reference(t)
        log_p[k] = p
        # --- super-twisting controller (controllers.super_twisting, corrected / fd) ---
        s_n = (v - v_d) + k_n * (p - p_d)
        dw_n = -b_n * np.tanh(sh_n * s_n)
        u_n, sat, R_d = desired_frame(p, v, p_d, v_d, a_d, w_n)
        Omega_d = skew_vee(matTmul(R_d_prev, R_d)) / CONTROL_DT
        if sat:
            dw_n = np.zeros(3)
        w_n = w_n + CONTROL_DT * dw_n
        Q = matTmul(R, R_d)
        e_R = -skew_vee(Q)
        QWd = matvec(Q, Omega_d)
        e_W = Omega - QWd
        s_a = e_W + k_a * e_R
        C_eW = 0.5 * ((Q[0, 0] + Q[1, 1] + Q[2, 2]) * e_W - matvec(Q, e_W))
        u_a = (-cross(Omega, QWd) - k_a * C_eW) + st_term(s_a, w_a, c_a, sh_a)
        w_a = w_a - CONTROL_DT * b_a * np.tanh(sh_a * s_a)
        torque = cross(Omega, matvec(J, Omega)) + matvec(J, u_a)
        F = e3g - u_n
        thrust = m * max(F[0] * R[0, 2] + F[1] * R[1, 2] + F[2] * R[2, 2], 0.0)
        R_d_prev = R_d
        # --- mixer (dynamics.allocate) and rotor saturation ---
        t0 = thrust / 4.0
        r, q, y = torque[0] / (4.0 * d), torque[1] / (4.0 * d), torque[2] / (4.0 * c_tf)
        f_cmd = np.array([t0 - r - q - y, t0 + r - q + y, t0 - r + q + y, t0 + r + q - y])
        f_sat = np.clip(f_cmd, f_min, f_max)
        # --- physics: SUBSTEPS semi-implicit Euler steps with the command held ---
        state0 = (p, v, R, Omega, rotor)
        for i in range(SUBSTEPS):
            ti = t + i * DT
            wnd = wind(ti)
            f_end = f_sat + (rotor - f_sat) * decay  # motor lag (ideal when tau = 0)
            f = f_sat + (rotor - f_sat) * mean_w
            rotor = f_end
            # wrench
            T = f[0] + f[1] + f[2] + f[3]
            tau = np.array([d * ((f[1] + f[3]) - (f[0] + f[2])),
                            d * ((f[2] + f[3]) - (f[0] + f[1])),
                            c_tf * (f[1] + f[2] - f[0] - f[3])])
            # aerodynamic force and moments (body air-relative velocity ub)
            ub = matTvec(R, v - wnd)
            V = math.sqrt(dot(ub, ub))
            qd = 0.5 * rho * V * V
            F_b = -CdA * (0.5 * rho * V) * ub
            M_b = np.zeros(3)
            if CyA != 0.0 or ClA != 0.0 or np.any(aero_M != 0.0):
                uu, vv, ww = ub
                uw = math.sqrt(uu * uu + ww * ww)
                ok = uu * uu + ww * ww > 1e-12
                ca, sa = (uu / uw, ww / uw) if ok else (1.0, 0.0)
                sb, cb = (vv / V, uw / V) if V > 1e-6 else (0.0, 1.0)
                alpha = math.atan2(ww, uu) if ok else 0.0
                beta = math.atan2(vv, uw) if V > 1e-6 else 0.0
                F_b = (F_b + qd * CyA * beta * np.array([-ca * sb, cb, -sa * sb])
                       - qd * ClA * alpha * np.array([-sa, 0.0, ca]))
                M_b = qd * aero_M * np.array([beta, alpha, beta])
            D_xi = matvec(R, F_b)
            # gyroscopic moment of the rotors (spin senses +, -, -, +)
            wr = np.sqrt(np.maximum(f, 0.0) / k_T)
            hr = I_r * (wr[0] - wr[1] - wr[2] + wr[3])
            gyro = -hr * np.array([Omega[1], -Omega[0], 0.0])
            # accelerations (equations 2 and 4)
            dv = (-T / m) * R[:, 2] + e3g + D_xi / m
            rhs = -cross(Omega, matvec(J, Omega)) + tau + (gyro + M_b)
            dW = matvec(J_inv, rhs)
            # semi-implicit Euler with the exponential map
            v = v + DT * dv
            Omega = Omega + DT * dW
            p = p + DT * v
            R = matmul(R, so3_exp(DT * Omega))
        # one Newton-Schulz step towards SO(3) per control step
        R = matmul(R, 1.5 * I3 - 0.5 * matTmul(R, R))
        # --- metric (metrics.accumulate) on the state before the step ---
        e = state0[0] - p_d
        err2 = dot(e, e)
        finite = all(np.all(np.isfinite(x)) for x in (p, v, R, Omega, rotor))
        if not finite or state0[2][2, 2] < 0.0 or err2 > FAILURE_ERROR_M ** 2:
            # the rollout freezes a failed run at its last finite state; nothing more counts
            failed = True
            log_p[k + 1:] = state0[0]
            taken = k + 1
            break
        if t >= transient:
            sq_err += err2
            count += 1

    mse = sq_err / max(count, 1)
    return {"p": log_p, "t": np.arange(n) * CONTROL_DT, "rmse_m": math.sqrt(mse),
            "failed": failed, "steps": taken * SUBSTEPS}


def steps_per_second(duration: float = 2.0) -> float:
    """Physics steps per second of `simulate(duration)` (after a 0.1 s warm-up run)."""
    simulate(0.1)
    t0 = time.perf_counter()
    out = simulate(duration)
    return out["steps"] / (time.perf_counter() - t0)
