"""Fuzzing of the config loaders and of every CLI command.

Generated inputs, valid and invalid (wrong types, unknown keys, out-of-range and non-finite
numbers, truncated TOML, garbage bytes, odd paths).  For each: no traceback, exit status 0 or 2,
on 2 one line `jaxquad: error: ...` naming the offending key or value, and nothing left behind
in --out.

The CLI fuzzing runs `jaxquad.cli.main` in-process.  A valid input must not start a long
computation, so the expensive step of each command (the rollout of `simulate`, the comparison,
the tuning loop, the Monte Carlo study) is replaced by a stub that raises `_Accepted` *after* the
command's own validation: an accepted input is one that would run.  The real commands run end to
end in a few subprocesses at the bottom, and for real in tests/test_reliability.py.

Example counts (hypothesis max_examples; `FUZZ_SCALE` multiplies them with JAXQUAD_FULL=1):
see `N_*` below; together well over 1000 generated inputs per run, fresh ones every run (a
failure prints the seed that reproduces it: `@seed(...)` or `--hypothesis-seed`).  Failures
found this way stay as `@example` cases.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import io
import json
import math
import os
import re
import string
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import optax
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from jaxquad.control import controllers as ctl
from jaxquad.model import dynamics
from jaxquad.simulation import scenarios as scn
from jaxquad.cli.commands import main
from jaxquad.errors import JaxquadError
from tuning import config as tc
from tuning.loop import GRADIENTS, PRIMARY_GAINS, SCHEDULES
from tuning.objective import AGGREGATES

FULL = os.environ.get("JAXQUAD_FULL", "") == "1"
FUZZ_SCALE = 5 if FULL else 1
N_TUNE_DICT = 600 * FUZZ_SCALE      # tuning.config.from_dict
N_TUNE_TOML = 50 * FUZZ_SCALE       # jaxquad tune CONFIG (TOML text through the CLI)
N_TUNE_BYTES = 100 * FUZZ_SCALE     # jaxquad tune on truncated / corrupted / garbage files
N_ARGV = 250 * FUZZ_SCALE           # jaxquad simulate / compare / scenarios argv
N_MC = 150 * FUZZ_SCALE             # the Monte Carlo loader and `jaxquad montecarlo`
# N_VEHICLE (below): vehicle files through simulate and tune

# Fresh examples every run (not derandomized): the fuzzing explores; print_blob shows how to
# reproduce a failure.
_FUZZ = settings(deadline=None, print_blob=True,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                        HealthCheck.function_scoped_fixture])


def fuzz(n: int) -> settings:
    return settings(_FUZZ, max_examples=n)

# Every test here is a fuzz study: a small one in CI, FUZZ_SCALE times larger with JAXQUAD_FULL=1.
pytestmark = pytest.mark.slow

HAS_MC = importlib.util.find_spec("jaxquad.studies.montecarlo") is not None
# the session's compilation cache (tests/conftest.py), for main() and the subprocesses
_SESSION_CACHE = jax.config.jax_compilation_cache_dir

# --- generators --------------------------------------------------------------------------------

# The names each choice allows, from their registries.
CONTROLLERS = tuple(ctl.CONTROLLERS)
INTEGRATORS = tuple(dynamics.INTEGRATORS)
# Every gain name of every controller (a gains file naming one is not an unknown gain).
GAIN_NAMES = {f.name for c in CONTROLLERS for f in dataclasses.fields(ctl.make(c).default_gains())}
OPTIMIZERS = ("adam", "sgd", "adamw", "lion", "rmsprop", "adagrad", "nadam", "radam",
              "adabelief", "adamax", "amsgrad")

# Printable text including the troublemakers of a one-line message and of a path.
_odd = st.sampled_from(["\n", "\r", "\t", " ", "'", '"', "\\", "/", "..", "\x00", "é", "→"])
text = st.lists(st.one_of(st.sampled_from(string.ascii_letters + string.digits + "-_."), _odd),
                max_size=12).map("".join)
ident = st.text(string.ascii_lowercase + "_", min_size=1, max_size=12)
nonfinite = st.sampled_from([math.nan, math.inf, -math.inf])
wrong_scalar = st.one_of(text, st.booleans(), st.lists(st.integers(0, 3), max_size=3),
                         st.dictionaries(ident, st.integers(0, 3), max_size=2))


def _num(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def _positive(hi=None):
    """Any finite float > 0 (up to `hi`)."""
    return st.floats(0.0, hi, exclude_min=True, allow_nan=False, allow_infinity=False)


INT64_MAX = 2 ** 63 - 1  # the largest TOML integer

# Valid values of every tune key, over each key's whole range (the ranges written
# independently of tuning/config.py's rules; the names from their registries).
VALID_TUNE = {
    ("", "scenario"): st.sampled_from(scn.names()),
    ("", "wind"): st.sampled_from(scn.WINDS),
    ("", "duration"): _num(0.005, 1e5),
    ("", "iterations"): st.integers(1, 10 ** 6),
    ("", "integrator"): st.sampled_from(INTEGRATORS),
    ("draws", "train"): st.integers(1, 65536),
    ("draws", "validation"): st.integers(1, 65536),
    ("draws", "seed"): st.integers(0, INT64_MAX),
    ("optimizer", "name"): st.sampled_from(OPTIMIZERS),
    ("optimizer", "learning_rate"): _positive(),
    ("optimizer", "schedule"): st.sampled_from(tuple(SCHEDULES)),
    ("optimizer", "clip_norm"): _positive(),
    ("tune", "checkpoint_every"): st.integers(1, INT64_MAX),
    ("tune", "validate_every"): st.integers(1, INT64_MAX),
    ("tune", "patience"): st.integers(1, INT64_MAX),
    ("tune", "gradient"): st.sampled_from(GRADIENTS),
    ("tune", "remat_chunk"): st.integers(0, INT64_MAX),
    ("tune", "remat_steps"): st.booleans(),
    # the default bounds hold the scaled start (a gain with tune.bounds starts at the nearest one)
    ("tune", "start_scale"): _num(0.05, 20.0),
    **{("cost", k): _num(0.0, 1.7e308) for k in ("position", "attitude", "effort",
                                                 "chattering", "saturation", "failure")},
    ("cost", "aggregate"): st.sampled_from(AGGREGATES),
    ("cost", "alpha"): _positive(1.0),
}

# Invalid numbers of each numeric key: (below, above) the valid range.
OUT_OF_RANGE = {
    ("", "duration"): st.one_of(_num(-1e9, 0.0049), _num(1.0001e5, 1e300)),
    ("", "iterations"): st.integers(-10 ** 6, 0),
    ("draws", "train"): st.one_of(st.integers(-10 ** 6, 0), st.integers(65537, 2 ** 70)),
    ("draws", "validation"): st.one_of(st.integers(-10 ** 6, 0), st.integers(65537, 2 ** 70)),
    ("draws", "seed"): st.one_of(st.integers(-2 ** 70, -1), st.integers(2 ** 63, 2 ** 80)),
    ("optimizer", "learning_rate"): _num(-1e9, 0.0),
    ("optimizer", "clip_norm"): _num(-1e9, 0.0),
    ("tune", "checkpoint_every"): st.integers(-100, 0),
    ("tune", "validate_every"): st.integers(-100, 0),
    ("tune", "patience"): st.integers(-100, 0),
    ("tune", "remat_chunk"): st.integers(-100, -1),
    ("tune", "start_scale"): _num(-1e9, 0.0),
    **{("cost", k): _num(-1e9, -1e-300) for k in ("position", "attitude", "effort",
                                                  "chattering", "saturation", "failure")},
    ("cost", "alpha"): st.one_of(_num(-1e9, 0.0), _num(1.0000001, 1e9)),
}

CHOICE_KEYS = {("", "controller"), ("", "integrator"), ("optimizer", "schedule"),
               ("tune", "gradient"), ("cost", "aggregate")}


def _key_name(section, key):
    return f"{section}.{key}" if section else key


def _set(doc: dict, section: str, key: str, value) -> None:
    if section:
        doc.setdefault(section, {})[key] = value
    else:
        doc[key] = value


@st.composite
def valid_tune_dict(draw, small_draws=False):
    """A valid tune config (a random subset of keys), gains and bounds consistent."""
    doc: dict = {}
    controller = draw(st.sampled_from(CONTROLLERS))
    if controller != "st" or draw(st.booleans()):
        doc["controller"] = controller
    for (section, key), strat in VALID_TUNE.items():
        if draw(st.integers(0, 3)) == 0:
            if small_draws and section == "draws" and key != "seed":
                strat = st.integers(1, 3)
            _set(doc, section, key, draw(strat))
    primary = list(PRIMARY_GAINS[controller])
    tuned = primary
    if draw(st.booleans()):
        tuned = draw(st.lists(st.sampled_from(primary), min_size=1, max_size=4, unique=True))
        _set(doc, "tune", "gains", tuned)
    if draw(st.booleans()):
        bounds = {}
        for g in draw(st.lists(st.sampled_from(tuned), max_size=len(tuned), unique=True)):
            lo = draw(_num(1e-6, 1e3))
            bounds[g] = [lo, lo * draw(_num(1.001, 1e4))]
        _set(doc, "tune", "bounds", bounds)
    return doc


@st.composite
def invalid_value(draw, section: str, key: str):
    """(a value the loader must refuse for this key, substrings one of which the message has)."""
    typ = tc.SCHEMA[section][key].type
    name = _key_name(section, key)
    if typ is float:
        options = [st.one_of(text, st.booleans(), st.lists(st.integers(), max_size=2)),
                   nonfinite]
    elif typ is int:
        options = [st.one_of(text, st.booleans(), _num(-1e6, 1e6))]
    elif typ is str:
        options = [st.one_of(st.integers(), _num(-1, 1), st.booleans(),
                             st.lists(ident, max_size=2))]
    elif typ is bool:
        options = [st.one_of(text, st.integers(), _num(-1, 1))]
    elif section == "uncertainty":  # a fraction in [0, 1) or a {dist = ...} table
        below, above = _num(-1e9, -1e-300), _num(1.0, 1e9)
        options = [st.one_of(text, st.booleans(), st.lists(st.integers(), max_size=2)),
                   nonfinite, st.one_of(below, above, st.integers(1, INT64_MAX),
                                        st.integers(-INT64_MAX, -1)),
                   st.one_of(below, above).map(lambda f: {"dist": "uniform", "fraction": f}),
                   below.map(lambda v: {"dist": "normal", "std": v}),
                   st.just({"dist": "normal"}),
                   ident.filter(lambda d: d not in ("uniform", "normal")).map(
                       lambda d: {"dist": d})]
    elif typ is list:  # tune.gains
        options = [st.one_of(text, st.integers(), st.booleans()), st.just([]),
                   st.lists(st.integers(), min_size=1, max_size=3),
                   st.sampled_from(PRIMARY_GAINS["st"]).map(lambda g: [g, g])]
    else:  # tune.bounds
        options = [st.one_of(text, st.integers(), st.lists(st.integers(), max_size=2)),
                   st.tuples(st.sampled_from(PRIMARY_GAINS["st"]),
                             st.one_of(text, st.lists(_num(-10, 10), max_size=4)
                                       .filter(lambda b: len(b) != 2 or not 0 < b[0] < b[1]),
                                       st.just([1.0, math.inf]), st.just([math.nan, 1.0])))
                   .map(lambda kv: {kv[0]: kv[1]})]
    if (section, key) in OUT_OF_RANGE:
        options.append(OUT_OF_RANGE[(section, key)])
    if (section, key) in CHOICE_KEYS:
        allowed = tc.SCHEMA[section][key].choices
        options.append(ident.filter(lambda s: s not in allowed))
    value = draw(st.one_of(*options))
    return value, [name]


@st.composite
def invalid_late_value(draw):
    """Values from_dict passes on and the Tuner refuses (scenario, wind, optimizer, gain names):
    (section, key, value, message substrings)."""
    kind = draw(st.sampled_from(["scenario", "wind", "optimizer", "gain", "bound"]))
    bad = draw(ident.filter(lambda s: s not in scn.SCENARIOS and s not in scn.WINDS
                            and not hasattr(optax, s)))
    if kind == "scenario":
        return "", "scenario", bad, [repr(bad)]
    if kind == "wind":
        return "", "wind", bad, [repr(bad)]
    if kind == "optimizer":
        return "optimizer", "name", bad, [repr(bad)]
    if kind == "gain":
        return "tune", "gains", [bad], ["tune.gains", repr(bad)]
    return "tune", "bounds", {bad: [1.0, 2.0]}, [f"tune.bounds.{bad}"]


@st.composite
def tune_case(draw, small_draws=False, late=False):
    """(config dict, None if valid else the substrings one of which the message must have)."""
    doc = draw(valid_tune_dict(small_draws))
    kinds = ["valid", "value", "unknown", "section"] + (["late"] if late else [])
    kind = draw(st.sampled_from(kinds))
    if kind == "valid":
        return doc, None
    if kind == "value":
        section, key = draw(st.sampled_from([(s, k) for s in tc.SCHEMA for k in tc.SCHEMA[s]]))
        value, expect = draw(invalid_value(section, key))
        _set(doc, section, key, value)
        return doc, expect
    if kind == "unknown":
        section = draw(st.sampled_from(list(tc.SCHEMA)))
        known = set(tc.SCHEMA[section]) | (set(tc.SCHEMA) if not section else set())
        key = draw(ident.filter(lambda k: k not in known))
        _set(doc, section, key, draw(st.one_of(st.integers(), text)))
        return doc, [_key_name(section, key)]
    if kind == "section":
        section = draw(st.sampled_from([s for s in tc.SCHEMA if s]))
        doc[section] = draw(st.one_of(st.integers(), text, st.lists(st.integers(), max_size=2)))
        return doc, [section]
    section, key, value, expect = draw(invalid_late_value())
    if key == "bounds":
        doc.setdefault("tune", {}).pop("gains", None)
    if key in ("gains", "bounds"):
        doc.get("tune", {}).pop("bounds", None)
    _set(doc, section, key, value)
    return doc, expect


# --- a small TOML writer (tomllib reads only) ----------------------------------------------------

def _toml_str(s: str) -> str:
    """A TOML basic string of s: JSON's escapes, but characters beyond the BMP written as
    themselves (JSON's surrogate-pair escapes are not TOML's) and DEL escaped (TOML refuses it
    bare)."""
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_str(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def to_toml(doc: dict) -> str:
    top = [f"{_toml_str(k)} = {_toml_value(v)}" for k, v in doc.items()
           if not isinstance(v, dict) or k not in tc.SCHEMA or not k]
    tables = [f"[{k}]\n" + "\n".join(f"{_toml_str(kk)} = {_toml_value(vv)}" for kk, vv in v.items())
              for k, v in doc.items() if isinstance(v, dict) and k in tc.SCHEMA and k]
    return "\n".join(top + [""] + tables) + "\n"


def test_toml_writer_round_trips():
    import tomllib

    doc = {"scenario": "circle", "duration": 1.5, "draws": {"train": 3},
           "tune": {"gains": ["k_n"], "bounds": {"k_n": [0.5, 5.0]}}, "cost": {"alpha": 0.5}}
    assert tomllib.loads(to_toml(doc)) == doc


# --- the loader: tuning.config.from_dict ---------------------------------------------------------

def _one_line(msg: str) -> bool:
    return len(msg.strip().splitlines()) == 1


def _assert_kept(given, got, path=""):
    """Each key of the document `given` is in the loaded config `got` with the same value (a
    number as a number of either type: an int given for a float key is that float)."""
    if isinstance(given, dict):
        assert isinstance(got, dict), path
        for k, v in given.items():
            assert k in got, f"{path}{k} dropped"
            _assert_kept(v, got[k], f"{path}{k}.")
    elif isinstance(given, (list, tuple)):
        assert len(given) == len(got), path
        for i, (a, b) in enumerate(zip(given, got)):
            _assert_kept(a, b, f"{path}{i}.")
    elif isinstance(given, (int, float)) and not isinstance(given, bool) \
            and isinstance(got, dict):  # an [uncertainty] fraction, kept as its uniform table
        assert got == {"dist": "uniform", "fraction": float(given)}, (path, given, got)
    elif isinstance(given, (int, float)) and not isinstance(given, bool):
        assert not isinstance(got, bool) and float(got) == float(given), (path, given, got)
    else:
        assert got == given, (path, given, got)


@fuzz(N_TUNE_DICT)
@given(tune_case())
# the ends of the ranges, every run
@example(({"draws": {"seed": 2 ** 63 - 1, "train": 65536}, "duration": 0.005,
           "cost": {"alpha": 1.0}, "optimizer": {"learning_rate": 5e-324}}, None))
@example(({"draws": {"seed": 2 ** 63}}, ["draws.seed"]))
@example(({"duration": 0.0049}, ["duration"]))
@example(({"cost": {"alpha": 0.0}}, ["cost.alpha"]))
# an integer 0 is a fraction (no uncertainty), not a bad value; 1 is past the range
@example(({"uncertainty": {"mass": 0}}, None))
@example(({"uncertainty": {"mass": 1}}, ["uncertainty.mass"]))
@example(({"vehicle": "\n/"}, ["vehicle"]))  # the missing file's name broke the one line
def test_fuzz_tune_from_dict(case):
    doc, expect = case
    event("valid" if expect is None else "invalid")
    if expect is None:
        cfg = tc.from_dict(doc)
        got = cfg.as_dict()
        assert got["draws"]["train"] == doc.get("draws", {}).get("train", 32)
        _assert_kept(doc, got)  # every key given is kept, with its value
        return
    with pytest.raises(JaxquadError) as e:
        tc.from_dict(doc)
    msg = str(e.value)
    assert _one_line(msg), msg
    assert any(x in msg for x in expect), (msg, expect)


# --- in-process CLI runs with the expensive step stubbed ------------------------------------------

class _Accepted(Exception):
    """Raised by a stub in place of the long computation: the input passed validation."""


def _stub(*args, **kwargs):
    raise _Accepted


def _fake_tune_run(cfg, out=None, resume=False, progress=True, **kwargs):
    from tuning.loop import cached_tuner

    cached_tuner(cfg)  # everything run() validates before its first write (made once: the CLI
    raise _Accepted    # makes it before claiming --out)


@pytest.fixture
def stubs(monkeypatch):
    import jaxquad.studies.compare
    import jaxquad.simulation.rollout
    import tuning.loop

    if _SESSION_CACHE:
        monkeypatch.setenv("JAXQUAD_CACHE", _SESSION_CACHE)
    monkeypatch.setattr(jaxquad.simulation.rollout, "simulate", _stub)
    monkeypatch.setattr(jaxquad.studies.compare, "run_comparison", _stub)
    monkeypatch.setattr(tuning.loop, "run", _fake_tune_run)
    if HAS_MC:
        import jaxquad.studies.montecarlo

        monkeypatch.setattr(jaxquad.studies.montecarlo, "run_study", _stub)


def run_cli(argv) -> tuple[int, str, str]:
    """main(argv) in-process -> (status, stdout, stderr); status 0 for an accepted input."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except _Accepted:
            rc = 0
    return rc, out.getvalue(), err.getvalue()


