"""`jaxquad identify LOG --out DIR [--vehicle START] [--fit FIELDS] [--frame ned|enu]`: fit a
vehicle to a flight log (`jaxquad.studies.identify`) and write it as a vehicle file.

Outputs: `vehicle.toml` (for `--vehicle` of every command), `fit.json` (estimates, standard
errors, residuals, the fields the flight leaves poorly determined and why) and `fit.png`
(measured against simulated signals).  The optimizer checkpoints into the folder
(`checkpoint.npz`, `checkpoint.json`), so that `--resume` continues an interrupted fit.
"""

from __future__ import annotations

import hashlib
import json
import math
import shlex
from pathlib import Path
from typing import Any

OUTPUTS = ("vehicle.toml", "fit.json", "fit.png")
CHECKPOINTS = ("checkpoint.npz", "checkpoint.json")
CHECKPOINT_EVERY = 5


def add_identify_parser(sub) -> None:
    """Register the identify subcommand on `sub` (argparse subparsers)."""
    import argparse

    from jaxquad.io.files import add_out_arguments
    from jaxquad.io.flightlog import FRAMES
    from jaxquad.model.vehicles import VEHICLE_HELP
    from jaxquad.studies.identify import DEFAULT_FIT, FITTABLE, Settings

    d = Settings()
    s = sub.add_parser("identify", help="fit the vehicle's parameters to a flight log; write "
                       "vehicle.toml, fit.json, fit.png",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("log", help="the flight log: a CSV (docs/flight-logs.md) or the log.npz of "
                   "`jaxquad simulate`")
    s.add_argument("--vehicle", default="ardrone2", metavar="NAME|FILE.toml",
                   help=VEHICLE_HELP + "; the fit's start and the values of the fields not "
                   "fitted")
    s.add_argument("--fit", default=",".join(DEFAULT_FIT), metavar="FIELD,...",
                   help=f"the fields to fit, from {', '.join(FITTABLE)}")
    s.add_argument("--frame", default="ned", choices=list(FRAMES),
                   help="the CSV's frames: ned (NED world, FRD body) or enu (ENU world, FLU "
                   "body, converted on reading)")
    s.add_argument("--window", type=float, default=d.window_s, metavar="SECONDS",
                   help="length of the multiple-shooting windows")
    s.add_argument("--iterations", type=int, default=d.iterations,
                   help="L-BFGS steps before the Gauss-Newton refinement")
    add_out_arguments(s, resume="continue the interrupted fit in --out from its last "
                      "checkpoint (the same log and options)")
    s.set_defaults(func=cmd_identify)


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cmd_identify(args) -> int:
    """Identify the vehicle of args.log into args.out; print the estimates.  Returns 0."""
    import numpy as np

    from jaxquad.errors import JaxquadError
    from jaxquad.io import files as _io
    from jaxquad.io.flightlog import read_flight_log
    from jaxquad.io.interrupt import set_hint
    from jaxquad.model.vehicles import resolve_vehicle
    from jaxquad.studies import identify as idf

    if not (isinstance(args.window, float) and math.isfinite(args.window) and args.window > 0):
        raise JaxquadError(f"--window must be a number of seconds > 0 (got {args.window})")
    if args.iterations < 0:
        raise JaxquadError(f"--iterations must be >= 0 (got {args.iterations})")
    settings = idf.Settings(fit=idf.parse_fit(args.fit), window_s=args.window,
                            iterations=args.iterations)
    start, source = resolve_vehicle(args.vehicle)
    log = read_flight_log(args.log, frame=args.frame)
    idf.check_thrust_units(log, start)
    idf.windows(log, settings.window_s)  # a log too short for one window: refused here
    record = {"log": str(Path(args.log).resolve()), "log_sha256": _digest(Path(args.log)),
              "frame": args.frame, "vehicle": args.vehicle, "fit": list(settings.fit),
              "window_s": settings.window_s, "iterations": settings.iterations}
    with _io.claim_out_dir(args.out, files=OUTPUTS + CHECKPOINTS, force=args.force,
                           resumable=CHECKPOINTS, resume=args.resume) as out:
        state = _read_checkpoint(out, record) if args.resume else None
        again = " ".join(shlex.quote(a) for a in (
            "--vehicle", args.vehicle, "--fit", args.fit, "--frame", args.frame,
            "--window", str(args.window), "--iterations", str(args.iterations)))
        set_hint(lambda: (f"resume with: jaxquad identify {shlex.quote(str(args.log))} --out "
                          f"{shlex.quote(str(out))} {again} --resume")
                 if (out / "checkpoint.npz").is_file() else "")

        def checkpoint(it: int, st: Any) -> None:
            it_, x, leaves, history = st
            with _io.output_set(out, CHECKPOINTS):
                _io.write_npz(out / "checkpoint.npz", x=x,
                              **{f"leaf_{i}": a for i, a in enumerate(leaves)})
                _io.write_json(out / "checkpoint.json", {**record, "iteration": it_,
                                                         "leaves": len(leaves),
                                                         "history": history})

        fit = idf.identify(log, start, settings, progress=not args.quiet, state=state,
                           checkpoint=checkpoint, checkpoint_every=CHECKPOINT_EVERY)
        result = fit_record(fit, start, source, log, record)
        fig = fit_figure(log, fit)
        import matplotlib.pyplot as plt

        from jaxquad.model.vehicles import vehicle_to_toml

        try:
            with _io.output_set(out, OUTPUTS, final=True):  # the three together or none
                _io.write_text(out / "vehicle.toml",
                               f"# identified by jaxquad identify from {Path(args.log).name}, "
                               f"starting from {args.vehicle} (fit.json)\n"
                               + vehicle_to_toml(fit.params))
                _io.write_json(out / "fit.json", result)
                _io.save_figure(fig, out / "fit.png")
        finally:
            plt.close(fig)
        for name in CHECKPOINTS:  # the fit is complete: nothing left to resume
            (out / name).unlink(missing_ok=True)
    for name, e in result["estimates"].items():
        print(f"{name}: {_shown(e['value'])} +- {_shown(e['standard_error'])} {e['unit']}"
              + (f"  (poorly determined: {e['poorly_determined']})"
                 if e["poorly_determined"] else ""))
    print(f"identified {', '.join(settings.fit)} from {fit.windows} windows of "
          f"{fit.window_s:g} s -> {out / 'vehicle.toml'}")
    return 0


def _shown(v: Any) -> str:
    import numpy as np

    a = np.atleast_1d(np.asarray(v, dtype=float))
    s = ", ".join(f"{x:.5g}" for x in a)
    return s if a.size == 1 else f"({s})"


def _read_checkpoint(out: Path, record: dict) -> tuple:
    """The checkpoint in `out` as `identify`'s state, after checking it is of this fit."""
    import numpy as np

    from jaxquad.errors import JaxquadError

    if not (out / "checkpoint.npz").is_file() or not (out / "checkpoint.json").is_file():
        raise JaxquadError(f"--resume: {out} holds no checkpoint (checkpoint.npz) to "
                           "continue; run without --resume")
    try:
        meta = json.loads((out / "checkpoint.json").read_text())
        with np.load(out / "checkpoint.npz") as z:
            x = z["x"]
            leaves = [z[f"leaf_{i}"] for i in range(int(meta["leaves"]))]
    except (OSError, ValueError, KeyError) as e:
        raise JaxquadError(f"--resume: the checkpoint in {out} cannot be read ({e}); run "
                           "with --force to start again") from None
    changed = [k for k in record if meta.get(k) != record[k]]
    if changed:
        raise JaxquadError(f"--resume: the checkpoint in {out} is of another fit (its "
                           f"{', '.join(changed)} differ); run with the same ones, or --force")
    return int(meta["iteration"]), x, leaves, meta["history"]


_UNITS = {"mass": "kg", "inertia": "kg m^2", "arm": "m", "thrust_coeff": "N s^2",
          "torque_coeff": "N m s^2", "motor_tau": "s", "rotor_inertia": "kg m^2",
          "drag_area": "m^2"}


def fit_record(fit: Any, start: Any, source: Any, log: Any, record: dict) -> dict:
    """The JSON object of fit.json: the fit's estimates and diagnostics with their units."""
    import numpy as np

    from jaxquad.io.provenance import environment
    from jaxquad.studies.identify import SIGNALS, _value

    def lst(a):
        a = np.asarray(a, dtype=float)
        return float(a) if a.ndim == 0 else [float(x) for x in a]

    import jax

    s0 = jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.float64), start)
    return {
        "estimates": {n: {"value": lst(fit.estimates[n]),
                          "standard_error": lst(fit.standard_errors[n]),
                          "start": lst(_value(s0, n)), "unit": _UNITS[n],
                          "poorly_determined": fit.poorly_determined.get(n)}
                      for n in fit.estimates},
        "nuisance": {"wind": {"value": lst(fit.wind), "standard_error": lst(fit.wind_se),
                              "unit": "m/s, NED"},
                     "gyro_bias": {"value": lst(fit.gyro_bias),
                                   "standard_error": lst(fit.gyro_bias_se),
                                   "unit": "rad/s, body FRD"}},
        "correlation": [{"a": a, "b": b, "rho": float(c)}
                        for (a, b), c in fit.correlation.items()],
        "poorly_determined": dict(fit.poorly_determined),
        "residuals_rms": {s: {"value": lst(fit.residuals[s]), "unit": u} for s, u in
                          zip(SIGNALS, ("m", "m/s", "rad", "rad/s"))},
        "noise": {s: float(v) for s, v in zip(SIGNALS, fit.noise)},
        "windows": fit.windows, "window_s": fit.window_s, "samples_left_out": fit.left_out,
        "samples": int(len(log.t)), "sample_period_s": float(log.dt),
        "log_notes": list(log.notes),
        "history": [{"iteration": i, "cost": c} for i, c in fit.history],
        "vehicle_start": source if isinstance(source, str) else "table",
        **{k: v for k, v in record.items() if k != "vehicle"},
        "environment": environment(),
    }


