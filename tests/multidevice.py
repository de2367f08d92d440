"""The suite's multi-device checks, run together in one fresh process with 2 host devices.

The suite's own process has one device (tests/conftest.py), and a process's device count is
fixed when JAX starts: the sharded paths are flown in a subprocess.  One subprocess serves
them all, once per test run (the xdist workers and the test files share it, through a result
file guarded by a file lock); it writes a JSON of every check's numbers, and each test asserts
its own property on them (test_sharding, test_tuning, test_montecarlo).  A check that raises
records its traceback under its name, so it fails its own test only.

Use: import the fixture into a test module (`from multidevice import two_devices`) and read
one check's numbers with `results_of(two_devices, NAME)` (which fails the test with the
check's traceback where it raised).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from filelock import FileLock
from subprocess_util import xla_flags_with_devices

ROOT = Path(__file__).resolve().parents[1]

# The Monte Carlo study flown on 2 devices: test_montecarlo's GOOD study with every draw's error
# series logged (both chunks then run the same program)
MC_STUDY = {"scenario": "circle", "wind": "persistent", "duration": 3.0, "draws": 12, "seed": 0,
            "chunk": 8, "controllers": ["st"], "uncertainty": {"mass": 0.1, "inertia": 0.2},
            "envelope_draws": 12}

_SCRIPT = r'''
import gc, json, sys, time, traceback
import jax

gc.set_threshold(50_000, 20, 100)  # as the suite's own processes (tests/conftest.py)

out = {"devices": len(jax.devices()), "cpu_s": {}}


def check(fn):
    t0 = time.process_time()
    try:
        out[fn.__name__] = fn()
    except BaseException:
        out[fn.__name__] = {"error": traceback.format_exc()}
    out["cpu_s"][fn.__name__] = time.process_time() - t0  # what each check costs the run
    return fn


# rollout_batch split over both devices and on one (devices=None): values and gradients of the
# batch's mean RMSE, float64, an odd batch (the sharded path pads it), per-run gains and initial
# states, and shared gains
@check
def sharding():
    import jax.numpy as jnp
    from jaxquad.control import controllers as C
    from jaxquad.simulation import rollout as ro, scenarios as scn
    with jax.enable_x64(True):
        sc = scn.get("circle", wind="persistent", duration=0.3)
        con = C.make("st")
        cfg = ro.RolloutConfig(sc, con, integrator="euler", log=False)
        p = ro.default_params()
        draws = ro.sample_draws(sc.disturbance, jax.random.key(1), 7)
        g = con.default_gains()
        # per-run initial states (offsets of up to 0.3 m): the sharded path splits state0 too
        x0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (7,) + a.shape),
                                    ro.initial_state(sc, p, heading=con.heading))
        x0 = x0._replace(p=x0.p + jnp.linspace(-0.3, 0.3, 7)[:, None]
                         * jnp.asarray([1.0, -0.5, 0.2]))
        res = {}
        for dev in ("all", None):
            def loss(gg):
                return jnp.mean(ro.rollout_batch(cfg, gg, p, draws, chunk=2,
                                                 devices=dev).metrics.rmse_m)
            v, gr = jax.jit(jax.value_and_grad(loss))(g)
            gb = jax.tree_util.tree_map(lambda x: jnp.linspace(0.6, 1.4, 7) * x, g)
            per = jax.jit(lambda gg, s0: ro.rollout_batch(cfg, gg, p, draws, (0, None), s0,
                                                          devices=dev).metrics.rmse_m)(gb, x0)
            res[str(dev)] = [float(v), [float(x) for x in jax.tree_util.tree_leaves(gr)],
                             [float(x) for x in per]]
    return res


# a tuning run on both devices (the CLI's layout on 2 cores): how often its gradient and its
# objective compiled
@check
def tuning():
    from tuning import config as tc, loop
    cfg = tc.from_dict({"scenario": "sim-wind", "duration": 1.0, "iterations": 3,
                        "draws": {"train": 2, "validation": 2, "seed": 1},
                        "tune": {"validate_every": 1}})
    loop.run(cfg, None, progress=False)
    t = loop.cached_tuner(cfg)
    return {"gradient_compiles": t.cost_and_grad._cache_size(),
            "objective_compiles": t.evaluate_objective._cache_size()}


# a Monte Carlo study sharded over both devices: its summary
@check
def montecarlo():
    from jaxquad.studies import montecarlo as mc
    return mc.run_study(json.loads(sys.argv[2]))


with open(sys.argv[1], "w") as f:
    json.dump(out, f)
'''


def _run(result: Path) -> dict:
    """Run the checks in a fresh 2-device process; their numbers, or the failure's stderr."""
    env = dict(os.environ, XLA_FLAGS=xla_flags_with_devices(2), JAX_PLATFORMS="cpu")
    part = result.with_suffix(".part")
    try:
        r = subprocess.run([sys.executable, "-c", _SCRIPT, str(part), json.dumps(MC_STUDY)],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
        rc, err = r.returncode, r.stderr[-3000:]
    except subprocess.TimeoutExpired as e:
        rc, err = "timeout", str(e)
    if rc == 0 and part.exists():
        out = json.loads(part.read_text())
    else:
        out = {"process": {"error": f"exit {rc}: {err}"}}
    tmp = result.with_suffix(".tmp")
    tmp.write_text(json.dumps(out))
    os.replace(tmp, result)
    return out


@pytest.fixture(scope="session")
def two_devices(tmp_path_factory) -> dict:
    """The 2-device checks' results, computed once per test run.

    Under xdist each worker has its own session: the workers share the folder above their
    base temporary folders, and the first to take the lock runs the process.  Without xdist
    the base folder itself is the run's."""
    base = tmp_path_factory.getbasetemp()
    folder = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    result = folder / "jaxquad-two-devices.json"
    with FileLock(str(result) + ".lock"):
        if result.exists():
            out = json.loads(result.read_text())
        else:
            out = _run(result)
    if "process" in out:
        pytest.fail(f"the 2-device process failed: {out['process']['error']}")
    assert out["devices"] == 2, out
    return out


def results_of(results: dict, name: str) -> dict:
    """Check `name`'s numbers from `two_devices`, failing the test with its traceback if it
    raised."""
    got = results.get(name)
    assert got is not None, f"no check {name!r} in the 2-device process: {sorted(results)}"
    if isinstance(got, dict) and set(got) == {"error"}:
        pytest.fail(f"the 2-device check {name!r} raised:\n{got['error']}")
    return got
