import csv
import dataclasses
import json
import os
import signal
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxquad.control import controllers as C
from jaxquad.simulation import rollout as ro
from jaxquad.simulation import scenarios as scn
from jaxquad.cli.commands import main
from jaxquad.errors import JaxquadError
from tuning import config as tc
from tuning.loop import Tuner, run
from tuning.objective import (FORWARD_CHUNK, CostWeights, GainSpace, aggregate,
                              make_objective, value_and_grad_forward)

from jaxpr_util import primitive_counts
from multidevice import results_of, two_devices  # noqa: F401 (a fixture)
from subprocess_util import signal_after

ROOT = Path(__file__).resolve().parents[1]

# The tuning runs of this file and of test_reliability: the helix for 0.5 s, 2 training and 2
# validation draws, the 4 primary gains, so that they share their compiled programs (the
# gradient, the objective, the draws' sampler, the report's flights)
QUICK = {"scenario": "sim-wind", "duration": 0.5, "iterations": 4,
         "draws": {"train": 2, "validation": 2, "seed": 7},
         "tune": {"checkpoint_every": 2, "validate_every": 2, "start_scale": 0.3}}


@pytest.mark.parametrize("tune, mode, remat", [
    ({}, "reverse", (0, True)),
    ({"gains": ["k_n", "k_a"]}, "forward", (0, False)),
    ({"gains": ["k_n", "k_a", "H_n"]}, "reverse", (0, True)),
    ({"gains": ["k_n", "H_n", "k_a", "H_a", "sharp_n", "sharp_a"]}, "reverse", (0, True)),
    ({"gradient": "reverse", "remat_chunk": 50, "remat_steps": False}, "reverse", (50, False)),
    ({"gradient": "forward", "gains": ["k_n", "H_n", "k_a", "H_a", "sharp_n"]}, "forward",
     (0, False)),
])
def test_gradient_mode_auto_and_checkpointing(tune, mode, remat):
    """tune.gradient = "auto" takes forward mode up to 2 gains and reverse mode above; the
    checkpointing keys act in reverse mode only."""
    tuner = Tuner(tc.from_dict({"scenario": "sim-wind", "duration": 1.0, "tune": tune}))
    assert tuner.gradient == mode
    adjoint = tuner.rollout_cfg.adjoint
    assert (adjoint.chunk, adjoint.steps) == remat
    # forward mode's rollouts in narrower blocks (its values carry their tangents)
    assert tuner.grad_chunk == (FORWARD_CHUNK if mode == "forward" else None)


@pytest.mark.parametrize("train, duration, tune, mode", [
    (1024, 60.0, {}, "reverse"),       # 1.9 GB of stored carries: under the 2 GB budget
    (1024, 64.0, {}, "forward"),       # 2.07 GB
    (1024, 64.0, {"remat_chunk": 100}, "reverse"),  # chunks: memory ~ sqrt(horizon)
    (128, 60.0, {"remat_steps": False}, "forward"),  # no checkpointing: 2.3 GB
])
def test_auto_keeps_forward_mode_where_reverse_mode_would_not_fit(train, duration, tune, mode):
    """tune.gradient = "auto" with 4 gains takes reverse mode unless its stored carries
    (`reverse_mode_bytes`) would pass `AUTO_REVERSE_MAX_BYTES`."""
    from tuning.loop import AUTO_REVERSE_MAX_BYTES, reverse_mode_bytes

    tuner = Tuner(tc.from_dict({"scenario": "sim-wind", "duration": duration,
                                "draws": {"train": train, "validation": 2}, "tune": tune}))
    assert tuner.gradient == mode
    big = reverse_mode_bytes(train, duration, tune.get("remat_chunk", 0),
                             tune.get("remat_steps", True)) > AUTO_REVERSE_MAX_BYTES
    assert big == (mode == "forward")


