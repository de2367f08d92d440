"""Monte Carlo studies: statistics, failures, reproducibility, sharding, resume, bad configs.

Small studies (2-3 s flights, ~10 draws).  An interrupted study is a real one: `jaxquad
montecarlo` in a subprocess, killed (SIGKILL) or interrupted (SIGINT) once its first chunk
checkpoint is on disk, then resumed."""

import json
import os
import shutil
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import multidevice
import pytest
from multidevice import two_devices  # noqa: F401 (a fixture)
from subprocess_util import signal_after, xla_flags_with_devices

import jaxquad.io.files as _io
from jaxquad.control import controllers as C
from jaxquad.studies import montecarlo as mc
from jaxquad.simulation import rollout as ro
from jaxquad.simulation import scenarios as scn
from jaxquad.cli.commands import main
from jaxquad.errors import JaxquadError

ROOT = Path(__file__).resolve().parent.parent

# Heavy vehicles (mass up to +90 %) cannot hover on the controller's nominal model: some fail.
BASE = {"scenario": "circle", "wind": "persistent", "duration": 3.0, "draws": 12, "seed": 0,
        "chunk": 8, "controllers": ["st"], "uncertainty": {"mass": 0.9, "inertia": 0.05},
        "envelope_draws": 5}  # chunk 0 logs error series, chunk 1 runs metrics only
# Well-behaved draws (none near failure, where float32 rounding is amplified by the flight).
GOOD = dict(BASE, uncertainty={"mass": 0.1, "inertia": 0.2})
NOISY = dict(GOOD, sensing={"position": 0.003, "rates": 0.02, "latency_max": 2},
             envelope_draws=12)
FILES = ("summary.json", "draws.npz", "ecdf_rmse.png", "error_envelope.png",
         "rmse_vs_params.png")
# BASE as a config file, for the command line
BASE_TOML = """scenario = "circle"
wind = "persistent"
duration = 3.0
draws = 12
seed = 0
chunk = 8
controllers = ["st"]
envelope_draws = 5

[uncertainty]
mass = 0.9
inertia = 0.05
"""
# The suite's persistent compilation cache (tests/conftest.py), read before any in-process
# `main()` points JAX's config elsewhere: the subprocesses load the programs compiled here.
_SESSION_CACHE = jax.config.jax_compilation_cache_dir


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "base"
    summary = mc.run_study(BASE, out)
    return out, summary


def _interrupt(cfg: Path, out: Path, sig: int) -> subprocess.CompletedProcess:
    """Run `jaxquad montecarlo CFG --out OUT` in a subprocess and send it `sig` as soon as its
    first chunk checkpoint is on disk.  A run that finished before the signal came is started
    again in a fresh OUT (at most 3 times).  Returns the interrupted process (returncode,
    stderr)."""
    env = dict(os.environ, MPLBACKEND="Agg")
    if _SESSION_CACHE:
        env["JAXQUAD_CACHE"] = _SESSION_CACHE
    first = out / ".checkpoint" / "chunk_000000.npz"
    for _ in range(3):
        r = signal_after(["montecarlo", str(cfg), "--out", str(out), "--quiet"], out, first,
                         sig, env, ROOT, done=out / "summary.json")
        if r is None:
            continue  # it finished before the signal came
        assert first.exists(), r.stderr[-2000:]
        return r
    pytest.fail("the study finished three times before it could be interrupted")


def _resume_writes_only_missing_chunks(out: Path, monkeypatch) -> None:
    """Resume BASE in `out` (in-process) and check that it computes and checkpoints exactly
    the chunks the interrupted run had not written: a restart from 0 would write the same
    bytes (the study is deterministic), so the outputs alone cannot tell."""
    ck = out / ".checkpoint"
    chunks = [f"chunk_{i:06d}.npz" for i in range(2)]  # BASE runs in 2 chunks
    missing = [c for c in chunks if not (ck / c).exists()]
    written, write = [], _io.write_npz

    def recorded(path, **arrays):
        written.append(Path(path).name)
        write(path, **arrays)

    with monkeypatch.context() as mp:
        mp.setattr(_io, "write_npz", recorded)
        mc.run_study(BASE, out, resume=True)
    assert [w for w in written if w.startswith("chunk_")] == missing, written
    assert not ck.exists()


