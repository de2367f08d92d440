"""Write the notebooks of this folder (outputs cleared) from the cell sources below.

    python notebooks/make_notebooks.py

Edit the cells here, not the .ipynb files, and rerun: the stored notebooks are this script's
output.  Each notebook's first code cell reads JAXQUAD_NB_SMALL=1 (set by tests/test_notebooks.py)
and then runs a small configuration: shorter flights, fewer draws and iterations.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = '''\
import os
SMALL = os.environ.get("JAXQUAD_NB_SMALL", "") == "1"  # the test suite's small configuration
import jaxquad.simulation.devices
jaxquad.simulation.devices.use_cpu_cores()  # one JAX CPU device per core; before the first computation
from jaxquad.io.cache import enable_persistent_cache
enable_persistent_cache()                   # compiled programs kept on disk for the next run
'''


def md(text: str):
    return new_markdown_cell(text.strip("\n"))


def code(text: str):
    return new_code_cell(text.strip("\n"))


# --------------------------------------------------------------------------------------------
QUICKSTART = [
    md("""
# 01 · Quickstart: fly the paper's circle

jaxquad simulates the super-twisting (ST) navigation scheme of *Robust Geometric Navigation of a
Quadrotor UAV on SE(3)*: an AR.Drone 2.0 model, a guidance frame turning the position command
into a desired attitude `R_d`, and ST sliding-mode controllers for position and attitude.
Conventions: NED inertial frame (z down; the plots show altitude up), FRD body frame, SI units.

This notebook flies the circle of the paper's §4.1 (radius 1.5 m, 2.4 rpm, altitude 1.5 m),
plots it, then changes one gain and explains what changes.
"""),
    code(SETUP + '''
# Parameters (the tests run the small configuration).
DURATION = 15.0 if SMALL else 50.0   # s of flight
WIND = "persistent"                  # the paper's persistent wind, sin/cos mix in X and Y
'''),
    code('''
import numpy as np
import matplotlib.pyplot as plt
from jaxquad.simulation import rollout, scenarios
from jaxquad.studies import figures
from jaxquad.io.plots import flight_figure

for name in scenarios.names():
    sc = scenarios.get(name)
    print(f"{name:12s} {sc.duration:5.1f} s  {sc.description}")
'''),
    md("""
## One flight

`rollout.simulate` builds the closed loop (reference → controller → rotor mixing and saturation →
disturbance → RK4 integration, under one `lax.scan`), jit-compiles it once and runs it. It
returns a `Log` (time series at the 200 Hz control rate) and `Metrics` (counted after the
scenario's transient).
"""),
    code('''
res = rollout.simulate("circle", "st", wind=WIND, duration=DURATION)
log, m = res.log, res.metrics
print("log.p", log.p.shape, "(control steps, xyz NED, m)")
print(f"RMSE {float(m.rmse_m) * 100:.3f} cm; max error per axis "
      f"{np.round(np.asarray(m.max_abs_error_m) * 100, 3)} cm; failed: {bool(m.failed)}")
fig = flight_figure(log, f"circle + {WIND} wind, ST, default gains")
'''),
    md("""
The same panels as the paper's figures are in `jaxquad.studies.figures` (the command `jaxquad figures`
draws them all). The yaw turns with the path tangent: the guidance frame's heading is the path
direction (errata (c)).
"""),
    code('''
flight = figures.Flight("circle", "st", WIND, log, m)
figures.yaw_figure(flight, wrapped=True);
figures.vectors_figure(flight);
'''),
    md("""
## Change a gain and see why

The position sliding variable is `s_n = e_v + k_n e_p` (e_p = p − p_d, e_v = v − v_d). The ST
drives `s_n` to a small band around 0; on the surface `de_p/dt = −k_n e_p`, so the slope `k_n`
(1/s) sets how fast a position error decays, and whatever residual `s_n` the wind leaves bounds
the position error: `|e_p| ≲ max|s_n| / k_n` once the transient is over. Lowering `k_n` from 2.5 to 0.5 /s should therefore give a
slower recovery and a larger error under the same wind.

`H_n` (m/s³) is the ST's bound on the rate of change of the lumped disturbance: with the paper's
rule `c = 1.5 √H`, `b = 1.1 H`, a smaller `H_n` means a weaker integral action `w_n`, which then
lags the wind.
"""),
    code('''
from jaxquad.control import controllers

variants = {"default (k_n 2.5, H_n 4)": {},
            "k_n = 0.5 /s": {"k_n": 0.5},
            "H_n = 0.3 m/s^3": {"H_n": 0.3}}
runs = {}
for label, change in variants.items():
    gains = controllers.gains_from_dict(controllers.make("st"), change) if change else None
    runs[label] = rollout.simulate("circle", "st", gains, wind=WIND, duration=DURATION)

fig, ax = plt.subplots(figsize=(8, 3.5))
for label, r in runs.items():
    e = np.linalg.norm(np.asarray(r.log.p - r.log.ref.p), axis=-1) * 100
    ax.semilogy(np.asarray(r.log.t), np.maximum(e, 1e-4), lw=1,
                label=f"{label}: RMSE {float(r.metrics.rmse_m) * 100:.2f} cm")
ax.set_xlabel("time (s)"); ax.set_ylabel("|p - p_d| (cm)"); ax.legend()
ax.set_title("the same wind, three position gains");
'''),
    code('''
# Why: the residual of the sliding variable, divided by k_n, bounds the position error.
for label, r in runs.items():
    k_n = float(np.mean(controllers.gains_from_dict(controllers.make("st"), variants[label]).k_n))
    after = np.asarray(r.log.t) > min(5.0, DURATION / 2)
    s = np.abs(np.asarray(r.log.s_n))[after].max()
    e = np.abs(np.asarray(r.log.p - r.log.ref.p))[after].max()
    print(f"{label:26s} max|s_n| {s:.2e} m/s  max|s_n|/k_n {s / k_n * 100:.3f} cm  "
          f"(bound)  max|e_p| {e * 100:.3f} cm")
    assert e <= s / k_n, label  # the bound holds for each gain
'''),
    md("""
