"""The notebooks run top to bottom (nbclient) and are committed without outputs.

Each notebook is executed in a fresh ``python3`` kernel from the current
environment with ``MPNC_NOTEBOOK_TINY=1`` (the notebooks read it and shrink their
small setting further) and a per-cell timeout. A JAX persistent compilation
cache in a temporary directory, shared by the notebooks of one session, saves
recompiling the programs they have in common (helicopter trim, SDRE flight); it
is created fresh for every test session unless ``JAX_COMPILATION_CACHE_DIR`` is
already set (point it at a persistent directory to make reruns fast).
``MPNC_SKIP_NOTEBOOKS=1`` skips the execution tests (the output check still runs).

Skipped with a message when nbclient / nbformat / ipykernel are not installed
(``pip install -e '.[notebooks]'``). Regenerate outputs locally with
``python notebooks/run_all.py --inplace`` and strip them again with
``python notebooks/run_all.py --clean`` before committing.
"""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

NB_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("[0-9][0-9]_*.ipynb"))
CELL_TIMEOUT_S = 420

skip_runs = pytest.mark.skipif(
    os.environ.get("MPNC_SKIP_NOTEBOOKS") == "1", reason="MPNC_SKIP_NOTEBOOKS=1: notebook execution skipped")

_missing = [m for m in ("nbclient", "nbformat", "ipykernel") if importlib.util.find_spec(m) is None]
needs_nbclient = pytest.mark.skipif(
    bool(_missing), reason=f"notebook tests need {', '.join(_missing)} (pip install -e '.[notebooks]')")


def _run_all():
    sys.path.insert(0, str(NB_DIR))
    try:
        import run_all
    finally:
        sys.path.remove(str(NB_DIR))
    return run_all


def test_the_notebooks_exist():
    names = {p.stem for p in NOTEBOOKS}
    assert names >= {"01_quickstart", "02_helicopter", "03_mpnc", "04_simplification_levels",
                     "05_bring_your_own_system", "06_quadrotor"}, names


@pytest.mark.skipif(importlib.util.find_spec("nbformat") is None, reason="needs nbformat")
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_without_outputs_and_with_settings_cell(path):
    import nbformat

    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    stale = [i for i, c in enumerate(nb.cells)
             if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)]
    assert not stale, f"{path.name}: cells {stale} carry outputs; run `python notebooks/run_all.py --clean`"
    code = [c.source for c in nb.cells if c.cell_type == "code"]
    assert any("SMALL = True" in s for s in code[:2]), f"{path.name}: no `SMALL = True` settings cell at the top"
    assert any("mpnc_jax.enable_x64()" in s for s in code), f"{path.name}: does not call mpnc_jax.enable_x64()"


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    """A compilation cache shared by the notebooks: ``$JAX_COMPILATION_CACHE_DIR`` if set, else a fresh tmp dir."""
    return os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(tmp_path_factory.mktemp("jax_cache"))


@needs_nbclient
@skip_runs
@pytest.mark.timeout(900)
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, jax_cache, monkeypatch):
    monkeypatch.setenv("MPNC_NOTEBOOK_TINY", "1")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(jax_cache))
    nb = _run_all().execute(path, timeout=CELL_TIMEOUT_S)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors, f"{path.name}: {errors[0].get('ename')}: {errors[0].get('evalue')}"


# --- the bring-your-own-plant example (notebooks/my_aircraft.py, #16 item 8) ---------------

def _user_code_lines(path: Path) -> int:
    """Lines of code: not blank, not a comment, not inside a module/class/function docstring."""
    import ast

    src = path.read_text()
    doc = set()
    for node in ast.walk(ast.parse(src)):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)) and body and isinstance(body[0], ast.Expr) \
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
            doc.update(range(body[0].lineno, body[0].end_lineno + 1))
    return sum(1 for i, line in enumerate(src.splitlines(), 1)
               if line.strip() and not line.strip().startswith("#") and i not in doc)


def test_example_states_its_line_count():
    import re

    path = NB_DIR / "my_aircraft.py"
    n = _user_code_lines(path)
    stated = re.search(r"User code: (\d+) lines", path.read_text())
    assert stated and int(stated.group(1)) == n, (n, stated and stated.group(0))
    assert n <= 35, n
    assert f"in {n} lines" in (NB_DIR / "05_bring_your_own_system.ipynb").read_text()


def test_example_flies_lq_sdre_mpnc_montecarlo_and_the_cli(monkeypatch, tmp_path):
    import jax
    import numpy as np

    from mpnc_jax import cli, registry
    from mpnc_jax.flight import flight_metrics, fly
    from mpnc_jax.montecarlo import run_montecarlo
    from mpnc_jax.scenario import flight_spec, make_controller

    monkeypatch.syspath_prepend(str(NB_DIR))
    system = registry.get("my_aircraft:SYSTEM")
    import my_aircraft

    sc = my_aircraft.scenario(n_steps=40)
    assert (sc.truth.n_state, sc.model.n_state, sc.model.n_u) == (8, 6, 2)
    np.testing.assert_allclose(sc.model.u_trim, [my_aircraft.G, 0.0], atol=1e-12)   # hover: T = g
    np.testing.assert_allclose(sc.model.u_min, [0.0, -10.0])
    for name in ("lq", "sdre", "mpnc"):
        spec = flight_spec(sc, make_controller(name, sc, hidden=8, horizon=10, epochs=2))
        r = fly(spec, sc.s0, jax.random.PRNGKey(0))
        m = flight_metrics(r.records, r.final, spec)
        assert not m["crashed"] and np.isfinite(m["cost"]), (name, m)
        assert m["max_position_error"] < 2.0, (name, m)       # never a circle radius (2 m) off
        assert np.all(np.asarray(r.records.c[:, 0]) >= 0.0)   # thrust never negative
    mc = run_montecarlo(sc, make_controller("sdre", sc), 3, system.perturbation(sc, "none", 0.0), seed=0)
    taus = {round(row["tau_T"], 6) for row in mc.rows}
    assert len(taus) == 3 and mc.summary["crash_rate"] == 0.0   # three different truth plants, none crashed
    rc = cli.main(["fly", "--system", "my_aircraft:SYSTEM", "--controller", "sdre", "--out", str(tmp_path),
                   "--quiet", "--no-cache"])
    assert rc == 0 and any(p.name.startswith("result") for p in tmp_path.iterdir())
