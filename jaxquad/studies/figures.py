"""The paper's figures, regenerated in simulation: `jaxquad figures --out DIR [--only NAME]`.

Every figure of the paper's results (Figs. 4-8, simulations of §3.3-3.4; Figs. 10-29, the
experiments of §4 flown in simulation) has one builder here, and one file pair
`DIR/<name>.png` and `DIR/<name>.pdf`.  Naming scheme: `figNN-<scenario>-<panel>`, NN the paper's
figure number (two digits), so `ls` sorts the files in the paper's order and `--only fig12` or
`--only fig12-circle-yaw` picks one.  `jaxquad figures --list` prints them all.

Conventions of every figure: the NED state is shown with altitude up (h = -z, m), positions in m,
errors in cm, angles in degrees, time in s; the reference is a dashed black line, the vehicle
solid; R's columns are the forward f, binormal b and normal n vectors (R = [f b n], as the
paper's R_d = [f_g b_g n_g]).  The circle's yaw is shown wrapped to (-180, 180] deg, as the
paper's Fig. 12 and 17; the lemniscate's continuously (unwrapped), as the paper's Fig. 23 says.

The flights are the presets of `jaxquad.simulation.scenarios` (durations from the presets unless
`--duration`), default gains, the paper's nominal disturbance draw, RK4; each distinct flight is
simulated once per call and shared by the figures that show it.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from jaxquad.errors import JaxquadError

__all__ = ["FIGURES", "names", "resolve", "make_figures", "Flight", "Flights", "tracking_figure",
           "zoom_after_transient",
           "path3d_figure", "yaw_figure", "break_wraps", "vectors_figure", "sliding_figure",
           "add_figures_parser"]

ALT = np.array([1.0, 1.0, -1.0])  # NED -> (north, east, altitude)
AXES = ("x north (m)", "y east (m)", "altitude (m)")
REF = {"color": "k", "ls": "--", "lw": 1.0}
MAX_POINTS = 4000  # lines are decimated to at most this many points (file size; invisible)
CONTROLLER_LABELS = {"st": "super-twisting", "pd": "PD", "smc": "conventional SMC",
                     "lee": "Lee SE(3)"}


def _plt():
    """matplotlib.pyplot with jaxquad's plot style applied (imported on first use)."""
    from jaxquad.io import plots

    plots.style()
    import matplotlib.pyplot as plt

    return plt


def _log_headroom(ax, decades: float = 1.5) -> None:
    """Raise a log axis' top by `decades` so that a legend at the top covers no data."""
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi * 10 ** decades)


def _legend_above(ax, **kw):
    """`plots.legend_above` (imported on first use)."""
    from jaxquad.io import plots

    return plots.legend_above(ax, **kw)


def _dec(*arrays):
    """Every k-th sample of each array, k chosen so that a line has at most MAX_POINTS points.

    Args:
      *arrays: arrays of equal length along axis 0.

    Returns:
      The decimated array, or a tuple of them when several were given.
    """
    n = len(arrays[0])
    k = max(1, int(np.ceil(n / MAX_POINTS)))
    out = tuple(np.asarray(a)[::k] for a in arrays)
    return out if len(out) > 1 else out[0]


@dataclasses.dataclass(frozen=True)
class Flight:
    """One simulated flight: its numpy log and metrics, and what it was."""

    scenario: str
    controller: str
    wind: str | None
    log: Any
    metrics: Any
    transient: float = 5.0  # s: the metrics' RMSE and max error are measured after it

    @property
    def rmse_title(self) -> str:
        """'RMSE x cm after t s' (the metrics skip the transient), or 'vehicle lost at t s'."""
        if bool(self.metrics.failed):
            return f"vehicle lost at {float(self.metrics.fail_time):.3g} s"
        return (f"RMSE {float(self.metrics.rmse_m) * 100:.3g} cm after "
                f"{self.transient:.3g} s")

    @property
    def label(self) -> str:
        """The controller's name for legends and titles."""
        return CONTROLLER_LABELS.get(self.controller, self.controller)

    @property
    def error_cm(self) -> np.ndarray:
        """(n,) position error |p - p_d| at every logged step, cm."""
        return 100 * np.linalg.norm(self.log.p - self.log.ref.p, axis=-1)