Next: `02-gain-tuning` tunes these gains by gradient descent through the simulator;
`03-monte-carlo` checks them over many random draws; `04-paper-errata` shows where the paper's
printed equations fail.
"""),
]

# --------------------------------------------------------------------------------------------
TUNING = [
    md("""
# 02 · Gain tuning by gradient, step by step

The whole closed loop is a differentiable JAX function of the gains, so a tracking cost over a
batch of disturbance draws can be minimised with optax. This is what `jaxquad tune CONFIG.toml`
does (`tuning/loop.py`); here are the same steps, one at a time:

1. a static `RolloutConfig` (scenario, controller, integrator);
2. a bounded gain space: the tuned gains are `exp(lo + (hi − lo) σ(θ))`, θ unconstrained;
3. the objective: the mean position MSE (m²) over vmapped draws, plus a small saturation term
   and the failure term (10 per failed run, plus its smooth part, 0 in a clean flight);
4. its gradient, checked against central finite differences in float64;
5. an optax loop (Adam with gradient clipping);
6. before/after flights on held-out draws.
"""),
    code(SETUP + '''
DURATION = 3.0 if SMALL else 20.0       # s per rollout while tuning
DRAWS = 2 if SMALL else 8               # training disturbance draws
VALIDATION = 2 if SMALL else 16         # held-out draws
ITERATIONS = 5 if SMALL else 40         # optimizer steps
FD_DURATION = 1.0 if SMALL else 2.0     # s, for the float64 finite-difference check
START_SCALE = 0.3                       # start from poor gains: 0.3 x the defaults
# "Tuning for robustness": tuning/configs/robust.toml at a smaller size
from pathlib import Path
ROBUST_SCENARIOS = 1 if SMALL else 2    # robust.toml's first scenarios: circle, lemniscate
ROBUST_DURATION = 3.0 if SMALL else 15.0  # s per flight
ROBUST_DRAWS = 2 if SMALL else 16       # training draws per scenario (validation: twice that)
ROBUST_ITERATIONS = 3 if SMALL else 20  # optimizer steps
VERIFY_DRAWS = 8 if SMALL else 100      # held-out draws per scenario
OUT = Path(os.environ.get("JAXQUAD_NB_OUT", "out/notebook-02"))  # the runs' files
'''),
    code('''
import time
import jax, jax.numpy as jnp, numpy as np, optax
import matplotlib.pyplot as plt
from jaxquad.control import controllers as C
from jaxquad.simulation import rollout as ro, scenarios as scn
from tuning.objective import CostWeights, GainSpace, make_objective

NAMES = ("k_n", "H_n", "k_a", "H_a")
sc = scn.get("circle", wind="persistent", duration=DURATION)
cfg = ro.RolloutConfig(sc, C.super_twisting(), log=False, integrator="euler")
space = GainSpace.build(C.STGains(), NAMES)       # bounds: default / 20 .. default * 20
params = ro.default_params()
key = jax.random.key(0)
train = ro.sample_draws(sc.disturbance, jax.random.fold_in(key, 0), DRAWS)
val = ro.sample_draws(sc.disturbance, jax.random.fold_in(key, 1), VALIDATION)
objective = make_objective(cfg, space, params, CostWeights())   # (theta, draws) -> (cost, metrics)
# the same cost, its rollouts measuring only its own terms (the other metrics come out NaN):
# what the tuner differentiates, since every metric a rollout carries costs tangents too
cost_only = make_objective(cfg, space, params, CostWeights(), measure="cost")

d = C.STGains()
start = C.STGains(**{n: getattr(d, n) * START_SCALE for n in NAMES})
theta0 = space.to_theta(start)
print("start gains:", space.values(space.to_gains(theta0)))
'''),
    md("""
## The gradient, and a check against finite differences

Forward mode (`jax.jacfwd`: one tangent per tuned gain), which compiles faster than reverse
mode and is what the tuner takes for up to 2 gains. For 3 gains or more `jaxquad tune` takes
reverse mode through the long `lax.scan` (checkpointed per control step, unless the stored
steps would pass 2 GB), whose cost does not grow with the number of gains (BENCHMARKS.md
compares the two). The check runs in float64 on a short horizon, where central differences
are accurate to ~1e-9 relative.
"""),
    code('''
with jax.enable_x64(True):
    sc64 = scn.get("circle", wind="persistent", duration=FD_DURATION)
    cfg64 = ro.RolloutConfig(sc64, C.super_twisting(), log=False, integrator="euler")
    space64 = GainSpace.build(C.STGains(), NAMES)
    draws64 = ro.sample_draws(sc64.disturbance, jax.random.key(0), 2)
    # the MSE alone: the saturation and failure terms are 0 on these flights anyway
    obj64 = make_objective(cfg64, space64, ro.default_params(jnp.float64),
                           CostWeights(saturation=0.0, failure=0.0))
    f = jax.jit(lambda th: obj64(th, draws64)[0])
    th = jnp.asarray(space64.to_theta(start), jnp.float64)
    grad = np.asarray(jax.jit(jax.jacfwd(f))(th))
    h = 1e-5
    fd = np.array([(float(f(th.at[i].add(h))) - float(f(th.at[i].add(-h)))) / (2 * h)
                   for i in range(len(NAMES))])
rel = np.abs(grad - fd) / np.abs(fd).max()
for n, g, q, r in zip(NAMES, grad, fd, rel):
    print(f"d cost / d theta_{n:4s}  autodiff {g: .6e}   central diff {q: .6e}   rel.err {r:.1e}")
assert np.all(rel < 1e-5), rel
'''),
    md("""
## The optax loop

