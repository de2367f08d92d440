"""`jaxquad bench`: closed-loop throughput, compile time, gradient cost and memory, baselines.

The sections (`SECTIONS`), each with its JSON key(s):

- `closed_loop` (`"closed_loop"`): physics steps per second and compile time at each batch
  size and integrator.
- `numpy` (`"numpy"`): the same closed loop written in plain NumPy for one vehicle, as a user
  would by hand (`benchmarks/numpy_loop.py` of a checkout).
- `crazyflow` (`"crazyflow"`): crazyflow's batched `Sim` with its state controller and Euler
  integrator at the same batch sizes and step rate, when the optional extra `compare` is
  installed.
- `gradient` (`"gradient"`, `"tuner_gradient"`): one gradient of the tuner's objective against
  one rollout of the same batch, in each gradient mode.
- `memory` (`"gradient_memory"`): peak memory of one reverse-mode gradient, without and with
  checkpointing, from XLA's memory analysis.

Every figure is measured after a warm-up call, as the median of `repeats` runs, on whatever
JAX devices the process sees (the JSON records them).  The closed loop is the benchmark's
standard: the AR.Drone 2.0 ("ardrone2", or the vehicle `run` is given) and the super-twisting
controller ("st", its default gains for that vehicle: `controllers.vehicle_gains`) flying the
circle in the persistent wind, 1 kHz physics, 200 Hz control, metrics only (no log), float32.
The vehicle is jaxquad's only (`VEHICLE_SECTIONS`): the NumPy baseline flies its own AR.Drone
2.0 and crazyflow its own Crazyflie.

`run` measures the sections one after the other and, given a file, rewrites it (atomically)
after every measurement: a run stopped at any moment leaves a valid JSON file with what it had
measured, and its `"sections"` say which sections were measured, which were not and why.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import importlib.util
import math
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable

from jaxquad.errors import JaxquadError

__all__ = ["SECTIONS", "VEHICLE_SECTIONS", "NOT_INSTALLED", "Sizes", "FULL", "QUICK", "sizes",
           "run", "summary", "closed_loop", "gradient_cost", "gradient_memory",
           "crazyflow_installed", "add_bench_parser"]

SECTIONS = ("closed_loop", "numpy", "crazyflow", "gradient", "memory")
# the sections that fly the chosen vehicle; the baselines fly their own fixed models
VEHICLE_SECTIONS = ("closed_loop", "gradient", "memory")
# the JSON keys that hold each section's results
SECTION_KEYS = {"closed_loop": ("closed_loop",), "numpy": ("numpy",),
                "crazyflow": ("crazyflow",), "gradient": ("gradient", "tuner_gradient"),
                "memory": ("gradient_memory",)}
NOT_INSTALLED = "not installed: pip install jaxquad[compare]"
NUMPY_NOT_FOUND = ("not found: benchmarks/numpy_loop.py is part of a checkout of the "
                   "repository, not of the installed package")
SKIPPED = "skipped: --skip"

# Control steps per checkpointed chunk of the "reverse_chunked" gradient
# (`CheckpointAdjoint(steps=False, chunk=CHUNK_STEPS)`, the tuner's `tune.remat_chunk`).
CHUNK_STEPS = 12
MODES = ("forward", "reverse", "reverse_chunked")
# Checkpointing forms of the memory section: name -> (CheckpointAdjoint chunk, steps), with
# `chunk` None for the section's chunk size.
MEMORY_FORMS = {"none": (0, False), "chunk": (None, False), "steps": (0, True)}


@dataclasses.dataclass(frozen=True)
class Sizes:
    """What every section measures.

    Attributes:
      batches: closed-loop and crazyflow batch sizes (vehicles).
      integrators: closed-loop integrators ("euler", "rk4").
      duration: simulated seconds of each closed-loop, crazyflow and NumPy measurement.
      repeats: timed runs per figure (the gradient's rounds: at most 5; the tuner batch's:
        4 more, its calls being short).
      grad_batch: draws of the gradient measurement (JSON "gradient").
      tuner_batch: draws of the same measurement at the tuner's batch (JSON "tuner_gradient";
        measured once when it equals `grad_batch`).
      grad_duration: simulated seconds of the gradient measurements.
      grad_modes: gradient modes measured (some of `MODES`).
      memory_horizons: simulated seconds of the memory measurements.
      memory_batch: draws of the memory measurements.
      memory_forms: checkpointing forms measured (some of `MEMORY_FORMS`).
      memory_chunk: control steps per checkpointed chunk of the memory section's "chunk" form.
    """

    batches: tuple[int, ...] = (1, 64, 1024, 4096, 16384)
    integrators: tuple[str, ...] = ("euler", "rk4")
    duration: float = 2.0
    repeats: int = 5
    grad_batch: int = 256
    tuner_batch: int = 32
    grad_duration: float = 30.0
    grad_modes: tuple[str, ...] = MODES
    memory_horizons: tuple[float, ...] = (10.0, 30.0, 60.0)
    memory_batch: int = 64
    memory_forms: tuple[str, ...] = tuple(MEMORY_FORMS)
    memory_chunk: int = 100


FULL = Sizes()
# `--quick`: the general sizes (`sizes`) that reach every section; one gradient mode, the
# tuner's for its default 4 gains (reverse mode, every step checkpointed), and two memory
# forms, none and every step (the latter the same program as that gradient): each mode and
# form is a program of its own to compile, and compiling is most of a small run's time.
# (Chunks show their square-root growth only over several long horizons.)
QUICK = {"batches": (1, 32), "integrators": ("euler",), "duration": 1.0, "repeats": 3,
         "grad_modes": ("reverse",), "memory_forms": ("none", "steps")}


def sizes(quick: bool = False, batches=None, integrators=None, duration=None, repeats=None,
          grad_batch=None, tuner_batch=None, grad_duration=None, grad_modes=None,
          memory_horizons=None, memory_batch=None, memory_forms=None) -> Sizes:
    """The sizes of every section from the ones given (None: not given), as `jaxquad bench`
    reads its flags.

    The general sizes reach every section whose own size is not given: `batches` are the
    closed-loop and crazyflow batches, and their largest is the gradient's and the memory's
    batch (the tuner's batch is capped at it); `duration` is the gradient's duration and the
    one memory horizon; `repeats` reaches every timed figure.  `quick` gives the general sizes,
    gradient modes and memory forms of `QUICK` where they are not given; what is not given at
    all is `FULL`'s.
    """
    q = QUICK if quick else {}

    def given(value, key):
        return value if value is not None else q.get(key)

    batches = given(batches, "batches")
    duration = given(duration, "duration")
    largest = max(batches) if batches else None
    return Sizes(
        batches=tuple(batches or FULL.batches),
        integrators=tuple(given(integrators, "integrators") or FULL.integrators),
        duration=FULL.duration if duration is None else float(duration),
        repeats=given(repeats, "repeats") or FULL.repeats,
        grad_batch=(grad_batch if grad_batch is not None
                    else largest if largest is not None else FULL.grad_batch),
        tuner_batch=(tuner_batch if tuner_batch is not None
                     else min(FULL.tuner_batch, largest) if largest is not None
                     else FULL.tuner_batch),
        grad_duration=float(grad_duration if grad_duration is not None
                            else duration if duration is not None else FULL.grad_duration),
        grad_modes=tuple(given(grad_modes, "grad_modes") or FULL.grad_modes),
        memory_horizons=tuple(float(h) for h in (
            memory_horizons or ((duration,) if duration is not None
                                else FULL.memory_horizons))),
        memory_batch=(memory_batch if memory_batch is not None
                      else largest if largest is not None else FULL.memory_batch),
        memory_forms=tuple(given(memory_forms, "memory_forms") or FULL.memory_forms))


# --- timing -------------------------------------------------------------------------------------

def _timed(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time of fn() (blocking on its result) over `repeats` calls after a warm-up."""
    import jax

    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)


