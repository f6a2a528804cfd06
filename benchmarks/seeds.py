"""MPNC flights over several network seeds as one vmapped program, and their statistics (issue 13).

Seed ``i`` is the flight whose PRNG key is ``jax.random.PRNGKey(i)`` (the key
:func:`mpnc_jax.flight.fly` gives the controller's ``init``: for MPNC the network's
initial weights), ``i = 0 .. n - 1``; seed 0 is the flight the single-seed
benchmarks flew (``benchmarks.mpnc.mpnc_flight(seed=0)``). All seeds fly the same
plant, task and initial state; only the network initialization differs.

The ``n`` flights are one compiled program: ``jit(vmap(fly_scan + metrics))`` over
the ``(n, 2)`` key array (scalars out, no trajectories). It runs on this process's
default device only, so processes of a distributed grid keep flying their own rows.

Statistics (:mod:`mpnc_jax.stats`): a row's costs are summarized over all its seeds
(crashed ones included, their cost covering only the samples before the crash, and
counted in ``n_crashed``); two rows are compared by paired differences over the
seeds neither crashed on (:func:`compare`).
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import stats
from mpnc_jax.compile import aot, jit
from mpnc_jax.flight import crash_reason, fly_scan, metrics

DEFAULT_SEEDS = 8
QUICK_SEEDS = 2


def check_seeds(n, prog: str) -> int:
    """``n`` as an int >= 1, else ``SystemExit`` with a one-line error naming ``prog``."""
    try:
        v = int(n)
    except (TypeError, ValueError):
        v = None
    if v is None or v < 1 or v != n:
        raise SystemExit(f"{prog}: error: --seeds must be an integer >= 1, got {n!r}")
    return v


def add_seed_options(p, quick: bool):
    """``--seeds N`` (default 8; quick 2) on an argparse parser."""
    p.add_argument("--seeds", type=int, default=QUICK_SEEDS if quick else DEFAULT_SEEDS, metavar="N",
                   help=f"network seeds per MPNC row, flown as one vmapped program (PRNGKey(0) .. "
                        f"PRNGKey(N-1); default {DEFAULT_SEEDS}, quick {QUICK_SEEDS})")
    return p


def seed_keys(n: int) -> jax.Array:
    """``(n, 2)`` uint32 keys: row ``i`` is ``jax.random.PRNGKey(i)``."""
    return jnp.stack([jax.random.PRNGKey(i) for i in range(int(n))])


def _one_seed(spec, s0, key) -> dict:
    recs, pinfo, final = fly_scan(spec, s0, key)
    out = metrics(recs, final, spec.model.dt, spec.model, spec.task)
    if isinstance(pinfo, dict) and "train_ok" in pinfo:
        out["epochs_skipped"] = jnp.sum(~pinfo["train_ok"]).astype(jnp.int32)
    return out


#: ``(spec, s0 (n_state,), keys (n, 2)) -> dict of (n,) arrays``: one compiled program for all seeds.
fly_seeds_jit = jit(jax.vmap(_one_seed, in_axes=(None, None, 0)))


def fly_seeds(spec, s0, n_seeds: int) -> dict:
    """Fly ``spec`` from ``s0 (truth.n_state,)`` once per seed ``0 .. n_seeds - 1``, as one program.

    Returns numpy per-seed arrays ``(n_seeds,)`` of :func:`mpnc_jax.flight.metrics`
    (``cost``, ``crash_code``, ``crash_step``, ``scored_steps``, ...; ``epochs_skipped``
    for MPNC) plus ``wall_s`` (run, compile excluded), ``compile_s`` (0 when compiled
    before in this process) and ``mem_mb`` (XLA's memory analysis of the program:
    arguments + outputs + temporaries, MiB; NaN where unavailable).
    """
    keys = seed_keys(n_seeds)
    s0 = jnp.asarray(s0)
    compiled, comp = aot(fly_seeds_jit, spec, s0, keys)
    t0 = time.perf_counter()
    out = jax.device_get(jax.block_until_ready(compiled(spec, s0, keys)))
    wall = time.perf_counter() - t0
    res = {k: np.asarray(v) for k, v in out.items()}
    try:
        m = compiled.memory_analysis()
        mem = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
               - getattr(m, "alias_size_in_bytes", 0)) / 2.0 ** 20
    except Exception:   # noqa: BLE001 - a backend without memory analysis
        mem = float("nan")
    res.update(wall_s=wall, compile_s=comp, mem_mb=float(mem))
    return res


def seed_row(per_seed: dict, dt: float, reasons=None) -> dict:
    """Row fields of a :func:`fly_seeds` result (JSON-able).

    ``n_seeds``, ``seeds`` (list), ``costs`` (per seed, list), ``cost_mean``, ``cost_sd``
    (ddof 1; NaN for one seed), ``cost_min``, ``cost_max``, ``n_crashed``,
    ``crashed_seeds`` with ``crash_reasons`` and ``crash_times_s`` (per crashed seed),
    ``survivors_cost_mean`` (seeds that did not crash; NaN if none),
    ``epochs_skipped_total``, ``seeds_wall_s``, ``seeds_compile_s``, ``seeds_mem_mb``.
    """
    costs = np.asarray(per_seed["cost"], dtype=float)
    codes = np.asarray(per_seed["crash_code"])
    n = int(costs.size)
    s = stats.summary(costs)
    crashed = [int(i) for i in np.flatnonzero(codes != 0)]
    alive = costs[codes == 0]
    out = {
        "n_seeds": n, "seeds": list(range(n)), "costs": [float(c) for c in costs],
        "cost_mean": s["mean"], "cost_sd": s["sd"], "cost_min": s["min"], "cost_max": s["max"],
        "n_crashed": len(crashed), "crashed_seeds": crashed,
        "crash_reasons": [crash_reason(int(codes[i]), reasons) for i in crashed],
        "crash_times_s": [float(per_seed["crash_step"][i]) * dt for i in crashed],
        "survivors_cost_mean": float(alive.mean()) if alive.size else float("nan"),
        "seeds_wall_s": float(per_seed["wall_s"]), "seeds_compile_s": float(per_seed["compile_s"]),
        "seeds_mem_mb": float(per_seed["mem_mb"]) if np.isfinite(per_seed["mem_mb"]) else None,
    }
    if "epochs_skipped" in per_seed:
        out["epochs_skipped_total"] = int(np.sum(per_seed["epochs_skipped"]))
    if n == 1:
        out["cost_sd"] = None   # one seed has no spread (None, not NaN: a NaN would mark the row non-finite)
    if not alive.size:
        out["survivors_cost_mean"] = None
    return out


def mpnc_seeds(sc, *, level, hidden, horizon, update, epochs, n_seeds: int, cost_to_go: bool = True,
               alpha: float = 0.7, steps: int | None = None, optimizer=None) -> dict:
    """The :func:`seed_row` fields of one MPNC configuration of scenario ``sc`` flown over ``n_seeds`` seeds
    (``optimizer``: an :class:`~mpnc_jax.mpnc.optim.Optimizer`; None: the scenario's)."""
    from mpnc_jax.scenario import flight_spec, make_controller

    ctrl = make_controller("mpnc", sc, level=level, hidden=hidden, horizon=horizon, update=update, epochs=epochs,
                           alpha=alpha, cost_to_go=cost_to_go, optimizer=optimizer)
    spec = flight_spec(sc, ctrl, None if steps is None else min(int(steps), sc.n_steps))
    res = fly_seeds(spec, sc.s0, n_seeds)
    return seed_row(res, float(sc.model.dt), getattr(sc.monitor, "reasons", None))


def compare(row: dict, ref: dict, level: float = 0.95) -> dict:
    """Paired difference ``row - ref`` of two seed rows over the seeds both flew and neither crashed on.

    Returns :func:`mpnc_jax.stats.paired_difference`'s fields prefixed ``diff_`` (``diff_mean``,
    ``diff_ci_low``, ``diff_ci_high``, ``diff_significant``, ``diff_p_value``, ``diff_rel``, ...) and
    ``diff_n_pairs``; with fewer than 2 such seeds only ``diff_n_pairs`` and ``diff_note``.
    """
    a = dict(zip(row.get("seeds", []), row.get("costs", [])))
    b = dict(zip(ref.get("seeds", []), ref.get("costs", [])))
    bad = set(row.get("crashed_seeds", [])) | set(ref.get("crashed_seeds", []))
    common = sorted(k for k in a if k in b and k not in bad)
    out = {"diff_n_pairs": len(common)}
    if len(common) < 2:
        out["diff_note"] = "fewer than 2 seeds flown by both rows without a crash: no interval"
        return out
    d = stats.paired_difference([a[k] for k in common], [b[k] for k in common], level)
    out.update({"diff_mean": d["mean_diff"], "diff_sd": d["sd_diff"], "diff_ci_low": d["ci_low"],
                "diff_ci_high": d["ci_high"], "diff_significant": d["significant"], "diff_p_value": d["p_value"],
                "diff_rel": d["rel_mean_diff"]})
    return out


def fmt_mean_sd(row: dict) -> str:
    """``574.2 +/- 6.1 (n=8)``, with ``, k crashed`` when any seed crashed."""
    if row.get("cost_mean") is None:
        return "-"
    sd = row.get("cost_sd")
    txt = f"{row['cost_mean']:.4g}" + (f" +/- {sd:.2g}" if sd is not None else "") + f" (n={row['n_seeds']}"
    if row.get("n_crashed"):
        txt += f", {row['n_crashed']} crashed"
    return txt + ")"


def fmt_diff(row: dict) -> str:
    """``+3.1 [+0.4, +5.8] *`` (mean difference, 95 % interval, ``*`` when it excludes 0)."""
    if "diff_mean" not in row:
        return row.get("diff_note", "-") if row.get("diff_n_pairs") is not None else "-"
    star = " *" if row["diff_significant"] else ""
    return f"{row['diff_mean']:+.3g} [{row['diff_ci_low']:+.3g}, {row['diff_ci_high']:+.3g}]{star}"
