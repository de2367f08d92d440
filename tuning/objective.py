"""Robust objectives of controller gains over a batch of disturbance draws.

    J(gains) = aggregate_over_draws( w_pos * MSE + w_att * attitude error + w_eff * effort
                                     + w_chat * chattering + w_sat * saturation excess
                                     + w_fail * (failed + failure proximity) )

The saturation excess and the failure proximity (`metrics.failure_margin` integrated over the
flight) are the smooth penalties: both are 0 in a clean flight and have a derivative where the
saturation and failure flags have none.

Gains are tuned in an unconstrained space theta: gain = exp(log_lo + (log_hi - log_lo) *
sigmoid(theta)), which keeps every gain positive and inside the user's [lo, hi] bounds with a
smooth, invertible map (then held inside the bounds as float32 rounds them inward: exp of a
float32 log can land an ulp outside).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.simulation import rollout as ro
from jaxquad.errors import JaxquadError

__all__ = ["CostWeights", "GainSpace", "aggregate", "make_objective",
           "AGGREGATES"]

AGGREGATES = ("mean", "cvar", "smoothmax")


@dataclasses.dataclass(frozen=True)
class CostWeights:
    """Weights of the objective's terms: per draw, cost = sum of weight x metric (position
    MSE in m^2 is the reference unit; a zero weight leaves its metric out).

    Attributes (each multiplies the `metrics.Metrics` field named):
      position: mse_m2 (m^2).
      attitude: attitude_error_mean (1/2 tr(I - R R_d^T), unitless).
      effort: effort (mean sum of rotor forces squared, N^2).
      chattering: chattering_index (N/s).
      saturation: saturation_excess (N^2, the smooth saturation penalty).
      failure: both failed (0/1) and failure_proximity (s, the smooth approach to a failure).
    """

    position: float = 1.0
    attitude: float = 0.0
    effort: float = 0.0
    chattering: float = 0.0
    saturation: float = 1e-2
    failure: float = 10.0


AXES = "xyz"


def split_entry(entry: str) -> tuple[str, int | None]:
    """A tuned entry's (gain field, axis): "k_n" -> ("k_n", None), "k_n.y" -> ("k_n", 1)."""
    name, dot, ax = entry.partition(".")
    if not dot:
        return name, None
    if len(ax) != 1 or ax not in AXES:  # one of x, y, z (not "xy": a substring of AXES)
        raise JaxquadError(f"tuned gain {entry!r}: the axis after the dot must be x, y or z")
    return name, AXES.index(ax)