# Calls per program and round that `_timed_rounds` times (after one untimed call).
BLOCK = 3


def _timed_rounds(fns: dict[str, Callable[[], Any]], repeats: int,
                  block: int = BLOCK) -> dict[str, list[float]]:
    """Wall times of each fn() (blocking on its result) over `repeats` rounds after a warm-up:
    in each round every fn in turn runs once untimed, then `block` times; its time for the
    round is the median of those.

    Rounds keep the programs' timed calls seconds apart, so that a ratio of two compares calls
    made under the same load (on a shared host a program's time can drift by 2x between
    minutes).  The untimed call keeps each program's timed calls clear of the program before
    it: a reverse-mode gradient ends by freeing its large stack of carries (glibc unmaps it),
    which slows the call after it.
    """
    import jax

    for fn in fns.values():
        jax.block_until_ready(fn())
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            jax.block_until_ready(fn())
            calls = []
            for _ in range(block):
                t = time.perf_counter()
                jax.block_until_ready(fn())
                calls.append(time.perf_counter() - t)
            times[k].append(statistics.median(calls))
    return times


# --- the measurements ---------------------------------------------------------------------------

def _setup(duration: float, integrator: str, batch: int, *, chunk: int = 0,
           steps: bool = False, seed: int = 0, params=None):
    """The benchmark's closed loop: (rollout config, ST gains, vehicle, disturbance draws).

    Args:
      duration: simulated seconds.  integrator: "euler" | "rk4".  batch: draws.
      chunk, steps: the reverse mode's `CheckpointAdjoint`.  seed: the draws' key.
      params: the `VehicleParams` flown (None: the AR.Drone 2.0 preset); returned as arrays
        of the default float dtype.  The gains are the ST's defaults for it (`vehicle_gains`
        of the vehicle as given: `default_gains()` for the AR.Drone 2.0's ideal motors).
    """
    import jax

    from jaxquad.control import controllers as ctl
    from jaxquad.simulation import rollout as ro
    from jaxquad.simulation import scenarios as scn

    sc = scn.get("circle", wind="persistent", duration=duration)
    con = ctl.make("st")
    cfg = ro.RolloutConfig(sc, con, None, 1e-3, 5e-3, integrator, log=False,
                           adjoint=ro.CheckpointAdjoint(steps=steps, chunk=chunk))
    if params is None:
        params = ro.default_params()
    # the gains from the vehicle as given (a preset's float64), as `jaxquad simulate` does
    gains = ctl.vehicle_gains(con, params, control_dt=cfg.control_dt)
    params = params.astype(jax.numpy.zeros(()).dtype)
    draws = ro.sample_draws(sc.disturbance, jax.random.key(seed), batch)
    return cfg, gains, params, draws


def _forward_fn(cfg):
    import jax

    from jaxquad.simulation import rollout as ro

    return jax.jit(lambda g, p, d: ro.rollout_batch(cfg, g, p, d).metrics.rmse_m)


