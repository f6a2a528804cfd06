"""Peers side by side (issue 5, item 3): same truth plant, test trajectory, limits, one process.

Rows on a registered system's scenario (``--system NAME``; default the helicopter on
the 20 ft/s test path; ``--quick``: the first ``QUICK_STEPS`` samples, tiny epochs):

Turbulence mode (``--wind LEVEL [--flights F] [--mc-seed S] [--uncertainty U]``, issue 13
item 4): :func:`run_turbulence` flies the peers on the F Monte-Carlo flights of
``mpnc montecarlo --wind LEVEL --n F --seed S --uncertainty U`` (the same truth plant and
initial state per flight: :func:`perturbed_flight`), one row per flight and a summary per
controller (mean, sd, paired difference against SDRE). ``--pareto-rows``: only the NMPC
rows of ``python -m benchmarks pareto`` (:func:`pareto_items`, horizon x re-solve
interval), into ``DIR/pareto.jsonl`` for pareto to resume.

* ``sdre mpnc_jax``: :class:`mpnc_jax.control.feedback.SDREController` flown with
  :func:`mpnc_jax.flight.fly` (one compiled ``lax.scan``);
* ``sdre python-control``: :func:`python_control_sdre_flight`, the loop a user would
  write today (``control.dlqr`` every sample on ``Phi, Gamma`` from
  ``jax.jit(model.sdc)``, around ``jax.jit(truth.step)``); ``ratio`` = its wall time /
  mpnc_jax's; its trajectory is checked against the mpnc_jax flight;
* ``mpnc level 3``: the paper's MPNC (200 neurons, 25/5, 10 epochs, alpha 0.7, cost-to-go):
  ``--seeds`` network seeds (default 8, quick 2) as one vmapped program
  (:func:`benchmarks.seeds.fly_seeds`; ``cost`` = their mean, with sd / min / max and the
  crash count), seed 0 again with the chunked driver (compute, per-update latency);
* ``nmpc``, ``nmpc-offset-free``, ``nmpc-truth-lin`` (:data:`NMPC_VARIANTS`):
  :class:`mpnc_jax.systems.helicopter.nmpc_casadi.CasadiNMPC` (IPOPT, multiple
  shooting on the 12-state rigid body with the rotor force frozen at the hover-trim
  force, so the trim is an equilibrium; horizon ``--horizon`` (25), solved every sample or
  every ``--resolve`` samples (one row per interval; in between the plan plus the solve's LQ
  feedback, or ``--between open-loop``), primal and dual warm start shifted by the samples
  elapsed, terminal weight the SDRE ``P`` at the plan's predicted end state):
  nominal; with an integrating acceleration-bias estimate (offset-free); and with an
  affine correction from the truth plant's quasi-steady linearization at the measured
  full truth state every solve (given truth information, as MPNC is). Flown closed loop
  on the truth plant from a Python loop (helicopter only: another system gets rows
  ``skipped: helicopter only``). ``nmpc-level`` (only when named in ``--only``) is the
  former, inconsistent model (issue 13);
* ``pure network``: MPNC with ``alpha = 1`` (no SDRE term in the control; over seeds as MPNC);
* ``shooting``: :class:`mpnc_jax.baselines.shooting.ShootingMPC` (control sequence
  optimized directly, level-1 SDC gradient, same horizon / update / epochs and
  optimizer family; rates :data:`SHOOTING_DBD`, measured on the helicopter).

Cost is eq. 3 accumulated over the scored samples by the stage cost
:func:`mpnc_jax.mpnc.cost.stage_cost` (the Python loops call the same function,
jitted); a crash ends scoring as in :func:`mpnc_jax.flight.fly`. ``update_*_ms`` is
the wall time of one controller update (MPNC / shooting: one ``plan`` = training
over the horizon, every 5 samples; NMPC: one solve incl. targets and terminal
weight, every sample; SDRE: one gain + control, every sample);
``compute_per_sample_ms`` = flight wall time / samples flown (compile excluded);
``flight_compute_s``: toolkit rows the flight's wall time (truth steps included), loop
rows the summed policy time (the truth steps excluded). Each row names the ``model``
its controller predicts with and the ``state_seen``; ``final_offset_ft`` /
``hold_offset_mean_ft`` are the position error at the last sample and over the final
hold.
A missing peer package is reported as a skipped row, never a crash.
"""
from __future__ import annotations

import argparse
import importlib
import math
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import RowStore, add_system_options, describe_system, load_scenario, tolerated_errors

QUICK_STEPS = 100
QUICK_EPOCHS = 2
#: Tolerance of the python-control vs mpnc_jax SDRE trajectory check: max over the
#: compared samples of |x_pc - x_jax| / e_max (each controller-state component
#: divided by its tolerated error 1 / sqrt(Q_ii), the helicopter's E_MAX). Both loops solve the same DARE
#: (scipy/slycot vs the SDA solver, agreeing to ~1e-12 relative) from identical
#: states, so the difference is rounding amplified by the closed loop.
MATCH_TOL = 1e-8
MATCH_SAMPLES = 100
#: Delta-bar-delta rates for the shooting ablation of the helicopter at its
#: ``default_weights()`` (control change in rad per unit of cost gradient). Chosen by a sweep over one 25-sample
#: horizon (10 epochs, level-1 gradient) at samples 0, 40, 80, 100 of an SDRE flight,
#: from zero controls and from the SDRE's controls: initial rates 1e-6 / 2e-6 / 3e-6
#: lowered every horizon cost (e.g. 998 -> 531 / 478 / 483 at sample 40 from zero),
#: 5e-6 raised or blew up the cost at 5 of 8, 1e-5 and above at all; 2e-6 with the rate capped
#: at 4e-6 keeps a factor of about 1.25 from the first divergent setting.
#: Other systems: :func:`shooting_optimizer` scales these by the ratio of the system's
#: default MPNC rate (:func:`mpnc_jax.scenario.default_optimizer`) to the helicopter's
#: measured one, ``HELICOPTER_DBD["learning_rate"]`` (both come from the cost's curvature).
SHOOTING_DBD = dict(learning_rate=2e-6, kappa=2e-7, phi=0.2, theta=0.7, max_rate=4e-6)
#: Systems whose shooting rates were measured (the others are scaled, see above).
SHOOTING_MEASURED = {"helicopter": SHOOTING_DBD}


# --------------------------------------------------------------------------- shared loop pieces


class _LoopFns:
    """Jitted pieces a Python-loop flight needs, built once per scenario.

    ``sdc = jax.jit(model.sdc)``, ``step = jax.jit(truth.step)`` (the same functions
    mpnc_jax's controllers and flights use), ``measure(s, k) -> (x, e)`` (the
    controller's observation of the truth state ``s``: ``model.observe(truth.measure(s))``
    and the task's tracking error), ``score(s_next, k, e, u) -> (stage cost, crash code)``.

    :meth:`bind` gives the same pieces for another truth plant of the scenario (a
    Monte-Carlo flight's perturbed plant): there the truth plant is an *argument* of
    the jitted functions, so every flight of a batch shares one compiled program.
    """

    _cache: dict = {}

    def __init__(self, sc):
        from mpnc_jax.mpnc.cost import stage_cost

        model, truth, task, w, mon = sc.model, sc.truth, sc.task, sc.weights, sc.monitor
        self.sdc = jax.jit(model.sdc)
        self.step = jax.jit(truth.step)

        def measure(s, k):
            x = model.observe(truth.measure(s))
            return x, task.tracking_error(x, k)

        def score(s_next, k, e, u):
            x_next = model.observe(truth.measure(s_next))
            e_next = task.tracking_error(x_next, k + 1)
            return stage_cost(model, w, e, u), mon.check(s_next, x_next, e_next)

        self.measure = jax.jit(measure)
        self.score = jax.jit(score)

        def measure_t(tr, s, k):
            x = model.observe(tr.measure(s))
            return x, task.tracking_error(x, k)

        def score_t(tr, s_next, k, e, u):
            x_next = model.observe(tr.measure(s_next))
            e_next = task.tracking_error(x_next, k + 1)
            return stage_cost(model, w, e, u), mon.check(s_next, x_next, e_next)

        self._step_t = jax.jit(lambda tr, s, u: tr.step(s, u))
        self._measure_t = jax.jit(measure_t)
        self._score_t = jax.jit(score_t)
        self._truth_measure_t = jax.jit(lambda tr, s: tr.measure(s))

    def bind(self, truth):
        """The loop pieces (``sdc``, ``step``, ``measure``, ``score``, ``truth_measure``) for truth plant ``truth``."""
        return _BoundLoopFns(self, truth)

    @classmethod
    def get(cls, sc):
        key = id(sc)
        if key not in cls._cache:
            cls._cache[key] = (sc, cls(sc))  # keep sc alive so id() stays unique
        return cls._cache[key][1]


class _BoundLoopFns:
    """:class:`_LoopFns`' pieces with the truth plant given (see :meth:`_LoopFns.bind`)."""

    def __init__(self, fns: _LoopFns, truth):
        self.sdc = fns.sdc
        self.step = lambda s, u: fns._step_t(truth, s, u)
        self.measure = lambda s, k: fns._measure_t(truth, s, k)
        self.score = lambda s_next, k, e, u: fns._score_t(truth, s_next, k, e, u)
        self.truth_measure = lambda s: fns._truth_measure_t(truth, s)


