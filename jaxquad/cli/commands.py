"""The `jaxquad` command line: scenarios, simulate, compare, and the subcommands other modules
register (tune, montecarlo, figures, bench, identify).  The choices it offers (controllers, winds,
integrators) are the registries of `controllers`, `scenarios` and `dynamics`.

A user's mistake (unknown scenario, bad gains file, ...) prints one line `jaxquad: error: ...`
and exits with status 2; outputs are written atomically (temporary files, renamed into place
together once all are written), and a failure to write them (a full disk) prints one line and
exits with status 1, leaving the folder's earlier files as they were.
"""

from __future__ import annotations

import argparse
import gc
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from jaxquad.control.controllers import CONTROLLERS
from jaxquad.model.dynamics import INTEGRATORS
from jaxquad.model.vehicles import VEHICLE_HELP
from jaxquad.errors import JaxquadError
from jaxquad.io.progress import compiling
from jaxquad.io.schema import check_duration
from jaxquad.simulation.scenarios import WINDS

EXIT_USAGE = 2
EXIT_IO = 1                  # the input was fine; writing the outputs failed (disk full, ...)
SEED_MAX = 2 ** 63 - 1       # jax.random.key takes a 64-bit integer
SIMULATE_OUTPUTS = ("log.npz", "flight.png", "metrics.json")
COMPARE_OUTPUTS = ("comparison.json", "comparison.md")
# the wind names (no "constant": its velocity can be given only in Python)
SIMULATE_WINDS = WINDS


class _VersionReport(argparse.Action):
    """--version: `jaxquad.versions.report()` (after the CPU-device setting, so that the
    device list is what a command would use), then exit 0."""

    def __call__(self, parser, namespace, values, option_string=None):
        from jaxquad.simulation.devices import use_cpu_cores
        from jaxquad.versions import report

        use_cpu_cores()
        print(report())
        parser.exit(0)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors, and options spelled in full: a prefix such as `--h` or
    `--f` is refused as unknown, not taken for --help or --force."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # one line, exit 2 (argparse prints usage first otherwise)
        raise JaxquadError(message)


def _read_gains(path: str | None) -> dict | None:
    """The JSON object of a --gains file (None without one)."""
    from jaxquad.io import files as _io

    return None if path is None else _io.read_json_object(path, "gains")


def _seed(value: int | None) -> None:
    """Refuse a --seed outside [0, SEED_MAX]; None (not given) passes."""
    if value is not None and not (0 <= value <= SEED_MAX):
        raise JaxquadError(f"--seed must be an integer in [0, 2**63 - 1] (got {value})")


def cmd_scenarios(args) -> int:
    """Print the scenario presets and the wind names."""
    from jaxquad.simulation import scenarios as scn

    width = max(len(n) for n in scn.SCENARIOS)
    for name, sc in scn.SCENARIOS.items():
        print(f"{name:<{width}}  {sc.duration:5.1f} s  {sc.description}  [{sc.paper}]")
    print(f"\nwinds (simulate --wind): {', '.join(SIMULATE_WINDS)}  (a constant wind needs a "
          "velocity: jaxquad.model.disturbances.ConstantWind(velocity=...) in Python)")
    return 0


def wind_name(disturbance: Any, given: str | None = None) -> str:
    """The name metrics.json records for a flight's disturbance.

    Args:
      disturbance: the scenario's disturbance family (an instance).
      given: the --wind the user gave, if any; it is the name.

    Returns `given`, else the `scenarios.WINDS` name whose family `disturbance` is, else (a
    family with no name, e.g. a sum of families) its class name.
    """
    if given is not None:
        return given
    from jaxquad.model import disturbances as dist
    from jaxquad.simulation import scenarios as scn

    for name in scn.WINDS:
        if type(disturbance) is dist.FAMILIES.get(name):
            return name
    return type(disturbance).__name__


# the metrics that measure tracking: a lost vehicle has none (null in metrics.json)
TRACKING_METRICS = ("rmse_m", "max_abs_error_m", "attitude_error_mean", "effort_N2",
                    "chattering_index", "saturation_fraction", "heading_error_max_deg")