One jitted function returns the cost and its gradient over the training draws; optax turns the
gradient into an update of θ. The gains stay inside their bounds whatever θ does.
"""),
    code('''
value_and_grad = jax.jit(lambda th, dr: (cost_only(th, dr)[0],
                                         jax.jacfwd(lambda x: cost_only(x, dr)[0])(th)))
evaluate = jax.jit(objective)
tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.1))
theta, opt_state = theta0, tx.init(theta0)
history = []
t0 = time.perf_counter()
for it in range(ITERATIONS):
    cost, g = value_and_grad(theta, train)  # the cost and gradient at the current gains
    history.append({"iterate": it, "cost": float(cost), **space.values(space.to_gains(theta))})
    print(f"{it:3d}  train cost {float(cost):.3e} m^2  |grad| {float(jnp.linalg.norm(g)):.2e}  "
          + "  ".join(f"{n} {history[-1][n]:.3g}" for n in NAMES))
    updates, opt_state = tx.update(g, opt_state, theta)
    # a fresh host copy: the update carries the gradient's placement over the devices, and a
    # jitted function compiles again for an argument placed otherwise than on its first call
    theta = jnp.asarray(np.asarray(optax.apply_updates(theta, updates)))
cost = float(value_and_grad(theta, train)[0])  # and at the gains the last update gave
history.append({"iterate": ITERATIONS, "cost": cost, **space.values(space.to_gains(theta))})
print(f"{ITERATIONS:3d}  train cost {cost:.3e} m^2  (the tuned gains)")
print(f"{ITERATIONS} iterations in {time.perf_counter() - t0:.1f} s (the first one compiles)")
tuned = space.to_gains(theta)
'''),
    code('''
fig, axs = plt.subplots(1, 2, figsize=(10, 3.2))
it = [h["iterate"] for h in history]  # each cost beside the gains it was computed at
axs[0].semilogy(it, [h["cost"] for h in history], "o-")
axs[0].set_xlabel("iterate (updates made)"); axs[0].set_ylabel("training cost (m²)")
for n in NAMES:
    axs[1].plot(it, [h[n] / getattr(d, n) for h in history], "o-", label=n)
axs[1].set_xlabel("iterate (updates made)"); axs[1].set_ylabel("gain / default gain (-)")
axs[1].legend()
fig.tight_layout()
'''),
    md("""
## Before and after, on held-out draws

Validation draws come from another key than the training draws: the improvement must hold on
disturbances the tuner never saw.
"""),
    code('''
c0, m0 = evaluate(theta0, val)
c1, m1 = evaluate(theta, val)
print(f"held-out RMSE: start {np.asarray(m0.rmse_m).mean() * 100:.3f} cm -> "
      f"tuned {np.asarray(m1.rmse_m).mean() * 100:.3f} cm  (cost {float(c0):.3e} -> {float(c1):.3e})")
assert float(c1) < float(c0)

# the integrator the gains were tuned with (one program for both flights)
before = ro.simulate(sc, "st", space.to_gains(theta0), key=jax.random.key(123), integrator="euler")
after = ro.simulate(sc, "st", tuned, key=jax.random.key(123), integrator="euler")
fig, ax = plt.subplots(figsize=(8, 3.2))
for lab, r in (("start gains", before), ("tuned gains", after)):
    e = np.linalg.norm(np.asarray(r.log.p - r.log.ref.p), axis=-1) * 100
    ax.plot(np.asarray(r.log.t), e, lw=1, label=f"{lab}: RMSE {float(r.metrics.rmse_m) * 100:.2f} cm")
ax.set_xlabel("time (s)"); ax.set_ylabel("|p - p_d| (cm)"); ax.legend()
ax.set_title("one held-out draw of the persistent wind, before and after tuning");
'''),
    md("""
The packaged loop adds validation-based early stopping, skipped non-finite updates, atomic
checkpoints with exact resume and the output files:

```bash
jaxquad tune tuning/configs/circle-wind.toml --out out/tuned
jaxquad simulate circle --wind persistent --gains out/tuned/gains.json --out out/check
```

## Tuning for robustness

The gains above were tuned on the nominal vehicle with exact measurements. A real vehicle's
mass and inertia are known only approximately, and its controller sees noisy, delayed
measurements. Gains tuned on the nominal world can exploit its perfection: high gains that
track it closely amplify sensor noise and lose stability under latency.

A tuning config's `[uncertainty]` and `[sensing]` tables (the Monte Carlo study's own, see
`03-monte-carlo`) make every training and validation draw a flight of a perturbed vehicle on
noisy, delayed measurements, so the tuner minimises the cost over that world instead.
`[verify]` ends the run with a study of the default and the tuned gains on held-out draws of
the same world. `tune.truncate_s` follows each gain's effect through windows of that many
seconds only: under sensing noise the exact gradient of a long flight overflows.

The config below is `tuning/configs/robust.toml` at a smaller size. It is tuned twice: as it is
(*robust*), and without its `[uncertainty]`, `[sensing]` and `[verify]` tables and its window
(*nominal*: the same scenarios, winds, draws, optimizer and cost).
"""),
    code('''
from IPython.display import Image, display
from tuning import config as tuning_config
from tuning.loop import cached_tuner, run as tune, verify

ROBUST = {
    "scenarios": [{"name": "circle", "wind": "persistent"},
                  {"name": "lemniscate", "wind": "persistent"}][:ROBUST_SCENARIOS],
    "controller": "st", "duration": ROBUST_DURATION, "iterations": ROBUST_ITERATIONS,
    "draws": {"train": ROBUST_DRAWS, "validation": 2 * ROBUST_DRAWS, "seed": 0},
    "optimizer": {"name": "adam", "learning_rate": 0.05},
    "tune": {"gains": ["k_n", "k_a", "H_n", "H_a"], "checkpoint_every": 10,
             "truncate_s": 0.75},
    "cost": {"position": 1.0},
    "uncertainty": {"mass": 0.1, "inertia": 0.2},       # +-10 % mass, +-20 % inertia
    "sensing": {"position": 0.002, "velocity": 0.01,    # 2 mm, 1 cm/s noise
                "latency": 0, "latency_max": 1},        # 0-1 control steps of delay
    "verify": {"draws": VERIFY_DRAWS},
}
# the nominal world: the same config without the tables that make the robust one, and with
# the exact gradient (the window is for noisy flights)
NOMINAL = {k: v for k, v in ROBUST.items() if k not in ("uncertainty", "sensing", "verify")}
NOMINAL["tune"] = {k: v for k, v in ROBUST["tune"].items() if k != "truncate_s"}
robust_cfg = tuning_config.from_dict(ROBUST)
robust = tune(robust_cfg, OUT / "robust", progress=False)   # gains.json, verify/, ...
nominal = tune(tuning_config.from_dict(NOMINAL), progress=False)
print(f"{'gains':14s} " + " ".join(f"{n:>7s}" for n in robust["initial"]))
for label, g in (("default", robust["initial"]), ("robust-tuned", robust["tuned"]),
                 ("nominal-tuned", nominal["tuned"])):
    print(f"{label:14s} " + " ".join(f"{v:7.3g}" for v in g.values()))
'''),
    md("""
