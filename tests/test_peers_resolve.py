"""NMPC peer, issue 13 items 3-4: re-solve interval, LQ feedback between solves, and the Monte-Carlo
flights reproduced in the Python loop.

References: a hand-written per-sample NMPC loop (the pre-``resolve`` flight: solve at every sample,
primal + dual warm start shifted by one); central differences of the NLP's solution for the LQ
feedback gain; :func:`mpnc_jax.montecarlo.run_montecarlo`'s own flights for the perturbed loop.
Helicopter flights here are short (10-30 samples, small horizons) to keep each test well under 60 s.
"""
from __future__ import annotations

import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpnc_jax.mpnc.cost import CostWeights
from mpnc_jax.systems.helicopter import design
from mpnc_jax.systems.helicopter.params import HelicopterParams

pytest.importorskip("casadi")

X_SCALE = np.array([30.0, 8.0, 0.4, 0.5, 10.0, 0.4, 0.6, 0.4, 4.0, 200.0, 200.0, 200.0])


@pytest.fixture(scope="module")
def heli():
    from mpnc_jax import registry

    system = registry.get("helicopter")
    return system, system.build()


@pytest.mark.timeout(60)
def test_resolve_1_is_the_per_sample_nmpc(heli):
    """resolve=1 (the default) flies exactly the per-sample NMPC: same cost, states and controls as an
    independent loop that solves at every sample with the previous plan's end state for P."""
    from benchmarks.peers import casadi_nmpc_flight, python_loop_flight
    from mpnc_jax.scenario import sdre_design
    from mpnc_jax.systems.helicopter.nmpc_casadi import CasadiNMPC, target_rows

    _, sc = heli
    n, N = 10, 6
    r1 = casadi_nmpc_flight(sc, n, horizon=N, resolve=1)
    nmpc = CasadiNMPC(sc.model, sc.weights, horizon=N, max_iter=30, max_cpu_time=float(sc.model.dt))
    des = sdre_design(sc)
    P_of = jax.jit(lambda x: des.gain(sc.model.sdc, x).P)

    def policy(s, x, e, k):
        T = np.asarray(target_rows(sc.task, k, N))
        xN = nmpc.terminal_state_guess()
        if xN is None:
            xN = x.copy()
            xN[design.IPSI] = T[-1, 6]
        return nmpc.solve(x, T, np.asarray(P_of(jnp.asarray(xN))))

    ref = python_loop_flight(sc, policy, n)
    assert r1["solves"] == n and r1["resolve"] == 1 and r1["between_seconds"] is None
    assert r1["cost"] == ref["cost"]
    np.testing.assert_array_equal(r1["u"], ref["u"])
    np.testing.assert_array_equal(r1["x"], ref["x"])


@pytest.mark.timeout(60)
def test_resolve_k_solves_ceil_n_over_k_times(heli):
    """resolve=k solves at samples 0, k, 2k, ...: ceil(n/k) solves; between them the open-loop
    variant applies the stored plan (differs from the per-sample flight), resolve > N is refused."""
    from benchmarks.peers import casadi_nmpc_flight

    _, sc = heli
    n, N = 11, 6
    base = casadi_nmpc_flight(sc, n, horizon=N, resolve=1)
    for k, between in ((4, "lq"), (3, "open-loop"), (6, "lq")):
        r = casadi_nmpc_flight(sc, n, horizon=N, resolve=k, between=between)
        assert r["solves"] == math.ceil(n / k), (k, r["solves"])
        assert r["scored_steps"] == n and not r["crashed"]
        assert r["between_seconds"] is not None and r["between"] == between
        # the first solve is the same problem: same first control
        np.testing.assert_array_equal(r["u"][0], base["u"][0])
        assert not np.array_equal(r["u"], base["u"])
    with pytest.raises(ValueError, match="resolve"):
        casadi_nmpc_flight(sc, n, horizon=N, resolve=N + 1)


