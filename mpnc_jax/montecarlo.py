"""Monte-Carlo flights: a vmapped, sharded batch of perturbed closed-loop flights, any plant.

Flight ``i`` of a run is a pure function of ``fold_in(PRNGKey(seed), i)`` (so it
does not depend on ``n``, the chunk size or the device count). A
:class:`Perturbation` turns that key into the flight's truth plant and initial
truth state (the helicopter's draws parameter uncertainty and Dryden turbulence,
``mpnc_jax.systems.helicopter.disturbed.HelicopterPerturbation``); the controller's
model is the scenario's nominal one (it knows none of it). Every flight is scored
by :func:`mpnc_jax.flight.metrics` inside the compiled program (a batch returns
scalars, not trajectories), the same definitions as
:func:`mpnc_jax.flight.flight_metrics`. A flight that goes non-finite or leaves the
envelope is recorded as crashed with its code and reason (the scenario monitor's),
never dropped.

Controllers are objects (any :class:`~mpnc_jax.control.controller.Controller`); the
CLI turns names into them. :class:`FrozenMPNCController` acts with MPNC weights
trained once on the nominal flight (:func:`train_frozen_mpnc`).

Batches run in chunks of ``chunk`` flights (one compiled program, a Python loop
over chunks: bounded memory), each chunk sharded over the mesh's devices
(:mod:`mpnc_jax.sharding`). With a :class:`ChunkStore` every finished chunk is on
disk at once and a rerun with the same settings flies only the chunks not there
(a killed run, or a lost process of a multi-process one, loses at most the chunks
in flight).
"""
from __future__ import annotations

import abc
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller
from mpnc_jax.digest import source_digest
from mpnc_jax.flight import FlightSpec, crash_reason, fly, fly_scan, metrics
from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.progress import Progress
from mpnc_jax.sharding import batch_compile, batch_map
from mpnc_jax.systems.envelope import CRASH_REASONS, CrashMonitor

#: Controller names the CLI offers for Monte Carlo (``mpnc-frozen``: trained on the
#: nominal flight, then act-only).
MC_CONTROLLERS = ("lq", "lq-heading", "sdre", "mpnc-frozen", "mpnc")
INT_METRICS = ("crash_code", "crash_step", "scored_steps")


class Perturbation(pytree.PyTreeNode, abc.ABC):
    """Draws one flight's truth plant and initial truth state from its key (pure; vmapped).

    ``sample(model, s0, key) -> (truth, s0_truth, info)``: ``info`` a dict of scalar
    arrays recorded per flight (e.g. the parameter multipliers). ``identical`` is True
    when every flight would be the same (nothing is drawn).
    """

    @abc.abstractmethod
    def sample(self, model, s0, key): ...

    @property
    def identical(self) -> bool:
        return False

    def describe(self) -> dict:
        return {}


class NoPerturbation(Perturbation):
    """Every flight is the nominal one: the scenario's truth plant and initial state."""

    truth: Any

    def sample(self, model, s0, key):
        return self.truth, s0, {}

    @property
    def identical(self) -> bool:
        return True


class FrozenMPNCController(Controller):
    """MPNC acting with frozen weights: ``state`` is a trained TrainState; ``plan`` does nothing."""

    mpnc: Any
    state: Any

    def init(self, model, task, m0, key):
        return self.state

    def act(self, model, task, state, obs, k):
        return self.mpnc.act(model, task, state, obs, k)


class MCSetup(pytree.PyTreeNode):
    """Everything a flight shares with the rest of its batch (replicated on every device)."""

    model: Any
    controller: Any
    task: Any
    weights: CostWeights
    monitor: CrashMonitor
    perturbation: Perturbation
    s0: jax.Array
    ctrl_key: jax.Array
    n_steps: int = pytree.field(pytree_node=False)
    path_every: int = pytree.field(pytree_node=False, default=5)


