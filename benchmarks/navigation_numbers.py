"""The navigation issue's numbers (float32, default gains and rates): a benchmark script.

    python benchmarks/navigation_numbers.py
"""
import json

import numpy as np

from jaxquad.studies.compare import comparison_table, run_comparison
from jaxquad.simulation.rollout import simulate

out = {}
for name, sc, wind in [("circle", "circle", None), ("circle+wind", "circle", "persistent"),
                       ("lemniscate+wind", "lemniscate", "persistent"),
                       ("hover-fan", "hover-fan", None)]:
    m = simulate(sc, "st", wind=wind).metrics
    out[name] = {"rmse_cm": float(m.rmse_m) * 100,
                 "max_abs_error_cm": (np.asarray(m.max_abs_error_m) * 100).round(3).tolist(),
                 "saturation_pct": float(m.saturation_fraction) * 100,
                 "heading_error_max_deg": float(m.heading_error_max_deg),
                 "failed": bool(m.failed)}
print(json.dumps(out, indent=1))
print(comparison_table(run_comparison()))
