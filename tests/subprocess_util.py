"""Helpers for tests that run code in a fresh process."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path


def xla_flags_with_devices(n: int) -> str:
    """The suite's XLA_FLAGS (its compile settings: tests/conftest.py) with n host devices."""
    keep = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    return " ".join(keep + [f"--xla_force_host_platform_device_count={n}"])


def signal_after(args: list[str], out: Path, marker: Path, sig: int, env: dict, cwd: Path,
                 done: Path | None = None) -> subprocess.CompletedProcess | None:
    """Run `python -m jaxquad ARGS` in a fresh OUT and send it `sig` as soon as `marker` (its
    first checkpoint) is on disk; wait for it to end.

    Returns the ended process (returncode, stderr), or None if it finished before the signal
    could come (`done` exists, or it ended with no marker): the caller starts it again.
    """
    shutil.rmtree(out, ignore_errors=True)
    p = subprocess.Popen([sys.executable, "-m", "jaxquad", *args], env=env, cwd=cwd,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while p.poll() is None and not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.002)
        if p.poll() is None:
            p.send_signal(sig)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    if done is not None and done.exists():
        return None
    return subprocess.CompletedProcess(p.args, p.returncode, "", err)
