"""The optax tuning loop: gradients through the closed loop, validation, early stopping,
atomic checkpoints and exact resume.

    result = run(tuning.config.load("tune.toml"), out="DIR")   # DIR/gains.json, ...

The draws sample the Monte Carlo study's uncertainty (`jaxquad.studies.montecarlo`: wind,
vehicle-parameter errors, sensing noise and latency, initial offsets), one study per scenario;
with [verify] the run ends with such a study of the initial and the tuned gains on held-out draws.

Determinism: training draw i is the study's draw i of the base key `fold_in(key(seed), 0)`,
validation's of `fold_in(key(seed), 1)`, verification's of the seed `verify_seed(seed)`; the loop is a fixed sequence of jitted calls, so the same config and seed
give the same gains (for a device count), and a run interrupted at any moment (killed, Ctrl-C)
and resumed from its last checkpoint ends with the bytes of an uninterrupted run.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import sys
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxquad.io import files as _io
from jaxquad.io.cache import BoundedCache
from jaxquad.io.provenance import environment
from jaxquad.control import controllers as ctl
from jaxquad.simulation import rollout as ro
from jaxquad.simulation import scenarios as scn
from jaxquad.simulation.devices import compile_parallel
from jaxquad.studies import montecarlo as mc
from jaxquad.errors import JaxquadError

from .objective import (FORWARD_CHUNK, CostWeights, GainSpace, split_entry,
                        make_objective, value_and_grad_forward)

from .config import (AUTO_FORWARD_MAX, AUTO_REVERSE_MAX_BYTES, GRADIENTS, SCHEDULES,
                     TuneConfig, optimizer)

__all__ = ["OUTPUTS", "OUTPUT_FOLDERS", "PRIMARY_GAINS", "SCHEDULES", "GRADIENTS", "Tuner",
           "cached_tuner", "run", "report_figure", "reverse_mode_bytes", "verify", "verify_study",
           "verify_figure", "verify_seed"]

PRIMARY_GAINS = {
    "st": ("k_n", "H_n", "k_a", "H_a"),
    "pd": ("kp_n", "kd_n", "kp_a", "kd_a"),
    "smc": ("k_n", "K_n", "k_a", "K_a"),
    "lee": ("k_x", "k_v", "k_R", "k_Omega"),
}




# Bytes a reverse-mode gradient stores per training draw and simulated second: 121 MB per 64
# draws x 60 s with every control step checkpointed, 1,127 MB with none; chunks
# (remat_chunk > 0) store ~10 MB whatever the horizon.
REVERSE_BYTES_PER_DRAW_S = {"steps": 121e6 / (64 * 60), "none": 1127e6 / (64 * 60)}


def reverse_mode_bytes(train: int, duration: float, remat_chunk: int, remat_steps: bool
                       ) -> float:
    """About how many bytes a reverse-mode gradient stores for its backward pass.

    Args:
      train: training draws.
      duration: simulated s.
      remat_chunk, remat_steps: the tune.* checkpointing keys.

    Returns:
      Bytes (0 with remat_chunk > 0: the store then grows as the square root of the horizon).
    """
    if remat_chunk > 0:
        return 0.0  # grows as the square root of the horizon: ~10 MB at 64 draws x 60 s
    rate = REVERSE_BYTES_PER_DRAW_S["steps" if remat_steps else "none"]
    return train * duration * rate


def _gain_space(cfg: TuneConfig, controller: ctl.Controller) -> tuple[GainSpace, Any]:
    """The tuned gain entries and their start.

    Args:
      cfg: the config (tune.gains, tune.bounds, tune.start_scale).
      controller: the controller whose default gains are the base.

    Returns:
      (the `GainSpace` of the entries, "k_n" or "k_n.x" for one axis; the start theta (n,)).

    Raises:
      JaxquadError: an unknown gain or bound, or a start outside its default bounds; one line
        naming the key.
    """
    top, t = cfg[""], cfg["tune"]
    names = tuple(t["gains"] or PRIMARY_GAINS[top["controller"]])
    defaults = ctl.vehicle_gains(controller, cfg.vehicle())  # the defaults for the vehicle
    bounds = {k: tuple(v) for k, v in (t["bounds"] or {}).items()}
    try:
        fields = {split_entry(n)[0] for n in names}
        space = GainSpace.build(defaults, names, bounds)
    except JaxquadError as e:
        raise JaxquadError(f"config key tune.gains: {top['controller']}: {e}") from None
    for k in bounds:
        if k not in names and k not in fields:
            raise JaxquadError(f"config key tune.bounds.{k}: {k} is not a tuned gain")
    start = space.entry_values(defaults) * t["start_scale"]
    lo = np.exp(np.asarray(space.log_lo, np.float64))
    hi = np.exp(np.asarray(space.log_hi, np.float64))
    for n, v, a, b in zip(space.names, start, lo, hi):
        # the default bounds (g0 / 20 .. g0 * 20) hold any start_scale in [1/20, 20]; past them
        # the start would be clipped silently.  A gain with tune.bounds starts at the nearest
        # bound (README), so that bounds away from the default can be tuned
        user = n in bounds or split_entry(n)[0] in bounds
        if not user and not a * (1 - 1e-6) <= v <= b * (1 + 1e-6):
            raise JaxquadError(f"config key tune.start_scale: the start {n} = {v:.6g} is "
                               f"outside its default bounds [{a:.6g}, {b:.6g}] (a "
                               f"start_scale in [0.05, 20], or set "
                               f"tune.bounds.{split_entry(n)[0]})")
    return space, space.theta_of(start)


def gradient_mode(cfg: TuneConfig, n_gains: int, duration: float) -> str:
    """tune.gradient resolved to "forward" or "reverse".

    "auto" is forward mode for up to `AUTO_FORWARD_MAX` tuned gains (one tangent per gain: the
    faster mode there, and the faster to compile), and where reverse mode would store more than
    `AUTO_REVERSE_MAX_BYTES` (with the default checkpointing: past ~4,096 training draws x 15 s,
    1,024 x 60 s); reverse mode (one backward pass for any number of gains) otherwise.

    Args:
      cfg: the config (tune.gradient, draws.train, tune.remat_*).
      n_gains: the number of tuned entries.
      duration: simulated s per rollout.
    """
    t = cfg["tune"]
    if t["gradient"] != "auto":
        return t["gradient"]
    big = reverse_mode_bytes(cfg["draws"]["train"], duration, t["remat_chunk"],
                             t["remat_steps"]) > AUTO_REVERSE_MAX_BYTES
    return "forward" if n_gains <= AUTO_FORWARD_MAX or big else "reverse"


# The base keys of the tuner's draws, each folded into key(draws.seed): training draw i of a
# scenario is the study's draw i of the base key fold_in(key(seed), TRAIN_KEY) (the same i for
# every scenario: common random numbers), validation's of VALIDATION_KEY; the verification
# study's seed is made from VERIFY_KEY (`verify_seed`).
TRAIN_KEY, VALIDATION_KEY, VERIFY_KEY = 0, 1, 2


def _base_key_data(seed: int, which: int) -> np.ndarray:
    """(2,) uint32: the key data of fold_in(key(seed), which)."""
    return np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.key(seed), which)))


def verify_seed(seed: int) -> int:
    """The seed of the verification studies of a run with draws.seed `seed`: the 63 low bits of
    fold_in(key(seed), VERIFY_KEY)'s data, so that its draws (fold_in(key(verify_seed), i), as
    `jaxquad montecarlo` draws them) are another key's than training's and validation's."""
    hi, lo = (int(x) for x in _base_key_data(seed, VERIFY_KEY))
    return ((hi << 32) | lo) & (2 ** 63 - 1)


