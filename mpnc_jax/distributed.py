"""One job across processes and hosts: ``jax.distributed`` set-up, a local launcher, work shares.

The multi-controller model (JAX's): every process runs the same program, knows its
``jax.process_index()`` of ``jax.process_count()``, and computes only its share on its
own ``jax.local_devices()``.

* :func:`initialize` starts JAX's runtime: ``jax.distributed.initialize`` with an explicit
  coordinator / process count / process id, or none of them where a cluster launcher is
  detected (Slurm, Open MPI, MPICH/PMI: JAX's own cluster detection fills them in). CPU
  collectives are switched to gloo (``jax_cpu_collectives_implementation``) before the
  backend starts, so that ``multihost_utils.process_allgather`` works between CPU
  processes. JAX's heartbeat timeout is ``process_timeout``: a process that dies or stops
  answering makes the others fail within about that time instead of waiting forever.
* :func:`launch_local` is ``--local-processes N``: the calling process becomes a supervisor
  that starts N copies of the same command on this machine (process ids 0..N-1, a
  coordinator on a free local port), watches their exit status and their heartbeat files,
  and on the first failure (a non-zero exit, a signal, or no heartbeat for
  ``process_timeout`` seconds: a hung or stopped process) stops the others and names the
  process in a one-line error.
* :func:`share` is the work split: item ``i`` belongs to process ``i % count``.

How results meet (see README, "Beyond one machine"):

* Monte Carlo (:func:`mpnc_jax.montecarlo.run_montecarlo` when ``jax.process_count() > 1``):
  each process claims the next unflown chunk of ``chunk`` flights whenever it is free
  (:func:`claim`, the coordination service's atomic counter: a process still compiling
  takes fewer), publishes each finished chunk's outputs in the coordination service's
  key-value store (:func:`publish`) and collects the others' (:func:`fetch`); only
  process 0 writes files. Flight ``i`` keeps its key ``fold_in(PRNGKey(seed), i)`` and
  chunk ``c`` always holds the same flights with the same compiled shape, whoever flies
  it, so the rows equal the 1-process run's with the same ``chunk`` exactly.
* Benchmark grids (``python -m benchmarks grid``): configurations are dealt round-robin;
  each process compiles and flies only its own and appends each finished row to the one
  row store ``OUT/grid.jsonl`` (a shared-filesystem handoff: appends are serialized with
  ``flock``); after a barrier process 0 reads the store and writes the report.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Sequence

#: Environment variable naming the heartbeat file a supervised process touches.
HEARTBEAT_ENV = "MPNC_HEARTBEAT_FILE"
#: Seconds a process may go without a heartbeat (or JAX's coordination heartbeat) before it counts as lost.
DEFAULT_TIMEOUT = 120.0
_HEARTBEAT_EVERY = 1.0

#: Environment variables by which cluster launchers announce a multi-process job.
_LAUNCHER_SIZE_VARS = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE")


class ProcessFailure(RuntimeError):
    """A process of the job died, hung or failed; the message names it."""


@dataclass(frozen=True)
class Settings:
    """Distributed options as parsed from a command line (all None / 0: one process)."""

    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    local_processes: int | None = None
    process_timeout: float = DEFAULT_TIMEOUT


def add_options(p) -> None:
    """The distributed options on an argparse parser (a group ``distributed``)."""
    g = p.add_argument_group("distributed (one job across processes / hosts; jax.distributed)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordination service (every process gives the same)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="processes in the job")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's id, 0..N-1")
    g.add_argument("--local-processes", type=int, default=None, metavar="N",
                   help="start N processes on this machine (this one supervises them)")
    g.add_argument("--process-timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"a process silent (dead or hung) for S seconds fails the job (default {DEFAULT_TIMEOUT:g})")


def settings_from_args(a) -> Settings:
    """:class:`Settings` from parsed options; ``ValueError`` (one line, names the option) when inconsistent."""
    s = Settings(getattr(a, "coordinator", None), getattr(a, "num_processes", None),
                 getattr(a, "process_id", None), getattr(a, "local_processes", None),
                 float(getattr(a, "process_timeout", DEFAULT_TIMEOUT)))
    explicit = [v is not None for v in (s.coordinator, s.num_processes, s.process_id)]
    if not (s.process_timeout > 0):
        raise ValueError(f"--process-timeout must be positive, got {s.process_timeout:g}")
    if s.local_processes is not None:
        if s.local_processes < 1:
            raise ValueError(f"--local-processes must be >= 1, got {s.local_processes}")
        if any(explicit):
            raise ValueError("--local-processes starts its own processes: give it without "
                             "--coordinator / --num-processes / --process-id")
        return s
    if s.num_processes is not None and s.num_processes < 1:
        raise ValueError(f"--num-processes must be >= 1, got {s.num_processes}")
    if s.process_id is not None and (s.process_id < 0 or (s.num_processes is not None
                                                          and s.process_id >= s.num_processes)):
        raise ValueError(f"--process-id must lie in [0, {(s.num_processes or 1) - 1}], got {s.process_id}")
    if s.coordinator is not None and (":" not in s.coordinator or not s.coordinator.rsplit(":", 1)[1].isdigit()):
        raise ValueError(f"--coordinator must be HOST:PORT, got {s.coordinator!r}")
    if any(explicit) and not all(explicit) and launcher_detected() is None:
        raise ValueError("give all of --coordinator, --num-processes and --process-id "
                         "(or none, under a cluster launcher such as Slurm)")
    return s


def launcher_detected() -> str | None:
    """The name of the environment variable by which a launcher announces > 1 processes, if any."""
    for var in _LAUNCHER_SIZE_VARS:
        try:
            if int(os.environ.get(var, "1")) > 1:
                return var
        except ValueError:
            pass
    return None


def wants_distributed(s: Settings) -> bool:
    """True when this process is one of a multi-process job (explicit options or a detected launcher)."""
    if s.local_processes is not None:
        return False
    if s.num_processes is not None:
        return s.num_processes > 1
    return s.coordinator is not None or launcher_detected() is not None


def initialize(s: Settings, label: str = "mpnc", code: int = 1) -> bool:
    """Join the job (``jax.distributed.initialize``) when ``s`` asks for one; True if it did.

    Call before any JAX computation (the CPU backend must start with gloo collectives).
    A watchdog thread then checks every other process's heartbeat while this one
    computes: one that has not beaten for ``s.process_timeout`` seconds (and did not
    finish normally) makes this process leave at once with a one-line error naming it
    (``label: error: process i: process j of n sent no heartbeat ...``, exit ``code``),
    well before JAX's own coordination heartbeat (``2 * process_timeout + 10`` s) would
    abort it with a C++ stack trace.
    """
    if not wants_distributed(s):
        start_heartbeat()
        return False
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    t = max(1, int(round(s.process_timeout)))
    kw = {}
    if s.coordinator is not None:
        kw["coordinator_address"] = s.coordinator
    if s.num_processes is not None:
        kw["num_processes"] = s.num_processes
    if s.process_id is not None:
        kw["process_id"] = s.process_id
    # JAX's own heartbeat is the backstop (it aborts every process of the job); ours, in
    # fetch(), fires first and names the lost process
    jax.distributed.initialize(**kw, initialization_timeout=max(t, 60), heartbeat_timeout_seconds=2 * t + 10,
                               shutdown_timeout_seconds=2 * t + 10)
    global _TIMEOUT
    _TIMEOUT = float(s.process_timeout)
    start_heartbeat(kv=True)
    _start_watchdog(label, code)
    return True


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def share(items: Sequence, index: int | None = None, count: int | None = None) -> list:
    """This process's items of ``items``: those at positions ``i`` with ``i % count == index``."""
    index = process_index() if index is None else index
    count = process_count() if count is None else count
    return [x for i, x in enumerate(items) if i % count == index]


