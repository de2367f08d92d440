"""rollout_batch split over several devices (shard_map) flies the same runs, with the same
gradients, as on one; the CLI's one-device-per-core switch; the drag-only aerodynamic path."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad import controllers as C
from jaxquad import devices, dynamics
from jaxquad import rollout as ro
from jaxquad import scenarios as scn
from jaxquad.errors import JaxquadError
from jaxquad.params import ardrone2

ROOT = Path(__file__).resolve().parents[1]

# Runs in a fresh process with 2 host devices: values and gradients of the batch's mean RMSE
# with the batch split over both devices and on one (devices=None), float64, an odd batch (the
# sharded path pads it), per-run gains and shared gains.
_TWO = r"""
import json, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from jaxquad import controllers as C, rollout as ro, scenarios as scn
assert len(jax.devices()) == 2, jax.devices()
sc = scn.get("circle", wind="persistent", duration=0.3)
con = C.make("st")
cfg = ro.RolloutConfig(sc, con, integrator="euler", log=False, aerodynamics="drag")
p = ro.default_params()
draws = ro.sample_draws(sc.disturbance, jax.random.key(1), 7)
g = con.default_gains()
out = {}
for dev in ("all", None):
    def loss(gg):
        return jnp.mean(ro.rollout_batch(cfg, gg, p, draws, chunk=2, devices=dev).metrics.rmse_m)
    v, gr = jax.jit(jax.value_and_grad(loss))(g)
    gb = jax.tree_util.tree_map(lambda x: jnp.linspace(0.6, 1.4, 7) * x, g)
    per = jax.jit(lambda gg: ro.rollout_batch(cfg, gg, p, draws, (0, None), devices=dev)
                  .metrics.rmse_m)(gb)
    out[str(dev)] = [float(v), [float(x) for x in jax.tree_util.tree_leaves(gr)],
                     [float(x) for x in per]]
print("OUT" + json.dumps(out))
"""


def test_two_devices_same_runs_and_gradients():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", _TWO], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.split("OUT", 1)[1])
    (v2, g2, per2), (v1, g1, per1) = out["all"], out["None"]
    assert v2 == pytest.approx(v1, rel=1e-12)
    np.testing.assert_allclose(g2, g1, rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(per2, per1, rtol=1e-12)
    assert np.std(per1) > 0  # per-run gains really differ (so the shard order is tested)
    assert any(abs(x) > 0 for x in g1)


def test_use_cpu_cores_reads_and_validates_its_setting(monkeypatch):
    monkeypatch.setattr(devices, "_backends_started", lambda: False)
    monkeypatch.setattr(devices, "_knows_region_flag", lambda: True)
    region = "--xla_cpu_copy_insertion_use_region_analysis=true"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_foo=1")
    monkeypatch.setenv("JAXQUAD_CPU_DEVICES", "3")
    assert devices.use_cpu_cores() == 3
    assert os.environ["XLA_FLAGS"].split() == ["--xla_cpu_foo=1", region,
                                               "--xla_force_host_platform_device_count=3"]
    # a count the user already gave wins, and so does their choice of copy insertion
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=5 "
                                    "--xla_cpu_copy_insertion_use_region_analysis=false")
    assert devices.use_cpu_cores() == 5
    assert os.environ["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=5 "
                                       "--xla_cpu_copy_insertion_use_region_analysis=false")
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("JAXQUAD_CPU_DEVICES", "1")
    assert devices.use_cpu_cores() == 1 and os.environ["XLA_FLAGS"] == region
    # a jaxlib that may not know the flag does not get it (XLA aborts on unknown flags)
    monkeypatch.setattr(devices, "_knows_region_flag", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "")
    assert devices.use_cpu_cores() == 1 and os.environ["XLA_FLAGS"] == ""
    monkeypatch.setenv("JAXQUAD_CPU_DEVICES", "two")
    with pytest.raises(JaxquadError, match="JAXQUAD_CPU_DEVICES must be a whole number"):
        devices.use_cpu_cores()
    monkeypatch.delenv("JAXQUAD_CPU_DEVICES")
    with pytest.raises(JaxquadError, match=">= 1"):
        devices.use_cpu_cores(0)


def test_rollout_batch_rejects_an_unknown_devices_value():
    sc = scn.get("hover-fan", duration=0.01)
    cfg = ro.RolloutConfig(sc, C.make("st"), log=False)
    draws = ro.sample_draws(sc.disturbance, jax.random.key(0), 2)
    with pytest.raises(JaxquadError, match="devices must be"):
        ro.rollout_batch(cfg, C.STGains(), ro.default_params(), draws, devices="gpu0")


def test_drag_model_is_the_full_model_without_side_force_lift_or_moments():
    jax.config.update("jax_enable_x64", True)
    try:
        p = ardrone2().astype(jnp.float64)
        rng = np.random.default_rng(0)
        for _ in range(20):
            R = dynamics.so3.exp(jnp.asarray(rng.normal(size=3)))
            v, w = jnp.asarray(rng.normal(size=3) * 3), jnp.asarray(rng.normal(size=3) * 3)
            F_full, M_full = dynamics.aerodynamic_force(p, R, v, w)
            np.testing.assert_allclose(dynamics.drag_force(p, v, w), F_full, rtol=1e-12,
                                       atol=1e-15)
            assert np.all(np.asarray(M_full) == 0)
            g_full = jax.jacfwd(lambda vv: dynamics.aerodynamic_force(p, R, vv, w)[0])(v)
            g_drag = jax.jacfwd(lambda vv: dynamics.drag_force(p, vv, w))(v)
            np.testing.assert_allclose(g_drag, g_full, rtol=1e-10, atol=1e-14)
    finally:
        jax.config.update("jax_enable_x64", False)
    assert dynamics.aero_model(ardrone2()) == "drag"
    assert dynamics.aero_model(ardrone2(lift_area=0.01)) == "full"
    assert dynamics.aero_model(ardrone2(aero_moment=np.array([0.0, 1e-4, 0.0]))) == "full"


def test_drag_only_rollout_flies_like_the_full_model_and_refuses_a_lifting_vehicle():
    sc = scn.get("circle", wind="persistent", duration=2.0)
    p = ro.default_params()
    draw = sc.disturbance.nominal()
    logs = [ro.rollout(ro.RolloutConfig(sc, C.make("st"), aerodynamics=a), C.STGains(), p,
                       draw).log.p for a in ("full", "drag")]
    np.testing.assert_allclose(logs[0], logs[1], atol=2e-5)
    lifting = ardrone2(lift_area=0.02).astype(jnp.float32)
    with pytest.raises(JaxquadError, match="aerodynamics='drag' ignores"):
        ro.rollout(ro.RolloutConfig(sc, C.make("st"), aerodynamics="drag"), C.STGains(),
                   lifting, draw)
    # a lifting vehicle does fly differently under the full model (the choice matters)
    lift = ro.rollout(ro.RolloutConfig(sc, C.make("st")), C.STGains(), lifting, draw).log.p
    assert float(jnp.max(jnp.abs(lift - logs[0]))) > 1e-4
    with pytest.raises(JaxquadError, match="unknown aerodynamic model"):
        ro.RolloutConfig(sc, C.make("st"), aerodynamics="lift")
