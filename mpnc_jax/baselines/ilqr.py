"""JAX-native peer (issue 13): receding-horizon iLQR on the truth plant, solved by ``diffilqrax``.

At every update (``plan``, every ``update_every`` samples; default every sample) the
controller solves, from the model state ``s = obs.m`` (``model.n_state``; for the
systems here the model *is* the truth plant, so this is the full truth state MPNC
trains through), the finite-horizon tracking problem over the MPNC horizon ``N``

    min_U  sum_{j<N} L(e_j, u_j)  +  e_N' P e_N                       (eqs. 3, 10)
    s_{j+1} = model.step(s_j, u_j),   e_j = task.tracking_error(model.observe(s_j), k + j)

with ``L`` :func:`mpnc_jax.mpnc.cost.stage_cost` (the scenario's ``Q``, ``R``, ``R_sat``)
and the target previewed over samples ``k .. k + N`` (the task's desired states,
possibly state-dependent as the helicopter's body-frame projection). The solver is
:func:`diffilqrax.ilqr.ilqr_solver` (iLQR: Levenberg-Marquardt regularized Riccati
backward pass, Armijo backtracking line search, KKT stopping test), not code of this
package. Its line search is called with ``alpha_init=2`` so that the first step tried is
the full Newton step ``alpha = 1`` (diffilqrax's default tries ``alpha = 0.5`` first,
which halves the distance to the optimum per iteration even on a linear-quadratic
problem; ``alpha = 1`` solves that in one iteration).

Conventions and choices:

* ``U (N, n_u)``: control *deviations* from ``model.u_trim`` (as every controller here).
* Terminal weight ``P (n_x, n_x)`` (``terminal="sdre"``): the SDRE Riccati solution
  ``P(x_N)`` at the end state of the warm start's rollout, held constant during the solve
  (iLQR needs the Hessian of the terminal cost; the implicit Riccati VJP has no
  second-order rule). ``terminal="none"``: no terminal cost.
* Cost Hessian (``hessian``): ``"gauss-newton"`` (default) uses
  ``2 J_e' Q J_e`` and ``2 R + 2 J_o' R_sat J_o`` (``J_e = de/ds``, ``J_o = du_over/du``),
  positive semi-definite by construction; ``"exact"`` the full Hessian of the stage
  cost (diffilqrax's ``jacfwd(jacrev)``; includes the curvature of ``e(s)``). The dynamics enter to first
  order only (iLQR, not DDP). The terminal cost's Hessian is always exact (diffilqrax
  computes it itself).
* Control bounds: diffilqrax has no box constraints. The bound enters softly through
  eq. 3's saturation penalty ``u_over' R_sat u_over`` and the plant's own saturation
  inside ``step``; with ``clip=True`` the applied deviation is additionally clipped to
  the box ``[u_min, u_max] - u_trim`` (a plant that saturates at that box responds the
  same; only the scored overshoot penalty changes). Default ``clip=False``: what MPNC and SDRE are scored on.
* Warm start: the plan of the previous update shifted by the samples elapsed (last
  control repeated at the tail). At the first update (``init_guess``): the controls of
  the SDRE feedback flown on the model over the horizon (``"sdre"``, default; from
  zeros the cart-pole's pole falls through several turns and iLQR needs tens of
  iterations), or zeros (trim).
* Between updates ``act`` applies ``U[k - k_plan]`` open loop.

Importing this module does not import diffilqrax; building the controller does (and
diffilqrax's import sets ``jax_enable_x64`` to True, which this package needs anyway,
and ``jax_disable_jit`` to False, process-wide). A solve that ends non-finite keeps the shifted warm start.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from mpnc_jax import pytree
from mpnc_jax.control.controller import Controller, check_receding_horizon
from mpnc_jax.control.sdre import SDRE
from mpnc_jax.mpnc.cost import CostWeights, stage_cost, terminal_cost

__all__ = ["ILQRState", "ILQRController", "HESSIANS", "TERMINALS", "require_diffilqrax"]

HESSIANS = ("gauss-newton", "exact")
TERMINALS = ("sdre", "none")
INIT_GUESSES = ("sdre", "zeros")


def require_diffilqrax():
    """Import and return ``diffilqrax.ilqr`` (ImportError with the install line if missing)."""
    try:
        from diffilqrax import ilqr as dilqr
    except ImportError as err:   # pragma: no cover - depends on the environment
        raise ImportError(f"ILQRController needs diffilqrax (pip install diffilqrax, or the [peers] extra): {err}") \
            from err
    return dilqr


class ILQRState(pytree.PyTreeNode):
    """Controller state: ``U (N, n_u)`` current plan (deviations from trim), ``k0 ()`` int32
    sample it starts at."""

    U: jax.Array
    k0: jax.Array


class ILQRController(Controller):
    """Receding-horizon iLQR (module docstring). Build with :meth:`create` or :meth:`for_scenario`.

    Fields: ``weights`` (eq. 3), ``sdre`` (for the terminal ``P`` only); static ``horizon``
    ``N``, ``max_iter`` (iLQR iterations per solve), ``kkt_tol`` (diffilqrax's stopping
    test on ``max|dL/dU|`` and ``max|hu|``), ``hessian``, ``terminal``, ``clip``,
    ``linesearch`` (diffilqrax's ``"backtrack"`` or ``"parallel"``), ``init_guess``; ``update_every`` the
    re-solve interval (``1 <= update_every <= horizon``).
    """

    weights: CostWeights
    sdre: SDRE
    horizon: int = pytree.field(pytree_node=False, default=25)
    max_iter: int = pytree.field(pytree_node=False, default=10)
    kkt_tol: float = pytree.field(pytree_node=False, default=1e-6)
    hessian: str = pytree.field(pytree_node=False, default="gauss-newton")
    terminal: str = pytree.field(pytree_node=False, default="sdre")
    clip: bool = pytree.field(pytree_node=False, default=False)
    linesearch: str = pytree.field(pytree_node=False, default="backtrack")
    init_guess: str = pytree.field(pytree_node=False, default="sdre")

    plans = True

    def __post_init__(self):
        check_receding_horizon(self, "ILQRController", ("horizon", "max_iter"))
        if not (isinstance(self.kkt_tol, float) and self.kkt_tol > 0):
            raise ValueError(f"ILQRController: kkt_tol must be a positive float, got {self.kkt_tol!r}")
        if self.hessian not in HESSIANS:
            raise ValueError(f"ILQRController: hessian must be one of {HESSIANS}, got {self.hessian!r}")
        if self.terminal not in TERMINALS:
            raise ValueError(f"ILQRController: terminal must be one of {TERMINALS}, got {self.terminal!r}")
        if self.linesearch not in ("backtrack", "parallel"):
            raise ValueError(f"ILQRController: linesearch must be 'backtrack' or 'parallel', got {self.linesearch!r}")
        if self.init_guess not in INIT_GUESSES:
            raise ValueError(f"ILQRController: init_guess must be one of {INIT_GUESSES}, got {self.init_guess!r}")

    @classmethod
    def create(cls, weights: CostWeights, *, horizon: int = 25, update: int = 1, max_iter: int = 10,
               kkt_tol: float = 1e-6, hessian: str = "gauss-newton", terminal: str = "sdre", clip: bool = False,
               linesearch: str = "backtrack", init_guess: str = "sdre", fallback_K=None) -> "ILQRController":
        """iLQR MPC re-solved every ``update`` samples over ``horizon`` samples.

        ``fallback_K (n_u, n_x)``: the SDRE fallback gain for the terminal ``P`` where the
        Riccati solve is not certified (see :mod:`mpnc_jax.control.sdre`). Imports
        diffilqrax (ImportError with the install line if it is missing).
        """
        require_diffilqrax()
        return cls(weights=weights, sdre=SDRE(weights.Q, weights.R, fallback_K), horizon=int(horizon),
                   max_iter=int(max_iter), kkt_tol=float(kkt_tol), hessian=str(hessian), terminal=str(terminal),
                   clip=bool(clip), linesearch=str(linesearch), init_guess=str(init_guess), update_every=int(update))

    @classmethod
    def for_scenario(cls, sc, *, horizon: int | None = None, **options) -> "ILQRController":
        """The peer for scenario ``sc``: its weights, its LQ gain as SDRE fallback, and the
        horizon of its MPNC (``sc.mpnc_defaults``, else :func:`mpnc_jax.scenario.mpnc_defaults`)
        unless ``horizon`` is given. Other ``options`` go to :meth:`create`."""
        from mpnc_jax.scenario import mpnc_defaults

        if horizon is None:
            horizon = {**mpnc_defaults(), **sc.mpnc_defaults}["horizon"]
        return cls.create(sc.weights, horizon=int(horizon), fallback_K=sc.lq_gain, **options)

    # ------------------------------------------------------------------ pieces

    def _system(self, model, task):
        """The diffilqrax ``System`` of one solve; ``theta = (k (), P (n_x, n_x))``."""
        from diffilqrax.typs import ModelDims, System

        w = self.weights

        def err(t, s, k):
            return task.tracking_error(model.observe(s), k + jnp.asarray(t, jnp.int32))

        def cost(t, s, u, theta):
            k, _ = theta
            return stage_cost(model, w, err(t, s, k), u)

        def costf(s, theta):
            k, P = theta
            return terminal_cost(P, task.tracking_error(model.observe(s), k + self.horizon))

        def dynamics(t, s, u, theta):
            del t, theta
            return model.step(s, u)

        def lin_dyn(t, s, u, theta):
            del t, theta
            return jax.jacfwd(model.step, argnums=(0, 1))(s, u)

        def gauss_newton(t, s, u, theta):
            k, _ = theta
            Je = jax.jacfwd(err, argnums=1)(t, s, k)            # (n_x, n_state)
            Jo = jax.jacfwd(model.u_over)(u)                    # (n_u, n_u)
            Cxx = 2.0 * Je.T @ w.Q @ Je
            Cuu = 2.0 * w.R + 2.0 * Jo.T @ w.R_sat @ Jo
            Cxu = jnp.zeros((s.shape[0], u.shape[0]), s.dtype)
            return (Cxx, Cxu), (Cxu.T, Cuu)

        dims = ModelDims(n=model.n_state, m=model.n_u, horizon=self.horizon, dt=float(model.dt))
        quad_cost = gauss_newton if self.hessian == "gauss-newton" else None   # None: diffilqrax's exact Hessian
        return System(cost=cost, costf=costf, dynamics=dynamics, dims=dims, lin_dyn=lin_dyn, quad_cost=quad_cost)

    def rollout(self, model, U, s):
        """States ``(N + 1, n_state)`` of ``model.step`` from ``s`` under ``U (N, n_u)``."""
        def body(s, u):
            s1 = model.step(s, u)
            return s1, s1

        _, S = lax.scan(body, s, U)
        return jnp.concatenate([s[None], S], axis=0)

    def terminal_P(self, model, task, s_N):
        """Terminal weight ``(n_x, n_x)``: SDRE ``P`` at ``observe(s_N)``, or zeros (``terminal="none"``)."""
        x = model.observe(s_N)
        if self.terminal == "none":
            return jnp.zeros((model.n_x, model.n_x), x.dtype)
        return lax.stop_gradient(self.sdre.gain(model.sdc, x).P)

    def solve(self, model, task, U0, s, k, P=None):
        """One iLQR solve from model state ``s (n_state,)`` at sample ``k`` with warm start ``U0 (N, n_u)``.

        ``P (n_x, n_x)``: terminal weight (default :meth:`terminal_P` at the end of ``U0``'s
        rollout). Returns ``(U (N, n_u), X (N + 1, n_state), info)`` with ``info`` scalars:
        ``cost_first`` (J of ``U0``), ``cost_last`` (J of ``U``), ``iters`` (int32),
        ``converged`` (bool, diffilqrax's KKT test), ``ok`` (bool, finite result kept).
        """
        dilqr = require_diffilqrax()
        from diffilqrax.typs import iLQRParams

        k = jnp.asarray(k, jnp.int32)
        if P is None:
            P = self.terminal_P(model, task, self.rollout(model, U0, s)[-1])
        system = self._system(model, task)
        (X, U, _), J, costs, converged, iters = dilqr.ilqr_solver(
            system, iLQRParams(x0=s, theta=(k, P)), U0, max_iter=self.max_iter, kkt_tol=self.kkt_tol,
            linesearch=self.linesearch, alpha_init=2.0, return_info=True)
        ok = jnp.isfinite(J) & jnp.all(jnp.isfinite(U))
        U = jnp.where(ok, U, U0)
        return U, X, {"cost_first": costs[0], "cost_last": J, "iters": jnp.asarray(iters, jnp.int32),
                      "converged": converged, "ok": ok}

    # ------------------------------------------------------------------ protocol

    def sdre_rollout(self, model, task, s, k):
        """Controls ``(N, n_u)`` of the SDRE feedback ``u_j = -K(x_j) e_j`` flown on ``model``
        from ``s`` at sample ``k`` (the first update's warm start, ``init="sdre"``)."""
        k = jnp.asarray(k, jnp.int32)

        def body(s, j):
            x = model.observe(s)
            u = self.sdre.control(model.sdc, x, task.tracking_error(x, k + j))
            return model.step(s, u), u

        _, U = lax.scan(body, s, jnp.arange(self.horizon, dtype=jnp.int32))
        return lax.stop_gradient(U)

    def init(self, model, task, m0, key):
        del key
        m0 = jnp.asarray(m0)
        if self.init_guess == "sdre":   # static switch
            U = self.sdre_rollout(model, task, m0, 0)
            U = jnp.where(jnp.all(jnp.isfinite(U)), U, 0.0)
        else:
            U = jnp.zeros((self.horizon, model.n_u), m0.dtype)
        return ILQRState(U, jnp.zeros((), jnp.int32))

    def plan(self, model, task, state, obs, k):
        k = jnp.asarray(k, jnp.int32)
        N = self.horizon
        src = jnp.clip(jnp.arange(N, dtype=jnp.int32) + (k - state.k0), 0, N - 1)
        U, _, info = self.solve(model, task, state.U[src], obs.m, k)
        return ILQRState(U, k), info

    def act(self, model, task, state, obs, k):
        i = jnp.clip(jnp.asarray(k, jnp.int32) - state.k0, 0, self.horizon - 1)
        u = state.U[i]
        if self.clip:   # static switch
            u = jnp.clip(model.u_trim + u, model.u_min, model.u_max) - model.u_trim
        return u, state, {}
