"""The paper's controller comparison (§3.4, Figs. 6-8): four controllers, three disturbances."""

from __future__ import annotations

from typing import Any

import numpy as np

from .rollout import simulate

__all__ = ["run_comparison", "comparison_table", "CASES", "CONTROLLER_NAMES"]

CASES = (("sim-nominal", "no disturbance"), ("sim-gust", "Gaussian gust"),
         ("sim-wind", "persistent wind"))
CONTROLLER_NAMES = {"st": "super-twisting", "pd": "PD", "smc": "conventional SMC",
                    "lee": "Lee SE(3)"}


def run_comparison(duration: float | None = None, integrator: str = "rk4",
                   controllers=("st", "pd", "smc", "lee")) -> list[dict[str, Any]]:
    """Run every controller (default gains) on every case; one dict per (case, controller)."""
    rows = []
    for scenario, label in CASES:
        for c in controllers:
            from .scenarios import get

            m = simulate(get(scenario, duration=duration), c, integrator=integrator).metrics
            rows.append({"scenario": scenario, "disturbance": label, "controller": c,
                         "rmse_m": float(m.rmse_m),
                         "max_error_m": float(np.max(np.asarray(m.max_abs_error_m))),
                         "chattering_index": float(m.chattering_index),
                         "failed": bool(m.failed)})
    return rows


def comparison_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table: RMSE, max error (cm) and chattering (N/s) per disturbance."""
    lines = ["| disturbance | controller | RMSE (cm) | max error (cm) | chattering (N/s) |",
             "|---|---|---:|---:|---:|"]
    for r in rows:
        fail = " (failed)" if r["failed"] else ""
        lines.append(f"| {r['disturbance']} | {CONTROLLER_NAMES.get(r['controller'], r['controller'])}"
                     f"{fail} | {r['rmse_m'] * 100:.2f} | {r['max_error_m'] * 100:.2f} | "
                     f"{r['chattering_index']:.2f} |")
    return "\n".join(lines)