## Verification on held-out draws of the uncertain world

The robust run's `[verify]` flew the default and the robust-tuned gains on its held-out draws
(`verify_study`: from the seed `verify_seed(draws.seed)`, under the robust config's
uncertainty). `tuning.loop.verify` with the robust config's tuner flies the nominal-tuned gains
on exactly those draws, as `benchmarks/robust_numbers.py` does at full size: the default gains'
numbers of the two verifications are then the same.
"""),
    code('''
# the robust config's tuner: its flights and config make the verification studies' draws
nominal["verify"] = verify(cached_tuner(robust_cfg), nominal, OUT / "nominal")
cm = lambda x: "-" if x is None else f"{x * 100:.3f}"
print(f"held-out RMSE over {VERIFY_DRAWS} draws per scenario of the uncertain world "
      "(mean and p95 over the draws that did not fail)")
print(f"{'scenario':12s} {'gains':14s} {'mean (cm)':>10s} {'p95 (cm)':>10s} {'success':>8s}")
for name, r in robust["verify"]["scenarios"].items():
    n = nominal["verify"]["scenarios"][name]
    assert n["initial"] == r["initial"], name  # the same draws, the same default gains
    for label, row in (("default", r["initial"]), ("robust-tuned", r["tuned"]),
                       ("nominal-tuned", n["tuned"])):
        print(f"{name:12s} {label:14s} {cm(row['mean_rmse_m']):>10s} "
              f"{cm(row['p95_rmse_m']):>10s} {row['success_rate']:8.3f}")
'''),
    md("""
The verification figure, `DIR/verify/rmse.png` of each run: per scenario the empirical CDF of
the held-out RMSE of the default gains ("initial") and the tuned ones. A failed draw counts in
the denominator, so a curve with failures stays below 1. First the robust run's, then the
nominal-tuned gains' on the same draws.
"""),
    code('''
for run_name in ("robust", "nominal"):
    print(f"{run_name}-tuned gains against the defaults:")
    display(Image(filename=str(OUT / run_name / "verify" / "rmse.png")))
'''),
    md("""
Robust tuning buys gains that hold up in the world they will fly in. Tuned on the nominal
world, the tuner raises the gains: they track the perfect vehicle best, but under the sensing
noise and latency they amplify the noise, and at full size a part of the held-out flights is
lost. Tuned under the uncertainty, it lowers them instead, and the held-out RMSE falls well
below the defaults' with every flight kept. BENCHMARKS.md ("Robust tuning") has the full-size
numbers:

```bash
jaxquad tune tuning/configs/robust.toml --out out/robust
python benchmarks/robust_numbers.py --robust out/robust
```
"""),
]

# --------------------------------------------------------------------------------------------
ERRATA = [
    md("""
# 04 · Paper errata: where the printed equations must not be copied

docs/errata.md lists the corrections. Two are shown here by simulation:

* **(a, b) the attitude surface.** The printed `s_a = e_Ω + k_a e_R` with `e_Ω = −(Ω − Ω_d)`
  and `e_R = Skew(R R_dᵀ)^∨` gives `Ω − Ω_d = k_a e_R` on the surface: the error *grows*. Kept
  as `super_twisting(surface="paper")` so that it can be seen to fail; the default uses Lee's
  body-frame errors `e_R = ½(R_dᵀR − RᵀR_d)^∨`, `e_Ω = Ω − RᵀR_dΩ_d`.
* **(c) the guidance frame's heading.** Eq. (13), `f_g = n_g × e1 / |n_g × e1|`, is
  perpendicular to e1: at hover the vehicle would face east (a 90° yaw offset), contradicting the
  text. jaxquad builds `b_g = n_g × h / |n_g × h|`, `f_g = b_g × n_g` from a heading h — the path
  tangent by default, as the experiments show.
