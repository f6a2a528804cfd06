"""benchmarks pareto: the front (against a brute-force count), the quick run's rows, resume."""
import json

import numpy as np
import pytest

from benchmarks import pareto


def test_front_is_the_non_dominated_set():
    pts = [(1.0, 5.0), (2.0, 3.0), (3.0, 4.0), (4.0, 1.0), (2.0, 3.0), None, (0.5, float("nan")), (5.0, 1.0)]
    got = pareto.front(pts)
    # brute force: dominated when another point is <= in both and differs
    want = []
    for i, p in enumerate(pts):
        if p is None or not np.all(np.isfinite(p)):
            want.append(False)
            continue
        want.append(not any(q is not None and np.all(np.isfinite(q)) and q[0] <= p[0] and q[1] <= p[1] and q != p
                            for q in pts))
    assert got == want == [True, True, False, True, True, False, False, False]


def test_quick_pareto_on_cartpole_marks_the_front_and_resumes(tmp_path):
    rep = pareto.run(quick=True, out=str(tmp_path), argv=["--system", "cartpole", "--no-peers"])
    rows = {r["label"]: r for r in rep["rows"]}
    assert set(rows) == {"sdre", "L3 8/4 e2"}
    for r in rows.values():
        assert r["status"] == "ok" and r["compute_s"] > 0 and np.isfinite(r["cost_mean"]) and "sees" in r
    m = rows["L3 8/4 e2"]
    assert m["n_seeds"] == 2 and len(m["costs"]) == 2 and m["cost_min"] <= m["cost_mean"] <= m["cost_max"]
    assert m["latency_p95_ms"] >= m["latency_median_ms"] > 0
    mask = pareto.front([(r["compute_s"], r["cost_mean"]) for r in rep["rows"]])
    assert [r["front"] for r in rep["rows"]] == mask and any(mask)
    assert (tmp_path / "pareto.png").stat().st_size > 0
    again = pareto.run(quick=True, out=str(tmp_path), argv=["--system", "cartpole", "--no-peers"])
    assert all(r.get("resumed") for r in again["rows"])
    assert [r["cost_mean"] for r in again["rows"]] == [r["cost_mean"] for r in rep["rows"]]
    stored = [json.loads(x) for x in (tmp_path / "pareto.jsonl").read_text().splitlines()]
    assert len(stored) == 2


def test_bad_seeds_fail_before_any_work():
    with pytest.raises(SystemExit, match="seeds"):
        pareto.run(quick=True, argv=["--system", "cartpole", "--seeds", "0"])


def test_bad_grid_fails_before_any_work():
    with pytest.raises(SystemExit, match="level:epochs:update:horizon"):
        pareto.run(quick=True, argv=["--system", "cartpole", "--mpnc", "3:10:5"])
    with pytest.raises(SystemExit, match="update <= horizon"):
        pareto.run(quick=True, argv=["--system", "cartpole", "--mpnc", "3:10:30:25"])


# --- MPNC spec grammar with key=value fields (issue 13, item 4) ---------------------------------


@pytest.mark.timeout(20)
def test_spec_fields_parse_and_the_four_field_form_is_unchanged():
    plain, full = pareto.parse_grid("3:10:5:25, accurate:10:5:50:hidden=100:opt=adam:lr=3e-4:alpha=0.5:ctg=0")
    assert plain[:4] == ("3", 10, 5, 25) and plain.extras() == {} and plain.label() == "L3 25/5 e10"
    level, epochs, update, horizon = plain[:4]
    assert (level, epochs, update, horizon) == ("3", 10, 5, 25)
    assert full == pareto.MPNCSetting("accurate", 10, 5, 50, hidden=100, opt="adam", lr=3e-4, alpha=0.5, ctg=False)
    assert full.label() == "Laccurate 50/5 e10 h100 adam lr0.0003 a0.5 ctg0"
    assert pareto.parse_grid("3:10:5:25:opt=dbd")[0].opt == "delta_bar_delta"
    assert pareto.parse_grid("3:10:5:25:ctg=on")[0].ctg is True


