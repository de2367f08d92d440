"""`jaxquad montecarlo CONFIG.toml --out DIR [--resume] [--quiet]`: a robustness study
(`jaxquad.studies.montecarlo`) from the command line."""

from __future__ import annotations

import time


def add_montecarlo_parser(sub) -> None:
    """Register the montecarlo subcommand on `sub` (argparse subparsers)."""
    s = sub.add_parser("montecarlo", help="robustness study over N random draws (disturbance, "
                       "vehicle parameters, sensing, initial state); write summary.json, "
                       "draws.npz and plots")
    s.add_argument("config", help="TOML file (see README; examples in "
                   "jaxquad/configs/montecarlo/)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--resume", action="store_true", help="reuse the completed chunks of an "
                   "interrupted run in DIR (bit-identical results)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_montecarlo)


def cmd_montecarlo(args) -> int:
    """Run the study of args.config into args.out; print one line per controller and the
    wall time.  Returns the exit status (0)."""
    from jaxquad.io.files import check_out_dir, output_set
    from jaxquad.studies.montecarlo import OUTPUTS, load, run_study

    study = load(args.config)  # validated before anything is written
    # before the run: a bad --out must not waste it
    out = check_out_dir(args.out, files=OUTPUTS, folders=(".checkpoint",))
    t0 = time.perf_counter()
    # summary.json, draws.npz and the plots land together or not at all (the chunk
    # checkpoints are not in the set: --resume needs them on disk as they are written)
    with output_set(out, OUTPUTS):
        summary = run_study(study, out, progress=not args.quiet, resume=args.resume)
    wall = time.perf_counter() - t0
    for label, c in summary["controllers"].items():
        r = c["rmse_m"]
        rm = "n/a" if r["mean"] is None else f"{r['mean'] * 100:.2f} cm (p95 {r['p95'] * 100:.2f})"
        print(f"{label}: RMSE mean {rm}, success {c['success_rate'] * 100:.2f} %, "
              f"{c['failures']['count']} failed")
    print(f"{summary['draws']} draws in {wall:.1f} s -> {out / 'summary.json'}")
    return 0
