"""The flight / mpnc / levels / grid / peers / montecarlo benchmarks at tiny sizes, in-process, so they cannot rot.

One process, so the scenario (trim) and the compiled MPNC programs are shared:
``mpnc``, ``levels`` and ``grid`` use the same tiny configuration (level 3, 4
hidden units, horizon 2 / update 2, 1 epoch, 4 samples), compiled once (equal
controllers are equal values: ``mpnc_jax.compile.aot`` hands back the same
executables). Checks structure and bookkeeping (rows, resume, crash/error
recording, flop counter against XLA on a loop-free program, loop trip counts),
never speed; and that ``--system`` runs them on a second registered plant
(the cart-pole), helicopter-only rows skipped, not crashed.
"""
import json

import jax
import jax.numpy as jnp
import pytest

from benchmarks import _common

TINY = ["--levels", "3", "--steps", "4", "--hidden", "4", "--horizon", "2", "--update", "2", "--epochs", "1"]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    return tmp_path_factory.mktemp("bench")


def test_jaxpr_flops_counts_loops_and_matches_xla_on_loop_free():
    A = jnp.ones((3, 4))
    B = jnp.ones((4, 5))

    def f(a, b):
        return jnp.sin(a @ b) + 1.0

    one = _common.jaxpr_flops(jax.make_jaxpr(f)(A, B))
    # dot 2*3*4*5 = 120, add 15; sin is a transcendental
    assert one["flops"] == 135.0 and one["transcendentals"] == 15.0
    xla = _common.xla_cost(jax.jit(f).lower(A, B).compile())
    assert xla["flops"] == pytest.approx(one["flops"], rel=0.2)

    def looped(a, b):
        return jax.lax.scan(lambda c, _: (c, f(a, b)), 0.0, None, length=7)[1]

    seven = _common.jaxpr_flops(jax.make_jaxpr(looped)(A, B))
    assert seven["flops"] == 7 * one["flops"]

    def wl(x):
        return jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] * 2.0), (0, x))[1]

    w = _common.jaxpr_flops(jax.make_jaxpr(wl)(A), while_trips=3.0)
    assert w["while_executions"] == 1.0
    assert w["flops"] == 3.0 * (1 + 12 + 1)   # body: counter add + 12 muls; cond: one compare


def test_rowstore_records_errors_nonfinite_and_resumes(tmp_path):
    s = _common.RowStore(tmp_path, "t")
    r1 = s.run("a", {"x": 1}, lambda: {"v": 1.0})
    r2 = s.run("b", {"x": 2}, lambda: 1 / 0)
    r3 = s.run("c", {"x": 3}, lambda: {"v": float("nan")})
    assert (r1["status"], r2["status"], r3["status"]) == ("ok", "error", "non-finite")
    assert "ZeroDivisionError" in r2["error"] and r3["nonfinite"] == ["v"]
    assert r1["machine"]["cpu"] and r1["machine"]["jax"]
    lines = (tmp_path / "t.jsonl").read_text().splitlines()
    assert len(lines) == 3
    s2 = _common.RowStore(tmp_path, "t")
    again = s2.run("a", {"x": 1}, lambda: pytest.fail("finished row must not run again"))
    assert again["resumed"] and again["v"] == 1.0
    s3 = _common.RowStore(tmp_path, "u", reuse=("t",))
    reused = s3.run("a", {"x": 1}, lambda: pytest.fail("row of t must be reused"))
    assert reused["reused_from"] == "t"


@pytest.mark.slow
def test_mpnc_quick_and_resume(out):
    from benchmarks import mpnc

    rep = mpnc.run(quick=True, out=out, argv=TINY)
    (row,) = rep["rows"]
    assert row["status"] == "ok", row
    assert row["n_updates"] == 2 and row["update_p95_s"] >= row["update_median_s"] > 0
    assert row["machine"]["jax"] == jax.__version__ and row["hidden"] == 4
    rep2 = mpnc.run(quick=True, out=out, argv=TINY)
    assert rep2["rows"][0]["resumed"]