def test_an_objective_in_blocks_has_the_same_value_and_forward_gradient():
    """make_objective(chunk=...) (the tuner's forward mode, `FORWARD_CHUNK`): the draws run
    in vmapped blocks, padded, with the same objective and gradient to float32 rounding."""
    sc = scn.get("sim-wind", duration=0.5)
    cfg = ro.RolloutConfig(sc, C.super_twisting(), log=False, integrator="euler")
    space = GainSpace.build(C.STGains(), ("k_n", "H_n", "k_a", "H_a"))
    draws = ro.sample_draws(sc.disturbance, jax.random.key(5), 5)  # 3 blocks of 2, padded
    theta = space.to_theta(C.STGains()) + 0.1
    fns = [value_and_grad_forward(lambda th, d, o=make_objective(
        cfg, space, ro.default_params(), CostWeights(), measure="cost", chunk=c): o(th, d)[0])
        for c in (None, 2)]
    # the blocks are a loop (`lax.map`) around the vmapped rollout: one scan more
    scans = [primitive_counts(jax.make_jaxpr(f)(theta, draws))["scan"] for f in fns]
    assert scans[1] == scans[0] + 1, scans
    (v1, g1), (v2, g2) = [jax.jit(f)(theta, draws) for f in fns]
    assert float(v1) > 0 and np.all(np.asarray(g1) != 0)
    np.testing.assert_allclose(float(v2), float(v1), rtol=1e-5)
    np.testing.assert_allclose(g2, g1, rtol=1e-4, atol=1e-12)


def test_per_axis_entries_tune_one_axis_each_and_their_gradients_sum_to_the_whole_gain():
    """tune.gains "k_n.x"/"k_n.y"/"k_n.z": k_n becomes per-axis, untuned axes keep the base;
    with equal bounds and values the three partial derivatives sum to that of "k_n" (chain
    rule through k_n = k (1, 1, 1)), so the per-axis gradient reaches each axis."""
    base = C.STGains(k_a=[6.0, 7.0, 8.0])
    sp = GainSpace.build(base, ("k_n.x", "k_n.z", "k_a.y", "H_n"), {"k_n": (0.5, 10.0)})
    g = sp.to_gains(sp.theta_of([2.0, 3.0, 9.0, 4.0]))
    np.testing.assert_allclose(g.k_n, [2.0, 2.5, 3.0], rtol=1e-5)
    np.testing.assert_allclose(g.k_a, [6.0, 9.0, 8.0], rtol=1e-5)
    assert sp.gain_values(g) == {"k_n": [2.0, 2.5, 3.0], "k_a": [6.0, 9.0, 8.0], "H_n": 4.0}
    assert list(sp.values(g)) == ["k_n.x", "k_n.z", "k_a.y", "H_n"]
    np.testing.assert_allclose(sp.entry_values(g), [2.0, 3.0, 9.0, 4.0], rtol=1e-5)
    for names, match in [(("k_n", "k_n.x"), "whole and by axes"), (("k_n.q",), "x, y or z"),
                         (("k_a",), "per-axis"), (("kk.x",), "no gain 'kk'")]:
        with pytest.raises(JaxquadError, match=match):
            GainSpace.build(base, names)

    sc = scn.get("sim-wind", duration=0.3)
    cfg = ro.RolloutConfig(sc, C.super_twisting(), log=False, integrator="euler")
    draws = ro.sample_draws(sc.disturbance, jax.random.key(5), 2)
    grads = []
    for names in (("k_n",), ("k_n.x", "k_n.y", "k_n.z")):  # forward mode: the cheaper compile
        space = GainSpace.build(C.STGains(), names, {"k_n": (0.5, 10.0)})
        obj = make_objective(cfg, space, ro.default_params(), CostWeights(), measure="cost")
        th = space.theta_of(np.full(len(names), 1.7))
        vg = value_and_grad_forward(lambda t, d: obj(t, d)[0])
        grads.append(np.asarray(jax.jit(vg)(th, draws)[1]))
    assert np.all(grads[1] != 0) and len(set(grads[1].tolist())) == 3  # the axes differ
    np.testing.assert_allclose(grads[1].sum(), grads[0][0], rtol=1e-3)


