"""Test helper: the environment without the session's XLA:CPU hoisting flag (``conftest.py``)."""
import os

import pytest

from mpnc_jax import xla_cpu

FLAG = f"--xla_backend_extra_options={xla_cpu.HOIST_OPTION}={xla_cpu.HOIST_BYTES}"


def env_without_hoisting() -> dict:
    """``os.environ`` less the flag, which conftest sets for the session as the CLI does for its process."""
    return dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "").replace(FLAG, "").strip())


#: Skips a test that needs the hoisting flag to be this suite's: an ``XLA_FLAGS`` of the user's
#: own that names ``xla_backend_extra_options`` is left alone by the CLI (and by conftest).
users_backend_options = pytest.mark.skipif(
    "xla_backend_extra_options" in env_without_hoisting()["XLA_FLAGS"],
    reason="XLA_FLAGS names xla_backend_extra_options: the user's own setting, left alone")