@pytest.mark.slow
def test_levels_quick(out):
    from benchmarks import levels

    rep = levels.run(quick=True, out=out, argv=TINY)
    (row,) = rep["rows"]
    assert row["status"] == "ok", row
    for k in ("level", "cost", "gflops", "seconds"):
        assert k in row
    # --quick flies 2 network seeds per level (issue 13); seed 0 is the timed flight
    assert row["n_seeds"] == 2 and len(row["costs"]) == 2 and row["seed0_rel_diff"] < 1e-12
    # loop-aware count exceeds XLA's loops-once count (epochs x horizon loops)
    assert row["gflops"] > row["xla_gflops_loops_once"] > 0
    chk = rep["flops_check"]
    # one step = 8 derivative evaluations plus the RK4 combinations and the tail-inflow
    # update (a few % more), so the hand estimate is a lower bound within 10%
    assert 0.9 * chk["ours_step_flops"] < chk["hand_step_flops"] <= chk["ours_step_flops"]
    # same operations as XLA's unoptimized-HLO count (measured ratio 1.02; 10% for
    # differences in how a few ops, e.g. integer_pow, are counted)
    assert chk["ours_over_xla_unoptimized_deriv"] == pytest.approx(1.0, rel=0.1)
    assert (out / "levels.png").exists()
    saved = [json.loads(x) for x in (out / "levels.jsonl").read_text().splitlines()]
    assert saved[0]["level"] == "3"


@pytest.mark.slow
def test_grid_quick(out):
    from benchmarks import grid

    rep = grid.run(quick=True, out=out, argv=["--hidden", "4", "--hu", "2/2", "--phi", "on", "--epochs", "1",
                                              "--steps", "4"])
    assert rep["rows"][0]["controller"] == "sdre" and rep["rows"][0]["status"] == "ok"
    assert len(rep["rows"]) == 2 and rep["rows"][1]["status"] == "ok"
    assert "MPNC with phi" in rep["notes"][1]
    m = rep["rows"][1]
    assert m["n_seeds"] == 2 and len(m["costs"]) == 2 and " +/- " in m["entry"] and "seeds=2" in m["key"]
    assert "n_seeds" not in rep["rows"][0]   # SDRE has no network: one flight


@pytest.mark.slow
def test_flight_quick_via_dispatcher(out, capsys):
    from benchmarks.__main__ import main

    assert main(["flight", "--quick", "--out", str(out), "--steps", "4", "--batch", "2", "--repeats", "1"]) == 0
    text = capsys.readouterr().out
    assert "| task |" in text
    rep = json.loads((out / "flight.json").read_text())
    tasks = [r["task"] for r in rep["rows"]]
    assert tasks[0].startswith("truth step") and "batch" in tasks[2]
    assert all(r["status"] in ("ok", "skipped") for r in rep["rows"])
    assert rep["rows"][2]["per_flight_s"] > 0 and (out / "flight.csv").exists()
    assert tasks[4].startswith("context: LQ flight") and "LQ batch" in tasks[5]
    assert any(n.startswith("SDRE minus LQ per sample") for n in rep["notes"])


def test_startup_quick_times_a_cold_and_a_warm_cli_process():
    from benchmarks import startup

    rep = startup.run(quick=True, argv=["--commands", "trim"])
    rows = {r["cache"]: r for r in rep["rows"]}
    assert set(rows) == {"cold", "warm"}
    assert all(r["command"] == "mpnc trim --json" and r["wall_s"] > 0 for r in rows.values())
    # phases are read from the CLI's timeline of a flight command
    ph = startup.phases(10.0, {"total_s": 9.0, "phases": [
        {"t_s": 0.1, "phase": "trimming"}, {"t_s": 2.0, "phase": "linearizing"},
        {"t_s": 3.0, "phase": "sdre: compiling"}, {"t_s": 6.5, "phase": "sdre: flown in 0.2 s"}]})
    assert ph == {"startup_s": 1.0, "trim_s": 1.9, "linearize_design_s": 1.0, "flights_s": 3.5, "finish_s": 2.5}
    # the costliest flight's compile started ahead of the trim does not open the flights' phase
    ahead = {"t_s": 0.05, "phase": "mpnc: compiling its flight programs meanwhile, on placeholder values"}
    assert startup.phases(10.0, {"total_s": 9.0, "phases": [ahead] + [
        {"t_s": 0.1, "phase": "trimming"}, {"t_s": 2.0, "phase": "linearizing"},
        {"t_s": 3.0, "phase": "sdre: compiling"}, {"t_s": 6.5, "phase": "sdre: flown in 0.2 s"}]})["flights_s"] == 3.5


