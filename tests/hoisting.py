"""Test helper: the environment without the session's XLA:CPU hoisting flag (``conftest.py``)."""
import os

from mpnc_jax import xla_cpu

FLAG = f"--xla_backend_extra_options={xla_cpu.HOIST_OPTION}={xla_cpu.HOIST_BYTES}"


def env_without_hoisting() -> dict:
    """``os.environ`` less the flag, which conftest sets for the session as the CLI does for its process."""
    return dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "").replace(FLAG, "").strip())