def check_result(rc, err, expect, out_dir: Path | None):
    """The contract: 0 for a valid input (`expect` None), 2 with one line for an invalid one,
    naming one of the strings `expect` lists ([]: any message); nothing in --out."""
    assert rc in (0, 2), (rc, err)
    event(f"exit {rc}")
    if rc == 2:
        assert err.startswith("jaxquad: error: ") and _one_line(err), repr(err)
        assert expect is not None, f"valid input refused: {err}"
        if expect:
            assert any(x in err for x in expect), (err, expect)
    else:
        assert expect is None, f"invalid input accepted: {expect}"
        assert err == "", err
    if out_dir is not None:
        assert not out_dir.exists() or not any(out_dir.iterdir()), list(out_dir.iterdir())


@fuzz(N_TUNE_TOML)
@given(tune_case(small_draws=True, late=True), st.booleans())
def test_fuzz_tune_cli_toml(stubs, case, resume):
    doc, expect = case
    with tempfile.TemporaryDirectory() as d:
        path, out = Path(d) / "c.toml", Path(d) / "out"
        path.write_text(to_toml(doc), encoding="utf-8")
        rc, _, err = run_cli(["tune", str(path), "--out", str(out), "--quiet"]
                             + (["--resume"] if resume else []))
        if resume and expect is None:  # a valid config, but a fresh folder: nothing to resume
            expect = ["holds no checkpoint"]
        check_result(rc, err, expect, out)


