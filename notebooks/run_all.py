"""Execute the notebooks top to bottom (nbclient), optionally writing the outputs back.

    python notebooks/run_all.py                 # run all, report time per notebook, keep files clean
    python notebooks/run_all.py --inplace       # run all and save the outputs into the .ipynb files
    python notebooks/run_all.py --clean         # strip outputs (what gets committed)
    python notebooks/run_all.py 03_mpnc --tiny  # one notebook, with MPNC_NOTEBOOK_TINY=1

Needs the ``notebooks`` extra (``pip install -e '.[notebooks]'``): nbclient, nbformat,
ipykernel. The kernel is ``python3`` from the current environment.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def notebook_paths(names=None) -> list[Path]:
    """The notebooks in order (``NN_name.ipynb``); ``names`` filters by stem prefix."""
    paths = sorted(HERE.glob("[0-9][0-9]_*.ipynb"))
    if names:
        paths = [p for p in paths if any(p.stem.startswith(n) or p.name == n for n in names)]
    return paths


def strip_outputs(nb) -> bool:
    """Remove outputs and execution counts in place; True if anything changed."""
    changed = False
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        if cell.get("outputs") or cell.get("execution_count") is not None:
            changed = True
        cell["outputs"] = []
        cell["execution_count"] = None
        for k in ("execution",):
            if k in cell.get("metadata", {}):
                del cell["metadata"][k]
                changed = True
    return changed


def has_outputs(nb) -> bool:
    return any(c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)
               for c in nb.cells)


def execute(path: Path, *, timeout: int = 600, kernel_name: str = "python3"):
    """Run one notebook in a fresh kernel (cwd = notebooks/); return the executed notebook."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name=kernel_name,
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    return nb


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="notebook name prefixes (default: all)")
    ap.add_argument("--inplace", action="store_true", help="write the executed outputs into the files")
    ap.add_argument("--clean", action="store_true", help="only strip outputs, execute nothing")
    ap.add_argument("--tiny", action="store_true", help="set MPNC_NOTEBOOK_TINY=1 (what the tests run)")
    ap.add_argument("--timeout", type=int, default=600, help="per-cell timeout, s (default 600)")
    args = ap.parse_args(argv)

    import nbformat

    paths = notebook_paths(args.names)
    if not paths:
        print("no notebooks matched", file=sys.stderr)
        return 2
    if args.clean:
        for p in paths:
            nb = nbformat.read(p, as_version=4)
            if strip_outputs(nb):
                nbformat.write(nb, p)
                print(f"stripped {p.name}")
        return 0
    if args.tiny:
        os.environ["MPNC_NOTEBOOK_TINY"] = "1"
    failed = 0
    for p in paths:
        t0 = time.perf_counter()
        try:
            nb = execute(p, timeout=args.timeout)
        except Exception as exc:  # noqa: BLE001 - report and go on with the next notebook
            failed += 1
            print(f"FAILED {p.name} after {time.perf_counter() - t0:.0f} s: {type(exc).__name__}: {exc}")
            continue
        print(f"ok     {p.name}  {time.perf_counter() - t0:6.1f} s", flush=True)
        if args.inplace:
            nbformat.write(nb, p)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