def fit_figure(log: Any, fit: Any):
    """Measured (dots) against the fitted model (lines, one per window) over time: position,
    velocity, attitude (yaw, pitch, roll) and body rates, one row each, per axis."""
    import matplotlib.pyplot as plt
    import numpy as np

    from jaxquad.io.plots import style
    from jaxquad.math import so3

    style()
    p, v, R, W = fit.prediction
    starts = fit.window_starts
    L = p.shape[1]
    t_win = np.asarray(log.t)[starts[:, None] + np.arange(1, L + 1)[None, :]]

    def euler(Rm):  # (..., 3, 3) -> (..., 3) ZYX angles (yaw, pitch, roll), rad
        angles = so3.euler_zyx(np.moveaxis(Rm, (-2, -1), (0, 1)))  # component form: batch last
        return np.moveaxis(np.asarray(angles), 0, -1)

    rows = [("position, m", np.asarray(log.p), p, ("x", "y", "z")),
            ("velocity, m/s", np.asarray(log.v), v, ("vx", "vy", "vz")),
            ("attitude, rad", euler(np.asarray(log.R)), euler(R), ("yaw", "pitch", "roll")),
            ("rates, rad/s", np.asarray(log.Omega), W, ("p", "q", "r"))]
    fig, axes = plt.subplots(4, 3, figsize=(13, 9), sharex=True)
    t = np.asarray(log.t)
    for r, (label, meas, model, names) in enumerate(rows):
        for c in range(3):
            ax = axes[r, c]
            ax.plot(t, meas[:, c], ".", ms=1.5, color="0.55", label="log")
            for w in range(model.shape[0]):
                ax.plot(t_win[w], model[w, :, c], "-", lw=0.9, color="C0",
                        label="model" if w == 0 else None)
            ax.set_title(names[c], fontsize=9)
            if c == 0:
                ax.set_ylabel(label)
    for ax in axes[-1]:
        ax.set_xlabel("t, s")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"identification: {fit.windows} windows of {fit.window_s:g} s "
                 f"(each flown from its logged start)")
    fig.tight_layout()
    return fig
