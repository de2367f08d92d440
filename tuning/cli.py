"""`jaxquad tune CONFIG.toml --out DIR [--resume] [--quiet]`: gain tuning (`tuning.loop`) from
the command line."""

from __future__ import annotations


def add_tune_parser(sub) -> None:
    """Register the tune subcommand on `sub` (argparse subparsers)."""
    s = sub.add_parser("tune", help="tune controller gains by gradient over disturbance draws; "
                       "write gains.json, history.csv, report.png")
    s.add_argument("config", help="TOML file (see README; examples in tuning/configs/)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--resume", action="store_true", help="continue from DIR's last checkpoint")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_tune)


def cmd_tune(args) -> int:
    """Tune with the config args.config into args.out; print the validation RMSE before and
    after.  Returns the exit status (0)."""
    from jaxquad.io.files import check_out_dir, output_set

    from .config import load
    from .loop import OUTPUTS, run

    cfg = load(args.config)  # validated before anything is written
    out = check_out_dir(args.out, files=OUTPUTS)
    # The results land together or not at all; the checkpoint files are left out of the set,
    # since --resume needs each one on disk the moment it is written.
    results = tuple(n for n in OUTPUTS if not n.startswith("checkpoint."))
    with output_set(out, results):
        res = run(cfg, out, resume=args.resume, progress=not args.quiet)
    v = res["validation"]
    print(f"tuned {res['controller']} on {res['scenario']}: validation RMSE "
          f"{v['initial_rmse_m'] * 100:.3f} -> {v['tuned_rmse_m'] * 100:.3f} cm "
          f"({res['iterations_run']} iterations) -> {out / 'gains.json'}")
    return 0