class Flights:
    """Flights simulated on demand, once per (scenario, controller, wind), with numpy logs.

    Args:
      duration: every flight's length, s (None: the presets').
      integrator: "rk4" or "euler".
      params: the `VehicleParams` flown (None: the AR.Drone 2.0), with each controller's
        default gains for it (`controllers.vehicle_gains`).
    """

    def __init__(self, duration: float | None = None, integrator: str = "rk4", params=None):
        self.duration, self.integrator, self.params = duration, integrator, params
        self._cache: dict[tuple, Flight] = {}

    def __call__(self, scenario: str, controller: str = "st", wind: str | None = None) -> Flight:
        """The `Flight` of a preset (`scenarios.get`) with a controller and a wind name."""
        k = (scenario, controller, wind)
        if k not in self._cache:
            import jax

            from jaxquad.simulation.rollout import simulate
            from jaxquad.simulation.scenarios import get

            sc = get(scenario, wind=wind, duration=self.duration)
            res = simulate(sc, controller, params=self.params, integrator=self.integrator)
            log = jax.tree_util.tree_map(np.asarray, res.log)
            self._cache[k] = Flight(scenario, controller, wind, log,
                                    jax.tree_util.tree_map(np.asarray, res.metrics),
                                    float(sc.transient))
        return self._cache[k]


# ----------------------------------------------------------------------------- panels
# `*_axes` draw into given axes, `*_figure` return a new matplotlib Figure; the notebooks call
# them directly too.

def tracking_axes(axs, flight: Flight, label: str = "vehicle", ref: bool = True, **kw):
    """Per-axis position (north, east, altitude) against the reference on three axes."""
    t, p, r = _dec(flight.log.t, flight.log.p * ALT, flight.log.ref.p * ALT)
    for i, a in enumerate(axs):
        if ref:
            a.plot(t, r[:, i], label="reference", **REF)
        a.plot(t, p[:, i], label=label, lw=1.2, **kw)
        a.set_ylabel(AXES[i])
        a.ticklabel_format(axis="y", useOffset=False)  # 1.500 m, not +1.5 above the axis
    axs[-1].set_xlabel("time (s)")


def error_axes(axs, flight: Flight, label: str = "vehicle", **kw):
    """Per-axis tracking error (vehicle minus reference; north, east, altitude), cm."""
    t, e = _dec(flight.log.t, (flight.log.p - flight.log.ref.p) * ALT * 100)
    for i, a in enumerate(axs):
        a.plot(t, e[:, i], label=label, lw=1.0, **kw)
        a.set_ylabel(f"error {AXES[i].split(' (')[0]} (cm)")
    axs[-1].set_xlabel("time (s)")


def zoom_after_transient(axs, t0: float, factor: float = 3.0, unit: str = " cm") -> None:
    """Scale each axes' y range to its lines after `t0` (s) where the start-up transient
    would otherwise flatten them (a peak more than `factor` times the later range), and say
    so on the axes: the transient is drawn, off-scale."""
    for a in axs:
        late, peak = [], 0.0
        for ln in a.get_lines():
            x, y = np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)
            ok = np.isfinite(y)
            peak = max(peak, float(np.max(np.abs(y[ok]), initial=0.0)))
            late.append(y[ok & (x >= t0)])
        late = np.concatenate(late) if late else np.zeros(0)
        if late.size == 0:
            continue
        lo, hi = float(late.min()), float(late.max())
        span = max(hi - lo, 1e-9)
        if peak <= factor * max(abs(lo), abs(hi), 1e-12):
            continue
        a.set_ylim(lo - 0.25 * span, hi + 0.25 * span)
        a.text(0.99, 0.03, f"start-up off-scale (peak {peak:.2g}{unit})", transform=a.transAxes,
               ha="right", va="bottom", fontsize=7, color="0.35")


def tracking_figure(flight: Flight, title: str = ""):
    """Figs. 11, 16, 22, 27: x, y, altitude of the vehicle against the reference (left) and
    the per-axis error (right)."""
    plt = _plt()
    fig, axs = plt.subplots(3, 2, figsize=(11, 6), sharex=True)
    tracking_axes(axs[:, 0], flight)
    error_axes(axs[:, 1], flight, color="C3")
    zoom_after_transient(axs[:, 1], flight.transient)
    for i, a in enumerate(axs[:, 0]):
        a.set_title(f"({'abc'[i]})", loc="left")
    _legend_above(axs[0, 0])
    axs[0, 1].set_title("tracking error", loc="left")
    fig.suptitle(title or f"{flight.scenario}: per-axis tracking")
    fig.tight_layout()
    return fig


