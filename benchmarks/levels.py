"""Table 1 on our plant: cost, GFLOPs and wall time per simplification level, in one run.

For accurate and levels 1-4 at the paper's settings (200 neurons, horizon 25 /
update 5, 10 epochs) one MPNC flight each of a registered system (``--system NAME``,
default the helicopter on the 20 ft/s test path; the paper's columns only there)
(:func:`benchmarks.mpnc.mpnc_flight`), with each column also as a ratio to the
accurate level.

GFLOPs. XLA's HLO cost analysis of a compiled program counts the body of every
while loop once (``lax.scan`` and ``fori_loop`` lower to while loops), whatever
its trip count: for the update program (10 epochs x 25-step rollout + its
backward pass, with SDA Riccati iterations inside) that undercounts by orders of
magnitude; it is reported as ``xla_gflops_loops_once``. ``gflops`` is a
loop-aware count of the same programs (:func:`benchmarks._common.jaxpr_flops`):
the jaxpr of the update (``plan_chunk``) and of ``advance_chunk``, XLA's
per-operation conventions (dot = 2MNK, one flop per elementwise op or reduced
element, transcendentals separate), every scan body times its length, the
Riccati SDA ``while_loop`` times its measured median iteration count
(:func:`benchmarks.mpnc.sda_trips`), the costlier branch of a ``cond``; times the
number of updates and advances in the flight. The count is checked against XLA
on loop-free programs (``flops_check`` in the JSON): one derivative evaluation
(ours vs XLA's analysis of the unoptimized HLO, which counts each operation once;
the compiled HLO counts more because fusion duplicates cheap producers), and one
truth step (2 RK4 substeps = 8 derivative evaluations: ours vs 8 x one derivative).

Seeds (issue 13). Every level flies ``--seeds N`` network seeds (default 8, quick
2; seed i's key is ``PRNGKey(i)``) as one vmapped program (:mod:`benchmarks.seeds`):
the row reports ``n_seeds``, ``costs`` (per seed), ``cost_mean``, ``cost_sd``,
``cost_min``, ``cost_max``, ``n_crashed``. The timing, latency and flop columns
(``seconds``, ``compile_s``, ``gflops``, ...) and ``cost`` are those of one chunked
flight of seed 0 (:func:`benchmarks.mpnc.mpnc_flight`, as before), checked against
seed 0 of the batch (``seed0_rel_diff``). Levels are compared with the reference
level (``--reference``, default accurate, else the first level) by paired
differences over the seeds (``diff_*``: level minus reference, mean, 95 % t
interval, ``diff_significant`` when it excludes 0; seeds on which either crashed
are left out), and every pair of levels in a matrix in the notes.

Options: ``--system``, ``--speed``, ``--levels``, ``--steps``, ``--hidden``, ``--horizon``,
``--update``, ``--epochs`` (as for ``mpnc``), ``--seeds N``, ``--reference LEVEL``. With ``--out DIR``:
``DIR/levels.png`` (cost against time, ours and the paper's Table 1).
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp

from benchmarks._common import RowStore, describe_system, jaxpr_flops, load_scenario, xla_cost
from benchmarks.mpnc import mpnc_flight, sda_trips, settings_of
from benchmarks.seeds import add_seed_options, check_seeds, compare, fmt_diff, fmt_mean_sd, mpnc_seeds

#: The paper's Table 1 (200 neurons, 25/5; Pentium-3 750 MHz, MATLAB): cost, GFLOPs, seconds.
PAPER_TABLE1 = {
    "accurate": (5.85, 1060.0, 34 * 3600.0),
    "1": (6.15, 84.1, 3.5 * 3600.0),
    "2": (7.40, 84.0, 54 * 60.0),
    "3": (7.17, 13.7, 33 * 60.0),
    "4": (7.84, 7.22, 24 * 60.0),
}


def flops_check(sc) -> dict:
    """Check of the flop count on one truth step: our jaxpr count vs XLA's analyses.

    Any system: ``ours_step_flops`` (loop-aware jaxpr count), ``xla_step_flops``
    (compiled HLO, loops once) and ``xla_step_flops_unoptimized``. The helicopter
    also checks against one derivative evaluation (``mpnc_jax.systems.helicopter.truth``,
    loop-free): ours vs XLA's unoptimized HLO, and the hand estimate of one step
    (4 RK4 stages x substeps derivative evaluations); other systems report
    ``deriv_check = "skipped: helicopter only"``.
    """
    t = sc.truth
    u0 = jnp.zeros(t.n_u, sc.s0.dtype)
    lowered_step = jax.jit(t.step).lower(sc.s0, u0)
    xla_step = xla_cost(lowered_step.compile())
    ours_step = jaxpr_flops(jax.make_jaxpr(t.step)(sc.s0, u0))
    pre_step = lowered_step.cost_analysis() or {}
    out = {
        "xla_step_flops": xla_step["flops"], "xla_step_transcendentals": xla_step["transcendentals"],
        "xla_step_flops_unoptimized": float(pre_step.get("flops", float("nan"))),
        "ours_step_flops": ours_step["flops"], "ours_step_transcendentals": ours_step["transcendentals"],
        "ours_over_xla_step": ours_step["flops"] / xla_step["flops"],
    }
    if sc.name != "helicopter":
        out["deriv_check"] = "skipped: helicopter only"
        return out
    from mpnc_jax.systems.helicopter import truth

    c = t.u_trim + u0
    lowered = jax.jit(truth.deriv).lower(t.params, sc.s0, c)
    xla_deriv = xla_cost(lowered.compile())
    pre = lowered.cost_analysis() or {}
    xla_deriv_pre = float(pre.get("flops", float("nan")))
    ours_deriv = jaxpr_flops(jax.make_jaxpr(truth.deriv)(t.params, sc.s0, c))
    n_eval = 4 * t.params.n_substeps
    out.update({
        "n_derivative_evals_per_step": n_eval,
        "xla_deriv_flops": xla_deriv["flops"], "xla_deriv_flops_unoptimized": xla_deriv_pre,
        "ours_deriv_flops": ours_deriv["flops"],
        "hand_step_flops": n_eval * ours_deriv["flops"],
        "ours_over_xla_unoptimized_deriv": ours_deriv["flops"] / xla_deriv_pre,
    })
    return out


def flops_check_note(check: dict) -> str:
    """The note line of :func:`flops_check`."""
    if "ours_deriv_flops" not in check:
        return (f"flop-count check: one truth step, our jaxpr count {check['ours_step_flops']:.0f}, XLA compiled "
                f"{check['xla_step_flops']:.0f}, XLA unoptimized {check['xla_step_flops_unoptimized']:.0f} (XLA "
                f"counts a loop body once); derivative check {check['deriv_check']}.")
    return (
        f"flop-count check (loop-free): one derivative evaluation, our jaxpr count "
        f"{check['ours_deriv_flops']:.0f} vs XLA on the unoptimized HLO {check['xla_deriv_flops_unoptimized']:.0f} "
        f"(ratio {check['ours_over_xla_unoptimized_deriv']:.3f}) and on the compiled HLO "
        f"{check['xla_deriv_flops']:.0f} (fusion duplicates elementwise producers into several consumers, so the "
        f"compiled count is higher); one truth step: ours {check['ours_step_flops']:.0f}, hand estimate "
        f"{check['n_derivative_evals_per_step']} derivative evaluations x {check['ours_deriv_flops']:.0f} = "
        f"{check['hand_step_flops']:.0f} (+ the RK4 combinations and the quasi-steady tail inflow), XLA compiled "
        f"{check['xla_step_flops']:.0f}.")


def plot(rows, path) -> None:
    from matplotlib.figure import Figure   # no pyplot: no matplotlib backend is selected or changed

    ok = [r for r in rows if r.get("status") == "ok"]
    acc = next((r for r in ok if r["level"] == "accurate"), None)
    fig = Figure(figsize=(15, 4.4))
    ax = fig.subplots(1, 3)
    for r in ok:
        sd = r.get("cost_sd") or 0.0
        ax[0].errorbar([r["seconds"]], [r["cost_mean"]], yerr=[[r["cost_mean"] - r["cost_min"]],
                                                               [r["cost_max"] - r["cost_mean"]]],
                       fmt="none", ecolor="C0", alpha=0.4)
        ax[0].errorbar([r["seconds"]], [r["cost_mean"]], yerr=[sd], fmt="o", color="C0", capsize=3)
        ax[0].annotate(r["level"], (r["seconds"], r["cost_mean"]), textcoords="offset points", xytext=(4, 4))
    n = ok[0]["n_seeds"] if ok else 0
    ax[0].set(xscale="log", xlabel="flight wall time [s] (ours, seed 0)",
              ylabel=f"accumulated cost (ours, eq. 3): mean +/- sd, min-max over {n} seeds",
              title="mpnc_jax, this machine")
    for lv, (c, _g, t) in PAPER_TABLE1.items():
        ax[1].scatter(t / 60.0, c, color="C1", marker="s")
        ax[1].annotate(lv, (t / 60.0, c), textcoords="offset points", xytext=(4, 4))
    ax[1].set(xscale="log", xlabel="simulation time [min] (paper)", ylabel="cost (paper)",
              title="Wan & Bogdanov Table 1 (FlightLab, MATLAB)")
    pa = PAPER_TABLE1["accurate"]
    for lv, (c, _g, t) in PAPER_TABLE1.items():
        ax[2].scatter(t / pa[2], c / pa[0], color="C1", marker="s", label="paper" if lv == "accurate" else None)
        ax[2].annotate(lv, (t / pa[2], c / pa[0]), textcoords="offset points", xytext=(4, -10), color="C1")
    if acc is not None and acc["seconds"] > 0 and acc["cost_mean"] > 0:
        for r in ok:
            xs, ys = r["seconds"] / acc["seconds"], r["cost_mean"] / acc["cost_mean"]
            ax[2].scatter(xs, ys, color="C0", label="ours" if r["level"] == "accurate" else None)
            ax[2].annotate(r["level"], (xs, ys), textcoords="offset points", xytext=(4, 4), color="C0")
    ax[2].set(xscale="log", xlabel="time / time(accurate)", ylabel="cost / cost(accurate)",
              title="both, normalized to the accurate level")
    ax[2].legend()
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def options(quick: bool = False):
    """The same options as ``python -m benchmarks mpnc``."""
    from benchmarks.mpnc import options as mpnc_options

    p = mpnc_options(quick, prog="levels")
    add_seed_options(p, quick)
    p.add_argument("--reference", default=None, metavar="LEVEL",
                   help="level the others are compared with by paired differences over the seeds "
                        "(default accurate if flown, else the first of --levels)")
    return p


def parse_options(argv, quick: bool):
    """Parsed options; bad values (``--seeds 0``, an unknown level or reference) exit with one line, before any work."""
    from benchmarks.mpnc import LEVEL_NAMES

    a = options(quick).parse_args(list(argv or []))
    a.levels = [s.strip() for s in a.levels.split(",") if s.strip()]
    a.seeds = check_seeds(a.seeds, "python -m benchmarks levels")
    bad = [lv for lv in a.levels if lv not in LEVEL_NAMES]
    if bad or not a.levels:
        raise SystemExit(f"python -m benchmarks levels: error: --levels: unknown level(s) {bad or a.levels!r}; "
                         f"choose from {','.join(LEVEL_NAMES)}")
    if a.reference is None:
        a.reference = "accurate" if "accurate" in a.levels else a.levels[0]
    elif a.reference not in a.levels:
        raise SystemExit(f"python -m benchmarks levels: error: --reference {a.reference!r} is not one of --levels "
                         f"{','.join(a.levels)}")
    return a


def level_row(sc, lv, a, trips) -> dict:
    """One level: the timed chunked flight of seed 0 and the vmapped flights of seeds 0 .. N-1."""
    row = mpnc_flight(sc, level=lv, hidden=a.hidden, horizon=a.horizon, update=a.update, epochs=a.epochs,
                      steps=a.steps, progress=f"levels {lv}", flops=True, while_trips=trips)
    seeds = mpnc_seeds(sc, level=lv, hidden=a.hidden, horizon=a.horizon, update=a.update, epochs=a.epochs,
                       n_seeds=a.seeds, steps=a.steps)
    c0 = seeds["costs"][0]
    row["seed0_rel_diff"] = abs(row["cost"] - c0) / max(abs(c0), 1e-300)
    return {**row, **seeds}


def _pair_matrix(rows, alpha: float = 0.05) -> str:
    """Markdown matrix of paired mean differences (row level minus column level) with 95 % t intervals.

    ``*``: the interval excludes 0 (p < ``alpha`` for that one comparison); ``**``: also
    significant after Bonferroni over the ``k = n (n - 1) / 2`` pairs of the matrix
    (p < ``alpha / k``), the reading to use when asking whether *any* two levels differ.
    """
    ok = [r for r in rows if r.get("status") == "ok" and r.get("n_seeds", 0) >= 2]
    if len(ok) < 2:
        return ""
    k = len(ok) * (len(ok) - 1) // 2
    lines = ["| row - column | " + " | ".join(r["level"] for r in ok) + " |", "|---|" + "---|" * len(ok)]
    for r in ok:
        cells = []
        for c in ok:
            if c is r:
                cells.append("")
                continue
            d = compare(r, c)
            cells.append(fmt_diff(d) + ("*" if d.get("diff_p_value", 1.0) < alpha / k else ""))
        lines.append(f"| {r['level']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run(quick: bool = False, out=None, argv=()) -> dict:
    a = parse_options(argv, quick)
    _, sc, sys_settings = load_scenario(a.system, a.speed)
    check = flops_check(sc)
    trips = sda_trips(sc)
    settings = {**settings_of(a, sys_settings), "seeds": a.seeds}
    heli = sc.name == "helicopter"
    store = RowStore(out, "levels", progress_desc="levels", total=len(a.levels))
    rows = []
    for lv in a.levels:
        key = f"level={lv}|" + "|".join(f"{k}={v}" for k, v in settings.items())
        rows.append(store.run(key, {"level": lv, **settings}, lambda lv=lv: level_row(sc, lv, a, trips)))
    store.close()
    acc = next((r for r in rows if r["level"] == "accurate" and r["status"] == "ok"), None)
    ref = next((r for r in rows if r["level"] == a.reference and r["status"] == "ok"), None)
    for r in rows:
        r["reference"] = a.reference
        if ref is not None and r["status"] == "ok":
            r.update(compare(r, ref) if r is not ref else {"diff_n_pairs": r["n_seeds"]})
            r["diff"] = "reference" if r is ref else fmt_diff(r)
            r["cost_mean_sd"] = fmt_mean_sd(r)
        paper = PAPER_TABLE1.get(r["level"]) if heli else None   # the paper flew the helicopter
        if paper:
            r["paper_cost"], r["paper_gflops"], r["paper_seconds"] = paper
            pa = PAPER_TABLE1["accurate"]
            r["paper_cost_ratio"], r["paper_gflops_ratio"], r["paper_seconds_ratio"] = (
                paper[0] / pa[0], paper[1] / pa[1], paper[2] / pa[2])
        if acc is not None and r["status"] == "ok":
            r["cost_ratio"] = r["cost_mean"] / acc["cost_mean"]
            r["gflops_ratio"] = r["gflops"] / acc["gflops"]
            r["seconds_ratio"] = r["seconds"] / acc["seconds"]
    notes = [
        f"{describe_system(sys_settings)}; settings: {settings}; {'QUICK (tiny sizes, not the paper settings)' if quick else 'paper settings'}",
        flops_check_note(check),
        f"gflops: loop-aware count of the update and advance programs x calls; Riccati SDA while loops "
        f"taken at the measured median of {trips:g} iterations; xla_gflops_loops_once: XLA's cost analysis "
        f"of the same compiled programs (every loop body counted once), shown to make the undercount visible.",
        f"seeds: every level flew seeds 0..{a.seeds - 1} (PRNGKey(i) initializes the network) as one vmapped "
        f"program; cost_mean/sd/min/max over them (sd with ddof 1), n_crashed counts crashed seeds (their cost "
        f"covers only the samples before the crash); cost_ratio = cost_mean / accurate's cost_mean.",
        f"diff: level minus reference level {a.reference}, paired over the seeds neither crashed on: mean "
        f"[95 % t interval]; * = the interval excludes 0 (a significant difference at the 5 % level).",
        "seconds, compile_s, gflops, cost: one chunked, timed flight of seed 0 (seed0_rel_diff: its cost against "
        "seed 0 of the vmapped batch); the paper's 'time' is its whole simulation run; ratios are to the "
        "accurate level of this same run.",
        "CPU shared with other sessions: timings are noisy; load average is recorded in each row's machine.",
    ]
    if out:
        path = os.path.join(out, "levels.png")
        try:
            plot(rows, path)
            notes.append(f"plot: {path}")
        except Exception as exc:   # noqa: BLE001 - a plot failure must not lose the table
            notes.append(f"plot failed: {type(exc).__name__}: {exc}")
    matrix = _pair_matrix(rows)
    if matrix:
        n_ok = matrix.count("\n") - 1
        notes.append("paired differences between every two levels (row minus column; mean [95 % t interval]; "
                     "* = the interval excludes 0; ** = also significant after Bonferroni over the "
                     f"{n_ok * (n_ok - 1) // 2} pairs, p < {0.05 / max(n_ok * (n_ok - 1) // 2, 1):.2g}):\n\n"
                     + matrix + "\n")
    columns = ["level", "status", "n_seeds", "cost_mean", "cost_sd", "cost_min", "cost_max", "n_crashed", "diff",
               "cost_ratio", "gflops", "gflops_ratio", "seconds", "seconds_ratio", "compile_s", "seeds_wall_s",
               "seeds_compile_s", "xla_gflops_loops_once", "paper_cost", "paper_gflops", "paper_seconds"]
    return {"rows": rows, "columns": columns, "notes": notes, "settings": settings, "flops_check": check,
            "sda_trips": trips}