class GainSpace(NamedTuple):
    """The tuned gains: entries, log-bounds, and the untuned base gains.

    An entry is a gain field ("k_n": one value for every axis) or one axis of it ("k_n.x",
    "k_n.y", "k_n.z": that gain becomes per-axis, its other axes keeping the base value).
    """

    names: tuple[str, ...]
    log_lo: Any  # (n,)
    log_hi: Any  # (n,)
    base: Any    # the controller's full gains pytree
    lo: Any = None  # (n,) float32 bounds rounded inward (None: not clipped)
    hi: Any = None

    def to_gains(self, theta):
        """Unconstrained theta (n,) -> the gains pytree."""
        g = jnp.exp(self.log_lo + (self.log_hi - self.log_lo) * jax.nn.sigmoid(theta))
        if self.lo is not None:
            # exp(log) in float32 can land an ulp outside [lo, hi]: a gain at a saturated
            # sigmoid would be reported beyond the user's bound.  Where, not clip: the
            # gradient stays 1 inside the bounds (clip's is 1/2 at a tie)
            lo, hi = jnp.asarray(self.lo, g.dtype), jnp.asarray(self.hi, g.dtype)
            g = jnp.where(g < lo, lo, jnp.where(g > hi, hi, g))
        new: dict[str, Any] = {}
        for i, entry in enumerate(self.names):
            name, ax = split_entry(entry)
            if ax is None:
                new[name] = g[i]
                continue
            comps = new.get(name)
            if comps is None:
                b = jnp.broadcast_to(jnp.asarray(getattr(self.base, name), g.dtype), (3,))
                comps = [b[k] for k in range(3)]
            comps[ax] = g[i]
            new[name] = comps
        return dataclasses.replace(self.base, **{
            n: (jnp.stack(v) if isinstance(v, list) else v) for n, v in new.items()})

    def entry_values(self, gains) -> np.ndarray:
        """(n,) float64: each entry's value in `gains` (a field tuned as one value: its mean
        over the axes)."""
        out = []
        for entry in self.names:
            name, ax = split_entry(entry)
            a = np.asarray(getattr(gains, name), np.float64)
            out.append(float(np.mean(a)) if ax is None else float(np.broadcast_to(a, (3,))[ax]))
        return np.asarray(out)

    def theta_of(self, values) -> jnp.ndarray:
        """Entry values (n,) -> theta (inverse of `to_gains`; clipped into the bounds)."""
        vals = np.asarray(values, np.float64)
        u = (np.log(vals) - np.asarray(self.log_lo)) / (np.asarray(self.log_hi)
                                                        - np.asarray(self.log_lo))
        u = np.clip(u, 1e-4, 1 - 1e-4)
        return jnp.asarray(np.log(u / (1 - u)))

    def to_theta(self, gains) -> jnp.ndarray:
        """The gains pytree -> theta (inverse of `to_gains`; values clipped into the bounds)."""
        return self.theta_of(self.entry_values(gains))

    def values(self, gains) -> dict[str, float]:
        """{entry: value} of the tuned gains, for history.csv: each the shortest decimal that
        reads back as the gain in its own precision (0.8, not the float32 0.800000011920929
        written as a float64)."""
        out = {}
        for entry in self.names:
            name, ax = split_entry(entry)
            a = np.asarray(getattr(gains, name))
            a = a if ax is None else np.broadcast_to(a, (3,))[ax]
            out[entry] = _shortest(np.mean(a), a.dtype)
        return out

    def gain_values(self, gains) -> dict[str, Any]:
        """{gain: value} of every tuned gain field, for gains.json (which `jaxquad simulate
        --gains` reads): a number, or [x, y, z] for a gain tuned per axis."""
        out: dict[str, Any] = {}
        for entry in self.names:
            name, ax = split_entry(entry)
            if name in out:
                continue
            a = np.asarray(getattr(gains, name))
            out[name] = (_shortest(np.mean(a), a.dtype) if ax is None
                         else [_shortest(x, a.dtype) for x in np.broadcast_to(a, (3,))])
        return out

    @staticmethod
    def build(base, names, bounds: dict[str, tuple[float, float]] | None = None,
              spread: float = 20.0) -> "GainSpace":
        """The space of the entries `names` ("k_n", or "k_n.x" for one axis) around `base`.

        Args:
          base: the controller's gains pytree (the untuned gains and the start of the bounds).
          names: the tuned entries; a field either whole or by axes, not both.
          bounds: {entry or field: (lo, hi)}, 0 < lo < hi; a field's bounds apply to each of
            its axes.  Default [g0 / spread, g0 * spread] around the base value g0.

        Raises JaxquadError for an unknown gain, a gain with no value (None), a field tuned
        whole and by axes, a whole field whose base is per axis, or bad bounds.
        """
        bounds = bounds or {}
        known = [f.name for f in dataclasses.fields(base)]
        whole, by_axis = set(), set()
        lo, hi = [], []
        for entry in names:
            name, ax = split_entry(entry)
            if name not in known:
                raise JaxquadError(f"no gain {name!r} (known: {', '.join(known)})")
            v = getattr(base, name)
            if v is None:
                raise JaxquadError(f"gain {name} has no value to start from; set it first")
            a = np.asarray(v, np.float64)
            (whole if ax is None else by_axis).add(name)
            if name in whole and name in by_axis:
                raise JaxquadError(f"gain {name} is tuned whole and by axes; list either "
                                   f"{name} or {name}.x/.y/.z")
            if ax is None and a.ndim and np.ptp(a) > 0:
                raise JaxquadError(f"gain {name} is per-axis ({a.tolist()}); tune its axes "
                                   f"{name}.x, {name}.y, {name}.z")
            g0 = float(np.mean(a)) if ax is None else float(np.broadcast_to(a, (3,))[ax])
            lim = bounds.get(entry, bounds.get(name, (g0 / spread, g0 * spread)))
            a_, b_ = lim
            if not (0 < a_ < b_ and np.isfinite(a_) and np.isfinite(b_)):
                raise JaxquadError(f"bounds of gain {entry} must satisfy 0 < lo < hi "
                                   f"(got {a_}, {b_})")
            lo.append(a_)
            hi.append(b_)
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        return GainSpace(tuple(names), jnp.asarray(np.log(lo)), jnp.asarray(np.log(hi)), base,
                         _inward(lo, up=True), _inward(hi, up=False))