def test_an_equal_config_reuses_its_tuner_and_another_does_not():
    """run() reuses the Tuner (its jitted programs) of an equal config within a process, and
    builds another for any other config, x64 mode included."""
    from tuning import loop

    doc = {"scenario": "sim-wind", "duration": 0.5, "draws": {"train": 2, "validation": 2}}
    first = loop.cached_tuner(tc.from_dict(doc))
    assert loop.cached_tuner(tc.from_dict(doc)) is first
    assert loop.cached_tuner(tc.from_dict({**doc, "iterations": 7})) is not first
    with jax.enable_x64(True):
        assert loop.cached_tuner(tc.from_dict(doc)) is not first


def test_reverse_mode_gradient_has_no_index_slice_transposes():
    """The objective's reverse-mode graph: each index slice of a vector or matrix transposes into
    a pad and an add (566-682 of them in one control step before `so3.components`, and ~40x
    the forward pass's FLOPs); the few left come from outside the hot loop."""
    sc = scn.get("circle", wind="persistent", duration=0.01)
    cfg = ro.RolloutConfig(sc, C.super_twisting(), log=False, integrator="euler")
    space = GainSpace.build(C.STGains(), ("k_n", "H_n", "k_a", "H_a"))
    obj = make_objective(cfg, space, ro.default_params(), CostWeights())
    draws = ro.sample_draws(sc.disturbance, jax.random.key(0), 2)
    jaxpr = jax.make_jaxpr(jax.grad(lambda th: obj(th, draws)[0]))(
        space.to_theta(C.STGains()))
    counts = primitive_counts(jaxpr)
    assert counts["pad"] <= 16, counts


@pytest.mark.parametrize("scenario, remat, measure", [
    # the tuner's reverse mode, the rollouts measuring the objective's terms only
    ("sim-gust", {"adjoint": ro.CheckpointAdjoint(chunk=12)}, "cost"),
    # exact desired rates: a_est's tangent carried
    pytest.param("circle", {"rates": "jvp"}, "all", marks=pytest.mark.thorough)])
def test_gradient_matches_central_differences_float64(x64, scenario, remat, measure):
    """jax.grad of the objective vs central differences, all four ST gains, 2 s horizon, as the
    tuner's reverse mode runs it (checkpointed steps in chunks, the rollouts measuring the
    objective's terms only) and with exact desired rates (rates="jvp")."""
    sc = scn.get(scenario, wind="persistent" if scenario == "circle" else None, duration=2.0)
    if scenario == "sim-gust":  # the gust in mid-horizon, the transient included
        sc = sc.replace(disturbance=dataclasses.replace(sc.disturbance, t_window=(0.6, 1.4)))
    params = ro.default_params(jnp.float64)
    remat = dict(remat)
    con = C.super_twisting(rates=remat.pop("rates", "fd"))
    cfg = ro.RolloutConfig(sc, con, log=False, integrator="euler", **remat)
    space = GainSpace.build(C.STGains(), ("k_n", "H_n", "k_a", "H_a"))
    draws = ro.sample_draws(sc.disturbance, jax.random.key(0), 2)
    obj = make_objective(cfg, space, params, CostWeights(saturation=0.0, failure=0.0),
                         measure=measure)
    f = jax.jit(lambda th: obj(th, draws)[0])
    theta = space.to_theta(C.STGains()) + jnp.array([0.1, -0.2, 0.15, 0.05])
    g = np.asarray(jax.jit(jax.grad(lambda th: obj(th, draws)[0]))(theta))
    h = 1e-5
    fd = np.array([(float(f(theta.at[i].add(h))) - float(f(theta.at[i].add(-h)))) / (2 * h)
                   for i in range(4)])
    rel = np.abs(g - fd) / np.max(np.abs(fd))
    assert np.all(rel < 1e-4), (g, fd, rel)
    assert np.all(g != 0)