@pytest.fixture(scope="module")
def base_toml(tmp_path_factory):
    cfg = tmp_path_factory.mktemp("cfg") / "base.toml"
    cfg.write_text(BASE_TOML)
    assert tomllib.loads(BASE_TOML) == BASE
    return cfg


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory, base_toml, base_run):
    """What `jaxquad montecarlo` of BASE leaves in its --out when SIGKILLed after its first
    checkpoint (copy it before resuming)."""
    out = tmp_path_factory.mktemp("mc") / "killed"
    r = _interrupt(base_toml, out, signal.SIGKILL)
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "good"
    summary = mc.run_study(GOOD, out)
    assert summary["controllers"]["st"]["success_rate"] == 1.0
    return out, summary


def _npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_summary_statistics_and_failures(base_run):
    out, s = base_run
    for f in FILES:
        assert (out / f).is_file(), f
    assert not (out / ".checkpoint").exists()
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(s))
    assert s["draws"] == 12
    # the chunk asked for, and as run: 8 draws, 2 chunks of 6 (as little padding as possible,
    # a multiple of the device count)
    assert s["study"]["chunk"] == 8 and s["chunk_run"] == 6
    c = s["controllers"]["st"]
    assert set(c) >= {"rmse_m", "max_error_m", "success_rate", "failures"}
    for k in ("rmse_m", "max_error_m"):
        assert set(c[k]) == {"mean", "p50", "p95", "p99"}
    d = _npz(out / "draws.npz")
    failed = d["st/failed"]
    assert d["st/rmse_m"].shape == (12,) and d["param_mass"].shape == (12,)
    assert d["param_inertia"].shape == (12, 3) and np.all(np.abs(d["param_inertia"] - 1) <= 0.05)
    assert np.all(d["param_arm"] == 1) and np.all(d["latency"] == 0)
    # failures: counted with their indices, never averaged in
    idx = np.flatnonzero(failed)
    assert 0 < idx.size < 12
    assert c["failures"] == {"count": int(idx.size), "indices": idx.tolist()}
    assert c["success_rate"] == pytest.approx(1 - idx.size / 12)
    assert failed[np.argmax(d["param_mass"])]  # the heaviest vehicle cannot hover
    # every statistic against NumPy's, from the per-draw values
    for k in ("rmse_m", "max_error_m"):
        ok = d[f"st/{k}"][~failed].astype(float)
        want = {"mean": ok.mean(), "p50": np.median(ok), "p95": np.percentile(ok, 95),
                "p99": np.percentile(ok, 99)}
        assert c[k] == pytest.approx(want, rel=1e-12), k
    mx = d["st/max_error_m"][~failed]
    assert np.all(mx == d["st/max_abs_error_m"][~failed].max(axis=1))
    assert d["st/error_series"].shape == (5, 300)  # envelope_draws x 3 s at 100 Hz
    assert c["rmse_m"]["mean"] < 0.5 * float(np.mean(d["st/rmse_m"]))  # failures are large


def test_reproducible_from_seed_and_index_independent_of_chunk(good_run, tmp_path):
    out, s = good_run
    s2 = mc.run_study(dict(GOOD, chunk=4, draws=7, envelope_draws=7), tmp_path)
    a, b = _npz(out / "draws.npz"), _npz(tmp_path / "draws.npz")
    # the random inputs of draw i are bit-identical whatever the chunking ...
    for k in ("param_mass", "param_inertia", "latency", "p0_offset"):
        np.testing.assert_array_equal(a[k][:7], b[k], err_msg=k)
    # ... the metrics agree to float32 rounding (XLA vectorises another batch size differently;
    # the same chunk size and device count, as a resume uses, is bit-identical)
    np.testing.assert_array_equal(a["st/failed"][:7], b["st/failed"])
    for k in ("st/rmse_m", "st/max_abs_error_m"):
        np.testing.assert_allclose(a[k][:7], b[k], rtol=1e-5, atol=1e-6, err_msg=k)
    assert s2["controllers"]["st"]["failures"]["indices"] == [
        i for i in s["controllers"]["st"]["failures"]["indices"] if i < 7]


