"""Monte-Carlo flights: a vmapped, sharded batch of disturbed closed-loop flights.

Flight ``i`` of a run is a pure function of ``fold_in(PRNGKey(seed), i)`` (so it
does not depend on ``n``, the chunk size or the device count). Its key draws

* a parameter perturbation (:mod:`mpnc_jax.systems.helicopter.uncertainty`) at
  the run's ``uncertainty`` scale, applied to the truth plant only;
* the turbulence key and the stationary initial Dryden filter state
  (:mod:`mpnc_jax.systems.helicopter.wind`);

and the truth plant is a :class:`DisturbedHelicopter`; the controller's design
model is the nominal hover plant (it knows neither). Every flight starts in the
nominal hover trim at the path start, flies the paper's test path and is scored
like :func:`mpnc_jax.flight.flight_metrics` (the reductions run inside the
compiled program so a batch returns scalars, not trajectories). A flight that
goes non-finite or leaves the envelope is recorded as crashed with its code and
reason (the crash monitor's), never dropped.

Controllers (``MC_CONTROLLERS``): ``lq``, ``lq-heading``, ``sdre``; ``mpnc``
(online retraining as in the paper: expensive, use a small ``n``);
``mpnc-frozen``: MPNC weights trained by one *nominal* MPNC flight (no wind, no
perturbation) and then frozen: act-only, eq. 5 with those weights.

Batches run in chunks of ``chunk`` flights (one compiled program, a Python loop
over chunks: bounded memory), each chunk sharded over the mesh's devices
(:mod:`mpnc_jax.sharding`; see there for multi-host launch).
"""
from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.flight import FlightSpec, fly, fly_scan
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.progress import Progress
from mpnc_jax.sharding import batch_map
from mpnc_jax.systems.envelope import CRASH_REASONS, CrashMonitor
from mpnc_jax.systems.helicopter import uncertainty as unc
from mpnc_jax.systems.helicopter.disturbed import DisturbedHelicopter, TruthSliceController
from mpnc_jax.systems.helicopter.plant import HelicopterPlant
from mpnc_jax.systems.helicopter.wind import WIND_LEVELS, WindModel, wind_model

MC_CONTROLLERS = ("lq", "lq-heading", "sdre", "mpnc-frozen", "mpnc")
METRICS = ("crash_code", "crash_step", "cost", "rms_position_error_ft", "max_position_error_ft",
           "control_effort", "saturation_time_s", "scored_steps")


class FrozenMPNCController(Controller):
    """MPNC acting with frozen weights: ``state`` is a trained TrainState; ``plan`` does nothing."""

    mpnc: Any
    state: Any

    def init(self, plant, task, s0, key):
        return self.state

    def act(self, plant, task, state, s, k):
        return self.mpnc.act(plant, task, state, s, k)


class MCSetup(pytree.PyTreeNode):
    """Everything a flight shares with the rest of its batch (replicated on every device)."""

    plant: HelicopterPlant
    controller: Any
    task: Any
    weights: CostWeights
    monitor: CrashMonitor
    wind: WindModel
    scale: jax.Array
    sigma: unc.Perturbation
    s0: jax.Array
    ctrl_key: jax.Array
    n_steps: int = pytree.field(pytree_node=False)
    path_every: int = pytree.field(pytree_node=False, default=5)
    truncate: float = pytree.field(pytree_node=False, default=2.0)


def summarize(recs, final, dt: float, u_limits) -> dict:
    """In-graph per-flight metrics (same definitions as :func:`mpnc_jax.flight.flight_metrics`).

    ``saturation_time_s``: scored time with any commanded control at its limit.
    ``rms``/``max_position_error_ft`` are NaN when no sample was scored.
    """
    scored = recs.scored
    n = jnp.sum(scored)
    pe = jnp.sqrt(jnp.sum(recs.e[:, 9:12] ** 2, axis=1))
    pe = jnp.where(scored, pe, 0.0)
    rms = jnp.where(n > 0, jnp.sqrt(jnp.sum(pe**2) / jnp.maximum(n, 1)), jnp.nan)
    mx = jnp.where(n > 0, jnp.max(pe), jnp.nan)
    effort = jnp.sum(jnp.where(scored[:, None], recs.u, 0.0) ** 2) * dt
    at_limit = jnp.any(jnp.abs(recs.c) >= (u_limits * (1.0 - 1e-9))[None, :], axis=1) & scored
    return {"crash_code": final.code, "crash_step": final.crash_step, "cost": jnp.sum(recs.cost),
            "rms_position_error_ft": rms, "max_position_error_ft": mx, "control_effort": effort,
            "saturation_time_s": jnp.sum(at_limit) * dt, "scored_steps": n.astype(jnp.int32)}