@st.composite
def broken_file(draw):
    """Bytes of a tune config: truncated, with bytes flipped, or garbage."""
    good = to_toml(draw(valid_tune_dict(small_draws=True))).encode()
    kind = draw(st.sampled_from(["truncate", "flip", "garbage", "empty-ish"]))
    if kind == "truncate":
        return good[:draw(st.integers(0, max(len(good) - 1, 0)))]
    if kind == "flip":
        b = bytearray(good)
        for _ in range(draw(st.integers(1, 4))):
            if b:
                b[draw(st.integers(0, len(b) - 1))] = draw(st.integers(0, 255))
        return bytes(b)
    if kind == "garbage":
        return draw(st.binary(max_size=200))
    return draw(st.sampled_from([b"", b"\n", b"[", b"=", b"\xef\xbb\xbf", b"[draws]\n",
                                 b"\x00" * 8, b"scenario =", b'scenario = "circle']))


@fuzz(N_TUNE_BYTES)
@given(broken_file())
def test_fuzz_tune_cli_broken_files(stubs, data):
    with tempfile.TemporaryDirectory() as d:
        path, out = Path(d) / "c.toml", Path(d) / "out"
        path.write_bytes(data)
        rc, _, err = run_cli(["tune", str(path), "--out", str(out), "--quiet"])
        # the file may still parse as a valid config (a cut at a line end): 0 is allowed
        check_result(rc, err, None if rc == 0 else [], out)


