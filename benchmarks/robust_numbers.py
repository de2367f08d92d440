"""The nominal-world row of BENCHMARKS.md's robust tuning table, on the robust run's draws.

The gains tuned on the nominal world, flown on the robust config's held-out verification
draws.  After the robust run:

    jaxquad tune tuning/configs/robust.toml --out out/robust
    python benchmarks/robust_numbers.py [tuning/configs/robust.toml] [--robust out/robust]
        [--json FILE]

1. Tunes a copy of the robust config without its [uncertainty], [sensing] and [verify] tables
   and its derivative window `tune.truncate_s` (the same scenarios, winds, draws, optimizer
   and cost: the nominal vehicle, perfect sensing, the exact gradient), with
   `tuning.loop.run`.
2. Flies the default and the nominal-tuned gains on the robust config's verification study of
   each scenario (`tuning.loop.verify`: `verify_study`'s draws from `verify_seed(draws.seed)`
   under the robust config's uncertainty, `montecarlo.run_study`), exactly as its [verify]
   does, and prints per scenario the mean and p95 RMSE (cm) and the success rate.
3. With --robust DIR (a finished `jaxquad tune` of the same robust config, its gains.json with
   "verify"): prints the three rows default / robust-tuned / nominal-tuned, after checking that
   this script's default-gains numbers are the run's "initial" ones (the same draws; a
   difference means the draws differ and the rows are not comparable: exit status 1).

It runs with one JAX CPU device per core, as the `jaxquad` command does: the studies split
their draws over the devices, and another device count rounds differently.  Exit status 2: a
config without [verify], or a --robust run of another config or device count.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

# the config tables that make the robust world; without them the tuner trains on the nominal
NOMINAL_DROPS = ("uncertainty", "sensing", "verify")


def nominal_config(path: str):
    """The `TuneConfig` of the robust config at `path` with the `NOMINAL_DROPS` tables and
    tune.truncate_s (a window for noisy flights) removed (a vehicle file resolved from the
    config's folder, as `tuning.config.load`)."""
    from jaxquad.io import schema
    from tuning.config import from_dict

    data = schema.read_toml(path)
    for t in NOMINAL_DROPS:
        data.pop(t, None)
    data.get("tune", {}).pop("truncate_s", None)
    return from_dict(data, base_dir=Path(path).resolve().parent)


def rows_of(verify: dict) -> dict[str, dict[str, dict]]:
    """{scenario: {label: {mean_rmse_m, p95_rmse_m, success_rate}}} of a gains.json "verify"."""
    return {n: dict(r) for n, r in verify["scenarios"].items()}


def _cm(x) -> str:
    return "-" if x is None else f"{x * 100:.2f}"


def _row(r: dict) -> str:
    return f"{_cm(r['mean_rmse_m'])} / {_cm(r['p95_rmse_m'])} / {r['success_rate']:.3f}"


def _same(a: dict, b: dict) -> bool:
    """The same numbers up to float rounding in the JSON round trip."""
    return all((a[k] is None and b[k] is None)
               or (a[k] is not None and b[k] is not None
                   and math.isclose(a[k], b[k], rel_tol=1e-9, abs_tol=0.0))
               for k in ("mean_rmse_m", "p95_rmse_m", "success_rate"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="tuning/configs/robust.toml",
                    help="the robust tuning config (with [verify] draws > 0)")
    ap.add_argument("--robust", metavar="DIR", default=None,
                    help="a finished `jaxquad tune CONFIG --out DIR` of the same config: print "
                         "the default / robust-tuned / nominal-tuned table")
    ap.add_argument("--json", metavar="FILE", default=None,
                    help="write the nominal run's gains.json content (with its 'verify' on "
                         "the robust draws) to FILE")
    args = ap.parse_args()

    from jaxquad.simulation.devices import use_cpu_cores

    # before JAX starts, as the `jaxquad` command does: the studies split their draws over the
    # devices, and another device count rounds differently (other numbers than the run's)
    use_cpu_cores()
    from jaxquad.io.cache import enable_persistent_cache

    enable_persistent_cache()
    from jaxquad.io.files import to_jsonable, write_json
    from tuning.config import load
    from tuning.loop import cached_tuner, run, verify

    robust_cfg = load(args.config)
    if robust_cfg["verify"]["draws"] <= 0:
        print(f"{args.config}: [verify] draws must be > 0 (the held-out study to fly)",
              file=sys.stderr)
        return 2
    robust = None
    if args.robust is not None:  # read first: a wrong folder fails before the long tuning
        with open(Path(args.robust) / "gains.json") as f:
            robust = json.load(f)
        same = json.loads(json.dumps(to_jsonable(robust_cfg.as_dict())))
        if robust.get("config") != same:
            print(f"{args.robust}/gains.json: its config is not {args.config}'s",
                  file=sys.stderr)
            return 2
        import jax

        if robust.get("devices") != jax.device_count():
            print(f"{args.robust}: run on {robust.get('devices')} devices, here "
                  f"{jax.device_count()} (another count rounds differently: set "
                  "JAXQUAD_CPU_DEVICES)", file=sys.stderr)
            return 2

    result = run(nominal_config(args.config), out=None, progress=True)
    print(f"nominal-tuned gains: {result['tuned']} (default {result['initial']}, "
          f"{result['iterations_run']} iterations)")
    # the robust config's tuner: its flights' entries and config make verify_study's draws
    result["verify"] = verify(cached_tuner(robust_cfg), result, out=None, progress=True)
    nominal = rows_of(result["verify"])
    if args.json is not None:
        write_json(args.json, result)

    print(f"\nHeld-out RMSE, mean / p95 (cm) / success rate ({robust_cfg['verify']['draws']} "
          f"draws per scenario, seed {result['verify']['seed']})")
    ok = True
    for name, r in nominal.items():
        print(f"{name}:")
        print(f"  default        {_row(r['initial'])}")
        if robust is not None:
            rr = rows_of(robust["verify"])[name]
            if not _same(rr["initial"], r["initial"]):
                ok = False
                print(f"  MISMATCH: the robust run's default gains gave {_row(rr['initial'])}"
                      " (other draws: the comparison does not hold)")
            print(f"  robust-tuned   {_row(rr['tuned'])}")
        print(f"  nominal-tuned  {_row(r['tuned'])}")
    if robust is not None:
        print("default-gains numbers equal the robust run's 'initial': "
              + ("yes (the same draws)" if ok else "NO"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