"""),
    code(SETUP + '''
DURATION = 3.0 if SMALL else 6.0        # s, the attitude-error experiment
CIRCLE_DURATION = 15.0 if SMALL else 50.0
INITIAL_ERROR_DEG = 15.0
'''),
    code('''
import numpy as np
import jax, jax.numpy as jnp
import matplotlib.pyplot as plt
from jaxquad.control import controllers as C, guidance
from jaxquad.simulation import rollout, scenarios
from jaxquad.math import so3
from jaxquad.io import plots
plots.style()  # jaxquad's figure style

# Hover without wind, starting with a 15 deg roll error (the test of the claim).
sc = scenarios.get("hover-fan", wind="none", duration=DURATION)
sc = sc.replace(initial_attitude_error=(np.radians(INITIAL_ERROR_DEG), 0.0, 0.0), transient=0.0)
runs = {"corrected (default)": rollout.simulate(sc, C.super_twisting(surface="corrected")),
        "printed eq. 27, literal": rollout.simulate(sc, C.super_twisting(surface="paper"))}

def attitude_error_deg(log):
    """Angle of R R_d^T, deg."""
    angle = jax.vmap(lambda R, R_d: so3.rotation_angle(so3.matmulT(R, R_d)))
    return np.degrees(np.asarray(angle(log.R, log.R_d)))

fig, ax = plt.subplots(figsize=(8, 3.5))
for lab, r in runs.items():
    a, t = attitude_error_deg(r.log), np.asarray(r.log.t)
    fail = ""
    if bool(r.metrics.failed):  # a failed run is frozen at its last finite state: cut it there
        keep = t <= float(r.metrics.fail_time)
        a, t = a[keep], t[keep]
        fail = f", failed (tilt > 90 deg) at {float(r.metrics.fail_time):.2f} s"
    ax.plot(t, a, lw=1.2, label=f"{lab}: max {a.max():.0f} deg{fail}")
ax.set_xlabel("time (s)"); ax.set_ylabel("angle of R R_dᵀ (deg)"); ax.legend()
ax.set_title(f"attitude error from a {INITIAL_ERROR_DEG:.0f} deg initial roll error");
'''),
    code('''
a_good = attitude_error_deg(runs["corrected (default)"].log)
a_bad = attitude_error_deg(runs["printed eq. 27, literal"].log)
print(f"corrected: {a_good[0]:.1f} deg -> {a_good[-1]:.3f} deg")
print(f"literal:   {a_bad[0]:.1f} deg -> max {a_bad.max():.1f} deg, "
      f"failed: {bool(runs['printed eq. 27, literal'].metrics.failed)}")
assert a_good[-1] < 1.0 and (a_bad.max() > 90 or bool(runs["printed eq. 27, literal"].metrics.failed))
'''),
    md("""
Why: on the printed surface `s_a = 0` means `−(Ω − Ω_d) + k_a e_R = 0`, i.e. the body rate
*adds* `k_a e_R` to the error's own direction (positive feedback), and `e_R` is an inertial-frame
vector compared with the body-frame rate. With Lee's errors, on `s_a = 0`,
`de_R/dt = −k_a C e_R`, `C = ½(tr(RᵀR_d) I − RᵀR_d)`. Along the rotation axis `C e_R = cos θ e_R`,
and the angle itself obeys `dθ/dt = −k_a sin θ`: it decays from any error below 180° (from
above 90°, `|e_R| = sin θ` first grows while θ comes down).

## The guidance frame's heading
"""),
    code('''
g = 9.81
u_n = jnp.zeros(3)                       # hover: no commanded acceleration
n_g = (g * jnp.array([0.0, 0, 1]) - u_n) / g   # = e3 (thrust axis, down in NED)
e1 = jnp.array([1.0, 0, 0])
f_literal = np.cross(n_g, e1) / np.linalg.norm(np.cross(n_g, e1))   # eq. (13) as printed
R_fixed = guidance.guidance_frame(u_n, jnp.asarray(g), e1)          # jaxquad, heading e1
print("eq. (13) literal forward axis at hover:", np.round(f_literal, 3),
      f"-> yaw {np.degrees(np.arctan2(f_literal[1], f_literal[0])):.0f} deg (faces east)")
print("jaxquad forward axis f_g with heading e1:", np.round(np.asarray(R_fixed)[:, 0], 3),
      "-> yaw 0 deg; det R_d =", round(float(np.linalg.det(np.asarray(R_fixed))), 6))
'''),
    md("""
On the circle, the heading is the path tangent `h = v_d / |v_d|` (blending into the reference
yaw at hover), so the yaw turns with the path as in the paper's Figs. 12 and 17; with
`heading="fixed"` the vehicle keeps the reference yaw and flies the circle sideways.
"""),
    code('''
from jaxquad.studies.figures import (break_wraps)  # no vertical line where the angle wraps at +-180 deg

fig, ax = plt.subplots(figsize=(8, 3.5))
for heading, style in (("tangent", {"lw": 1.5}), ("fixed", {"lw": 1.5, "ls": "--"})):
    r = rollout.simulate("circle", C.super_twisting(heading=heading), duration=CIRCLE_DURATION)
    t, yaw = np.asarray(r.log.t), np.degrees(np.asarray(r.log.yaw))
    print(f"heading={heading:8s} RMSE {float(r.metrics.rmse_m) * 100:.3f} cm, "
          f"max yaw deviation from the path tangent {float(r.metrics.heading_error_max_deg):.1f} deg")
    ax.plot(*break_wraps(t, yaw), label=f'heading="{heading}"', **style)
v = np.asarray(r.log.ref.v)
ax.plot(*break_wraps(t, np.degrees(np.arctan2(v[:, 1], v[:, 0]))), "k:", lw=1,
        label="path tangent")
ax.set_xlabel("time (s)"); ax.set_ylabel("yaw ψ (deg, wrapped)"); ax.legend()
ax.set_ylim(-190, 190); ax.set_yticks([-180, -90, 0, 90, 180]);
'''),
]

# --------------------------------------------------------------------------------------------
MONTE_CARLO = [
    md("""
# 03 · Monte Carlo robustness studies

A single flight says little about robustness. A *study* flies every controller through N random
draws — disturbance (wind phases, gust times), vehicle-parameter errors, sensor noise, latency,
initial offsets — with common random numbers (all controllers see the same draws) and
reproducible draws (draw i comes from `fold_in(key(seed), i)`). It is one jitted, vmapped
function per controller over chunks of draws, so thousands of 30 s flights take minutes.

