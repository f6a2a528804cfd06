"""Table 2 on our plant: MPNC cost over network size x horizon/update x cost-to-go, level 3.

Grid (the paper's): 50 and 200 hidden neurons x horizon/update 10/2, 25/5, 50/10 x
with and without the SDRE cost-to-go (eq. 10), 10 epochs per horizon, level 3, on a
registered system (``--system NAME``, default the helicopter on the 20 ft/s test
path; the paper's costs only there); plus the SDRE-alone row. An entry whose flight crashes or
leaves the model's envelope is kept and shown as such (reason and time; its cost
then covers only the samples before the crash), never dropped.

Seeds (issue 13): every MPNC entry flies ``--seeds N`` network seeds (default 8,
quick 2; seed i's key is ``PRNGKey(i)``) as one vmapped program
(:mod:`benchmarks.seeds`); its row reports ``n_seeds``, ``costs`` (per seed),
``cost_mean``, ``cost_sd``, ``cost_min``, ``cost_max``, ``n_crashed``, and the
Table 2 cell shows mean +/- sd (and the crash count). ``cost``, ``crashed`` and the
timing columns are those of one chunked, timed flight of seed 0, as before.
Where both are flown, each (hidden, horizon/update) is compared with and without
the cost-to-go by paired differences over the seeds (with minus without, 95 % t
interval). The SDRE row has no network and flies once.

Options: ``--system NAME`` ``--speed V`` ``--hidden 50,200`` ``--hu 10/2,25/5,50/10`` ``--phi on,off`` ``--epochs E``
``--steps N`` ``--level L`` ``--seeds N``. Quick mode: 16 neurons, 4/2, both phi settings, 2
epochs, first 12 samples, 2 seeds.
"""
from __future__ import annotations

import argparse

from benchmarks._common import RowStore, add_system_options, describe_system, load_scenario
from benchmarks.mpnc import mpnc_flight
from benchmarks.seeds import add_seed_options, check_seeds, compare, fmt_diff, fmt_mean_sd, mpnc_seeds

#: The paper's Table 2 (cost; level 3, 10 epochs; None: left the simulator's envelope).
PAPER_TABLE2 = {
    (50, 10, 2, True): 8.76, (50, 25, 5, True): 8.29, (50, 50, 10, True): 10.31,
    (200, 10, 2, True): 7.56, (200, 25, 5, True): 7.17, (200, 50, 10, True): 8.95,
    (50, 10, 2, False): None, (50, 25, 5, False): 7.47, (50, 50, 10, False): 9.58,
    (200, 10, 2, False): 10.78, (200, 25, 5, False): 6.21, (200, 50, 10, False): 8.50,
}
PAPER_SDRE = 31.28


def _entry(r) -> str:
    if r.get("status") != "ok":
        return f"{r.get('status')}: {str(r.get('error', ''))[:60]}"
    if r.get("n_seeds"):
        txt = fmt_mean_sd(r)
        if r.get("n_crashed"):
            reasons = sorted({str(x) for x in r.get("crash_reasons", [])})
            txt += f" [{', '.join(reasons)}; first @ {min(r['crash_times_s']):.1f} s]"
        return txt
    if r.get("crashed"):
        return f"{r['crash_reason']} @ {r['crash_time_s']:.1f} s (cost so far {r['cost']:.1f})"
    return f"{r['cost']:.2f}"


def mpnc_row(sc, a, h, n, u, ph) -> dict:
    """One grid entry: the timed chunked flight of seed 0 and the vmapped flights of seeds 0 .. N-1."""
    row = mpnc_flight(sc, level=a.level, hidden=h, horizon=n, update=u, epochs=a.epochs, cost_to_go=ph,
                      steps=a.steps, progress=f"grid {h} {n}/{u} phi={'on' if ph else 'off'}")
    seeds = mpnc_seeds(sc, level=a.level, hidden=h, horizon=n, update=u, epochs=a.epochs, cost_to_go=ph,
                       n_seeds=a.seeds, steps=a.steps)
    c0 = seeds["costs"][0]
    row["seed0_rel_diff"] = abs(row["cost"] - c0) / max(abs(c0), 1e-300)
    return {**row, **seeds}