# --------------------------------------------------------------------------- --system


OTHER = "cartpole"   # a registered system without a speed, a mass field or the helicopter's NMPC model


@pytest.fixture(scope="module")
def other_system():
    from mpnc_jax import registry

    if OTHER not in registry.names():
        pytest.skip(f"system {OTHER!r} not registered")
    return OTHER


def test_levels_and_grid_on_another_system(other_system, tmp_path):
    from benchmarks import grid, levels

    rep = levels.run(quick=True, out=tmp_path, argv=["--system", other_system, *TINY])
    (row,) = rep["rows"]
    assert row["status"] == "ok", row
    assert row["system"] == other_system and row["gflops"] > row["xla_gflops_loops_once"] > 0
    assert "paper_cost" not in row   # the paper flew the helicopter
    assert rep["flops_check"]["deriv_check"] == "skipped: helicopter only"
    rep = grid.run(quick=True, out=tmp_path, argv=["--system", other_system, "--hidden", "4", "--hu", "2/2",
                                                   "--phi", "on", "--epochs", "1", "--steps", "4"])
    assert [r["status"] for r in rep["rows"]] == ["ok", "ok"] and rep["rows"][0]["controller"] == "sdre"
    assert rep["rows"][1]["paper_cost"] == "n/a" and rep["rows"][0]["system"] == other_system
    assert "MPNC with phi" in rep["notes"][1]
    m = rep["rows"][1]   # the seed statistics (issue 13); SDRE has no network: one flight
    assert m["n_seeds"] == 2 and len(m["costs"]) == 2 and " +/- " in m["entry"] and "seeds=2" in m["key"]
    assert "n_seeds" not in rep["rows"][0]


def test_flight_on_another_system_via_dispatcher(other_system, tmp_path, capsys):
    from benchmarks.__main__ import main

    assert main(["flight", "--quick", "--out", str(tmp_path), "--system", other_system, "--steps", "4",
                 "--batch", "2", "--repeats", "1"]) == 0
    rep = json.loads((tmp_path / "flight.json").read_text())
    assert all(r["status"] in ("ok", "skipped") for r in rep["rows"]), rep["rows"]
    assert rep["rows"][2]["perturbed"].startswith("initial state") and rep["rows"][2]["system"] == other_system


def test_float32_flight_and_montecarlo_rows_fly_float32(other_system, tmp_path, capsys):
    """``--dtype float32``: the flights of the rows run in float32 (read off the records and the
    traced Monte-Carlo program), close to float64's, with float64 rows kept apart on resume."""
    from benchmarks import montecarlo
    from benchmarks.__main__ import main

    argv = ["--quick", "--out", str(tmp_path), "--system", other_system, "--steps", "4", "--batch", "2",
            "--repeats", "1"]
    assert main(["flight", *argv, "--dtype", "float32"]) == 0
    assert "flight (quick), float32:" in capsys.readouterr().out
    rep32 = json.loads((tmp_path / "flight.json").read_text())
    assert rep32["dtype"] == "float32"
    assert main(["flight", *argv]) == 0
    rep64 = json.loads((tmp_path / "flight.json").read_text())
    r32 = {r["task"]: r for r in rep32["rows"]}
    r64 = {r["task"]: r for r in rep64["rows"]}
    for task in ("SDRE flight jit(fly_scan)", "context: LQ flight jit(fly_scan) (no Riccati)"):
        assert r32[task]["flown_dtype"] == "float32" and r64[task]["flown_dtype"] == "float64", task
        assert r32[task]["dtype"] == "float32" and r64[task]["dtype"] == "float64"
        assert r32[task]["cost"] == pytest.approx(r64[task]["cost"], rel=1e-4), task   # float32: ~1e-7 per step
    assert r32["SDRE batch vmap(fly_scan) B=2 on 1 device(s)"]["flown_dtype"] == "float32"
    rep = montecarlo.run(quick=True, argv=["--system", other_system, "--batches", "2", "--steps", "6",
                                           "--controllers", "sdre", "--scaling-batch", "0"], dtype="float32")
    (row,) = rep["rows"]
    assert row["flown_dtype"] == "float32" and row["crash_rate"] == 0.0


