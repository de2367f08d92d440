"""One JAX device per CPU core, and the XLA:CPU settings that batched rollouts need.

XLA:CPU runs one device's program on one core: its intra-op threading does not split the small
loops of a rollout.  `rollout.rollout_batch` splits a batch over all devices with `shard_map`, so
with one host-platform device per core (`XLA_FLAGS=--xla_force_host_platform_device_count=N`)
every core works.  The flag must be set before JAX creates its CPU client (the first
computation or `jax.devices()` call): the `jaxquad` command line calls `use_cpu_cores()` first
thing, a notebook calls it in its first cell.  Set `JAXQUAD_CPU_DEVICES=1` to keep a single
device.  A GPU backend is not affected.

`use_cpu_cores()` also adds the following XLA:CPU settings to `XLA_FLAGS`, each only where the
installed jaxlib is known to accept it (an unknown flag aborts XLA; an unknown LLVM option ends
the process at its first compile) and only where `XLA_FLAGS` does not set it already:

- Region-based live-range analysis in copy insertion (`REGION_FLAG`=true; off by XLA's
  default; jaxlib >= 0.5).  Without it XLA copies most loop-carried values of a scan step
  before they are overwritten in place, and at a rollout's block sizes (a few hundred vehicles
  per kernel) every copy kernel counts.  It changes buffer assignment only, not the arithmetic.
- A small-while-loop limit of `SMALL_LOOP_BYTES` = 10 MB
  (`--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=...`; XLA's default is
  1 kB; jaxlib >= 0.7.1, and not when `XLA_FLAGS` passes backend options of its own).  That
  pass compiles a while loop whose buffers it deems small into one kernel instead of a sequence
  of thunks, one per fusion and copy, each dispatched by the runtime; a rollout's loops are
  dozens of small fusions each, so the dispatch would be most of their cost.  Much larger
  limits also hoist the reverse-mode gradient's loops (which carry the stacked residuals) into
  kernels that LLVM is slow to compile.  `JAXQUAD_SMALL_LOOP_BYTES` sets another limit (0:
  XLA's default).  The price is compile time for reverse-mode gradients of small batches, so
  the test suite, which is compile-bound, runs with XLA's defaults for this option and the
  region analysis, and checks in a subprocess that the shipped settings give the same runs.
- A lighter LLVM loop unroller (`LLVM_UNROLL_OPTIONS`: no partial or runtime unrolling, full
  unrolling of loops of at most 4 iterations), in the same backend options, also when the
  small-loop limit is 0; jaxlib 0.7.1 to before `LLVM_OPTIONS_BEFORE`.  With the small-loop
  limit a rollout's whole loop nest is one large LLVM function; the default unroller copies
  each of its vectorized loops a few times over, every unrolled loop invalidates the scalar
  evolution of the whole function, and the later passes work on every copy.  The loops are a
  block of vehicles wide, too short for partial unrolling to pay; the loops over 3 and 4
  components keep their full unrolling.  Results change in the last float32 bits (the kernels
  round differently).
- No YNNPACK fusions (`--xla_cpu_experimental_ynn_fusion_type=`, an empty list; jaxlib in
  `YNN_FLAG_RELEASES`).  They move large reductions -- the sums of `jaxquad.math.so3`'s products
  over a wide block of vehicles -- out of XLA's own code into library calls, and a while loop
  that contains one is then left out of the small-while-loop pass: the control loop would run
  thunk by thunk.
- On a CPU with AVX-512, 512-bit vectors (`--xla_cpu_prefer_vector_width=512`; XLA's default
  is 256 bits even where the CPU has wider ones).  Every loop of a rollout is elementwise over
  a block of vehicles, so the wider vectors do half the iterations.  Results change in the
  last float32 bits only (the same arithmetic, vectorized differently).

An XLA that does not know one of these options would abort at start-up, before a command
prints anything.  The release bounds above are those the options were checked with; on a
jaxlib from `PROBE_FROM` on, which they were not, `use_cpu_cores` first tries them in a
subprocess (`rejected_options`: once per jaxlib version, the answer kept beside the
compilation cache) and leaves out any that XLA rejects, with one warning line on stderr.
`JAXQUAD_XLA_OPTIONS` names more XLA options to add the same way on any jaxlib (tried first,
left out with the warning where XLA rejects them); `XLA_FLAGS` itself is passed on untried.
"""

from __future__ import annotations

import os
import re

from jaxquad.errors import JaxquadError

