"""Benchmark dispatcher: ``python -m benchmarks <name> [--quick] [--out DIR]``.

Each benchmark is a module with ``run(quick: bool) -> dict`` returning
``{"rows": [...], "columns": [...], "notes": [...]}``; the dispatcher adds the
machine info, prints a markdown table and, with ``--out``, writes JSON + CSV.
Register new benchmarks in ``REGISTRY`` (name -> module path).
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import sys

REGISTRY: dict[str, str] = {
    "riccati": "benchmarks.riccati",
    "montecarlo": "benchmarks.montecarlo",
    "flight": "benchmarks.flight",
    "mpnc": "benchmarks.mpnc",
    "levels": "benchmarks.levels",
    "grid": "benchmarks.grid",
    "peers": "benchmarks.peers",
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("name", choices=sorted(REGISTRY), help="benchmark to run")
    parser.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    parser.add_argument("--out", default=None, help="directory for <name>.json and <name>.csv")
    parser.add_argument("--cpu-devices", type=int, default=None,
                        help="expose N CPU devices (jax_num_cpu_devices; set before JAX starts) so "
                             "batched programs shard over them (flight batch rows, montecarlo)")
    args, extra = parser.parse_known_args(argv)

    if args.cpu_devices is not None:
        import jax

        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            parser.error("--cpu-devices: JAX's backends already exist in this process")
        jax.config.update("jax_num_cpu_devices", int(args.cpu_devices))

    import mpnc_jax

    mpnc_jax.enable_x64()
    from benchmarks import _common

    module = importlib.import_module(REGISTRY[args.name])
    # Benchmarks whose run() takes ``out`` / ``argv`` get the output directory (rows
    # written as they complete, resume) and their own options (e.g. --steps).
    params = inspect.signature(module.run).parameters
    kwargs = {}
    if "out" in params:
        kwargs["out"] = args.out
    if "argv" in params:
        kwargs["argv"] = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    report = module.run(quick=args.quick, **kwargs)
    report["benchmark"] = args.name
    report["quick"] = args.quick
    report["machine"] = _common.machine_info()
    report["peak_rss_mb"] = _common.peak_rss_mb()
    m = report["machine"]
    print(f"# {args.name}{' (quick)' if args.quick else ''}: {m['cpu']}, {m['cores']} cores, "
          f"jax {m['jax']} ({m['backend']}), scipy {m['scipy']}, {m['date_utc']}")
    print()
    print(_common.markdown_table(report["rows"], report["columns"]))
    for note in report.get("notes", []):
        print(f"- {note}")
    print(f"- peak RSS {report['peak_rss_mb']:.0f} MiB")
    if args.out:
        for p in _common.write_results(args.out, args.name, report):
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