def test_resume_after_sigkill_is_bit_identical(base_run, killed_run, tmp_path, monkeypatch):
    """`jaxquad montecarlo` SIGKILLed after its first chunk checkpoint, then resumed: the
    remaining chunks only are computed, and the outputs are the uninterrupted run's bytes."""
    ref, _ = base_run
    out = tmp_path / "out"
    shutil.copytree(killed_run, out)
    assert not (out / "summary.json").exists()
    assert not [p.name for p in out.iterdir() if p.name in FILES]
    _resume_writes_only_missing_chunks(out, monkeypatch)
    for f in FILES:
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f


def test_resume_after_sigint_is_bit_identical(base_run, base_toml, tmp_path, monkeypatch):
    """Ctrl-C (SIGINT) after the first chunk checkpoint: exit 130 with one line, no output
    file (not even a temporary) but the checkpoints; resumed, the uninterrupted run's bytes."""
    ref, _ = base_run
    out = tmp_path / "out"
    r = _interrupt(base_toml, out, signal.SIGINT)
    assert r.returncode == 130, r.stderr[-2000:]
    assert r.stderr.strip() == (f"jaxquad: interrupted; resume with: jaxquad montecarlo "
                                f"{base_toml} --out {out} --resume"), r.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == [".checkpoint"]
    _resume_writes_only_missing_chunks(out, monkeypatch)
    for f in FILES:
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f


def test_a_checkpoint_from_other_compiler_settings_is_not_reused(base_run, killed_run, tmp_path,
                                                                 capsys, monkeypatch):
    """XLA's settings change the float rounding: a checkpoint made under other XLA_FLAGS (or
    another jaxlib) is another study's checkpoint, and the resumed run starts afresh (reusing
    it silently would give outputs that are no uninterrupted run's)."""
    ref, _ = base_run
    out = tmp_path / "out"
    shutil.copytree(killed_run, out)
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_dump_to=/nowhere")
    capsys.readouterr()
    mc.run_study(BASE, out, resume=True, progress=False)
    assert "another study" in capsys.readouterr().err
    assert (out / "draws.npz").read_bytes() == (ref / "draws.npz").read_bytes()
    # the study's compiled program depends on the float width (float32 vs x64), its cache key
    # too: a float32 program cannot run the same study under x64
    study = dict(BASE, draws=4, chunk=2, envelope_draws=0)
    with jax.enable_x64(True):
        wide = mc.program_key(mc.from_dict(study))
    assert wide != mc.program_key(mc.from_dict(study))
    with pytest.raises(JaxquadError, match="chunk"):
        mc.run_study(study, chunk=0)


def test_sensing_noise_and_latency_change_results(good_run, tmp_path):
    out, s = good_run
    n = mc.run_study(NOISY, tmp_path)
    a, b = s["controllers"]["st"], n["controllers"]["st"]
    assert b["rmse_m"]["p50"] > 1.05 * a["rmse_m"]["p50"]
    d0, d1 = _npz(out / "draws.npz"), _npz(tmp_path / "draws.npz")
    np.testing.assert_array_equal(d0["param_mass"], d1["param_mass"])  # the same draws
    assert set(np.unique(d1["latency"])) == {0, 1, 2}
    assert np.all(d1["st/rmse_m"] != d0["st/rmse_m"])


