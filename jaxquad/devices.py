"""One JAX device per CPU core, so that batched rollouts use every core.

XLA:CPU runs one device's program on one core (its intra-op threading does not split the small
loops of a rollout: measured slower on 2 cores than pinned to 1).  `rollout.rollout_batch`
splits a batch over all devices with `shard_map`; with one host-platform device per core
(`XLA_FLAGS=--xla_force_host_platform_device_count=N`) that puts every core to work: 7.7 ->
18 M closed-loop steps/s at batch 4096 on this 2-core machine.  The flag must be set before
JAX creates its CPU client (the first computation or `jax.devices()` call); the `jaxquad`
command line calls `use_cpu_cores()` first thing, a notebook calls it in its first cell.
Set `JAXQUAD_CPU_DEVICES=1` to keep a single device.  A GPU backend is not affected.

`use_cpu_cores()` also turns on XLA:CPU's region-based live-range analysis in copy insertion
(`--xla_cpu_copy_insertion_use_region_analysis=true`, off by XLA's default).  Without it XLA
copies most loop-carried values of a scan step before they are overwritten in place: the soa
physics substep ran 30 copy kernels beside its 34 fusions, the control step 10 beside 89 (at
the rollout's block sizes every kernel is a few hundred vehicles wide, so each one counts);
with it 10 and 4.  Measured, interleaved in one process (median of 9-11 runs, 2 devices):
batch 4096 RK4 18.8 -> 21.0 M steps/s, Euler 33.4 -> 34.4 M (best 36.4 -> 41.1 M); batch 1
RK4 0.37 -> 0.41 M; the forward-mode gradient 533 -> 432 ms at 256 x 10 s (see
BENCHMARKS.md).  It changes buffer assignment only, not the arithmetic (the suite runs with
it).  Set only for jaxlib >= 0.5, where the flag is known to exist (an unknown flag in
XLA_FLAGS aborts XLA), and only when XLA_FLAGS does not set it already.
"""

from __future__ import annotations

import os

from .errors import JaxquadError

__all__ = ["use_cpu_cores", "usable_cores"]

_FLAG = "--xla_force_host_platform_device_count"
_REGION_FLAG = "--xla_cpu_copy_insertion_use_region_analysis"


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS reports one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def use_cpu_cores(n: int | None = None) -> int:
    """Ask for `n` host-platform devices (default: $JAXQUAD_CPU_DEVICES, else one per usable
    core) before JAX starts; returns the count that will apply.

    A count already in $XLA_FLAGS is left as it is; so is a JAX whose backends already started
    (it then keeps the devices it has, and their count is returned).  Also adds XLA:CPU's
    region-analysis copy insertion to $XLA_FLAGS unless it is set there (module docstring).
    """
    env = os.environ.get("JAXQUAD_CPU_DEVICES")
    if n is None and env:
        try:
            n = int(env)
        except ValueError:
            raise JaxquadError(f"JAXQUAD_CPU_DEVICES must be a whole number, not {env!r}")
    if n is None:
        n = usable_cores()
    if n < 1:
        raise JaxquadError(f"the CPU device count must be >= 1 (got {n})")
    flags = os.environ.get("XLA_FLAGS", "")
    if _backends_started():
        import jax

        return len(jax.devices("cpu"))
    if _REGION_FLAG not in flags and _knows_region_flag():
        flags = (flags + f" {_REGION_FLAG}=true").strip()
        os.environ["XLA_FLAGS"] = flags
    if _FLAG in flags:
        for tok in flags.split():
            if tok.startswith(_FLAG + "="):
                try:
                    return int(tok.split("=", 1)[1])
                except ValueError:
                    break
        return n
    if n > 1:
        os.environ["XLA_FLAGS"] = (flags + f" {_FLAG}={n}").strip()
    return n


def _knows_region_flag() -> bool:
    """Whether the installed jaxlib's XLA knows `_REGION_FLAG` (jaxlib >= 0.5)."""
    try:
        from importlib.metadata import version

        major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
    except Exception:
        return False
    return (major, minor) >= (0, 5)


def _backends_started() -> bool:
    try:  # private, hence guarded: an unknown answer means "not started" (the flag is then
        from jax._src import xla_bridge  # set and merely ignored if JAX had started)

        return bool(xla_bridge.backends_are_initialized())
    except Exception:
        return False