class Flight(NamedTuple):
    """One scenario of the objective: its config entry, Monte Carlo study (the world its draws
    sample), scenario, rollout config, and training and validation inputs."""

    entry: dict
    study: Any
    scenario: Any
    rollout_cfg: Any
    train: Any  # montecarlo.FlightInputs, leading axis draws.train
    val: Any    # the same, draws.validation


class Tuner:
    """Everything a tuning run needs, built from a validated `TuneConfig`: the scenarios, the
    controller, the gain space and start, the draws, and the jitted programs.

    The draws of each scenario are those of its Monte Carlo study (`TuneConfig.study`: the
    config's [uncertainty], [sensing] and [initial] tables): each flight flies its perturbed
    vehicle from its offset start, and the controller, designed for the nominal vehicle, reads
    the study's sensing chain (`montecarlo.flight_rollout_config`).  The objective is the
    sum over the scenarios of weight x the aggregate of their draws' costs.

    Attributes used by `run`:
      flights: the `Flight` of each scenario, in the config's order.
      scenario, rollout_cfg: the first scenario's (`Flight.scenario`, `Flight.rollout_cfg`).
      space, theta0: the tuned entries (`GainSpace`) and the start theta (n,).
      gradient: "forward" or "reverse" (tune.gradient resolved, `gradient_mode`).
      train_draws, val_draws: tuples of each scenario's `montecarlo.FlightInputs`.
      tx: the optax transformation (clipping, the optimizer, non-finite updates skipped).
      cost_and_grad: jitted (theta, train_draws) -> (training cost, d cost / d theta).
      apply_update: jitted (theta, optimizer state, gradient) -> (theta, optimizer state).
      evaluate_objective: jitted (theta, draws) -> (cost, (each scenario's per-draw metrics)).
      precompiled: whether `precompile` has compiled the programs above.

    Raises:
      JaxquadError: a config the loop cannot run (unknown scenario, wind, gain or optimizer);
        one line naming the key.
    """

    def __init__(self, cfg: TuneConfig):
        top, d, o, t, c = cfg[""], cfg["draws"], cfg["optimizer"], cfg["tune"], cfg["cost"]
        self.cfg = cfg
        self.controller = ctl.make(top["controller"])
        self.space, self.theta0 = _gain_space(cfg, self.controller)
        entries = cfg.scenarios()
        # reverse mode stores every scenario's carries: their horizons add up
        self.gradient = gradient_mode(cfg, self.theta0.shape[0],
                                      sum(e["duration"] for e in entries))
        self.initial_gains = self.space.to_gains(self.theta0)
        self.params = cfg.vehicle().astype(jnp.zeros(()).dtype)
        # checkpointing only pays in reverse mode (forward mode stores nothing)
        reverse = self.gradient == "reverse"
        flights = []
        for e in entries:
            study = cfg.study(e, seed=d["seed"])
            sc = scn.get(e["name"], wind=e["wind"], duration=e["duration"])
            rcfg = mc.flight_rollout_config(study, top["controller"], log=False,
                                            integrator=top["integrator"])
            # the derivative's window in control steps (tune.truncate_s; 0: the whole flight)
            window = min(t["truncate_s"] / rcfg.control_dt, rcfg.n_control)
            window = max(1, round(window)) if 0 < window < rcfg.n_control else 0
            rcfg = rcfg.replace(adjoint=ro.CheckpointAdjoint(
                steps=t["remat_steps"] and reverse, chunk=t["remat_chunk"] if reverse else 0,
                truncate=window))
            train, val = _inputs(study, top["controller"], d["seed"],
                                 ((TRAIN_KEY, d["train"]), (VALIDATION_KEY, d["validation"])))
            flights.append(Flight(e, study, sc, rcfg, train, val))
        self.flights = tuple(flights)
        self.scenario, self.rollout_cfg = flights[0].scenario, flights[0].rollout_cfg
        self.train_draws = tuple(f.train for f in flights)
        self.val_draws = tuple(f.val for f in flights)
        self.weights = tuple(e["weight"] for e in entries)
        weights = CostWeights(**{k: c[k] for k in ("position", "attitude", "effort",
                                                   "chattering", "saturation", "failure")})
        # the gradient's rollouts compute the objective's terms only (the same value; every
        # other metric carried through the loop would cost its tangents too), and in forward
        # mode run in narrower blocks (every value carries its tangents: `FORWARD_CHUNK`)
        self.grad_chunk = FORWARD_CHUNK if self.gradient == "forward" else None
        full = [make_objective(f.rollout_cfg, self.space, self.params, weights, c["aggregate"],
                               c["alpha"], study=f.study) for f in flights]
        part = [make_objective(f.rollout_cfg, self.space, self.params, weights, c["aggregate"],
                               c["alpha"], measure="cost", chunk=self.grad_chunk,
                               study=f.study) for f in flights]
        ws = self.weights

        def total(objectives):
            def f(theta, draws):
                outs = [obj(theta, dr) for obj, dr in zip(objectives, draws)]
                return sum(w * o[0] for w, o in zip(ws, outs)), tuple(o[1] for o in outs)
            return f

        self.objective = total(full)
        cost = total(part)
        steps = top["iterations"]
        self.tx = optax.apply_if_finite(optax.chain(
            optax.clip_by_global_norm(o["clip_norm"]),
            optimizer(o["name"], SCHEDULES[o["schedule"]](o["learning_rate"], steps),
                      d["seed"])),
            max_consecutive_errors=10 ** 9)
        if self.gradient == "reverse":
            self.cost_and_grad = jax.jit(jax.value_and_grad(lambda th, dr: cost(th, dr)[0]))
        else:  # forward mode: one tangent per tuned gain (cheaper memory, fine for few gains)
            self.cost_and_grad = jax.jit(value_and_grad_forward(lambda th, dr: cost(th, dr)[0]))
        self.evaluate_objective = jax.jit(self.objective)

        @jax.jit
        def apply(theta, opt_state, grad):
            updates, opt_state = self.tx.update(grad, opt_state, theta)
            return optax.apply_updates(theta, updates), opt_state

        self.apply_update = apply
        self.precompiled = False  # `precompile` has run

    def evaluate(self, theta, draws) -> tuple[float, dict[str, Any]]:
        """Objective and RMSE summary: per scenario the mean RMSE of the draws that did not
        fail and the failures counted ("scenarios": {name: {rmse_m, failures}}), and over the
        scenarios their weighted mean RMSE and the failures summed."""
        cost, ms = self.evaluate_objective(theta, draws)
        per = {}
        for f, m in zip(self.flights, ms):
            rmse = np.asarray(m.rmse_m)
            failed = np.asarray(m.failed)
            ok = ~failed
            per[f.entry["name"]] = {"rmse_m": float(rmse[ok].mean()) if ok.any()
                                    else float("nan"), "failures": int(failed.sum())}
        w = np.asarray(self.weights)
        rm = np.asarray([v["rmse_m"] for v in per.values()])
        out = {"rmse_m": float(np.sum(w * rm) / np.sum(w)),
               "failures": sum(v["failures"] for v in per.values())}
        if len(per) > 1:
            out["scenarios"] = per
        return float(cost), out


