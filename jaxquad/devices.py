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
BENCHMARKS.md).  It changes buffer assignment only, not the arithmetic (a test compares the
shipped settings with XLA's defaults, below).  Set only for jaxlib >= 0.5, where the flag is
known to exist (an unknown flag in XLA_FLAGS aborts XLA), and only when XLA_FLAGS does not set
it already.

And it raises the size limit of XLA:CPU's small-while-loop pass to 10 MB
(`--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=10000000`; the default
is 1 kB).  That pass compiles a while loop whose buffers it deems small into one kernel instead
of a sequence of thunks, one per fusion and copy, each dispatched by the runtime.  A rollout's
loops are dozens of small fusions each (a few hundred vehicles wide), so the dispatch was most
of their cost.  Measured with `jaxquad bench` (empty cache, region analysis on; batch 4096
Euler / RK4, batch 1 RK4, forward-mode and reverse-mode gradient at 256 x 30 s, the latter's
compile): 1 kB (default) 30-42 M / 19-20 M / 0.29-0.43 M / 1.33-1.45 s / 23-27 s; 1 MB 48 M /
24 M / 1.4 M / 0.93 s / 23 s; **10 MB 64 M / 34 M / 2.7 M / 0.81 s / 26 s**; 100 MB and 10 GB
much the same at run time, but the reverse-mode gradient then compiles in 70-92 s (its loops,
which carry the stacked residuals, are hoisted too, into kernels that LLVM is slow to
compile).  (Those figures predate `so3.components`, after which the reverse-mode gradient at
10 MB runs in 0.95-0.99 s and compiles in 14.9-15.2 s.)  Set only for jaxlib >= 0.7.1 (the
thunk runtime with this pass), and only when XLA_FLAGS passes no backend options of its own.
`JAXQUAD_SMALL_LOOP_BYTES` sets another limit (0: leave XLA's default).  The price is compile
time for reverse-mode gradients of small batches: each float64 2-draw, 2 s gradient test of
`tests/test_tuning.py` takes 16 -> 35 s, mostly compiling (measured with `so3.components`;
before it, their compile alone took 41 -> 123 s).  The test suite, which is compile-bound,
therefore runs with XLA's defaults for both options and checks in a subprocess that the shipped
settings give the same runs.

It also tells LLVM's loop unroller not to unroll partially (nor at run time) and to unroll
fully only loops of at most 4 iterations (`LLVM_UNROLL_OPTIONS`, LLVM options that XLA passes
on from its backend options).  With the small-loop limit above, a rollout's whole loop nest is
one LLVM function of ~30 k lines; LLVM's default unroller copies each of its few hundred
vectorized loops a few times over, every unrolled loop invalidates the scalar evolution of the
whole function, and the later passes and instruction selection then work on every copy (a
`perf` profile of the RK4 compile: LLVM 67 % of it, the unroller alone 8 %).  The
loops are a block of vehicles wide (32 iterations of 8 floats at 256 vehicles), too short for
partial unrolling to pay; the loops over 3 and 4 components keep their full unrolling (a limit
of 1 or 2 ran 10-15 % slower).  Measured (separate processes, alternating, 2 devices, AMD EPYC):
batch-4096 RK4 rollout compiled in 2.8-3.1 s against 4.1-4.4 s (XLA alone; tracing and
lowering add 0.9 s), Euler 3.1 against 3.9 s and the tuner's forward-mode gradient 10.3
against 12.0 s (one run each, tracing included); run times unchanged (RK4 30.5-32.0 M
against 29.6-31.5 M steps/s; see BENCHMARKS.md).  Results
change in the last float32 bits (the kernels round differently), enough for fifty Adam steps
of the tuner to land on gains that differ in the fourth digit.  Set in the same backend
options as the small-loop limit, also when that is 0, and not when XLA_FLAGS passes backend
options of its own; only for jaxlib 0.7.1 to 0.10.x (`LLVM_OPTIONS_BEFORE`), the releases
checked: LLVM ends the process at the first compile on an option it does not know.

It turns off XLA:CPU's YNNPACK fusions (`--xla_cpu_experimental_ynn_fusion_type=`, an empty
list).  They move large reductions out of XLA's own code into library calls, and a while loop
that contains one is then left out of the small-while-loop pass.  The products of
`jaxquad.so3` are sums over the contracted axis, 27 terms per vehicle for a 3x3 product: in
the compiled programs those of 1,728 and 3,456 elements stayed in XLA's code, those of 13,824
(the forward-mode gradient's four tangents over 128 vehicles) and 55,296 (2048 vehicles per
device) went to the library.  With the fusions on, the control loop of a batch-4096 rollout ran
thunk by thunk: 7.8 M Euler / 7.1 M RK4 steps/s against 56 M / 31 M without them, and the
forward-mode gradient at 256 x 30 s took 4.0 s against 1.0 s.  Set only for the jaxlib
releases known to have the flag (`YNN_FLAG_RELEASES`), and not when XLA_FLAGS sets it.

On a CPU with AVX-512 it also asks XLA:CPU for 512-bit vectors
(`--xla_cpu_prefer_vector_width=512`; XLA's default is 256 bits even where the CPU has wider
ones).  Every loop of a rollout is elementwise over a block of vehicles, so the wider vectors
do half the iterations.  Measured
in one process (the same programs compiled both ways, timed in alternating rounds, median of
7-11; 2 devices, Xeon with AVX-512): batch 4096 Euler 64.6 -> 78.7 M steps/s (67.3 -> 77.7 M
in a second run), RK4 34.4 -> 46.2 M; batch 1 Euler 2.2 -> 3.3 M, RK4 1.8 -> 2.4 M; at
256 x 30 s the tuner's objective 0.119 -> 0.098 s, its forward-mode gradient 0.822 -> 0.675
s, its reverse-mode gradient 0.863 -> 0.841 s; compile times unchanged.  Results change in the
last float32 bits only (the same arithmetic, vectorized differently).  Not set when XLA_FLAGS
sets it already, nor on a CPU without AVX-512 (where it would only be split into halves).
"""

from __future__ import annotations

import os
import re

from .errors import JaxquadError

__all__ = ["use_cpu_cores", "usable_cores"]

_FLAG = "--xla_force_host_platform_device_count"
_REGION_FLAG = "--xla_cpu_copy_insertion_use_region_analysis"
_BACKEND_FLAG = "--xla_backend_extra_options"
_HOIST_OPTION = "xla_cpu_small_while_loop_byte_threshold"
_VECTOR_FLAG = "--xla_cpu_prefer_vector_width"
_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
# The jaxlib releases whose XLA knows that flag (an unknown flag in XLA_FLAGS aborts XLA): from
# this one to before the second.  Run with 0.10.2; 0.9.0's library has the flag, 0.8.0's not.
YNN_FLAG_RELEASES = ((0, 9), (0, 11))
SMALL_LOOP_BYTES = 10_000_000  # default of $JAXQUAD_SMALL_LOOP_BYTES
# LLVM's loop unroller (module docstring): no partial or runtime unrolling, full unrolling of
# loops of up to 4 iterations.  LLVM options, passed through XLA's backend options.
LLVM_UNROLL_OPTIONS = ("-unroll-allow-partial=false", "-unroll-full-max-count=4")
# An LLVM option that LLVM does not know ends the process at the first compile ("Unknown
# command line argument", exit 1), so they go only to the jaxlib releases they were checked
# with: from 0.7.1 (the small-loop pass) to before this one.
LLVM_OPTIONS_BEFORE = (0, 11)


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
    region-analysis copy insertion, a larger small-while-loop limit, a lighter loop unroller,
    no YNNPACK fusions and, on an AVX-512 CPU, 512-bit vectors to $XLA_FLAGS unless it sets
    them itself (module docstring).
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
    hoist = _small_loop_bytes()
    flags = os.environ.get("XLA_FLAGS", "")
    if _backends_started():
        import jax

        return len(jax.devices("cpu"))
    if _REGION_FLAG not in flags and _jaxlib_at_least(0, 5):
        flags = (flags + f" {_REGION_FLAG}=true").strip()
        os.environ["XLA_FLAGS"] = flags
    unroll = not _jaxlib_at_least(*LLVM_OPTIONS_BEFORE)
    backend = ([f"{_HOIST_OPTION}={hoist}"] if hoist else []) + (
        list(LLVM_UNROLL_OPTIONS) if unroll else [])
    if backend and _BACKEND_FLAG not in flags and _jaxlib_at_least(0, 7, 1):
        flags = (flags + f" {_BACKEND_FLAG}={','.join(backend)}").strip()
        os.environ["XLA_FLAGS"] = flags
    if _YNN_FLAG not in flags and _knows_ynn_flag():
        flags = (flags + f" {_YNN_FLAG}=").strip()
        os.environ["XLA_FLAGS"] = flags
    if _VECTOR_FLAG not in flags and _has_avx512() and _jaxlib_at_least(0, 5):
        flags = (flags + f" {_VECTOR_FLAG}=512").strip()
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


def _small_loop_bytes() -> int:
    """$JAXQUAD_SMALL_LOOP_BYTES (default `SMALL_LOOP_BYTES`), validated."""
    env = os.environ.get("JAXQUAD_SMALL_LOOP_BYTES")
    if env is None or env == "":
        return SMALL_LOOP_BYTES
    try:
        value = int(env)
    except ValueError:
        raise JaxquadError(f"JAXQUAD_SMALL_LOOP_BYTES must be a whole number, not {env!r}")
    if value < 0:
        raise JaxquadError(f"JAXQUAD_SMALL_LOOP_BYTES must be >= 0 (got {value})")
    return value


def _has_avx512() -> bool:
    """Whether this CPU has AVX-512 (its foundation set, per /proc/cpuinfo; False where the OS
    does not say)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def _knows_ynn_flag() -> bool:
    """Whether the installed jaxlib is one of `YNN_FLAG_RELEASES`."""
    first, after = YNN_FLAG_RELEASES
    return _jaxlib_at_least(*first) and not _jaxlib_at_least(*after)


def _jaxlib_at_least(*release: int) -> bool:
    """Whether the installed jaxlib is at least `release` (False when that is unknown)."""
    try:
        from importlib.metadata import version

        parts = re.match(r"(\d+)\.(\d+)(?:\.(\d+))?", version("jaxlib"))
        have = tuple(int(x or 0) for x in parts.groups())
    except Exception:
        return False
    return have >= release + (0,) * (3 - len(release))


def _backends_started() -> bool:
    try:  # private, hence guarded: an unknown answer means "not started" (the flag is then
        from jax._src import xla_bridge  # set and merely ignored if JAX had started)

        return bool(xla_bridge.backends_are_initialized())
    except Exception:
        return False
