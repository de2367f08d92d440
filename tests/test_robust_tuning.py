"""Robust tuning: the tuner's draws are the Monte Carlo study's (one schema, one sampler), its
objective flies several scenarios under that uncertainty, and [verify] ends the run with a study
of the initial and the tuned gains on held-out draws."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.cli import main
from jaxquad.studies import montecarlo as mc
from tuning import config as tc
from tuning import loop
from tuning.loop import Tuner

# Every part of the study's uncertainty on: parameter errors, noise, latency 0-1 steps, offsets.
WORLD = {"uncertainty": {"mass": 0.1, "inertia": 0.2},
         "sensing": {"position": 0.002, "velocity": 0.01, "latency": 0, "latency_max": 1},
         "initial": {"position": 0.01, "attitude": 0.02}}


def test_the_tuner_reads_the_study_tables_with_their_defaults_and_checks():
    """[uncertainty], [sensing], [initial] are the study's own tables: the same keys, the same
    defaults, the same normalised values."""
    for t in tc.UNCERTAINTY_TABLES:
        assert tc.SCHEMA[t] is mc.SCHEMA[t]
    doc = {"scenario": "circle", "duration": 1.0, **WORLD}
    cfg = tc.from_dict(doc)
    study = mc.from_dict({"scenario": "circle", "duration": 1.0, **WORLD})
    for t in tc.UNCERTAINTY_TABLES:
        assert cfg[t] == study[t]
    # defaults: no uncertainty at all (the study's zeros), one scenario of weight 1
    plain = tc.from_dict({})
    assert plain["sensing"] == mc.from_dict({})["sensing"]
    assert plain.scenarios() == [{"name": "circle", "wind": None, "weight": 1.0,
                                  "duration": 30.0}]
    assert plain["verify"]["draws"] == 0


def test_draws_are_the_study_sampler_with_the_tuners_keys():
    """Training draw i is the study's draw i of the base key fold_in(key(seed), 0): a study
    whose key(seed) is that key draws the same factors, latency and offsets; validation's and
    verification's draws are others."""
    seed = 2
    tuner = Tuner(tc.from_dict({"scenario": "circle", "duration": 0.5,
                                "draws": {"train": 4, "validation": 4, "seed": seed}, **WORLD}))
    hi, lo = (int(x) for x in jax.random.key_data(jax.random.fold_in(jax.random.key(seed), 0)))
    assert hi < 2 ** 31  # for this seed, that key is key(a 63-bit seed)
    study = tc.from_dict({"scenario": "circle", "duration": 0.5, **WORLD}).study(
        tuner.flights[0].entry, seed=(hi << 32) | lo)
    train = tuner.train_draws[0].info
    for i in range(4):
        _, info, _ = mc.sample_study_draw(study, jnp.int32(i))
        np.testing.assert_array_equal(train.factors["inertia"][i], info.factors["inertia"])
        np.testing.assert_array_equal(train.p0_offset[i], info.p0_offset)
        assert int(train.latency[i]) == int(info.latency)
    val = tuner.val_draws[0].info
    assert not np.any(np.asarray(val.factors["mass"]) == np.asarray(train.factors["mass"]))
    held_out = tc.from_dict({"scenario": "circle", "duration": 0.5, **WORLD}).study(
        tuner.flights[0].entry, seed=loop.verify_seed(seed))
    v = [float(mc.sample_study_draw(held_out, jnp.int32(i))[1].factors["mass"])
         for i in range(4)]
    assert not set(v) & set(np.asarray(train.factors["mass"]).tolist())
    # the draws fly the perturbed plant: masses spread over +- 10 %, latencies 0 and 1 both
    m = np.asarray(train.factors["mass"])
    assert np.all(np.abs(m - 1) <= 0.1) and np.ptp(m) > 0.02
    assert set(np.asarray(train.latency).tolist()) <= {0, 1}
    # ... each flown as the sensing draw's command delay, whole control steps
    delay = np.asarray(tuner.train_draws[0].draw.sensing.delay)
    np.testing.assert_allclose(delay[:, 2], np.asarray(train.latency) * 5e-3, rtol=1e-6)
    assert np.all(delay[:, :2] == 0)


