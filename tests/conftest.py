import os

import jax
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

# Full-size studies only when asked for; CI runs the small versions of the same tests.
FULL = os.environ.get("JAXQUAD_FULL", "") == "1"


@pytest.fixture
def x64():
    """Run a test in float64 (verification precision) without leaking x64 to other tests."""
    with jax.enable_x64(True):
        yield