# --- simulate / compare / scenarios argv -------------------------------------------------------

def _gain_values(controller):
    return st.fixed_dictionaries({}, optional={g: _num(0.01, 100.0)
                                               for g in PRIMARY_GAINS[controller]})


@st.composite
def bad_gains_content(draw, controller):
    kind = draw(st.sampled_from(["notjson", "list", "unknown", "negative", "nonfinite", "shape",
                                 "string"]))
    g = PRIMARY_GAINS[controller][0]
    if kind == "notjson":
        return draw(st.sampled_from(["{", "", "{'k': 1}", "nul", "[1,", "\x00"])), ["gains"]
    if kind == "list":
        return json.dumps(draw(st.lists(st.integers(), max_size=3))), ["gains"]
    if kind == "unknown":
        bad = draw(ident.filter(lambda s: s not in ("tuned",) and len(s) > 1
                                and s not in GAIN_NAMES))
        return json.dumps({bad: 1.0}), [bad]
    if kind == "negative":
        return json.dumps({g: draw(_num(-1e6, 0.0))}), [g]
    if kind == "nonfinite":
        return json.dumps({g: draw(nonfinite)}), [g]  # json.dumps writes NaN / Infinity
    if kind == "shape":
        return json.dumps({g: draw(st.lists(_num(0.1, 1), min_size=1, max_size=5)
                                   .filter(lambda v: len(v) not in (1, 3)))}), [g]
    return json.dumps({g: draw(text)}), [g]