def _inputs(study, controller: str, seed: int, sets: tuple[tuple[int, int], ...]) -> list:
    """The `montecarlo.FlightInputs` of each draw set of `study`: for a set (which, n), draws
    0..n-1 of the base key fold_in(key(seed), which) (`TRAIN_KEY`, `VALIDATION_KEY`), the
    study's sampler with that key in place of key(study seed).  All sets come from one
    compiled program."""
    nums = mc.traced_numbers(study)
    keys = np.concatenate([np.tile(_base_key_data(seed, w), (n, 1)) for w, n in sets])
    idx = np.concatenate([np.arange(n, dtype=np.int32) for _, n in sets])
    every = jax.jit(jax.vmap(lambda k, i: mc.flight_inputs(study, controller, i,
                                                           dict(nums, seed=k))))(keys, idx)
    out, start = [], 0
    for _, n in sets:
        out.append(jax.tree_util.tree_map(lambda x, a=start, b=start + n: x[a:b], every))
        start += n
    return out


# The files a run writes into its --out folder.
OUTPUTS = ("gains.json", "history.csv", "report.png", "checkpoint.npz", "checkpoint.json")
# Its subfolders: verify/ (with [verify]: a study per scenario, verify/SCENARIO/, and rmse.png)
OUTPUT_FOLDERS = ("verify",)


