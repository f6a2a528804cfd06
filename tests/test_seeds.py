"""Multi-seed MPNC flights (benchmarks.seeds) and the seed rows of ``levels`` and ``grid`` (issue 13).

One tiny cartpole configuration throughout (level 3, 4 neurons, horizon 2 / update 2,
1 epoch, 6 samples, 3 seeds), so the vmapped program compiles once for the module.
"""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import mpnc_jax

mpnc_jax.enable_x64()

SYSTEM = "cartpole"
CFG = dict(level="3", hidden=4, horizon=2, update=2, epochs=1)
STEPS, N = 6, 3
ARGV = ["--system", SYSTEM, "--levels", "3", "--steps", str(STEPS), "--hidden", "4", "--horizon", "2",
        "--update", "2", "--epochs", "1", "--seeds", str(N)]


@pytest.fixture(scope="module")
def sc():
    from mpnc_jax import registry

    if SYSTEM not in registry.names():
        pytest.skip(f"system {SYSTEM!r} not registered")
    from benchmarks._common import load_scenario

    return load_scenario(SYSTEM)[1]


@pytest.fixture(scope="module")
def spec(sc):
    from mpnc_jax.scenario import flight_spec, make_controller

    return flight_spec(sc, make_controller("mpnc", sc, **CFG, alpha=0.7, cost_to_go=True), STEPS)


def test_seed_keys_are_prngkey_of_the_index():
    from benchmarks.seeds import seed_keys

    k = np.asarray(seed_keys(3))
    assert k.shape == (3, 2)
    for i in range(3):
        np.testing.assert_array_equal(k[i], np.asarray(jax.random.PRNGKey(i)))


def test_vmapped_seeds_equal_single_flights(sc, spec):
    """Seed i of the one vmapped program = the chunked driver's flight (fly, jit_whole=False) with PRNGKey(i).

    The chunked driver is another program (plan and advance compiled apart, a Python
    loop over chunks), the one the benchmarks time; its executables are shared with
    the levels test below (same shapes).

    Tolerance: relative 1e-12 on the cost (measured 2e-16: batching may reorder a
    reduction's rounding, which a few training steps can amplify a little; 1e-12 still
    fails on any difference of substance), exact on the crash bookkeeping.
    """
    from benchmarks.seeds import fly_seeds
    from mpnc_jax.flight import flight_metrics, fly

    res = fly_seeds(spec, sc.s0, N)
    assert res["cost"].shape == (N,) and res["compile_s"] >= 0 and res["wall_s"] > 0
    for i in range(N):
        single = fly(spec, sc.s0, jax.random.PRNGKey(i), jit_whole=False)
        m = flight_metrics(single.records, single.final, spec)
        assert res["cost"][i] == pytest.approx(m["cost"], rel=1e-12), i
        assert int(res["crash_code"][i]) == m["crash_code"] and int(res["scored_steps"][i]) == m["scored_steps"]
    # the key reaches the network: the seeds differ (else this test could not tell them apart)
    assert len(set(np.round(res["cost"], 9))) == N


def test_seed_row_fields_and_crashes():
    from benchmarks.seeds import compare, fmt_diff, fmt_mean_sd, seed_row

    per = {"cost": np.array([10.0, 12.0, 3.0, 11.0]), "crash_code": np.array([0, 0, 2, 0]),
           "crash_step": np.array([-1, -1, 7, -1]), "epochs_skipped": np.array([0, 1, 0, 0]),
           "wall_s": 1.5, "compile_s": 2.0, "mem_mb": float("nan")}
    r = seed_row(per, 0.1, reasons=("alive", "a", "nonfinite"))
    assert r["n_seeds"] == 4 and r["seeds"] == [0, 1, 2, 3] and r["costs"] == [10.0, 12.0, 3.0, 11.0]
    assert r["cost_mean"] == pytest.approx(9.0) and r["cost_sd"] == pytest.approx(np.std([10, 12, 3, 11], ddof=1))
    assert (r["cost_min"], r["cost_max"]) == (3.0, 12.0)
    assert r["n_crashed"] == 1 and r["crashed_seeds"] == [2] and r["crash_reasons"] == ["nonfinite"]
    assert r["crash_times_s"] == [pytest.approx(0.7)] and r["survivors_cost_mean"] == pytest.approx(11.0)
    assert r["epochs_skipped_total"] == 1 and r["seeds_mem_mb"] is None
    assert fmt_mean_sd(r).startswith("9 +/- ") and "1 crashed" in fmt_mean_sd(r)
    # paired comparison leaves out seed 2 (crashed in r) and seed 3 (not flown by ref)
    ref = {"seeds": [0, 1, 2], "costs": [9.0, 10.5, 9.0], "crashed_seeds": []}
    d = compare(r, ref)
    assert d["diff_n_pairs"] == 2 and d["diff_mean"] == pytest.approx(1.25)
    assert d["diff_ci_low"] < 1.25 < d["diff_ci_high"]
    assert fmt_diff(d).startswith("+1.25 [")
    few = compare(r, {"seeds": [0, 2], "costs": [1.0, 2.0], "crashed_seeds": []})
    assert few["diff_n_pairs"] == 1 and "fewer than 2" in few["diff_note"] and "diff_mean" not in few


