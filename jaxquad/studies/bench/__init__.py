"""`jaxquad bench`: closed-loop throughput, compile time, gradient cost and memory, baselines.

Every figure is measured after a warm-up call, as the median of `--repeats` runs, on whatever
JAX devices the process sees (the JSON records them).  The closed loop is the benchmark's
standard: the super-twisting controller ("st", default gains) flying the circle in the
persistent wind, 1 kHz physics, 200 Hz control, metrics only (no log), float32.

Baselines measured in the same run: `numpy_loop` (the same closed loop written in plain NumPy
for one vehicle, as a user would by hand) and, when the optional extra `compare` is installed,
crazyflow's batched `Sim` with its state controller and Euler integrator at the same batch size
and step rate.
"""

from __future__ import annotations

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

__all__ = ["add_bench_parser", "run", "closed_loop", "gradient_cost", "gradient_memory"]

DEFAULT_BATCHES = (1, 64, 1024, 4096, 16384)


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


def _setup(duration: float, integrator: str, batch: int, *, chunk: int = 0,
           steps: bool = False, seed: int = 0):
    import jax

    from jaxquad.control import controllers as ctl
    from jaxquad.simulation import rollout as ro
    from jaxquad.simulation import scenarios as scn

    sc = scn.get("circle", wind="persistent", duration=duration)
    con = ctl.make("st")
    params = ro.default_params()
    cfg = ro.RolloutConfig(sc, con, None, 1e-3, 5e-3, integrator, log=False,
                           adjoint=ro.CheckpointAdjoint(steps=steps, chunk=chunk))
    draws = ro.sample_draws(sc.disturbance, jax.random.key(seed), batch)
    return cfg, con.default_gains(), params, draws


def _forward_fn(cfg):
    import jax

    from jaxquad.simulation import rollout as ro

    return jax.jit(lambda g, p, d: ro.rollout_batch(cfg, g, p, d).metrics.rmse_m)


def closed_loop(batches, integrators=("euler", "rk4"), duration: float = 2.0,
                repeats: int = 5, progress=None) -> list[dict]:
    """Closed-loop physics steps per second at each batch size and integrator."""
    rows = []
    for integ in integrators:
        for b in batches:
            cfg, gains, params, draws = _setup(duration, integ, b)
            fn = _forward_fn(cfg)
            t = time.perf_counter()
            compiled = fn.lower(gains, params, draws).compile()
            t_compile = time.perf_counter() - t
            t_run = _timed(lambda: compiled(gains, params, draws), repeats)
            steps = b * round(duration / cfg.dt)
            sps = steps / t_run
            rows.append({"batch": b, "integrator": integ, "steps_per_s": sps,
                         "seconds": t_run, "simulated_s": duration, "compile_s": t_compile})
            if progress:
                progress(f"closed loop {integ:5s} batch {b:6d}: {sps / 1e6:8.3f} M steps/s "
                         f"(compile {t_compile:.1f} s)")
    return rows


# Control steps per checkpointed chunk of the "reverse_chunked" gradient
# (`CheckpointAdjoint(steps=False, chunk=CHUNK_STEPS)`, the tuner's `tune.remat_chunk`).
CHUNK_STEPS = 12
MODES = ("forward", "reverse", "reverse_chunked")


def gradient_cost(batch: int = 256, duration: float = 30.0, integrator: str = "euler",
                  modes=MODES, chunk: int = 0, steps: bool = True,
                  repeats: int = 3, progress=None) -> dict:
    """One gradient of the tuner's objective (4 ST gains) against one forward rollout.

    Modes: "forward" (one tangent per gain, as the tuner's forward mode), "reverse"
    (`CheckpointAdjoint(steps, chunk)`: by default as the tuner's defaults, every control
    step, no chunks) and "reverse_chunked" (`CheckpointAdjoint(steps=False,
    chunk=CHUNK_STEPS)`, the faster reverse mode for large batches).

    Times are medians over `repeats` rounds (`_timed_rounds`: each round times the rollout and
    every gradient in turn, `BLOCK` calls each); a `{mode}_ratio` is the median of its
    per-round ratios to the rollout."""
    unknown = set(modes) - set(MODES)
    if unknown:
        raise ValueError(f"unknown gradient modes {sorted(unknown)}; use some of {MODES}")
    import jax

    from jaxquad.simulation import rollout as ro
    from tuning.objective import (FORWARD_CHUNK, CostWeights, GainSpace, make_objective,
                                  value_and_grad_forward)

    cfg, gains, params, draws = _setup(duration, integrator, batch)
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
           "rounds": repeats, "calls_per_round": BLOCK,
           "chunk_steps": CHUNK_STEPS if "reverse_chunked" in modes else None,
           "rollout_compile_s": time.perf_counter() - t}
    for mode in modes:
        f = (value_and_grad_forward(lambda th, d: obj_fwd(th, d)[0]) if mode == "forward"
             else jax.value_and_grad(lambda th, d, o=obj_rev[mode]: o(th, d)[0]))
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
    # Timed in rounds, the rollout and each gradient in turn (`_timed_rounds`), so that every
    # ratio compares calls made moments apart: on a shared host the same program's time can
    # shift by 2x between minutes.
    times = _timed_rounds({k: (lambda c=c: c(theta, draws)) for k, c in compiled.items()},
                          repeats)
    out["rollout_s"] = statistics.median(times["rollout"])
    if progress:
        progress(f"rollout batch {batch} x {duration:g} s: {out['rollout_s']:.2f} s")
    for mode in modes:
        out[f"{mode}_s"] = statistics.median(times[mode])
        out[f"{mode}_ratio"] = statistics.median(
            [a / b for a, b in zip(times[mode], times["rollout"])])
        if progress:
            progress(f"{mode} gradient: {out[f'{mode}_s']:.2f} s = {out[f'{mode}_ratio']:.1f}x "
                     f"a rollout (compile {out[f'{mode}_compile_s']:.1f} s: trace "
                     f"{out[f'{mode}_trace_s']:.1f} s, XLA {out[f'{mode}_xla_s']:.1f} s)")
    return out