def test_a_truncated_gradient_stays_finite_where_the_flight_amplifies_noise():
    """Under sensing noise the closed loop amplifies a perturbation over the flight, so the
    exact gradient of a long flight grows beyond float32; tune.truncate_s = 1 follows each
    gain's effect through 1 s windows (200 control steps) and the gradient stays finite and
    of the cost's own order."""
    tuner = Tuner(tc.from_dict({"scenario": "circle", "wind": "persistent", "duration": 15.0,
                                "draws": {"train": 2, "validation": 2},
                                "tune": {"gains": ["k_n", "k_a", "H_n", "H_a"],
                                         "truncate_s": 1.0}, **WORLD}))
    assert tuner.gradient == "reverse"
    assert tuner.flights[0].rollout_cfg.adjoint.truncate == 200
    cost, g = tuner.cost_and_grad(tuner.theta0, tuner.train_draws)
    g = np.asarray(g)
    assert np.isfinite(float(cost)) and np.all(np.isfinite(g)), g
    assert 1e-3 < np.max(np.abs(g)) < 1e2, g


def test_gradient_with_noise_latency_and_mismatch_matches_central_differences_float64(x64):
    """The tuner's own gradient program (reverse mode, checkpointed) vs central differences of
    its objective, float64, 0.5 s flights of the circle in the wind with every part of the
    study's uncertainty on, weighted."""
    cfg = tc.from_dict({"scenarios": [{"name": "circle", "wind": "persistent", "weight": 0.5}],
                        "duration": 0.5, "draws": {"train": 2, "validation": 1, "seed": 1},
                        "cost": {"saturation": 0.0, "failure": 0.0}, **WORLD})
    tuner = Tuner(cfg)
    assert tuner.gradient == "reverse" and tuner.theta0.dtype == jnp.float64
    assert tuner.flights[0].rollout_cfg.sensing is not None  # noise and latency on
    f = jax.jit(lambda th: tuner.objective(th, tuner.train_draws)[0])
    theta = tuner.theta0 + jnp.array([0.1, -0.2, 0.15, 0.05])
    value, g = tuner.cost_and_grad(theta, tuner.train_draws)
    assert float(value) == pytest.approx(float(f(theta)), rel=1e-12)
    g = np.asarray(g)
    h = 1e-5
    fd = np.array([(float(f(theta.at[i].add(h))) - float(f(theta.at[i].add(-h)))) / (2 * h)
                   for i in range(4)])
    rel = np.abs(g - fd) / np.max(np.abs(fd))
    assert np.all(rel < 1e-4), (g, fd, rel)
    assert np.all(g != 0)