def test_pair_matrix_marks_significant_differences():
    from benchmarks.levels import _pair_matrix

    base = {"status": "ok", "n_seeds": 4, "seeds": [0, 1, 2, 3], "crashed_seeds": []}
    a = {**base, "level": "3", "costs": [10.0, 11.0, 12.0, 13.0]}
    b = {**base, "level": "4", "costs": [11.0, 12.1, 12.9, 14.0]}     # +1 on every seed: significant
    c = {**base, "level": "2", "costs": [9.0, 12.0, 11.0, 14.0]}      # +-1: not
    m = _pair_matrix([a, b, c]).splitlines()
    assert m[0].split("|")[2:5] == [" 3 ", " 4 ", " 2 "]
    row4 = m[3]
    # 4 - 3 = [1, 1.1, 0.9, 1]: p = 1.7e-4 (scipy.stats.ttest_rel) < 0.05 / 3 pairs: Bonferroni-significant too
    assert row4.startswith("| 4 | +1 [") and row4.split("|")[2].strip().endswith(" **")
    row2 = m[4]
    assert not row2.split("|")[2].strip().endswith("*")
    # a pair at 0.0167 < p < 0.05 is marked * but not ** with 3 pairs (Bonferroni threshold 0.05 / 3)
    d = {**base, "level": "1", "costs": [10.0, 11.0, 12.0, 13.0]}
    e = {**base, "level": "0", "costs": [10.9, 11.3, 13.2, 13.5]}      # +[0.9, 0.3, 1.2, 0.5]
    from scipy.stats import ttest_rel

    p = ttest_rel(e["costs"], d["costs"]).pvalue
    m2 = _pair_matrix([d, e, c]).splitlines()
    cell = m2[3].split("|")[2].strip()
    assert 0.05 / 3 < p < 0.05   # 0.037
    assert cell.endswith(" *") and not cell.endswith("**")


