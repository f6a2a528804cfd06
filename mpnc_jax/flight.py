"""Closed-loop flights: a controller against a truth plant over a whole trajectory.

The flight is cut into *chunks* of ``controller.update_every`` samples. Each
chunk calls ``controller.plan`` once (MPNC trains over its horizon there; feedback
laws do nothing) and then ``controller.act`` + ``truth.step`` for every sample of
the chunk. The same chunk functions serve two drivers, so there is one code path:

* :func:`fly` runs chunk by chunk from Python (two jitted functions, ``plan`` and
  ``advance``), shows a progress bar and measures each update's latency;
* :func:`fly_scan` runs the whole flight in one ``lax.scan``: jit it, vmap it over
  a batch of plants, targets or initial states.

Crash handling: after every truth step a :class:`CrashMonitor` returns an integer
code (``CRASH_REASONS``). The first non-zero code ends the scored part of the
flight: the state is frozen from then on, stage costs are masked out, and the
result says when (``crash_step``) and why (``crash_code``).

Stage cost (eq. 3) is scored with ``CostWeights`` from :mod:`mpnc_jax.mpnc.cost`:
``e'Qe + u'Ru + u_over' R_sat u_over`` with ``u`` the deviation from trim.
"""
from __future__ import annotations

import concurrent.futures
import threading
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpnc_jax import pytree
from mpnc_jax.compile import SETUP_COMPILER_OPTIONS, aot, compiling_phrase, is_compiled, jit
from mpnc_jax.control.controller import Observation, observe
from mpnc_jax.mpnc.cost import CostWeights, stage_cost
from mpnc_jax.systems.envelope import CRASH_REASONS, CrashMonitor
from mpnc_jax.progress import Progress

class FlightState(NamedTuple):
    """Carried through the flight: truth state, the controller's observation of it,
    controller state, crash bookkeeping."""

    s: jax.Array
    obs: Observation  # what the controller knows at the current sample (computed once)
    cstate: Any
    code: jax.Array  # int32 crash code, 0 while alive
    crash_step: jax.Array  # int32 sample index of the crash, -1 while alive


class StepRecord(NamedTuple):
    """Per-sample record (arrays gain a leading time axis in a flight)."""

    k: jax.Array
    s: jax.Array  # truth state at k (before the step)
    x: jax.Array  # controller state at k
    x_des: jax.Array
    e: jax.Array
    u: jax.Array  # control deviation from trim
    c: jax.Array  # commanded absolute control after saturation
    cost: jax.Array  # eq. 3 stage cost (0 once crashed or past the end)
    scored: jax.Array  # bool: sample counted (alive and inside the flight)
    info: Any


