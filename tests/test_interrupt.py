"""Ctrl-C: the `jaxquad` executable ends with one line and status 130 at any moment (importing,
tracing, compiling, running, writing), never with a crash or a traceback, and never leaves a
half-written output or a temporary file; an interrupt during a write waits for it."""

import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(body: str) -> str:
    """A Python program that installs the executable's interrupt handling, then runs `body`."""
    return ("from jaxquad.io.interrupt import exit_on_interrupt\n"
            "assert exit_on_interrupt()\n" + textwrap.dedent(body))


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def test_an_interrupt_during_a_set_of_outputs_leaves_none_of_them(tmp_path):
    """One file of the set written (held back as a temporary), then Ctrl-C: the process ends,
    neither file is there, nor a temporary."""
    r = _run(_script("""
        import os, signal, time
        from pathlib import Path
        from jaxquad.io import files
        out = Path("out")
        with files.output_set(out, ("a.txt", "b.txt")):
            files.write_text(out / "a.txt", "A")
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(30)
            files.write_text(out / "b.txt", "B")
    """), tmp_path)
    assert r.returncode == 130 and r.stderr == "jaxquad: interrupted\n", r.stderr
    assert list((tmp_path / "out").iterdir()) == []


def test_an_interrupt_during_the_renames_of_a_set_waits_for_the_last(tmp_path):
    r = _run(_script("""
        import os, signal, time
        from pathlib import Path
        from jaxquad.io import files
        out = Path("out")
        real = os.replace
        def slow_replace(src, dst):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.3)  # the watcher has seen it by now
            real(src, dst)
        os.replace = slow_replace
        with files.output_set(out, ("a.txt", "b.txt")):
            files.write_text(out / "a.txt", "A")
            files.write_text(out / "b.txt", "B")
        time.sleep(30)
    """), tmp_path)
    assert r.returncode == 130 and r.stderr == "jaxquad: interrupted\n", r.stderr
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b.txt"]
    assert (out / "a.txt").read_text() == "A" and (out / "b.txt").read_text() == "B"


@pytest.mark.parametrize("when", ["during the renames", "after them"])
def test_an_interrupt_once_the_results_land_ends_nothing(tmp_path, when):
    """A command's final set of outputs (`final=True`) in place: Ctrl-C during its renames or
    after them lets the command finish and exit 0, with its outputs, not 130 beside them."""
    r = _run(_script(f"""
        import os, signal, sys, time
        from pathlib import Path
        from jaxquad.io import files
        out = Path("out")
        real = os.replace
        def slow_replace(src, dst):
            if {when == "during the renames"}:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.3)  # the watcher has seen it by now
            real(src, dst)
        os.replace = slow_replace
        with files.output_set(out, ("a.txt", "b.txt"), final=True):
            files.write_text(out / "a.txt", "A")
            files.write_text(out / "b.txt", "B")
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.3)
        print("done")
    """), tmp_path)
    assert r.returncode == 0 and r.stdout == "done\n" and r.stderr == "", r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.txt", "b.txt"]


def test_an_interrupt_during_a_file_waits_for_it_whole(tmp_path):
    r = _run(_script("""
        import os, signal, time
        from pathlib import Path
        from jaxquad.io import files
        def writer(f):
            f.write("first half, ")
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.3)
            f.write("second half")
        files.atomic_write(Path("out.txt"), writer, mode="w")
        time.sleep(30)
    """), tmp_path)
    assert r.returncode == 130, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    assert (tmp_path / "out.txt").read_text() == "first half, second half"


def test_the_interrupt_line_names_how_to_resume(tmp_path):
    r = _run(_script("""
        import os, signal, time
        from jaxquad.io.interrupt import set_hint
        set_hint(lambda: "resume with: jaxquad tune c.toml --out o --resume")
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(30)
    """), tmp_path)
    assert r.returncode == 130
    assert r.stderr == "jaxquad: interrupted; resume with: jaxquad tune c.toml --out o --resume\n"


def _jax_loaded(pid: int) -> bool:
    try:
        return "jaxlib" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
def test_simulate_interrupted_at_many_moments(tmp_path):
    """`jaxquad simulate` with a cold compile cache, interrupted from the moment JAX is loaded
    on (the command's own code runs from there: tracing, compiling, flying, writing): each try
    exits 130 with exactly one line, or (interrupted too late) 0 with its outputs whole."""
    env = dict(os.environ)
    results = []
    for delay in (0.0, 0.5, 1.5, 3.5):
        cache = tempfile.mkdtemp(dir=tmp_path)  # cold: the interrupt can land in a compile
        out = tmp_path / f"out-{delay}"
        env["JAXQUAD_CACHE"] = cache
        p = subprocess.Popen([sys.executable, "-m", "jaxquad", "simulate", "circle",
                              "--duration", "1", "--integrator", "euler", "--out", str(out)],
                             env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, preexec_fn=lambda: signal.signal(signal.SIGINT,
                                                                         signal.SIG_DFL))
        try:
            deadline = time.monotonic() + 120
            while p.poll() is None and not _jax_loaded(p.pid) and time.monotonic() < deadline:
                time.sleep(0.005)
            time.sleep(delay)
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            _, err = p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        results.append(p.returncode)
        names = sorted(q.name for q in out.iterdir()) if out.exists() else []
        if p.returncode == 130:
            assert err == "jaxquad: interrupted\n" or (
                err.endswith("jaxquad: interrupted\n")
                and all(line.startswith("jaxquad: compiling") or line == "jaxquad: interrupted"
                        for line in err.replace("\r", "\n").splitlines() if line)), err[-2000:]
            assert names == [], names
        else:
            assert p.returncode == 0, err[-2000:]
            assert [n for n in names if not n.startswith(".")] == sorted(
                ["flight.png", "log.npz", "metrics.json"]), names
    assert results.count(130) >= 2, results  # most tries were interrupted, not finished