def sdre_row(sc, steps, name: str = "sdre") -> dict:
    """One compiled flight of the feedback controller ``name`` (default SDRE), first ``steps`` samples."""
    from mpnc_jax.flight import flight_metrics, fly
    from mpnc_jax.scenario import flight_spec, make_controller

    spec = flight_spec(sc, make_controller(name, sc), None if steps is None else min(int(steps), sc.n_steps))
    res = fly(spec, sc.s0)
    m = flight_metrics(res.records, res.final, spec)
    return {"cost": m["cost"], "crashed": m["crashed"], "crash_reason": m["crash_reason"],
            "crash_time_s": m["crash_time_s"], "rms_position_error": m.get("rms_position_error"),
            "position_units": m.get("position_units"),
            "control_effort": m["control_effort"], "seconds": res.wall_seconds, "compile_s": res.compile_seconds,
            "n_steps": spec.n_steps}


def options(quick: bool = False) -> argparse.ArgumentParser:
    """This benchmark's own options (the dispatcher adds --quick, --out, --cpu-devices)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks grid", add_help=False)
    add_system_options(p)
    p.add_argument("--hidden", default="16" if quick else "50,200", help="comma list of hidden sizes "
                   "(default 50,200; quick 16)")
    p.add_argument("--hu", default="4/2" if quick else "10/2,25/5,50/10",
                   help="comma list of horizon/update pairs (default 10/2,25/5,50/10; quick 4/2)")
    p.add_argument("--phi", default="on,off", help="cost-to-go settings, on and/or off (default on,off)")
    p.add_argument("--epochs", type=int, default=2 if quick else 10, help="epochs per horizon (default 10; quick 2)")
    p.add_argument("--steps", type=int, default=12 if quick else None,
                   help="samples per flight (default: the whole path; quick 12)")
    p.add_argument("--level", default="3", help="simplification level (default 3)")
    add_seed_options(p, quick)
    from mpnc_jax import distributed

    distributed.add_options(p)
    return p


def _distributed(a, quick, out, argv):
    """Multi-process set-up (README, "Beyond one machine"); returns (process index, count)."""
    from mpnc_jax import distributed

    try:
        ds = distributed.settings_from_args(a)
    except ValueError as err:
        raise SystemExit(f"python -m benchmarks grid: error: {err}") from None
    if (ds.local_processes is not None or distributed.wants_distributed(ds)) and not out:
        raise SystemExit("python -m benchmarks grid: error: several processes need --out DIR "
                         "(the shared row store they write into)")
    if ds.local_processes is not None:   # this process supervises N local ones
        child = ["-m", "benchmarks", "grid", *(["--quick"] if quick else []), "--out", str(out),
                 *distributed.strip_options(argv, ["--local-processes", "--process-timeout"])]
        raise SystemExit(distributed.launch_local(
            ds.local_processes, child, label="python -m benchmarks grid", process_timeout=ds.process_timeout,
            keeps=f"finished rows are kept in {out}/grid.jsonl (a rerun resumes)"))
    distributed.initialize(ds, label="python -m benchmarks grid")
    return distributed.process_index(), distributed.process_count()


def run(quick: bool = False, out=None, argv=()) -> dict:
    a = options(quick).parse_args(list(argv or []))
    a.seeds = check_seeds(a.seeds, "python -m benchmarks grid")
    me, nproc = _distributed(a, quick, out, list(argv or []))
    hiddens = [int(h) for h in a.hidden.split(",")]
    hus = [tuple(int(v) for v in s.split("/")) for s in a.hu.split(",")]
    phis = [s.strip() == "on" for s in a.phi.split(",")]
    _, sc, sys_settings = load_scenario(a.system, a.speed)
    heli = sc.name == "helicopter"   # the paper's Table 2 is the helicopter's
    steps_s = a.steps if a.steps is not None else "all"
    configs = [(h, n, u, ph) for ph in phis for h in hiddens for (n, u) in hus]
    sys_key = "|".join(f"{k}={v}" for k, v in sys_settings.items())
    # work items (key, settings, fn): the SDRE row, then the MPNC configurations
    items = [(f"sdre|steps={steps_s}|{sys_key}", {"controller": "sdre", "steps": steps_s, **sys_settings,
                                                  "paper_cost": PAPER_SDRE if heli else "n/a"},
              lambda: sdre_row(sc, a.steps))]
    for (h, n, u, ph) in configs:
        settings = {"controller": "mpnc", "level": a.level, "hidden": h, "horizon": n, "update": u,
                    "cost_to_go": ph, "epochs": a.epochs, "steps": steps_s, **sys_settings, "seeds": a.seeds,
                    "paper_cost": PAPER_TABLE2.get((h, n, u, ph), "n/a") if heli else "n/a"}
        key = "|".join(f"{k}={v}" for k, v in settings.items() if k != "paper_cost")
        items.append((key, settings, lambda h=h, n=n, u=u, ph=ph: mpnc_row(sc, a, h, n, u, ph)))
    # several processes: item i is process (i % count)'s; each compiles and flies only its own and
    # appends its rows to the one store; after a barrier process 0 reads them all back and reports
    mine = [it for i, it in enumerate(items) if i % nproc == me]
    store = RowStore(out, "grid", progress_desc="grid" if me == 0 else None, total=len(mine))
    ran = {key: store.run(key, settings, fn) for key, settings, fn in mine}
    store.close()
    if nproc > 1:
        from mpnc_jax import distributed

        try:
            distributed.barrier("grid")
        except distributed.ProcessFailure as err:
            distributed.fail("python -m benchmarks grid", err)
        if me != 0:
            raise SystemExit(0)   # process 0 writes the report
    done = store.refresh()
    rows = [dict(ran.get(key) or done.get(key) or {"key": key, **settings, "status": "missing"})
            for key, settings, _ in items]
    for r in rows:
        r["entry"] = _entry(r)
        if r.get("paper_cost") is None:
            r["paper_cost"] = "left envelope"
    # Table 2 layout: columns hidden x horizon/update, rows with / without phi.
    heads = [f"{h} / {n}/{u}" for h in hiddens for (n, u) in hus]
    lines = ["| | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
    for ph in phis:
        cells = []
        for h in hiddens:
            for (n, u) in hus:
                r = next((r for r in rows if r.get("controller") == "mpnc" and r.get("hidden") == h
                          and r.get("horizon") == n and r.get("update") == u and r.get("cost_to_go") == ph), None)
                cells.append(r["entry"] if r else "-")
        lines.append(f"| MPNC {'with' if ph else 'without'} phi | " + " | ".join(cells) + " |")
    lines.append(f"| SDRE alone | {rows[0]['entry']} |" + " |" * (len(heads) - 1))
    phi_lines = []
    if True in phis and False in phis:
        def find(h, n, u, ph):
            return next((r for r in rows if r.get("controller") == "mpnc" and r.get("status") == "ok"
                         and r.get("hidden") == h and r.get("horizon") == n and r.get("update") == u
                         and r.get("cost_to_go") == ph and r.get("n_seeds")), None)

        cells = []
        for h in hiddens:
            for (n, u) in hus:
                on, off = find(h, n, u, True), find(h, n, u, False)
                if on is not None and off is not None:
                    d = compare(on, off)
                    on["phi_diff"] = fmt_diff(d)
                    on.update({f"phi_{k}": v for k, v in d.items()})
                    cells.append(fmt_diff(d))
                else:
                    cells.append("-")
        phi_lines = ["| | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads),
                     "| with minus without phi | " + " | ".join(cells) + " |"]
    notes = [
        f"{describe_system(sys_settings)}; "
        f"{'QUICK (tiny sizes, first ' + str(a.steps) + ' samples)' if quick else 'paper grid'}; level {a.level}, "
        f"{a.epochs} epochs; entry = accumulated eq. 3 cost, or the crash / envelope reason and time.",
        "Table 2 layout (hidden / horizon/update):\n\n" + "\n".join(lines) + "\n",
        (f"paper (FlightLab): SDRE alone {PAPER_SDRE}; MPNC 6.21-10.78; shape to compare, not digits." if heli
         else "paper_cost: the paper flew the helicopter only (n/a here)."),
        f"seeds: each MPNC entry = cost mean +/- sd over seeds 0..{a.seeds - 1} (network initialized by "
        f"PRNGKey(i); one vmapped program), crashed seeds counted (their cost covers only the samples before the "
        f"crash); cost, crashed, seconds, compile_s, update_p95_s: one chunked, timed flight of seed 0.",
        "CPU shared with other sessions: timings are noisy; load average is recorded in each row's machine.",
    ]
    if phi_lines:
        notes.insert(2, "cost-to-go paired over the seeds neither crashed on: with minus without phi, mean "
                        "[95 % t interval], * = the interval excludes 0:\n\n" + "\n".join(phi_lines) + "\n")
    columns = ["controller", "hidden", "horizon", "update", "cost_to_go", "status", "entry", "n_seeds", "cost_mean",
               "cost_sd", "cost_min", "cost_max", "n_crashed", "phi_diff", "paper_cost", "seconds", "compile_s",
               "update_p95_s"]
    return {"rows": rows, "columns": columns, "notes": notes}