class FlightSpec(pytree.PyTreeNode):
    """What to fly: truth plant, controller (with its model plant), task, weights, monitor.

    Construction checks that the pieces fit (``ValueError`` naming the mismatch):
    ``truth.measure`` maps a ``(truth.n_state,)`` state to the model's
    ``(model.n_state,)``, ``model.observe`` gives ``(model.n_x,)``, the task's
    desired state and the weights have that size, and the controller's control
    deviation has ``model.n_u`` components.
    """

    truth: Any
    model: Any
    controller: Any
    task: Any
    weights: CostWeights
    monitor: CrashMonitor
    n_steps: int = pytree.field(pytree_node=False)

    def __post_init__(self):
        check_spec(self)

    @property
    def n_chunks(self) -> int:
        u = self.controller.update_every
        return -(-self.n_steps // u)


def _shape_of(fn, *args):
    return jax.eval_shape(fn, *args).shape


def check_spec(spec: FlightSpec) -> None:
    """Shape contract of a :class:`FlightSpec` (abstract evaluation: nothing is computed)."""
    if not isinstance(spec.n_steps, (int, np.integer)) or spec.n_steps < 1:
        raise ValueError(f"FlightSpec: n_steps must be an integer >= 1, got {spec.n_steps!r}")
    t, m = spec.truth, spec.model
    if isinstance(t, jax.ShapeDtypeStruct) or not hasattr(t, "n_state"):
        return   # a placeholder during pytree manipulation
    f = jnp.result_type(float)
    s = jax.ShapeDtypeStruct((t.n_state,), f)
    got = _shape_of(t.measure, s)
    if got != (m.n_state,):
        raise ValueError(f"FlightSpec: the truth plant {type(t).__name__} measures a state of shape {got} from its "
                         f"({t.n_state},) truth state, but the controller's model {type(m).__name__} has "
                         f"n_state = {m.n_state}: give the truth plant a measure(s) that returns the model state")
    x = _shape_of(m.observe, jax.ShapeDtypeStruct((m.n_state,), f))
    if x != (m.n_x,):
        raise ValueError(f"FlightSpec: {type(m).__name__}.observe returns shape {x}, expected (n_x,) = ({m.n_x},)")
    xs = jax.ShapeDtypeStruct((m.n_x,), f)
    xd = _shape_of(lambda x: spec.task.desired(x, jnp.int32(0)), xs)
    if xd != (m.n_x,):
        raise ValueError(f"FlightSpec: {type(spec.task).__name__}.desired returns shape {xd}, expected ({m.n_x},)")
    if spec.weights.Q.shape != (m.n_x, m.n_x) or spec.weights.R.shape != (m.n_u, m.n_u):
        raise ValueError(f"FlightSpec: weights Q {spec.weights.Q.shape} / R {spec.weights.R.shape} do not match "
                         f"n_x = {m.n_x}, n_u = {m.n_u}")
    if np.shape(m.u_trim) != (m.n_u,):
        raise ValueError(f"FlightSpec: model u_trim has shape {np.shape(m.u_trim)}, expected ({m.n_u},)")


def init_flight(spec: FlightSpec, s0, key) -> FlightState:
    obs = observe(spec.model, spec.task, spec.truth.measure(s0), jnp.int32(0))
    cstate = spec.controller.init(spec.model, spec.task, obs.m, key)
    return FlightState(s0, obs, cstate, jnp.int32(0), jnp.int32(-1))


def plan_chunk(spec: FlightSpec, fs: FlightState, j):
    """Controller update at the start of chunk ``j`` (sample ``j * update_every``)."""
    k0 = jnp.asarray(j, jnp.int32) * spec.controller.update_every
    cstate, pinfo = spec.controller.plan(spec.model, spec.task, fs.cstate, fs.obs, k0)
    return fs._replace(cstate=cstate), pinfo


def advance_chunk(spec: FlightSpec, fs: FlightState, j):
    """Act and step the truth plant for the ``update_every`` samples of chunk ``j``.

    Per sample the truth state is measured and observed once: the observation made
    after a step serves the crash monitor and the next sample's controller.
    """
    U = spec.controller.update_every

    def one(fs: FlightState, i):
        k = jnp.asarray(j, jnp.int32) * U + i
        obs = fs.obs
        u, cstate, ainfo = spec.controller.act(spec.model, spec.task, fs.cstate, obs, k)
        alive = fs.code == 0
        inside = k < spec.n_steps
        scored = alive & inside
        s_next = spec.truth.step(fs.s, u)
        s_next = jnp.where(scored, s_next, fs.s)
        obs_next = observe(spec.model, spec.task, spec.truth.measure(s_next), k + 1)
        new_code = jnp.where(scored, spec.monitor.check(s_next, obs_next.x, obs_next.e), 0)
        crashed_now = (fs.code == 0) & (new_code != 0)
        cost = jnp.where(scored, stage_cost(spec.model, spec.weights, obs.e, u), 0.0)
        rec = StepRecord(k, fs.s, obs.x, obs.x_des, obs.e, u, spec.model.commanded(u), cost, scored, ainfo)
        fs = FlightState(
            s_next,
            obs_next,
            cstate,
            jnp.where(fs.code == 0, new_code, fs.code).astype(jnp.int32),
            jnp.where(crashed_now, k + 1, fs.crash_step).astype(jnp.int32),
        )
        return fs, rec

    return jax.lax.scan(one, fs, jnp.arange(U, dtype=jnp.int32))


def _chunk(spec, fs, j):
    fs, pinfo = plan_chunk(spec, fs, j)
    fs, recs = advance_chunk(spec, fs, j)
    return fs, (pinfo, recs)


def _flatten_chunks(tree, n_steps):
    """(n_chunks, U, ...) -> (n_steps, ...)."""
    return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:])[:n_steps], tree)


class FlightResult(NamedTuple):
    """A finished flight. Per-sample arrays have a leading axis of length ``n_steps``."""

    records: StepRecord
    plan_info: Any  # per chunk (n_chunks, ...)
    final: FlightState
    update_seconds: Any  # per-chunk wall seconds of plan (None for fly_scan)
    wall_seconds: float | None
    compile_seconds: float | None