def test_an_objective_measuring_its_terms_only_has_the_same_value():
    """make_objective(measure="cost") (the tuner's gradient): every weighted term computed as in
    the full objective; the metrics it does not use come out NaN; a bad `measure` is refused."""
    sc = scn.get("sim-gust", duration=1.0)
    cfg = ro.RolloutConfig(sc, C.super_twisting(), log=False, integrator="euler")
    space = GainSpace.build(C.STGains(), ("k_n", "H_n", "k_a", "H_a"))
    w = CostWeights(attitude=0.1, effort=1e-3, chattering=1e-3)  # every term weighted
    draws = ro.sample_draws(sc.disturbance, jax.random.key(2), 2)
    theta = space.to_theta(C.STGains()) + 0.1
    full, fm = jax.jit(make_objective(cfg, space, ro.default_params(), w))(theta, draws)
    cost, cm = jax.jit(make_objective(cfg, space, ro.default_params(), w,
                                      measure="cost"))(theta, draws)
    assert float(cost) == float(full) > 0
    assert np.all(np.isnan(cm.heading_error_max_deg)) and np.all(np.isnan(cm.max_abs_error_m))
    np.testing.assert_array_equal(cm.chattering_index, fm.chattering_index)
    with pytest.raises(JaxquadError, match="measure"):
        make_objective(cfg, space, ro.default_params(), w, measure="some")


def test_tuning_on_two_devices_compiles_its_programs_once(two_devices):
    """A tuning run on 2 host devices (the CLI's layout on 2 cores; the shared 2-device process,
    tests/multidevice.py): the optimizer's update carries the gradient's placement over the
    devices' mesh; the loop hands the next iteration host-placed arrays, as on the first, so
    the gradient and the objective are not compiled again."""
    out = results_of(two_devices, "tuning")
    assert (out["gradient_compiles"], out["objective_compiles"]) == (1, 1), out


def test_aggregates(x64):
    c = jnp.array([1.0, 2.0, 3.0, 10.0])
    assert float(aggregate(c, "mean")) == 4.0
    assert float(aggregate(c, "cvar", alpha=0.25)) == 10.0
    assert float(aggregate(c, "cvar", alpha=0.5)) == 6.5
    assert float(aggregate(c, "cvar", alpha=1.0)) == 4.0
    assert float(aggregate(c, "cvar", alpha=0.1)) == 10.0  # less than one draw: the worst
    # a fraction of a draw float32 cannot hold (1e-40 * 4): still the worst (it was 0/0, NaN)
    assert float(aggregate(c.astype(jnp.float32), "cvar", alpha=1e-40)) == 10.0
    sm = float(aggregate(c, "smoothmax", temperature=0.05))
    assert 4.0 < sm <= 10.0 + 1e-6 and sm > 9.0
    # its closed form, with the temperature scaled by the mean cost: t (logsumexp(c / t) -
    # log n), t = 0.05 mean(c); equal costs give that cost back
    t = 0.05 * float(np.mean(np.asarray(c)))
    want = t * (np.log(np.sum(np.exp(np.asarray(c) / t))) - np.log(4))
    np.testing.assert_allclose(sm, want, rtol=1e-9)
    np.testing.assert_allclose(float(aggregate(jnp.full(4, 3.0), "smoothmax")), 3.0, rtol=1e-9)
    # CVaR of the empirical distribution: alpha n = 2.5 worst of 0..9 -> (9 + 8 + 0.5 7) / 2.5
    ten = jnp.arange(10.0)
    np.testing.assert_allclose(float(aggregate(ten, "cvar", alpha=0.25)), 8.2, rtol=1e-12)
    # alpha n = 7 exactly, though 0.07 * 100 rounds to 7.000000000000001: the worst 7 of 0..99
    np.testing.assert_allclose(float(aggregate(jnp.arange(100.0), "cvar", alpha=0.07)), 96.0,
                               rtol=1e-12)
    # every aggregate's gradient is that of its value (central differences, float64)
    w = jnp.linspace(0.5, 1.5, 32).at[5].set(1.9)
    for kind, kw in (("mean", {}), ("cvar", {"alpha": 0.3}), ("smoothmax", {"temperature": 0.1})):
        f = lambda th, kind=kind, kw=kw: aggregate(th * w + th ** 2, kind, **kw)  # noqa: E731
        g = float(jax.grad(f)(1.3))
        h = 1e-6
        fd = (float(f(1.3 + h)) - float(f(1.3 - h))) / (2 * h)
        np.testing.assert_allclose(g, fd, rtol=1e-7, err_msg=kind)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-30, 30), min_size=4, max_size=4))