def _shortest(x, dtype) -> float:
    """x as the shortest decimal that reads back as x in `dtype` (float64 for non-floats)."""
    t = np.dtype(dtype).type if np.dtype(dtype).kind == "f" else np.float64
    return float(str(t(x)))


def _inward(x: np.ndarray, up: bool) -> np.ndarray:
    """x in float32, rounded toward the inside of the bounds (up for a lower bound)."""
    f = x.astype(np.float32)
    bad = f < x if up else f > x
    return np.where(bad, np.nextafter(f, np.float32(np.inf if up else 0)), f)


def aggregate(costs, kind: str = "mean", alpha: float = 0.25, temperature: float = 0.1):
    """Aggregate per-draw costs (n,): their mean; CVaR_alpha, the mean of the worst
    alpha-fraction of the draws (alpha n of them: when that is not a whole number the boundary
    draw counts with its fraction, Rockafellar & Uryasev's CVaR of the empirical distribution);
    or a smooth maximum, t logsumexp(c / t) - t log n with the temperature t = temperature x
    mean(c) (the mean is part of the objective, so the gradient is that of the value)."""
    if kind == "mean":
        return jnp.mean(costs)
    if kind == "cvar":
        n = costs.shape[0]
        m = alpha * n
        # whole draws plus a fraction; the tolerance keeps 0.07 * 100 = 7.000000000000001 at 7
        k = min(n, max(1, int(np.ceil(m - 1e-9 * max(1.0, m)))))
        worst = jax.lax.top_k(costs, k)[0]
        frac = min(max(m - (k - 1), 0.0), 1.0)  # the k-th worst draw's weight, in (0, 1]
        weights = np.ones(k)
        weights[-1] = frac
        # normalised here, in float64: a tiny alpha's frac (1e-40) is 0 in float32, and the
        # quotient taken there was 0/0
        return jnp.sum(worst * jnp.asarray(weights / weights.sum(), costs.dtype))
    if kind == "smoothmax":
        t = temperature * jnp.mean(costs) + 1e-12
        return t * (jax.nn.logsumexp(costs / t) - jnp.log(costs.shape[0]))
    raise JaxquadError(f"unknown aggregate {kind!r}; choose one of {', '.join(AGGREGATES)}")


# The `Metrics` fields each weight of `CostWeights` multiplies.  The failure term is the flag
# (no derivative) plus its smooth part, `failure_proximity`, which is 0 unless a run nears the
# failure criteria, and then pushes the gains away from them.
_TERMS = {"position": ("mse_m2",), "attitude": ("attitude_error_mean",), "effort": ("effort",),
          "chattering": ("chattering_index",), "saturation": ("saturation_excess",),
          "failure": ("failed", "failure_proximity")}


def _weighted_terms(w: CostWeights) -> list[tuple[float, str]]:
    """(weight, metric name) of each term of nonzero weight."""
    return [(getattr(w, k), m) for k, ms in _TERMS.items() if getattr(w, k) != 0 for m in ms]


