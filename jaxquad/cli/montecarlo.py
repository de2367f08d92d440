"""`jaxquad montecarlo CONFIG.toml --out DIR [--vehicle NAME|FILE] [--resume] [--quiet]`: a
robustness study (`jaxquad.studies.montecarlo`) from the command line."""

from __future__ import annotations

import time


def add_montecarlo_parser(sub) -> None:
    """Register the montecarlo subcommand on `sub` (argparse subparsers)."""
    from jaxquad.io.files import add_out_arguments
    from jaxquad.model.vehicles import VEHICLE_HELP

    s = sub.add_parser("montecarlo", help="robustness study over N random draws (disturbance, "
                       "vehicle parameters, sensing, initial state); write summary.json, "
                       "draws.npz and plots")
    s.add_argument("config", help="TOML file (see README; examples in "
                   "jaxquad/configs/montecarlo/)")
    s.add_argument("--vehicle", default=None, metavar="NAME|FILE.toml",
                   help=VEHICLE_HELP + "; replaces the config's vehicle key, the nominal vehicle "
                   "its uncertainty perturbs (default: the config's, else ardrone2)")
    add_out_arguments(s, resume="reuse the completed chunks of the interrupted run in --out "
                      "(the same config; bit-identical results)")
    s.set_defaults(func=cmd_montecarlo)


def cmd_montecarlo(args) -> int:
    """Run the study of args.config into args.out; print one line per controller and the
    wall time.  Returns the exit status (0)."""
    import shlex

    from jaxquad.errors import JaxquadError
    from jaxquad.io.files import claim_out_dir, output_set, resume_hint
    from jaxquad.io.interrupt import set_hint
    from jaxquad.studies.montecarlo import OUTPUTS, load, run_study

    study = load(args.config, vehicle=args.vehicle)  # validated before anything is written
    t0 = time.perf_counter()
    # before the run: a bad --out, or one holding another run, must not waste it
    with claim_out_dir(args.out, files=OUTPUTS, folders=(".checkpoint",), force=args.force,
                       resumable=(".checkpoint",), resume=args.resume) as out:
        if args.resume and not (out / ".checkpoint").is_dir():
            raise JaxquadError(f"--resume: {out} holds no checkpoint (.checkpoint/) to "
                               "continue; run without --resume")
        again = "" if args.vehicle is None else f" --vehicle {shlex.quote(args.vehicle)}"
        set_hint(lambda: resume_hint("montecarlo", args.config, out) + again
                 if any((out / ".checkpoint").glob("chunk_*.npz")) else "")
        # summary.json, draws.npz and the plots land together or not at all (the chunk
        # checkpoints are not in the set: --resume needs them on disk as they are written)
        with output_set(out, OUTPUTS, final=True):
            summary = run_study(study, out, progress=not args.quiet, resume=args.resume)
    wall = time.perf_counter() - t0
    for label, c in summary["controllers"].items():
        r = c["rmse_m"]
        rm = "n/a" if r["mean"] is None else f"{r['mean'] * 100:.2f} cm (p95 {r['p95'] * 100:.2f})"
        print(f"{label}: RMSE mean {rm}, success {c['success_rate'] * 100:.2f} %, "
              f"{c['failures']['count']} failed")
    print(f"{summary['draws']} draws in {wall:.1f} s -> {out / 'summary.json'}")
    return 0
