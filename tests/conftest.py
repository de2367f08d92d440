import atexit
import gc
import os
import shutil
import sys
import tempfile

import jax
import pytest

from jaxquad.io.cache import enable_persistent_cache
from jaxquad.simulation.devices import (PROBE_FROM, REGION_FLAG, jaxlib_at_least,
                                        rejected_options, use_cpu_cores)

# One JAX CPU device for the suite, in-process and in the CLI subprocesses tests start (they
# inherit JAXQUAD_CPU_DEVICES), so that both see the same devices (results are bit-reproducible
# per device count).  One, not one per core: the suite is bound by small compilations, which a
# second device only makes larger.  The cores go to pytest-xdist instead: one worker per core
# (`addopts` in pyproject.toml), one device each.  The sharded path is tested explicitly in
# subprocesses with 2 devices (test_sharding, test_montecarlo).
os.environ.setdefault("JAXQUAD_CPU_DEVICES", "1")
# XLA's own small-while-loop limit for the suite, likewise inherited by the CLI subprocesses:
# `use_cpu_cores` raises it so that a rollout's loops compile into single kernels (faster
# runs), but the suite is dominated by compiles, and the small float64 reverse-mode gradients
# it checks compile much slower that way.  The shipped setting is tested in a subprocess
# (test_sharding: the same runs and gradients, hoisted).
os.environ.setdefault("JAXQUAD_SMALL_LOOP_BYTES", "0")


def _default_xla_flag(flag: str, value: str) -> None:
    """Append `flag=value` to XLA_FLAGS unless the user's XLA_FLAGS already set `flag`."""
    flags = os.environ.get("XLA_FLAGS", "")
    if flag not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {flag}={value}".strip()


# Likewise XLA's region analysis in copy insertion, which `use_cpu_cores` turns on: it makes
# those gradients compile slower again.  Tested shipped in the same subprocess.
if jaxlib_at_least(0, 5):
    _default_xla_flag(REGION_FLAG, "false")
# And LLVM's optimization level: the suite checks values, not speed (`jaxquad bench` measures
# that), and spends most of its time compiling.  At level 0 the kernels run slower but compile
# faster.  The shipped level is tested against this one in test_sharding's subprocess (the
# same runs and gradient to float32 rounding).
_default_xla_flag("--xla_backend_optimization_level", "0")
# And two choices of XLA:CPU's code generation that make its compiles cheaper still: the
# classic elemental emitters instead of the fusion emitters, and one codegen thread per
# compile (the cores already run one worker each).  Same values to float rounding; the
# shipped settings are flown against these in the same subprocess.
_SUITE_OPTIONS = {"--xla_cpu_use_fusion_emitters": "false",
                  "--xla_cpu_parallel_codegen_split_count": "1"}
if jaxlib_at_least(*PROBE_FROM):  # a later jaxlib may have dropped them: tried first
    _rejected = set(rejected_options([f"{k}={v}" for k, v in _SUITE_OPTIONS.items()]))
    _SUITE_OPTIONS = {k: v for k, v in _SUITE_OPTIONS.items() if f"{k}={v}" not in _rejected}
for _flag, _value in _SUITE_OPTIONS.items():
    _default_xla_flag(_flag, _value)
N_DEVICES = use_cpu_cores()

os.environ.setdefault("MPLBACKEND", "Agg")

# Python's cyclic garbage collector at its default thresholds runs every 700 allocations, and
# each full collection rescans every long-lived object (modules, JAX's cached jaxprs and
# executables), while tracing makes millions of short-lived ones.  The suite collects seldom,
# and what exists once the tests are collected is left out of the scans.
gc.set_threshold(50_000, 20, 100)


def pytest_collection_finish(session):
    gc.collect()
    gc.freeze()


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    # An xdist worker has reported every result by now.  Its normal exit would free each of
    # the programs it compiled one by one (JAX's atexit teardown), and the run's end waits
    # for it; the operating system reclaims them at once.
    if os.environ.get("PYTEST_XDIST_WORKER"):
        atexit.register(_end_worker)


def _end_worker() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


# Full-size studies only when asked for; CI runs the small versions of the same tests.
FULL = os.environ.get("JAXQUAD_FULL", "") == "1"


@pytest.fixture
def x64():
    """Run a test in float64 (verification precision) without leaking x64 to other tests."""
    with jax.enable_x64(True):
        yield


# One persistent compilation cache for the whole run, shared by the xdist workers, the CLI
# subprocesses and the notebook kernels (they inherit JAXQUAD_CACHE): a program that several
# tests build compiles once.  The first process of the run (pytest's controller) makes it and
# removes it at exit; JAX locks a size-bounded cache's entries across processes.  A user's own
# JAXQUAD_CACHE is not used: a run starts cold, as CI does.  Programs are stored above the
# CLI's own compile-time threshold (`enable_persistent_cache`'s default): the in-process CLI
# tests set it anyway, and from the start of the run it does not depend on the tests' order.
if os.environ.get("JAXQUAD_TEST_RUN_CACHE") is None:
    _CACHE_DIR = tempfile.mkdtemp(prefix="jaxquad-test-xla-")
    os.environ["JAXQUAD_TEST_RUN_CACHE"] = _CACHE_DIR
    atexit.register(shutil.rmtree, _CACHE_DIR, ignore_errors=True)
_CACHE_DIR = os.environ["JAXQUAD_TEST_RUN_CACHE"]
os.environ["JAXQUAD_CACHE"] = _CACHE_DIR
enable_persistent_cache(_CACHE_DIR)


def _cpu_quota() -> int | None:
    """The cores a cgroup CPU quota allows this process (cgroup v2 cpu.max, v1 cfs files), or
    None without a quota: a container may see more cores than it may use."""
    import math

    for path in ("/sys/fs/cgroup/cpu.max",):
        try:
            quota, period = open(path).read().split()[:2]
            return None if quota == "max" else max(1, math.ceil(int(quota) / int(period)))
        except (OSError, ValueError):
            pass
    try:
        quota = int(open("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read())
        period = int(open("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read())
        return None if quota <= 0 else max(1, math.ceil(quota / period))
    except (OSError, ValueError):
        return None


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core this process may use (its affinity mask and CPU quota),
    not per core the machine has: workers beyond the usable cores only compete for them."""
    from jaxquad.simulation.devices import usable_cores

    quota = _cpu_quota()
    return max(1, min(usable_cores(), quota or usable_cores()))