def python_loop_flight(sc, policy: Callable, n_steps: int, *, warmup: Callable | None = None,
                       truth=None, s0=None) -> dict:
    """Fly ``policy`` on the truth plant from a Python loop; score like :func:`mpnc_jax.flight.fly`.

    ``truth``, ``s0`` (optional, together): fly this truth plant from this initial truth
    state instead of the scenario's (a Monte-Carlo flight: :func:`perturbed_flight`); the
    controller's model, task, weights and monitor stay the scenario's.

    ``policy(s, x, e, k) -> (u (n_u,) numpy, info dict)``; ``x, e`` numpy. Per sample:
    ``x, e = measure(s, k)``, ``u = policy(...)``, stage cost of ``(e, u)``,
    ``s = step(s, u)``, crash check on the new state; the first crash ends the flight
    (``crash_step`` = the sample index after the crashing step, as in ``fly``).
    ``warmup()`` (optional) runs before timing (compiles).

    Returns cost, crash fields, wall seconds, per-sample seconds (median, p95), policy
    seconds per call (median, p95, total, ``policy_seconds_each`` per sample) and the policy's
    process-CPU total (``policy_cpu_total_seconds``), the trajectory ``x (n, n_x)``, errors ``e (n, n_x)``, ``u (n, n_u)`` and the
    policy infos. Crash reasons are the scenario monitor's (``monitor.reasons``).
    """
    from mpnc_jax.systems.envelope import CRASH_REASONS

    reasons = getattr(sc.monitor, "reasons", CRASH_REASONS)
    if (truth is None) != (s0 is None):
        raise ValueError("python_loop_flight: give truth and s0 together, or neither")
    f = _LoopFns.get(sc) if truth is None else _LoopFns.get(sc).bind(truth)
    s = sc.s0 if s0 is None else jnp.asarray(s0)
    n_u = sc.model.n_u
    # compile the jitted pieces outside the timed loop
    x, e = f.measure(s, 0)
    jax.block_until_ready(f.score(f.step(s, jnp.zeros(n_u)), 0, e, jnp.zeros(n_u)))
    jax.block_until_ready(f.sdc(x))
    if warmup is not None:
        warmup()
    cost, code, crash_step = 0.0, 0, -1
    xs, es, us, infos, per_sample, per_policy, per_policy_cpu = [], [], [], [], [], [], []
    t_start = time.perf_counter()
    for k in range(n_steps):
        t0 = time.perf_counter()
        x, e = f.measure(s, k)
        xn, en = np.asarray(x), np.asarray(e)
        tp, tc = time.perf_counter(), time.process_time()
        u, info = policy(s, xn, en, k)
        per_policy.append(time.perf_counter() - tp)
        per_policy_cpu.append(time.process_time() - tc)
        uj = jnp.asarray(u)
        s_next = f.step(s, uj)
        c, cd = f.score(s_next, k, e, uj)
        cost += float(c)
        xs.append(xn)
        es.append(en)
        us.append(np.asarray(u))
        infos.append(info)
        s = s_next
        per_sample.append(time.perf_counter() - t0)
        cd = int(cd)
        if cd != 0:
            code, crash_step = cd, k + 1
            break
    wall = time.perf_counter() - t_start
    dt = float(sc.model.dt)
    return {
        "cost": cost,
        "crashed": code != 0,
        "crash_code": code,
        "crash_reason": (reasons[code] if code < len(reasons) else f"code {code}") if code else None,
        "crash_time_s": crash_step * dt if code else None,
        "scored_steps": len(xs),
        "wall_seconds": wall,
        "per_step_seconds": statistics.median(per_sample),
        "per_step_p95_seconds": float(np.percentile(per_sample, 95)),
        "policy_seconds": statistics.median(per_policy),
        "policy_p95_seconds": float(np.percentile(per_policy, 95)),
        "policy_total_seconds": float(np.sum(per_policy)),
        "policy_seconds_each": np.asarray(per_policy),
        "policy_cpu_total_seconds": float(np.sum(per_policy_cpu)),
        "x": np.stack(xs),
        "e": np.stack(es),
        "u": np.stack(us),
        "infos": infos,
    }


# --------------------------------------------------------------------------- SDRE peer


def python_control_sdre_flight(sc, n_steps: int | None = None, *, reference=None,
                               n_compare: int = MATCH_SAMPLES, tol: float = MATCH_TOL, x_scale=None) -> dict:
    """The SDRE flight as a python-control user writes it today.

    Every sample: ``Phi, Gamma = jax.jit(model.sdc)(x)`` (the same jitted design model
    as mpnc_jax's :class:`SDREController`), ``K, _, _ = control.dlqr(Phi, Gamma, Q, R)``,
    ``u = -K e`` with the task's tracking error, then ``jax.jit(truth.step)`` (the same
    truth step). Where ``dlqr`` raises (no stabilizing solution) the scenario's LQ
    gain is used, as the SDREController's fallback; counted in ``dlqr_failures``.

    Args:
      sc: a :class:`mpnc_jax.scenario.Scenario` (any system).
      n_steps: samples to fly (default ``sc.n_steps``).
      reference: optional mpnc_jax SDRE flight (a ``FlightResult`` or its ``records``)
        to check the trajectory against over the first ``n_compare`` samples.
      tol: the check passes when ``max |x_pc - x_jax| / x_scale <= tol``.
      x_scale: (n_x,) per-component scale of the check; default the tolerated errors
        ``1 / sqrt(Q_ii)`` of the scenario's weights (the helicopter's ``E_MAX``).

    Returns a dict: ``cost``, ``crashed``, ``crash_code``, ``crash_reason``,
    ``crash_time_s``, ``scored_steps``, ``wall_seconds``, ``per_step_seconds`` (median,
    one whole loop iteration), ``per_step_p95_seconds``, ``dlqr_seconds`` (median per
    call), ``dlqr_fraction`` (share of the loop's wall time in ``dlqr``),
    ``dlqr_failures``, ``x (n, n_x)``, ``u (n, n_u)``; with ``reference`` also
    ``match_samples``, ``match_max_scaled_dx``, ``match_max_du_rad``, ``match_tol``,
    ``match_ok``. Raises ImportError when python-control is not installed.
    """
    import control

    n = sc.n_steps if n_steps is None else int(n_steps)
    f = _LoopFns.get(sc)
    Q = np.asarray(sc.weights.Q)
    R = np.asarray(sc.weights.R)
    K_fb = np.asarray(sc.lq_gain)
    stats = {"dlqr": [], "failures": 0}

    def policy(s, x, e, k):
        Phi, Gamma = f.sdc(jnp.asarray(x))
        Phi, Gamma = np.asarray(Phi), np.asarray(Gamma)
        t0 = time.perf_counter()
        try:
            K, _, _ = control.dlqr(Phi, Gamma, Q, R)
            K = np.asarray(K)
        except Exception:   # noqa: BLE001 - python-control raises ValueError/ArithmeticError/slycot errors
            K = K_fb
            stats["failures"] += 1
        stats["dlqr"].append(time.perf_counter() - t0)
        return -K @ e, {}

    x0 = np.asarray(sc.x0)

    def warmup():
        Phi, Gamma = f.sdc(jnp.asarray(x0))
        control.dlqr(np.asarray(Phi), np.asarray(Gamma), Q, R)

    out = python_loop_flight(sc, policy, n, warmup=warmup)
    out.pop("infos")
    out["dlqr_seconds"] = statistics.median(stats["dlqr"])
    out["dlqr_fraction"] = float(np.sum(stats["dlqr"]) / out["wall_seconds"])
    out["dlqr_failures"] = stats["failures"]
    out.update(_hover_offsets(out["e"], sc.task, float(sc.model.dt)))
    if reference is not None:
        recs = getattr(reference, "records", reference)
        m = min(n_compare, out["x"].shape[0], int(np.sum(np.asarray(recs.scored))))
        if x_scale is None:
            x_scale = tolerated_errors(sc.weights)
        dx = np.abs(out["x"][:m] - np.asarray(recs.x)[:m]) / np.asarray(x_scale)
        du = np.abs(out["u"][:m] - np.asarray(recs.u)[:m])
        out.update(match_samples=m, match_max_scaled_dx=float(dx.max()), match_max_du_rad=float(du.max()),
                   match_tol=tol, match_ok=bool(dx.max() <= tol))
    return out


# --------------------------------------------------------------------------- NMPC peer

#: Which model and which state the toolkit rows' controllers see (issue 13: every row says so).
SDRE_INFO = dict(model="12-state SDC design model (Phi(x), Gamma), level attitude balance",
                 state_seen="measured 12-state controller vector")
TRUTH_ROLLOUT_INFO = dict(model="26-state truth plant in the forward rollout (gradient through the 12-state "
                                "SDC design model, level 1-3)",
                          state_seen="full 26-state truth state (rollout start)")

