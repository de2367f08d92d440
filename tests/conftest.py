import os

import tempfile

import jax
import pytest

from jaxquad.devices import use_cpu_cores

# The suite runs as the command line does: one JAX CPU device per core, set before JAX starts
# and inherited (through XLA_FLAGS) by the CLI subprocesses that tests start, so in-process and
# subprocess runs see the same devices (results are bit-reproducible per device count).
N_DEVICES = use_cpu_cores()

os.environ.setdefault("MPLBACKEND", "Agg")

# Full-size studies only when asked for; CI runs the small versions of the same tests.
FULL = os.environ.get("JAXQUAD_FULL", "") == "1"


@pytest.fixture
def x64():
    """Run a test in float64 (verification precision) without leaking x64 to other tests."""
    with jax.enable_x64(True):
        yield


# One persistent compilation cache for the session: the many rollouts built from equal
# configurations (fresh closures each) then compile once.
jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="jaxquad-test-xla-"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
