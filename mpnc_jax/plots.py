"""Plots of flights: the paper's Figure 5 (3-D path with target) and Figure 6 (controls).

Inputs are plain numpy arrays (from ``FlightResult.records`` or a saved ``.npz``),
so these work on saved runs too. Every function builds a ``matplotlib.figure.Figure``
without pyplot (no backend is selected, none is changed: safe headless and in
notebooks), writes it to ``path_png`` when one is given, and returns it. Position is NED in ft; plots show altitude
``h = -z`` upward, as in the paper. Controls are shown in degrees, absolute
commanded blade angles, with the limits drawn.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

def _finish(fig: Figure, path_png):
    fig.tight_layout()
    if path_png:
        fig.savefig(path_png, dpi=110)
    return fig


def plot_path_3d(paths: dict, target_xyz: np.ndarray, path_png: str | None = None, *,
                 title: str = "Position in the XYZ space", waypoints=None, frame: str = "NED", units: str = "ft"):
    """Figure 5: 3-D paths (``{label: (n, 3) xyz}``) against the target path ``(n, 3)``.

    ``frame``: "NED" (z down: the plot shows altitude ``-z`` upward, as the paper) or
    "ENU" (z up, plotted as is). ``units``: axis label units.
    """
    sign = -1.0 if frame.upper() == "NED" else 1.0
    fig = Figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    t = np.asarray(target_xyz)
    ax.plot(t[:, 0], t[:, 1], sign * t[:, 2], "k--", lw=1.2, label="target")
    for label, p in paths.items():
        p = np.asarray(p)
        ax.plot(p[:, 0], p[:, 1], sign * p[:, 2], lw=1.5, label=label)
    if waypoints is not None:
        for i, w in enumerate(np.asarray(waypoints)):
            ax.text(w[0], w[1], sign * w[2], str(i + 1), fontsize=8)
    ax.set_xlabel(f"x-position [{units}]")
    ax.set_ylabel(f"y-position [{units}]")
    ax.set_zlabel(f"altitude [{units}]" if sign < 0 else f"z-position [{units}]")
    ax.set_title(title)
    ax.legend(loc="upper left")
    return _finish(fig, path_png)


def plot_controls(t: np.ndarray, controls: dict, u_min, u_max, path_png: str | None = None, *, title: str = "Controls",
                  names=None, units: str = "", scale: float = 1.0):
    """Figure 6: absolute commanded controls (``{label: (n, n_u)}``) against time, the box dashed.

    ``u_min``, ``u_max`` (n_u,): the command box. ``scale`` multiplies values for display
    (e.g. 180/pi for rad shown in deg) and ``units`` labels them; ``names`` (n_u,).
    """
    lo, hi = np.asarray(u_min) * scale, np.asarray(u_max) * scale
    n_u = lo.size
    names = [f"u[{i}]" for i in range(n_u)] if names is None else list(names)
    fig = Figure(figsize=(8, 2 * n_u))
    axes = np.atleast_1d(fig.subplots(n_u, 1, sharex=True))
    for label, c in controls.items():
        c = np.asarray(c) * scale
        for i, ax in enumerate(axes):
            ax.plot(t[: len(c)], c[:, i], lw=1.2, label=label)
    for i, ax in enumerate(axes):
        ax.axhline(float(hi[i]), color="r", ls=":", lw=1)
        ax.axhline(float(lo[i]), color="r", ls=":", lw=1)
        ax.set_ylabel(f"{names[i]}\n[{units}]" if units else names[i], fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time [s]")
    return _finish(fig, path_png)


def plot_errors(t: np.ndarray, pos_err: dict, path_png: str | None = None, *, title: str = "Position error",
                units: str = "ft"):
    """Position-error norm against time (``{label: (n,)}`` in ``units``)."""
    fig = Figure(figsize=(8, 3.2))
    ax = fig.subplots()
    for label, e in pos_err.items():
        ax.plot(t[: len(e)], e, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"|position error| [{units}]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _finish(fig, path_png)


def plot_series(x, ys: dict, path_png: str | None = None, *, xlabel: str, ylabel: str, title: str = "", logy: bool = False):
    """Generic line plot (e.g. training cost per update)."""
    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    for label, y in ys.items():
        ax.plot(x[: len(y)], y, label=label)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _finish(fig, path_png)