#: The NMPC variants of the benchmark: row key -> (flight options, what the controller's model
#: is, what state it sees). ``nmpc-level`` is the former (issue 13) model, opt-in only.
NMPC_VARIANTS = {
    "nmpc": (dict(model="trim"),
             "12-state 6DOF rigid body, rotor force frozen at the hover-trim force + quasi-steady B_r u "
             "(trim is an equilibrium)"),
    "nmpc-offset-free": (dict(model="trim", offset_free=True),
                         "as nmpc + constant acceleration-bias estimate over the horizon (one-step prediction "
                         "error of the model, integrated with gain OFFSET_FREE_GAIN)"),
    "nmpc-truth-lin": (dict(model="trim", truth_lin=True),
                       "as nmpc + affine correction re-linearized every solve from the 26-state truth plant's "
                       "quasi-steady Jacobians at the measured full truth state and the last command "
                       "(TRUTH INFORMATION, as MPNC has)"),
    "nmpc-level": (dict(model="level"),
                   "12-state 6DOF design model, rotor force frozen at (0, 0, -mg) (level equilibrium; the "
                   "issue-13 model, inconsistent with the trim-attitude reference)"),
}
#: What each NMPC variant's controller observes.
NMPC_STATE_SEEN = {"nmpc": "measured 12-state controller vector",
                   "nmpc-offset-free": "measured 12-state controller vector (+ its own bias estimate)",
                   "nmpc-truth-lin": "measured 12-state controller vector + full 26-state truth state "
                                     "(for the truth Jacobians)",
                   "nmpc-level": "measured 12-state controller vector"}
#: Gain of the offset-free bias estimator: per sample, ``d += OFFSET_FREE_GAIN * (x - x_pred) / dt`` on
#: the six velocity/rate rows (an integrating estimator; 1 would take the whole last error).
OFFSET_FREE_GAIN = 0.3
#: Rows of the controller vector the bias ``d`` acts on: u, w, q, v, p, r (accelerations).
BIAS_ROWS = np.array([0, 1, 2, 4, 5, 7])


def truth_quasi_steady(params):
    """Jitted ``(s (26,), c (4,)) -> (f (12,), A (12, 12), B (12, 4))``: the truth plant's rigid-body
    derivative and Jacobians with rotor, inflow and servo states residualized at state ``s`` and
    absolute command ``c`` (rad), in controller order.

    ``A, B`` as :func:`mpnc_jax.systems.helicopter.design.residualize`; ``f = f_s - A_sf A_ff^-1 f_f``,
    the slow derivative once the fast states settle to first order (holding the slow ones), i.e.
    the quasi-steady value at ``s``. Units of the controller vector per second.
    """
    from mpnc_jax.linalg.solve import gj_solve
    from mpnc_jax.systems.helicopter.design import TRUTH_TO_CONTROLLER, residualize
    from mpnc_jax.systems.helicopter.linearize import deriv_and_jacobians, fast_indices

    slow = np.arange(12)
    fast = np.asarray(fast_indices(params))
    perm = np.asarray(TRUTH_TO_CONTROLLER)

    @jax.jit
    def fn(s, c):
        d, A, B = deriv_and_jacobians(params, s, c)
        A_r, B_r = residualize(A, B, slow, fast)
        f = d[slow] - A[np.ix_(slow, fast)] @ gj_solve(A[np.ix_(fast, fast)], d[fast][:, None])[:, 0]
        return f[perm], A_r[np.ix_(perm, perm)], B_r[perm]

    return fn


def _hover_offsets(e: np.ndarray, task, dt: float) -> dict:
    """Final-hover position offsets (ft) from tracking errors ``e (n, 12)``: at the last scored
    sample and the mean over the path's final hold (``task.path.hold`` s, or the last 4 s)."""
    if task.position_index is None or e.shape[0] == 0:
        return {}
    pe = np.linalg.norm(np.asarray(e)[:, np.asarray(task.position_index)], axis=1)
    hold = float(getattr(getattr(task, "path", None), "hold", 4.0))
    m = max(1, min(pe.size, int(round(hold / dt))))
    return {"final_offset_ft": float(pe[-1]), "hold_offset_mean_ft": float(pe[-m:].mean())}


#: How the NMPC flight controls between re-solves (``resolve > 1``): ``"lq"`` the plan plus the
#: time-varying LQ feedback of the solve (:meth:`CasadiNMPC.plan_feedback`, the default: what an
#: NMPC user who solves less often than every sample would fly), ``"open-loop"`` the plan alone.
BETWEEN = ("lq", "open-loop")


def casadi_nmpc_flight(sc, n_steps: int | None = None, *, horizon: int = 25, max_iter: int = 30,
                       max_cpu_time: float | None = None, substeps: int = 1, model: str = "trim",
                       offset_free: bool = False, truth_lin: bool = False, gain: float = OFFSET_FREE_GAIN,
                       warm_start_dual: bool = True, ipopt_options: dict | None = None, resolve: int = 1,
                       between: str = "lq", truth=None, s0=None) -> dict:
    """CasADi/IPOPT NMPC (:class:`CasadiNMPC`) flown closed loop on the truth plant.

    ``max_cpu_time`` defaults to the sample time (0.097 s: the real-time budget of a
    per-sample update; IPOPT measures CPU time of the process). Solved every ``resolve``
    samples (default 1: every sample; ``1 <= resolve <= horizon``) from the measured
    controller state with the target rows of samples ``k .. k + horizon`` and terminal
    weight ``P`` = the SDRE Riccati solution (the scenario's SDRE design object, jitted) at
    the state the previous plan predicts at the horizon's end
    (:meth:`CasadiNMPC.terminal_state_guess`; first solve: the measured state with the
    heading of the target at ``k + horizon``). The primal and dual warm starts are shifted
    by the samples elapsed since the previous solve.

    Between re-solves (sample ``k_s + j`` after a solve at ``k_s``, ``0 < j < resolve``),
    ``between``: ``"lq"`` (default) applies ``U_j - K_j (x_k - X_j)`` clipped to the box,
    the plan's control plus the solve's time-varying LQ feedback on the deviation from the
    plan's predicted state (:meth:`CasadiNMPC.plan_feedback`: the Riccati recursion of the
    NLP's Gauss-Newton approximation along the plan, computed once per solve, its time
    counted in the solve sample's policy time; yaw deviation wrapped to +-pi); ``"open-loop"``
    applies ``U_j``. The offset-free estimator (below) updates every sample either way; the
    plan keeps the bias it was solved with.

    Variants: ``model`` (``"trim"`` consistent, ``"level"`` the former model);
    ``offset_free``: an acceleration bias ``d (12,)`` (non-zero on :data:`BIAS_ROWS`) is
    estimated from the model's one-step prediction error, ``d += gain (x_k - x_pred_k) / dt``
    (``x_pred_k`` = the corrected model's prediction from ``x_{k-1}, u_{k-1}``), and passed as
    the constant ``c`` of the correction over the horizon; ``truth_lin``: every solve gets the
    affine correction that makes the model's value and Jacobians at ``(x_k, u_{k-1})`` equal the
    truth plant's quasi-steady ones (:func:`truth_quasi_steady` at the full truth state,
    ``truth.measure(s)``, with the scenario's nominal truth parameters; the controller is given
    truth information). Both may be combined (the bias then corrects the truth-linearized model).

    ``truth``, ``s0`` (optional, together): fly that truth plant from that initial state (a
    Monte-Carlo flight's, :func:`perturbed_flight`) instead of the scenario's.

    Returns the :func:`python_loop_flight` fields plus IPOPT statistics over the solves:
    ``solves``, ``solve_seconds`` / ``solve_p95_seconds`` (IPOPT call alone),
    ``update_seconds`` / ``update_p95_seconds`` (policy time of the solve samples: solve +
    targets + P + feedback gains), ``between_seconds`` (median policy time of the other
    samples; None when every sample solves), ``iterations_median``, ``failures`` (solves not
    reporting success), ``statuses`` (count per IPOPT return status), ``ipopt_options`` and
    ``build_seconds``. Raises ImportError when casadi is not installed and ValueError for a
    scenario the NMPC cannot model
    (:func:`mpnc_jax.systems.helicopter.nmpc_casadi.check_scenario`: the helicopter only).
    """
    from mpnc_jax.scenario import sdre_design
    from mpnc_jax.systems.helicopter.design import IPSI
    from mpnc_jax.systems.helicopter.nmpc_casadi import CasadiNMPC, check_scenario, target_rows

    check_scenario(sc)
    if not (np.isfinite(gain) and 0.0 < gain <= 1.0):
        raise ValueError(f"casadi_nmpc_flight: gain must be in (0, 1], got {gain!r}")
    if not (isinstance(resolve, (int, np.integer)) and 1 <= resolve <= int(horizon)):
        raise ValueError(f"casadi_nmpc_flight: resolve must be an integer in 1 .. horizon = {horizon}, got {resolve!r}")
    if between not in BETWEEN:
        raise ValueError(f"casadi_nmpc_flight: between must be one of {BETWEEN}, got {between!r}")
    resolve = int(resolve)
    n = sc.n_steps if n_steps is None else int(n_steps)
    max_cpu_time = float(sc.model.dt) if max_cpu_time is None else float(max_cpu_time)
    t0 = time.perf_counter()
    nmpc = CasadiNMPC(sc.model, sc.weights, horizon=horizon, max_iter=max_iter, max_cpu_time=max_cpu_time,
                      substeps=substeps, model=model, warm_start_dual=warm_start_dual, ipopt_options=ipopt_options)
    build_s = time.perf_counter() - t0
    N, nx, nu = int(horizon), nmpc.nx, nmpc.nu
    dt = float(sc.model.dt)
    targets = jax.jit(lambda k: target_rows(sc.task, k, N))
    design = sdre_design(sc)
    P_of = jax.jit(lambda x: design.gain(sc.model.sdc, x).P)
    tq = truth_quasi_steady(sc.model.params if truth is not None else sc.truth.params) if truth_lin else None
    meas = (lambda s: s) if truth is None else _LoopFns.get(sc).bind(truth).truth_measure
    u_trim = np.asarray(sc.model.u_trim, dtype=float)
    mem = {"x": None, "u": np.zeros(nu), "corr": None, "d": np.zeros(nx), "k_solve": None, "plan": None,
           "tl": None}

    def policy(s, x, e, k):
        u_prev = mem["u"]
        if offset_free and mem["x"] is not None:
            x_pred = nmpc.predict(mem["x"], u_prev, mem["corr"])
            mem["d"][BIAS_ROWS] += gain * (x - x_pred)[BIAS_ROWS] / dt
        solve_now = mem["k_solve"] is None or k - mem["k_solve"] >= resolve
        if not solve_now:
            j = k - mem["k_solve"]
            X, U, K = mem["plan"]
            u = U[j]
            if K is not None:
                dx = x - X[j]
                dx[IPSI] = (dx[IPSI] + math.pi) % (2.0 * math.pi) - math.pi
                u = u - K[j] @ dx
            u = nmpc.clip(u)
            if offset_free or truth_lin:
                c_tl, Dx, Du, xl, ul = mem["tl"]
                mem["corr"] = (c_tl + (mem["d"] if offset_free else 0.0), Dx, Du, xl, ul)
            mem.update(x=x, u=u)
            return u, {"solved": False, "bias": mem["d"].copy() if offset_free else None}
        T = np.asarray(targets(k))
        xN = nmpc.terminal_state_guess()
        if xN is None:
            xN = x.copy()
            xN[IPSI] = T[-1, 6]
        P = np.asarray(P_of(jnp.asarray(xN)))
        c, Dx, Du = np.zeros(nx), np.zeros((nx, nx)), np.zeros((nx, nu))
        if truth_lin:
            f_t, A_t, B_t = (np.asarray(a) for a in tq(meas(s), jnp.asarray(u_trim + u_prev)))
            f_m, A_m, B_m = nmpc.jacobians(x, u_prev)
            c, Dx, Du = f_t - f_m, A_t - A_m, B_t - B_m
        mem["tl"] = (c, Dx, Du, x, u_prev)
        if offset_free:
            c = c + mem["d"]
        corr = (c, Dx, Du, x, u_prev) if (truth_lin or offset_free) else None
        elapsed = 1 if mem["k_solve"] is None else k - mem["k_solve"]
        u, info = nmpc.solve(x, T, P, corr, elapsed=elapsed)
        if resolve > 1:
            K = nmpc.plan_feedback(info["X"], info["U"], resolve) if between == "lq" else None
            mem["plan"] = (info["X"], info["U"], K)
        mem.update(x=x, u=u, corr=corr, k_solve=k)
        info["solved"] = True
        info["bias"] = mem["d"].copy() if offset_free else None
        return u, info

    x0 = np.asarray(sc.x0)

    def warmup():
        jax.block_until_ready(targets(0))
        jax.block_until_ready(P_of(jnp.asarray(x0)))
        if tq is not None:
            jax.block_until_ready(tq(meas(sc.s0 if s0 is None else jnp.asarray(s0)), jnp.asarray(u_trim)))

    out = python_loop_flight(sc, policy, n, warmup=warmup, truth=truth, s0=s0)
    infos = out.pop("infos")
    each = out.pop("policy_seconds_each")
    solved = np.array([bool(i["solved"]) for i in infos])
    sinfos = [i for i in infos if i["solved"]]
    secs = [i["seconds"] for i in sinfos]
    statuses: dict[str, int] = {}
    for i in sinfos:
        statuses[i["status"]] = statuses.get(i["status"], 0) + 1
    cpus = [i["cpu_seconds"] for i in sinfos]
    out.update(solve_cpu_seconds=statistics.median(cpus), solve_cpu_p95_seconds=float(np.percentile(cpus, 95)))
    out.update(build_seconds=build_s, solve_seconds=statistics.median(secs),
               solve_p95_seconds=float(np.percentile(secs, 95)), solve_total_seconds=float(np.sum(secs)),
               iterations_median=float(np.median([i["iterations"] for i in sinfos])),
               iterations_p95=float(np.percentile([i["iterations"] for i in sinfos], 95)),
               failures=int(sum(not i["success"] for i in sinfos)), statuses=statuses,
               ipopt_options=dict(nmpc.ipopt_options), solves=int(solved.sum()), resolve=resolve,
               between=between if resolve > 1 else None,
               update_seconds=float(np.median(each[solved])), update_p95_seconds=float(np.percentile(each[solved], 95)),
               between_seconds=float(np.median(each[~solved])) if (~solved).any() else None)
    if offset_free:
        out["bias_final"] = infos[-1]["bias"]
    out.update(_hover_offsets(out["e"], sc.task, dt))
    return out