def path3d_axes(ax, flight: Flight, label: str = "vehicle", ref: bool = True, **kw):
    """The 3D path (north, east, altitude; m) on a 3D axes, with the reference if `ref`."""
    p, r = _dec(flight.log.p * ALT, flight.log.ref.p * ALT)
    if ref:
        ax.plot(r[:, 0], r[:, 1], r[:, 2], label="reference", **REF)
    ax.plot(p[:, 0], p[:, 1], p[:, 2], label=label, lw=1.2, **kw)
    from jaxquad.io.plots import set_min_zspan

    set_min_zspan(ax, r[:, 2], p[:, 2])
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("altitude (m)")


def path3d_figure(flight: Flight, title: str = ""):
    """Figs. 10, 15, 21: the 3D path (altitude up) against the reference (Fig. 26, the hover,
    has its own: positions around a set point)."""
    plt = _plt()
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    path3d_axes(ax, flight)
    ax.legend(loc="upper left")
    fig.suptitle(title or f"{flight.scenario}: 3D path ({flight.rmse_title})")
    fig.tight_layout()
    return fig


def break_wraps(t, y, jump=180.0):
    """Insert NaN where a wrapped angle jumps, so the line breaks instead of drawing a wall."""
    idx = np.nonzero(np.abs(np.diff(y)) > jump)[0] + 1
    return np.insert(t.astype(float), idx, np.nan), np.insert(y.astype(float), idx, np.nan)


def yaw_figure(flight: Flight, wrapped: bool = True, title: str = ""):
    """Figs. 12, 17, 23: yaw of R and of R_d, in degrees (wrapped or continuous)."""
    plt = _plt()
    log = flight.log
    yaw = log.yaw
    yaw_d = np.arctan2(log.R_d[:, 1, 0], log.R_d[:, 0, 0])
    fig, ax = plt.subplots(figsize=(7, 3.2))
    t = np.asarray(log.t)
    for y, lab, style in ((yaw, "vehicle (R)", {"lw": 1.6}), (yaw_d, "desired (R_d)", REF)):
        y = np.degrees(np.angle(np.exp(1j * y)) if wrapped else np.unwrap(y))
        tt, yy = _dec(t, y)
        if wrapped:
            tt, yy = break_wraps(tt, yy)
        ax.plot(tt, yy, label=lab, **style)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("yaw ψ (deg)" + ("" if wrapped else ", continuous"))
    if wrapped:
        ax.set_ylim(-190, 190)
        ax.set_yticks([-180, -90, 0, 90, 180])
    ax.legend(loc="best")
    fig.suptitle(title or f"{flight.scenario}: yaw, turning with the path tangent")
    fig.tight_layout()
    return fig


VECTORS = (("binormal b", 1), ("forward f", 0), ("normal n", 2))  # the paper's panel order


def vectors_figure(flight: Flight, title: str = "", order=VECTORS):
    """Figs. 13, 18, 24: the components of R's and R_d's columns f, b, n (unitless); Fig. 5
    has its own layout, with a control and wind panel."""
    plt = _plt()
    log = flight.log
    fig, axs = plt.subplots(len(order), 1, figsize=(7, 2.3 * len(order)), sharex=True)
    t = _dec(log.t)
    for j, (a, (name, col)) in enumerate(zip(axs, order)):
        v, vd = _dec(log.R[:, :, col], log.R_d[:, :, col])
        for i, comp in enumerate("xyz"):
            a.plot(t, vd[:, i], color=f"C{i}", ls="--", lw=1.0)
            a.plot(t, v[:, i], color=f"C{i}", lw=1.2, label=f"{name[0]}_{comp}")
        a.set_ylabel(f"{name} (-)")
        a.set_ylim(-1.1, 1.1)
        a.set_title(f"({'abc'[j]}) {name}", loc="left")
        _legend_above(a)
    axs[-1].set_xlabel("time (s)")
    fig.suptitle((title or f"{flight.scenario}: control vectors") + ": R solid, R_d dashed")
    fig.tight_layout()
    return fig