def fly_scan(spec: FlightSpec, s0, key) -> tuple[StepRecord, Any, FlightState]:
    """Whole flight in one ``lax.scan`` (pure; jit and vmap it). Returns (records, plan_info, final)."""
    fs = init_flight(spec, s0, key)
    fs, (pinfo, recs) = jax.lax.scan(
        lambda fs, j: _chunk(spec, fs, j), fs, jnp.arange(spec.n_chunks, dtype=jnp.int32)
    )
    return _flatten_chunks(recs, spec.n_steps), pinfo, fs


#: The compiled programs :func:`fly` runs (``mpnc_jax.compile.jit``: per-program XLA
#: options where the running XLA accepts them). :func:`fly` compiles them ahead of
#: time through :func:`mpnc_jax.compile.aot`, so benchmarks that call ``aot`` on these
#: same objects share fly's executables.
init_jit = jit(init_flight)
plan_jit = jit(plan_chunk)
advance_jit = jit(advance_chunk)
fly_scan_jit = jit(fly_scan)


def _compile_chunked(spec: FlightSpec, s0, key, on_lowered=None) -> tuple[Any, Any, Any, float]:
    """Compile the init, plan and advance programs ahead of time; nothing runs.

    Plan and advance are lowered on the *abstract* initial flight state
    (``jax.eval_shape`` of :func:`init_flight`; a plan keeps the state's shapes), so
    no program waits for another to run. Tracing holds the GIL and XLA's compiles do
    not: the programs are traced one after the other, the costliest first (plan:
    MPNC's training), each next one once the one before is lowered, while the XLA
    compiles overlap. ``on_lowered`` (optional, no arguments) is called once all three
    are lowered (at the latest when this returns or raises). Returns (init, plan,
    advance, compile wall seconds; 0 when all three were already compiled in this process).
    """
    t0 = time.perf_counter()
    told = threading.Event()

    def tell():   # once
        if not told.is_set():
            told.set()
            if on_lowered is not None:
                on_lowered()

    try:
        fs = jax.eval_shape(init_flight, spec, s0, key)
        j0 = jnp.int32(0)
        jobs = [(plan_jit, (spec, fs, j0)), (advance_jit, (spec, fs, j0)), (init_jit, (spec, s0, key))]
        gates = [threading.Event() for _ in jobs[:-1]] + [told]   # job i opens gate i once lowered
        failed = threading.Event()

        def job(i):
            if i:
                gates[i - 1].wait()
            done = tell if i == len(jobs) - 1 else gates[i].set
            try:
                if failed.is_set():
                    return None, 0.0   # an earlier program failed: its error is raised below
                return aot(jobs[i][0], *jobs[i][1], on_lowered=done)
            except BaseException:
                failed.set()
                raise
            finally:
                done()   # also when it failed: the next one must not wait forever

        with concurrent.futures.ThreadPoolExecutor(max_workers=len(jobs)) as pool:
            futures = [pool.submit(job, i) for i in range(len(jobs))]
            (plan_c, s_plan), (adv_c, s_adv), (init_c, s_init) = (f.result() for f in futures)  # re-raises
    finally:
        tell()
    return init_c, plan_c, adv_c, (time.perf_counter() - t0) if (s_plan or s_adv or s_init) else 0.0


def compile_flight(spec: FlightSpec, s0, key=None, *, jit_whole: bool, on_lowered=None) -> float:
    """Compile, ahead of :func:`fly`, every program ``fly(spec, s0, key, jit_whole=...)`` runs.

    Returns the compile wall seconds (0 when already compiled in this process). Safe to
    call from a worker thread, e.g. to compile one controller's programs while another
    flies; the later :func:`fly` then reports ``compile_seconds`` 0. ``on_lowered``
    (optional, no arguments) is called once every program is traced and lowered (only
    XLA's compiles, which do not hold the GIL, remain): a driver compiling several
    flights can start tracing the next one then instead of interleaving the tracings.
    A failure before that point also calls it (the caller must never wait forever).
    Only shapes, dtypes and structure matter (:func:`mpnc_jax.compile.aot`): ``spec``
    and ``s0`` may hold placeholder values, e.g. while the real ones are computed.
    """
    done = [False]

    def lowered():
        if not done[0] and on_lowered is not None:
            done[0] = True
            on_lowered()

    try:
        s0 = check_initial_state(spec, s0)
        key = jax.random.PRNGKey(0) if key is None else key
        if jit_whole:
            return aot(fly_scan_jit, spec, s0, key, on_lowered=lowered)[1]
        return _compile_chunked(spec, s0, key, on_lowered=lowered)[3]
    finally:
        lowered()


