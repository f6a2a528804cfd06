"""Test helper: the environment without the session's XLA:CPU hoisting flag (``conftest.py``)."""
import os

import pytest

from mpnc_jax import xla_cpu

FLAG = xla_cpu.hoist_flag()


def env_without_hoisting() -> dict:
    """``os.environ`` less the flag, which conftest sets for the session as the CLI does for its process."""
    return dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "").replace(FLAG, "").strip())


#: Whether the ``XLA_FLAGS`` the suite was started with names the backend options itself: the
#: user's own setting, which the CLI (and conftest) leave alone.
USERS_OWN = xla_cpu.users_own_setting(env_without_hoisting()["XLA_FLAGS"])

#: Skips a test that needs the hoisting flag to be this suite's.
users_backend_options = pytest.mark.skipif(
    USERS_OWN, reason="XLA_FLAGS names xla_backend_extra_options: the user's own setting, left alone")