def one_flight(setup: MCSetup, key: jax.Array) -> dict:
    """One disturbed flight from its key: metrics, perturbation and the decimated NED path."""
    k_pert, k_turb, k_init = jax.random.split(key, 3)
    pert = unc.sample(k_pert, setup.scale, setup.sigma, setup.truncate)
    params = unc.apply(setup.plant.params, pert)
    truth = DisturbedHelicopter(nominal=setup.plant, params=params, wind=setup.wind, key=k_turb)
    s0 = truth.initial_state(setup.s0, k_init)
    spec = FlightSpec(truth=truth, model=setup.plant, controller=setup.controller, task=setup.task,
                      weights=setup.weights, monitor=setup.monitor, n_steps=setup.n_steps)
    recs, _, final = fly_scan(spec, s0, setup.ctrl_key)
    out = summarize(recs, final, setup.plant.dt, setup.plant.u_limits)
    path = jnp.where(recs.scored[:, None], recs.x[:, 9:12], jnp.nan)[:: setup.path_every]
    out["path_ned_ft"] = path
    out["perturbation"] = pert
    return out


def flight_keys(seed: int, start: int, stop: int) -> np.ndarray:
    """Raw keys (stop - start, 2) of flights ``start..stop-1``: ``fold_in(PRNGKey(seed), i)``."""
    base = jax.random.PRNGKey(int(seed))
    return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, stop, dtype=jnp.uint32)))