def test_a_study_flies_the_sensing_chains_own_table():
    """[sensing] written with the chain's keys (a preset and changes, docs/sensing.md) is that
    chain: `study_sensing` is `sensing.from_table` of the table, each draw's sensing is the
    chain's own sampler's (`sensing.sample` of the draw's sensing key), the compiled program is
    another than the noise keys' or a changed table's, and the flights differ from perfect
    sensing's on the same draws."""
    from jaxquad.simulation import sensing as chain

    base = dict(BASE, duration=0.5, draws=2, envelope_draws=0)
    table = {"preset": "mocap", "dropout": 0.05}
    st = mc.from_dict(dict(base, sensing=table))
    assert mc.study_sensing(st) == chain.from_table(table) != chain.PRESETS["mocap"]
    inputs = mc.flight_inputs(st, "st", jnp.int32(1))
    _, _, k_sen = mc.sample_study_draw(st, jnp.int32(1))
    want = chain.sample(chain.from_table(table), k_sen)
    for x, y in zip(jax.tree_util.tree_leaves(inputs.draw.sensing),
                    jax.tree_util.tree_leaves(want)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    keys = {mc.program_key(mc.from_dict(dict(base, sensing=t)))
            for t in (table, {"preset": "mocap"}, {"position": 0.002}, {})}
    assert len(keys) == 4
    sensed = mc.run_study(st, None, progress=False)["controllers"]["st"]["rmse_m"]["mean"]
    plain = mc.run_study(base, None, progress=False)["controllers"]["st"]["rmse_m"]["mean"]
    assert sensed != pytest.approx(plain, rel=1e-3)


def test_numbers_reuse_the_compiled_program():
    """Studies that differ only in fractions / std / seed share one compiled chunk program."""
    a, b = mc.from_dict(BASE), mc.from_dict(dict(GOOD, seed=9))
    assert mc.program_key(a) == mc.program_key(b) and a.fingerprint() != b.fingerprint()


def test_zero_noise_zero_latency_is_the_plain_rollout():
    """A study's flights with every part of its sensing chain on but zero (noise std 0, a
    3-step command ring read at latency 0) and the controller designed for a nominal vehicle
    equal to the flown one fly the plain rollout to float32 rounding (not bit for bit: XLA
    fuses the programs differently)."""
    base = dict(scenario="circle", wind="persistent", duration=2.0, draws=3, seed=4,
                envelope_draws=0)
    plain = mc.from_dict(base)
    sensed = mc.from_dict(dict(base, uncertainty={"mass": 0.1}, sensing={
        "position": 1e-3, "velocity": 1e-2, "attitude": 1e-3, "rates": 1e-2, "latency_max": 3}))
    cfg = mc.flight_rollout_config(sensed, "st", log=False)
    assert cfg.sensing is not None and cfg.sensing.command_delay_max_ms == pytest.approx(15.0)
    assert isinstance(cfg.controller, C.Controller)
    nums = dict(mc.traced_numbers(sensed), std=np.zeros(4, np.float32),
                latency=np.asarray([0, 1], np.int32))
    nums["unc"] = dict(nums["unc"], mass=np.zeros((), nums["unc"]["mass"].dtype))
    idx = jnp.arange(3, dtype=jnp.int32)
    gains = C.super_twisting().default_gains()

    @jax.jit
    def both():
        out = []
        for study, n, c in ((plain, None, mc.flight_rollout_config(plain, "st", log=False)),
                            (sensed, nums, cfg)):
            inputs = jax.vmap(lambda i: mc.flight_inputs(study, "st", i, n))(idx)
            g, p, axes, x0 = mc.flight_args(study, gains, inputs)
            out.append(ro.rollout_batch(c, g, p, inputs.draw, axes, x0).metrics)
        return out

    a, b = both()
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-7)