# --------------------------------------------------------------------------- light turbulence (issue 13, item 4)

#: Controllers of the turbulence mode (``--wind LEVEL``): default rows, and those only run when named in ``--only``.
MC_DEFAULT = ("sdre", "ilqr", "nmpc-offset-free")
MC_OPTIONAL = ("nmpc", "nmpc-truth-lin", "sdre-loop")
#: (iterations per solve, re-solve interval) of the iLQR in the turbulence mode: the pareto front's cheapest setting.
MC_ILQR = (1, 5)


def perturbed_flight(sc, wind: str, flight: int, *, seed: int = 0, uncertainty: float = 0.0, system=None):
    """``(truth, s0, info)`` of Monte-Carlo flight ``flight`` of ``mpnc montecarlo --wind WIND --seed SEED
    --uncertainty U``: the system's perturbation (``System.perturbation(sc, wind, uncertainty)``; the
    helicopter's :func:`mpnc_jax.systems.helicopter.disturbed.helicopter_perturbation`) sampled with
    the flight's key ``fold_in(PRNGKey(seed), flight)`` (:func:`mpnc_jax.montecarlo.flight_keys`),
    as :func:`mpnc_jax.montecarlo.one_flight` samples it (jitted here, vmapped there). ``system``:
    the registry's System (default: looked up by ``sc.name``)."""
    from mpnc_jax import registry
    from mpnc_jax.montecarlo import flight_keys

    system = registry.get(sc.name) if system is None else system
    if system.perturbation is None:
        raise ValueError(f"system {system.name!r} has no perturbation (no wind levels)")
    pert = system.perturbation(sc, wind, uncertainty)
    key = jnp.asarray(flight_keys(seed, int(flight), int(flight) + 1)[0])
    truth, s0, info = _sample_flight(pert, sc.model, sc.s0, key)
    return truth, s0, {k: float(v) for k, v in info.items()}


#: One compiled sampler for every flight (a jit of a fresh lambda per call traced and compiled it again).
_sample_flight = jax.jit(lambda pert, model, s0, key: pert.sample(model, s0, key))


def sdre_loop_flight(sc, n_steps: int | None = None, *, truth=None, s0=None) -> dict:
    """The scenario's :class:`~mpnc_jax.control.feedback.SDREController` (its ``act``, jitted) flown
    through :func:`python_loop_flight`, the NMPC's loop (optionally on a perturbed ``truth`` from
    ``s0``): the check that the loop reproduces :func:`mpnc_jax.montecarlo.run_montecarlo`'s flights."""
    from mpnc_jax.control.controller import observe
    from mpnc_jax.scenario import make_controller

    ctrl = make_controller("sdre", sc)
    n = sc.n_steps if n_steps is None else int(n_steps)
    tm = jax.jit(sc.truth.measure) if truth is None else _LoopFns.get(sc).bind(truth).truth_measure
    state = ctrl.init(sc.model, sc.task, None, None)   # SDRE: no controller state
    act = jax.jit(lambda m, k: ctrl.act(sc.model, sc.task, state, observe(sc.model, sc.task, m, k), k)[0])

    def policy(s, x, e, k):
        return np.asarray(act(tm(s), jnp.int32(k))), {}

    s_init = sc.s0 if s0 is None else jnp.asarray(s0)
    out = python_loop_flight(sc, policy, n, truth=truth, s0=s0,
                             warmup=lambda: jax.block_until_ready(act(tm(s_init), jnp.int32(0))))
    out.pop("infos")
    out.pop("policy_seconds_each")
    return out