def check_initial_state(spec: FlightSpec, s0) -> jax.Array:
    """``s0`` as an array after checking its shape ``(truth.n_state,)`` and finiteness (eager)."""
    s0 = jnp.asarray(s0)
    if s0.shape != (spec.truth.n_state,):
        raise ValueError(f"s0 must have shape ({spec.truth.n_state},), got {s0.shape}")
    if not bool(jnp.all(jnp.isfinite(s0))):
        raise ValueError("s0 contains non-finite values")
    return s0


def fly(spec: FlightSpec, s0, key=None, *, progress: bool | str = False, jit_whole: bool | None = None,
        status=None) -> FlightResult:
    """Fly ``spec`` from truth state ``s0 (n_state,)`` and return a :class:`FlightResult`.

    ``jit_whole`` (default: ``not progress``) runs :func:`fly_scan` as one compiled
    program; otherwise the flight runs chunk by chunk from Python with a progress
    bar (``progress`` True or a label) and each update's latency measured
    (``FlightResult.update_seconds``, one entry per chunk).

    Every program is compiled ahead of time (``lower().compile()``, timed on its own
    as ``compile_seconds``) and then run exactly once: the flight is never flown
    twice to time it and no update is run and discarded. Executables are kept per
    process (:func:`mpnc_jax.compile.aot`): a second flight with the same shapes
    compiles nothing (``compile_seconds`` 0). ``wall_seconds`` is the run alone.
    ``status``: optional callable taking one line of text, told when compiling
    starts (the CLI prints it). Validates ``s0`` eagerly (shape, finiteness).
    """
    s0 = check_initial_state(spec, s0)
    key = jax.random.PRNGKey(0) if key is None else key
    if jit_whole is None:
        jit_whole = not progress
    say = status or (lambda _msg: None)
    how = compiling_phrase()
    if jit_whole:
        if not is_compiled(fly_scan_jit, spec, s0, key):
            say(f"{how} the flight program")
        compiled, comp_s = aot(fly_scan_jit, spec, s0, key)
        t1 = time.perf_counter()
        recs, pinfo, fs = jax.block_until_ready(compiled(spec, s0, key))
        return FlightResult(recs, pinfo, fs, None, time.perf_counter() - t1, comp_s)

    if not is_compiled(init_jit, spec, s0, key):
        say(f"{how} the controller update and flight-step programs")
    init_c, plan_c, adv_c, comp_s = _compile_chunked(spec, s0, key)
    fs = jax.block_until_ready(init_c(spec, s0, key))
    t1 = time.perf_counter()
    bar = Progress(spec.n_chunks, desc=progress if isinstance(progress, str) else "flight", enabled=bool(progress))
    pinfos, recs, lat = [], [], []
    for j in range(spec.n_chunks):
        jj = jnp.int32(j)
        ta = time.perf_counter()
        fs, pinfo = jax.block_until_ready(plan_c(spec, fs, jj))
        lat.append(time.perf_counter() - ta)
        fs, rec = adv_c(spec, fs, jj)
        pinfos.append(pinfo)
        recs.append(rec)
        bar.update(1, crashed=(int(fs.code) != 0) if j % 8 == 7 else None)
    jax.block_until_ready(fs)
    t2 = time.perf_counter()
    bar.close()
    lat = np.asarray(lat)
    # stacked and flattened on the host (a jnp.stack per leaf compiled ~36 programs), then
    # put back as JAX arrays: the same values and types as fly_scan's. jax.device_put, not
    # jnp.asarray: on jax 0.10.2 jnp.asarray of a NumPy array compiles a small program per
    # shape and dtype ("jit(stage)", ~10 ms each, 0.8 s for a flight's records in a busy cold
    # start), device_put compiles nothing
    stack = lambda xs: jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *xs)  # noqa: E731
    records = jax.device_put(_flatten_chunks(stack(recs), spec.n_steps))
    return FlightResult(records, jax.device_put(stack(pinfos)), fs, lat, t2 - t1, comp_s)