def test_study_without_errors_matches_plain_rollout(tmp_path):
    """No parameter errors, no sensing, no offsets: the study is the plain rollout (no wrapper,
    no extra operation; equal to float32 rounding)."""
    # test_cli's montecarlo test runs this study too (its compiled chunk program)
    study = {"scenario": "circle", "wind": "persistent", "duration": 2.0, "draws": 3,
             "seed": 5, "chunk": 4, "controllers": ["pd"], "envelope_draws": 0}
    s = mc.run_study(study, tmp_path)
    st = mc.from_dict(study)
    sc = scn.get("circle", wind="persistent", duration=2.0)
    con = C.make("pd")
    cfg = ro.RolloutConfig(sc, con, integrator="euler", log=False)
    params = ro.default_params()

    @jax.jit
    def plain(nums, idx):  # draw i of the study's disturbance family, the plain rollout
        draws = jax.vmap(lambda i: mc.sample_study_draw(st, i, nums)[0])(idx)
        if hasattr(ro, "rollout_batch"):  # the rollout's own batched path
            return ro.rollout_batch(cfg, con.default_gains(), params, draws).metrics
        return jax.vmap(lambda d: ro.rollout(cfg, con.default_gains(), params, d).metrics)(
            draws)

    m = plain(mc.traced_numbers(st), jnp.arange(3, dtype=jnp.int32))
    d = _npz(tmp_path / "draws.npz")
    # the same graph of operations; XLA may fuse the larger program differently: 1 ulp
    np.testing.assert_allclose(d["pd/rmse_m"], np.asarray(m.rmse_m), rtol=1e-6, atol=0)
    np.testing.assert_allclose(d["pd/max_abs_error_m"], np.asarray(m.max_abs_error_m),
                               rtol=0, atol=2.5e-7)
    assert "pd/error_series" not in d
    r = d["pd/rmse_m"].astype(float)
    assert s["controllers"]["pd"]["rmse_m"]["mean"] == pytest.approx(r.mean(), rel=1e-12)


_SHARD = """
import json, sys, jax
from jaxquad.studies import montecarlo as mc
assert len(jax.devices()) == {n}, jax.devices()
s = mc.run_study(json.loads(sys.argv[1]))
print("SUMMARY" + json.dumps(s))
"""


