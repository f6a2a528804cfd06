"""One job across processes (issue 15): the supervisor, the work split, identical Monte-Carlo rows, faults.

Multi-process runs are tiny (2 processes, a few short flights) and every wait has a
generous timeout: the machine may be a loaded 2-core one. No assertion times anything
beyond "fails within the timeout".
"""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from types import SimpleNamespace

import pytest

from mpnc_jax import distributed

# The tests that start processes (two-process jobs with heartbeat timeouts of a few seconds)
# run while no other test does under pytest-xdist (conftest.py, xdist_lock.py).
alone = pytest.mark.exclusive

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), "MPNC_CACHE_DIR": "off"}


def test_share_and_strip_options():
    assert distributed.share(list(range(7)), 0, 2) == [0, 2, 4, 6]
    assert distributed.share(list(range(7)), 1, 2) == [1, 3, 5]
    assert sorted(sum((distributed.share(list(range(10)), i, 3) for i in range(3)), [])) == list(range(10))
    argv = ["montecarlo", "--n", "4", "--local-processes", "2", "--process-timeout=9", "--out", "x"]
    assert distributed.strip_options(argv, ["--local-processes", "--process-timeout"]) == \
        ["montecarlo", "--n", "4", "--out", "x"]


@pytest.mark.parametrize("kw, msg", [
    (dict(local_processes=0), "--local-processes must be >= 1"),
    (dict(local_processes=2, process_id=0), "without --coordinator"),
    (dict(num_processes=2, process_id=2, coordinator="h:1"), "--process-id must lie in [0, 1]"),
    (dict(num_processes=2, process_id=0, coordinator="nohost"), "HOST:PORT"),
    (dict(num_processes=2), "give all of"),
    (dict(process_timeout=0.0), "--process-timeout must be positive"),
])
def test_settings_are_checked(kw, msg, monkeypatch):
    for var in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE"):
        monkeypatch.delenv(var, raising=False)
    a = SimpleNamespace(**{"coordinator": None, "num_processes": None, "process_id": None,
                           "local_processes": None, "process_timeout": 60.0, **kw})
    with pytest.raises(ValueError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        distributed.settings_from_args(a)


def test_launcher_detection(monkeypatch):
    for var in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE"):
        monkeypatch.delenv(var, raising=False)
    assert distributed.launcher_detected() is None
    assert not distributed.wants_distributed(distributed.Settings())
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert distributed.launcher_detected() == "SLURM_NTASKS"
    assert distributed.wants_distributed(distributed.Settings())   # jax.distributed.initialize() detects the rest


# --- the supervisor, with plain Python children (no JAX: fast) -------------------------------
CHILD = textwrap.dedent("""
    import os, signal, sys, time
    from mpnc_jax import distributed
    i = int(sys.argv[sys.argv.index("--process-id") + 1])
    distributed.start_heartbeat()
    mode = sys.argv[1]
    open(os.path.join(sys.argv[2], f"started{i}"), "w").close()
    if i == 1 and mode == "die":
        time.sleep(1.0); os.kill(os.getpid(), signal.SIGKILL)
    if i == 1 and mode == "hang":
        time.sleep(1.0); os.kill(os.getpid(), signal.SIGSTOP)
    if mode == "ok":
        sys.exit(0)
    time.sleep(120)
""")


def _launch(tmp_path, mode, timeout):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    code = ("import sys; from mpnc_jax import distributed; "
            f"sys.exit(distributed.launch_local(2, [{str(script)!r}, {mode!r}, {str(tmp_path)!r}], "
            f"label='job', process_timeout={timeout}, keeps='rows kept'))")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    return p, time.monotonic() - t0


@alone
def test_launcher_all_ok(tmp_path):
    p, _ = _launch(tmp_path, "ok", 30)
    assert p.returncode == 0, p.stderr


@alone
def test_launcher_names_a_killed_process_and_stops_the_others(tmp_path):
    p, wall = _launch(tmp_path, "die", 60)
    assert p.returncode == 1
    assert "job: error: process 1 of 2" in p.stderr and "SIGKILL" in p.stderr and "rows kept" in p.stderr
    assert wall < 60   # the survivor sleeps 120 s: it was stopped, not waited for


@alone
def test_launcher_names_a_hung_process(tmp_path):
    p, wall = _launch(tmp_path, "hang", 4)
    assert p.returncode == 1
    assert "process 1 of 2" in p.stderr and "hung: no heartbeat" in p.stderr, p.stderr
    assert wall < 60


# --- real jax.distributed jobs --------------------------------------------------------------
LEAVE = textwrap.dedent("""
    import argparse, time
    from mpnc_jax import distributed
    distributed._HEARTBEAT_EVERY = 0.0   # the threads are nearly always inside a client call
    p = argparse.ArgumentParser()
    distributed.add_options(p)
    distributed.initialize(distributed.settings_from_args(p.parse_args()), label="job")
    distributed.barrier("work done")
    if distributed.process_index() == 1:
        time.sleep(12.0)   # process 0 waits in JAX's shutdown meanwhile, longer than --process-timeout
""")


@alone
def test_a_finished_process_leaves_cleanly_and_is_not_taken_for_hung(tmp_path):
    """Exit with the heartbeat and watchdog threads busy in coordination-service calls.

    Before stop_client_calls, a thread inside a call at interpreter finalization aborted the
    process after its work was done (CI: "terminate called after throwing an instance of ''",
    SIGABRT on 3.11; SIGSEGV on 3.13): 6 of 6 runs of this job on 3.11, 4 of 4 on 3.13.
    Process 0 then waits 12 s in JAX's shutdown for process 1, longer than the 8 s process
    timeout: its heartbeat file must keep moving, or the supervisor would call it hung. (The
    timeout also covers start-up, until the first beat: importing JAX took over 2 s here.)
    """
    script = tmp_path / "leave.py"
    script.write_text(LEAVE)
    code = ("import sys; from mpnc_jax import distributed; "
            f"sys.exit(distributed.launch_local(2, [{str(script)!r}], label='job', process_timeout=8))")
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "terminate called" not in p.stderr and "error" not in p.stderr, p.stderr[-3000:]


N, CHUNK, STEPS = 4, 2, 20


@alone
def test_montecarlo_on_two_processes_equals_one(tmp_path):
    """Same per-flight costs and crash codes, bit for bit, as the 1-process run with the same chunk."""
    import mpnc_jax
    from mpnc_jax import registry
    from mpnc_jax.montecarlo import run_montecarlo
    from mpnc_jax.scenario import make_controller

    out = tmp_path / "mc"
    cmd = [sys.executable, "-m", "mpnc_jax.cli", "montecarlo", "--controller", "lq", "--n", str(N), "--chunk",
           str(CHUNK), "--steps", str(STEPS), "--wind", "moderate", "--uncertainty", "1", "--out", str(out),
           "--local-processes", "2", "--process-timeout", "120", "--quiet"]
    p = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads((out / "montecarlo.json").read_text())
    assert got["meta"]["processes"] == 2
    mpnc_jax.enable_x64()
    system = registry.get("helicopter")
    sc = system.build()
    res = run_montecarlo(sc, make_controller("lq", sc), N, system.perturbation(sc, "moderate", 1.0), 0, CHUNK,
                         n_steps=STEPS)
    assert [r["flight"] for r in got["rows"]] == list(range(N))
    for a, b in zip(res.rows, got["rows"]):
        assert a["cost"] == b["cost"] and a["crash_code"] == b["crash_code"]
        assert a["pert_mass"] == b["pert_mass"]
    assert len({r["cost"] for r in got["rows"]}) == N   # the flights differ: the split is not trivial
    # every chunk was flown exactly once, by one of the two processes, each of which compiled
    # its chunk program first (a process still compiling at the end is reported as None)
    chunks = got["chunk_seconds"]["moderate"]
    assert sorted(t["chunk"] for t in chunks) == list(range(-(-N // CHUNK)))
    assert {t["process"] for t in chunks} <= {0, 1} and all(t["seconds"] > 0 for t in chunks)
    comp = got["compile_seconds"]["moderate"]
    assert [c["process"] for c in comp] == [0, 1] and comp[0]["seconds"] > 0


# four items, three MPNC programs (each compiles twice: its timed flight and its seeds program), one
# epoch over six samples: the job is about its processes, not its flights
GRID = ["-m", "benchmarks", "grid", "--quick", "--system", "cartpole", "--phi", "on", "--hidden", "16,8,4",
        "--epochs", "1", "--steps", "6"]


@alone
def test_grid_killed_process_fails_the_job_by_name_and_its_rows_are_not_redone(tmp_path):
    """Items 0..3: sdre, mpnc (phi on; hidden 16, 8, 4); process 1 flies items 1 and 3 (hidden 16 and 4).
    It is killed once its first row is in the store; process 0 fails naming it; a rerun resumes that row."""
    from mpnc_jax.distributed import free_port

    out = tmp_path / "grid"
    store = out / "grid.jsonl"
    port = free_port()
    procs = [subprocess.Popen([sys.executable, *GRID, "--out", str(out), "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i), "--process-timeout", "8"],
                              env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              start_new_session=True) for i in range(2)]
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and procs[1].poll() is None:
            rows = [json.loads(x) for x in store.read_text().splitlines()] if store.exists() else []
            if any(r.get("cost_to_go") is True and r.get("hidden") == 16 for r in rows):
                break
            time.sleep(0.2)
        assert procs[1].poll() is None, procs[1].communicate()[1][-3000:]
        os.killpg(procs[1].pid, signal.SIGKILL)
        _, err0 = procs[0].communicate(timeout=200)
        assert procs[0].returncode != 0
        assert "process 1 of 2" in err0 and "no heartbeat" in err0, err0[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    before = {json.loads(x)["key"] for x in store.read_text().splitlines()}
    assert any("hidden=16" in k and "cost_to_go=True" in k for k in before)
    p = subprocess.run([sys.executable, *GRID, "--out", str(out)], env=ENV, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    report = json.loads((out / "grid.json").read_text())
    resumed = {r["key"] for r in report["rows"] if r.get("resumed")}
    assert before <= resumed and len(report["rows"]) == 4
    assert resumed == before   # what was missing was flown, nothing else
    assert all(r["status"] == "ok" for r in report["rows"])
