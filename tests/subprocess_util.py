"""Helpers for tests that run code in a fresh process."""

import os


def xla_flags_with_devices(n: int) -> str:
    """The suite's XLA_FLAGS (its compile settings: tests/conftest.py) with n host devices."""
    keep = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    return " ".join(keep + [f"--xla_force_host_platform_device_count={n}"])
