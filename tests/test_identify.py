"""Vehicle identification: a vehicle with hidden parameters is flown, recorded with sensing
noise, and identified from the log; the fit must recover what is known, say what the flight
cannot tell, continue an interrupted fit exactly, and refuse bad logs in one line.

All the fits here are of logs of one shape, so that they share compiled programs."""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.cli.commands import main
from jaxquad.io.flightlog import read_flight_log, write_flight_log
from jaxquad.model.params import ardrone2
from jaxquad.model.vehicles import resolve_vehicle
from jaxquad.studies import identify as idf

DURATION = 20.0  # s: two segments of 10 s
NOMINAL = ardrone2()
# mass +10 %, inertia x (1.15, 0.9, 1.2), drag area x 1.4, motors with a 30 ms lag
HIDDEN = NOMINAL.scaled(mass=1.1, inertia=jnp.diag(jnp.array([1.15, 0.9, 1.2])),
                        drag_area=1.4).replace(motor_tau=0.03)
# how close each recovered field must be, relative
TOLERANCE = {"mass": 0.02, "inertia": 0.10, "drag_area": 0.10, "motor_tau": 0.20}


def _true(name):
    return idf._value(_f64(HIDDEN), name)


def _f64(params):
    import jax

    return jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.float64), params)


@pytest.fixture(scope="module")
def flight():
    return idf.recorded_flight(HIDDEN, DURATION, seed=1)