def test_dtype_is_refused_by_benchmarks_without_it_before_any_work(capsys):
    import importlib
    import inspect

    from benchmarks.__main__ import REGISTRY, WITH_DTYPE, main

    has = {n for n, m in REGISTRY.items() if "dtype" in inspect.signature(importlib.import_module(m).run).parameters}
    assert has == set(WITH_DTYPE)
    with pytest.raises(SystemExit) as ex:
        main(["levels", "--quick", "--dtype", "float32"])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert "--dtype float32: levels runs in float64 only" in err and "riccati, flight, montecarlo" in err
    with pytest.raises(SystemExit) as ex:
        main(["flight", "--dtype", "float16"])
    assert ex.value.code == 2 and "invalid choice" in capsys.readouterr().err


@pytest.mark.slow
def test_peers_quick_on_another_system(other_system):
    from benchmarks import peers

    rep = peers.run(quick=True, argv=["--system", other_system, "--steps", "6", "--epochs", "1",
                                      "--only", "sdre-jax,sdre-control,nmpc,mpnc,shooting"])
    by = {r["row"]: r for r in rep["rows"]}
    assert by["nmpc"]["status"] == "skipped" and "helicopter only" in by["nmpc"]["skipped"]
    for name in ("sdre-jax", "mpnc", "shooting"):
        assert by[name]["status"] == "ok", by[name]
        assert by[name]["scored_steps"] == 6
    if by["sdre-control"]["status"] != "skipped":   # python-control installed
        assert by["sdre-control"]["status"] == "ok" and by["sdre-control"]["match_ok"], by["sdre-control"]


def test_montecarlo_quick_on_another_system(other_system):
    from benchmarks import montecarlo

    rep = montecarlo.run(quick=True, argv=["--system", other_system, "--batches", "2", "--steps", "6",
                                           "--controllers", "sdre", "--scaling-batch", "0"])
    (row,) = rep["rows"]
    assert row["batch"] == 2 and row["flights_per_s"] > 0 and row["crash_rate"] == 0.0


def test_distributed_summary_of_chunk_and_compile_seconds():
    from benchmarks.distributed import _steady

    chunks = [{"chunk": 0, "process": 0, "seconds": 1.0}, {"chunk": 1, "process": 0, "seconds": 1.0},
              {"chunk": 2, "process": 1, "seconds": 2.0}]
    got = _steady(chunks, [{"process": 0, "seconds": 2.5}, {"process": 1, "seconds": None}], chunk=4)
    # process 0: 8 flights in 2 s, process 1: 4 in 2 s -> 6 flights/s while flying
    assert got == {"compile_s": "2.50/-", "chunks_flown": "2/1", "chunk_s": "1.00/2.00", "steady_flights_per_s": 6.0}
    # a process that flew nothing is shown, and adds nothing to the rate
    got = _steady(chunks[:2], [{"process": 0, "seconds": 2.5}, {"process": 1, "seconds": None}], chunk=4)
    assert got["chunks_flown"] == "2/0" and got["chunk_s"] == "1.00/-" and got["steady_flights_per_s"] == 4.0


def test_dispatcher_without_the_dependencies_says_so_in_one_line(monkeypatch, capsys):
    import importlib

    import benchmarks.__main__ as dispatcher

    real = importlib.import_module

    def no_jax(name, *args):
        if name == "jax":
            raise ModuleNotFoundError("No module named 'jax'")
        return real(name, *args)

    monkeypatch.setattr(dispatcher.importlib, "import_module", no_jax)
    assert dispatcher.main(["riccati", "--help"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "No module named 'jax'" in err and "pip install -e" in err


def test_profile_dare_help_prints_its_options_without_profiling():
    import subprocess
    import sys
    from pathlib import Path

    r = subprocess.run([sys.executable, "-m", "benchmarks.profile_dare", "--help"], capture_output=True, text=True,
                       timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0 and "--single" in r.stdout and "--batch" in r.stdout
    assert "us per system" not in r.stdout