__all__ = ["use_cpu_cores", "usable_cores", "jaxlib_at_least", "has_avx512", "knows_ynn_flag",
           "backends_started", "REGION_FLAG", "SMALL_LOOP_BYTES", "LLVM_UNROLL_OPTIONS",
           "LLVM_OPTIONS_BEFORE", "YNN_FLAG_RELEASES", "PROBE_FROM", "rejected_options",
           "probe_cache_path"]

_FLAG = "--xla_force_host_platform_device_count"
#: XLA:CPU's region-based live-range analysis in copy insertion (module docstring).
REGION_FLAG = "--xla_cpu_copy_insertion_use_region_analysis"
_BACKEND_FLAG = "--xla_backend_extra_options"
_HOIST_OPTION = "xla_cpu_small_while_loop_byte_threshold"
_VECTOR_FLAG = "--xla_cpu_prefer_vector_width"
_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
#: The jaxlib releases whose XLA knows `_YNN_FLAG` (an unknown flag in XLA_FLAGS aborts XLA):
#: from the first to before the second (0.9.0's library has the flag, 0.8.0's does not).
YNN_FLAG_RELEASES = ((0, 9), (0, 11))
#: XLA:CPU's small-while-loop limit, bytes: the default of $JAXQUAD_SMALL_LOOP_BYTES.
SMALL_LOOP_BYTES = 10_000_000
#: LLVM's loop unroller (module docstring): no partial or runtime unrolling, full unrolling of
#: loops of up to 4 iterations.  LLVM options, passed through XLA's backend options.
LLVM_UNROLL_OPTIONS = ("-unroll-allow-partial=false", "-unroll-full-max-count=4")
#: The first jaxlib release that does not get `LLVM_UNROLL_OPTIONS`: an LLVM option that LLVM
#: does not know ends the process at the first compile ("Unknown command line argument", exit
#: 1), so they go only to the releases they were checked with, from 0.7.1 (the small-loop pass)
#: to before this one.
LLVM_OPTIONS_BEFORE = (0, 11)
#: The first jaxlib release that jaxquad's XLA options were not checked with: from it on,
#: `use_cpu_cores` tries them in a subprocess before it sets them (`rejected_options`).
PROBE_FROM = (0, 11)