def _hover_nmpc(N, **kw):
    from mpnc_jax.systems.helicopter import nmpc_casadi as nc

    lim = np.deg2rad([20.0, 20.0, 20.0, 45.0])
    plant = types.SimpleNamespace(params=HelicopterParams(), B_r=np.random.default_rng(3).normal(size=(12, 4)) * 2.0,
                                  dt=0.097, u_trim=np.deg2rad([15.0, 0.0, 0.0, 40.0]), u_min=-lim, u_max=lim,
                                  trim_attitude=np.deg2rad([4.49, -2.18]))
    w = CostWeights.create(jnp.diag(jnp.asarray(1.0 / X_SCALE ** 2)), jnp.eye(4) * 10.0)
    return nc.CasadiNMPC(plant, w, horizon=N, max_iter=200, max_cpu_time=30.0, **kw)


def test_warm_start_shifts_by_the_elapsed_samples():
    """solve(elapsed=m) starts IPOPT from the plan shifted m samples (last node / interval repeated m
    times, first node the measurement), the multipliers shifted the same way."""
    N, m = 6, 3
    nmpc = _hover_nmpc(N)
    x0 = nmpc.x_trim.copy()
    x0[design.IX], x0[design.IU] = 4.0, 1.5
    T = np.zeros((N + 1, 7))
    P = np.diag(10.0 / X_SCALE ** 2)
    _, info = nmpc.solve(x0, T, P)
    X, U = info["X"], info["U"]
    lam_g = nmpc._lam_g.reshape(N + 1, 12)
    seen = {}
    orig = nmpc._solver

    def spy(**args):
        seen.update(args)
        return orig(**args)

    nmpc._solver = spy
    nmpc._solver.stats = orig.stats
    x1 = X[m] + 0.01
    nmpc.solve(x1, T, P, elapsed=m)
    w0 = np.asarray(seen["x0"])
    Xs = w0[: 12 * (N + 1)].reshape(N + 1, 12)
    Us = w0[12 * (N + 1):].reshape(N, 4)
    np.testing.assert_array_equal(Xs[0], x1)
    np.testing.assert_array_equal(Xs[1:N + 1 - m], X[m + 1:])
    np.testing.assert_array_equal(Xs[N + 1 - m:], np.repeat(X[-1:], m, axis=0))
    np.testing.assert_array_equal(Us[: N - m], U[m:])
    np.testing.assert_array_equal(Us[N - m:], np.repeat(U[-1:], m, axis=0))
    lg = np.asarray(seen["lam_g0"]).reshape(N + 1, 12)
    np.testing.assert_array_equal(lg[: N + 1 - m], lam_g[m:])
    np.testing.assert_array_equal(lg[N + 1 - m:], np.repeat(lam_g[-1:], m, axis=0))
    with pytest.raises(ValueError, match="elapsed"):
        nmpc.solve(x1, T, P, elapsed=N + 1)


def test_plan_feedback_is_the_nlp_sensitivity():
    """K_0 of plan_feedback equals -dU_0/dx_0 of the NLP (central differences of re-solves, no bound
    active). Tolerance 5 % of max|K_0|: the gain is the Gauss-Newton approximation (it leaves out
    the multipliers' model curvature and eq. 14's second derivative; here they account for ~1 %)."""
    N = 8
    nmpc = _hover_nmpc(N, tol=1e-12, warm_start_dual=False)
    x0 = nmpc.x_trim.copy()
    x0[design.IX], x0[design.IU] = 3.0, 1.0
    T = np.zeros((N + 1, 7))
    T[:, 3] = 5.0
    T[:, 0] = 5.0 * 0.097 * np.arange(N + 1)
    P = np.diag(10.0 / X_SCALE ** 2)
    _, info = nmpc.solve(x0, T, P)
    assert info["success"]
    assert np.all(np.abs(info["U"]) < np.deg2rad(19.0))   # no bound active
    K = nmpc.plan_feedback(info["X"], info["U"], N)
    assert K.shape == (N, 4, 12)
    S = np.zeros((4, 12))
    for i in range(12):
        d = np.zeros(12)
        d[i] = 1e-4 * X_SCALE[i]
        nmpc.reset()
        up, _ = nmpc.solve(x0 + d, T, P)
        nmpc.reset()
        um, _ = nmpc.solve(x0 - d, T, P)
        S[:, i] = (up - um) / (2 * d[i])
    scale = np.abs(K[0]).max()
    assert scale > 0.1
    assert np.abs(S + K[0]).max() < 0.05 * scale, np.abs(S + K[0]).max() / scale