def sliding_figure(flight: Flight, title: str = ""):
    """Figs. 14, 19, 25, 29: (a) sliding variables s_n, s_a; (b) control signals u_n, T, u_a."""
    plt = _plt()
    log = flight.log
    fig = plt.figure(figsize=(11, 6.5))
    gs = fig.add_gridspec(6, 2)
    t = _dec(log.t)
    panels = [
        # the paper's (a) column (sliding variables) and (b) column (controls), numbered
        (gs[0:3, 0], log.s_n, "s_n (m/s)", "(a1) position sliding variable"),
        (gs[3:6, 0], log.s_a, "s_a (rad/s)", "(a2) attitude sliding variable"),
        (gs[0:2, 1], log.u_n, "u_n (m/s²)", "(b1) virtual control"),
        (gs[2:4, 1], log.thrust[:, None], "thrust T (N)", "(b2) total thrust"),
        (gs[4:6, 1], log.u_a, "u_a (rad/s²)", "(b3) attitude control"),
    ]
    first = None
    for spec, y, ylab, name in panels:
        a = fig.add_subplot(spec, sharex=first)
        first = first or a
        y = _dec(y)
        comps = ("x", "y", "z") if y.shape[1] == 3 else ("T",)
        for i, c in enumerate(comps):
            a.plot(t, y[:, i], lw=1.0, color=f"C{i}", label=c)
        a.set_ylabel(ylab)
        a.set_title(name, loc="left")
        if y.shape[1] == 3:
            _legend_above(a)
        if spec in (gs[3:6, 0], gs[4:6, 1]):
            a.set_xlabel("time (s)")
    fig.suptitle(title or f"{flight.scenario}: sliding variables and control signals")
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- figures

def _fig04(F: Flights):
    """Fig. 4: the ST on the helix without and with each disturbance, and its error."""
    plt = _plt()
    cases = (("sim-nominal", "(a) ST"), ("sim-gust", "(b) ST + Gaussian gust"),
             ("sim-wind", "(c) ST + persistent wind"))
    fig = plt.figure(figsize=(11, 8))
    for k, (sc, lab) in enumerate(cases):
        f = F(sc)
        ax = fig.add_subplot(2, 2, k + 1, projection="3d")
        path3d_axes(ax, f)
        ax.set_title(f"{lab}: {f.rmse_title}", loc="left")
        if k == 0:
            ax.legend(loc="upper left")
    a = fig.add_subplot(2, 2, 4)
    for k, (sc, lab) in enumerate(cases):
        f = F(sc)
        t, e = _dec(f.log.t, f.error_cm)
        a.semilogy(t, np.maximum(e, 1e-4), lw=1.0, label=lab[4:])
    a.set_xlabel("time (s)")
    a.set_ylabel("|p - p_d| (cm)")
    a.set_title("(d) position error (starts 0.48 m off the path)", loc="left")
    _log_headroom(a)
    a.legend(loc="upper right")
    fig.suptitle("Fig. 4: super-twisting without and with disturbances (helix)")
    fig.tight_layout()
    return fig


def _fig05(F: Flights):
    """Fig. 5: R's and R_d's columns, the control and the wind under the persistent wind."""
    plt = _plt()
    f = F("sim-wind")
    log = f.log
    fig, axs = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    t = _dec(log.t)
    order = (("forward f", 0), ("normal n", 2), ("binormal b", 1))
    for j, (name, col) in enumerate(order):
        a = axs.flat[j]
        v, vd = _dec(log.R[:, :, col], log.R_d[:, :, col])
        for i, comp in enumerate("xyz"):
            a.plot(t, vd[:, i], color=f"C{i}", ls="--", lw=1.0)
            a.plot(t, v[:, i], color=f"C{i}", lw=1.2, label=f"{name[0]}_{comp}")
        a.set_ylabel(f"{name} (-)")
        a.set_title(f"({'abc'[j]}) {name}", loc="left")
        _legend_above(a)
    a = axs.flat[3]
    un, w = _dec(log.u_n, log.wind)
    same = np.array_equal(w[:, 0], w[:, 1])  # the paper's wind is the same in X and Y
    for i, comp in enumerate("xy"):
        a.plot(t, un[:, i], color=f"C{i}", lw=1.2, label=f"u_n,{comp}")
        if not (same and i == 0):
            a.plot(t, w[:, i], color=f"C{i}", ls=":", lw=1.0,
                   label="wind x = y" if same else f"wind {comp}")
    a.set_ylabel("u_n (m/s²), wind (m/s)")
    a.set_title("(d) control + wind", loc="left")
    _legend_above(a)
    for a in axs[1]:
        a.set_xlabel("time (s)")
    fig.suptitle("Fig. 5: guidance frame tracking under the persistent wind (helix): "
                 "R solid, R_d dashed")
    fig.tight_layout()
    return fig