def one_flight(setup: MCSetup, key: jax.Array) -> dict:
    """One perturbed flight from its key: metrics, the perturbation's info and the decimated path."""
    truth, s0, info = setup.perturbation.sample(setup.model, setup.s0, key)
    spec = FlightSpec(truth=truth, model=setup.model, controller=setup.controller, task=setup.task,
                      weights=setup.weights, monitor=setup.monitor, n_steps=setup.n_steps)
    recs, _, final = fly_scan(spec, s0, setup.ctrl_key)
    out = metrics(recs, final, setup.model.dt, setup.model, setup.task)
    idx = setup.task.position_index
    if idx is not None:
        out["path"] = jnp.where(recs.scored[:, None], recs.x[:, jnp.asarray(idx)], jnp.nan)[:: setup.path_every]
    out["info"] = info
    return out


def flight_keys(seed: int, start: int, stop: int) -> np.ndarray:
    """Raw keys (stop - start, 2) of flights ``start..stop-1``: ``fold_in(PRNGKey(seed), i)``."""
    base = jax.random.PRNGKey(int(seed))
    return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, stop, dtype=jnp.uint32)))


def train_frozen_mpnc(sc, n_steps: int, seed: int = 0, progress: bool = False, **mpnc_options) -> FrozenMPNCController:
    """One nominal MPNC flight of scenario ``sc`` -> an act-only controller with its final weights."""
    from mpnc_jax.scenario import flight_spec, make_controller

    ctrl = make_controller("mpnc", sc, **mpnc_options)
    res = fly(flight_spec(sc, ctrl, int(n_steps)), sc.s0, jax.random.PRNGKey(int(seed)),
              progress="mpnc (nominal training)" if progress else False, jit_whole=False)
    return FrozenMPNCController(mpnc=ctrl, state=res.final.cstate)


class MonteCarloResult(NamedTuple):
    rows: list  # per flight: dict of metrics, crash reason, perturbation info
    paths: np.ndarray | None  # (n, T', P) task positions every path_every samples (NaN after a crash)
    summary: dict
    wall_seconds: float  # flying the chunks this call flew (resumed ones cost nothing)
    resumed_chunks: int = 0  # chunks read back from a ChunkStore instead of flown
    #: one ``{"chunk", "process", "seconds"}`` per chunk flown by this call, in chunk order
    #: (resumed chunks are absent); the compile is not in it, see ``compile_seconds``
    chunk_seconds: tuple = ()
    #: one ``{"process", "seconds"}`` per process: compiling (or loading from the persistent
    #: cache) the chunk program ahead of its first chunk (0 when nothing was left to fly;
    #: None for a process still compiling when the others had flown every chunk)
    compile_seconds: tuple = ()


class ChunkStore:
    """Finished Monte-Carlo chunks on disk, one file per chunk, under ``directory/key``.

    ``key`` must name everything a chunk's rows depend on (the caller's settings and
    the code that computes them, see :func:`settings_key`); chunk ``c`` of a store holds
    flights ``c * chunk .. (c + 1) * chunk - 1``. Writes are atomic (a file is
    complete or absent); an unreadable file counts as absent and is flown again.
    """

    def __init__(self, directory, key: str):
        import os

        self.dir = os.path.join(os.fspath(directory), key)
        os.makedirs(self.dir, exist_ok=True)

    def _path(self, c: int) -> str:
        import os

        return os.path.join(self.dir, f"chunk-{int(c):06d}.pkl")

    def has(self, c: int) -> bool:
        """Whether chunk ``c``'s file exists (cheap; :meth:`get` may still find it unreadable)."""
        import os

        return os.path.exists(self._path(c))

    def get(self, c: int):
        """Chunk ``c``'s outputs (dict of numpy arrays) or None."""
        import pickle

        try:
            with open(self._path(c), "rb") as fh:
                return pickle.load(fh)
        except Exception:  # noqa: BLE001 - absent, partial or from another version: fly it again
            return None

    def put(self, c: int, out) -> None:
        import os
        import pickle

        p = self._path(c)
        tmp = f"{p}.{os.getpid()}.tmp"
        with open(tmp, "wb") as fh:
            pickle.dump(jax.tree.map(np.asarray, out), fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, p)