@st.composite
def argv_case(draw, base: Path):
    """(argv, files to write {path: text}, expected message substrings or None, out dir)."""
    cmd = draw(st.sampled_from(["simulate", "simulate", "compare", "scenarios"]))
    out = base / "out"
    files: dict[Path, str] = {}
    if cmd == "scenarios":
        if draw(st.booleans()):
            return ["scenarios"], files, None, None
        extra = draw(text.filter(lambda s: s.strip() and not s.startswith("-")))
        return ["scenarios", extra], files, ["unrecognized"], None
    opts: dict[str, str] = {}
    controller = "st"
    if cmd == "simulate":
        positional = [draw(st.sampled_from(scn.names()))]
        if draw(st.booleans()):
            controller = draw(st.sampled_from(CONTROLLERS))
            opts["--controller"] = controller
        if draw(st.booleans()):
            opts["--wind"] = draw(st.sampled_from(scn.WINDS))
        if draw(st.booleans()):
            opts["--seed"] = str(draw(st.integers(0, 2 ** 63 - 1)))
        if draw(st.booleans()):
            gf = base / "gains.json"
            vals = draw(_gain_values(controller))
            files[gf] = json.dumps({"tuned": vals} if draw(st.booleans()) else vals)
            opts["--gains"] = str(gf)
        opts["--out"] = str(out)
    else:
        positional = []
        if draw(st.booleans()):
            opts["--out"] = str(out)
    if draw(st.booleans()):
        opts["--duration"] = repr(draw(_num(0.005, 3.6e4)))
    if draw(st.booleans()):
        opts["--integrator"] = draw(st.sampled_from(INTEGRATORS))

    kinds = ["valid", "option", "unknown-option", "extra"]
    if cmd == "simulate":
        kinds += ["scenario", "gains", "no-out", "out-is-file"]
    kind = draw(st.sampled_from(kinds))
    expect = None
    if kind == "option":
        # a text that reads as a number is a duration (in range or not): not a bad text
        choices = {"--duration": st.one_of(text.filter(lambda s: _parses(float, s) is None),
                                           nonfinite.map(repr),
                                           _num(-1e9, 0.0049).map(repr),
                                           _num(3.61e4, 1e300).map(repr)),
                   "--integrator": ident.filter(lambda s: s not in INTEGRATORS)}
        if cmd == "simulate":
            choices.update({
                "--controller": ident.filter(lambda s: s not in CONTROLLERS),
                "--wind": ident.filter(lambda s: s not in scn.WINDS),
                "--seed": st.one_of(text.filter(lambda s: s.strip() and not _is_int(s)),
                                    st.integers(-2 ** 80, -1).map(str),
                                    st.integers(2 ** 63, 2 ** 80).map(str))})
        opt = draw(st.sampled_from(sorted(choices)))
        value = draw(choices[opt])
        opts[opt] = value
        expect = [opt, repr(value), value if value.strip() else opt]
    elif kind == "unknown-option":
        opt = "--" + draw(ident.filter(lambda s: not any(
            o.startswith("--" + s) for o in ("--controller", "--wind", "--seed", "--gains",
                                             "--out", "--duration", "--integrator"))))
        opts[opt] = "1"
        expect = [opt]
    elif kind == "extra":
        extra = draw(ident)
        positional.append(extra)
        expect = [extra]
    elif kind == "scenario":
        bad = draw(text.filter(lambda s: s not in scn.SCENARIOS and not s.startswith("-")))
        positional = [bad]
        expect = [repr(bad), "scenario"]
    elif kind == "gains":
        gf = base / "gains.json"
        if draw(st.booleans()):
            content, expect = draw(bad_gains_content(controller))
            files[gf] = content
        else:
            gf = base / draw(text.filter(lambda s: s.strip(" .") != "" and "/" not in s
                                         and s != "out"))
            expect = ["gains"]
        opts["--gains"] = str(gf)
    elif kind == "no-out":
        del opts["--out"]
        expect = ["--out"]
    elif kind == "out-is-file":
        files[out] = "x"
        expect = ["--out"]
    argv = [cmd] + positional + [t for kv in opts.items() for t in kv]
    if draw(st.booleans()):  # the order of options does not matter
        argv = [cmd] + [t for kv in opts.items() for t in kv] + positional
    return argv, files, expect, out if kind != "out-is-file" else None


def _is_int(s: str) -> bool:
    try:
        int(s)
        return True
    except ValueError:
        return False


@fuzz(N_ARGV)
@given(st.data())
def test_fuzz_cli_argv(stubs, data):
    with tempfile.TemporaryDirectory() as d:
        base = Path(d)
        argv, files, expect, out = data.draw(argv_case(base))
        for p, content in files.items():
            try:
                p.write_text(content)
            except (ValueError, OSError):  # a name the file system refuses: expect "gains"
                pass
        rc, stdout, err = run_cli(argv)
        check_result(rc, err, expect, out)
        if argv == ["scenarios"]:
            assert rc == 0 and "circle" in stdout


# --- found by fuzzing the command lines, kept as regression tests -----------------------------
# An option's prefix was taken for the option (argparse's abbreviations): `--h 1` printed the
# help and exited 0, `--f 1` set --force; a --resume into a fresh folder hid a config mistake.

@pytest.mark.parametrize("flag", ["--h", "--f", "--dur", "--int", "--gai"])
def test_an_option_prefix_is_an_unknown_option(stubs, tmp_path, flag):
    rc, out, err = run_cli(["simulate", "sim-nominal", "--out", str(tmp_path / "o"), flag, "1"])
    assert (rc, out) == (2, "") and err == f"jaxquad: error: unrecognized arguments: {flag} 1\n"


# `--duration 1` (a text drawn as a bad value that reads as a number) was expected refused
@pytest.mark.parametrize("argv", [["compare", "--duration", "1"],
                                  ["simulate", "circle", "--duration", "1"]])
def test_a_duration_given_as_digits_is_a_duration(stubs, tmp_path, argv):
    out = tmp_path / "o"
    assert run_cli(argv + ["--out", str(out)])[::2] == (0, "")  # accepted, nothing said
    assert not out.exists()  # the run is a stub: nothing written


def test_tune_names_a_config_mistake_before_a_resume_without_checkpoint(stubs, tmp_path):
    for table, name in (("optimizer", "name = \"_\""), ("tune", "gains = [\"_\"]")):
        path = tmp_path / "c.toml"
        path.write_text(f"duration = 1.0\n[{table}]\n{name}\n")
        rc, _, err = run_cli(["tune", str(path), "--out", str(tmp_path / "o"), "--resume",
                              "--quiet"])
        assert rc == 2 and "'_'" in err and "checkpoint" not in err, err


# --- the Monte Carlo loader and `jaxquad montecarlo` ---------------------------------------------
# Generated from the loader's own SCHEMA (types and choices), so it follows the loader's keys.