def test_gain_space_stays_inside_bounds(theta):
    """Every gain inside its bounds exactly, as the float64 value gains.json reports, also
    where the sigmoid saturates and at bounds float32 cannot hold (0.3, 3.3, 9.9)."""
    bounds = {"k_n": (0.3, 3.3), "H_n": (0.7, 9.9)}
    space = GainSpace.build(C.STGains(), ("k_n", "H_n", "k_a", "H_a"), bounds)
    for th in (theta, [-60.0] * 4, [60.0] * 4):
        vals = space.values(space.to_gains(jnp.asarray(th, jnp.float32)))
        for n, v in vals.items():
            v0 = getattr(C.STGains(), n)
            lo, hi = bounds.get(n, (v0 / 20, v0 * 20))
            assert lo <= v <= hi, (n, v, lo, hi)
    back = space.to_gains(space.to_theta(C.STGains()))
    np.testing.assert_allclose(float(back.k_a), C.STGains().k_a, rtol=1e-4)


# --- interrupted runs: `jaxquad tune` in a subprocess, signalled after its first checkpoint ----

# The suite's persistent compilation cache (tests/conftest.py), read before any in-process
# `main()` points JAX's config elsewhere: the subprocesses load the programs compiled here.
_SESSION_CACHE = jax.config.jax_compilation_cache_dir


def _toml(doc: dict) -> str:
    """A config dict (scalars, lists of strings, one level of tables) as TOML text."""
    def value(v):
        return json.dumps(v)  # the JSON of a number, a string or a list of strings is TOML

    top = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    tables = [f"[{k}]\n" + "".join(f"{kk} = {value(vv)}\n" for kk, vv in v.items())
              for k, v in doc.items() if isinstance(v, dict)]
    return "\n".join(top) + "\n\n" + "\n".join(tables)


def _interrupted(doc: dict, out: Path, sig: int) -> int:
    """Run `jaxquad tune` of the config `doc` into `out` in a subprocess and send it `sig` as
    soon as its first checkpoint is on disk.  A run whose checkpoint reached the last iteration
    before the signal came is started again in a fresh `out` (at most 3 times).  Returns the
    iteration of the checkpoint the interrupted run left (fewer than the config's)."""
    import signal
    import tomllib

    text = _toml(doc)
    assert tomllib.loads(text) == doc
    cfg = out.parent / f"{out.name}.toml"
    cfg.write_text(text)
    env = dict(os.environ, MPLBACKEND="Agg")
    if _SESSION_CACHE:
        env["JAXQUAD_CACHE"] = _SESSION_CACHE
    ck = out / "checkpoint.npz"
    for _ in range(3):
        p = signal_after(["tune", str(cfg), "--out", str(out), "--quiet"], out, ck, sig, env,
                         ROOT)
        err = p.stderr
        assert ck.exists(), err[-2000:]
        assert p.returncode == (130 if sig == signal.SIGINT else -sig), err[-2000:]
        with np.load(ck) as z:
            it = json.loads(str(z["state_json"]))["iteration"]
        if it < doc["iterations"]:
            assert not (out / "gains.json").exists()
            return it
    pytest.fail("the run checkpointed its last iteration three times before the signal came")