def _checkpoint_paths(out: Path) -> tuple[Path, Path]:
    """(checkpoint.npz, checkpoint.json) in `out`."""
    return out / "checkpoint.npz", out / "checkpoint.json"


def _is_key(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jax.dtypes.prng_key)


def _leaf_array(x) -> np.ndarray:
    """An optimizer-state leaf as a NumPy array (a PRNG key, e.g. noisy_sgd's: its key data)."""
    return np.asarray(jax.random.key_data(x) if _is_key(x) else x)


def _leaf_like(a: np.ndarray, template):
    """A saved leaf back in the template leaf's type (inverse of `_leaf_array`)."""
    if _is_key(template):
        return jax.random.wrap_key_data(jnp.asarray(a, jax.random.key_data(template).dtype),
                                        impl=jax.random.key_impl(template))
    return jnp.asarray(a, dtype=jnp.asarray(template).dtype)


def _save_checkpoint(out: Path, it: int, theta, opt_state, state: dict) -> None:
    """Checkpoint iteration `it`: theta, the optimizer state's leaves and the JSON `state`
    (config, history, best) in checkpoint.npz, atomically; a copy of `state` in
    checkpoint.json."""
    leaves = jax.tree_util.tree_leaves(opt_state)
    npz, js = _checkpoint_paths(out)
    state = dict(state, iteration=it, n_opt_leaves=len(leaves))
    text = json.dumps(_io.to_jsonable(state), allow_nan=False)
    # One atomic file holds the whole checkpoint (arrays and the JSON state together): with two
    # files, a kill between the two renames would leave the npz one iteration ahead of the JSON,
    # and a resume would repeat an optimizer step.  checkpoint.json is a readable copy, written
    # after; resume reads the npz only.
    _io.write_npz(npz, theta=np.asarray(theta), state_json=np.asarray(text),
                  **{f"opt_{i}": _leaf_array(x) for i, x in enumerate(leaves)})
    _io.write_json(js, state)


def _load_checkpoint(out: Path, tuner: Tuner):
    """(state, theta, optimizer state) of out/checkpoint.npz, None if there is none; a damaged
    one is a one-line `JaxquadError`."""
    npz, js = _checkpoint_paths(out)
    if not npz.exists():
        return None
    try:
        data = np.load(npz)
        state = json.loads(str(data["state_json"]) if "state_json" in data.files
                           else js.read_text())
        template = tuner.tx.init(tuner.theta0)
        treedef = jax.tree_util.tree_structure(template)
        tleaves = jax.tree_util.tree_leaves(template)
        if state["n_opt_leaves"] != len(tleaves):
            raise ValueError("optimizer state does not match the config")
        leaves = [_leaf_like(data[f"opt_{i}"], x) for i, x in enumerate(tleaves)]
        theta = jnp.asarray(data["theta"])
        _check_checkpoint(state, theta, leaves, tleaves, tuner)
        return (state, theta, jax.tree_util.tree_unflatten(treedef, leaves))
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
        raise JaxquadError(f"cannot resume from {npz}: {e}".splitlines()[0])


def _check_checkpoint(state: Any, theta, leaves, template, tuner: Tuner) -> None:
    """A checkpoint's content has the shapes and types a resume uses (ValueError if not): a
    damaged or hand-edited file that still parses must not fail later with a traceback."""
    def number(x, nullable=False):
        return (x is None and nullable) or (isinstance(x, (int, float))
                                            and not isinstance(x, bool))

    if not isinstance(state, dict):
        raise ValueError("its state is not a JSON object")
    it, history, best = state.get("iteration"), state.get("history"), state.get("best")
    if not (isinstance(it, int) and not isinstance(it, bool) and it >= 0):
        raise ValueError(f"iteration must be a count (got {it!r})")
    if not (isinstance(history, list) and len(history) == it
            and all(isinstance(r, dict) for r in history)):
        raise ValueError(f"history must hold one row per iteration ({it})")
    if not (isinstance(best, dict) and number(best.get("val_cost"), nullable=True)
            and isinstance(best.get("theta"), list)
            and len(best["theta"]) == tuner.theta0.shape[0]
            and all(number(x) for x in best["theta"]) and number(best.get("stale"))):
        raise ValueError("best must hold val_cost, theta (one per tuned gain) and stale")
    if theta.shape != tuner.theta0.shape:
        raise ValueError(f"theta has shape {theta.shape}, the config tunes "
                         f"{tuner.theta0.shape[0]} gains")
    for i, (a, b) in enumerate(zip(leaves, template)):
        if a.shape != jnp.shape(b):
            raise ValueError(f"optimizer state opt_{i} has shape {a.shape}, expected "
                             f"{jnp.shape(b)}")