def fail(label: str, err: BaseException, code: int = 1):
    """Report a lost process (one line on stderr) and leave at once.

    ``os._exit``: JAX's exit-time shutdown would wait for the lost process, then abort.
    """
    print(f"{label}: error: process {process_index()}: {err}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(code)


# --- exchange through the coordination service's key-value store ---------------------------
_TIMEOUT = DEFAULT_TIMEOUT
_POLL_MS = 2000


def _client():
    """The coordination-service client ``jax.distributed.initialize`` made.

    JAX has no public handle on it (its own ``jax.experimental.multihost_utils`` reads
    the same private ``jax._src.distributed.global_state.client``); this is the one place
    mpnc_jax touches it, and a JAX without it gets a clear error instead of an
    AttributeError deep in a job.
    """
    try:
        from jax._src import distributed as _d

        c = _d.global_state.client
    except (ImportError, AttributeError) as err:
        import jax

        raise RuntimeError(f"this JAX ({jax.__version__}) does not expose the coordination-service client "
                           f"mpnc_jax's multi-process exchange uses ({err}); run with one process") from None
    if c is None:
        raise RuntimeError("jax.distributed is not initialized")
    return c


def publish(key: str, obj) -> None:
    """Make ``obj`` (picklable; numpy arrays) available to every process under ``key`` (set once)."""
    import pickle

    _client().key_value_set_bytes(f"mpnc_jax/{key}", pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _alive_count(c, p: int) -> int | None:
    try:
        return int(c.key_value_try_get(f"mpnc_jax/alive/{p}"))
    except Exception:  # noqa: BLE001 - not set yet
        return None


def claim(counter: str) -> int:
    """The next value of the job-wide counter ``counter``: 0, 1, 2, ... over all processes
    together, each value handed to exactly one caller (the coordination service's atomic
    increment). Work items claimed this way go to whichever process is free first."""
    return int(_client().key_value_increment(f"mpnc_jax/{counter}", 1)) - 1


def try_fetch(key: str, default=None):
    """What some process published under ``key``, or ``default`` when nothing is there yet."""
    import pickle

    try:
        return pickle.loads(_client().key_value_try_get_bytes(f"mpnc_jax/{key}"))
    except Exception:  # noqa: BLE001 - NOT_FOUND
        return default


def fetch(key: str, owner: int | None, timeout: float | None = None):
    """The object process ``owner`` published under ``key``; waits as long as ``owner`` is alive.

    ``owner`` counts as lost (:class:`ProcessFailure`, naming it) when its heartbeat
    counter has not moved for ``timeout`` seconds (default: the job's process timeout).
    ``owner`` None (not known to this process): waits as long as every process is alive,
    which the job's watchdog checks (:func:`initialize`).
    """
    import pickle

    c = _client()
    timeout = _TIMEOUT if timeout is None else float(timeout)
    what = key if owner is None else f"process {owner} ({key})"
    last, since = (None if owner is None else _alive_count(c, owner)), time.monotonic()
    while True:
        try:
            return pickle.loads(c.blocking_key_value_get_bytes(f"mpnc_jax/{key}", _POLL_MS))
        except Exception as err:  # noqa: BLE001 - DEADLINE_EXCEEDED: not there yet
            if "DEADLINE_EXCEEDED" not in str(err) and "timed out" not in str(err).lower():
                raise ProcessFailure(f"waiting for {what}: {str(err).splitlines()[0]}") from err
        if owner is None:
            continue
        now_count = _alive_count(c, owner)
        if now_count != last:
            last, since = now_count, time.monotonic()
        elif time.monotonic() - since > timeout:
            raise ProcessFailure(f"process {owner} of {process_count()} sent no heartbeat for "
                                 f"{time.monotonic() - since:.0f} s (dead or hung; --process-timeout {timeout:g}) "
                                 f"while process {process_index()} waited for its {key}")


def barrier(name: str) -> None:
    """Every process reaches ``name`` (no-op with one process); a lost process fails it by name."""
    if process_count() == 1:
        return
    me = process_index()
    publish(f"barrier/{name}/{me}", True)
    for q in range(process_count()):
        if q != me:
            fetch(f"barrier/{name}/{q}", q)


# --- heartbeat (child side) ----------------------------------------------------------------
_HB_STARTED = False
#: Set at exit (:func:`stop_client_calls`): the heartbeat and watchdog threads make no more
#: coordination-service calls. Each call is made holding ``_CALLS``.
_STOP = threading.Event()
_CALLS = threading.Lock()


def _call(fn, *args):
    """``fn(*args)`` (coordination-service calls) unless the process is leaving; None then."""
    with _CALLS:
        return None if _STOP.is_set() else fn(*args)


def start_heartbeat(kv: bool = False) -> None:
    """A daemon thread that beats every second: touches ``$MPNC_HEARTBEAT_FILE`` (when a
    supervisor set it) and, in a ``jax.distributed`` job (``kv``), increments this
    process's counter ``mpnc_jax/alive/<id>`` in the coordination service (:func:`fetch`
    watches it). A stopped or hung process stops beating. The file keeps being touched
    until the process ends (a finished process may wait in JAX's shutdown for slower ones);
    the counter stops at exit (:func:`stop_client_calls`)."""
    global _HB_STARTED
    path = os.environ.get(HEARTBEAT_ENV)
    if (not path and not kv) or _HB_STARTED:
        return
    _HB_STARTED = True
    client, key = (_client(), f"mpnc_jax/alive/{process_index()}") if kv else (None, None)

    def beat():
        while True:
            if path:
                try:
                    with open(path, "a"):
                        os.utime(path, None)
                except OSError:
                    pass
            if client is not None:
                try:
                    _call(client.key_value_increment, key, 1)
                except Exception:  # noqa: BLE001 - the service is gone: the job is ending
                    pass
            time.sleep(_HEARTBEAT_EVERY)

    threading.Thread(target=beat, name="mpnc-heartbeat", daemon=True).start()


def _start_watchdog(label: str, code: int) -> None:
    """Watch the other processes' heartbeat counters from a daemon thread (see :func:`initialize`).

    A process that returns normally marks itself done (``mpnc_jax/done/<id>``, at exit) so
    that the others do not take its silence afterwards for a death.
    """
    import atexit

    c, me, n = _client(), process_index(), process_count()
    atexit.register(_leave, c, me)   # runs before JAX's own shutdown (registered earlier)
    timeout = _TIMEOUT

    def check(seen):
        for q in list(seen):
            if _is_done(c, q):
                del seen[q]
                continue
            count, since = seen[q]
            now_count, now = _alive_count(c, q), time.monotonic()
            if now_count != count:
                seen[q] = (now_count, now)
            elif now - since > timeout and not _is_done(c, q):
                fail(label, ProcessFailure(
                    f"process {q} of {n} sent no heartbeat for {now - since:.0f} s (dead or hung; "
                    f"--process-timeout {timeout:g}) while process {me} was still working"), code)

    def watch():
        seen = _call(lambda: {q: (_alive_count(c, q), time.monotonic()) for q in range(n) if q != me})
        while seen and not _STOP.is_set():
            time.sleep(_HEARTBEAT_EVERY)
            _call(check, seen)

    threading.Thread(target=watch, name="mpnc-watchdog", daemon=True).start()


def stop_client_calls(timeout: float = 10.0) -> None:
    """Make the heartbeat and watchdog threads stop calling the coordination service, and
    wait (up to ``timeout`` s) until the call in flight, if any, has returned.

    Called at exit, before JAX's shutdown. A daemon thread still inside a client call when
    the interpreter finalizes is ended by ``pthread_exit`` as it comes back to Python; that
    unwind through the client's C++ frames aborts the process ("terminate called after
    throwing an instance of ''", SIGABRT) after all its work is done.
    """
    _STOP.set()
    if _CALLS.acquire(timeout=timeout):
        _CALLS.release()


def _leave(c, me: int) -> None:
    stop_client_calls()
    _mark_done(c, me)


def _mark_done(c, me: int) -> None:
    try:
        c.key_value_set(f"mpnc_jax/done/{me}", "1")
    except Exception:  # noqa: BLE001 - the service is gone
        pass


def _is_done(c, q: int) -> bool:
    try:
        return c.key_value_try_get(f"mpnc_jax/done/{q}") == "1"
    except Exception:  # noqa: BLE001 - not set
        return False


# --- local launcher (supervisor side) ------------------------------------------------------
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def strip_options(argv: Sequence[str], names: Sequence[str]) -> list[str]:
    """``argv`` without the options ``names`` (``--x V`` and ``--x=V`` forms)."""
    out, skip = [], False
    for tok in argv:
        if skip:
            skip = False
            continue
        name = tok.split("=", 1)[0]
        if name in names:
            skip = "=" not in tok
            continue
        out.append(tok)
    return out


def _describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with status {rc}"


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGCONT)   # a stopped process cannot act on SIGTERM
                os.killpg(p.pid, signal.SIGTERM)
            except OSError:
                pass
    deadline = time.monotonic() + 5.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except OSError:
                pass
            p.wait()


def launch_local(n: int, child_args: Sequence[str], *, label: str, process_timeout: float = DEFAULT_TIMEOUT,
                 keeps: str | None = None, env: dict | None = None, poll: float = 0.25) -> int:
    """Run ``python <child_args> --coordinator ... --process-id i`` for i < n here; supervise them.

    Returns the job's exit status: 0 when every process exited 0; otherwise the first
    failure is reported on stderr (``label: error: process I of N (pid P) ...``), the
    other processes are stopped (SIGTERM, then SIGKILL) and 1 (or the failing process's
    own non-zero status) is returned. ``keeps`` is said in the message (where finished
    results are). The supervisor never waits longer than ``process_timeout`` on a
    process that stopped beating.
    """
    import tempfile

    port = free_port()
    hb_dir = tempfile.mkdtemp(prefix="mpnc-hb-")
    procs, beats = [], []
    t_start = time.monotonic()
    try:
        for i in range(n):
            hb = os.path.join(hb_dir, f"p{i}")
            beats.append(hb)
            e = {**os.environ, **(env or {}), HEARTBEAT_ENV: hb}
            cmd = [sys.executable, *child_args, "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                   "--process-id", str(i), "--process-timeout", f"{process_timeout:g}"]
            procs.append(subprocess.Popen(cmd, env=e, start_new_session=True))
        while True:
            time.sleep(poll)
            codes = [p.poll() for p in procs]
            failed = [(i, c) for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:   # a process the job's runtime aborted (SIGABRT) is a consequence: name another first
                i, c = min(failed, key=lambda f: f[1] == -signal.SIGABRT)
                why = _describe_exit(c)
                return _fail(label, i, n, procs, why, keeps, c if c > 0 else 1)
            if all(c == 0 for c in codes):
                return 0
            now = time.time()
            for i, (p, hb) in enumerate(zip(procs, beats)):
                if codes[i] is not None:
                    continue
                try:
                    last = os.stat(hb).st_mtime
                    silent = now - last
                except OSError:   # not started beating yet: count from the launch
                    silent = time.monotonic() - t_start
                if silent > process_timeout:
                    return _fail(label, i, n, procs, f"hung: no heartbeat for {silent:.0f} s "
                                 f"(--process-timeout {process_timeout:g})", keeps, 1)
    except KeyboardInterrupt:
        print(f"{label}: interrupted; stopping {n} processes", file=sys.stderr)
        return 130
    finally:
        _stop(procs)
        for hb in beats:
            try:
                os.remove(hb)
            except OSError:
                pass
        try:
            os.rmdir(hb_dir)
        except OSError:
            pass


def _fail(label, i, n, procs, why, keeps, code) -> int:
    others = [p for j, p in enumerate(procs) if j != i and p.poll() is None]
    _stop(others)
    msg = f"{label}: error: process {i} of {n} (pid {procs[i].pid}) {why}; stopped the other processes"
    if keeps:
        msg += f"; {keeps}"
    print(msg, file=sys.stderr, flush=True)
    return code
