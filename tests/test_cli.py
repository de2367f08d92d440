import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxquad.cli import main


def test_simulate_writes_outputs(tmp_path):
    out = tmp_path / "run"
    assert main(["simulate", "circle", "--duration", "6", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    for k in ["rmse_m", "max_abs_error_m", "attitude_error_mean", "chattering_index",
              "saturation_fraction", "failed"]:
        assert k in m
    assert len(m["max_abs_error_m"]) == 3 and m["rmse_m"] < 0.01
    log = np.load(out / "log.npz")
    assert log["p"].shape == (1200, 3) and log["ref_p"].shape == (1200, 3)
    assert (out / "flight.png").stat().st_size > 10_000
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left


def test_simulate_accepts_tuner_gains_file(tmp_path):
    """A tuner's gains.json flies its "tuned" gains: the same run as those gains given plainly,
    not the "initial" ones nor the defaults."""
    files = {"tuner": {"initial": {"k_n": 2.0}, "tuned": {"k_n": 3.0, "H_n": 5.0}},
             "plain": {"k_n": 3.0, "H_n": 5.0}, "initial": {"k_n": 2.0}}
    rmse = {}
    for name, gains in files.items():
        gf = tmp_path / f"{name}.json"
        gf.write_text(json.dumps(gains))
        assert main(["simulate", "circle", "--duration", "3", "--wind", "persistent",
                     "--gains", str(gf), "--out", str(tmp_path / name)]) == 0
        rmse[name] = json.loads((tmp_path / name / "metrics.json").read_text())["rmse_m"]
    assert rmse["tuner"] == rmse["plain"], rmse
    assert rmse["tuner"] != rmse["initial"], rmse


@pytest.mark.parametrize("argv, word", [
    (["simulate", "nowhere", "--out", "X"], "unknown scenario"),
    (["simulate", "circle", "--wind", "tornado", "--out", "X"], "invalid choice"),
    (["simulate", "circle", "--duration", "-1", "--out", "X"], "duration"),
    (["simulate", "circle", "--gains", "missing.json", "--out", "X"], "not found"),
    # reachable only from Python (an OS argv cannot hold a NUL): open() raises ValueError
    (["simulate", "circle", "--gains", "g\x00.json", "--out", "X"], "cannot read gains file"),
    (["simulate", "circle", "--gains", ".", "--out", "X"], "is a folder"),
    (["simulate", "circle", "--out", "X\x00"], "NUL"),
    (["tune", "c\x00.toml", "--out", "X"], "cannot read config"),
    (["montecarlo", "c\x00.toml", "--out", "X"], "cannot read config"),
    (["simulate", "circle"], "--out"),
    (["frobnicate"], "invalid choice"),
    # checked before anything runs (these ran the simulation or the benchmark first)
    (["figures", "--only", "fig10", "--out", "/proc/jaxquad-x"], "cannot be written"),
    (["figures", "--only", "fig10", "--duration", "0.001", "--out", "X"], "--duration"),
    (["figures", "--only", "fig10", "--duration", "5e5", "--out", "X"], "--duration"),
    (["bench", "--json", ""], "--json"),
    (["bench", "--json", "/proc/jaxquad-x.json"], "cannot be written"),
    (["bench", "--duration", "0.0001"], "--duration must be in [0.005, 3600]"),
    (["bench", "--memory-horizons", "10", "0.001"], "--memory-horizons"),
])
def test_bad_input_one_line_exit_2(tmp_path, capsys, argv, word):
    argv = [a if a != "X" else str(tmp_path / "never") for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxquad: error:") and len(err.splitlines()) == 1 and word in err
    assert "\x00" not in err  # a NUL in the user's path is shown escaped
    assert not (tmp_path / "never").exists()


def test_bad_gains_file_content(tmp_path, capsys):
    gf = tmp_path / "g.json"
    for text, word in [("{not json", "cannot read"), (b"{\xff}", "cannot read"),
                       ("[1, 2]", "must hold a JSON object"), ('{"k_x": 1}', "unknown gain"),
                       ('{"k_n": -1}', "k_n"), ('{"k_n": "fast"}', "k_n"),
                       ('{"k_n": null}', "gain k_n must be a number"),  # was a traceback
                       ('{"k_n": "2.5"}', "gain k_n must be a number"),  # was read as 2.5
                       ('{"k_n": true}', "gain k_n must be a number"),  # was read as 1.0
                       ('{"k_n": []}', "gain k_n must be a number"),
                       ('{"k_n": -1, "k_n": 2.5}', "duplicate key 'k_n'")]:
        gf.write_bytes(text if isinstance(text, bytes) else text.encode())
        assert main(["simulate", "circle", "--gains", str(gf), "--out",
                     str(tmp_path / "never")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and word in err, err
    assert not (tmp_path / "never").exists()


def test_an_output_name_taken_by_a_folder_is_refused_before_the_run(tmp_path, capsys):
    """simulate / compare / tune / montecarlo with one of their output files already a folder
    (or montecarlo's .checkpoint a file): one line, exit 2, before any run writes anything
    (simulate wrote log.npz and flight.png, then failed on metrics.json with a traceback)."""
    tune_cfg = tmp_path / "t.toml"
    tune_cfg.write_text('duration = 0.5\niterations = 1\n[draws]\ntrain = 2\nvalidation = 2\n')
    mc_cfg = tmp_path / "m.toml"
    mc_cfg.write_text("duration = 0.5\ndraws = 2\n")
    cases = [(["simulate", "circle", "--duration", "1"], "metrics.json", "its output metrics.json"),
             (["compare", "--duration", "1"], "comparison.md", "its output comparison.md"),
             (["tune", str(tune_cfg), "--quiet"], "gains.json", "its output gains.json"),
             (["montecarlo", str(mc_cfg), "--quiet"], "summary.json", "its output summary.json"),
             (["montecarlo", str(mc_cfg), "--quiet"], ".checkpoint", ".checkpoint exists and is")]
    for i, (argv, taken, word) in enumerate(cases):
        out = tmp_path / f"o{i}"
        out.mkdir()
        if taken == ".checkpoint":
            (out / taken).write_text("a file")
        else:
            (out / taken).mkdir()
        assert main(argv + ["--out", str(out)]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and word in err, (argv, err)
        assert sorted(p.name for p in out.iterdir()) == [taken], argv


def test_console_script_scenarios():
    """The `jaxquad` console script that `pip install` puts next to the interpreter."""
    script = Path(sys.executable).with_name("jaxquad")
    assert script.is_file(), f"{script} missing: install the project (pip install -e .)"
    r = subprocess.run([str(script), "scenarios"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    for name in ["sim-nominal", "sim-gust", "sim-wind", "circle", "circle-fan", "lemniscate",
                 "hover-fan"]:
        assert name in r.stdout


def test_module_entry_point_and_version(tmp_path):
    """`python -m jaxquad` is the same command line as the script, and --version prints the
    package's version."""
    import jaxquad

    r = subprocess.run([sys.executable, "-m", "jaxquad", "--version"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"jaxquad {jaxquad.__version__}", r
    r = subprocess.run([sys.executable, "-m", "jaxquad", "simulate", "no-such-scenario",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r
    assert "unknown scenario 'no-such-scenario'" in r.stderr and not (tmp_path / "out").exists()


def test_main_restores_the_callers_gc_thresholds(monkeypatch, capsys, tmp_path):
    """`main` raises Python's GC thresholds while a command runs (faster traces) and gives a
    caller's back afterwards, also when the command fails."""
    import gc

    import jaxquad.cli as cli

    during, real = [], cli.cmd_scenarios
    monkeypatch.setattr(cli, "cmd_scenarios", lambda args: during.append(gc.get_threshold())
                        or real(args))
    before = gc.get_threshold()
    try:
        gc.set_threshold(1234, 5, 6)
        assert main(["scenarios"]) == 0
        assert during == [(100_000, 20, 10)] and gc.get_threshold() == (1234, 5, 6)
        assert main(["simulate", "no-such-scenario", "--out", str(tmp_path / "x")]) == 2
        assert gc.get_threshold() == (1234, 5, 6)
    finally:
        gc.set_threshold(*before)
