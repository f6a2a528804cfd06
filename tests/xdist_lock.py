"""A readers-writer lock across pytest-xdist workers, for tests that must run alone.

The multi-process tests (``test_distributed.py``) start two or three JAX processes with
heartbeat timeouts of a few seconds. Beside another worker on a 2-core machine they were
starved long enough for JAX's coordination service to declare them dead (one of six
parallel runs in session 9). Marked ``exclusive``, such a test takes this lock for
writing; every other test takes it for reading, so an exclusive test runs while no other
test does, and waits for the tests already running to finish.

``flock`` alone does not give a waiting writer priority: the other worker would release
and retake its read lock between tests and could starve the writer. So a turnstile comes
first. A writer holds the turnstile from before it waits until it is done; a reader
passes through it (takes and releases it) before taking its read lock. POSIX only
(``fcntl``); elsewhere the tests run without the lock.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover (not POSIX)
    fcntl = None


@contextlib.contextmanager
def _flock(path: Path, mode: int):
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, mode)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases its lock


@contextlib.contextmanager
def hold(folder: Path, exclusive: bool):
    """Hold the lock in ``folder`` for the duration: alone if ``exclusive``, else shared."""
    if fcntl is None:
        yield
        return
    folder = Path(folder)
    turnstile, main = folder / "mpnc-xdist.turnstile", folder / "mpnc-xdist.lock"
    if exclusive:
        with _flock(turnstile, fcntl.LOCK_EX), _flock(main, fcntl.LOCK_EX):
            yield
    else:
        with _flock(turnstile, fcntl.LOCK_EX):
            pass
        with _flock(main, fcntl.LOCK_SH):
            yield