def _mc_invalid_value(section, key):
    """(value, strict): a wrong value for the key; strict ones must be refused naming the key,
    the others (a negative number, a table) may be valid for some keys."""
    import jaxquad.studies.montecarlo as mc

    typ = mc.SCHEMA[section][key].type
    typs = typ if isinstance(typ, tuple) else (typ,)
    strict, loose = [], []
    if float in typs or int in typs:
        strict += [text, st.booleans(), nonfinite]
        loose += [st.just(-1), st.just(-1e9)]
    if str in typs:
        strict += [st.integers(), st.lists(ident, max_size=2)]
    if list in typs:
        strict += [st.integers(), st.lists(st.integers(), min_size=1, max_size=2),
                   st.just([[]])]
    if dict in typs:
        loose += [st.dictionaries(ident, st.integers(), min_size=1, max_size=2)]
    return st.one_of(*([s.map(lambda v: (v, True)) for s in strict]
                       + [s.map(lambda v: (v, False)) for s in loose]))


_nonneg = _num(0.0, 1.7e308)


@st.composite
def valid_mc_dict(draw):
    """A valid study (a random subset of keys, each over its whole range; written
    independently of jaxquad/studies/montecarlo.py's rules, the names from their registries)."""
    doc: dict = {}

    def some(key, strat, section=""):
        if draw(st.booleans()):
            _set(doc, section, key, draw(strat))

    some("scenario", st.sampled_from(scn.names()))
    some("wind", st.sampled_from(scn.WINDS))
    some("controllers", st.lists(st.sampled_from(CONTROLLERS), min_size=1, max_size=4,
                                 unique=True))
    some("integrator", st.sampled_from(INTEGRATORS))
    some("draws", st.integers(1, 10 ** 7))
    some("seed", st.integers(0, 2 ** 63 - 1))
    some("chunk", st.integers(1, 65536))
    some("envelope_draws", st.integers(0, INT64_MAX))
    dt, control_dt = 1e-3, 5e-3
    if draw(st.booleans()):  # the control period a whole multiple of the physics step
        dt = doc["dt"] = draw(_num(1e-5, 0.1))
        control_dt = doc["control_dt"] = dt * draw(st.integers(1, max(1, int(1.0 / dt))))
    doc["duration"] = draw(_num(control_dt, 1e5))  # at least one control period
    for k in ("mass", "inertia", "arm", "thrust_coeff", "torque_coeff", "motor_tau"):
        some(k, st.one_of(_num(0.0, 0.999999),
                          st.builds(lambda f: {"dist": "uniform", "fraction": f},
                                    _num(0.0, 0.999999)),
                          st.builds(lambda v: {"dist": "normal", "std": v}, _nonneg)),
             "uncertainty")
    for k in ("position", "velocity", "rates"):
        some(k, _nonneg, "sensing")
    some("attitude", _num(0.0, 0.1), "sensing")
    if draw(st.booleans()):  # at most 1000 control steps and 1 s of delay
        most = min(1000, int(1.0 / control_dt) + 1)
        while most * control_dt > 1.0:
            most -= 1
        lo = draw(st.integers(0, most))
        _set(doc, "sensing", "latency", lo)
        some("latency_max", st.integers(lo, most), "sensing")
    for k in ("position", "attitude"):
        some(k, _nonneg, "initial")
    return doc


@st.composite
def mc_case(draw):
    import jaxquad.studies.montecarlo as mc

    kind = draw(st.sampled_from(["valid", "value", "unknown", "section"]))
    if kind == "valid":
        return draw(valid_mc_dict()), None
    doc: dict = {"duration": draw(st.sampled_from([0.05, 0.5, 2.0])),
                 "draws": draw(st.integers(1, 8))}
    if kind == "value":
        section, key = draw(st.sampled_from([(s, k) for s in mc.SCHEMA for k in mc.SCHEMA[s]]))
        value, strict = draw(_mc_invalid_value(section, key))
        _set(doc, section, key, value)
        return doc, [_key_name(section, key)] if strict else "maybe"
    if kind == "unknown":
        section = draw(st.sampled_from(list(mc.SCHEMA)))
        known = set(mc.SCHEMA[section]) | (set(mc.SCHEMA) if not section else set())
        key = draw(ident.filter(lambda k: k not in known))
        _set(doc, section, key, 1)
        return doc, [_key_name(section, key)]
    section = draw(st.sampled_from([s for s in mc.SCHEMA if s]))
    doc[section] = draw(st.one_of(st.integers(), text))
    return doc, [section]


@pytest.mark.skipif(not HAS_MC, reason="jaxquad/studies/montecarlo.py not there yet")
@fuzz(N_MC)
@given(mc_case(), st.booleans())
# the ends of the ranges, every run
@example(({"seed": 2 ** 63 - 1, "draws": 10 ** 7, "duration": 5e-3, "chunk": 65536,
           "sensing": {"latency": 200}}, None), False)
@example(({"duration": 0.5, "sensing": {"latency": 201}}, ["sensing.latency"]), False)
@example(({"duration": 0.5, "control_dt": 2e-3, "sensing": {"latency_max": 1000}},
          ["sensing.latency_max"]), False)
@example(({"seed": 2 ** 63, "duration": 0.5}, ["seed"]), False)
@example(({"draws": 10 ** 7 + 1, "duration": 0.5}, ["draws"]), True)
def test_fuzz_montecarlo_loader_and_cli(stubs, case, through_cli):
    import jaxquad.studies.montecarlo as mc

    doc, expect = case
    if not through_cli:
        try:
            mc.from_dict(doc)
        except JaxquadError as e:
            assert expect is not None, f"valid config refused: {e}"
            assert _one_line(str(e)), str(e)
            if isinstance(expect, list):
                assert any(x in str(e) for x in expect), (str(e), expect)
        else:
            assert expect in (None, "maybe"), f"invalid config accepted: {expect}"
        return
    with tempfile.TemporaryDirectory() as d:
        path, out = Path(d) / "mc.toml", Path(d) / "out"
        path.write_text(to_toml(doc), encoding="utf-8")
        rc, _, err = run_cli(["montecarlo", str(path), "--out", str(out), "--quiet"])
        check_result(rc, err, None if expect == "maybe" and rc == 0 else
                     ([] if expect == "maybe" else expect), out)


# --- end to end, in subprocesses: no traceback ---------------------------------------------------