def crash_reason(code: int, reasons=None) -> str | None:
    """The name of crash ``code`` in ``reasons`` (default :data:`CRASH_REASONS`); None for 0."""
    reasons = CRASH_REASONS if reasons is None else reasons
    code = int(code)
    return (reasons[code] if code < len(reasons) else f"code {code}") if code else None


def crash_summary(final: FlightState, dt: float, reasons=None) -> dict:
    """``crashed``, ``crash_code``, ``crash_reason`` (from ``reasons``, default
    :data:`CRASH_REASONS`), ``crash_time_s`` of a finished flight (eager)."""
    code = int(final.code)
    return {
        "crashed": code != 0,
        "crash_code": code,
        "crash_reason": crash_reason(code, reasons),
        "crash_time_s": float(final.crash_step) * dt if code else None,
    }


def metrics(records: StepRecord, final: FlightState, dt: float, model, task) -> dict:
    """Per-flight metrics as arrays: pure, jittable and vmappable (one definition for
    in-graph batches and :func:`flight_metrics`).

    * ``cost``: accumulated eq. 3 stage cost over the scored samples;
    * ``rms_position_error`` / ``max_position_error`` (only when the task declares
      ``position_index``): norm of those error components over the scored samples,
      in the task's ``position_units``; NaN when no sample was scored;
    * ``control_effort``: ``sum_k ||u_k||^2 dt`` over the scored samples, ``u`` the
      deviation from trim (control units squared times s);
    * ``saturation_fraction`` / ``saturation_time_s``: share and time of scored
      samples with any commanded control at its lower or upper limit
      (``model.u_min`` / ``model.u_max``, within 1e-9 of the box's span);
    * ``crash_code``, ``crash_step``, ``scored_steps``.
    """
    scored = records.scored
    n = jnp.sum(scored)
    out = {"cost": jnp.sum(records.cost)}
    if task.position_index is not None:
        pe = jnp.sqrt(jnp.sum(records.e[:, jnp.asarray(task.position_index)] ** 2, axis=1))
        pe = jnp.where(scored, pe, 0.0)
        out["rms_position_error"] = jnp.where(n > 0, jnp.sqrt(jnp.sum(pe ** 2) / jnp.maximum(n, 1)), jnp.nan)
        out["max_position_error"] = jnp.where(n > 0, jnp.max(pe), jnp.nan)
    out["control_effort"] = jnp.sum(jnp.where(scored[:, None], records.u, 0.0) ** 2) * dt
    lo, hi = jnp.asarray(model.u_min)[None, :], jnp.asarray(model.u_max)[None, :]
    tol = 1e-9 * (hi - lo)
    at_limit = jnp.any((records.c >= hi - tol) | (records.c <= lo + tol), axis=1) & scored
    out["saturation_fraction"] = jnp.sum(at_limit) / jnp.maximum(n, 1)
    out["saturation_time_s"] = jnp.sum(at_limit) * dt
    out["crash_code"] = final.code
    out["crash_step"] = final.crash_step
    out["scored_steps"] = n.astype(jnp.int32)
    return out


@jit(static_argnums=(7,), compiler_options=SETUP_COMPILER_OPTIONS)
def _metrics_jit(scored, cost, e, u, c, code, crash_step, dt, model, task):
    recs = StepRecord(None, None, None, None, e, u, c, cost, scored, None)
    return metrics(recs, FlightState(None, None, None, code, crash_step), dt, model, task)


def flight_metrics(records: StepRecord, final: FlightState, spec: FlightSpec) -> dict:
    """Scalar summary of one flight (Python numbers; JSON-able): :func:`metrics` plus
    ``flight_time_s``, ``position_units`` and the crash fields of :func:`crash_summary`
    (reasons from ``spec.monitor.reasons``)."""
    dt = float(spec.model.dt)
    # one compiled program instead of ~20 eager operations (each its own compile)
    m = jax.device_get(_metrics_jit(records.scored, records.cost, records.e, records.u, records.c, final.code,
                                    final.crash_step, dt, spec.model, spec.task))
    out = {k: (int(v) if k in ("crash_code", "crash_step", "scored_steps") else float(v)) for k, v in m.items()}
    out["flight_time_s"] = out["scored_steps"] * dt
    if spec.task.position_index is not None:
        out["position_units"] = spec.task.position_units
    del out["crash_code"], out["crash_step"]
    out.update(crash_summary(final, dt, getattr(spec.monitor, "reasons", None)))
    return out