def _mc_summary(name: str, rows: list, ref: dict | None, ref_name: str | None) -> dict:
    """Summary row of one controller's per-flight rows: cost statistics over the flights, crash count,
    compute; ``ref`` (flight -> cost of another controller): paired difference over the flights
    neither crashed on."""
    from mpnc_jax import stats

    costs = [float(r["cost"]) for r in rows]
    s = stats.summary(costs)
    out = {"row": f"{name} summary", "controller": name, "flights": len(rows), "cost_mean": s["mean"],
           "cost_sd": s["sd"] if len(rows) > 1 else None, "cost_min": s["min"], "cost_max": s["max"],
           "n_crashed": int(sum(bool(r["crashed"]) for r in rows)), "costs": costs,
           "flight_ids": [int(r["flight"]) for r in rows], "status": "ok"}
    comp = [r.get("flight_compute_s") for r in rows if r.get("flight_compute_s") is not None]
    if comp:
        out["flight_compute_mean_s"] = float(np.mean(comp))
    if ref is not None:
        common = [r for r in rows if int(r["flight"]) in ref and not r["crashed"] and ref[int(r["flight"])] is not None]
        if len(common) >= 2:
            d = stats.paired_difference([float(r["cost"]) for r in common], [ref[int(r["flight"])] for r in common])
            out.update({f"vs_{ref_name}_n": d["n"], f"vs_{ref_name}_diff_mean": d["mean_diff"],
                        f"vs_{ref_name}_ci_low": d["ci_low"], f"vs_{ref_name}_ci_high": d["ci_high"],
                        f"vs_{ref_name}_rel": d["rel_mean_diff"], f"vs_{ref_name}_significant": d["significant"],
                        f"vs_{ref_name}_wins": int(sum(float(r["cost"]) < ref[int(r["flight"])] for r in common))})
    return out


def run_turbulence(sc, opts, store, *, n: int, sys_settings: dict, quick: bool) -> dict:
    """``python -m benchmarks peers --wind LEVEL [--flights F]``: the peers on the F Monte-Carlo flights of
    ``mpnc montecarlo --wind LEVEL --n F --seed S --uncertainty U`` (flight ``i``'s truth plant and
    initial state reproduced by :func:`perturbed_flight`), one row per controller and flight plus one
    summary row per controller (mean, sd, min, max over the flights; paired differences against SDRE,
    flight by flight).

    ``sdre`` and ``ilqr`` (:data:`MC_ILQR`) fly through :func:`mpnc_jax.montecarlo.run_montecarlo` (one
    vmapped program; its wall time includes the compile); the NMPC variants (``--only``; default
    ``nmpc-offset-free``) fly flight by flight through :func:`casadi_nmpc_flight` (Python loop,
    resumable per flight); ``sdre-loop`` (only when named) flies the SDRE through that same loop (the
    check that the loop reproduces the Monte-Carlo flights).
    """
    from mpnc_jax import registry
    from mpnc_jax.montecarlo import run_montecarlo
    from mpnc_jax.scenario import make_controller

    system = registry.get(sc.name)
    wind, F, seed, unc = opts.wind, int(opts.flights), int(opts.mc_seed), float(opts.uncertainty)
    if F < 1:
        raise SystemExit(f"python -m benchmarks peers: error: --flights must be >= 1, got {F}")
    try:
        pert = system.perturbation(sc, wind, unc) if system.perturbation else None
    except ValueError as err:
        raise SystemExit(f"python -m benchmarks peers: error: --wind/--uncertainty: {err}") from None
    if pert is None:
        raise SystemExit(f"python -m benchmarks peers: error: system {system.name} has no wind levels")
    names = list(MC_DEFAULT) if opts.only is None else [k for k in opts.only.split(",")]
    unknown = [k for k in names if k not in MC_DEFAULT + MC_OPTIONAL]
    if unknown:
        raise SystemExit(f"python -m benchmarks peers: error: --only {','.join(unknown)}: the turbulence mode "
                         f"flies {', '.join(MC_DEFAULT + MC_OPTIONAL)}")
    sys_key = "|".join(f"{k}={v}" for k, v in sys_settings.items())
    mc = {"wind": wind, "uncertainty": unc, "mc_seed": seed, "flights": F, "samples": n, **sys_settings}
    mc_key = f"w={wind}|u={unc:g}|seed={seed}|F={F}|n={n}|{sys_key}"
    horizon = int(opts.horizon)
    resolves = _resolves(opts, horizon)
    per_flight: dict[str, list] = {}
    batch_rows = []

    def toolkit(name, ctrl, settings):
        def fn():
            res = run_montecarlo(sc, ctrl, F, pert, seed, n_steps=n)
            return {"flight_rows": res.rows, "batch_wall_s": res.wall_seconds}
        r = store.run(f"mc:{name}|{mc_key}", {"row": f"{name} batch", **settings, **mc}, fn)
        batch_rows.append({k: v for k, v in r.items() if k != "flight_rows"})
        if r.get("status") == "ok":
            per_flight[name] = [{"row": name, **settings, "flight": fr["flight"], "cost": fr["cost"],
                                 "crashed": fr["crashed"], "crash_reason": fr["crash_reason"],
                                 "rms_position_error": fr.get("rms_position_error"), **mc, "status": "ok"}
                                for fr in r["flight_rows"]]

    if "sdre" in names:
        toolkit("sdre", make_controller("sdre", sc), {"method": "SDRE", "impl": "mpnc_jax run_montecarlo (vmapped)",
                                                       **SDRE_INFO})
    if "ilqr" in names:
        try:
            from mpnc_jax.baselines.ilqr import ILQRController, require_diffilqrax

            require_diffilqrax()
            it, upd = MC_ILQR
            ctrl = ILQRController.for_scenario(sc, update=upd, max_iter=it)
            toolkit("ilqr", ctrl, {"method": f"iLQR (diffilqrax), {it} iteration(s) every {upd} samples",
                                   "impl": "mpnc_jax run_montecarlo (vmapped)", "horizon": ctrl.horizon,
                                   "update": upd, "max_iter": it,
                                   "model": "26-state truth plant, nominal parameters (no wind)",
                                   "state_seen": "full 26-state truth state"})
        except ImportError as exc:
            batch_rows.append({"row": "ilqr batch", **_missing("diffilqrax", exc), "status": "skipped"})
    for name in [k for k in names if k.startswith("nmpc")]:
        for r_ in resolves:
            label = _nmpc_label(name, horizon, r_)
            rows = []
            for i in range(F):
                def fn(i=i, name=name, r_=r_):
                    truth, s0, info = perturbed_flight(sc, wind, i, seed=seed, uncertainty=unc, system=system)
                    r = casadi_nmpc_flight(sc, n, horizon=horizon, max_iter=NMPC_ITER, max_cpu_time=float(sc.model.dt),
                                           resolve=r_, between=opts.between, truth=truth, s0=s0,
                                           **NMPC_VARIANTS[name][0])
                    return {**_nmpc_fields(r, sc.task), "perturbation": info}
                settings = {"row": label, "method": "NMPC", "model": _nmpc_model_text(name),
                            "state_seen": NMPC_STATE_SEEN[name], "horizon": horizon, "resolve": r_,
                            "between": opts.between if r_ > 1 else None, "flight": i, **mc}
                rows.append(store.run(f"mc:{label}|f={i}|{mc_key}", settings, fn))
            per_flight[label] = [r for r in rows if r.get("status") == "ok"]
    if "sdre-loop" in names:
        rows = []
        for i in range(F):
            def fn(i=i):
                truth, s0, info = perturbed_flight(sc, wind, i, seed=seed, uncertainty=unc, system=system)
                r = sdre_loop_flight(sc, n, truth=truth, s0=s0)
                return _loop_row(r, sc.task)
            rows.append(store.run(f"mc:sdre-loop|f={i}|{mc_key}", {"row": "sdre-loop", "method": "SDRE",
                                                                      "impl": "python loop (the NMPC's)", "flight": i,
                                                                      **SDRE_INFO, **mc}, fn))
        per_flight["sdre-loop"] = [r for r in rows if r.get("status") == "ok"]
    ref = {int(r["flight"]): (None if r["crashed"] else float(r["cost"])) for r in per_flight.get("sdre", [])}
    summaries = [_mc_summary(k, v, ref if ref and k != "sdre" else None, "sdre") for k, v in per_flight.items() if v]
    flight_rows = [r for v in per_flight.values() for r in v]
    notes = [f"{describe_system(sys_settings)}: {F} flights of mpnc montecarlo --wind {wind} --n {F} --seed {seed} "
             f"--uncertainty {unc:g} (flight i = fold_in(PRNGKey({seed}), i)), {n} samples each",
             "summary rows: mean / sd (ddof 1) / min / max over the flights; vs_sdre_*: paired difference "
             "(row - SDRE) over the flights neither crashed on, 95 % t interval; *_wins: flights where the row "
             "costs less than SDRE"]
    for s in summaries:
        txt = f"{s['controller']}: {s['cost_mean']:.1f} +/- {s['cost_sd'] or 0:.1f} (n={s['flights']}, " \
              f"{s['n_crashed']} crashed)"
        if "vs_sdre_diff_mean" in s:
            txt += f"; vs SDRE {s['vs_sdre_diff_mean']:+.1f} [{s['vs_sdre_ci_low']:+.1f}, {s['vs_sdre_ci_high']:+.1f}]"
        notes.append(txt)
    columns = ["row", "flight", "cost", "crashed", "cost_mean", "cost_sd", "cost_min", "cost_max", "flights",
               "n_crashed", "flight_compute_s", "flight_compute_mean_s", "update_median_ms", "solve_median_ms",
               "batch_wall_s", "status"]
    return {"rows": flight_rows + summaries + batch_rows, "columns": columns, "notes": notes}


# --------------------------------------------------------------------------- toolkit flights