`jaxquad.studies.montecarlo.run_study` is the library call; `jaxquad montecarlo CONFIG.toml --out DIR`
the command line (configs in `jaxquad/configs/montecarlo/`). This notebook tunes the ST gains
by gradient (as in notebook 02), then runs one study of the default ST gains, the tuned ones
and the PD baseline, and looks at its outputs.
"""),
    code(SETUP + '''
from pathlib import Path
DURATION = 5.0 if SMALL else 30.0        # s per flight
DRAWS = 16 if SMALL else 1000            # random draws per controller
TUNE_ITERATIONS = 3 if SMALL else 30     # optimizer steps for the tuned gains
TUNE_DRAWS = 2 if SMALL else 8           # training draws of the tuner
# the tuner's flights: the study's circle, 20 s (the small run: the test suite's tuning flights)
TUNE_SCENARIO, TUNE_DURATION = ("sim-wind", 0.5) if SMALL else ("circle", 20.0)
BASELINES = [] if SMALL else ["pd"]     # the PD baseline too (skipped in the small run)
OUT = Path(os.environ.get("JAXQUAD_NB_OUT", "out/notebook-03"))  # study outputs
'''),
    code("""
import numpy as np
import matplotlib.pyplot as plt
from IPython.display import Image, display
from jaxquad.io import plots
from jaxquad.studies import montecarlo
from tuning import config as tuning_config
from tuning.loop import run as tune
plots.style()
"""),
    md("""
## Tuned gains

`tuning.loop.run` is what `jaxquad tune` runs: Adam on the mean position MSE over a few
training draws of the persistent wind, keeping the gains with the best validation cost. It
writes `gains.json`, which a study can name as it is.
"""),
    code("""
cfg = tuning_config.from_dict({
    "scenario": TUNE_SCENARIO, "wind": "persistent", "duration": TUNE_DURATION,
    "iterations": TUNE_ITERATIONS,
    "draws": {"train": TUNE_DRAWS, "validation": TUNE_DRAWS, "seed": 1},
    "tune": {"validate_every": 1, "patience": 5},
})
result = tune(cfg, OUT / "tune", progress=False)
print("initial:", {k: round(v, 3) for k, v in result["initial"].items()})
print("tuned:  ", {k: round(v, 3) for k, v in result["tuned"].items()})
print("tuner's validation RMSE (cm): {:.3f} -> {:.3f}".format(
    result["validation"]["initial_rmse_m"] * 100, result["validation"]["tuned_rmse_m"] * 100))
"""),
    md("""
## The study

The tuned gains were fitted on a handful of draws of the nominal vehicle; the study flies them
through draws they never saw, with parameter errors, sensor noise, latency and initial offsets
they were not tuned for. Whether tuning on the nominal vehicle pays off under such errors is
exactly what a study answers.
"""),
    code("""
study = {
    "scenario": "circle", "wind": "persistent", "duration": DURATION,
    "draws": DRAWS, "seed": 0, "integrator": "euler", "chunk": min(DRAWS, 256),
    "controllers": [{"name": "st", "label": "st-default"},
                    {"name": "st", "label": "st-tuned", "gains": str(OUT / "tune" / "gains.json")},
                    *({"name": b, "label": b} for b in BASELINES)],
    "uncertainty": {"mass": 0.1, "inertia": 0.2},         # +-10 % mass, +-20 % inertia, uniform
    "sensing": {"position": 0.002, "latency": 0, "latency_max": 1},  # 2 mm noise, 0-5 ms lag
    "initial": {"position": 0.1},                         # +-10 cm initial offset per axis
}
summary = montecarlo.run_study(study, out=OUT / "study")

print(f"{summary['draws']} draws, {summary['scenario']} + {summary['wind']} wind, "
      f"{summary['duration_s']} s; RMSE and max error after the transient, cm")
print(f"{'controller':12s} {'RMSE mean':>10s} {'p50':>8s} {'p95':>8s} {'p99':>8s} "
      f"{'max err p95':>12s} {'success':>8s}")
cm = lambda v: f"{v * 100:8.3f}" if v is not None else "       -"
for name, c in summary["controllers"].items():
    r, x = c["rmse_m"], c["max_error_m"]
    print(f"{name:12s} {cm(r['mean']):>10s} {cm(r['p50'])} {cm(r['p95'])} {cm(r['p99'])} "
          f"{cm(x['p95']):>12s} {c['success_rate'] * 100:7.1f}%")
assert summary["draws"] == DRAWS and summary["controllers"]["st-default"]["success_rate"] == 1.0
for c in summary["controllers"].values():  # quantiles in order where any draw flew
    if c["success_rate"] > 0:
        assert c["rmse_m"]["p50"] <= c["rmse_m"]["p95"] <= c["rmse_m"]["p99"]
"""),
    md("""
The tuned gains were tuned on exact measurements of the nominal vehicle; the study adds 2 mm
position noise, up to 5 ms of latency, ±10 % mass, ±20 % inertia and ±10 cm initial offsets.
Gains tuned for one world can fly worse than the defaults in another (BENCHMARKS.md, Monte
Carlo): gains meant for such conditions should be tuned over such draws, and checked here.

## The study's plots

With `out`, a study writes `summary.json`, `draws.npz` (every draw's metrics and random
quantities) and three figures: the ECDF of the RMSE, the tracking-error envelope (median and
p5–p95 over draws), and the RMSE against each uncertain parameter.
"""),
    code("""
print(sorted(p.name for p in (OUT / "study").iterdir()))
for name in ("ecdf_rmse.png", "error_envelope.png", "rmse_vs_params.png"):
    display(Image(filename=str(OUT / "study" / name)))
"""),
    code("""
# draws.npz has one row per draw: make any plot of your own from it.
with np.load(OUT / "study" / "draws.npz") as z:
    print(sorted(z.files)[:12], "...")
    others = ["st-tuned", *BASELINES]
    rmse = {c: z[f"{c}/rmse_m"] * 100 for c in ["st-default", *others]}
    ok = ~np.any([z[f"{c}/failed"].astype(bool) for c in rmse], axis=0)