def metrics_dict(m) -> dict[str, Any]:
    """A Metrics tuple as the JSON object `jaxquad simulate` writes.

    A failed run (the vehicle lost: see `jaxquad.simulation.metrics.FAILURE_ERROR_M`) has
    `"failed": true`, its `"fail_time_s"`, and every tracking metric null: no number that
    could read as a score.
    """
    failed = bool(m.failed)
    d = {
        "rmse_m": float(m.rmse_m),
        "max_abs_error_m": [float(x) for x in np.asarray(m.max_abs_error_m)],
        "attitude_error_mean": float(m.attitude_error_mean),
        "effort_N2": float(m.effort),
        "chattering_index": float(m.chattering_index),
        "saturation_fraction": float(m.saturation_fraction),
        "heading_error_max_deg": float(m.heading_error_max_deg),
    }
    if failed:
        d = dict.fromkeys(d)
    # Rounded: the float32 clock's digits past the microsecond are noise.
    d.update(failed=failed, fail_time_s=round(float(m.fail_time), 6) if failed else None)
    return d


def _mm(x: float | None) -> str:
    """A length in m as mm for a summary line ('n/a' for a missing value)."""
    return "n/a" if x is None or not np.isfinite(x) else f"{x * 1e3:.3g} mm"


def flight_line(m: dict[str, Any]) -> str:
    """The one-line summary of a flight's metrics.json object: what flew, then how it went
    (a lost vehicle says so and when, never as a score)."""
    what = (f"{m['scenario']} ({m['controller']}, wind {m['wind']}, {m['duration_s']:g} s, "
            f"{m['integrator']})")
    if m["failed"]:
        return (f"{what}: VEHICLE LOST at {m['fail_time_s']:g} s (position error beyond "
                f"{m['failure_error_m']:g} m, tilt beyond 90 deg or a non-finite state); no "
                "tracking metrics")
    worst = max(m["max_abs_error_m"])
    return (f"{what}: RMSE {_mm(m['rmse_m'])} after {m['transient_s']:g} s, max error "
            f"{_mm(worst)} (largest axis), saturated {m['saturation_fraction'] * 100:.2f} %")


def cmd_simulate(args) -> int:
    """Simulate one flight; write log.npz, flight.png and metrics.json into args.out."""
    import jax

    from jaxquad.control import controllers as ctl
    from jaxquad.io import files as _io
    from jaxquad.io.provenance import environment, gains_record
    from jaxquad.model.vehicles import resolve_vehicle, vehicle_provenance
    from jaxquad.simulation import metrics as _metrics
    from jaxquad.simulation import scenarios as scn
    from jaxquad.simulation import sensing as sen
    from jaxquad.simulation.rollout import simulate

    check_duration(args.duration)
    _seed(args.seed)
    sc = scn.get(args.scenario, wind=args.wind, duration=args.duration)
    con = ctl.make(args.controller)
    vehicle, vehicle_source = resolve_vehicle(args.vehicle)
    params = vehicle.astype(jax.numpy.zeros(()).dtype)
    base = ctl.vehicle_gains(con, vehicle)  # the defaults for this vehicle
    gains = (ctl.gains_from_dict(con, _read_gains(args.gains), base) if args.gains is not None
             else base)
    sensing = sen.get(args.sensing)  # a bad name or file is refused before the run
    # before the run: a bad --out, or one holding another run, must not waste it
    with _io.claim_out_dir(args.out, files=SIMULATE_OUTPUTS, force=args.force) as out:
        key = None if args.seed is None else jax.random.key(args.seed)
        with compiling(f"simulate {sc.name}", quiet=args.quiet):
            res = simulate(sc, con, gains, params, key=key, integrator=args.integrator,
                           sensing=sensing)
            jax.block_until_ready(res)
        m = metrics_dict(res.metrics)
        m.update(scenario=sc.name, controller=args.controller,
                 wind=wind_name(sc.disturbance, args.wind), duration_s=sc.duration,
                 transient_s=sc.transient, seed=args.seed, integrator=args.integrator,
                 failure_error_m=_metrics.FAILURE_ERROR_M, gains=gains_record(gains),
                 gains_source=(str(Path(args.gains).resolve()) if args.gains is not None
                               else "default"),
                 **vehicle_provenance(vehicle_source, vehicle), environment=environment())
        m.update(sensing={"name": args.sensing if args.sensing in sen.PRESETS
                          else str(Path(args.sensing).resolve()),
                          "settings": sensing.as_dict()})
        log = jax.tree_util.tree_map(np.asarray, res.log)
        arrays = {k: v for k, v in log._asdict().items() if k not in ("ref", "seen")}
        arrays.update({f"ref_{k}": v for k, v in log.ref._asdict().items()})
        if log.seen is not None:  # what the controller read, beside the true state
            arrays.update({f"seen_{k}": v for k, v in log.seen._asdict().items()})
        import matplotlib.pyplot as plt

        from jaxquad.io.plots import flight_figure

        title = f"{sc.name}, {m['wind']}, {args.controller}"
        if not m["failed"]:  # a lost vehicle's title says so (flight_figure), with no score
            title += f": RMSE {_mm(m['rmse_m'])} after {sc.transient:g} s"
        fig = flight_figure(log, title, fail_time=m["fail_time_s"])
        try:
            # all three or none: a failed write must not leave new files beside an old run's
            with _io.output_set(out, SIMULATE_OUTPUTS, final=True):
                _io.write_npz(out / "log.npz", **arrays)
                _io.save_figure(fig, out / "flight.png")
                _io.write_json(out / "metrics.json", m)
        finally:
            plt.close(fig)  # written, not shown: a notebook calling main would display it
    print(f"{flight_line(m)} -> {out}")
    return 0