def test_tune_improves_and_resume_matches_uninterrupted(tmp_path, monkeypatch):
    from tuning import loop

    cfg = tc.from_dict(QUICK)
    full = run(cfg, tmp_path / "a", progress=False)
    v = full["validation"]
    assert v["tuned_rmse_m"] < v["initial_rmse_m"]
    assert set(full["tuned"]) == {"k_n", "H_n", "k_a", "H_a"}
    done = _interrupted(QUICK, tmp_path / "b", signal.SIGKILL)
    # the resumed run does the remaining iterations only (a restart from 0 would give the
    # same gains: the run is deterministic)
    tuner, calls = loop.cached_tuner(cfg), []
    grad = tuner.cost_and_grad
    monkeypatch.setattr(tuner, "cost_and_grad", lambda *a: calls.append(1) or grad(*a))
    resumed = run(cfg, tmp_path / "b", resume=True, progress=False)
    assert len(calls) == QUICK["iterations"] - done
    assert (tmp_path / "b" / "gains.json").read_bytes() == (tmp_path / "a" / "gains.json"
                                                            ).read_bytes()
    assert (tmp_path / "b" / "history.csv").read_bytes() == (tmp_path / "a" / "history.csv"
                                                             ).read_bytes()
    # a non-finite gradient (the second) is skipped and counted: the gains stand still
    calls.clear()

    def nan_second(*a):
        calls.append(1)
        c, g = grad(*a)
        return (c, g * jnp.nan) if len(calls) == 2 else (c, g)

    monkeypatch.setattr(tuner, "cost_and_grad", nan_second)
    run(cfg, tmp_path / "d", progress=False)
    monkeypatch.undo()
    hist = list(csv.DictReader((tmp_path / "d" / "history.csv").open()))
    assert [int(r["skipped"]) for r in hist] == [0, 1, 1, 1]
    assert [hist[1][n] for n in full["tuned"]] == [hist[0][n] for n in full["tuned"]]
    assert [hist[2][n] for n in full["tuned"]] != [hist[1][n] for n in full["tuned"]]
    assert resumed["tuned"] == full["tuned"]  # bit-identical gains
    rows = (tmp_path / "a" / "history.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,train_cost,validation_cost,grad_norm")
    assert len(rows) == 5
    # the tuned gains.json is accepted by simulate --gains
    assert main(["simulate", "circle", "--duration", "2", "--integrator", "euler", "--gains",
                 str(tmp_path / "a" / "gains.json"), "--out", str(tmp_path / "sim")]) == 0
    g = json.loads((tmp_path / "a" / "gains.json").read_text())
    assert g["seeds"]["seed"] == 7 and g["config"]["draws"]["train"] == 2