def gradient_memory(horizons=(10.0, 30.0, 60.0), batch: int = 64, chunk: int = 100,
                    integrator: str = "euler", progress=None) -> list[dict]:
    """Peak memory of one reverse-mode gradient of the tuner's objective: without
    checkpointing, with checkpointed chunks of `chunk` control steps, and with every control
    step checkpointed.

    Read from XLA's memory analysis of the compiled gradient (arguments + outputs + temporaries;
    nothing is run), in MB."""
    import jax

    from tuning.objective import CostWeights, GainSpace, make_objective

    rows = []
    for h in horizons:
        for c, steps in ((0, False), (chunk, False), (0, True)):
            cfg, gains, params, draws = _setup(h, integrator, batch, chunk=c, steps=steps)
            space = GainSpace.build(gains, ("k_n", "k_a", "H_n", "H_a"))
            obj = make_objective(cfg, space, params, CostWeights(), measure="cost")
            theta = space.to_theta(gains)
            t = time.perf_counter()
            comp = jax.jit(jax.grad(lambda th, d: obj(th, d)[0])).lower(theta, draws).compile()
            ma = comp.memory_analysis()
            peak = (ma.temp_size_in_bytes + ma.argument_size_in_bytes
                    + ma.output_size_in_bytes) / 2 ** 20
            rows.append({"horizon_s": h, "batch": batch, "checkpoint_chunk": c,
                         "checkpoint_steps": steps,
                         "peak_mb": peak, "temp_mb": ma.temp_size_in_bytes / 2 ** 20,
                         "compile_s": time.perf_counter() - t})
            if progress:
                how = "every step" if steps else f"chunk {c}" if c else "none"
                progress(f"gradient memory {h:g} s x {batch}, checkpoint {how}: {peak:.0f} MB")
    return rows


def crazyflow_steps(batch: int, duration: float = 2.0, repeats: int = 5) -> dict | None:
    """crazyflow's Sim (state controller, Euler, 1 kHz) at `batch` worlds; None if absent."""
    if importlib.util.find_spec("crazyflow") is None:
        return None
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
    return {"batch": batch, "steps_per_s": batch * n / t, "seconds": t,
            "version": importlib.metadata.version("crazyflow"),
            "jax": jax.__version__}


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