_TUNERS: BoundedCache[Tuner] = BoundedCache(4)  # each holds compiled programs and its draws


def cached_tuner(cfg: TuneConfig) -> Tuner:
    """The `Tuner` of an equal config built earlier in this process, else a new one.

    A second run (a resume, a notebook cell run again) then reuses its jitted programs instead
    of tracing and compiling them again; a Tuner holds no state of a run.
    """
    key = json.dumps([cfg.as_dict(), bool(jax.config.jax_enable_x64), len(jax.devices())],
                     sort_keys=True, default=str)
    return _TUNERS.get_or_make(key, lambda: Tuner(cfg))




def _on_host(tree):
    """`tree` with every numeric array a fresh host-placed (uncommitted) copy of the same
    values (other leaves, such as an optimizer's PRNG key, as they are)."""
    def copy(x):
        dt = getattr(x, "dtype", None)
        if dt is None or not (jnp.issubdtype(dt, jnp.number) or jnp.issubdtype(dt, jnp.bool_)):
            return x
        return jnp.asarray(np.asarray(x))

    return jax.tree_util.tree_map(copy, tree)


def _first_difference(old: Any, new: Any, where: str = "") -> str | None:
    """Where two JSON-like configs first differ, as 'KEY (OLD in the checkpoint, NEW now)';
    None if they are equal."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new), key=str):
            sub = f"{where}.{k}" if where else str(k)
            if k not in old or k not in new:
                side = "the checkpoint" if k in old else "the config"
                return f"{sub} (only in {side})"
            d = _first_difference(old[k], new[k], sub)
            if d is not None:
                return d
        return None
    if old != new:
        return f"{where or 'the top level'} ({old!r} in the checkpoint, {new!r} now)"
    return None


def _resumed(cfg: TuneConfig, out: Path, tuner: Tuner):
    """(iteration, history, best, theta, optimizer state) of the checkpoint in `out`, or None
    without one; a checkpoint of another config is refused in one line."""
    ck = _load_checkpoint(out, tuner)
    if ck is None:
        return None
    state, theta, opt_state = ck
    differs = _first_difference(state.get("config"), cfg.as_dict())
    if differs is not None:
        raise JaxquadError(f"cannot resume: the config differs from the checkpoint's at "
                           f"{differs}; resume with the config the run started with, or "
                           "start afresh with --force")
    if state.get("devices", len(jax.devices())) != len(jax.devices()):
        # the batch is split over the devices: another count rounds differently
        print(f"jaxquad: resuming on {len(jax.devices())} devices from a checkpoint "
              f"written on {state['devices']}: the continuation is not bit-identical "
              "to an uninterrupted run", file=sys.stderr)
    history, best = state["history"], state["best"]
    # JSON stores non-finite floats as null
    best["val_cost"] = math.inf if best["val_cost"] is None else best["val_cost"]
    for row in history:
        for k, v in row.items():
            if v is None:
                row[k] = float("nan")
    return state["iteration"], history, best, theta, opt_state


def _iterate(tuner: Tuner, it: int, theta, opt_state, best: dict):
    """Optimizer step `it` (from 1) from `theta`, and the validation it is due.

    Returns (history row, theta, optimizer state, best, stopped early); `best` is the best
    validated iterate so far {val_cost, theta, stale}, with "stopped" once patience runs out.
    """
    t, n_iter = tuner.cfg["tune"], tuner.cfg[""]["iterations"]
    cost, grad = tuner.cost_and_grad(theta, tuner.train_draws)
    gnorm = float(jnp.linalg.norm(grad))
    # Back to host-placed arrays: apply's outputs carry the gradient's placement (replicated
    # over the devices' mesh), and a jitted program is compiled again for an argument placed
    # otherwise (on 2 devices the gradient and the objective would each compile twice).
    theta, opt_state = _on_host(tuner.apply_update(theta, opt_state, grad))
    row = {"iteration": it, "train_cost": float(cost), "validation_cost": float("nan"),
           "grad_norm": gnorm,
           "skipped": int(opt_state.total_notfinite)}
    stopped_early = False
    if it % t["validate_every"] == 0 or it == n_iter:
        vcost, _ = tuner.evaluate(theta, tuner.val_draws)
        row["validation_cost"] = vcost
        if vcost < best["val_cost"]:
            best = {"val_cost": vcost, "theta": [float(x) for x in theta], "stale": 0}
        else:
            best["stale"] += 1
            if best["stale"] >= t["patience"]:
                stopped_early = True
                best["stopped"] = True
    row.update(tuner.space.values(tuner.space.to_gains(theta)))
    return row, theta, opt_state, best, stopped_early


def _result(tuner: Tuner, initial: tuple[float, dict], best: dict, history: list[dict],
            it: int, stopped_early: bool) -> tuple[dict[str, Any], Any]:
    """(the gains.json content, the tuned gains) of a run that ended at iteration `it`: the
    best validated iterate `best`, evaluated again, against the initial gains' validation
    (cost, summary) `initial`."""
    cfg = tuner.cfg
    top = cfg[""]
    init_cost, init_val = initial
    best_theta = jnp.asarray(best["theta"], dtype=tuner.theta0.dtype)
    tuned_gains = tuner.space.to_gains(best_theta)
    tuned_cost, tuned_val = tuner.evaluate(best_theta, tuner.val_draws)
    names = [f.entry["name"] for f in tuner.flights]
    validation = {"initial_rmse_m": init_val["rmse_m"], "tuned_rmse_m": tuned_val["rmse_m"],
                  "initial_cost": init_cost, "tuned_cost": tuned_cost,
                  "initial_failures": init_val["failures"],
                  "tuned_failures": tuned_val["failures"],
                  "draws": cfg["draws"]["validation"]}
    if len(names) > 1:  # each scenario's, the RMSE above their weighted mean
        validation["scenarios"] = {
            n: {"initial_rmse_m": init_val["scenarios"][n]["rmse_m"],
                "tuned_rmse_m": tuned_val["scenarios"][n]["rmse_m"],
                "initial_failures": init_val["scenarios"][n]["failures"],
                "tuned_failures": tuned_val["scenarios"][n]["failures"]} for n in names}
    result = {
        "controller": top["controller"],
        "scenario": ", ".join(names),
        "scenarios": [dict(f.entry) for f in tuner.flights],
        "initial": tuner.space.gain_values(tuner.initial_gains),
        "tuned": tuner.space.gain_values(tuned_gains),
        "validation": validation,
        "iterations_run": it, "stopped_early": stopped_early,
        "skipped_updates": int(history[-1]["skipped"]) if history else 0,
        "gradient": tuner.gradient,  # the mode tune.gradient resolved to
        "seeds": {"seed": cfg["draws"]["seed"],
                  "train_key": f"draw i: the study's draw i of fold_in(key(seed), {TRAIN_KEY})",
                  "validation_key": "draw i: the study's draw i of fold_in(key(seed), "
                                    f"{VALIDATION_KEY})",
                  "verify_seed": verify_seed(cfg["draws"]["seed"])},
        "config": cfg.as_dict(),
        # results are bit-reproducible for a seed and a device count (the draws are split
        # over the devices; another count rounds differently in float32)
        "devices": len(jax.devices()),
        "environment": environment(),
    }
    return result, tuned_gains


def run(cfg: TuneConfig, out: str | Path | None = None, resume: bool = False,
        progress: bool = True) -> dict[str, Any]:
    """Tune the gains, validate them, and (with `out`) write the run's files.

    Args:
      cfg: a validated config (`tuning.config.load` / `from_dict`).
      out: folder for gains.json, history.csv, report.png and the checkpoint (checkpoint.npz,
        checkpoint.json, written every tune.checkpoint_every iterations); None: nothing
        written.
      resume: continue from the checkpoint in `out` (if any); the result is then the bytes of
        an uninterrupted run's.
      progress: show a progress bar.

    Returns:
      The gains.json content: the initial and tuned gains, their validation RMSE and cost, the
      iterations run, the seeds and the config.
    """
    from jaxquad.io.progress import compiling

    with compiling("the tuner's programs", quiet=not progress):
        tuner = cached_tuner(cfg)
        precompile(tuner)
        top, t = cfg[""], cfg["tune"]
        out = Path(out) if out is not None else None
        theta, opt_state = tuner.theta0, tuner.tx.init(tuner.theta0)
        history: list[dict[str, Any]] = []
        init_cost, init_val = tuner.evaluate(tuner.theta0, tuner.val_draws)
    # The starting gains compete too: if no iterate beats them on the validation draws, they
    # are what the run returns (early stopping keeps the best gains seen, the first included).
    best = {"val_cost": init_cost if math.isfinite(init_cost) else math.inf,
            "theta": [float(x) for x in tuner.theta0], "stale": 0}
    start = 0
    if out is not None:  # temporaries of a killed run's unfinished writes
        _io.remove_stale_temporaries(out)
    if resume and out is not None:
        ck = _resumed(cfg, out, tuner)
        if ck is not None:
            start, history, best, theta, opt_state = ck
    n_iter = top["iterations"]
    bar = None
    stopped_early = bool(best.get("stopped", False))
    it = start
    while it < n_iter and not stopped_early:
        it += 1
        # the first iteration compiles the gradient: say so, then start the bar, so that the
        # bar counts iterations, not the compile
        with compiling("the tuner's gradient", quiet=not progress or it > start + 1):
            row, theta, opt_state, best, stopped_early = _iterate(tuner, it, theta,
                                                                  opt_state, best)
        history.append(row)
        if progress and bar is None:
            from jaxquad.io.progress import progress_bar as tqdm

            bar = tqdm(total=n_iter, initial=it - 1, desc="tune", unit="it",
                       dynamic_ncols=True)
        if bar is not None:
            bar.set_postfix(train=f"{row['train_cost']:.3g}",
                            val=f"{best['val_cost']:.3g}")
            bar.update(1)
        if out is not None and (it % t["checkpoint_every"] == 0 or it == n_iter
                                or stopped_early):
            _save_checkpoint(out, it, theta, opt_state,
                             {"config": cfg.as_dict(), "history": history, "best": best,
                              "devices": len(jax.devices())})
    if bar is not None:
        bar.close()
    result, tuned_gains = _result(tuner, (init_cost, init_val), best, history, it,
                                  stopped_early)
    if cfg["verify"]["draws"] > 0:
        result["verify"] = verify(tuner, result, out, resume=resume, progress=progress)
    if out is not None:
        _write_outputs(out, tuner, result, history, tuned_gains)
    return result


def precompile(tuner: Tuner) -> None:
    """Compile a run's programs at once, in parallel threads (`devices.compile_parallel`): the
    gradient, the objective and, with [verify], each scenario's verification study.  The
    study's programs take the gains as an argument, so the initial gains stand in for the
    tuned ones.  `run` calls it; the later calls then find their programs compiled.  Once per
    Tuner (`cached_tuner` keeps one per config)."""
    if tuner.precompiled:
        return
    tuner.precompiled = True
    jobs = {"gradient": tuner.cost_and_grad.lower(tuner.theta0, tuner.train_draws),
            "objective": tuner.evaluate_objective.lower(tuner.theta0, tuner.val_draws)}
    if tuner.cfg["verify"]["draws"] > 0:
        g = tuner.space.gain_values(tuner.initial_gains)
        for f in tuner.flights:
            jobs.update(mc.lower_study(verify_study(tuner, f, {"initial": g, "tuned": g})))
    compiled = compile_parallel(jobs)
    mc.add_compiled({k: v for k, v in compiled.items() if k not in ("gradient", "objective")})


def verify_study(tuner: Tuner, flight: Flight, result: dict[str, Any]):
    """The verification study of one scenario: draws verify.draws of its uncertainty from the
    seed `verify_seed(draws.seed)` (held out: another key than training's and validation's),
    flown by the initial and the tuned gains (labels "initial" and "tuned")."""
    cfg = tuner.cfg
    study = cfg.study(flight.entry, seed=verify_seed(cfg["draws"]["seed"]),
                      draws=cfg["verify"]["draws"])
    name = cfg[""]["controller"]
    return dataclasses.replace(study, controllers=(
        mc.ControllerSpec(name, "initial", None, dict(result["initial"])),
        mc.ControllerSpec(name, "tuned", None, dict(result["tuned"]))))


def verify(tuner: Tuner, result: dict[str, Any], out: Path | None, resume: bool = False,
           progress: bool = False) -> dict[str, Any]:
    """Fly the initial and the tuned gains of `result` (the gains.json content) on each
    scenario's verification study (`verify_study`, `montecarlo.run_study`).

    With `out`, each study's outputs go to out/verify/SCENARIO/ (summary.json, draws.npz and
    the study's figures) and the RMSE distributions of every scenario to out/verify/rmse.png.

    Returns:
      gains.json's "verify": {draws, seed, scenarios: {name: {initial, tuned: {mean_rmse_m,
      p95_rmse_m, success_rate}}}} (the RMSE over the draws that did not fail).
    """
    import shutil

    root = None if out is None else out / "verify"
    if root is not None and root.exists() and not resume:
        shutil.rmtree(root)  # an earlier run's (--force): its scenarios may be others
    per, samples = {}, {}
    for f in tuner.flights:
        name = f.entry["name"]
        where = None if root is None else root / name
        summary = mc.run_study(verify_study(tuner, f, result), where, progress=progress,
                               resume=resume)
        per[name] = {lab: {"mean_rmse_m": c["rmse_m"]["mean"], "p95_rmse_m": c["rmse_m"]["p95"],
                           "success_rate": c["success_rate"]}
                     for lab, c in summary["controllers"].items()}
        if where is not None:
            with np.load(where / "draws.npz") as z:
                samples[name] = {lab: (z[f"{lab}/rmse_m"], z[f"{lab}/failed"].astype(bool))
                                 for lab in ("initial", "tuned")}
    if root is not None:
        import matplotlib.pyplot as plt

        fig = verify_figure(samples, tuner.cfg["verify"]["draws"])
        _io.save_figure(fig, root / "rmse.png")
        plt.close(fig)
    return {"draws": tuner.cfg["verify"]["draws"],
            "seed": verify_seed(tuner.cfg["draws"]["seed"]), "scenarios": per}


def verify_figure(samples: dict[str, dict[str, tuple]], draws: int):
    """out/verify/rmse.png: per scenario, the empirical CDF of the initial and the tuned
    gains' RMSE over the verification draws (a failed draw counts in the denominator, so a
    curve with failures stays below 1).

    Args:
      samples: {scenario: {"initial" | "tuned": (RMSE (draws,) m, failed (draws,) bool)}}.
      draws: the draws per scenario.
    """
    import matplotlib.pyplot as plt

    from jaxquad.io.plots import style

    style()
    n = max(1, len(samples))
    fig, axes = plt.subplots(1, n, figsize=(4.3 * n, 3.6), squeeze=False)
    for ax, (name, by) in zip(axes[0], samples.items()):
        for lab, c in (("initial", "C1"), ("tuned", "C0")):
            rmse, failed = by[lab]
            x = np.sort(rmse[~failed]) * 100
            if x.size:
                p95 = np.percentile(x, 95)
                ax.step(x, np.arange(1, x.size + 1) / draws, c, where="post",
                        label=f"{lab}: p95 {p95:.3g} cm, {x.size}/{draws} ok")
        ax.set_xlabel("position RMSE (cm)")
        ax.set_title(name)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("fraction of draws")
    fig.suptitle(f"held-out verification: {draws} draws per scenario")
    fig.tight_layout()
    return fig


def _write_outputs(out: Path, tuner: Tuner, result: dict, history: list[dict], tuned) -> None:
    """history.csv, report.png and gains.json (`result`) in `out`, each atomically."""
    cols = ["iteration", "train_cost", "validation_cost", "grad_norm", "skipped",
            *tuner.space.names]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for row in history:
        w.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v)
                    for k, v in row.items()})
    _io.write_text(out / "history.csv", buf.getvalue())
    import matplotlib.pyplot as plt

    fig = report_figure(tuner, history, tuned, result["validation"]["initial_cost"])
    _io.save_figure(fig, out / "report.png")
    plt.close(fig)  # written, not shown: a notebook would display it again
    _io.write_json(out / "gains.json", result)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _logged_batch(cfg, gains, params, draws, axes, state0):
    """`rollout_batch(...).log` as one compiled program (the report's two flights share it)."""
    return ro.rollout_batch(cfg, gains, params, draws, axes, state0).log


def report_figure(tuner: Tuner, history: list[dict], tuned, initial_cost: float):
    """The report.png figure of a run: training and validation cost per iterate, and the
    first validation draw flown with the initial and the tuned gains (position error over
    time, the path seen from above).

    Args:
      tuner: the run's `Tuner`.
      history: the rows of history.csv (dicts).
      tuned: the tuned gains (the controller's gains type).
      initial_cost: the validation cost of the initial gains.

    Returns:
      The matplotlib figure (the caller saves and closes it).
    """
    import matplotlib.pyplot as plt

    from jaxquad.io.plots import style

    style()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    # x = the iterate, the gains after that many updates: a row's training cost was taken at
    # the gains its step started from (iteration - 1), its validation cost at those it ended on
    it = [r["iteration"] for r in history]
    axes[0].semilogy([i - 1 for i in it], [r["train_cost"] for r in history], label="train")
    vi = [(0, initial_cost)] + [(r["iteration"], r["validation_cost"]) for r in history
                                if not math.isnan(r["validation_cost"])]
    if vi:
        axes[0].semilogy(*zip(*vi), "o-", label="validation")
    axes[0].set_xlabel("iterate (gains after that many updates)")
    axes[0].set_ylabel("cost (m^2)")
    axes[0].legend()
    flight = tuner.flights[0]
    first = jax.tree_util.tree_map(lambda x: x[:1], flight.val)
    cfg = flight.rollout_cfg.replace(log=True)
    for gains, label, c in [(tuner.initial_gains, "initial", "C1"), (tuned, "tuned", "C0")]:
        g, p, axes_, x0 = mc.flight_args(flight.study, gains, first)
        log = jax.tree_util.tree_map(lambda x: x[0],
                                     _logged_batch(cfg, g, p, first.draw, axes_, x0))
        err = np.linalg.norm(np.asarray(log.p) - np.asarray(log.ref.p), axis=1)
        axes[1].plot(np.asarray(log.t), err * 100, c, lw=1, label=label)
        axes[2].plot(np.asarray(log.p)[:, 1], np.asarray(log.p)[:, 0], c, lw=1, label=label)
    r = np.asarray(log.ref.p)
    axes[2].plot(r[:, 1], r[:, 0], "k--", lw=0.8, label="reference")
    axes[1].set_xlabel("time (s)")
    axes[1].set_ylabel("position error (cm)")
    axes[1].legend()
    axes[2].set_xlabel("y east (m)")
    axes[2].set_ylabel("x north (m)")
    axes[2].set_aspect("equal", adjustable="datalim")
    axes[2].legend()
    fig.suptitle(f"{tuner.scenario.name}: tuning on the first validation draw"
                 + (f" (of {len(tuner.flights)} scenarios)" if len(tuner.flights) > 1 else ""))
    fig.tight_layout()
    return fig