def cmd_compare(args) -> int:
    """Print the paper's controller comparison; with args.out also comparison.json and .md."""
    import contextlib

    from jaxquad.io import files as _io
    from jaxquad.io.provenance import environment
    from jaxquad.model.vehicles import DEFAULT, resolve_vehicle, vehicle_provenance
    from jaxquad.studies.compare import comparison_table, run_comparison

    check_duration(args.duration)
    vehicle, vehicle_source = resolve_vehicle(args.vehicle)
    claim = (_io.claim_out_dir(args.out, files=COMPARE_OUTPUTS, force=args.force)
             if args.out is not None else contextlib.nullcontext())
    with claim as out:
        # the default vehicle is run_comparison's own
        rows = run_comparison(duration=args.duration, integrator=args.integrator,
                              progress=not args.quiet,
                              **({} if vehicle_source == DEFAULT else {"params": vehicle}))
        table = comparison_table(rows)
        print(table)
        if out is not None:
            record = {"rows": rows, "duration_s": args.duration, "integrator": args.integrator,
                      **vehicle_provenance(vehicle_source, vehicle),
                      "environment": environment()}
            with _io.output_set(out, COMPARE_OUTPUTS, final=True):  # both or neither
                _io.write_json(out / "comparison.json", record)
                _io.write_text(out / "comparison.md", table + "\n")
    return 0


_PLUGINS = (("tuning.cli", "add_tune_parser"),
            ("jaxquad.cli.montecarlo", "add_montecarlo_parser"),
            ("jaxquad.studies.figures", "add_figures_parser"),
            ("jaxquad.studies.bench", "add_bench_parser"),
            ("jaxquad.cli.identify", "add_identify_parser"))