def _comparison(scenario: str, number: int, what: str):
    """The builder of Figs. 6-8: ST, PD and SMC on one case (3D paths), and every controller's
    error."""
    def build(F: Flights):
        plt = _plt()
        fig = plt.figure(figsize=(11, 8))
        for k, c in enumerate(("st", "pd", "smc")):
            f = F(scenario, c)
            ax = fig.add_subplot(2, 2, k + 1, projection="3d")
            path3d_axes(ax, f, color=f"C{k}")
            ax.set_title(f"({'abc'[k]}) {f.label}: {f.rmse_title}", loc="left")
            if k == 0:
                ax.legend(loc="upper left")
        a = fig.add_subplot(2, 2, 4)
        for k, c in enumerate(("st", "pd", "smc", "lee")):
            f = F(scenario, c)
            t, e = _dec(f.log.t, f.error_cm)
            a.semilogy(t, np.maximum(e, 1e-4), lw=1.0, color=f"C{k}", label=f.label)
        a.set_xlabel("time (s)")
        a.set_ylabel("|p - p_d| (cm)")
        a.set_title("(d) position error, all controllers", loc="left")
        _log_headroom(a)
        a.legend(loc="upper right", ncol=2)
        fig.suptitle(f"Fig. {number}: ST vs PD vs conventional SMC (and Lee SE(3)), {what} "
                     "(helix)")
        fig.tight_layout()
        return fig

    return build


def _family(scenario: str, numbers: tuple[int, int, int, int, int], what: str, wrapped: bool):
    """The five figures of one experiment (3D path, axes, yaw, vectors, sliding), numbered as
    given: {name: (builder, flights)}."""
    n3, nax, nyaw, nvec, nsl = numbers
    return {
        f"fig{n3:02d}-{scenario}-3d": (
            lambda F: path3d_figure(F(scenario), f"Fig. {n3}: {what}, 3D path"), (scenario,)),
        f"fig{nax:02d}-{scenario}-axes": (
            lambda F: tracking_figure(F(scenario), f"Fig. {nax}: {what}, x, y, altitude"),
            (scenario,)),
        f"fig{nyaw:02d}-{scenario}-yaw": (
            lambda F: yaw_figure(F(scenario), wrapped, f"Fig. {nyaw}: {what}, yaw"
                                 + (" (wrapped)" if wrapped else " (continuous)")), (scenario,)),
        f"fig{nvec:02d}-{scenario}-vectors": (
            lambda F: vectors_figure(F(scenario), f"Fig. {nvec}: {what}, control vectors"),
            (scenario,)),
        f"fig{nsl:02d}-{scenario}-sliding": (
            lambda F: sliding_figure(F(scenario), f"Fig. {nsl}: {what}, sliding variables and "
                                     "controls"), (scenario,)),
    }


def _fig20(F: Flights):
    """Fig. 20: the circle with and without the fan, per axis."""
    plt = _plt()
    fig, axs = plt.subplots(3, 2, figsize=(11, 6.5), sharex=True)
    # the fan first, so that the smaller undisturbed error is drawn on top of it
    for f, lab, c in ((F("circle-fan"), "with the fan", "C3"), (F("circle"), "no disturbance",
                                                                "C0")):
        tracking_axes(axs[:, 0], f, label=lab, ref=(c == "C3"), color=c)
        error_axes(axs[:, 1], f, label=lab, color=c)
    zoom_after_transient(axs[:, 1], f.transient)
    for i, a in enumerate(axs[:, 0]):
        a.set_title(f"({'abc'[i]})", loc="left")
    _legend_above(axs[0, 0])
    axs[0, 1].set_title("tracking error", loc="left")
    fig.suptitle("Fig. 20: circle with and without the fan's disturbance")
    fig.tight_layout()
    return fig


def _fig26(F: Flights):
    """Fig. 26: the hover in the fan's jet, 3D positions around the set point."""
    plt = _plt()
    f = F("hover-fan")
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    p = _dec(f.log.p * ALT)
    r = f.log.ref.p[0] * ALT
    ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.0, label="vehicle")
    ax.scatter([r[0]], [r[1]], [r[2]], color="k", marker="x", s=40, label="set point")
    ax.set_xlabel("x north (m)")
    ax.set_ylabel("y east (m)")
    ax.set_zlabel("altitude (m)")
    ax.legend(loc="upper left")
    fig.suptitle("Fig. 26: hover at 1.5 m in the fan's jet, 3D positions")
    fig.tight_layout()
    return fig


