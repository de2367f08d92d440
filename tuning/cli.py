"""`jaxquad tune CONFIG.toml --out DIR [--vehicle NAME|FILE] [--resume] [--quiet]`: gain tuning
(`tuning.loop`) from the command line."""

from __future__ import annotations


def add_tune_parser(sub) -> None:
    """Register the tune subcommand on `sub` (argparse subparsers)."""
    from jaxquad.io.files import add_out_arguments
    from jaxquad.model.vehicles import VEHICLE_HELP

    s = sub.add_parser("tune", help="tune controller gains by gradient over draws of the Monte "
                       "Carlo study's uncertainty, on one or several scenarios; write "
                       "gains.json, history.csv, report.png (with [verify]: verify/)")
    s.add_argument("config", help="TOML file (see docs/configuration.md; examples in "
                   "tuning/configs/: quick.toml runs in a minute); its integrator defaults to "
                   "euler")
    s.add_argument("--vehicle", default=None, metavar="NAME|FILE.toml",
                   help=VEHICLE_HELP + "; replaces the config's vehicle key (default: the "
                   "config's, else ardrone2)")
    add_out_arguments(s, resume="continue the interrupted run in --out from its last "
                      "checkpoint (the same config; the result is an uninterrupted run's bytes)")
    s.set_defaults(func=cmd_tune)


def cmd_tune(args) -> int:
    """Tune with the config args.config into args.out; print the validation RMSE before and
    after.  Returns the exit status (0)."""
    import shlex

    from jaxquad.errors import JaxquadError
    from jaxquad.io.files import claim_out_dir, output_set, resume_hint
    from jaxquad.io.interrupt import set_hint

    from .config import load
    from .loop import OUTPUT_FOLDERS, OUTPUTS, cached_tuner, run

    cfg = load(args.config, vehicle=args.vehicle)  # validated before anything is written
    cached_tuner(cfg)  # and the tuner's own checks (gain names, bounds), before --out is claimed
    checkpoints = tuple(n for n in OUTPUTS if n.startswith("checkpoint."))
    with claim_out_dir(args.out, files=OUTPUTS, folders=OUTPUT_FOLDERS, force=args.force,
                       resumable=checkpoints, resume=args.resume) as out:
        if args.resume and not (out / "checkpoint.npz").is_file():
            raise JaxquadError(f"--resume: {out} holds no checkpoint (checkpoint.npz) to "
                               "continue; run without --resume")
        again = "" if args.vehicle is None else f" --vehicle {shlex.quote(args.vehicle)}"
        set_hint(lambda: resume_hint("tune", args.config, out) + again
                 if (out / "checkpoint.npz").is_file() else "")
        # The results land together or not at all; the checkpoint files are left out of the
        # set, since --resume needs each one on disk the moment it is written.
        results = tuple(n for n in OUTPUTS if n not in checkpoints)
        with output_set(out, results, final=True):
            res = run(cfg, out, resume=args.resume, progress=not args.quiet)
    v = res["validation"]
    several = " (weighted mean over the scenarios)" if len(res["scenarios"]) > 1 else ""
    print(f"tuned {res['controller']} on {res['scenario']}: validation RMSE{several} "
          f"{v['initial_rmse_m'] * 100:.3f} -> {v['tuned_rmse_m'] * 100:.3f} cm "
          f"({res['iterations_run']} iterations) -> {out / 'gains.json'}")
    for name, r in res.get("verify", {}).get("scenarios", {}).items():
        i, t = r["initial"], r["tuned"]
        print(f"verify {name} ({res['verify']['draws']} held-out draws): p95 RMSE "
              f"{_cm(i['p95_rmse_m'])} -> {_cm(t['p95_rmse_m'])} cm, success "
              f"{i['success_rate']:.3f} -> {t['success_rate']:.3f} -> "
              f"{out / 'verify' / name / 'summary.json'}")
    return 0


def _cm(x) -> str:
    """Metres as centimetres for a line of output ("-" for no value: every draw failed)."""
    return "-" if x is None else f"{x * 100:.3f}"
