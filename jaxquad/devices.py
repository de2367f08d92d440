"""One JAX device per CPU core, so that batched rollouts use every core.

XLA:CPU runs one device's program on one core (its intra-op threading does not split the small
loops of a rollout: measured slower on 2 cores than pinned to 1).  `rollout.rollout_batch`
splits a batch over all devices with `shard_map`; with one host-platform device per core
(`XLA_FLAGS=--xla_force_host_platform_device_count=N`) that puts every core to work: 7.7 ->
18 M closed-loop steps/s at batch 4096 on this 2-core machine.  The flag must be set before
JAX creates its CPU client (the first computation or `jax.devices()` call); the `jaxquad`
command line calls `use_cpu_cores()` first thing, a notebook calls it in its first cell.
Set `JAXQUAD_CPU_DEVICES=1` to keep a single device.  A GPU backend is not affected.
"""

from __future__ import annotations

import os

from .errors import JaxquadError

__all__ = ["use_cpu_cores", "usable_cores"]

_FLAG = "--xla_force_host_platform_device_count"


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
    (it then keeps the devices it has, and their count is returned).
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


def _backends_started() -> bool:
    try:  # private, hence guarded: an unknown answer means "not started" (the flag is then
        from jax._src import xla_bridge  # set and merely ignored if JAX had started)

        return bool(xla_bridge.backends_are_initialized())
    except Exception:
        return False