def settings_key(settings: dict, *extra_sources) -> str:
    """A 24-hex key of ``settings`` (JSON-able), the JAX and mpnc_jax versions and the
    source of every mpnc_jax module (plus ``extra_sources``: paths of a user's plant
    modules), so that chunks computed by other code are never resumed."""
    import hashlib
    import json

    import mpnc_jax

    h = hashlib.sha256(json.dumps(settings, sort_keys=True, default=repr).encode())
    h.update(f"{mpnc_jax.__version__} {jax.__version__} {bool(jax.config.jax_enable_x64)}".encode())
    h.update(source_digest(tuple(str(x) for x in extra_sources)))
    return h.hexdigest()[:24]


def summary_stats(rows: list) -> dict:
    """Crash rate and cost / error distribution over a list of per-flight rows."""
    crashed = np.asarray([r["crashed"] for r in rows])
    cost = np.asarray([r["cost"] for r in rows])
    ok = ~crashed
    pct = lambda a: {f"p{q}": float(np.percentile(a, q)) for q in (5, 50, 95)} if a.size else {}  # noqa: E731
    reasons = {}
    for r in rows:
        if r["crashed"]:
            reasons[r["crash_reason"]] = reasons.get(r["crash_reason"], 0) + 1
    out = {"n": len(rows), "crash_rate": float(crashed.mean()), "crash_reasons": reasons,
           "cost_all": {"mean": float(np.mean(cost)), **pct(cost)},
           "cost_survivors": {"mean": float(np.mean(cost[ok])) if ok.any() else float("nan"), **pct(cost[ok])}}
    if rows and "rms_position_error" in rows[0]:
        err = np.asarray([r["rms_position_error"] for r in rows])
        out["rms_position_error_survivors"] = pct(err[ok])
    return out