def _fig28(F: Flights):
    """Fig. 28: the hover in the fan's jet, maximum error per axis."""
    plt = _plt()
    f = F("hover-fan")
    m = 100 * np.asarray(f.metrics.max_abs_error_m)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bars = ax.bar(["x north", "y east", "altitude"], m, color=["C0", "C1", "C2"])
    ax.bar_label(bars, fmt="%.2f cm")
    ax.set_ylabel("maximum |error| (cm)")
    ax.set_ylim(0, 1.25 * max(m.max(), 1e-3))
    ax.set_title(f"after the {f.transient:.0f} s transient; "
                 "set point (0, 0) m, altitude 1.5 m", loc="left")
    fig.suptitle("Fig. 28: hover in the fan's jet, maximum error per axis")
    fig.tight_layout()
    return fig


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """One paper figure: its file stem, its builder, and the flights it needs."""

    name: str
    build: Callable[[Flights], Any]
    flights: tuple


def _registry() -> dict[str, FigureSpec]:
    """Every paper figure by name (file stem), sorted: the paper's order."""
    raw: dict[str, tuple[Callable, tuple]] = {
        "fig04-st-disturbances": (_fig04, ("sim-nominal", "sim-gust", "sim-wind")),
        "fig05-st-wind-vectors": (_fig05, ("sim-wind",)),
        "fig06-comparison-nominal": (_comparison("sim-nominal", 6, "no disturbance"),
                                     ("sim-nominal",) * 4),
        "fig07-comparison-gust": (_comparison("sim-gust", 7, "Gaussian gust"), ("sim-gust",) * 4),
        "fig08-comparison-wind": (_comparison("sim-wind", 8, "persistent wind"),
                                  ("sim-wind",) * 4),
    }
    raw.update(_family("circle", (10, 11, 12, 13, 14), "circle", wrapped=True))
    raw.update(_family("circle-fan", (15, 16, 17, 18, 19), "circle with the fan", wrapped=True))
    raw["fig20-circle-with-without-fan"] = (_fig20, ("circle", "circle-fan"))
    raw.update(_family("lemniscate", (21, 22, 23, 24, 25), "lemniscate", wrapped=False))
    raw["fig26-hover-fan-3d"] = (_fig26, ("hover-fan",))
    raw["fig27-hover-fan-axes"] = (
        lambda F: tracking_figure(F("hover-fan"), "Fig. 27: hover in the fan's jet, x, y, "
                                  "altitude"), ("hover-fan",))
    raw["fig28-hover-fan-max-error"] = (_fig28, ("hover-fan",))
    raw["fig29-hover-fan-sliding"] = (
        lambda F: sliding_figure(F("hover-fan"), "Fig. 29: hover in the fan's jet, sliding "
                                 "variables and controls"), ("hover-fan",))
    return {k: FigureSpec(k, *raw[k]) for k in sorted(raw)}


FIGURES: dict[str, FigureSpec] = _registry()


def names() -> list[str]:
    """Every figure's name (file stem), in the paper's order."""
    return list(FIGURES)


def resolve(only: list[str] | None) -> list[str]:
    """The figure names that `--only` values select, in the paper's order.

    Args:
      only: values, each a full name (fig12-circle-yaw), its prefix `figNN`, or several of
        them comma-separated; None or empty: all.

    Returns:
      The selected names.

    Raises:
      JaxquadError: an unknown name.
    """
    if not only:
        return names()
    chosen: list[str] = []
    for item in only:
        for part in (s.strip() for s in item.split(",")):
            if not part:
                continue
            hits = [n for n in FIGURES if n == part or n.split("-")[0] == part]
            if not hits:
                raise JaxquadError(f"unknown figure {part!r}; choose from {', '.join(FIGURES)} "
                                   "(or their figNN prefix)")
            chosen += [h for h in hits if h not in chosen]
    return [n for n in FIGURES if n in chosen]