def test_another_device_count_same_summary(good_run, request):
    """The study sharded over 2 devices (the shared 2-device process, tests/multidevice.py)
    and on the suite's 1 gives the same summary; where the suite's process has several
    devices, the other side is a fresh 1-device process."""
    _, s = good_run
    study = dict(GOOD, envelope_draws=12)  # every draw logged: both chunks one program
    assert multidevice.MC_STUDY == study
    if len(jax.devices()) == 1:
        s2 = multidevice.results_of(request.getfixturevalue("two_devices"), "montecarlo")
    else:
        env = dict(os.environ, XLA_FLAGS=xla_flags_with_devices(1), JAX_PLATFORMS="cpu")
        r = subprocess.run([sys.executable, "-c", _SHARD.format(n=1), json.dumps(study)],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        s2 = json.loads(r.stdout.split("SUMMARY", 1)[1])
    assert s2["chunk_run"] == 6 and s2["draws"] == 12
    a, b = s["controllers"]["st"], s2["controllers"]["st"]
    assert a["failures"] == b["failures"] and a["success_rate"] == b["success_rate"]
    for k in ("rmse_m", "max_error_m"):
        for q in ("mean", "p50", "p95", "p99"):
            assert b[k][q] == pytest.approx(a[k][q], rel=1e-5, abs=1e-6), (k, q)  # float32


def _write(tmp_path, text):
    p = tmp_path / "study.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,needle", [
    ("draws = 10\nbogus = 1\n", "unknown config key bogus"),
    ('draws = "ten"\n', "draws must be an integer"),
    ("draws = -5\n", "draws must be in [1, 1e7] (got -5)"),
    ('scenario = "moon"\n', "unknown scenario"),
    ('controllers = [{name = "st", gains = "no/such/gains.json"}]\n', "gains file not found"),
    ('controllers = ["st", "xx"]\n', "unknown controller"),
    ("[uncertainty]\nmass = 1.5\n", "uncertainty.mass"),
    ('[uncertainty]\nmass = {dist = "normal"}\n', "uncertainty.mass.std"),
    ('[uncertainty]\nmass = {dist = ["normal"]}\n', "uncertainty.mass.dist"),  # a traceback
    ('[uncertainty]\nmass = {dist = {a = 1}}\n', "uncertainty.mass.dist"),
    ('controllers = [{name = "st", gains = "null.json"}]\n', "gain k_n must be a number"),
    ("[sensing]\nlatency = 3\nlatency_max = 1\n", "latency_max"),
    ("[sensing]\nlatency = 1.5\n", "sensing.latency must be an integer"),
    ('[sensing]\npreset = "mocap"\nposition = 0.1\n', "sensing.position and sensing.preset"),
    ('[sensing]\npreset = "nope"\n', "sensing.preset must be one of perfect, mocap"),
    ("[sensing]\nmocap_rate_hz = 5000.0\n", "sensing.mocap_rate_hz (5000"),
    ("[initial]\nspin = 1.0\n", "unknown config key initial.spin"),
    ("draws = [\n", "cannot parse"),
    ("draws = 1099511627776\n", "draws must be in [1, 1e7]"),
    ("duration = 1e-30\n", "at least one control period"),
    ("dt = 1e-300\n", "dt must be in"),
    ("[sensing]\nlatency_max = 1000000\n", "sensing.latency_max must be in [0, 1000]"),
    ("[uncertainty]\nmass = 1" + "0" * 400 + "\n", "uncertainty.mass must be finite"),
    # labels name draws.npz's arrays: a NUL truncated them all to one name, a 70k-character
    # one failed after the whole study (the zip format's name limit)
    ('controllers = [{name = "st", label = "a\\u0000b"}]\n', "label must be at most 100"),
    ('controllers = [{name = "st", label = "' + "L" * 70000 + '"}]\n', "label must be at most"),
    ('controllers = [{name = "st", label = "a/b"}]\n', "without '/'"),
])
def test_bad_config_one_line_exit_2_nothing_written(tmp_path, capsys, text, needle):
    (tmp_path / "null.json").write_text('{"k_n": null}')
    cfg = _write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["montecarlo", str(cfg), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not out.exists()


def test_missing_config_and_gains_file_relative_to_config(tmp_path, capsys):
    out = tmp_path / "out"
    cfg = _write(tmp_path, "draws = 2\nduration = 0.5\n")
    assert main(["montecarlo", str(cfg), "--out", "/proc/jaxquad-cannot-write"]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["montecarlo", str(tmp_path / "nope.toml"), "--out", str(out)]) == 2
    assert "config file not found" in capsys.readouterr().err
    (tmp_path / "g.json").write_text(json.dumps({"tuned": {"k_n": 3.0}}))
    st = mc.load(_write(tmp_path, 'controllers = [{name = "st", gains = "g.json", '
                                  'label = "tuned"}, "st"]\n'))
    assert [c.label for c in st.controllers] == ["tuned", "st"]
    assert st.controllers[0].gains == {"tuned": {"k_n": 3.0}}
    assert not out.exists()


def test_example_configs_validate():
    folder = ROOT / "jaxquad" / "configs" / "montecarlo"
    files = sorted(folder.glob("*.toml"))
    assert {f.name for f in files} >= {"benchmark.toml", "circle-robustness.toml"}
    for f in files:
        mc.load(f)
    b = mc.load(folder / "benchmark.toml")
    assert b.draws == 10000 and b[""]["duration"] == 30.0 and b[""]["wind"] == "persistent"


def test_a_seed_takes_all_64_bits():
    """The study's seed range is every command's, [0, 2**63 - 1]: the traced seed is the
    data of key(seed), so seeds that differ only above bit 32 draw differently, and one below
    2**32 draws as it always did."""
    import jax

    import jaxquad.studies.montecarlo as mc

    for seed in (0, 7, 2 ** 32 + 7, 2 ** 63 - 1):
        words = mc.traced_numbers(mc.from_dict({"seed": seed, "duration": 0.5, "draws": 1}))
        with jax.enable_x64(True):
            want = np.asarray(jax.random.key_data(jax.random.key(seed)))
        got = np.asarray(jax.random.key_data(jax.random.wrap_key_data(words["seed"])))
        np.testing.assert_array_equal(got, want)
    with pytest.raises(JaxquadError, match="seed"):
        mc.from_dict({"seed": 2 ** 63, "duration": 0.5})
