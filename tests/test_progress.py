"""`jaxquad.io.progress.compiling` and the `progress=True` of the Python entry points."""

import io
import time

import numpy as np

import jaxquad
from jaxquad.io.progress import compiling
from jaxquad.simulation import rollout


class _Pipe(io.StringIO):
    """A stream that is not a terminal (a log file, a pipe)."""

    def isatty(self) -> bool:
        return False


def test_compiling_says_what_and_how_long_once_the_block_is_slow():
    out = _Pipe()
    with compiling("the thing", after=0.05, stream=out):
        time.sleep(0.3)
    lines = out.getvalue().splitlines()
    assert lines[0] == "jaxquad: compiling the thing ..."
    assert len(lines) == 2 and lines[1].startswith("jaxquad: compiling the thing ... done in ")
    assert 0.25 <= float(lines[1].split("done in ")[1].rstrip(" s")) < 5.0


def test_compiling_is_silent_when_quick_or_quiet():
    out = _Pipe()
    with compiling("quick", after=1.0, stream=out):
        pass
    with compiling("quiet", quiet=True, after=0.0, stream=out):
        time.sleep(0.1)
    assert out.getvalue() == ""


def _say_at_once(monkeypatch):
    """Make the entry points' `compiling` speak from the first instant, so that a program the
    suite's compile cache already holds still shows its line."""
    real = rollout.compiling
    monkeypatch.setattr(rollout, "compiling",
                        lambda what, quiet=False: real(what, quiet=quiet, after=0.0))


def test_simulate_progress_says_compiling_and_returns_the_same_flight(monkeypatch, capsys):
    _say_at_once(monkeypatch)
    quiet = jaxquad.simulate("circle", duration=0.5, log=False)
    assert capsys.readouterr().err == ""
    shown = jaxquad.simulate("circle", duration=0.5, log=False, progress=True)
    err = capsys.readouterr().err
    assert err.startswith("jaxquad: compiling simulate circle ...")
    assert "done in" in err.splitlines()[-1]
    assert float(shown.metrics.rmse_m) == float(quiet.metrics.rmse_m)


def test_simulate_batch_progress_names_the_batch(monkeypatch, capsys):
    _say_at_once(monkeypatch)
    res = jaxquad.simulate_batch("circle", n=2, duration=0.5, progress=True)
    err = capsys.readouterr().err
    assert err.startswith("jaxquad: compiling simulate circle x 2 ...")
    assert np.asarray(res.metrics.rmse_m).shape == (2,)
