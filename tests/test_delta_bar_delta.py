"""Delta-bar-delta (Jacobs 1988) against a hand-written numpy recursion, and on a quadratic."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mpnc_jax.mpnc.optim import delta_bar_delta, scale_by_delta_bar_delta


def _numpy_reference(w0, grads_fn, steps, lr, kappa, phi, theta, lo, hi):
    """Jacobs' rule written out per weight with explicit branches."""
    w = np.array(w0, float)
    eps = np.full_like(w, lr)
    bar = np.zeros_like(w)
    out = []
    for _ in range(steps):
        g = grads_fn(w)
        for i in range(w.size):
            if bar[i] * g[i] > 0:
                eps[i] = eps[i] + kappa
            elif bar[i] * g[i] < 0:
                eps[i] = eps[i] * (1.0 - phi)
            eps[i] = min(max(eps[i], lo), hi)
        w = w - eps * g
        bar = (1.0 - theta) * g + theta * bar
        out.append((w.copy(), eps.copy()))
    return out


def test_matches_numpy_reference_recursion():
    A = np.array([[3.0, 0.5, 0.0], [0.5, 1.0, -0.2], [0.0, -0.2, 0.2]])
    b = np.array([1.0, -2.0, 0.5])
    grad_np = lambda w: A @ w - b
    kw = dict(lr=0.3, kappa=0.1, phi=0.3, theta=0.6, lo=1e-4, hi=0.9)
    ref = _numpy_reference([2.0, -1.0, 3.0], grad_np, 12, **kw)

    opt = delta_bar_delta(kw["lr"], kw["kappa"], kw["phi"], kw["theta"], kw["lo"], kw["hi"])
    params = {"w": jnp.array([2.0, -1.0, 3.0])}
    state = opt.init(params)
    grad = jax.grad(lambda p: 0.5 * p["w"] @ jnp.asarray(A) @ p["w"] - jnp.asarray(b) @ p["w"])
    step = jax.jit(lambda p, s: opt.update(grad(p), s, p))
    saw = {"up": False, "down": False, "clip": False}
    eps_prev = np.full(3, kw["lr"])
    for w_ref, eps_ref in ref:
        updates, state = step(params, state)
        params = optax.apply_updates(params, updates)
        np.testing.assert_allclose(np.asarray(params["w"]), w_ref, rtol=1e-13, atol=1e-14)
        eps = np.asarray(state[0].rates["w"])
        np.testing.assert_allclose(eps, eps_ref, rtol=1e-13)
        saw["up"] |= bool(np.any(eps > eps_prev + 1e-12))
        saw["down"] |= bool(np.any(eps < eps_prev - 1e-12))
        saw["clip"] |= bool(np.any(np.isclose(eps, kw["hi"])))
        eps_prev = eps
    assert all(saw.values()), saw      # every branch of the rule was exercised


def test_scale_by_is_positive_step():
    t = scale_by_delta_bar_delta(0.1)
    g = {"a": jnp.array([1.0, -2.0])}
    u, _ = t.update(g, t.init(g))
    np.testing.assert_allclose(np.asarray(u["a"]), [0.1, -0.2])


def test_beats_sgd_on_ill_conditioned_quadratic():
    """f = 0.5 (w1^2 + 1e-3 w2^2): one SGD rate cannot serve both directions."""
    h = jnp.array([1.0, 1e-3])
    f = lambda w: 0.5 * jnp.sum(h * w ** 2)
    w0 = jnp.array([1.0, 1.0])

    def run(opt, steps=300):
        def body(c, _):
            w, s = c
            u, s = opt.update(jax.grad(f)(w), s, w)
            return (w + u, s), None
        (w, _), _ = jax.lax.scan(body, (w0, opt.init(w0)), None, length=steps)
        return float(f(w))

    f_sgd = run(optax.sgd(1.0))            # the largest stable-ish SGD rate for h1 = 1
    f_dbd = run(delta_bar_delta(1.0, kappa=1.0, phi=0.5, theta=0.7, max_rate=2000.0))
    assert f_dbd < 1e-3 * f_sgd, (f_dbd, f_sgd)


@pytest.mark.parametrize("kw", [dict(phi=1.0), dict(theta=-0.1), dict(kappa=-1.0),
                                dict(min_rate=1.0, max_rate=0.1), dict(learning_rate=float("nan"))])
def test_bad_hyperparameters(kw):
    with pytest.raises(ValueError, match="delta-bar-delta"):
        delta_bar_delta(**kw)