def build_parser() -> argparse.ArgumentParser:
    """The `jaxquad` argument parser, with every subcommand (those of other modules too)."""
    p = _Parser(prog="jaxquad", description="Differentiable quadrotor navigation on SE(3): "
                "simulate, compare and tune the paper's super-twisting controllers.")
    p.add_argument("--version", action=_VersionReport, nargs=0,
                   help="print the versions of jaxquad, its dependencies and Python, the XLA "
                   "options and JAX's devices, and exit")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("scenarios", help="list the scenario presets")
    s.set_defaults(func=cmd_scenarios)

    from jaxquad.io import files as _io
    from jaxquad.simulation.scenarios import SCENARIOS

    s = sub.add_parser("simulate", help="simulate one flight; write metrics.json, log.npz, "
                       "flight.png", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("scenario", help=f"a preset: {', '.join(SCENARIOS)} (`jaxquad scenarios` "
                   "describes them)")
    s.add_argument("--controller", default="st", choices=list(CONTROLLERS))
    s.add_argument("--wind", default=None, choices=SIMULATE_WINDS,
                   help="disturbance instead of the preset's (a constant wind needs a velocity: "
                   "jaxquad.model.disturbances.ConstantWind(velocity=...) in Python)")
    s.add_argument("--vehicle", default="ardrone2", metavar="NAME|FILE.toml", help=VEHICLE_HELP)
    s.add_argument("--gains", default=None, help="JSON object of gain values (or gains.json "
                   "from `jaxquad tune`); default: the controller's default gains")
    s.add_argument("--duration", type=float, default=None, help="seconds (default: the "
                   "preset's)")
    s.add_argument("--seed", type=int, default=None, help="random disturbance draw, an "
                   f"integer in [0, {SEED_MAX}] (default: the paper's nominal draw)")
    s.add_argument("--integrator", default="rk4", choices=list(INTEGRATORS))
    s.add_argument("--sensing", default="perfect", metavar="NAME|FILE.toml",
                   help="what the controller reads: a preset (perfect: the true state; mocap: "
                   "the paper's motion capture, IMU and WiFi delay, with a state estimator) or "
                   "a TOML file with a [sensing] table (docs/sensing.md)")
    _io.add_out_arguments(s)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("compare", help="the paper's controller comparison (Figs. 6-8): ST, PD "
                       "(and PD with the classic ZN PD rule), SMC, Lee under no disturbance, "
                       "gusts, persistent wind",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--duration", type=float, default=None, help="seconds per flight (default: "
                   "the presets')")
    s.add_argument("--integrator", default="rk4", choices=list(INTEGRATORS))
    s.add_argument("--vehicle", default="ardrone2", metavar="NAME|FILE.toml", help=VEHICLE_HELP)
    _io.add_out_arguments(s, required=False)
    s.set_defaults(func=cmd_compare)

    # Subcommands that live in their own modules register themselves: each module has an
    # add_<name>_parser(sub).  A module that is absent is skipped; one that fails to import raises.
    import importlib
    import importlib.util

    for module, fn in _PLUGINS:
        if importlib.util.find_spec(module) is not None:
            getattr(importlib.import_module(module), fn)(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run `jaxquad ARGV` (default: sys.argv[1:]); returns the exit status: 0, 2 for a user's
    mistake (one line on stderr), 1 for a failed write, 130 when interrupted."""
    try:
        args = build_parser().parse_args(argv)
        from jaxquad.simulation.devices import use_cpu_cores

        use_cpu_cores()  # before JAX starts: one CPU device per core (see jaxquad.simulation.devices)
        from jaxquad.io.cache import enable_persistent_cache

        enable_persistent_cache()
        # Tracing a program allocates millions of short-lived objects, and at Python's default
        # thresholds (700, 10, 10) the collector runs often enough to slow a trace down.
        # Fewer, larger collections while the command runs; a caller's own thresholds come
        # back after it (`main` called in a notebook or a test leaves its process as it was).
        thresholds = gc.get_threshold()
        gc.set_threshold(100_000, 20, 10)
        try:
            return int(args.func(args) or 0)
        finally:
            gc.set_threshold(*thresholds)
    except JaxquadError as e:
        _print_error(str(e))
        return EXIT_USAGE
    except OSError as e:  # the system failed, not the input: a full disk while writing, ...
        from jaxquad.io.files import os_error_line

        _print_error(os_error_line(e))
        return EXIT_IO
    except KeyboardInterrupt:
        from jaxquad.io.interrupt import message

        print(message(), file=sys.stderr)
        return 130
    finally:
        from jaxquad.io.interrupt import set_hint

        set_hint(None)


def _print_error(msg: str) -> None:
    """`jaxquad: error: msg` on stderr, one line even when the message quotes a user's value
    with a line break (or a NUL) in it."""
    msg = msg.replace("\r", "\\r").replace("\n", "\\n").replace("\x00", "\\x00")
    print(f"jaxquad: error: {msg}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