def run_montecarlo(sc, controller, n: int, perturbation: Perturbation | None = None, seed: int = 0,
                   chunk: int | None = None, mesh=None, *, n_steps: int | None = None, progress: bool = False,
                   path_every: int = 5, label: str = "montecarlo", store: ChunkStore | None = None
                   ) -> MonteCarloResult:
    """Fly ``n`` perturbed flights of ``controller`` on scenario ``sc``; per-flight metrics.

    Args:
      sc: a :class:`mpnc_jax.scenario.Scenario` (any plant).
      controller: a controller object (e.g. ``mpnc_jax.scenario.make_controller(name, sc)``
        or :func:`train_frozen_mpnc`).
      n: number of flights (> 0). perturbation: a :class:`Perturbation` (default: none,
        every flight the nominal one).
      seed: run seed (flight ``i`` uses ``fold_in(PRNGKey(seed), i)``; also the controller's
        init key, e.g. the MPNC network initialization, shared by all flights).
      chunk: flights per compiled call (default: all ``n``); ``1 <= chunk <= n``.
      mesh: ``jax.sharding.Mesh`` with axis ``"batch"`` (default: all devices; in a
        ``jax.distributed`` job of several processes, each process claims the next unflown
        chunk whenever it is free and flies it on its local devices, and every process returns all
        rows: :mod:`mpnc_jax.distributed`; default chunk there ``ceil(n / processes)``).
      n_steps: samples per flight (default: the scenario's).
      store: optional :class:`ChunkStore` (its key must include ``n``, ``chunk`` and
        everything else the rows depend on): chunks found there are not flown again,
        each chunk flown is written there at once.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk <= 0):
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if chunk is not None and chunk > n:
        raise ValueError(f"chunk ({chunk}) must not exceed n ({n})")
    if not isinstance(controller, Controller):
        raise ValueError(f"controller must be a Controller object, got {type(controller).__name__} "
                         "(turn names into controllers with mpnc_jax.scenario.make_controller)")
    perturbation = NoPerturbation(truth=sc.truth) if perturbation is None else perturbation
    n_steps = sc.n_steps if n_steps is None else int(n_steps)
    if n_steps <= 0:
        raise ValueError(f"n_steps must be positive, got {n_steps}")
    setup = MCSetup(model=sc.model, controller=controller, task=sc.task, weights=sc.weights, monitor=sc.monitor,
                    perturbation=perturbation, s0=sc.s0, ctrl_key=jax.random.PRNGKey(int(seed)), n_steps=n_steps,
                    path_every=int(path_every))
    nproc = jax.process_count()
    if chunk is None:   # several processes: one chunk each by default (give --chunk for equal rows to 1 process)
        M = -(-n // nproc) if mesh is None else n
    else:
        M = int(chunk)
    bar = Progress(-(-n // M), desc=label, enabled=progress and jax.process_index() == 0)
    outs = []
    resumed = [0]

    def compile_chunks(mesh_) -> float:
        """Compile the chunk program ahead (chunk 0's shapes: every chunk's, padded to M)."""
        return batch_compile(one_flight, setup, flight_keys(seed, 0, min(M, n)), mesh_, pad_to=M)

    def chunk_out(c: int, start: int, stop: int, mesh_):
        """(outputs, seconds flown; None when read back from the store)."""
        out = store.get(c) if store is not None else None
        if out is not None:
            resumed[0] += 1
            return out, None
        t = time.perf_counter()
        out = batch_map(one_flight, setup, flight_keys(seed, start, stop), mesh_, pad_to=M)
        secs = time.perf_counter() - t
        if store is not None:
            store.put(c, out)
        return out, secs

    t0 = time.perf_counter()   # the wall time includes the compile
    missing = store is None or not all(store.has(c) for c in range(-(-n // M)))
    if nproc > 1 and mesh is None:
        outs, secs, owner, compiled = _distributed_chunks(chunk_out, compile_chunks if missing else None, n, M, bar)
    else:
        secs, owner = [], None
        compiled = [{"process": 0, "seconds": compile_chunks(mesh) if missing else 0.0}]
        for c, start in enumerate(range(0, n, M)):
            out, t = chunk_out(c, start, min(start + M, n), mesh)
            outs.append(out)
            secs.append(t)
            bar.update(1, crashed=int(np.sum(out["crash_code"] != 0)))
    timing = tuple({"chunk": c, "process": 0 if owner is None else owner[c], "seconds": t}
                   for c, t in enumerate(secs) if t is not None)
    bar.close()
    wall = time.perf_counter() - t0
    cat = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *outs)
    dt = float(sc.model.dt)
    reasons = getattr(sc.monitor, "reasons", CRASH_REASONS)
    described = perturbation.describe()
    scalar_keys = [k for k in cat if k not in ("path", "info")]
    rows = []
    for i in range(n):
        code = int(cat["crash_code"][i])
        r = {"flight": i, **described, "seed": int(seed)}
        for m in scalar_keys:
            v = cat[m][i]
            r[m] = int(v) if m in INT_METRICS else float(v)
        r["crashed"] = code != 0
        r["crash_reason"] = crash_reason(code, reasons)
        r["crash_time_s"] = r["crash_step"] * dt if code else None
        for k, v in cat["info"].items():
            r[k] = float(v[i])
        rows.append(r)
    return MonteCarloResult(rows, cat.get("path"), summary_stats(rows), wall, resumed[0], timing, tuple(compiled))


_DIST_CALLS = [0]


def _distributed_chunks(chunk_out, compile_chunks, n: int, M: int, bar) -> list:
    """Chunks of ``M`` flights shared out over the processes of a ``jax.distributed`` job.

    Each process claims the next unflown chunk whenever it is free
    (:func:`mpnc_jax.distributed.claim`), so a process that is still compiling (on CPU
    every process but 0 compiles afresh: JAX writes persistent-cache entries from
    process 0 only) takes fewer chunks. It flies them on its local devices
    (``chunk_out(c, start, stop, mesh)``: the same compiled shape as a 1-process run
    with chunk ``M``, read back from the run's store when there) and publishes each
    chunk's outputs as it finishes; then every process collects the others' (the
    coordination service's key-value store; a lost process fails the job by name, see
    :func:`mpnc_jax.distributed.initialize`). A process compiles the chunk program
    (``compile_chunks(mesh)``, unless None: every chunk is in the store) before it
    claims any chunk, so that no chunk waits on a compile while another process is free. Chunk ``c`` always holds flights
    ``c*M .. (c+1)*M - 1``, whoever flies it, so the rows equal a 1-process run's.
    Returns the chunks' outputs in flight order, the seconds each took to fly (None for
    one read back from the store), the process that flew each, and every process's
    compile seconds.
    """
    from mpnc_jax import distributed
    from mpnc_jax.sharding import batch_mesh

    _DIST_CALLS[0] += 1   # every process calls run_montecarlo in the same order
    tag = f"mc/{_DIST_CALLS[0]}"
    P, me = jax.process_count(), jax.process_index()
    mesh = batch_mesh(jax.local_devices())
    starts = list(range(0, n, M))
    outs: list = [None] * len(starts)
    secs: list = [None] * len(starts)
    owner: list = [None] * len(starts)
    distributed.publish(f"{tag}/compiled/{me}", compile_chunks(mesh) if compile_chunks is not None else 0.0)
    while (c := distributed.claim(f"{tag}/next")) < len(starts):
        outs[c], secs[c] = chunk_out(c, starts[c], min(starts[c] + M, n), mesh)
        owner[c] = me
        distributed.publish(f"{tag}/{c}", (me, outs[c], secs[c]))
        bar.update(1, crashed=int(np.sum(outs[c]["crash_code"] != 0)))
    for c in range(len(starts)):
        if outs[c] is None:
            owner[c], outs[c], secs[c] = distributed.fetch(f"{tag}/{c}", None)
            bar.update(1, crashed=int(np.sum(outs[c]["crash_code"] != 0)))
    # a process still compiling when every chunk is flown is not waited for (seconds None)
    compiled = [{"process": q, "seconds": distributed.try_fetch(f"{tag}/compiled/{q}")} for q in range(P)]
    return outs, secs, owner, compiled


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
    with open(p + ".tmp", "w") as fh:   # atomic: a kill mid-write keeps the previous file
        json.dump({"meta": meta or {}, "summary": {w: r.summary for w, r in results.items()},
                   "wall_seconds": {w: r.wall_seconds for w, r in results.items()},
                   "chunk_seconds": {w: list(r.chunk_seconds) for w, r in results.items()},
                   "compile_seconds": {w: list(r.compile_seconds) for w, r in results.items()}, "rows": rows}, fh,
                  indent=2)
    os.replace(p + ".tmp", p)
    files.append(p)
    p = os.path.join(out_dir, "montecarlo.csv")
    with open(p, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    files.append(p)
    try:
        _write_plots(out_dir, results, waypoints, files)
    except Exception as err:  # noqa: BLE001 - plots must never cost the computed results
        print(f"mpnc_jax.montecarlo: warning: plots not written: {type(err).__name__}: {err}", file=sys.stderr)
    return files


def _write_plots(out_dir: str, results: dict, waypoints, files: list) -> None:
    """Write the plots, appending each file to ``files`` as it is written."""
    import os

    from matplotlib.figure import Figure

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
    if any("rms_position_error" in r for res in results.values() for r in res.rows[:1]):
        hist("rms_position_error", "mc_error_hist.png", "rms position error (survivors)", True)
    fig, ax = subplots(figsize=(5, 3.5))
    levels = list(results)
    ax.bar(levels, [100 * results[w].summary["crash_rate"] for w in levels])
    ax.set_ylabel("crash rate, %")
    ax.set_xlabel("wind level")
    fig.tight_layout()
    fp = os.path.join(out_dir, "mc_crash_rate.png")
    fig.savefig(fp, dpi=110)
    files.append(fp)
    paths = [res.paths for res in results.values() if res.paths is not None]
    if not paths or paths[0].shape[-1] < 2:
        return   # no planar position to draw
    fig, ax = subplots(figsize=(6, 6))
    for i, (wl, res) in enumerate(results.items()):
        for j, path in enumerate(res.paths[:200] if res.paths is not None else []):
            ax.plot(path[:, 1], path[:, 0], color=f"C{i}", lw=0.6, alpha=0.4, label=wl if j == 0 else None)
    if waypoints is not None:
        wp = np.asarray(waypoints)
        ax.plot(wp[:, 1], wp[:, 0], "k--o", lw=1.0, ms=4, label="waypoints")
    ax.set_xlabel("position[1] (east)")
    ax.set_ylabel("position[0] (north)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fp = os.path.join(out_dir, "mc_paths.png")
    fig.savefig(fp, dpi=110)
    files.append(fp)