def make_figures(out: str | Path, only: list[str] | None = None, duration: float | None = None,
                 integrator: str = "rk4", dpi: int | None = None, progress: bool = True,
                 formats=("png", "pdf"), params=None) -> list[Path]:
    """Build the chosen figures and write each as `out/<name>.<fmt>`, atomically.

    Args:
      out: the output folder.
      only: `--only` values (`resolve`); None: all.
      duration: every flight's length, s (None: the presets').
      integrator: "rk4" or "euler".
      dpi: PNG resolution (None: the style's).
      progress: show a progress bar.
      formats: file formats, each "png", "pdf" or "svg".
      params: the `VehicleParams` flown (None: the AR.Drone 2.0).

    Returns:
      The paths written.
    """
    import matplotlib.pyplot as plt

    from jaxquad.io import files as _io

    selected = resolve(only)
    F = Flights(duration, integrator, params)
    out = Path(out)
    written: list[Path] = []
    bar = None
    if progress:
        from jaxquad.io.progress import progress_bar as tqdm

        bar = tqdm(selected, desc="figures", unit="fig", dynamic_ncols=True)
    for name in (bar if bar is not None else selected):
        if bar is not None:
            bar.set_postfix_str(name)
        fig = FIGURES[name].build(F)
        try:
            for fmt in formats:
                path = out / f"{name}.{fmt}"
                kw = {"dpi": dpi} if (dpi and fmt == "png") else {}
                _io.save_figure(fig, path, **kw)
                written.append(path)
        finally:
            plt.close(fig)
    return written


def _cmd_figures(args) -> int:
    """`jaxquad figures`: validate the arguments, then build and write the figures."""
    if args.list:
        for n in names():
            print(n)
        return 0
    from jaxquad.io import files as _io
    from jaxquad.io.interrupt import finished
    from jaxquad.io.schema import check_duration  # the bounds `simulate` and `compare` apply

    if args.out is None:
        raise JaxquadError("--out is required (the folder for the figures)")
    check_duration(args.duration)
    if args.dpi is not None and not (10 <= args.dpi <= 600):
        raise JaxquadError(f"--dpi must be in 10..600 (got {args.dpi})")
    selected = resolve(args.only)  # validate before any simulation
    import jax.numpy as jnp

    from jaxquad.model.vehicles import load_vehicle

    # as arrays of the default float type: the AR.Drone's are then the flights' default inputs
    params = load_vehicle(args.vehicle).astype(jnp.zeros(()).dtype)
    t0 = time.perf_counter()
    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    bad = [f for f in formats if f not in ("png", "pdf", "svg")]
    if bad or not formats:
        raise JaxquadError(f"--formats takes png, pdf, svg (comma-separated), got {args.formats!r}")
    # before any simulation: a bad --out, or one holding another run's figures, must not
    # waste it
    with _io.claim_out_dir(args.out, files=tuple(f"{n}.{fmt}" for n in selected
                                                 for fmt in formats), force=args.force):
        paths = make_figures(args.out, selected, args.duration, args.integrator, args.dpi,
                             progress=not args.quiet, formats=formats, params=params)
        finished()  # every figure is written: Ctrl-C from here stops nothing
    print(f"{len(selected)} figures ({len(paths)} files) in {time.perf_counter() - t0:.1f} s "
          f"-> {args.out}")
    return 0


def add_figures_parser(sub) -> None:
    """Register `jaxquad figures` (called by jaxquad.cli)."""
    from jaxquad.io import files as _io
    from jaxquad.model.vehicles import VEHICLE_HELP

    s = sub.add_parser("figures", help="regenerate the paper's figures in simulation "
                       "(PNG and PDF, named figNN-...)")
    _io.add_out_arguments(s, required=False)
    s.add_argument("--only", action="append", default=None, metavar="NAME",
                   help="a figure name or its figNN prefix (repeat, or comma-separate); "
                   "default: all (see --list)")
    s.add_argument("--list", action="store_true", help="print the figure names and exit")
    s.add_argument("--duration", type=float, default=None,
                   help="shorten every flight to this many seconds (default: the presets'; "
                   "a Gaussian gust moves into the shortened flight)")
    s.add_argument("--integrator", default="rk4", choices=["rk4", "euler"])
    s.add_argument("--vehicle", default="ardrone2", metavar="NAME|FILE.toml", help=VEHICLE_HELP)
    s.add_argument("--dpi", type=int, default=None, help="PNG resolution (default: the style's)")
    s.add_argument("--formats", default="png,pdf", help="comma-separated: png, pdf, svg "
                   "(default png,pdf)")
    s.set_defaults(func=_cmd_figures)