def _subprocess(args, cwd, timeout=300):
    env = dict(os.environ, JAXQUAD_CACHE=_SESSION_CACHE or str(Path(cwd) / "xla"),
               MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "jaxquad.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env=env)


@pytest.mark.parametrize("args, files, status", [
    (["simulate", "circle", "--duration", "0.05", "--integrator", "euler", "--out", "o"], {}, 0),
    (["simulate", "circle", "--seed", str(2 ** 64), "--out", "o"], {}, 2),
    (["tune", "c.toml", "--out", "o"], {"c.toml": "\x00\xff garbage ["}, 2),
    (["simulate", "circle", "--gains", "g.json", "--out", "o"], {"g.json": '{"k_n": NaN}'}, 2),
])
def test_subprocess_no_traceback(tmp_path, args, files, status):
    for name, content in files.items():
        (tmp_path / name).write_text(content, errors="surrogateescape")
    r = _subprocess(args, tmp_path)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == status, r.stderr
    if status == 2:
        assert r.stderr.startswith("jaxquad: error: ") and _one_line(r.stderr), r.stderr
        assert not (tmp_path / "o").exists()
    else:
        m = json.loads((tmp_path / "o" / "metrics.json").read_text())
        assert m["duration_s"] == 0.05 and not m["failed"]
        assert not [p for p in (tmp_path / "o").iterdir() if p.name.startswith(".")]


# --- found by fuzzing the Monte Carlo loader, kept as regression tests --------------------------
# draws = 2**40 hung / ran out of memory, duration = 1e-30 gave a zero-step "successful" study,
# dt = 1e-300 died in a JAX traceback, and an unwritable --out failed only after the study.

@pytest.mark.skipif(not HAS_MC, reason="jaxquad/studies/montecarlo.py not there yet")
@pytest.mark.parametrize("key, value", [("draws", 2 ** 40), ("duration", 1e-30), ("dt", 1e-300)])
def test_montecarlo_loader_refuses_values_that_cannot_run(key, value):
    import jaxquad.studies.montecarlo as mc

    with pytest.raises(JaxquadError, match=key):
        mc.from_dict({"duration": 0.5, "draws": 4, key: value})


@pytest.mark.skipif(not HAS_MC, reason="jaxquad/studies/montecarlo.py not there yet")
def test_montecarlo_refuses_an_unwritable_out_before_running(stubs, tmp_path):
    cfg = tmp_path / "mc.toml"
    cfg.write_text("duration = 0.5\ndraws = 4\n")
    rc, _, err = run_cli(["montecarlo", str(cfg), "--out", "/proc/jaxquad-cannot-write",
                          "--quiet"])
    assert rc == 2 and "--out" in err, (rc, err)


# --- `jaxquad figures` and `jaxquad bench` arguments ---------------------------------------------

N_FIG_BENCH = 150 * FUZZ_SCALE

_number_text = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                         st.integers(-10 ** 6, 10 ** 7).map(str), text)


@st.composite
def figures_or_bench_argv(draw, base: Path):
    """(argv, out folder or None): random options, valid and invalid, for figures or bench."""
    import jaxquad.studies.figures as jf

    if draw(st.booleans()):
        out = base / "figs"
        argv = ["figures"]
        if draw(st.integers(0, 9)):  # --out mostly given
            argv += ["--out", str(out if draw(st.integers(0, 5)) else base / "afile")]
        for _ in range(draw(st.integers(0, 3))):
            opt = draw(st.sampled_from(["--only", "--duration", "--dpi", "--formats",
                                        "--integrator", "--bogus"]))
            val = {"--only": st.one_of(st.sampled_from(jf.names()),
                                       st.sampled_from(["fig07", "fig99", "fig04,fig12"]), text),
                   "--formats": st.sampled_from(["png", "pdf,png", "svg", "jpeg", "", ","]),
                   "--integrator": st.sampled_from(["rk4", "euler", "leapfrog"])
                   }.get(opt, _number_text)
            argv += [opt, draw(val)]
        return argv, out
    out = base / "bench.json"
    argv = ["bench"]
    for _ in range(draw(st.integers(0, 4))):
        opt = draw(st.sampled_from(["--batch", "--duration", "--repeats", "--grad-batch",
                                    "--grad-duration", "--memory-horizons", "--memory-batch",
                                    "--integrator", "--skip", "--json"]))
        if opt == "--json":
            val = draw(st.sampled_from([str(out), str(base), str(base / "no" / "x.json")]))
        elif opt == "--integrator":
            val = draw(st.sampled_from(["rk4", "euler", "leapfrog"]))
        elif opt == "--skip":
            val = draw(st.sampled_from(["numpy", "crazyflow", "everything"]))
        else:
            val = draw(_number_text)
        argv += [opt, val]
    return argv, None


_NEG_NUMBER = re.compile(r"^-\d+$|^-\d*\.\d+$")  # what argparse takes as a value, not a flag

# (type, lowest, highest) of bench's numeric options: counts from 1, horizons from one
# control step (5 ms)
_BENCH_NUMBERS = {"--batch": (int, 1, 2 ** 20), "--duration": (float, 5e-3, 3600.0),
                  "--repeats": (int, 1, 1000), "--grad-batch": (int, 1, 2 ** 20),
                  "--grad-duration": (float, 5e-3, 3600.0),
                  "--memory-horizons": (float, 5e-3, 3600.0), "--memory-batch": (int, 1, 2 ** 20)}


def _parses(typ, text_value):
    try:
        return typ(text_value)
    except ValueError:
        return None