def _check_inputs(controller_name, n, wind, uncertainty_scale, chunk):
    if controller_name not in MC_CONTROLLERS:
        raise ValueError(f"unknown controller {controller_name!r}; choose from {', '.join(MC_CONTROLLERS)}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk <= 0):
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if chunk is not None and chunk > n:
        raise ValueError(f"chunk ({chunk}) must not exceed n ({n})")
    if not isinstance(wind, WindModel) and wind not in WIND_LEVELS:
        raise ValueError(f"unknown wind level {wind!r}; choose from {', '.join(WIND_LEVELS)}")
    if not isinstance(uncertainty_scale, (int, float, np.floating, np.integer)) or not math.isfinite(uncertainty_scale):
        raise ValueError(f"uncertainty scale must be a finite number, got {uncertainty_scale!r}")
    unc.check_scale(float(uncertainty_scale))


def train_frozen_mpnc(sc, n_steps: int, seed: int = 0, progress: bool = False, **mpnc_options) -> FrozenMPNCController:
    """One nominal MPNC flight (no wind, nominal plant) -> an act-only controller with its final weights."""
    from mpnc_jax.scenarios import make_controller

    ctrl = make_controller("mpnc", sc, **mpnc_options)
    spec = FlightSpec(truth=sc.plant, model=sc.plant, controller=ctrl, task=sc.task, weights=sc.weights,
                      monitor=sc.monitor, n_steps=int(n_steps))
    res = fly(spec, sc.s0, jax.random.PRNGKey(int(seed)), progress="mpnc (nominal training)" if progress else False,
              jit_whole=False)
    return FrozenMPNCController(mpnc=ctrl, state=res.final.cstate)


class MonteCarloResult(NamedTuple):
    rows: list  # per flight: dict of metrics, crash reason, perturbation
    paths: np.ndarray  # (n, T', 3) NED positions, ft, every path_every samples (NaN after a crash)
    summary: dict
    wall_seconds: float


def summary_stats(rows: list) -> dict:
    """Crash rate and cost / error distribution over a list of per-flight rows."""
    crashed = np.asarray([r["crashed"] for r in rows])
    cost = np.asarray([r["cost"] for r in rows])
    err = np.asarray([r["rms_position_error_ft"] for r in rows])
    ok = ~crashed
    pct = lambda a: {f"p{q}": float(np.percentile(a, q)) for q in (5, 50, 95)} if a.size else {}  # noqa: E731
    reasons = {}
    for r in rows:
        if r["crashed"]:
            reasons[r["crash_reason"]] = reasons.get(r["crash_reason"], 0) + 1
    return {"n": len(rows), "crash_rate": float(crashed.mean()), "crash_reasons": reasons,
            "cost_all": {"mean": float(np.mean(cost)), **pct(cost)},
            "cost_survivors": {"mean": float(np.mean(cost[ok])) if ok.any() else float("nan"), **pct(cost[ok])},
            "rms_position_error_ft_survivors": pct(err[ok])}


def run_montecarlo(controller_name: str, n: int, wind="none", uncertainty: float = 0.0, seed: int = 0,
                   chunk: int | None = None, mesh=None, *, scenario=None, speed: float = 20.0,
                   n_steps: int | None = None, mpnc_options: dict | None = None, frozen=None,
                   progress: bool = False, path_every: int = 5) -> MonteCarloResult:
    """Fly ``n`` disturbed flights of ``controller_name`` and return per-flight metrics.

    Args:
      controller_name: one of ``MC_CONTROLLERS``.
      n: number of flights (> 0).  wind: a level in ``WIND_LEVELS`` or a :class:`WindModel`.
      uncertainty: parameter-uncertainty scale (0 = nominal truth parameters).
      seed: run seed (flight ``i`` uses ``fold_in(PRNGKey(seed), i)``; also the controller's
        init key, e.g. the MPNC network initialization, shared by all flights).
      chunk: flights per compiled call (default: all ``n``); ``1 <= chunk <= n``.
      mesh: ``jax.sharding.Mesh`` with axis ``"batch"`` (default: all devices).
      scenario: a :class:`mpnc_jax.scenarios.HelicopterScenario` (default: ``helicopter_scenario(speed)``).
      n_steps: samples per flight (default: the whole test path).
      mpnc_options: options of :func:`mpnc_jax.scenarios.helicopter_mpnc` (mpnc, mpnc-frozen).
      frozen: a trained :class:`FrozenMPNCController` to reuse (mpnc-frozen; default: train one).
    """
    _check_inputs(controller_name, n, wind, uncertainty, chunk)
    from mpnc_jax.scenarios import helicopter_scenario, make_controller

    sc = helicopter_scenario(speed) if scenario is None else scenario
    unc.check_servo_integrable(sc.plant.params, float(uncertainty))
    n_steps = sc.n_steps if n_steps is None else int(n_steps)
    if n_steps <= 0:
        raise ValueError(f"n_steps must be positive, got {n_steps}")
    mpnc_options = dict(mpnc_options or {})
    if controller_name == "mpnc-frozen":
        ctrl = frozen if frozen is not None else train_frozen_mpnc(sc, n_steps, seed, progress, **mpnc_options)
    elif controller_name == "mpnc":
        ctrl = make_controller("mpnc", sc, **mpnc_options)
    else:
        ctrl = make_controller(controller_name, sc)
    wm = wind if isinstance(wind, WindModel) else wind_model(wind, altitude_ft=-float(sc.s0[11]),
                                                             airspeed_ftps=float(sc.task.path.speed), dt=sc.plant.dt)
    setup = MCSetup(plant=sc.plant, controller=TruthSliceController.wrap(ctrl), task=sc.task, weights=sc.weights,
                    monitor=sc.monitor, wind=wm, scale=jnp.asarray(float(uncertainty)), sigma=unc.SIGMA,
                    s0=sc.s0, ctrl_key=jax.random.PRNGKey(int(seed)), n_steps=n_steps, path_every=int(path_every))
    M = n if chunk is None else int(chunk)
    bar = Progress(-(-n // M), desc=f"montecarlo {controller_name}", enabled=progress)
    outs = []
    t0 = time.perf_counter()
    for start in range(0, n, M):
        stop = min(start + M, n)
        out = batch_map(one_flight, setup, flight_keys(seed, start, stop), mesh, pad_to=M)
        outs.append(out)
        bar.update(1, crashed=int(np.sum(out["crash_code"] != 0)))
    bar.close()
    wall = time.perf_counter() - t0
    cat = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *outs)
    dt = float(sc.plant.dt)
    rows = []
    for i in range(n):
        code = int(cat["crash_code"][i])
        r = {"flight": i, "controller": controller_name, "wind": wind if isinstance(wind, str) else "custom",
             "uncertainty": float(uncertainty), "seed": int(seed)}
        for m in METRICS:
            v = cat[m][i]
            r[m] = int(v) if m in ("crash_code", "crash_step", "scored_steps") else float(v)
        r["crashed"] = code != 0
        r["crash_reason"] = CRASH_REASONS[code] if code else None
        r["crash_time_s"] = r["crash_step"] * dt if code else None
        for f in unc.MULTIPLIERS + unc.OFFSETS:
            r[f"pert_{f}"] = float(getattr(cat["perturbation"], f)[i])
        rows.append(r)
    return MonteCarloResult(rows, cat["path_ned_ft"], summary_stats(rows), wall)



def write_outputs(out_dir: str, results: dict, meta: dict | None = None, waypoints=None) -> list[str]:
    """Write ``montecarlo.json`` (meta, summaries, rows), ``montecarlo.csv`` (rows) and plots.

    ``results``: wind level -> :class:`MonteCarloResult`. Plots: ``mc_cost_hist.png``,
    ``mc_error_hist.png`` (survivors' rms position error), ``mc_crash_rate.png`` (crash
    rate against wind level), ``mc_paths.png`` (spaghetti plot, north-east plane, with the
    path's ``waypoints (W, 3)`` NED ft when given). The data files are written first;
    a plot that fails is reported as a warning on stderr and the rest is kept.
    Figures are built without pyplot (no matplotlib backend is selected or changed).
    """
    import csv
    import json
    import os
    import sys

    os.makedirs(out_dir, exist_ok=True)
    rows = [r for res in results.values() for r in res.rows]
    files = []
    p = os.path.join(out_dir, "montecarlo.json")
    with open(p, "w") as fh:
        json.dump({"meta": meta or {}, "summary": {w: r.summary for w, r in results.items()},
                   "wall_seconds": {w: r.wall_seconds for w, r in results.items()}, "rows": rows}, fh, indent=2)
    files.append(p)
    p = os.path.join(out_dir, "montecarlo.csv")
    with open(p, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    files.append(p)
    try:
        files += _write_plots(out_dir, results, waypoints)
    except Exception as err:  # noqa: BLE001 - plots must never cost the computed results
        print(f"mpnc_jax.montecarlo: warning: plots not written: {type(err).__name__}: {err}", file=sys.stderr)
    return files


def _write_plots(out_dir: str, results: dict, waypoints) -> list[str]:
    import os

    from matplotlib.figure import Figure

    files = []

    def subplots(figsize):
        fig = Figure(figsize=figsize)
        return fig, fig.add_subplot()

    def hist(key, fname, xlabel, survivors):
        fig, ax = subplots(figsize=(6, 4))
        for wl, res in results.items():
            v = np.asarray([r[key] for r in res.rows if not (survivors and r["crashed"])], dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=min(30, max(5, v.size // 3)), alpha=0.5, label=f"{wl} (n={v.size})")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("flights")
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
        else:
            ax.text(0.5, 0.5, "no flights", transform=ax.transAxes, ha="center")
        fig.tight_layout()
        fp = os.path.join(out_dir, fname)
        fig.savefig(fp, dpi=110)
        files.append(fp)

    hist("cost", "mc_cost_hist.png", "flight cost (eq. 3, all flights)", False)
    hist("rms_position_error_ft", "mc_error_hist.png", "rms position error, ft (survivors)", True)
    fig, ax = subplots(figsize=(5, 3.5))
    levels = list(results)
    ax.bar(levels, [100 * results[w].summary["crash_rate"] for w in levels])
    ax.set_ylabel("crash rate, %")
    ax.set_xlabel("wind level")
    fig.tight_layout()
    fp = os.path.join(out_dir, "mc_crash_rate.png")
    fig.savefig(fp, dpi=110)
    files.append(fp)
    fig, ax = subplots(figsize=(6, 6))
    for i, (wl, res) in enumerate(results.items()):
        for j, path in enumerate(res.paths[:200]):
            ax.plot(path[:, 1], path[:, 0], color=f"C{i}", lw=0.6, alpha=0.4, label=wl if j == 0 else None)
    if waypoints is not None:
        wp = np.asarray(waypoints)
        ax.plot(wp[:, 1], wp[:, 0], "k--o", lw=1.0, ms=4, label="waypoints")
    ax.set_xlabel("east, ft")
    ax.set_ylabel("north, ft")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fp = os.path.join(out_dir, "mc_paths.png")
    fig.savefig(fp, dpi=110)
    files.append(fp)
    return files