@pytest.mark.timeout(20)
@pytest.mark.parametrize("spec, match", [
    ("3:10:5:25:foo=1", "unknown field 'foo'"),
    ("3:10:5:25:hidden=0", "hidden='0' must be >= 1"),
    ("3:10:5:25:hidden=2.5", "not an integer"),
    ("3:10:5:25:opt=nosuch", "neither dbd"),
    ("3:10:5:25:opt=apply_updates", "neither dbd"),
    ("3:10:5:25:lr=-1", "must be > 0"),
    ("3:10:5:25:lr=abc", "not a number"),
    ("3:10:5:25:alpha=1.5", r"must lie in \[0, 1\]"),
    ("3:10:5:25:ctg=maybe", "must be 0 or 1"),
    ("3:10:5:25:lr", "is not key=value"),
    ("3:10:5:25:lr=1e-3:lr=2e-3", "lr given twice"),
    ("3:x:5:25", "must be integers"),
    ("9:10:5:25", "level:epochs:update:horizon"),
])
def test_bad_spec_field_is_a_one_line_error(spec, match):
    with pytest.raises(ValueError, match=match) as err:
        pareto.parse_grid(spec)
    assert "\n" not in str(err.value) and spec in str(err.value)
    with pytest.raises(SystemExit, match=match):
        pareto.run(quick=True, argv=["--system", "cartpole", "--mpnc", spec])


@pytest.mark.timeout(20)
def test_setting_optimizer_scales_the_scenarios_rates_or_names_an_optax_one():
    from mpnc_jax.mpnc.optim import Optimizer

    base = Optimizer("delta_bar_delta", {"learning_rate": 2e-6, "kappa": 2e-7, "phi": 0.2, "theta": 0.7,
                                         "max_rate": 1e-4})

    class Sc:   # the only field setting_optimizer reads when the scenario has a DBD optimizer
        optimizer = base

    assert pareto.setting_optimizer(Sc, pareto.parse_grid("3:10:5:25")[0]) is None
    assert pareto.setting_optimizer(Sc, pareto.parse_grid("3:10:5:25:opt=dbd")[0]) == base
    o = pareto.setting_optimizer(Sc, pareto.parse_grid("3:10:5:25:lr=4e-6")[0])
    assert o.name == "delta_bar_delta"
    np.testing.assert_allclose([o.hyperparams[k] for k in ("learning_rate", "kappa", "max_rate")],
                               [4e-6, 4e-7, 2e-4], rtol=1e-12)
    assert o.hyperparams["phi"] == 0.2 and o.hyperparams["theta"] == 0.7
    a = pareto.setting_optimizer(Sc, pareto.parse_grid("3:10:5:25:opt=adam:lr=3e-4")[0])
    assert a == Optimizer("adam", {"learning_rate": 3e-4})
    assert pareto.setting_optimizer(Sc, pareto.parse_grid("3:10:5:25:opt=sgd")[0]).hyperparams == {
        "learning_rate": 1e-3}


@pytest.mark.timeout(60)
def test_quick_rows_with_spec_fields_fly_their_optimizer_and_time_once(tmp_path):
    # alpha 0.3: the cart-pole's own blend (at pareto's 0.7 these short flights crash, and a crashed
    # seed-0 flight is not reused for timing)
    spec = "3:2:2:4:hidden=8:opt=adam:lr=1e-3:alpha=0.3,3:2:2:4:hidden=8:opt=adam:lr=1e-2:alpha=0.2:ctg=1"
    rep = pareto.run(quick=True, out=str(tmp_path), argv=["--system", "cartpole", "--no-peers", "--mpnc", spec,
                                                          "--time-once", "--steps", "20"])
    rows = {r["label"]: r for r in rep["rows"] if r["controller"] == "mpnc"}
    a, b = rows["L3 4/2 e2 h8 adam lr0.001 a0.3"], rows["L3 4/2 e2 h8 adam lr0.01 a0.2 ctg1"]
    assert a["status"] == b["status"] == "ok" and a["hidden"] == b["hidden"] == 8 and a["n_crashed"] == 0
    assert a["optimizer"] == {"name": "adam", "learning_rate": 1e-3} and a["alpha"] == 0.3
    assert b["optimizer"] == {"name": "adam", "learning_rate": 1e-2} and b["alpha"] == 0.2 and b["ctg"] is True
    assert "compute_from" not in a and b["compute_from"] == a["label"] and b["compute_s"] == a["compute_s"]
    assert b["seeds_compile_s"] == 0.0   # lr and alpha are traced values: the seeds' program is reused
    assert a["costs"] != b["costs"]   # a different rate and blend fly a different flight
    assert "|opt=adam|lr=0.001|alpha=0.3" in a["key"] and "hidden=8|seeds=2" in a["key"]