def _figures_bench_expected(argv, base: Path):
    """True if `argv` (figures or bench, options in pairs) is valid, False if not, None where
    argparse's reading of a value that starts with "-" decides (written independently of the
    command's code, from its documented rules)."""
    import jaxquad.studies.figures as jf

    cmd, pairs = argv[0], list(zip(argv[1::2], argv[2::2]))
    if any(v.startswith("-") and not _NEG_NUMBER.match(v) for _, v in pairs):
        return None
    last = dict(pairs)
    if "--bogus" in last:
        return False
    if cmd == "figures":
        for opt, v in pairs:  # argparse converts and checks choices at every occurrence
            if (opt == "--duration" and _parses(float, v) is None
                    or opt == "--dpi" and _parses(int, v) is None
                    or opt == "--integrator" and v not in INTEGRATORS):
                return False
            if opt == "--only":
                for part in (x.strip() for x in v.split(",")):
                    if part and not any(part in (n, n.split("-")[0]) for n in jf.names()):
                        return False
        if last.get("--out") != str(base / "figs"):
            return False
        if "--duration" in last and not 5e-3 <= float(last["--duration"]) <= 36000.0:
            return False
        if "--dpi" in last and not 10 <= int(last["--dpi"]) <= 600:
            return False
        formats = [f.strip() for f in last.get("--formats", "png").split(",") if f.strip()]
        return bool(formats) and set(formats) <= {"png", "pdf", "svg"}
    for opt, v in pairs:
        if opt in _BENCH_NUMBERS and _parses(_BENCH_NUMBERS[opt][0], v) is None:
            return False
        if (opt == "--integrator" and v not in INTEGRATORS
                or opt == "--skip" and v == "everything"):
            return False
    for opt, (typ, lo, hi) in _BENCH_NUMBERS.items():
        if opt in last and not lo <= typ(last[opt]) <= hi:  # nan fails both comparisons
            return False
    return last.get("--json", str(base / "bench.json")) == str(base / "bench.json")


@fuzz(N_FIG_BENCH)
@given(st.data())
def test_fuzz_figures_and_bench_argv(monkeypatch, data):
    """figures and bench validate every argument before any simulation: exit 0 (accepted, the
    work stubbed) exactly for the valid arguments, else 2 with one line; nothing written."""
    import jaxquad.studies.bench
    import jaxquad.studies.figures

    monkeypatch.setattr(jaxquad.studies.figures, "make_figures", _stub)
    monkeypatch.setattr(jaxquad.studies.bench, "run", _stub)
    with tempfile.TemporaryDirectory() as d:
        base = Path(d)
        (base / "afile").write_text("not a folder")
        argv, out = data.draw(figures_or_bench_argv(base))
        valid = _figures_bench_expected(argv, base)
        event(f"{argv[0]} valid={valid}")
        rc, _, err = run_cli(argv)
        assert rc in (0, 2), (argv, rc, err)
        if valid is not None:
            assert rc == (0 if valid else 2), (argv, rc, err)
        if rc == 2:
            assert err.startswith("jaxquad: error: ") and _one_line(err), repr(err)
        else:
            assert err == "", err
        assert not (base / "bench.json").exists()
        if out is not None:
            assert not out.exists() or not any(out.iterdir())

# --- vehicle files: `--vehicle FILE.toml` of every command goes through one loader ----------------

N_VEHICLE = 60 * FUZZ_SCALE

_VECTOR_FIELDS = {"inertia": 3, "aero_moment": 3}


def _bad_value(draw, name):
    """A value no vehicle field accepts in place of `name`'s (wrong type, non-finite, negative
    where it must be positive, the wrong length)."""
    n = _VECTOR_FIELDS.get(name)
    options = [st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")),
               st.text(max_size=4), st.booleans(), st.just({"x": 1.0})]
    if n:
        options += [st.lists(st.floats(0.001, 1.0), min_size=0, max_size=n - 1),
                    st.just([1.0] * (n + 2)), st.just([[1.0, 2.0], [3.0]])]
    else:
        options += [st.just([1.0, 2.0])]
        if name not in ("side_area", "lift_area"):  # signed coefficients: any finite value
            options += [st.floats(-1e3, -1e-6)]
    return draw(st.one_of(options))


@st.composite
def vehicle_case(draw):
    """(TOML text, the strings the refusal must name (None: a valid vehicle))."""
    from jaxquad.model.vehicles import FIELDS, _values, resolve_vehicle

    preset = draw(st.sampled_from(["ardrone2", "crazyflie2"]))
    base = {k: v.tolist() for k, v in _values(resolve_vehicle(preset)[0]).items()}
    doc = {"preset": preset} if draw(st.booleans()) else {}
    # a few fields changed by a few per cent: still a vehicle that flies
    for name in draw(st.lists(st.sampled_from(sorted(FIELDS)), max_size=3, unique=True)):
        v = base[name]
        f = draw(st.floats(0.97, 1.03))
        doc[name] = ([[x * f for x in row] for row in v] if name == "inertia"
                     else [x * f for x in v] if isinstance(v, list) else v * f)
    if preset != "ardrone2" and "preset" not in doc:  # the fields alone are another vehicle
        doc = {"preset": preset, **doc}
    kind = draw(st.sampled_from(["valid", "bad-value", "unknown-key"]))
    if kind == "bad-value":
        name = draw(st.sampled_from(sorted(FIELDS)))
        doc[name] = _bad_value(draw, name)
        return doc, [name]
    if kind == "unknown-key":
        name = draw(st.text(string.ascii_lowercase + "_", min_size=1, max_size=8)
                    .filter(lambda s: s not in FIELDS and s != "preset"))
        doc[name] = 1.0
        return doc, [name]
    return doc, None


@fuzz(N_VEHICLE)
@given(vehicle_case(), st.sampled_from(["simulate", "tune"]))
# a string beyond the BMP (the file writer once escaped it as JSON's surrogate pair)
@example(({"aero_moment": "\U00010000"}, ["aero_moment"]), "simulate")
def test_fuzz_vehicle_files(stubs, case, command):
    doc, expect = case
    with tempfile.TemporaryDirectory() as d:
        base = Path(d)
        path = base / "vehicle.toml"
        path.write_text("\n".join(f"{_toml_str(k)} = {_toml_value(v)}" for k, v in doc.items())
                        + "\n", encoding="utf-8")
        out = base / "out"
        if command == "simulate":
            argv = ["simulate", "circle", "--vehicle", str(path), "--out", str(out), "--quiet"]
        else:
            cfg = base / "c.toml"
            cfg.write_text("duration = 1.0\niterations = 1\n")
            argv = ["tune", str(cfg), "--vehicle", str(path), "--out", str(out), "--quiet"]
        rc, _, err = run_cli(argv)
        check_result(rc, err, expect, out)
