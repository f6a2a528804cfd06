"""MPNC network and composite law: an independent numpy forward pass, eq. 5 limits, features."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax.mpnc.policy import Policy, composite, concat_features
from mpnc_jax.systems.helicopter.scenario import helicopter_features


def _numpy_forward(params, z):
    p = jax.tree.map(np.asarray, params)["params"]
    h = np.tanh(z @ p["hidden"]["kernel"] + p["hidden"]["bias"])
    return h @ p["out"]["kernel"] + p["out"]["bias"]


def test_forward_matches_numpy_and_scales():
    n_x, n_u, hidden = 3, 2, 7
    z_scale = jnp.array([1.0, 2.0, 4.0, 1.0, 0.5, 3.0])
    u_scale = jnp.array([0.3, 2.0])
    pol = Policy.create(n_u, hidden, z_scale=z_scale, u_scale=u_scale, init_scale=1.0)
    params = pol.init(jax.random.PRNGKey(0), n_x)
    shapes = jax.tree.map(jnp.shape, params)["params"]
    assert shapes["hidden"]["kernel"] == (2 * n_x, hidden) and shapes["out"]["kernel"] == (hidden, n_u)
    x, e = jnp.array([0.1, -0.4, 2.0]), jnp.array([0.5, 0.0, -1.0])
    z = np.concatenate([np.asarray(x), np.asarray(e)]) / np.asarray(z_scale)
    np.testing.assert_allclose(np.asarray(pol(params, x, e)), np.asarray(u_scale) * _numpy_forward(params, z),
                               rtol=1e-12)


def test_small_initial_output():
    """init_scale scales the output layer: 1e-3 times the output of init_scale = 1."""
    x, e = jnp.array([0.3, -0.2, 1.0]), jnp.array([1.0, 0.5, -0.5])
    big = Policy.create(2, 50, init_scale=1.0)
    small = Policy.create(2, 50)                   # default 1e-3
    key = jax.random.PRNGKey(4)
    ub = big(big.init(key, 3), x, e)
    us = small(small.init(key, 3), x, e)
    np.testing.assert_allclose(np.asarray(us), 1e-3 * np.asarray(ub), rtol=1e-9)
    assert float(jnp.max(jnp.abs(us))) < 1e-2


def test_composite_eq5_limits():
    rng = np.random.default_rng(0)
    u_net = jnp.asarray(rng.normal(size=4))
    K = jnp.asarray(rng.normal(size=(4, 12)))
    e = jnp.asarray(rng.normal(size=12))
    np.testing.assert_allclose(np.asarray(composite(0.0, u_net, K, e)), -np.asarray(K) @ np.asarray(e), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(composite(1.0, u_net, K, e)), np.asarray(u_net), rtol=1e-14)
    a = 0.7
    np.testing.assert_allclose(np.asarray(composite(a, u_net, K, e)),
                               a * np.asarray(u_net) - (1 - a) * np.asarray(K) @ np.asarray(e), rtol=1e-13)


def test_helicopter_features_layout():
    # controller order (u, w, q, theta, v, p, phi, r, psi, x, y, z)
    names = ["u", "w", "q", "theta", "v", "p", "phi", "r", "psi", "x", "y", "z"]
    vals = {n: 0.1 * (i + 1) for i, n in enumerate(names)}
    x = jnp.asarray([vals[n] for n in names])
    e = jnp.arange(12.0) - 5.0
    f = np.asarray(helicopter_features(x, e))
    expect = [vals[n] for n in ("u", "v", "w", "p", "q", "r")]
    expect += [np.sin(vals[n]) for n in ("psi", "theta", "phi")] + [np.cos(vals[n]) for n in ("psi", "theta", "phi")]
    np.testing.assert_allclose(f[:12], expect, rtol=1e-14)
    np.testing.assert_array_equal(f[12:], np.asarray(e))
    assert f.shape == (24,)
    # inertial position enters only through e
    x2 = x.at[9:].set(123.0)
    np.testing.assert_array_equal(np.asarray(helicopter_features(x2, e)), f)
    with pytest.raises(ValueError, match="shape"):
        helicopter_features(x[:11], e)
    pol = Policy.create(4, 5, features=helicopter_features)
    assert jax.tree.map(jnp.shape, pol.init(jax.random.PRNGKey(0), 12))["params"]["hidden"]["kernel"] == (24, 5)


def test_bad_sizes():
    with pytest.raises(ValueError, match="hidden"):
        Policy.create(2, 0)
    np.testing.assert_array_equal(np.asarray(concat_features(jnp.ones(2), jnp.zeros(2))), [1, 1, 0, 0])
