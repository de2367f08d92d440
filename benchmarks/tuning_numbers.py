"""The tuner issue's numbers, from the outputs of

    jaxquad tune tuning/configs/circle-wind.toml --out out/tune-default
    jaxquad tune tuning/configs/circle-wind-poor-start.toml --out out/tune-poor

then `python benchmarks/tuning_numbers.py out/tune-default [out/tune-poor ...]`: the validation
RMSE reduction of each run, and the lemniscate with the persistent wind (not tuned on) flown
with the initial and the tuned gains over 64 draws.
"""
import json
import sys

import jax
import numpy as np

from jaxquad.control import controllers as C
from jaxquad.simulation.rollout import simulate_batch

for folder in sys.argv[1:]:
    g = json.load(open(f"{folder}/gains.json"))
    v = g["validation"]
    print(f"{folder}: validation RMSE {v['initial_rmse_m'] * 100:.3f} -> "
          f"{v['tuned_rmse_m'] * 100:.3f} cm, reduction x{v['initial_rmse_m'] / v['tuned_rmse_m']:.2f}"
          f", {g['iterations_run']} iterations, failures {v['initial_failures']} -> "
          f"{v['tuned_failures']}")
    con = C.make(g["controller"])
    for label in ("initial", "tuned"):
        gains = C.gains_from_dict(con, g[label])
        m = simulate_batch("lemniscate", con, gains, key=jax.random.key(123), n=64,
                           wind="persistent", integrator="euler").metrics
        ok = ~np.asarray(m.failed)
        print(f"  lemniscate + wind, {label} gains: mean RMSE "
              f"{np.asarray(m.rmse_m)[ok].mean() * 100:.3f} cm, failures {int((~ok).sum())}")