def usable_cores() -> int:
    """The number of CPU cores this process may run on (its affinity mask where the OS reports
    one; at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def compile_parallel(lowered: dict, workers: int | None = None) -> dict:
    """Compile lowered programs in parallel threads: XLA:CPU compiles one program on one core,
    so a run that needs several programs waits for the longest one, not for their sum.

    Args:
      lowered: {key: `jax.stages.Lowered`} (a jitted function's `.lower(...)`).
      workers: threads (default: `usable_cores()`).

    Returns:
      {key: `jax.stages.Compiled`}.  A jitted function called with the arguments it was
      lowered for reuses its compiled program.
    """
    from concurrent.futures import ThreadPoolExecutor

    if not lowered:
        return {}
    n = max(1, min(len(lowered), workers or usable_cores()))
    with ThreadPoolExecutor(n) as pool:
        futures = {key: pool.submit(low.compile) for key, low in lowered.items()}
        return {key: fut.result() for key, fut in futures.items()}


def use_cpu_cores(n: int | None = None) -> int:
    """Ask for `n` host-platform CPU devices and the rollout's XLA:CPU settings before JAX starts.

    Call it before the first JAX computation.  A count already in $XLA_FLAGS is left as it is;
    so is a JAX whose backends already started (it then keeps the devices it has).  Also adds
    XLA:CPU's region-analysis copy insertion, a larger small-while-loop limit, a lighter loop
    unroller, no YNNPACK fusions and, on an AVX-512 CPU, 512-bit vectors to $XLA_FLAGS unless
    it sets them itself (module docstring), and the options of $JAXQUAD_XLA_OPTIONS.  Options
    that the installed jaxlib was not checked with are tried first (`rejected_options`); those
    XLA rejects are left out, with one warning line on stderr.

    Args:
      n: the device count (default: $JAXQUAD_CPU_DEVICES, else `usable_cores()`).

    Returns:
      The CPU device count that will apply.

    Raises:
      JaxquadError: a count below 1, a $JAXQUAD_CPU_DEVICES or $JAXQUAD_SMALL_LOOP_BYTES
        that is not a valid whole number, or a $JAXQUAD_XLA_OPTIONS word that is not an
        option (`--name=value`).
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
    extra = _extra_options()
    flags = os.environ.get("XLA_FLAGS", "")
    if backends_started():
        import jax

        return len(jax.devices("cpu"))
    # Each option is one XLA_FLAGS token; the backend options one token each here, merged
    # into a single --xla_backend_extra_options below.
    ours = []
    if REGION_FLAG not in flags and jaxlib_at_least(0, 5):
        ours.append(f"{REGION_FLAG}=true")
    unroll = not jaxlib_at_least(*LLVM_OPTIONS_BEFORE)
    backend = ([f"{_HOIST_OPTION}={hoist}"] if hoist else []) + (
        list(LLVM_UNROLL_OPTIONS) if unroll else [])
    if backend and _BACKEND_FLAG not in flags and jaxlib_at_least(0, 7, 1):
        ours += [f"{_BACKEND_FLAG}={o}" for o in backend]
    if _YNN_FLAG not in flags and knows_ynn_flag():
        ours.append(f"{_YNN_FLAG}=")
    if _VECTOR_FLAG not in flags and has_avx512() and jaxlib_at_least(0, 5):
        ours.append(f"{_VECTOR_FLAG}=512")
    # XLA_FLAGS' own backend options are all of them (as for ours), its other names its own
    mine = [o for o in extra if _key(o) not in flags
            and not (o.startswith(_BACKEND_FLAG + "=") and _BACKEND_FLAG in flags)]
    ours = [o for o in ours if _key(o) not in {_key(m) for m in mine}]  # the user's value wins
    # Only options not checked with the installed jaxlib are probed: ours on a release from
    # PROBE_FROM on, and $JAXQUAD_XLA_OPTIONS on any.
    unchecked = (ours if jaxlib_at_least(*PROBE_FROM) else []) + mine
    rejected = set(rejected_options(unchecked)) if unchecked else set()
    if rejected:
        import sys

        shown = ", ".join(_shown(o) for o in unchecked if o in rejected)
        print(f"jaxquad: warning: the installed jaxlib ({_jaxlib_version()}) rejects XLA "
              f"option(s) {shown}; running without them", file=sys.stderr)
    flags = " ".join([flags.strip(), *_merged([o for o in ours + mine if o not in rejected])])
    flags = flags.strip()
    if flags != os.environ.get("XLA_FLAGS", ""):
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


def _merged(options: list[str]) -> list[str]:
    """XLA_FLAGS tokens for `options`: the backend options (one token each) joined into one
    --xla_backend_extra_options at the place of the first, the others as they are."""
    out, backend = [], []
    for o in options:
        if o.startswith(_BACKEND_FLAG + "="):
            if not backend:
                out.append(None)
            backend.append(o.split("=", 1)[1])
        else:
            out.append(o)
    return [f"{_BACKEND_FLAG}={','.join(backend)}" if o is None else o for o in out]


def _key(option: str) -> str:
    """What an option sets: a flag's name, a backend option's own name."""
    if option.startswith(_BACKEND_FLAG + "="):
        return option.split("=", 1)[1].split("=", 1)[0]
    return option.split("=", 1)[0]


def _shown(option: str) -> str:
    """An option as the warning names it (a backend option by itself)."""
    return option.split("=", 1)[1] if option.startswith(_BACKEND_FLAG + "=") else option


def _extra_options() -> list[str]:
    """$JAXQUAD_XLA_OPTIONS as a list of XLA_FLAGS tokens, validated (each `--name[=value]`)."""
    out = []
    for tok in os.environ.get("JAXQUAD_XLA_OPTIONS", "").split():
        if not re.fullmatch(r"--[A-Za-z0-9_]+(=\S*)?", tok):
            raise JaxquadError(f"JAXQUAD_XLA_OPTIONS must be XLA options (--name=value), "
                               f"not {tok!r}")
        if tok.startswith(_BACKEND_FLAG + "="):  # one option per backend option
            out += [f"{_BACKEND_FLAG}={o}" for o in tok.split("=", 1)[1].split(",") if o]
        else:
            out.append(tok)
    return out


#: The program an option is tried with: JAX starts its CPU client (where XLA parses
#: XLA_FLAGS) and compiles a loop (where LLVM parses its options).
_PROBE = ("import jax, jax.numpy as jnp\n"
          "f = jax.jit(lambda x: jax.lax.fori_loop(0, 3, lambda i, y: jnp.sin(y) + y, x))\n"
          "f(jnp.ones(8)).block_until_ready()\n")


def rejected_options(options: list[str], timeout: float = 300.0) -> list[str]:
    """The XLA options that the installed jaxlib rejects, found by trying them in a fresh
    process and remembered per jaxlib version.

    An option XLA does not know aborts it when the CPU client starts (an unknown LLVM option
    ends the process at its first compile), so each is tried in a subprocess before this
    process uses it: all of them in one process first, and only where that fails each by
    itself (in parallel).  The answers go to `probe_cache_path()` (one small JSON file per
    jaxlib version), so a later call with the same options starts no process.  A try that
    times out counts as rejected and is not remembered.

    Args:
      options: XLA_FLAGS tokens, e.g. "--xla_cpu_prefer_vector_width=512"; a backend option
        as "--xla_backend_extra_options=OPTION", one each.
      timeout: seconds one try may take.

    Returns:
      Those of `options` that failed, in their order.
    """
    import json
    import subprocess
    import sys

    path = probe_cache_path()
    try:
        known = json.loads(path.read_text())
        known = {k: v for k, v in known.items() if isinstance(v, bool)}
    except (OSError, ValueError, AttributeError):
        known = {}
    todo = [o for o in dict.fromkeys(options) if o not in known]
    if todo:
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env["JAX_PLATFORMS"] = "cpu"  # the options are XLA:CPU's; no accelerator is started

        def start(opts):
            return subprocess.Popen([sys.executable, "-c", _PROBE], env=dict(
                env, XLA_FLAGS=" ".join(_merged(opts))), stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        def finish(p):
            try:
                return p.wait(timeout=timeout) == 0
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                return None

        together = finish(start(todo))
        if together or len(todo) == 1:
            found = {o: together for o in todo}
        else:
            procs = [(o, start([o])) for o in todo]
            found = {o: finish(p) for o, p in procs}
        new = {o: ok for o, ok in found.items() if ok is not None}
        if new:
            _write_json(path, {**known, **new})
        known = {**known, **{o: bool(ok) for o, ok in found.items()}}
    return [o for o in options if not known[o]]


def probe_cache_path():
    """Where `rejected_options` remembers its answers for the installed jaxlib: the folder of
    the compilation cache ($JAXQUAD_CACHE, else ~/.cache/jaxquad/xla), file
    xla-flags-<jaxlib version>.json."""
    from pathlib import Path

    folder = os.environ.get("JAXQUAD_CACHE") or str(Path.home() / ".cache" / "jaxquad" / "xla")
    return Path(folder) / f"xla-flags-{_jaxlib_version()}.json"


def _write_json(path, data) -> None:
    """Write `data` to `path` whole (a temporary file renamed into place); a folder that
    cannot be written only means the next call probes again."""
    import json
    import tempfile

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
        os.replace(tmp, path)
    except OSError:
        pass


def _jaxlib_version() -> str:
    """The installed jaxlib's version string ("unknown" where its metadata is missing)."""
    try:
        from importlib.metadata import version

        return version("jaxlib")
    except Exception:
        return "unknown"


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


def has_avx512() -> bool:
    """Whether this CPU has AVX-512 (its foundation set, per /proc/cpuinfo; False where the OS
    does not say): `use_cpu_cores` then asks for 512-bit vectors."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def knows_ynn_flag() -> bool:
    """Whether the installed jaxlib is one of `YNN_FLAG_RELEASES` (its XLA knows the YNNPACK
    fusion flag)."""
    first, after = YNN_FLAG_RELEASES
    return jaxlib_at_least(*first) and not jaxlib_at_least(*after)


def jaxlib_at_least(*release: int) -> bool:
    """Whether the installed jaxlib is at least a release.

    Args:
      *release: the release's numbers, e.g. 0, 7, 1 (missing ones count as 0).

    Returns:
      True if the installed jaxlib is that release or later; False when it is older or its
      version is unknown.
    """
    try:
        from importlib.metadata import version

        parts = re.match(r"(\d+)\.(\d+)(?:\.(\d+))?", version("jaxlib"))
        have = tuple(int(x or 0) for x in parts.groups())
    except Exception:
        return False
    return have >= release + (0,) * (3 - len(release))


def backends_started() -> bool:
    """Whether JAX has already created its backends (XLA_FLAGS set now would be ignored)."""
    try:  # a private JAX module, hence guarded: an unknown answer means "not started" (the
        from jax._src import xla_bridge  # flags are then set and merely ignored if JAX started)

        return bool(xla_bridge.backends_are_initialized())
    except Exception:
        return False