fig, axs = plt.subplots(1, len(others), figsize=(5 * len(others), 4), squeeze=False)
for ax, other in zip(axs[0], others):
    a, b = rmse["st-default"][ok], rmse[other][ok]
    ax.scatter(a, b, s=8, alpha=0.6)
    lim = [0, max(a.max(), b.max()) * 1.05]
    ax.plot(lim, lim, "k--", lw=1, label="equal")
    ax.set_xlabel("st-default RMSE (cm)"); ax.set_ylabel(f"{other} RMSE (cm)"); ax.legend()
    ax.set_title(f"{other} worse on {np.mean(b > a) * 100:.0f} % of the same draws", loc="left")
fig.suptitle("common random numbers: every controller flew the same draws")
fig.tight_layout()
"""),
    md("""
A full-size study from the command line (configs in `jaxquad/configs/montecarlo/`):

```bash
jaxquad montecarlo jaxquad/configs/montecarlo/circle-robustness.toml --out out/mc
```
"""),
]

# --------------------------------------------------------------------------------------------
IDENTIFY_AND_TUNE = [
    md("""
# 05 · Closing the loop: identify a vehicle, tune on the fit, fly the truth

Gains tuned in simulation are only as good as the simulated vehicle. This notebook runs the
whole sim-to-real loop on a vehicle whose parameters it pretends not to know:

1. a flight log of the *hidden* vehicle (heavier, another inertia, more drag, and motors with a
   30 ms lag where the nominal AR.Drone 2.0 model has ideal ones), recorded with
   motion-capture noise;
2. `identify`: the vehicle's parameters fitted to the log, starting from the nominal model;
3. the ST gains tuned on the identified vehicle, and for comparison on the nominal one, with
   the same config (`tuning/configs/closing-the-loop.toml`);
4. every gain set flown on the hidden vehicle, on held-out draws of the persistent wind.

`benchmarks/closing_the_loop.py` runs the same steps at full size, with the gains tuned on the
hidden vehicle itself as the reference (BENCHMARKS.md, "Closing the loop").
"""),
    code(SETUP + '''
from pathlib import Path
LOG_S = 10.0 if SMALL else 60.0        # s of recorded flight
TUNE_DURATION = 2.0 if SMALL else 20.0  # s per tuning flight
TUNE_DRAWS = 2 if SMALL else 32         # training draws per scenario (validation: twice that)
ITERATIONS = 3 if SMALL else 60         # optimizer steps
VERIFY_DRAWS = 8 if SMALL else 256      # held-out draws per scenario on the hidden vehicle
OUT = Path(os.environ.get("JAXQUAD_NB_OUT", "out/notebook-05"))  # vehicle.toml, studies
'''),
    code("""
import dataclasses
import numpy as np
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import tuning
from jaxquad.io import files, plots, schema
from jaxquad.model.params import ardrone2
from jaxquad.model.vehicles import vehicle_record, vehicle_to_toml
from jaxquad.studies import identify as idf, montecarlo
from jaxquad.cli.identify import fit_figure
from tuning import config as tuning_config
from tuning.loop import cached_tuner, run as tune, verify_study
plots.style()
CONFIG = Path(tuning.__file__).parent / "configs" / "closing-the-loop.toml"
"""),
    md("""
## The hidden vehicle and its log

`recorded_flight` flies the ST with the vehicle's own default gains through a lemniscate and
then straight legs between waypoints (two segments, no wind), and records what a motion-capture
system would: positions, velocities, attitudes and body rates with Gaussian noise, and the
rotor thrusts commanded. Here the log stands in for a real flight: from now on only the log
and the nominal model are used, until the verification.
"""),
    code("""
NOMINAL = ardrone2()
HIDDEN = NOMINAL.scaled(mass=1.1, inertia=jnp.diag(jnp.array([1.15, 0.9, 1.2])),
                        drag_area=1.4).replace(motor_tau=0.03)
log = idf.recorded_flight(HIDDEN, LOG_S, noise=idf.Noise(), seed=0)
print(f"{len(log.t)} samples at {float(log.t[1] - log.t[0]) * 1e3:.0f} ms, "
      f"{float(log.t[-1] - log.t[0]):.1f} s; noise: {idf.Noise()}")
"""),
    md("""
## Identification

`identify` cuts the log into 0.5 s windows, flies the simulator's own dynamics from each
window's logged start on the logged rotor commands, and fits the vehicle fields (as factors on
the starting vehicle) plus a constant wind and gyro biases by weighted least squares. The
curvature at the optimum gives each field's standard error; a field the flight cannot tell
apart is reported as poorly determined, with the reason.
"""),
    code("""
fit = idf.identify(log, NOMINAL, idf.Settings())

def diag(p, name):
    v = np.asarray(getattr(p, name), dtype=np.float64)
    return np.diag(v) if name == "inertia" else np.atleast_1d(v)

print(f"{'field':14s} {'nominal':>11s} {'estimate':>11s} {'std err':>10s} {'truth':>11s} {'error':>8s}")
for name, est in fit.estimates.items():
    se, start, true = np.atleast_1d(fit.standard_errors[name]), diag(NOMINAL, name), diag(HIDDEN, name)
    for i, e in enumerate(np.atleast_1d(est)):
        label = f"{name}.{'xyz'[i]}" if np.size(est) > 1 else name
        print(f"{label:14s} {start[i]:11.5g} {e:11.5g} {se[i]:10.3g} {true[i]:11.5g} "
              f"{(e - true[i]) / true[i] * 100:7.2f}%")
for name, why in fit.poorly_determined.items():
    print(f"poorly determined: {name}: {why}")
print("wind (NED, m/s):", np.round(np.asarray(fit.wind), 4), " gyro bias (rad/s):",
      np.round(np.asarray(fit.gyro_bias), 5))
"""),
    md("""
Measured against fitted: each window of the model (lines) flown from its logged start on the
logged commands, over the log (dots). The figure is `fit.png` of `jaxquad identify`.
"""),
    code("""
fig = fit_figure(log, fit)
plt.show()
"""),
    md("""
## Gains tuned on the fit, and on the nominal vehicle