@pytest.mark.parametrize("bench,extra", [("levels", []), ("grid", [])])
@pytest.mark.parametrize("bad", ["0", "-2"])
def test_bad_seeds_is_one_line_error_before_any_work(bench, extra, bad, monkeypatch):
    import importlib

    from benchmarks import _common

    mod = importlib.import_module(f"benchmarks.{bench}")
    monkeypatch.setattr(_common, "load_scenario", lambda *a, **k: pytest.fail("work started"))
    monkeypatch.setattr(mod, "load_scenario", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises(SystemExit) as e:
        mod.run(quick=True, out=None, argv=["--seeds", bad, *extra])
    msg = str(e.value)
    assert msg == f"python -m benchmarks {bench}: error: --seeds must be an integer >= 1, got {int(bad)!r}"


def test_levels_bad_reference_is_an_error():
    from benchmarks import levels

    with pytest.raises(SystemExit, match="--reference '4' is not one of --levels 3"):
        levels.parse_options(["--levels", "3", "--reference", "4"], True)
    with pytest.raises(SystemExit, match="unknown level"):
        levels.parse_options(["--levels", "3,five"], True)


def test_levels_rows_carry_the_seed_statistics_and_resume(sc, tmp_path):
    from benchmarks import levels

    rep = levels.run(quick=True, out=tmp_path, argv=ARGV)
    (row,) = rep["rows"]
    assert row["status"] == "ok", row
    assert row["n_seeds"] == N and len(row["costs"]) == N and row["seeds"] == list(range(N))
    for k in ("cost_mean", "cost_sd", "cost_min", "cost_max", "n_crashed"):
        assert k in row and k in rep["columns"]
    assert row["cost_min"] <= row["cost_mean"] <= row["cost_max"]
    assert row["cost_mean"] == pytest.approx(np.mean(row["costs"]), rel=1e-14)
    # seed 0 of the batch is the timed chunked flight (tolerance as in the vmap test)
    assert row["seed0_rel_diff"] < 1e-12 and row["costs"][0] == pytest.approx(row["cost"], rel=1e-12)
    assert row["reference"] == "3" and row["diff"] == "reference" and "seeds=3" in row["key"]
    saved = [json.loads(x) for x in (tmp_path / "levels.jsonl").read_text().splitlines()]
    assert saved[0]["costs"] == row["costs"]
    again = levels.run(quick=True, out=tmp_path, argv=ARGV)
    assert again["rows"][0]["resumed"] and again["rows"][0]["costs"] == row["costs"]


def test_grid_table_and_phi_comparison_from_seed_rows(sc, monkeypatch):
    """The grid's report from seed rows (flights replaced by fixed per-seed costs: only the report logic runs)."""
    from benchmarks import grid
    from benchmarks.seeds import seed_row

    def fake_mpnc(sc_, a, h, n, u, ph):
        base = np.array([100.0, 104.0, 98.0])
        costs = base - (5.0 + np.array([0.1, -0.2, 0.1])) if ph else base   # phi on: 5 better on every seed
        r = seed_row({"cost": costs, "crash_code": np.zeros(3, int), "crash_step": -np.ones(3, int),
                      "wall_s": 0.1, "compile_s": 0.0, "mem_mb": 1.0}, 0.1)
        return {"cost": float(costs[0]), "crashed": False, "seconds": 0.1, "compile_s": 0.0, **r}

    monkeypatch.setattr(grid, "mpnc_row", fake_mpnc)
    monkeypatch.setattr(grid, "sdre_row", lambda sc_, steps: {"cost": 300.0, "crashed": False})
    rep = grid.run(quick=True, out=None, argv=["--system", SYSTEM, "--hidden", "4", "--hu", "2/2", "--phi", "on,off",
                                               "--seeds", "3"])
    on = next(r for r in rep["rows"] if r.get("cost_to_go") is True)
    off = next(r for r in rep["rows"] if r.get("cost_to_go") is False)
    # on: [94.9, 99.2, 92.9] (mean 95.67, sd 3.22); off: [100, 104, 98] (mean 100.67)
    assert on["entry"] == "95.67 +/- 3.2 (n=3)" and off["entry"] == "100.7 +/- 3.1 (n=3)"
    assert on["phi_diff_mean"] == pytest.approx(-5.0) and on["phi_diff_significant"] is True
    assert on["phi_diff"].endswith("*") and "phi_diff" not in off
    note = next(n for n in rep["notes"] if n.startswith("cost-to-go paired"))
    assert "| with minus without phi | -5 [" in note
    assert "MPNC with phi" in rep["notes"][1] and "95.67 +/- 3.2 (n=3)" in rep["notes"][1]


def test_rowstore_reuses_a_seed_row_for_the_single_seed_key(tmp_path):
    from benchmarks._common import RowStore

    lv = RowStore(tmp_path, "levels")
    lv.run("level=3|hidden=4|seeds=8", {"level": "3"}, lambda: {"cost": 5.0, "n_seeds": 8})
    mp = RowStore(tmp_path, "mpnc", reuse=("levels",))
    row = mp.run("level=3|hidden=4", {"level": "3"}, lambda: pytest.fail("the levels seed row must be reused"))
    assert row["reused_from"] == "levels" and row["cost"] == 5.0 and row["key"] == "level=3|hidden=4"
    ran = mp.run("level=3|hidden=5", {"level": "3"}, lambda: {"cost": 6.0})   # other settings: flown
    assert ran["cost"] == 6.0 and "reused_from" not in ran
