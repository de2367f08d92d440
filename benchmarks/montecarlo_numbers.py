"""Monte Carlo benchmark numbers (BENCHMARKS.md).

1. Wall time of `jaxquad montecarlo jaxquad/configs/montecarlo/benchmark.toml` (10,000 draws x
   30 s of the circle with the persistent wind, mass/inertia uncertainty, ST, 1 kHz physics),
   compilation included: a fresh process and an empty compilation cache.
2. Peak memory (max RSS of the process) of the same study with 100,000 draws.

Each runs in a subprocess; the numbers are printed and written as JSON.

    python benchmarks/montecarlo_numbers.py [--out DIR] [--quick] [--skip-100k]
        [--draws N] [--draws-big N] [--duration S]

--quick: 1,000 / 5,000 draws of 5 s (a smoke test of the script, not the benchmark).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "jaxquad" / "configs" / "montecarlo" / "benchmark.toml"


def _toml(d: dict) -> str:
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    for k, v in tables:
        lines.append(f"[{k}]")
        lines += [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def run(config: dict, workdir: Path, name: str) -> dict:
    """Run one study in a fresh process with an empty compilation cache."""
    cfg = workdir / f"{name}.toml"
    cfg.write_text(_toml(config))
    out = workdir / name
    env = dict(os.environ, JAXQUAD_CACHE=str(workdir / f"cache-{name}"))
    code = ("import resource, sys, time; t = time.perf_counter(); "
            "from jaxquad.cli import main; rc = main(sys.argv[1:]); "
            "print('WALL', time.perf_counter() - t); "
            "print('MAXRSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); "
            "sys.exit(rc)")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code, "montecarlo", str(cfg), "--out", str(out),
                        "--quiet"], capture_output=True, text=True, env=env, cwd=ROOT)
    wall_total = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{name} failed:\n{r.stderr[-3000:]}")
    vals = dict(line.split(" ", 1) for line in r.stdout.splitlines()
                if line.startswith(("WALL", "MAXRSS_KB")))
    summary = json.loads((out / "summary.json").read_text())
    c = next(iter(summary["controllers"].values()))
    steps = config["draws"] * config["duration"] / 1e-3
    wall = float(vals["WALL"])
    return {"draws": config["draws"], "duration_s": config["duration"],
            "wall_s_in_process": round(wall, 2),
            "wall_s_with_interpreter_start": round(wall_total, 2),
            "physics_steps_per_s": round(steps / wall),
            "peak_rss_MB": round(int(vals["MAXRSS_KB"]) / 1024, 1),
            "rmse_mean_cm": None if c["rmse_m"]["mean"] is None else
            round(c["rmse_m"]["mean"] * 100, 3),
            "success_rate": c["success_rate"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write montecarlo_numbers.json here")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--skip-100k", action="store_true")
    ap.add_argument("--draws", type=int, default=None, help="instead of 10,000 (a partial run)")
    ap.add_argument("--draws-big", type=int, default=None, help="instead of 100,000")
    ap.add_argument("--duration", type=float, default=None, help="instead of 30 s")
    args = ap.parse_args()
    base = tomllib.loads(CONFIG.read_text())
    if args.quick:
        base["duration"] = 5.0
    if args.duration:
        base["duration"] = args.duration
    res = {"machine": {"cpus": os.cpu_count()}}
    with tempfile.TemporaryDirectory(prefix="jaxquad-mc-bench-") as tmp:
        tmp = Path(tmp)
        r10 = run(dict(base, draws=args.draws or (1000 if args.quick else 10000)), tmp, "draws10k")
        res["10k"] = r10
        print(f"{r10['draws']} draws x {r10['duration_s']} s: {r10['wall_s_in_process']} s "
              f"wall (compilation included), {r10['physics_steps_per_s'] / 1e6:.1f} M steps/s, "
              f"peak RSS {r10['peak_rss_MB']} MB", flush=True)
        if not args.skip_100k:
            r100 = run(dict(base, draws=args.draws_big or (5000 if args.quick else 100000),
                            chunk=4096), tmp,
                       "draws100k")
            res["100k"] = r100
            print(f"{r100['draws']} draws x {r100['duration_s']} s: "
                  f"{r100['wall_s_in_process']} s wall, peak RSS {r100['peak_rss_MB']} MB",
                  flush=True)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "montecarlo_numbers.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