def cost_metrics(w: CostWeights) -> tuple[str, ...]:
    """The metrics the objective with weights `w` is made of: its terms of nonzero weight."""
    return tuple(m for _, m in _weighted_terms(w))


def per_draw_cost(m, w: CostWeights):
    """The scalar cost of one run's `Metrics` (terms of zero weight left out, so a metric that
    was not measured, NaN, never enters)."""
    cost = jnp.zeros_like(m.mse_m2)
    for weight, name in _weighted_terms(w):
        cost = cost + weight * getattr(m, name).astype(m.mse_m2.dtype)
    return cost


# Vehicles per vmapped block of a forward-mode gradient's rollouts (`value_and_grad_forward`).
# Every value there carries one tangent per gain, so a block's working set is (1 + gains)
# times a rollout's, and at 4 gains the rollouts' blocks of 256 (`rollout.BATCH_CHUNK`) leave
# the cache; reverse mode keeps the rollouts' blocks.
FORWARD_CHUNK = 128


def make_objective(cfg: ro.RolloutConfig, space: GainSpace, params, weights: CostWeights,
                   kind: str = "mean", alpha: float = 0.25, measure: str = "all",
                   chunk: int | None = None, study: Any = None):
    """theta, draws -> (objective, per-draw metrics); pure, so jit / grad it.

    cfg: the rollout's static `RolloutConfig`; space: the `GainSpace` theta lives in (theta
    (n,) -> gains); params: `VehicleParams` of every draw; weights: `CostWeights`.
    kind, alpha: how the per-draw costs aggregate (`aggregate`: "mean", "cvar" at level alpha,
    or "smoothmax").  draws: disturbance draws with a leading axis (`rollout.sample_draws`).
    measure: "all" (every metric), or "cost": the rollouts compute only the objective's terms
    (`cost_metrics`; the other metrics come out NaN) -- the same objective, whose gradient
    carries no tangents for the unused metrics (`metrics.accumulate`).  The tuner
    differentiates the "cost" form.
    chunk: vehicles per vmapped block (`rollout.rollout_batch`; None: its default); the same
    objective to float rounding.  `FORWARD_CHUNK` for a forward-mode gradient.
    study: a Monte Carlo `Study` whose world the draws sample: `draws` are then its
    `montecarlo.FlightInputs` (perturbed vehicles, initial offsets, sensing draws, leading
    axis draws) and cfg its `montecarlo.flight_rollout_config`: the perturbed plant flown on
    the study's sensing chain by a controller designed for the nominal vehicle; `params` is
    then unused.  None: `draws` are disturbance draws, `params` flown by all."""
    if measure not in ("all", "cost"):
        raise JaxquadError(f"measure must be 'all' or 'cost', got {measure!r}")
    names = cost_metrics(weights) if measure == "cost" else None
    if study is not None:
        from jaxquad.studies import montecarlo as mc

    def objective(theta, draws):
        gains = space.to_gains(theta)
        if study is None:
            m = ro.rollout_batch(cfg, gains, params, draws, chunk=chunk, metrics=names).metrics
        else:
            g, p, axes, x0 = mc.flight_args(study, gains, draws)
            m = ro.rollout_batch(cfg, g, p, draws.draw, axes, x0, chunk=chunk,
                                 metrics=names).metrics
        return aggregate(per_draw_cost(m, weights), kind, alpha), m

    return objective


def value_and_grad_forward(f):
    """(theta -> scalar) -> (theta -> (value, gradient)) by forward mode: one tangent per
    component of theta, all pushed through the rollout together (`vmap` of `jvp`) with the
    primal computed once -- `jax.jacfwd` plus a separate evaluation for the value costs one more
    rollout.  theta is a 1-D array (the tuner's unconstrained gains)."""

    def vg(theta, *args):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        values, derivs = jax.vmap(lambda t: jax.jvp(lambda x: f(x, *args), (theta,), (t,)))(basis)
        return values[0], derivs

    return vg