The identified vehicle goes to a vehicle file, as `jaxquad identify LOG --out DIR` writes
`DIR/vehicle.toml`, and the tuner takes it in place of the config's vehicle, as
`jaxquad tune tuning/configs/closing-the-loop.toml --vehicle DIR/vehicle.toml` does. The config:
the circle and the lemniscate in the persistent wind, a position-MSE cost with a chattering
term that keeps the gains off the motor lag's stability edge (its comment says why).
"""),
    code("""
OUT.mkdir(parents=True, exist_ok=True)
files.write_text(OUT / "vehicle.toml", vehicle_to_toml(fit.params, preset="identified from the log"))

def config(vehicle, verify_draws=0):
    \"\"\"closing-the-loop.toml for `vehicle` (a preset, a vehicle file or a table); [verify]
    off unless asked (the tuned gains are verified on the hidden vehicle below).\"\"\"
    data = schema.read_toml(CONFIG)
    data.update(vehicle=vehicle, verify={"draws": verify_draws})
    if SMALL:  # the test suite's size: short flights, few draws, a few iterations
        data.update(duration=TUNE_DURATION, iterations=ITERATIONS)
        data["draws"].update(train=TUNE_DRAWS, validation=2 * TUNE_DRAWS)
        data["tune"].update(validate_every=1)
    return tuning_config.from_dict(data)

runs = {"identified": tune(config(str(OUT / "vehicle.toml")), progress=False),
        "nominal": tune(config("ardrone2"), progress=False)}
for name, r in runs.items():
    v = r["validation"]
    print(f"tuned on the {name} vehicle: "
          + ", ".join(f"{k} {r['initial'][k]:.3g} -> {x:.3g}" for k, x in r["tuned"].items())
          + f"; validation RMSE {v['initial_rmse_m'] * 100:.4f} -> {v['tuned_rmse_m'] * 100:.4f} cm"
          " (on that vehicle)")
"""),
    md("""
The ST's default gains depend on the vehicle (`controllers.vehicle_gains`): with 30 ms motors
the attitude slope `k_a` is raised and `H_a` lowered, so the identified vehicle's defaults are
already another start than the nominal's.

## Verification on the hidden vehicle

The tuner's verification study, built for the hidden vehicle (`verify_study`: held-out draws
from the seed `verify_seed(draws.seed)`), flies four gain sets on the same draws: the defaults
and the tuned gains of each vehicle model. The controller's thrust and torque laws use the
hidden vehicle's mass and inertia here: the gain sets differ in their gains only.
"""),
    code("""
truth = cached_tuner(config(vehicle_record(HIDDEN), verify_draws=VERIFY_DRAWS))
gain_sets = {"defaults, nominal": runs["nominal"]["initial"],
             "tuned on nominal": runs["nominal"]["tuned"],
             "defaults, identified": runs["identified"]["initial"],
             "tuned on identified": runs["identified"]["tuned"]}
summaries = {}
for flight in truth.flights:
    study = verify_study(truth, flight, runs["identified"])
    study = dataclasses.replace(study, controllers=tuple(
        montecarlo.ControllerSpec("st", label, None, dict(g)) for label, g in gain_sets.items()))
    name = flight.entry["name"]
    summaries[name] = montecarlo.run_study(study, OUT / "verify" / name)

cm = lambda x: "-" if x is None else f"{x * 100:.4f}"
print(f"on the hidden vehicle, {VERIFY_DRAWS} held-out draws per scenario: "
      "RMSE mean / p95 (cm) / success rate")
for label in gain_sets:
    cells = [f"{cm(c['rmse_m']['mean'])} / {cm(c['rmse_m']['p95'])} / {c['success_rate']:.3f}"
             for c in (s["controllers"][label] for s in summaries.values())]
    print(f"{label:22s} " + "   ".join(f"{n}: {c}" for n, c in zip(summaries, cells)))
"""),
    code("""
# every draw's RMSE: the empirical CDF of each gain set (a failed draw counts in the
# denominator, so a curve with failures stays below 1)
fig, axs = plt.subplots(1, len(summaries), figsize=(6 * len(summaries), 3.8), squeeze=False)
for ax, name in zip(axs[0], summaries):
    with np.load(OUT / "verify" / name / "draws.npz") as z:
        for label in gain_sets:
            rmse, failed = z[f"{label}/rmse_m"], z[f"{label}/failed"].astype(bool)
            x = np.sort(rmse[~failed & np.isfinite(rmse)]) * 100
            if x.size:
                ax.step(x, np.arange(1, x.size + 1) / rmse.size, where="post", label=label)
    ax.set_xscale("log"); ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("position RMSE on the hidden vehicle (cm)")
    ax.set_title(name); ax.grid(True, alpha=0.3)
axs[0][0].set_ylabel("fraction of draws"); axs[0][0].legend(fontsize=8, loc="lower right")
fig.tight_layout()
"""),
    md("""
The nominal model's gains are tuned for ideal motors: on the hidden vehicle's 30 ms lag the
attitude loop oscillates, and at full size a part of the draws is lost. Gains tuned on the
identified vehicle fly it as the fit predicted. The full-size numbers, with the gains tuned on
the hidden vehicle itself as the reference:

```bash
python benchmarks/closing_the_loop.py
```
"""),
]


NOTEBOOKS = {
    "01-quickstart.ipynb": QUICKSTART,
    "02-gain-tuning.ipynb": TUNING,
    "03-monte-carlo.ipynb": MONTE_CARLO,
    "04-paper-errata.ipynb": ERRATA,
    "05-identify-and-tune.ipynb": IDENTIFY_AND_TUNE,
}


def build(name: str, cells) -> nbformat.NotebookNode:
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    for i, c in enumerate(nb.cells):  # deterministic ids: regenerating gives no diff
        c["id"] = f"{Path(name).stem[:2]}-{i:02d}"
    nbformat.validate(nb)
    return nb


def main() -> None:
    for name, cells in NOTEBOOKS.items():
        nbformat.write(build(name, cells), HERE / name)
        print("wrote", HERE / name)


if __name__ == "__main__":
    main()