@pytest.mark.timeout(60)
def test_loop_reproduces_the_montecarlo_flights(heli):
    """Flight i of run_montecarlo (light turbulence, parameter uncertainty 1) and the same flight rebuilt
    by perturbed_flight and flown by the SDRE through the NMPC's Python loop: the same cost (to
    rounding: two differently compiled programs, relative 1e-9), different from the nominal one."""
    from benchmarks.peers import perturbed_flight, sdre_loop_flight
    from mpnc_jax.montecarlo import run_montecarlo
    from mpnc_jax.scenario import make_controller

    system, sc = heli
    n = 25
    res = run_montecarlo(sc, make_controller("sdre", sc), 3, system.perturbation(sc, "light", 1.0), 0, n_steps=n)
    nominal = sdre_loop_flight(sc, n)["cost"]
    for i in (0, 2):
        truth, s0, info = perturbed_flight(sc, "light", i, seed=0, uncertainty=1.0, system=system)
        r = sdre_loop_flight(sc, n, truth=truth, s0=s0)
        mc = res.rows[i]
        assert r["scored_steps"] == n and not r["crashed"]
        np.testing.assert_allclose(r["cost"], mc["cost"], rtol=1e-9)
        for k, v in info.items():
            np.testing.assert_allclose(v, mc[k], rtol=1e-12)
        assert abs(r["cost"] - nominal) > 1e-3 * nominal
    assert res.rows[0]["cost"] != res.rows[2]["cost"]


def test_pareto_items_offer_horizon_by_resolve(heli):
    """pareto gets NMPC rows for N in {25, 15} x r in {1, 5}, plain and offset-free; the r = 1 keys are
    the former ones (stores written before resume them), quick mode a two-row subset. Nothing is flown."""
    from benchmarks.peers import pareto_items

    _, sc = heli
    items = pareto_items(sc, steps=None, quick=False, sys_key="S")
    got = {(s["controller"], s["horizon"], s["update"]) for _, s, _ in items}
    assert got == {(v, N, r) for v in ("nmpc", "nmpc-offset-free") for N in (25, 15) for r in (1, 5)}
    keys = [k for k, _, _ in items]
    assert "nmpc|N=25|steps=450|S" in keys and "nmpc-offset-free|N=15|resolve=5|steps=450|S" in keys
    assert len(set(keys)) == len(keys)
    quick = pareto_items(sc, steps=60, quick=True, sys_key="S")
    assert [s["label"] for _, s, _ in quick] == ["nmpc N25", "nmpc N15 r5"]


@pytest.mark.timeout(120)
def test_turbulence_mode_rows_pair_flight_by_flight(heli):
    """peers --wind light --flights 2: per-flight rows and summaries; the SDRE through the loop has the
    run_montecarlo SDRE's per-flight costs (rtol 1e-9, as above), the NMPC row solves every r samples."""
    from benchmarks import peers

    rep = peers.run(argv=["--wind", "light", "--flights", "2", "--steps", "8", "--horizon", "5", "--resolve", "4",
                          "--only", "sdre,sdre-loop,nmpc-offset-free"])
    flights = [r for r in rep["rows"] if "flight" in r and "summary" not in r["row"]]
    by = {}
    for r in flights:
        assert r["status"] == "ok", r
        by.setdefault(r["row"], {})[r["flight"]] = r
    assert set(by) == {"sdre", "sdre-loop", "nmpc-offset-free N5 r4"} and all(len(v) == 2 for v in by.values())
    for i in (0, 1):
        np.testing.assert_allclose(by["sdre-loop"][i]["cost"], by["sdre"][i]["cost"], rtol=1e-9)
        assert by["nmpc-offset-free N5 r4"][i]["solves"] == 2
    assert by["sdre"][0]["cost"] != by["sdre"][1]["cost"]
    summ = {r["controller"]: r for r in rep["rows"] if r["row"].endswith("summary")}
    assert summ["sdre"]["flights"] == 2 and summ["sdre"]["n_crashed"] == 0
    np.testing.assert_allclose(summ["sdre"]["cost_mean"], np.mean([by["sdre"][i]["cost"] for i in (0, 1)]))
    assert "vs_sdre_diff_mean" in summ["nmpc-offset-free N5 r4"]