@pytest.mark.parametrize("text, word", [
    ('scenario = "circle"\nfoo = 1\n', "unknown config key foo"),
    ('[draws]\ntrain = -3\n', "draws.train"),
    ('[draws]\ntrain = "many"\n', "draws.train"),
    ('iterations = 0\n', "iterations"),
    ('duration = nan\n', "duration"),
    ('scenario = "mars"\n', "unknown scenario"),
    ('controller = "pid"\n', "controller"),
    ('[optimizer]\nname = "adamm"\n', "unknown optimizer"),
    ('[optimizer]\nlearning_rate = -0.1\n', "learning_rate"),
    ('[tune]\ngains = ["k_z"]\n', "no gain"),
    ('[tune]\nbounds = { k_n = [2.0, 1.0] }\n', "bounds"),
    ('[cost]\nposition = -1.0\n', "cost.position"),
    ('[cost]\nwhatever = 1.0\n', "unknown config key cost.whatever"),
    ('scenario = "circle\n', "cannot parse"),
    # optimizers whose update needs more than (gradient, state, params) and a schedule
    ('[optimizer]\nname = "lbfgs"\n', "optax.lbfgs does not run in the tuner's loop"),
    ('[optimizer]\nname = "rprop"\n', "optax.rprop does not run in the tuner's loop"),
    # refuses a schedule with a ValueError (it was a traceback)
    ('[optimizer]\nname = "optimistic_adam"\n', "optax.optimistic_adam does not run"),
    # each was a traceback: an int past float's range, an exponential schedule's step count
    # past int32, and an axis "xy" taken as x (a substring test)
    ("duration = 1" + "0" * 400 + "\n", "duration must be finite"),
    ('[tune]\ngains = ["k_n"]\nbounds = { k_n = [1, 1' + "0" * 400 + '] }\n',
     "tune.bounds.k_n must be finite"),
    ('iterations = 2147483648\n[optimizer]\nschedule = "exponential"\n',
     "iterations must be in [1, 1000000]"),
    ('[tune]\ngains = ["k_n.x", "k_n.xy"]\n', "the axis after the dot must be x, y or z"),
    # a start the default bounds (initial / 20 .. x 20) would have clipped silently to 1/20
    ('[tune]\nstart_scale = 0.01\n', "tune.start_scale: the start k_n = 0.025 is outside"),
    ('[tune]\nstart_scale = 25.0\nbounds = { k_n = [1, 100] }\n', "the start H_n = 100 is"),
])
def test_bad_configs_one_line_exit_2_nothing_written(tmp_path, capsys, text, word):
    p = tmp_path / "c.toml"
    p.write_text(text)
    out = tmp_path / "out"
    assert main(["tune", str(p), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and word in err, err
    assert not out.exists()


def test_missing_config_file(tmp_path, capsys):
    assert main(["tune", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_damaged_checkpoints_refused_in_one_line(tmp_path, capsys):
    """--resume from a checkpoint that parses but was damaged or edited by hand: one line
    naming the checkpoint, exit 2 (it was a traceback); nothing more written."""
    import tomllib

    text = ('scenario = "sim-wind"\nduration = 0.5\niterations = 3\n[draws]\ntrain = 2\n'
            'validation = 2\n[tune]\ncheckpoint_every = 1\nvalidate_every = 1\n')
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(text)
    good = tmp_path / "good"
    run(tc.from_dict(tomllib.loads(text)), good, progress=False)  # checkpoint.npz stays
    base = dict(np.load(good / "checkpoint.npz"))
    state = json.loads(str(base["state_json"]))

    def edited(**changes):
        return dict(state, **changes)

    cases = {"not an object": "[1]",
             "no history": json.dumps({k: v for k, v in state.items() if k != "history"}),
             "iteration text": json.dumps(edited(iteration="x")),
             "history short": json.dumps(edited(iteration=state["iteration"] + 1)),
             "best theta": json.dumps(edited(best=dict(state["best"], theta=[0.0])))}
    for i, (name, text) in enumerate(list(cases.items()) + [("theta shape", None)]):
        out = tmp_path / f"bad{i}"
        out.mkdir()
        arrays = dict(base, state_json=np.asarray(text if text is not None
                                                   else base["state_json"]))
        if text is None:
            arrays["theta"] = np.zeros(7)
        np.savez(out / "checkpoint.npz", **arrays)
        before = sorted(p.name for p in out.iterdir())
        assert main(["tune", str(cfg_path), "--out", str(out), "--resume", "--quiet"]) == 2, name
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "cannot resume from" in err, (name, err)
        assert sorted(p.name for p in out.iterdir()) == before, name



def test_an_optimizer_with_a_prng_key_in_its_state_checkpoints_and_resumes(tmp_path):
    """noisy_sgd keeps a typed PRNG key in its state: its checkpoint saves, and a run
    interrupted (Ctrl-C) after it resumes to the uninterrupted run's bytes. The outputs get the
    mode open() gives (0666 less the umask), not mkstemp's 0600."""
    import os
    import stat

    import warnings

    from tuning.loop import Tuner

    # iterations of a few ms: enough of them that Ctrl-C comes before the last checkpoint (the
    # flights of QUICK: its compiled programs)
    doc = {"scenario": "sim-wind", "duration": 0.5, "iterations": 12,
           "draws": {"train": 2, "validation": 2}, "optimizer": {"name": "noisy_sgd"},
           "tune": {"checkpoint_every": 2, "validate_every": 2}}
    cfg = tc.from_dict(doc)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the key is given: optax has nothing to warn about
        Tuner(cfg)
    full = run(cfg, tmp_path / "a", progress=False)
    assert _interrupted(doc, tmp_path / "b", signal.SIGINT) >= 2  # Ctrl-C: exit 130
    resumed = run(cfg, tmp_path / "b", resume=True, progress=False)
    assert resumed["tuned"] == full["tuned"] and resumed["tuned"] != full["initial"]
    for name in ("gains.json", "history.csv"):
        assert (tmp_path / "b" / name).read_bytes() == (tmp_path / "a" / name).read_bytes()
    mask = os.umask(0o022)
    os.umask(mask)
    for name in ("gains.json", "history.csv", "report.png", "checkpoint.npz"):
        assert stat.S_IMODE((tmp_path / "a" / name).stat().st_mode) == 0o666 & ~mask, name