def run(batches=DEFAULT_BATCHES, integrators=("euler", "rk4"), duration: float = 2.0,
        repeats: int = 5, grad_batch: int = 256, grad_duration: float = 30.0,
        memory_horizons=(10.0, 30.0, 60.0), memory_batch: int = 64,
        skip=(), progress=None, tuner_batch: int = 32) -> dict:
    """All benchmarks; the dict `--json` writes."""
    res: dict[str, Any] = {"machine": _machine(), "settings": {
        "scenario": "circle", "wind": "persistent", "controller": "st", "dt_s": 1e-3,
        "control_dt_s": 5e-3, "dtype": "float32", "simulated_s": duration,
        "repeats": repeats}}
    if "closed_loop" not in skip:
        res["closed_loop"] = closed_loop(batches, integrators, duration, repeats, progress)
    if "numpy" not in skip:
        numpy_loop = _numpy_loop()
        if numpy_loop is None:
            res["numpy"] = None
            if progress:
                progress("numpy baseline: not found (benchmarks/numpy_loop.py of a checkout)")
        else:
            sps = numpy_loop.steps_per_second(duration=min(duration, 2.0))
            res["numpy"] = {"batch": 1, "steps_per_s": sps}
            if progress:
                progress(f"numpy baseline (1 vehicle): {sps / 1e3:.1f} k steps/s")
    if "crazyflow" not in skip:
        cf = []
        for b in batches:
            r = crazyflow_steps(b, duration, repeats)
            if r is None:
                break
            cf.append(r)
            if progress:
                progress(f"crazyflow batch {b:6d}: {r['steps_per_s'] / 1e6:8.3f} M steps/s")
        res["crazyflow"] = cf or None
    if res.get("closed_loop"):
        ours = {(r["batch"], r["integrator"]): r["steps_per_s"] for r in res["closed_loop"]}
        res["ratios"] = {}
        if res.get("numpy"):
            res["ratios"]["euler_batch1_over_numpy"] = (
                ours.get((1, "euler"), float("nan")) / res["numpy"]["steps_per_s"])
        for r in res.get("crazyflow") or []:
            if (r["batch"], "euler") in ours:
                res["ratios"][f"euler_batch{r['batch']}_over_crazyflow"] = (
                    ours[(r["batch"], "euler")] / r["steps_per_s"])
    if "gradient" not in skip:
        res["gradient"] = gradient_cost(grad_batch, grad_duration, progress=progress,
                                        repeats=max(1, min(repeats, 5)))
        # the same programs at the tuner's batch (its default 32 training draws); more rounds:
        # each call is short, and the host's noise is not
        res["tuner_gradient"] = gradient_cost(tuner_batch, grad_duration, progress=progress,
                                              repeats=max(1, min(repeats, 5)) + 4)
    if "memory" not in skip:
        res["gradient_memory"] = gradient_memory(memory_horizons, memory_batch,
                                                 progress=progress)
    return res


# --- command line -------------------------------------------------------------------------------

_PARTS = ("closed_loop", "numpy", "crazyflow", "gradient", "memory")


def add_bench_parser(sub) -> None:
    s = sub.add_parser("bench", help="measure closed-loop steps/s, compile time, gradient cost "
                       "and memory, against NumPy and crazyflow baselines")
    s.add_argument("--batch", type=int, nargs="+", default=list(DEFAULT_BATCHES),
                   help="batch sizes (default: 1 64 1024 4096 16384)")
    s.add_argument("--integrator", nargs="+", default=["euler", "rk4"],
                   choices=["euler", "rk4"])
    s.add_argument("--duration", type=float, default=2.0,
                   help="simulated seconds per closed-loop measurement")
    s.add_argument("--repeats", type=int, default=5)
    s.add_argument("--grad-batch", type=int, default=256,
                   help="draws of the gradient-cost measurement (default 256; JSON \"gradient\")")
    s.add_argument("--tuner-batch", type=int, default=32,
                   help="draws of the same measurement at the tuner's batch (default 32, the "
                   "tuner's draws.train; JSON \"tuner_gradient\")")
    s.add_argument("--grad-duration", type=float, default=30.0)
    s.add_argument("--memory-horizons", type=float, nargs="+", default=[10.0, 30.0, 60.0])
    s.add_argument("--memory-batch", type=int, default=64)
    s.add_argument("--skip", nargs="+", default=[], choices=_PARTS,
                   help="parts not to run")
    s.add_argument("--json", default=None, help="write the results here (atomically)")
    s.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    from jaxquad.io import files as _io

    from jaxquad.io.schema import MIN_DURATION_S

    # (lowest, highest): counts from 1, horizons from one control step (a shorter one
    # simulates nothing and would report 0 steps/s)
    limits = {"batch": (1, 2 ** 20), "memory_horizons": (MIN_DURATION_S, 3600.0),
              "duration": (MIN_DURATION_S, 3600.0), "grad_duration": (MIN_DURATION_S, 3600.0),
              "repeats": (1, 1000), "grad_batch": (1, 2 ** 20), "tuner_batch": (1, 2 ** 20),
              "memory_batch": (1, 2 ** 20)}
    for name, (lo, hi) in limits.items():
        vals = getattr(args, name)
        for v in (vals if isinstance(vals, list) else [vals]):
            if not (math.isfinite(v) and lo <= v <= hi):
                lo_s, hi_s = (f"{x:g}" if isinstance(x, float) else str(x) for x in (lo, hi))
                raise JaxquadError(f"--{name.replace('_', '-')} must be in [{lo_s}, {hi_s}] "
                                   f"(got {v})")
    if args.json is not None:
        target = Path(args.json)
        if str(args.json).strip() == "" or target.is_dir() or not target.parent.is_dir():
            raise JaxquadError(f"--json {args.json!r}: not a file in an existing folder")
        _io.check_out_dir(target.parent, "--json's folder")  # writable, before the run
    res = run(args.batch, tuple(args.integrator), args.duration, args.repeats, args.grad_batch,
              args.grad_duration, tuple(args.memory_horizons), args.memory_batch,
              tuple(args.skip), progress=lambda msg: print(msg, flush=True),
              tuner_batch=args.tuner_batch)
    if args.json:
        _io.write_json(Path(args.json), res)
        print(f"-> {args.json}")
    return 0