def shooting_optimizer(sc, horizon: int = 25):
    """Delta-bar-delta for the shooting ablation: the measured :data:`SHOOTING_DBD` for the
    systems in :data:`SHOOTING_MEASURED`, else those rates scaled to the scenario's cost
    (see :data:`SHOOTING_DBD`)."""
    from mpnc_jax.mpnc.optim import Optimizer
    from mpnc_jax.scenario import default_optimizer
    from mpnc_jax.systems.helicopter.scenario import HELICOPTER_DBD

    if sc.name in SHOOTING_MEASURED:
        return Optimizer("delta_bar_delta", dict(SHOOTING_MEASURED[sc.name]))
    lr = default_optimizer(sc.model, sc.weights, horizon).hyperparams["learning_rate"]
    return Optimizer("delta_bar_delta", dict(SHOOTING_DBD)).scaled(lr / HELICOPTER_DBD["learning_rate"])


def mpnc_optimizer(sc, horizon: int = 25):
    """The MPNC optimizer the scenario's controllers get by default (its plant package's,
    else :func:`mpnc_jax.scenario.default_optimizer`)."""
    from mpnc_jax.scenario import default_optimizer

    return sc.optimizer if sc.optimizer is not None else default_optimizer(sc.model, sc.weights, horizon)


def toolkit_flight(sc, controller, n_steps: int, *, chunked: bool, key=None) -> dict:
    """Fly a toolkit controller with :func:`mpnc_jax.flight.fly`; metrics + timings."""
    from mpnc_jax.flight import fly, flight_metrics
    from mpnc_jax.scenario import flight_spec

    spec = flight_spec(sc, controller, int(n_steps))
    key = jax.random.PRNGKey(0) if key is None else key
    res = fly(spec, sc.s0, key, progress=False, jit_whole=not chunked)
    m = flight_metrics(res.records, res.final, spec)
    out = {k: m.get(k) for k in ("cost", "crashed", "crash_code", "crash_reason", "crash_time_s", "scored_steps",
                                 "rms_position_error", "position_units")}
    out["wall_seconds"] = res.wall_seconds
    out["compile_seconds"] = res.compile_seconds
    out["compute_per_sample_ms"] = 1e3 * res.wall_seconds / n_steps
    out["flight_compute_s"] = res.wall_seconds   # whole flight incl. the truth steps, compile excluded
    scored = np.asarray(res.records.scored, dtype=bool)
    out.update(_hover_offsets(np.asarray(res.records.e)[scored], sc.task, float(sc.model.dt)))
    if res.update_seconds is not None:
        lat = np.asarray(res.update_seconds)
        out["update_median_ms"] = 1e3 * float(np.median(lat))
        out["update_p95_ms"] = 1e3 * float(np.percentile(lat, 95))
        out["updates"] = int(lat.size)
        pi = res.plan_info
        if isinstance(pi, dict) and "train_cost_first" in pi:
            first = np.asarray(pi["train_cost_first"])
            last = np.asarray(pi["train_cost_last"])
            ok = np.isfinite(first) & np.isfinite(last) & (first > 0)
            # median relative drop of the horizon cost over one update's epochs, over the
            # updates whose costs are finite (None when there is none, e.g. after a crash)
            out["train_cost_drop_median"] = float(np.median(1.0 - last[ok] / first[ok])) if ok.any() else None
            out["train_updates_finite"] = int(ok.sum())
    return out, res


def _loop_row(r: dict, task) -> dict:
    """Table row of a :func:`python_loop_flight` result (position error where ``task``
    declares ``position_index``, in its ``position_units``)."""
    row = {k: r[k] for k in ("cost", "crashed", "crash_code", "crash_reason", "crash_time_s", "scored_steps")}
    if task.position_index is not None:
        pe = r["e"][:, np.asarray(task.position_index)]
        row["rms_position_error"] = float(np.sqrt(np.mean(np.sum(pe ** 2, axis=1))))
        row["position_units"] = task.position_units
    row["wall_seconds"] = r["wall_seconds"]
    row["compute_per_sample_ms"] = 1e3 * r["wall_seconds"] / max(r["scored_steps"], 1)
    row["update_median_ms"] = 1e3 * r["policy_seconds"]
    row["update_p95_ms"] = 1e3 * r["policy_p95_seconds"]
    row["updates"] = r["scored_steps"]
    row["flight_compute_s"] = r["policy_total_seconds"]
    row["flight_compute_cpu_s"] = r["policy_cpu_total_seconds"]
    for k in ("final_offset_ft", "hold_offset_mean_ft"):
        if k in r:
            row[k] = r[k]
    return row


def _nmpc_applies(sc, check) -> str | None:
    """Why the CasADi NMPC row does not apply to ``sc`` (None when it does)."""
    try:
        check(sc)
    except ValueError as exc:
        return f"skipped: helicopter only ({exc})"
    return None


def _missing(module: str, exc: Exception) -> dict:
    pkg = {"control": "python-control (module control)"}.get(module, module)
    return {"cost": "skipped", "skipped": f"{pkg} not installed ({exc}); pip install -e '.[peers]'"}


