"""Benchmark dispatcher: ``python -m benchmarks <name> [--quick] [--out DIR] [options]``.

Each benchmark is a module with ``run(quick, out, argv) -> dict`` returning
``{"rows": [...], "columns": [...], "notes": [...]}`` and, where it has options of
its own, ``options(quick) -> argparse.ArgumentParser``. The dispatcher adds the
machine info, prints a markdown table and, with ``--out``, writes JSON + CSV.
``python -m benchmarks NAME --help`` says what NAME measures and lists its options;
``flight``, ``mpnc``, ``levels``, ``grid``, ``peers``, ``ilqr`` and ``montecarlo`` take ``--system NAME``
(a system of :mod:`mpnc_jax.registry`; default helicopter).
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
    "startup": "benchmarks.startup",
    "distributed": "benchmarks.distributed",
    "pareto": "benchmarks.pareto",
    "ilqr": "benchmarks.ilqr",
}

#: Benchmarks of wide batched flights, which keep XLA:CPU's default small-loop threshold (they
#: ran slower with ``mpnc_jax.xla_cpu.hoist_small_loops``: its docstring). The others set it, as
#: the ``mpnc`` commands that fly single flights do.
BATCHED = ("montecarlo", "distributed")

#: ``--dtype`` values, and the benchmarks that take one (their ``run`` has a ``dtype`` parameter).
DTYPES = ("float64", "float32")
WITH_DTYPE = ("riccati", "flight", "montecarlo")


def _common_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("options of every benchmark")
    g.add_argument("--quick", action="store_true", help="tiny sizes (smoke test, as CI runs it)")
    g.add_argument("--out", default=None, metavar="DIR",
                   help="directory for <name>.json and <name>.csv (rows written as they complete; a rerun resumes)")
    g.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                   help="expose N CPU devices (jax_num_cpu_devices; set before JAX starts) so batched "
                        "programs shard over them (flight batch rows, montecarlo)")
    g.add_argument("--dtype", choices=DTYPES, default="float64",
                   help="floating-point type of the timed programs (default float64): float32 solves "
                        "the Riccati systems and flies the flights in float32, after the set-up (trim, "
                        "linearization, designs) ran in float64; only " + ", ".join(WITH_DTYPE))
    return p


def benchmark_help(name: str) -> str:
    """What benchmark ``name`` measures (its module docstring) and all its options."""
    module = importlib.import_module(REGISTRY[name])
    parents = [_common_parser()]
    if hasattr(module, "options"):
        parents.append(module.options(False))
    p = argparse.ArgumentParser(prog=f"python -m benchmarks {name}", parents=parents,
                                description=(module.__doc__ or "").strip(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    text = p.format_help()
    if not hasattr(module, "options"):
        text += "\n(no options of its own)\n"
    return text


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:   # every benchmark needs the package and its dependencies: say so, not a traceback
        importlib.import_module("jax")
        importlib.import_module("mpnc_jax")
    except ImportError as err:
        print(f"python -m benchmarks: {err}; install the project first (pip install -e \".[test]\")",
              file=sys.stderr)
        return 1
    listing = "\n".join(f"  {n:<11s} {(importlib.import_module(m).__doc__ or '').strip().splitlines()[0]}"
                        for n, m in REGISTRY.items()) if ("-h" in argv or "--help" in argv) else ""
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0],
                                     parents=[_common_parser()], add_help=False,
                                     epilog="benchmarks:\n" + listing if listing else None,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-h", "--help", action="store_true", help="show this help (or NAME --help for one)")
    parser.add_argument("name", nargs="?", choices=list(REGISTRY), help="benchmark to run")
    args, extra = parser.parse_known_args(argv)
    if args.help:
        print(benchmark_help(args.name) if args.name else parser.format_help())
        raise SystemExit(0)
    if args.name is None:
        parser.error("give a benchmark name: " + ", ".join(REGISTRY))

    from mpnc_jax.xla_cpu import hoist_small_loops

    if args.name not in BATCHED:   # before JAX starts its CPU client (jaxlib < 0.12); in the report's env
        hoist_small_loops()
    if args.cpu_devices is not None:
        import jax

        try:
            jax.config.update("jax_num_cpu_devices", int(args.cpu_devices))
        except RuntimeError as err:   # JAX refuses once its backends exist
            parser.error(f"--cpu-devices: {err}")

    import mpnc_jax

    mpnc_jax.enable_x64()
    from benchmarks import _common

    module = importlib.import_module(REGISTRY[args.name])
    params = inspect.signature(module.run).parameters
    kwargs = {}
    if "out" in params:
        kwargs["out"] = args.out
    if "argv" in params:
        kwargs["argv"] = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if "dtype" in params:
        kwargs["dtype"] = args.dtype
    elif args.dtype != "float64":
        parser.error(f"--dtype {args.dtype}: {args.name} runs in float64 only (--dtype is for "
                     f"{', '.join(WITH_DTYPE)})")
    report = module.run(quick=args.quick, **kwargs)
    report["benchmark"] = args.name
    report["quick"] = args.quick
    report["dtype"] = args.dtype
    report["machine"] = _common.machine_info()
    report["peak_rss_mb"] = _common.peak_rss_mb()
    m = report["machine"]
    print(f"# {args.name}{' (quick)' if args.quick else ''}, {args.dtype}: {m['cpu']}, {m['cores']} cores, "
          f"jax {m['jax']} ({m['backend']}), scipy {m['scipy']}, {m['date_utc']}"
          + (f", XLA_FLAGS={m['env']['XLA_FLAGS']}" if m["env"].get("XLA_FLAGS") else ""))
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
