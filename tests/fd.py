"""Directional central finite differences, shared by the gradient tests.

``check_directional(f, x, g, ...)``: for ``n_dirs`` random unit directions ``v``
(numpy ``default_rng(seed)``), ``g @ v`` must equal ``(f(x + h v) - f(x - h v)) / 2h``.
Truncation is ~h^2 f''' and round-off ~eps |f| / h; with h = 1e-6 in float64 both
sit far below the default 1e-6 relative tolerance for smooth costs of order one.
"""
from __future__ import annotations

import numpy as np


def check_directional(f, x, g, *, n_dirs: int, h: float = 1e-6, rtol: float = 1e-6, atol: float = 0.0,
                      seed: int = 1) -> None:
    """``f``: flat parameters ``(n,)`` -> scalar; ``x (n,)`` the point; ``g (n,)`` the claimed gradient."""
    x, g = np.asarray(x, dtype=np.float64), np.asarray(g, dtype=np.float64)
    rng = np.random.default_rng(seed)
    for _ in range(n_dirs):
        v = rng.normal(size=x.shape)
        v /= np.linalg.norm(v)
        fd = (float(f(x + h * v)) - float(f(x - h * v))) / (2 * h)
        np.testing.assert_allclose(float(g @ v), fd, rtol=rtol, atol=atol)