def _closed_loop_row(batch: int, integrator: str, duration: float, repeats: int,
                     params=None) -> dict:
    """One closed-loop measurement (a row of `closed_loop`) of the vehicle `params`."""
    cfg, gains, params, draws = _setup(duration, integrator, batch, params=params)
    fn = _forward_fn(cfg)
    t = time.perf_counter()
    compiled = fn.lower(gains, params, draws).compile()
    t_compile = time.perf_counter() - t
    t_run = _timed(lambda: compiled(gains, params, draws), repeats)
    steps = batch * round(duration / cfg.dt)
    return {"batch": batch, "integrator": integrator, "steps": steps,
            "steps_per_s": steps / t_run, "seconds": t_run, "simulated_s": duration,
            "compile_s": t_compile}


def closed_loop(batches, integrators=("euler", "rk4"), duration: float = 2.0,
                repeats: int = 5, progress=None, record=None, params=None) -> list[dict]:
    """Closed-loop physics steps per second at each batch size and integrator.

    Args:
      batches: batch sizes (vehicles).  integrators: integrator names.
      duration: simulated seconds per measurement.  repeats: timed runs per figure.
      progress: called with one line per measurement (None: quiet).
      record: called with each row as soon as it is measured (None: nothing).
      params: the `VehicleParams` flown (None: the AR.Drone 2.0).

    Returns:
      One row per (integrator, batch): `steps` (batch x physics steps), `steps_per_s`,
      `seconds` (the median run), `simulated_s`, `compile_s` (trace, lowering and XLA).
    """
    rows = []
    for integ in integrators:
        for b in batches:
            row = _closed_loop_row(b, integ, duration, repeats, params)
            rows.append(row)
            if record:
                record(row)
            if progress:
                progress(f"closed loop {integ:5s} batch {b:6d}: "
                         f"{row['steps_per_s'] / 1e6:8.3f} M steps/s "
                         f"(compile {row['compile_s']:.1f} s)")
    return rows


def _memory(compiled) -> dict:
    """Peak memory of a compiled program from XLA's memory analysis (arguments + outputs +
    temporaries; nothing is run), in MB."""
    ma = compiled.memory_analysis()
    return {"peak_mb": (ma.temp_size_in_bytes + ma.argument_size_in_bytes
                        + ma.output_size_in_bytes) / 2 ** 20,
            "temp_mb": ma.temp_size_in_bytes / 2 ** 20}


def _gradient_of(objective, forward: bool):
    """theta, draws -> (value, gradient) of the objective's first output, as the tuner
    computes it: forward mode (one tangent per gain) or reverse mode."""
    import jax

    from tuning.objective import value_and_grad_forward

    f = lambda th, d: objective(th, d)[0]  # noqa: E731
    return value_and_grad_forward(f) if forward else jax.value_and_grad(f)


