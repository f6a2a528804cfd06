"""Run the Riccati benchmark at tiny size in a subprocess so benchmarks cannot rot."""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_riccati_benchmark_quick(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", "riccati", "--quick", "--out", str(tmp_path), "--cpu-devices", "2"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| task |" in proc.stdout
    report = json.loads((tmp_path / "riccati.json").read_text())
    assert report["machine"]["jax"] and report["rows"]
    if report["machine"]["backend"] == "cpu":   # --cpu-devices took effect before JAX started
        assert len(report["machine"]["devices"]) == 2
    tasks = {r["task"] for r in report["rows"]}
    assert "DARE batch: jit(vmap(solve_dare))" in tasks
    assert "certified: 8/8" in report["notes"][0]
    assert (tmp_path / "riccati.csv").read_text().startswith("task,")
