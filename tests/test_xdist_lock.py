"""The lock that keeps ``exclusive`` tests alone under pytest-xdist (``xdist_lock.py``).

``flock`` locks belong to open file descriptions, so threads that each open the files
contend like separate worker processes do. The orders below are forced, not timed: the
test waits until the writer holds the turnstile before it starts the late reader.
"""
import os
import threading

import pytest
from xdist_lock import hold

fcntl = pytest.importorskip("fcntl", reason="the lock is POSIX-only (fcntl); elsewhere tests run without it")


def _turnstile_taken(folder) -> bool:
    fd = os.open(folder / "mpnc-xdist.turnstile", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def test_an_exclusive_test_waits_for_running_tests_and_holds_back_new_ones(tmp_path):
    log, lock = [], threading.Lock()

    def note(s):
        with lock:
            log.append(s)

    a_in, a_release = threading.Event(), threading.Event()

    def first_reader():
        with hold(tmp_path, exclusive=False):
            note("A in")
            a_in.set()
            assert a_release.wait(60)
            note("A out")

    def writer():
        with hold(tmp_path, exclusive=True):
            note("W in")
            note("W out")

    def late_reader():
        with hold(tmp_path, exclusive=False):
            note("C in")
            note("C out")

    threads = [threading.Thread(target=first_reader)]
    threads[0].start()
    assert a_in.wait(60)
    threads.append(threading.Thread(target=writer))
    threads[1].start()
    for _ in range(6000):                     # until the writer holds the turnstile (<= 60 s)
        if _turnstile_taken(tmp_path):
            break
        threading.Event().wait(0.01)
    else:
        raise AssertionError("the writer never took the turnstile")
    threads.append(threading.Thread(target=late_reader))
    threads[2].start()
    threading.Event().wait(0.2)
    assert log == ["A in"]                    # the writer waits for A; the late reader waits for the writer
    a_release.set()
    for t in threads:
        t.join(60)
        assert not t.is_alive()
    assert log == ["A in", "A out", "W in", "W out", "C in", "C out"]


def test_readers_share(tmp_path):
    with hold(tmp_path, exclusive=False):
        done = threading.Event()

        def second():
            with hold(tmp_path, exclusive=False):
                done.set()

        t = threading.Thread(target=second)
        t.start()
        t.join(60)
        assert done.is_set()                  # entered while the first reader still holds its lock