def gradient_cost(batch: int = 256, duration: float = 30.0, integrator: str = "euler",
                  modes=MODES, chunk: int = 0, steps: bool = True,
                  repeats: int = 3, progress=None, analyses: dict | None = None,
                  params=None) -> dict:
    """One gradient of the tuner's objective (4 ST gains) against one forward rollout.

    Modes: "forward" (one tangent per gain, as the tuner's forward mode), "reverse"
    (`CheckpointAdjoint(steps, chunk)`: by default as the tuner's defaults, every control
    step, no chunks) and "reverse_chunked" (`CheckpointAdjoint(steps=False,
    chunk=CHUNK_STEPS)`, the faster reverse mode for large batches).

    Times are medians over `repeats` rounds (`_timed_rounds`: each round times the rollout and
    every gradient in turn, `BLOCK` calls each); a `{mode}_ratio` is the median of its
    per-round ratios to the rollout.  Each mode's compile time is split into JAX's trace
    (`{mode}_trace_s`) and XLA's passes (`{mode}_xla_s`); its `{mode}_peak_mb` is XLA's
    memory analysis of the compiled gradient.

    Args:
      analyses: where given, each reverse mode's memory analysis is stored in it under
        (batch, duration, integrator, chunk, steps), for `gradient_memory` to reuse (with
        the same vehicle).
      params: the `VehicleParams` flown (None: the AR.Drone 2.0).
    """
    unknown = set(modes) - set(MODES)
    if unknown:
        raise ValueError(f"unknown gradient modes {sorted(unknown)}; use some of {MODES}")
    import jax

    from jaxquad.simulation import rollout as ro
    from tuning.objective import FORWARD_CHUNK, CostWeights, GainSpace, make_objective

    cfg, gains, params, draws = _setup(duration, integrator, batch, params=params)
    space = GainSpace.build(gains, ("k_n", "k_a", "H_n", "H_a"))
    # the tuner's programs: rollouts that compute the objective's terms only; reverse mode
    # checkpointed (as the tuner runs it), forward mode without, in its narrower blocks
    obj = make_objective(cfg, space, params, CostWeights(), measure="cost")
    obj_fwd = make_objective(cfg, space, params, CostWeights(), measure="cost",
                             chunk=FORWARD_CHUNK)
    checkpointing = {"reverse": ro.CheckpointAdjoint(steps=steps, chunk=chunk),
                     "reverse_chunked": ro.CheckpointAdjoint(steps=False, chunk=CHUNK_STEPS)}
    obj_rev = {m: make_objective(cfg.replace(adjoint=a), space, params, CostWeights(),
                                 measure="cost")
               for m, a in checkpointing.items() if m in modes}
    theta = space.to_theta(gains)
    fwd = jax.jit(lambda th, d: obj(th, d)[0])
    t = time.perf_counter()
    compiled = {"rollout": fwd.lower(theta, draws).compile()}
    out = {"batch": batch, "duration_s": duration, "integrator": integrator,
           "modes": list(modes), "rounds": repeats, "calls_per_round": BLOCK,
           "chunk_steps": CHUNK_STEPS if "reverse_chunked" in modes else None,
           "rollout_compile_s": time.perf_counter() - t}
    for mode in modes:
        f = _gradient_of(obj_fwd if mode == "forward" else obj_rev[mode], mode == "forward")
        # the compile time split: JAX's trace (Python), its lowering, then XLA's passes and LLVM
        # (on a JAX without `.trace` the tracing is counted in the lowering)
        t = time.perf_counter()
        jitted = jax.jit(f)
        traced = jitted.trace(theta, draws) if hasattr(jitted, "trace") else None
        t_trace = time.perf_counter()
        lowered = traced.lower() if traced is not None else jitted.lower(theta, draws)
        t_lower = time.perf_counter()
        compiled[mode] = lowered.compile()
        out[f"{mode}_compile_s"] = time.perf_counter() - t
        out[f"{mode}_trace_s"] = t_trace - t
        out[f"{mode}_xla_s"] = time.perf_counter() - t_lower
        mem = _memory(compiled[mode])
        out[f"{mode}_peak_mb"] = mem["peak_mb"]
        if analyses is not None and mode in checkpointing:
            a = checkpointing[mode]
            analyses[(batch, duration, integrator, a.chunk, a.steps)] = mem
    # Timed in rounds, the rollout and each gradient in turn (`_timed_rounds`), so that every
    # ratio compares calls made moments apart: on a shared host the same program's time can
    # shift by 2x between minutes.
    times = _timed_rounds({k: (lambda c=c: c(theta, draws)) for k, c in compiled.items()},
                          repeats)
    out["rollout_s"] = statistics.median(times["rollout"])
    if progress:
        progress(f"rollout batch {batch} x {duration:g} s: {out['rollout_s'] * 1e3:.2f} ms")
    for mode in modes:
        out[f"{mode}_s"] = statistics.median(times[mode])
        out[f"{mode}_ratio"] = statistics.median(
            [a / b for a, b in zip(times[mode], times["rollout"])])
        if progress:
            progress(f"{mode} gradient: {out[f'{mode}_s'] * 1e3:.2f} ms = "
                     f"{out[f'{mode}_ratio']:.1f}x a rollout (compile "
                     f"{out[f'{mode}_compile_s']:.1f} s: trace {out[f'{mode}_trace_s']:.1f} s, "
                     f"XLA {out[f'{mode}_xla_s']:.1f} s)")
    return out


# XLA's memory analysis is its buffer assignment, made before LLVM generates code: LLVM's
# optimisation level leaves it unchanged and only makes the compile slower.  The memory
# section runs nothing, so it compiles at level 0.
_ANALYSIS_OPTIONS = {"xla_backend_optimization_level": 0}


def _compile_for_analysis(lowered):
    """`lowered` compiled for its memory analysis only (see `_ANALYSIS_OPTIONS`)."""
    try:
        return lowered.compile(compiler_options=_ANALYSIS_OPTIONS)
    except Exception:  # an XLA that does not take the option: the default compile
        return lowered.compile()


def _usable_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def gradient_memory(horizons=(10.0, 30.0, 60.0), batch: int = 64, chunk: int = 100,
                    integrator: str = "euler", forms=tuple(MEMORY_FORMS), progress=None,
                    record=None, analyses: dict | None = None,
                    params=None) -> list[dict]:
    """Peak memory of one reverse-mode gradient (value and gradient, as the tuner computes it)
    of the tuner's objective: without checkpointing, with checkpointed chunks of `chunk`
    control steps, and with every control step checkpointed.

    Read from XLA's memory analysis of the compiled gradient (arguments + outputs + temporaries;
    nothing is run), in MB.  The programs compile in parallel, one per core (their compile
    times are not measured).

    Args:
      horizons: simulated seconds.  batch: draws.  chunk: control steps per chunk.
      forms: some of `MEMORY_FORMS`, by name.
      progress: called with one line per measurement.  record: called with each row, in
        order.
      analyses: memory analyses already made (`gradient_cost`'s, of the same vehicle), reused
        where a program is the same (key: batch, horizon, integrator, chunk, steps).
      params: the `VehicleParams` flown (None: the AR.Drone 2.0).
    """
    unknown = set(forms) - set(MEMORY_FORMS)
    if unknown:
        raise ValueError(f"unknown memory forms {sorted(unknown)}; use some of "
                         f"{tuple(MEMORY_FORMS)}")
    from concurrent.futures import ThreadPoolExecutor

    import jax

    from tuning.objective import CostWeights, GainSpace, make_objective

    known = {} if analyses is None else analyses
    plan = [(h, form, chunk if c is None else c, steps)
            for h in horizons for form, (c, steps) in MEMORY_FORMS.items() if form in forms]
    rows = []
    # XLA compiles outside the GIL: while the pool compiles one program, this thread traces
    # the next
    with ThreadPoolExecutor(max_workers=_usable_cores()) as pool:
        pending = {}
        for h, _, c, steps in plan:
            key = (batch, h, integrator, c, steps)
            if key in known or key in pending:
                continue
            cfg, gains, vehicle, draws = _setup(h, integrator, batch, chunk=c, steps=steps,
                                                params=params)
            space = GainSpace.build(gains, ("k_n", "k_a", "H_n", "H_a"))
            obj = make_objective(cfg, space, vehicle, CostWeights(), measure="cost")
            lowered = jax.jit(_gradient_of(obj, forward=False)).lower(
                space.to_theta(gains), draws)
            pending[key] = pool.submit(lambda lo=lowered: _memory(_compile_for_analysis(lo)))
        for h, form, c, steps in plan:
            key = (batch, h, integrator, c, steps)
            if key not in known:
                known[key] = pending[key].result()
            mem = known[key]
            row = {"horizon_s": h, "batch": batch, "form": form, "checkpoint_chunk": c,
                   "checkpoint_steps": steps, **mem}
            rows.append(row)
            if record:
                record(row)
            if progress:
                how = {"none": "none", "chunk": f"chunks of {c} steps",
                       "steps": "every step"}[form]
                progress(f"gradient memory {h:g} s x {batch}, checkpoint {how}: "
                         f"{mem['peak_mb']:.1f} MB")
    return rows


