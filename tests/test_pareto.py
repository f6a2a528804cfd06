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