def options(quick: bool = False) -> argparse.ArgumentParser:
    """This benchmark's own options (the dispatcher adds --quick, --out, --cpu-devices)."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks peers", add_help=False)
    add_system_options(ap)
    ap.add_argument("--steps", type=int, default=None,
                    help=f"samples to fly (default: the whole path; quick {QUICK_STEPS})")
    ap.add_argument("--epochs", type=int, default=None, help=f"MPNC epochs (default 10; quick {QUICK_EPOCHS})")
    ap.add_argument("--only", default=None, help="comma list of row keys: sdre-jax, sdre-control, mpnc, nmpc, "
                    "nmpc-offset-free, nmpc-truth-lin, nmpc-level, pure-net, pure-net-slow, shooting, "
                    "shooting-exact (default: all but nmpc-level and shooting-exact); with --wind: "
                    f"{', '.join(MC_DEFAULT + MC_OPTIONAL)} (default {','.join(MC_DEFAULT)})")
    ap.add_argument("--seeds", type=int, default=None,
                    help="network seeds of the MPNC rows (mpnc, pure-net, pure-net-slow), one vmapped program; "
                         "default 8, quick 2")
    ap.add_argument("--horizon", type=int, default=25, help="NMPC horizon N (default 25)")
    ap.add_argument("--resolve", default="1", help="comma list of NMPC re-solve intervals, one row each "
                    "(samples between IPOPT solves; default 1: every sample)")
    ap.add_argument("--between", default="lq", choices=list(BETWEEN),
                    help="NMPC control between re-solves: lq (plan + the solve's time-varying LQ feedback, "
                         "default) or open-loop (the plan alone)")
    ap.add_argument("--wind", default=None, metavar="LEVEL",
                    help="turbulence mode: fly the peers on the --flights Monte-Carlo flights of mpnc montecarlo "
                         "--wind LEVEL --seed --mc-seed --uncertainty (helicopter: light, moderate, severe, none)")
    ap.add_argument("--flights", type=int, default=16, help="turbulence mode: flights (default 16)")
    ap.add_argument("--mc-seed", type=int, default=0, help="turbulence mode: mpnc montecarlo's --seed (default 0)")
    ap.add_argument("--uncertainty", type=float, default=0.0,
                    help="turbulence mode: mpnc montecarlo's --uncertainty (default 0)")
    ap.add_argument("--pareto-rows", action="store_true",
                    help="fly only the NMPC rows of python -m benchmarks pareto (pareto_items: horizon x "
                         "re-solve interval) into DIR/pareto.jsonl, which pareto --out DIR then resumes")
    return ap


def _resolves(opts, horizon: int) -> list[int]:
    """``--resolve`` as a list of ints in ``1 .. horizon`` (SystemExit otherwise)."""
    try:
        vals = [int(v) for v in str(opts.resolve).split(",")]
    except ValueError:
        vals = []
    if not vals or any(not 1 <= v <= horizon for v in vals):
        raise SystemExit(f"python -m benchmarks peers: error: --resolve {opts.resolve!r}: a comma list of integers "
                         f"in 1 .. --horizon ({horizon})")
    return vals


def _nmpc_label(key: str, horizon: int, resolve: int) -> str:
    """Row name of an NMPC variant: ``nmpc-offset-free``, ``nmpc-offset-free N15 r5`` (N and r when not 25 / 1)."""
    return key + (f" N{horizon}" if horizon != 25 else "") + (f" r{resolve}" if resolve != 1 else "")


#: IPOPT iteration limit of every NMPC row (the CPU-time limit is the sample time).
NMPC_ITER = 30


def _nmpc_model_text(key: str) -> str:
    return NMPC_VARIANTS[key][1].replace("OFFSET_FREE_GAIN", f"{OFFSET_FREE_GAIN:g}")


def _nmpc_fields(r: dict, task) -> dict:
    """Row fields of a :func:`casadi_nmpc_flight` result."""
    row = _loop_row(r, task)
    row.update({k: r[k] for k in ("build_seconds", "iterations_median", "iterations_p95", "failures",
                                  "ipopt_options", "solves", "resolve", "between")})
    row["update_median_ms"] = 1e3 * r["update_seconds"]
    row["update_p95_ms"] = 1e3 * r["update_p95_seconds"]
    row["between_median_ms"] = None if r["between_seconds"] is None else 1e3 * r["between_seconds"]
    row["updates"] = r["solves"]
    row["solve_median_ms"] = 1e3 * r["solve_seconds"]
    row["solve_p95_ms"] = 1e3 * r["solve_p95_seconds"]
    row["solve_total_s"] = r["solve_total_seconds"]
    row["solve_cpu_median_ms"] = 1e3 * r["solve_cpu_seconds"]
    row["solve_cpu_p95_ms"] = 1e3 * r["solve_cpu_p95_seconds"]
    row["ipopt_statuses"] = r["statuses"]
    if "bias_final" in r:
        row["bias_final"] = [float(v) for v in r["bias_final"]]
    return row


def _seed_fields(sc, controller, n: int, n_seeds: int) -> dict:
    """:func:`benchmarks.seeds.seed_row` fields of ``controller`` flown over network seeds ``0 .. n_seeds - 1``
    (one vmapped program, :func:`benchmarks.seeds.fly_seeds`), prefixed where they would clash."""
    from benchmarks.seeds import fly_seeds, seed_row
    from mpnc_jax.scenario import flight_spec

    res = fly_seeds(flight_spec(sc, controller, int(n)), sc.s0, n_seeds)
    return seed_row(res, float(sc.model.dt), getattr(sc.monitor, "reasons", None))


def run(quick: bool = False, out: str | None = None, argv=()) -> dict:
    """Run the peer comparison; ``out`` (from ``--out``) makes rows resumable (``peers.jsonl``).

    Options (after the name): ``--system NAME``, ``--speed V`` (default the helicopter at
    20 ft/s; the NMPC row only there), ``--steps N`` (samples to fly, default all or
    ``QUICK_STEPS`` with ``--quick``), ``--epochs E``, ``--only a,b`` (row keys:
    sdre-jax, sdre-control, mpnc, nmpc, pure-net, pure-net-slow (full mode only
    unless named), shooting; ``shooting-exact``, the shooting ablation with the exact
    gradient, runs only when named here).
    """
    from mpnc_jax.systems.helicopter.nmpc_casadi import check_scenario
    from mpnc_jax.baselines.shooting import ShootingMPC
    from mpnc_jax.mpnc.jacobians import Exact, SDCJacobian
    from mpnc_jax.scenario import make_controller, mpnc_controller

    opts = options(quick).parse_args(list(argv or []))
    from benchmarks.seeds import DEFAULT_SEEDS, QUICK_SEEDS, check_seeds

    n_seeds = check_seeds(opts.seeds if opts.seeds is not None else (QUICK_SEEDS if quick else DEFAULT_SEEDS),
                          "python -m benchmarks peers")
    if opts.horizon < 1:
        raise SystemExit(f"python -m benchmarks peers: error: --horizon must be >= 1, got {opts.horizon}")
    resolves = _resolves(opts, opts.horizon)

    t0 = time.perf_counter()
    _, sc, sys_settings = load_scenario(opts.system, opts.speed)
    setup_s = time.perf_counter() - t0
    dt = float(sc.model.dt)
    n = opts.steps or (min(QUICK_STEPS, sc.n_steps) if quick else sc.n_steps)
    epochs = opts.epochs or (QUICK_EPOCHS if quick else 10)
    if opts.pareto_rows:
        return _pareto_rows_only(sc, out, steps=opts.steps, quick=quick, sys_settings=sys_settings)
    if opts.wind is not None:
        store = RowStore(out, "peers")
        try:
            return run_turbulence(sc, opts, store, n=n, sys_settings=sys_settings, quick=quick)
        finally:
            store.close()
    only = set(opts.only.split(",")) if opts.only else None
    store = RowStore(out, "peers")
    base = {**sys_settings, "samples": n, "horizon": 25, "update": 5, "epochs": epochs}
    sys_key = "|".join(f"{k}={v}" for k, v in sys_settings.items())
    rows: list[dict] = []
    held: dict[str, Any] = {}

    def want(key):
        return only is None or key in only

    def add(name, settings, fn, needs: str | None = None, applies: Callable[[], str | None] | None = None):
        """Run (or resume) one row; a missing peer package gives a skipped row, not stored, and so
        does a row that does not apply to this system (``applies()`` returns why not)."""
        why = applies() if applies is not None else None
        if why:
            rows.append({"row": name, **settings, "cost": "skipped", "skipped": why, "status": "skipped"})
            return
        if needs is not None:
            try:
                importlib.import_module(needs)
            except ImportError as exc:
                rows.append({"row": name, **settings, **_missing(needs, exc), "status": "skipped"})
                return
        # row keys carry samples and epochs: quick and full rows in one --out never mix on resume
        rows.append(store.run(f"{name}:n{n}:e{epochs}:{sys_key}", {"row": name, **settings}, fn))

    # ---- SDRE: mpnc_jax vs python-control
    def sdre_jax():
        r, res = toolkit_flight(sc, make_controller("sdre", sc), n, chunked=False)
        held["sdre_res"] = res
        r["update_median_ms"] = r["compute_per_sample_ms"]
        r["updates"] = n
        return r

    if want("sdre-jax"):
        add("sdre-jax", {"method": "SDRE", "impl": "mpnc_jax (jit lax.scan)", **SDRE_INFO, **base, "update": 1,
                         "epochs": 0},
            sdre_jax)

    def sdre_control():
        if "sdre_res" not in held:   # resumed run: fly the reference again for the match check
            held["sdre_res"] = toolkit_flight(sc, make_controller("sdre", sc), n, chunked=False)[1]
        r = python_control_sdre_flight(sc, n, reference=held["sdre_res"])
        row = _loop_row(r, sc.task)
        row.update({k: r[k] for k in ("dlqr_seconds", "dlqr_fraction", "dlqr_failures", "match_samples",
                                      "match_max_scaled_dx", "match_max_du_rad", "match_tol", "match_ok")})
        jax_wall = held["sdre_res"].wall_seconds
        row["ratio"] = r["wall_seconds"] / jax_wall
        return row

    if want("sdre-control"):
        add("sdre-control", {"method": "SDRE", "impl": "python-control dlqr loop", **SDRE_INFO, **base, "update": 1,
                             "epochs": 0}, sdre_control, needs="control")

    # ---- MPNC level 3, paper settings (the plant package's optimizer: an Optimizer value,
    # so the alpha = 1 flight reuses the compiled update, alpha being a leaf)
    def seeded(ctrl):
        """Seed 0 with the chunked driver (compute, per-update latency), then all seeds as one vmapped
        program (cost statistics): ``cost`` is the mean over the seeds, ``seed0_cost`` the chunked flight's."""
        r, _ = toolkit_flight(sc, ctrl, n, chunked=True)
        r["seed0_cost"] = r.pop("cost")
        r.update(_seed_fields(sc, ctrl, n, n_seeds))
        r["cost"] = r["cost_mean"]
        r["crashed"] = bool(r["n_crashed"])
        return r

    def mpnc():
        return seeded(mpnc_controller(sc, level="3", epochs=epochs))

    if want("mpnc"):
        add("mpnc", {"method": "MPNC level 3", "impl": "mpnc_jax", **TRUTH_ROLLOUT_INFO, **base, "alpha": 0.7,
                     "seeds": n_seeds}, mpnc)

    # ---- CasADi NMPC variants (NMPC_VARIANTS; nmpc-level, the issue-13 model, only when named),
    # one row per --resolve interval
    nmpc_iter, nmpc_cpu, nmpc_N = NMPC_ITER, dt, int(opts.horizon)

    def nmpc_row(key, r_):
        def fn():
            r = casadi_nmpc_flight(sc, n, horizon=nmpc_N, max_iter=nmpc_iter, max_cpu_time=nmpc_cpu, resolve=r_,
                                   between=opts.between, **NMPC_VARIANTS[key][0])
            return _nmpc_fields(r, sc.task)
        return fn

    for key in NMPC_VARIANTS:
        if key == "nmpc-level" and (only is None or key not in only):
            continue
        if not want(key):
            continue
        for r_ in resolves:
            add(_nmpc_label(key, nmpc_N, r_),
                {"method": "NMPC", "impl": "CasADi+IPOPT multiple shooting, RK4 (exact Hessian)",
                 "model": _nmpc_model_text(key), "state_seen": NMPC_STATE_SEEN[key], **base, "horizon": nmpc_N,
                 "update": r_, "epochs": 0,
                 **({"resolve": r_, "between": opts.between} if r_ != 1 else {}),
                 "terminal_cost": "SDRE P at the previous plan's predicted end state",
                 "warm_start": "primal + dual (shifted), warm_start_init_point yes",
                 "ipopt_max_iter": nmpc_iter, "ipopt_max_cpu_time_s": nmpc_cpu, "rk4_substeps": 1},
                nmpc_row(key, r_), needs="casadi", applies=lambda: _nmpc_applies(sc, check_scenario))

    # ---- ablations
    def pure_net():
        return seeded(mpnc_controller(sc, level="3", epochs=epochs, alpha=1.0))

    if want("pure-net"):
        add("pure-net", {"method": "pure network (alpha=1)", "impl": "mpnc_jax", **TRUTH_ROLLOUT_INFO, **base,
                         "alpha": 1.0, "seeds": n_seeds}, pure_net)

    # the paper's rates were chosen with the SDRE term in the loop; without it the first
    # gradient step can overshoot, so the full run also flies the pure network at a tenth of them
    slow = mpnc_optimizer(sc).scaled(0.1)

    def pure_net_slow():
        return seeded(mpnc_controller(sc, level="3", epochs=epochs, alpha=1.0, optimizer=slow))

    if (only is None and not quick) or (only is not None and "pure-net-slow" in only):
        add("pure-net-slow", {"method": "pure network (alpha=1), rates / 10", "impl": "mpnc_jax",
                              **TRUTH_ROLLOUT_INFO, **base, "alpha": 1.0, "seeds": n_seeds,
                              "learning_rate": float(slow.hyperparams["learning_rate"])}, pure_net_slow)

    def shooting():
        ctrl = ShootingMPC.create(sc.weights, horizon=25, update=5, epochs=epochs, strategy=SDCJacobian(),
                                  optimizer=shooting_optimizer(sc), fallback_K=sc.lq_gain)
        r, _ = toolkit_flight(sc, ctrl, n, chunked=True)
        return r

    if want("shooting"):
        add("shooting", {"method": "shooting MPC (level-1 grad)", "impl": "mpnc_jax", **TRUTH_ROLLOUT_INFO, **base},
            shooting)

    def shooting_exact():
        ctrl = ShootingMPC.create(sc.weights, horizon=25, update=5, epochs=epochs, strategy=Exact(),
                                  optimizer=shooting_optimizer(sc), fallback_K=sc.lq_gain)
        r, _ = toolkit_flight(sc, ctrl, n, chunked=True)
        return r

    if only is not None and "shooting-exact" in only:   # opt-in: long compile
        add("shooting-exact", {"method": "shooting MPC (exact grad)", "impl": "mpnc_jax", **TRUTH_ROLLOUT_INFO,
                               **base}, shooting_exact)
    store.close()

    by = {r["row"]: r for r in rows}
    notes = [f"{describe_system(sys_settings)}: scenario set-up (cached per process where the system caches it) "
             f"{setup_s:.1f} s; {n} samples of {dt:g} s ({n * dt:.1f} s of flight)"]
    for r in rows:
        if r.get("skipped"):
            notes.append(f"SKIPPED {r['row']}: {r['skipped']}")
        if r.get("status") == "error":
            notes.append(f"ERROR {r['row']}: {r.get('error')}")
    sc_row = by.get("sdre-control", {})
    if "match_ok" in sc_row:
        notes.append(f"python-control vs mpnc_jax SDRE trajectory over the first {sc_row['match_samples']} samples: "
                     f"max |dx|/e_max = {sc_row['match_max_scaled_dx']:.2e} (tol {sc_row['match_tol']:.0e}, "
                     f"{'ok' if sc_row['match_ok'] else 'FAILED'}), max |du| = {sc_row['match_max_du_rad']:.2e} rad; "
                     f"dlqr {1e3 * sc_row['dlqr_seconds']:.2f} ms per call, {100 * sc_row['dlqr_fraction']:.0f}% "
                     f"of the loop, {sc_row['dlqr_failures']} fallbacks")
    for key in [r["row"] for r in rows if r["row"].startswith("nmpc")]:
        nm = by.get(key, {})
        if "solve_median_ms" in nm:
            notes.append(f"{key}: IPOPT alone {nm['solve_median_ms']:.1f} ms median / {nm['solve_p95_ms']:.1f} ms p95 "
                         f"per solve, {nm['iterations_median']:.0f} iterations median, {nm['failures']} of "
                         f"{nm['updates']} solves not successful (statuses {nm['ipopt_statuses']}); build "
                         f"{nm['build_seconds']:.1f} s; final hover offset "
                         f"{nm.get('final_offset_ft', float('nan')):.2f} ft")
    if any(k.startswith("nmpc") for k in by):
        notes.append("NMPC: terminal weight = SDRE P at the previous plan's predicted end state; yaw error unwrapped "
                     "once per solve; hard control bounds (no R_sat term needed); IPOPT options in each row")
    notes.append("update_*_ms: MPNC/pure-net/shooting one training update (every 5 samples); NMPC one solve "
                 "incl. targets + P (every sample, or every r samples in the rows 'r<r>': there also the LQ gains "
                 "along the plan; between_median_ms the samples in between); SDRE rows per-sample control time. "
                 "ratio: python-control loop wall / mpnc_jax SDRE flight wall (compile excluded from both)")
    if any("n_seeds" in r for r in rows):
        notes.append(f"MPNC rows (mpnc, pure-net*): cost = mean over {n_seeds} network seeds (PRNGKey(0..{n_seeds - 1}), "
                     "one vmapped program; cost_sd/min/max, n_crashed beside it); compute and latency from seed 0's "
                     "chunked flight (seed0_cost)")
    columns = ["row", "method", "impl", "model", "state_seen", "samples", "cost", "cost_sd", "n_seeds", "crashed",
               "crash_time_s",
               "crash_reason", "final_offset_ft", "hold_offset_mean_ft", "update_median_ms", "update_p95_ms",
               "updates", "flight_compute_s", "compute_per_sample_ms", "wall_seconds",
               "compile_seconds", "ratio", "status"]
    return {"rows": rows, "columns": columns, "notes": notes}


