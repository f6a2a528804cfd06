"""One MPNC horizon: the truth plant under the composite law (eq. 5), cost eq. 4.

    x_k = observe(s_k),  e_k = task.tracking_error(x_k, k0 + k)
    u_k = alpha * Nnet(x_k, e_k; w) - (1 - alpha) * K_k e_k
    s_{k+1} = step(s_k, u_k)                                  k = 0 .. N-1
    J = sum_k L(e_k, u_k) + [use_cost_to_go] e_N' P_N e_N

``K_k``, ``P_N`` and how each step is differentiated come from the per-epoch rule
of a Jacobian strategy (``strategy.first`` / ``strategy.later``, see
:mod:`mpnc_jax.mpnc.jacobians`); the loop is one ``lax.scan``. With the
cost-to-go on, the scan runs ``N + 1`` evaluations of the rule's matrices: the
last one, at ``x_N``, only supplies ``P_N`` (its stage cost is not counted and
the state after it is discarded), so the program holds one SDC + Riccati call
site instead of two (a faster compile, ``benchmarks/RESULTS.md``), for one extra
truth step per epoch.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from mpnc_jax.mpnc.cost import stage_cost, terminal_cost
from mpnc_jax.mpnc.jacobians import JacobianCache, StepMatrices
from mpnc_jax.mpnc.policy import composite


class RolloutAux(NamedTuple):
    """Per-horizon by-products. ``N`` steps, leading axis over steps.

    stage: (N,) stage costs; terminal: () cost-to-go (0 when switched off);
    x: (N + 1, n_x) controller states; u: (N, n_u) controls; e: (N + 1, n_x) errors;
    mats: :class:`StepMatrices` stacked (N, ...); P: (n_x, n_x) terminal Riccati
    solution (the cached one passed through when the cost-to-go is off);
    s_final: (n_state,) truth state after the N steps.
    """

    stage: jax.Array
    terminal: jax.Array
    x: jax.Array
    u: jax.Array
    e: jax.Array
    mats: StepMatrices
    P: jax.Array
    s_final: jax.Array


def rollout(plant, task, policy, params, s0, k0, weights, sdre, cfg, rule, cache: JacobianCache):
    """Receding-horizon cost ``J`` (eq. 4) of one horizon and its :class:`RolloutAux`.

    Args:
      plant: the controller's model (:class:`mpnc_jax.systems.base.Plant`).
      task: :class:`mpnc_jax.systems.base.Task` (desired state, tracking error).
      policy: :class:`mpnc_jax.mpnc.policy.Policy`; params: its flax parameters.
      s0: (n_state,) truth state at the horizon start; k0: its sample index.
      weights: :class:`mpnc_jax.mpnc.cost.CostWeights`.
      sdre: :class:`mpnc_jax.control.sdre.SDRE` design (Q, R, optional fallback gain).
      cfg: :class:`mpnc_jax.mpnc.train.MPNCConfig` (horizon, alpha, use_cost_to_go).
      rule: a per-epoch rule, ``strategy.first`` or ``strategy.later``.
      cache: :class:`JacobianCache` the rule may read.

    Returns ``(J, aux)``; differentiable in ``params`` as the rule prescribes.
    """
    N = cfg.horizon
    k0 = jnp.asarray(k0)
    ctg = bool(cfg.use_cost_to_go)   # static switch, resolved at trace time
    L = N + 1 if ctg else N          # scan length: + the terminal evaluation at x_N
    ks = k0 + jnp.arange(L, dtype=k0.dtype)
    cached = StepMatrices(cache.Phi, cache.Gamma, cache.K)
    valid = cache.valid
    if ctg:   # a dummy, invalid cache entry for the terminal evaluation
        cached = jax.tree.map(lambda a: jnp.concatenate([a, jnp.zeros_like(a[:1])]), cached)
        valid = jnp.concatenate([valid, jnp.zeros((1,), valid.dtype)])

    def body(s, inp):
        k, c_k, v_k = inp
        x = plant.observe(s)
        e = task.tracking_error(x, k)
        m, P = rule.matrices(plant, sdre, x, c_k, v_k, cache.P)
        u = composite(cfg.alpha, policy(params, x, e), m.K, e)
        if ctg:
            last = k == k0 + N
            # The terminal evaluation steps the plant too (a select, not a lax.cond:
            # measured, the cond version compiled 1.6 s slower), at zero control
            # deviation, and keeps s_N: the extra step is discarded.
            s_next = jnp.where(last, s, rule.advance(plant, s, jnp.where(last, jnp.zeros_like(u), u), m))
        else:
            s_next = rule.advance(plant, s, u, m)
        return s_next, (stage_cost(plant, weights, e, u), m, P, x, u, e)

    sN, (stage, mats, Ps, xs, us, es) = lax.scan(body, s0, (ks, cached, valid))
    if ctg:
        P = Ps[N]
        stage, mats, us = stage[:N], jax.tree.map(lambda a: a[:N], mats), us[:N]
        term = terminal_cost(P, es[N])
    else:
        xN = plant.observe(sN)
        es = jnp.concatenate([es, task.tracking_error(xN, k0 + N)[None]])
        xs = jnp.concatenate([xs, xN[None]])
        P = cache.P
        term = jnp.zeros((), stage.dtype)
    J = jnp.sum(stage) + term
    aux = RolloutAux(stage, term, xs, us, es, mats, P, sN)
    return J, aux