def crazyflow_steps(batch: int, duration: float = 2.0, repeats: int = 5) -> dict:
    """crazyflow's Sim (state controller, Euler, 1 kHz) at `batch` worlds (it must be
    installed: `crazyflow_installed`)."""
    import jax
    import numpy as np
    from crazyflow.sim import Sim

    sim = Sim(n_worlds=batch, n_drones=1, control="state", integrator="euler", freq=1000)
    sim.reset()
    cmd = np.zeros((batch, 1, 16), np.float32)
    cmd[..., 2] = 0.5  # hover half a metre up
    cmd[..., 12] = 1.0  # identity quaternion (x, y, z, w)
    sim.state_control(cmd)
    n = round(duration * 1000)

    def go():
        sim.step(n)
        return sim.data

    t = _timed(go, repeats)
    return {"batch": batch, "steps": batch * n, "steps_per_s": batch * n / t, "seconds": t,
            "version": importlib.metadata.version("crazyflow"), "jax": jax.__version__}


def crazyflow_installed() -> bool:
    """Whether the optional baseline crazyflow can be imported."""
    return importlib.util.find_spec("crazyflow") is not None


def _machine() -> dict:
    import jax

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
            "backend": jax.default_backend(),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}  # devices, copy insertion, loop limit


def _numpy_loop():
    """The NumPy baseline, `benchmarks/numpy_loop.py` of the checkout this package runs from
    (it is not part of the package: an independent oracle); None when it is not there."""
    path = Path(__file__).resolve().parents[3] / "benchmarks" / "numpy_loop.py"
    if not path.is_file():
        return None
    spec = importlib.util.spec_from_file_location("jaxquad_numpy_loop", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --- the run, section by section ----------------------------------------------------------------

def _ratios(doc: dict) -> dict:
    """jaxquad's Euler steps/s over each baseline's at the same batch (what has been measured)."""
    rows = doc.get("closed_loop")
    if not isinstance(rows, list):
        return {}
    ours = {(r["batch"], r["integrator"]): r["steps_per_s"] for r in rows}
    ratios = {}
    numpy_res = doc.get("numpy")
    if isinstance(numpy_res, dict) and (1, "euler") in ours:
        ratios["euler_batch1_over_numpy"] = ours[(1, "euler")] / numpy_res["steps_per_s"]
    cf = doc.get("crazyflow")
    for r in cf if isinstance(cf, list) else []:
        if (r["batch"], "euler") in ours:
            ratios[f"euler_batch{r['batch']}_over_crazyflow"] = (
                ours[(r["batch"], "euler")] / r["steps_per_s"])
    return ratios


class _Report:
    """The results of a run as they come, rewritten into `path` (if any) after each change."""

    def __init__(self, doc: dict, path: Path | None):
        self.doc, self.path = doc, path

    def save(self) -> None:
        if self.path is None:
            return
        from jaxquad.io import files as _io

        self.doc["ratios"] = _ratios(self.doc)
        _io.write_json(self.path, self.doc)

    def status(self, section: str, status: str, **extra) -> None:
        self.doc["sections"][section] = {"status": status, **extra}
        self.save()

    def append(self, key: str, row: dict) -> None:
        self.doc.setdefault(key, []).append(row)
        self.save()

    def put(self, key: str, value: Any) -> None:
        self.doc[key] = value
        self.save()


# The sections: each measures at the sizes `s`, puts its results into the report as they come,
# and returns its status ("measured", or why it was not).  Those of `VEHICLE_SECTIONS` fly the
# vehicle `params`.

def _closed_loop_section(s: Sizes, rep: _Report, progress, params) -> str:
    rep.put("closed_loop", [])
    closed_loop(s.batches, s.integrators, s.duration, s.repeats, progress,
                record=lambda row: rep.append("closed_loop", row), params=params)
    return "measured"


def _numpy_section(s: Sizes, rep: _Report, progress) -> str:
    numpy_loop = _numpy_loop()
    if numpy_loop is None:
        rep.put("numpy", NUMPY_NOT_FOUND)
        if progress:
            progress(f"numpy baseline: {NUMPY_NOT_FOUND}")
        return NUMPY_NOT_FOUND
    runs = [numpy_loop.steps_per_second(duration=s.duration) for _ in range(s.repeats)]
    sps = statistics.median(runs)
    rep.put("numpy", {"batch": 1, "steps": round(s.duration / 1e-3), "steps_per_s": sps,
                      "simulated_s": s.duration, "repeats": s.repeats})
    if progress:
        progress(f"numpy baseline (1 vehicle): {sps / 1e3:.1f} k steps/s")
    return "measured"


def _crazyflow_section(s: Sizes, rep: _Report, progress) -> str:
    if not crazyflow_installed():
        rep.put("crazyflow", NOT_INSTALLED)
        if progress:
            progress(f"crazyflow baseline: {NOT_INSTALLED}")
        return NOT_INSTALLED
    rep.put("crazyflow", [])
    for b in s.batches:
        r = crazyflow_steps(b, s.duration, s.repeats)
        rep.append("crazyflow", r)
        if progress:
            progress(f"crazyflow batch {b:6d}: {r['steps_per_s'] / 1e6:8.3f} M steps/s")
    return "measured"


def _gradient_section(s: Sizes, rep: _Report, progress, params, analyses: dict) -> str:
    rounds = max(1, min(s.repeats, 5))
    rep.put("gradient", gradient_cost(s.grad_batch, s.grad_duration, modes=s.grad_modes,
                                      repeats=rounds, progress=progress, analyses=analyses,
                                      params=params))
    if s.tuner_batch == s.grad_batch:
        rep.put("tuner_gradient", f"the same batch as \"gradient\" ({s.grad_batch}): "
                "measured once")
    else:
        # more rounds: each call is short, and the host's noise is not
        rep.put("tuner_gradient", gradient_cost(s.tuner_batch, s.grad_duration,
                                                modes=s.grad_modes, repeats=rounds + 4,
                                                progress=progress, analyses=analyses,
                                                params=params))
    return "measured"


def _memory_section(s: Sizes, rep: _Report, progress, params, analyses: dict) -> str:
    rep.put("gradient_memory", [])
    gradient_memory(s.memory_horizons, s.memory_batch, s.memory_chunk,
                    forms=s.memory_forms, progress=progress,
                    record=lambda row: rep.append("gradient_memory", row), analyses=analyses,
                    params=params)
    return "measured"


def run(s: Sizes = FULL, skip=(), progress=None, out: str | os.PathLike | None = None,
        quick: bool = False, vehicle: Any = None) -> dict:
    """Measure every section of `SECTIONS` not in `skip`, in that order, at the sizes `s`.

    Args:
      s: the sizes (`sizes` reads them from flags).
      skip: sections not to measure.
      progress: called with one line per measurement (None: quiet).
      out: a JSON file, rewritten (atomically) after each measurement, so that a run stopped
        at any moment leaves what it had measured; None: nothing written.
      quick: recorded in the settings (the sizes `s` say what was measured).
      vehicle: what jaxquad's sections (`VEHICLE_SECTIONS`) fly: anything
        `jaxquad.model.vehicles.resolve_vehicle` takes (None: "ardrone2").  The NumPy and
        crazyflow baselines fly their own fixed models.

    Returns:
      The dict the file holds at the end: `machine`, `settings` (what was simulated: the
      vehicle as `vehicle_provenance` records it and `vehicle_sections`, the sections that fly
      it; and the sizes), `sections` (each section's `status`: "pending", "measuring",
      "measured", or why it was not, e.g. `NOT_INSTALLED`; and its wall time `wall_s`),
      `complete`, each
      section's results under its `SECTION_KEYS` (a baseline that is not there: the reason,
      as a string) and `ratios` (jaxquad's Euler steps/s over each baseline's).

    Raises:
      JaxquadError: a bad `vehicle` (one line), before anything is measured or written.
    """
    from jaxquad.model.vehicles import resolve_vehicle, vehicle_provenance

    unknown = set(skip) - set(SECTIONS)
    if unknown:
        raise ValueError(f"unknown sections {sorted(unknown)}; use some of {SECTIONS}")
    params, source = resolve_vehicle(vehicle)
    doc: dict[str, Any] = {
        "machine": _machine(),
        "settings": {"scenario": "circle", "wind": "persistent", "controller": "st",
                     **vehicle_provenance(source, params),
                     "vehicle_sections": list(VEHICLE_SECTIONS),
                     "dt_s": 1e-3, "control_dt_s": 5e-3, "dtype": "float32",
                     "quick": quick, **dataclasses.asdict(s)},
        "complete": False,
        "sections": {name: {"status": SKIPPED if name in skip else "pending"}
                     for name in SECTIONS}}
    for name in skip:
        for key in SECTION_KEYS[name]:
            doc[key] = SKIPPED
    rep = _Report(doc, None if out is None else Path(out))
    rep.save()
    analyses: dict = {}  # memory analyses of the gradient programs, shared by two sections
    measure = {"closed_loop": lambda *a: _closed_loop_section(*a, params),
               "numpy": _numpy_section, "crazyflow": _crazyflow_section,
               "gradient": lambda *a: _gradient_section(*a, params, analyses),
               "memory": lambda *a: _memory_section(*a, params, analyses)}
    for name in SECTIONS:
        if name in skip:
            continue
        rep.status(name, "measuring")
        if progress:  # most of a section's first seconds are XLA compiles
            progress(f"{name}: compiling and measuring ...")
        t = time.perf_counter()
        status = measure[name](s, rep, progress)
        doc["sections"][name] = {"status": status, "wall_s": time.perf_counter() - t}
        rep.save()
    doc["complete"] = True
    doc["ratios"] = _ratios(doc)
    rep.save()
    return doc


def summary(doc: dict) -> str:
    """The results of `run` as a short plain-text table, a line per section (after a line
    naming the vehicle when it is not the default)."""
    from jaxquad.model.vehicles import DEFAULT

    lines = []

    def put(name, text):
        lines.append(f"{name:<15s} {text}")

    vehicle = doc["settings"].get("vehicle", DEFAULT)
    if vehicle != DEFAULT:
        put("vehicle", f"{vehicle} ({', '.join(VEHICLE_SECTIONS)}; the baselines fly their "
            "own)")

    for name in SECTIONS:
        status = doc["sections"][name]["status"]
        if status != "measured":
            for key in SECTION_KEYS[name]:
                put(key, status)
            continue
        if name == "closed_loop":
            put("closed_loop", "; ".join(
                f"{integ}: " + ", ".join(f"batch {r['batch']} {r['steps_per_s'] / 1e6:.2f} M "
                                         "steps/s" for r in doc["closed_loop"]
                                         if r["integrator"] == integ)
                for integ in dict.fromkeys(r["integrator"] for r in doc["closed_loop"])))
        elif name == "numpy":
            ratio = doc.get("ratios", {}).get("euler_batch1_over_numpy")
            put("numpy", f"{doc['numpy']['steps_per_s'] / 1e3:.1f} k steps/s (1 vehicle)" +
                (f"; jaxquad euler batch 1: {ratio:.0f}x" if ratio else ""))
        elif name == "crazyflow":
            put("crazyflow", ", ".join(f"batch {r['batch']} {r['steps_per_s'] / 1e6:.2f} M "
                                       "steps/s" for r in doc["crazyflow"]))
        elif name == "gradient":
            for key in SECTION_KEYS[name]:
                g = doc[key]
                if isinstance(g, str):
                    put(key, g)
                    continue
                put(key, f"{g['batch']} draws x {g['duration_s']:g} s: " + ", ".join(
                    f"{m} {g[f'{m}_ratio']:.1f}x" for m in g["modes"]) + " a rollout")
        elif name == "memory":
            put("gradient_memory", ", ".join(
                f"{r['horizon_s']:g} s x {r['batch']} {r['form']} {r['peak_mb']:.1f} MB"
                for r in doc["gradient_memory"]))
    return "\n".join(lines)


# --- command line -------------------------------------------------------------------------------

def _words(values) -> str:
    return " ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


_EPILOG = f"""\
sections (measured in this order; --skip leaves some out; JSON keys):
  closed_loop  closed-loop physics steps/s and compile time, at each --batch and
               --integrator ("closed_loop")
  numpy        the same closed loop in plain NumPy, one vehicle (benchmarks/numpy_loop.py
               of a checkout) ("numpy")
  crazyflow    crazyflow's batched Sim at each --batch ("crazyflow"); optional, with
               pip install jaxquad[compare]
  gradient     one gradient of the tuner's objective against one rollout, in each
               --grad-modes, at --grad-batch and --tuner-batch draws ("gradient",
               "tuner_gradient")
  memory       peak memory of one reverse-mode gradient (XLA's memory analysis, nothing
               run) in each --memory-forms, at each --memory-horizons, --memory-batch
               draws ("gradient_memory")

sizes: --batch, --duration and --repeats reach every section whose own flag is not given
(the largest --batch is the gradient's and the memory's batch, and caps the tuner's;
--duration is the gradient's duration and the one memory horizon).

--quick is the smallest run that measures every section, as if given
  --batch {_words(QUICK['batches'])} --integrator {_words(QUICK['integrators'])} \
--duration {QUICK['duration']:g} --repeats {QUICK['repeats']} \
--grad-modes {_words(QUICK['grad_modes'])} --memory-forms {_words(QUICK['memory_forms'])}
(flags given with it win).

defaults without --quick and without the general sizes:
  --batch {_words(FULL.batches)}  --integrator {_words(FULL.integrators)}  \
--duration {FULL.duration:g}  --repeats {FULL.repeats}
  --grad-batch {FULL.grad_batch}  --tuner-batch {FULL.tuner_batch}  \
--grad-duration {FULL.grad_duration:g}
  --grad-modes {_words(FULL.grad_modes)}
  --memory-horizons {_words(FULL.memory_horizons)}  --memory-batch {FULL.memory_batch}  \
--memory-forms {_words(FULL.memory_forms)}

--json FILE is rewritten after every measurement: an interrupted run (Ctrl-C: exit 130)
leaves the sections it measured, and "sections" says the state of each.
"""


def add_bench_parser(sub) -> None:
    from jaxquad.model.vehicles import VEHICLE_HELP

    s = sub.add_parser(
        "bench", help="measure closed-loop steps/s, compile time, gradient cost and memory, "
        "against NumPy and crazyflow baselines",
        description="Measure jaxquad's closed loop, its gradients and their memory, against "
        "a NumPy and a crazyflow baseline, section by section.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--quick", action="store_true",
                   help="small sizes for every section (see below)")
    s.add_argument("--batch", type=int, metavar="N", nargs="+", default=None,
                   help=f"batch sizes (default: {_words(FULL.batches)})")
    s.add_argument("--integrator", nargs="+", default=None, choices=["euler", "rk4"],
                   help=f"closed-loop integrators (default: {_words(FULL.integrators)})")
    s.add_argument("--duration", type=float, metavar="S", default=None,
                   help=f"simulated seconds of each measurement (default: {FULL.duration:g} "
                   "for the closed loop and the baselines)")
    s.add_argument("--repeats", type=int, metavar="N", default=None,
                   help=f"timed runs per figure (default: {FULL.repeats})")
    s.add_argument("--grad-batch", type=int, metavar="N", default=None,
                   help=f"draws of the gradient measurement (JSON \"gradient\"; default: the "
                   f"largest --batch, else {FULL.grad_batch})")
    s.add_argument("--tuner-batch", type=int, metavar="N", default=None,
                   help=f"draws of the same measurement at the tuner's batch (JSON "
                   f"\"tuner_gradient\"; default: {FULL.tuner_batch}, the tuner's "
                   "draws.train, or the largest --batch if smaller)")
    s.add_argument("--grad-duration", type=float, metavar="S", default=None,
                   help=f"simulated seconds of the gradient measurements (default: "
                   f"--duration, else {FULL.grad_duration:g})")
    s.add_argument("--grad-modes", nargs="+", default=None, choices=list(MODES),
                   help=f"gradient modes (default: {_words(FULL.grad_modes)})")
    s.add_argument("--memory-horizons", type=float, metavar="S", nargs="+", default=None,
                   help=f"simulated seconds of the memory measurements (default: --duration, "
                   f"else {_words(FULL.memory_horizons)})")
    s.add_argument("--memory-batch", type=int, metavar="N", default=None,
                   help=f"draws of the memory measurements (default: the largest --batch, "
                   f"else {FULL.memory_batch})")
    s.add_argument("--memory-forms", nargs="+", default=None, choices=list(MEMORY_FORMS),
                   help="checkpointing forms of the memory measurements: none, chunks of "
                   f"{FULL.memory_chunk} control steps, every step (default: "
                   f"{_words(FULL.memory_forms)})")
    s.add_argument("--vehicle", default="ardrone2", metavar="NAME|FILE.toml",
                   help=f"{VEHICLE_HELP}, flown by jaxquad's measurements only "
                   f"({', '.join(VEHICLE_SECTIONS)}): the numpy baseline flies its own "
                   "AR.Drone 2.0 and crazyflow its own Crazyflie (default: ardrone2)")
    s.add_argument("--skip", nargs="+", default=[], choices=SECTIONS,
                   help="sections not to measure")
    s.add_argument("--json", metavar="FILE", default=None,
                   help="write the results here, atomically, after every measurement "
                   "(an existing file is refused without --force)")
    s.add_argument("--force", action="store_true", help="replace an existing --json file")
    s.add_argument("--quiet", action="store_true", help="no line per measurement (the "
                   "summary table still prints)")
    s.set_defaults(func=cmd_bench)


def _check_limits(args) -> None:
    """Refuse a number outside its range, naming the flag (before anything is measured)."""
    from jaxquad.io.schema import MIN_DURATION_S

    # (lowest, highest): counts from 1, horizons from one control step (a shorter one
    # simulates nothing and would report 0 steps/s)
    limits = {"batch": (1, 2 ** 20), "memory_horizons": (MIN_DURATION_S, 3600.0),
              "duration": (MIN_DURATION_S, 3600.0), "grad_duration": (MIN_DURATION_S, 3600.0),
              "repeats": (1, 1000), "grad_batch": (1, 2 ** 20), "tuner_batch": (1, 2 ** 20),
              "memory_batch": (1, 2 ** 20)}
    for name, (lo, hi) in limits.items():
        vals = getattr(args, name)
        if vals is None:
            continue
        for v in (vals if isinstance(vals, list) else [vals]):
            if not (math.isfinite(v) and lo <= v <= hi):
                lo_s, hi_s = (f"{x:g}" if isinstance(x, float) else str(x) for x in (lo, hi))
                raise JaxquadError(f"--{name.replace('_', '-')} must be in [{lo_s}, {hi_s}] "
                                   f"(got {v})")


def cmd_bench(args) -> int:
    """Measure the sections the flags ask for (see the module docstring), printing a line per
    measurement and a summary table; with --json, the file as `run` writes it."""
    from jaxquad.io import files as _io
    from jaxquad.io.interrupt import finished, set_hint

    _check_limits(args)
    if args.json is not None:
        target = Path(args.json)
        if str(args.json).strip() == "" or target.is_dir() or not target.parent.is_dir():
            raise JaxquadError(f"--json {args.json!r}: not a file in an existing folder")
        _io.check_out_dir(target.parent, "--json's folder")  # writable, before the run
        if target.exists() and not args.force:
            raise JaxquadError(f"--json {args.json} holds an earlier run's results; pass "
                               "--force to replace them, or choose another file")
    chosen = sizes(args.quick, args.batch, args.integrator, args.duration, args.repeats,
                   args.grad_batch, args.tuner_batch, args.grad_duration, args.grad_modes,
                   args.memory_horizons, args.memory_batch, args.memory_forms)
    if args.json is not None:  # the interrupt line says where the measured sections are
        set_hint(lambda: f"the sections measured are in {args.json}")
    res = run(chosen, tuple(args.skip),
              progress=None if args.quiet else (lambda msg: print(msg, flush=True)),
              out=args.json, quick=args.quick, vehicle=args.vehicle)
    finished()  # every section is written: Ctrl-C from here stops nothing
    print()
    print(summary(res))
    if args.json:
        print(f"-> {args.json}")
    return 0
