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


def test_the_five_notebooks_exist():
    names = {p.stem for p in NOTEBOOKS}
    assert names >= {"01_quickstart", "02_helicopter", "03_mpnc", "04_simplification_levels",
                     "05_bring_your_own_system"}, names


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