@pytest.fixture(scope="module")
def csv_log(flight, tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "flight.csv"
    write_flight_log(path, flight)
    return path


@pytest.fixture(scope="module")
def cli_fit(csv_log, tmp_path_factory):
    """`jaxquad identify` of the flight's CSV log: its output folder, the `Fit` it computed
    (one fit serves the CLI's tests and the fit's own), and how many programs its optimizer
    steps compiled."""
    out = tmp_path_factory.mktemp("cli") / "id"
    real, fits = idf.identify, []

    def kept(*args, **kw):
        fits.append(real(*args, **kw))
        return fits[-1]

    before = idf._optimizer_step._cache_size()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(idf, "identify", kept)
        assert main(["identify", str(csv_log), "--out", str(out), "--quiet"]) == 0
    assert len(fits) == 1
    return out, fits[0], idf._optimizer_step._cache_size() - before


@pytest.fixture(scope="module")
def fit(cli_fit):
    return cli_fit[1]


@pytest.fixture(scope="module")
def cli_out(cli_fit):
    return cli_fit[0]


def test_the_optimizer_steps_of_a_fit_share_one_program(cli_fit):
    """The first step's state is typed as the later steps' (no second compile of the step)."""
    assert cli_fit[2] <= 1


def test_the_hidden_vehicle_is_recovered_within_tolerance_and_three_sigma(fit):
    for name, tol in TOLERANCE.items():
        est, se, true = fit.estimates[name], fit.standard_errors[name], _true(name)
        rel = np.abs(est - true) / true
        assert np.all(rel < tol), (name, est, true, rel)
        assert np.all(np.abs(est - true) < 3 * se), (name, est, true, se)
        # the fit moved from the nominal vehicle towards the truth (not just stayed put)
        assert np.all(np.abs(est - true) < np.abs(_value_start(name) - true) + 1e-12), name
    # the nuisance parameters: no wind, no bias in this flight, within 3 sigma
    assert np.all(np.abs(fit.wind) < 3 * fit.wind_se), (fit.wind, fit.wind_se)
    assert np.all(np.abs(fit.gyro_bias) < 3 * fit.gyro_bias_se)


def _value_start(name):
    import jax

    with jax.enable_x64(True):
        return idf._value(_f64(idf.start_vehicle(NOMINAL, idf.DEFAULT_FIT)), name)


def test_residuals_and_noise_match_the_sensing_noise(fit):
    # the model explains the log down to its noise: per axis RMS within 15 % of the noise
    truth = idf.Noise()
    for i, name in enumerate(idf.SIGNALS):
        assert np.all(np.abs(fit.residuals[name] / truth[i] - 1) < 0.15), (name,
                                                                          fit.residuals[name])
        assert abs(fit.noise[i] / truth[i] - 1) < 0.15, (name, fit.noise[i])
    assert fit.windows == 2 * int((DURATION / 2 - idf.MOTOR_SETTLE_S) / 0.5)


@pytest.mark.thorough  # its own flights and fit; benchmarks/identify_numbers.py --hover too
def test_a_hover_leaves_the_inertia_poorly_determined_and_says_why():
    hover = idf.recorded_flight(HIDDEN, DURATION, hover=True, seed=2)
    fit = idf.identify(hover, NOMINAL)
    assert "inertia" in fit.poorly_determined, fit.poorly_determined
    assert "excites" in fit.poorly_determined["inertia"]
    # what a hover does determine: the mass (thrust against weight), to 2 %
    assert "mass" not in fit.poorly_determined
    assert abs(fit.estimates["mass"] / _true("mass") - 1) < 0.02


@pytest.mark.thorough  # the CLI's resume test below checks the same in the default run
def test_a_fit_continued_from_a_checkpoint_is_the_uninterrupted_fit(flight):
    settings = idf.Settings(iterations=4, refine=1)
    saved = {}
    whole = idf.identify(flight, NOMINAL, settings, checkpoint=lambda it, st: saved.update(
        {it: st}), checkpoint_every=2)
    assert list(saved) == [2]
    resumed = idf.identify(flight, NOMINAL, settings, state=saved[2])
    for name in whole.estimates:
        np.testing.assert_array_equal(resumed.estimates[name], whole.estimates[name])
    assert resumed.history == whole.history


def test_cli_writes_a_vehicle_file_that_flies_the_fitted_vehicle(csv_log, cli_out, capsys):
    out = cli_out
    assert sorted(p.name for p in out.iterdir()) == ["fit.json", "fit.png", "vehicle.toml"]
    vehicle, _ = resolve_vehicle(str(out / "vehicle.toml"))
    record = json.loads((out / "fit.json").read_text())
    for name, tol in TOLERANCE.items():
        est = np.asarray(record["estimates"][name]["value"])
        assert np.all(np.abs(est - _true(name)) / _true(name) < tol), name
        np.testing.assert_allclose(idf._value(_f64(vehicle), name), est, rtol=1e-12)
    assert record["estimates"]["mass"]["unit"] == "kg"
    assert set(record["residuals_rms"]) == set(idf.SIGNALS)
    assert set(record["poorly_determined"]) <= set(idf.DEFAULT_FIT)
    assert (out / "vehicle.toml").read_text().startswith("# identified by jaxquad identify")
    # a second run into the same folder is refused, the first one's files kept
    before = (out / "fit.json").read_bytes()
    capsys.readouterr()
    assert main(["identify", str(csv_log), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--force" in err
    assert (out / "fit.json").read_bytes() == before


def test_cli_resume_continues_an_interrupted_fit(csv_log, cli_out, tmp_path, monkeypatch):
    import jaxquad.cli.identify as cli

    whole = cli_out
    real = idf.identify
    monkeypatch.setattr(cli, "CHECKPOINT_EVERY", 2)

    def interrupted(*args, progress=None, **kw):
        def stop(it, cost):
            if it == 3:
                raise KeyboardInterrupt
        return real(*args, progress=stop, **kw)

    monkeypatch.setattr(idf, "identify", interrupted)
    out = tmp_path / "cut"
    assert main(["identify", str(csv_log), "--out", str(out), "--quiet"]) == 130
    assert (out / "checkpoint.npz").is_file() and not (out / "fit.json").exists()
    monkeypatch.setattr(idf, "identify", real)
    # another log (or other options) cannot continue this checkpoint
    assert main(["identify", str(csv_log), "--out", str(out), "--quiet", "--resume",
                 "--window", "0.25"]) == 2
    assert main(["identify", str(csv_log), "--out", str(out), "--quiet", "--resume"]) == 0
    a = json.loads((whole / "fit.json").read_text())
    b = json.loads((out / "fit.json").read_text())
    assert a["estimates"] == b["estimates"] and a["history"] == b["history"]
    assert not (out / "checkpoint.npz").exists()


def _write(path, log):
    write_flight_log(path, log)
    return str(path)


@pytest.mark.parametrize("case", ["normalised-thrust", "too-short", "bad-fit", "bad-window",
                                  "resume-nothing", "non-unit-quaternion"])
def test_cli_refuses_bad_input_in_one_line(case, flight, tmp_path, capsys):
    log = flight
    args, expect = [], ""
    if case == "normalised-thrust":  # thrust per unit mass (m/s^2) in the N columns
        log = log._replace(f=log.f / float(NOMINAL.mass) / 10)
        expect = "f1..f4"
    elif case == "too-short":
        keep = np.arange(len(log.t)) < 100  # 0.5 s: shorter than the motors' settling + 1 window
        log = log._replace(**{k: getattr(log, k)[keep] for k in ("t", "p", "v", "R", "Omega",
                                                                  "f", "segment")})
        expect = "--window"
    elif case == "bad-fit":
        args, expect = ["--fit", "mass,wingspan"], "wingspan"
    elif case == "bad-window":
        args, expect = ["--window", "-1"], "--window"
    elif case == "resume-nothing":
        args, expect = ["--resume"], "no checkpoint"
    path = _write(tmp_path / "log.csv", log)
    if case == "non-unit-quaternion":
        lines = (tmp_path / "log.csv").read_text().splitlines()
        cols = lines[0].split(",")
        row = lines[5].split(",")
        row[cols.index("qw")] = str(float(row[cols.index("qw")]) * 1.5)
        lines[5] = ",".join(row)
        (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
        expect = "row 6"
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["identify", path, "--out", str(out), "--quiet", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxquad: error: ") and err.count("\n") == 1, err
    assert expect in err, err
    assert not out.exists() or not any(out.iterdir())


def test_thrust_units_are_checked_against_the_weight(flight):
    idf.check_thrust_units(flight, NOMINAL)  # newtons: accepted
    with pytest.raises(idf.JaxquadError, match="f1..f4"):
        idf.check_thrust_units(flight._replace(f=flight.f * 1000 / 9.81), NOMINAL)  # grams
    assert math.isclose(float(np.mean(np.sum(flight.f, axis=1))),
                        float(HIDDEN.mass * HIDDEN.gravity), rel_tol=0.05)


def test_the_csv_round_trip_gives_the_same_windows(flight, csv_log):
    back = read_flight_log(csv_log)
    a, _ = idf.windows(flight, 0.5, idf.MOTOR_SETTLE_S)
    b, _ = idf.windows(back, 0.5, idf.MOTOR_SETTLE_S)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)