# --------------------------------------------------------------------------- rows of benchmarks pareto
#: (variant, horizon, re-solve interval) of the NMPC rows of ``python -m benchmarks pareto``.
PARETO_NMPC = (("nmpc", 25, 1), ("nmpc-offset-free", 25, 1), ("nmpc", 15, 1), ("nmpc-offset-free", 15, 1),
               ("nmpc", 25, 5), ("nmpc-offset-free", 25, 5), ("nmpc", 15, 5), ("nmpc-offset-free", 15, 5))
#: The quick run's subset: every sample at N 25, and every 5 samples at N 15.
PARETO_NMPC_QUICK = (("nmpc", 25, 1), ("nmpc", 15, 5))


def pareto_items(sc, *, steps, quick: bool, sys_key: str) -> list:
    """``(key, settings, fn)`` rows for :mod:`benchmarks.pareto`: the NMPC variants, horizon x re-solve
    interval (:data:`PARETO_NMPC`; helicopter with casadi only; none otherwise). ``compute_s`` is the
    flight's policy time (every solve with its targets and terminal weight, the LQ gains along the plan
    and the controls between solves), the quantity MPNC's row reports for its flight; the latency is
    per solve sample. Between re-solves the plan + LQ feedback (:data:`BETWEEN`'s default)."""
    try:
        import casadi  # noqa: F401
        from mpnc_jax.systems.helicopter.nmpc_casadi import check_scenario

        check_scenario(sc)
    except (ImportError, ValueError):
        return []
    n = sc.n_steps if steps is None else min(int(steps), sc.n_steps)
    items = []
    for variant, horizon, resolve in (PARETO_NMPC_QUICK if quick else PARETO_NMPC):
        opts, model_info = NMPC_VARIANTS[variant]
        label = f"{variant} N{horizon}" + (f" r{resolve}" if resolve != 1 else "")
        settings = {"controller": variant, "label": label, "horizon": horizon, "update": resolve,
                    "steps": n, "sees": f"{model_info}; {NMPC_STATE_SEEN[variant]}"}
        if resolve != 1:
            settings.update(resolve=resolve, between="lq")

        def fn(opts=opts, horizon=horizon, resolve=resolve):
            r = casadi_nmpc_flight(sc, n, horizon=horizon, resolve=resolve, **opts)
            return {"cost_mean": r["cost"], "n_seeds": 1, "n_crashed": int(bool(r["crashed"])),
                    "compute_s": r["policy_total_seconds"], "compute_cpu_s": r["policy_cpu_total_seconds"],
                    "wall_s": r["wall_seconds"],
                    "latency_median_ms": 1e3 * r["update_seconds"], "latency_p95_ms": 1e3 * r["update_p95_seconds"],
                    "latency_kind": "per update (one IPOPT solve + targets + terminal P"
                                    + (" + LQ gains along the plan)" if resolve != 1 else ")"),
                    "solve_median_ms": 1e3 * r["solve_seconds"], "solves": r["solves"],
                    "between_median_ms": None if r["between_seconds"] is None else 1e3 * r["between_seconds"],
                    "ipopt_cpu_median_ms": 1e3 * r["solve_cpu_seconds"], "ipopt_failures": r["failures"],
                    "iterations_median": r["iterations_median"]}

        key = f"{variant}|N={horizon}|" + (f"resolve={resolve}|" if resolve != 1 else "") + f"steps={n}|{sys_key}"
        items.append((key, settings, fn))
    return items


def _pareto_rows_only(sc, out, *, steps, quick: bool, sys_settings: dict) -> dict:
    """``peers --pareto-rows``: the :func:`pareto_items` rows alone, into ``out/pareto.jsonl`` (the store of
    ``python -m benchmarks pareto --out`` with the same keys, so that a pareto run resumes them)."""
    sys_key = "|".join(f"{k}={v}" for k, v in sys_settings.items())
    items = pareto_items(sc, steps=steps, quick=quick, sys_key=sys_key)
    store = RowStore(out, "pareto", progress_desc="pareto NMPC rows", total=len(items))
    rows = [store.run(key, settings, fn) for key, settings, fn in items]
    store.close()
    return {"rows": rows, "columns": ["label", "controller", "horizon", "update", "cost_mean", "compute_s",
                                      "latency_median_ms", "latency_p95_ms", "solve_median_ms", "solves",
                                      "between_median_ms", "iterations_median", "ipopt_failures", "n_crashed",
                                      "sees", "status"],
            "notes": [f"{describe_system(sys_settings)}: the NMPC rows of python -m benchmarks pareto only "
                      f"({len(items)} rows; pareto --out with the same DIR resumes them)"]}