@pytest.mark.parametrize("text, word", [
    ('scenarios = ["circle", "mars"]\n', "scenarios[1].name: unknown scenario 'mars'"),
    ('scenarios = [{ name = "circle", weight = 0.0 }]\n', "scenarios[0].weight must be > 0"),
    ('scenarios = [{ name = "circle", weight = -1 }]\n', "scenarios[0].weight must be > 0"),
    ('scenarios = []\n', "scenarios must list at least one scenario"),
    ('scenarios = [{ name = "circle", gust = 1 }]\n', "unknown config key scenarios[0].gust"),
    ('scenarios = [{ name = "circle", wind = "storm" }]\n', "scenarios[0].wind must be one of"),
    ('scenarios = [{ weight = 1.0 }]\n', "scenarios[0].name must be a scenario name"),
    ('scenarios = ["circle", "circle"]\n', "lists 'circle' twice"),
    ('scenarios = [3]\n', "scenarios[0] must be a scenario name or a table"),
    ('scenario = "circle"\nscenarios = ["circle"]\n', "give one of them"),
    ('scenarios = [{ name = "circle", duration = 0.0 }]\n', "scenarios[0].duration must be"),
    ('[sensing]\nbias = 0.1\n', "unknown config key sensing.bias"),
    ('[sensing]\nlatency = 2\nlatency_max = 1\n', "sensing.latency_max (1) must be >="),
    ('[uncertainty]\nmass = 1.5\n', "uncertainty.mass must be a fraction in [0, 1)"),
    ('[initial]\nposition = -0.1\n', "initial.position"),
    ('[verify]\ndraws = -5\n', "verify.draws"),
    ('[verify]\nseed = 1\n', "unknown config key verify.seed"),
])
def test_bad_robust_configs_one_line_exit_2_nothing_written(tmp_path, capsys, text, word):
    p = tmp_path / "c.toml"
    p.write_text(text)
    out = tmp_path / "out"
    assert main(["tune", str(p), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("jaxquad: error:") and word in err, err
    assert not out.exists()


ROBUST = """\
scenarios = ["sim-wind", { name = "hover-fan", weight = 2.0, duration = 1.0 }]
duration = 0.5
iterations = 2
[draws]
train = 2
validation = 2
seed = 4
[tune]
gains = ["k_n", "k_a"]
validate_every = 1
[uncertainty]
mass = 0.1
inertia = 0.2
[sensing]
position = 0.002
velocity = 0.01
latency_max = 1
[verify]
draws = 3
"""


@pytest.mark.thorough  # a tuning run and two verification studies: many compiled programs
def test_tune_with_several_scenarios_and_verify_end_to_end(tmp_path, capsys):
    """jaxquad tune with two weighted scenarios under the study's uncertainty and [verify]:
    gains.json's per-scenario validation and the verification's headline numbers are those of
    verify/SCENARIO/summary.json (controllers initial and tuned, the held-out seed), the figure
    is written, and the tuned gains are what the study flew as "tuned"."""
    cfg_path = tmp_path / "robust.toml"
    cfg_path.write_text(ROBUST)
    out = tmp_path / "out"
    assert main(["tune", str(cfg_path), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "verify hover-fan (3 held-out draws)" in printed
    g = json.loads((out / "gains.json").read_text())
    assert [s["name"] for s in g["scenarios"]] == ["sim-wind", "hover-fan"]
    assert [s["weight"] for s in g["scenarios"]] == [1.0, 2.0]
    assert [s["duration"] for s in g["scenarios"]] == [0.5, 1.0]
    per = g["validation"]["scenarios"]
    w = np.array([1.0, 2.0])
    for side in ("initial", "tuned"):
        rm = np.array([per[n][f"{side}_rmse_m"] for n in ("sim-wind", "hover-fan")])
        assert g["validation"][f"{side}_rmse_m"] == pytest.approx(np.sum(w * rm) / 3)
    assert g["verify"]["draws"] == 3 and g["verify"]["seed"] == loop.verify_seed(4)
    assert g["verify"]["seed"] != 4
    for name in ("sim-wind", "hover-fan"):
        s = json.loads((out / "verify" / name / "summary.json").read_text())
        assert s["draws"] == 3 and s["seed"] == g["verify"]["seed"]
        assert s["scenario"] == name
        assert s["study"]["uncertainty"]["mass"] == {"dist": "uniform", "fraction": 0.1}
        assert s["study"]["sensing"]["latency_max"] == 1
        assert set(s["controllers"]) == {"initial", "tuned"}
        for lab in ("initial", "tuned"):
            c = s["controllers"][lab]
            head = g["verify"]["scenarios"][name][lab]
            assert head == {"mean_rmse_m": c["rmse_m"]["mean"],
                            "p95_rmse_m": c["rmse_m"]["p95"],
                            "success_rate": c["success_rate"]}
            assert 0 < head["mean_rmse_m"] < 1 and head["success_rate"] == 1.0
        assert s["controllers"]["tuned"]["gain_values"]["k_n"] == pytest.approx(
            g["tuned"]["k_n"], rel=1e-6)
        assert s["controllers"]["initial"]["gain_values"]["k_a"] == pytest.approx(
            g["initial"]["k_a"], rel=1e-6)
        with np.load(out / "verify" / name / "draws.npz") as z:
            assert z["tuned/rmse_m"].shape == (3,)
            assert float(np.mean(z["tuned/rmse_m"])) == pytest.approx(
                g["verify"]["scenarios"][name]["tuned"]["mean_rmse_m"])
    assert (out / "verify" / "rmse.png").stat().st_size > 0
    # a folder holding an earlier run's verify/ alone is refused too, unless --force
    other = tmp_path / "other"
    (other / "verify").mkdir(parents=True)
    assert main(["tune", str(cfg_path), "--out", str(other), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "holds an earlier run's outputs (verify)" in err, err
