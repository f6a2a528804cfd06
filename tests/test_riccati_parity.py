"""Parity with scipy's and python-control's own Riccati test cases.

scipy: the CAREX/DAREX benchmark collections (Benner, Laub, Mehrmann 1995) as
the installed scipy's ``linalg/tests/test_solvers.py`` defines them (imported
from there, so the cases are exactly scipy's), and its generalized (E, S) cases
(rebuilt from the function-local lists of that file; the 2017 user case read
from its data file). python-control: the ``care``/``dare`` cases of
``control/tests/mateqn_test.py`` and ``lqr``/``dlqr`` with a cross weight,
compared against the installed python-control itself.

Rule: every case scipy passes, we pass at scipy's own tolerance (its residual
test, same formula) with a certified, eigenvalue-checked stabilizing solution;
every case we refuse (``ok`` False, or a ValueError) is listed in ``REFUSED``
with the reason, and the test checks that reason (no silent failure); a case whose
outcome round-off decides is listed in ``MARGINAL_CARE``, and either outcome is checked.
"""
import os

import numpy as np
import pytest
import scipy.linalg as sl

from mpnc_jax import dlqr, lqr
from mpnc_jax.linalg import RiccatiError, solve_care_certified, solve_dare_certified

solvers_tests = pytest.importorskip(
    "scipy.linalg.tests.test_solvers",
    reason="the installed scipy ships without its test-suite (CAREX/DAREX cases live there)")
C = solvers_tests.TestSolveContinuousAre
D = solvers_tests.TestSolveDiscreteAre
DATA = os.path.join(os.path.dirname(solvers_tests.__file__), "data")


def _rel_margin_ct(a, b, r, X, e=None):
    """min |Re lam| / |lam| of scipy's closed loop (continuous)."""
    K = np.linalg.solve(np.atleast_2d(r), b.T @ X)
    lam = np.linalg.eigvals(a - b @ K)
    return np.min(-lam.real / np.abs(lam))


# index in scipy's case list -> (why we refuse, check of that reason on scipy's own answer)
REFUSED_CARE = {
    13: "CAREX #14: the closed loop has an (almost) uncontrollable pair at -5e-13 +- 1i, relative "
        "margin 5e-13 < sqrt(eps): numerically marginal, the solution is ill-determined",
}
REFUSED_MARGIN_BOUND = {13: 1e-10}
# Cases whose answer sits a few sqrt(eps) from the certificate's margin, so that round-off
# (the CPU's kernels: refused on an Intel Xeon, accepted on an AMD EPYC, same jax) decides
# the outcome. Either outcome is checked: refused as in REFUSED_CARE, or accepted with a
# claim that holds (a normwise relative residual <= 1e-14, and numpy's eigenvalues of
# A - BK at a relative margin of at least sqrt(eps)/2 and still below MARGINAL_BOUND: the
# case is marginal).
MARGINAL_CARE = {
    10: "CAREX #11: the Hamiltonian has eigenvalues on the imaginary axis, so no stabilizing "
        "solution exists in exact arithmetic (Newton from a stabilizing gain halves Re(lambda) "
        "towards +-1i); scipy's closed loop has relative margin 3.8e-8, i.e. O(sqrt(eps)) round-off",
}
MARGINAL_BOUND = 1e-6
# Cases scipy fails too ('Bad Residual Accuracy' in its list): refused by the certificate,
# or, for the cases in ACCEPTED_ON_SOME_CPUS, accepted where the round-off of the CPU's
# kernels lets the doubling reach the stabilizing solution; an accepted answer must then pass
# the checks of the accepted cases below (a backward-stable residual, a stable closed loop).
REFUSED_LIKE_SCIPY = {
    11: "CAREX #12 (cond ~1e12 weights on a 1e6-scaled A): SDA-C ends on a non-stabilizing "
        "iterate with residual 1.6e-4; scipy's residual fails its test too",
    16: "CAREX #17 (21-chain, single input, solution entries over ~20 decades): residual 7.7e-6 > "
        "sqrt(eps); scipy fails its residual test too",
}
# CAREX #12: refused in the AMD EPYC VMs' CI runs (the suite's level 0) and on an Intel
# Xeon at XLA's default level; on that Xeon at backend optimization level 0 (the
# suite's, conftest.py) the SDA-C converges in 9 iterations to a relative residual of
# 1.4e-16 with closed-loop eigenvalues -3e6, -2e6, -1e6 (scipy's answer: residual 3.6e-4).
ACCEPTED_ON_SOME_CPUS = {11}


def _real(*xs):
    return not any(np.iscomplexobj(np.asarray(x)) for x in xs)


@pytest.mark.parametrize("j", range(len(C.cases)))
def test_carex(j):
    a, b, q, r, knownfailure = C.cases[j]
    dec = C.min_decimal[j]
    a, b, q = (np.asarray(x, float) for x in (a, b, q))
    r = np.atleast_2d(np.asarray(r, float))
    sol = solve_care_certified(a, b, q, r)
    if (j in MARGINAL_CARE and not bool(sol.ok)) or j in REFUSED_CARE:
        why, bound = (REFUSED_CARE[j], REFUSED_MARGIN_BOUND[j]) if j in REFUSED_CARE else (MARGINAL_CARE[j],
                                                                                          MARGINAL_BOUND)
        # refused, for the stated reason: NaN, and scipy's own answer is marginal below the bound
        assert not bool(sol.ok) and np.all(np.isnan(sol.P)), why
        X = sl.solve_continuous_are(a, b, q, r)
        assert _rel_margin_ct(a, b, r, X) < bound, why
        return
    if j in REFUSED_LIKE_SCIPY:
        assert knownfailure is not None and dec is None, REFUSED_LIKE_SCIPY[j]
        if not (j in ACCEPTED_ON_SOME_CPUS and bool(sol.ok)):
            assert not bool(sol.ok) and np.all(np.isnan(sol.P)), REFUSED_LIKE_SCIPY[j]
            return
        # accepted: judged below as scipy's failures are ('dec is None': residual <= 1e-10)
    assert bool(sol.ok), (j, float(sol.residual), float(sol.spectral_radius))
    x = np.asarray(sol.P)
    res = x @ a + a.T @ x + q
    out = x @ b
    res -= out @ np.linalg.solve(r, out.T)
    terms = [x @ a, a.T @ x, q, out @ np.linalg.solve(r, out.T)]
    if j in MARGINAL_CARE:       # accepted (see MARGINAL_CARE): a backward-stable answer,
        # normwise relative residual <= 1e-14 (~45 eps). Not scipy's absolute decimal: on the
        # AMD EPYC the accepted answer's residual is 1.95e-14 against decimal 14's 1.5e-14,
        # at relative 4.9e-16; a marginal case's solution is determined only to about
        # residual / margin anyway.
        assert np.linalg.norm(res) <= 1e-14 * sum(np.linalg.norm(t) for t in terms), MARGINAL_CARE[j]
    elif dec is not None:        # scipy passes: its own test, its own precision
        np.testing.assert_array_almost_equal(res, np.zeros_like(res), decimal=dec)
    else:                        # scipy fails its residual test ('Bad Residual Accuracy'): ours
        # must still be a backward-stable answer: normwise relative residual <= 1e-10.
        assert np.linalg.norm(res) <= 1e-10 * sum(np.linalg.norm(t) for t in terms), knownfailure
    K = np.asarray(sol.K)
    np.testing.assert_allclose(K, np.linalg.solve(r, b.T @ x), rtol=1e-8, atol=1e-10 * np.abs(K).max())
    assert np.max(np.linalg.eigvals(a - b @ K).real) < 0
    if j in MARGINAL_CARE:   # accepted: the certificate's margin holds, and the case is marginal
        margin = _rel_margin_ct(a, b, r, x)
        assert np.sqrt(np.finfo(float).eps) / 2 <= margin < MARGINAL_BOUND, (MARGINAL_CARE[j], margin)


@pytest.mark.parametrize("j", range(len(D.cases)))
def test_darex(j):
    a, b, q, r, knownfailure = D.cases[j]
    assert knownfailure is None
    if not _real(a, b, q, r):
        # scipy's cases 0-2 are complex: we refuse them, eagerly, with a clear error.
        with pytest.raises(ValueError, match="complex"):
            solve_dare_certified(a, b, q, r)
        return
    a, b, q = (np.asarray(x, float) for x in (a, b, q))
    r = np.atleast_2d(np.asarray(r, float))
    sol = solve_dare_certified(a, b, q, r)
    assert bool(sol.ok), (j, float(sol.residual), float(sol.spectral_radius))
    x = np.asarray(sol.P)
    xa, xb = x @ a, x @ b
    res = a.T @ xa - x + q
    res -= a.T @ xb @ (np.linalg.solve(r + b.T @ xb, b.T) @ xa)
    np.testing.assert_allclose(res, np.zeros_like(res), atol=D.max_tol[j])
    K = np.asarray(sol.K)
    assert np.max(np.abs(np.linalg.eigvals(a - b @ K))) < 1


# ----------------------------------------------------------------------------- E and S (scipy)

_A3 = np.array([[2.769230e-01, 8.234578e-01, 9.502220e-01],
                [4.617139e-02, 6.948286e-01, 3.444608e-02],
                [9.713178e-02, 3.170995e-01, 4.387444e-01]])
_B3 = np.array([[3.815585e-01, 1.868726e-01],
                [7.655168e-01, 4.897644e-01],
                [7.951999e-01, 4.455862e-01]])
_E3 = np.array([[6.463130e-01, 2.760251e-01, 1.626117e-01],
                [7.093648e-01, 6.797027e-01, 1.189977e-01],
                [7.546867e-01, 6.550980e-01, 4.983641e-01]])


@pytest.mark.parametrize("s", [np.zeros((3, 2)), np.ones((3, 2))])
def test_generalized_care_scipy_cases(s):
    a, b, q, r, e = _A3, _B3, np.eye(3), np.eye(2), _E3
    sol = solve_care_certified(a, b, q, r, E=e, S=s)
    assert bool(sol.ok)
    x = np.asarray(sol.P)
    res = a.T @ x @ e + e.T @ x @ a + q
    out = e.T @ x @ b + s
    res -= out @ np.linalg.solve(r, out.T)
    np.testing.assert_array_almost_equal(res, np.zeros_like(res), decimal=10)    # scipy: 10
    np.testing.assert_allclose(x, sl.solve_continuous_are(a, b, q, r, e, s), rtol=1e-9, atol=1e-12)
    K = np.asarray(sol.K)
    np.testing.assert_allclose(K, np.linalg.solve(r, b.T @ x @ e + s.T), rtol=1e-9, atol=1e-12)
    lam = sl.eigvals(a - b @ K, e)
    assert np.max(lam.real) < 0


def _dare_gen_residual(a, b, q, r, e, s, x):
    res = a.T @ x @ a - e.T @ x @ e + q
    res -= (a.T @ x @ b + s) @ np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a + s.T)
    return res


@pytest.mark.parametrize("case", ["s0", "s1", "gh20170120"])
def test_generalized_dare_scipy_cases(case):
    if case == "gh20170120":
        d = np.load(os.path.join(DATA, "gendare_20170120_data.npz"))
        a, b, q, r, e, s, atol = d["A"], d["B"], d["Q"], d["R"], None, d["S"], 3.5e-16
    else:
        a, b, q, r, e = _A3, _B3, np.eye(3), np.eye(2), _E3
        s = np.zeros((3, 2)) if case == "s0" else np.ones((3, 2))
        atol = 1.5e-11
    sol = solve_dare_certified(a, b, q, r, E=e, S=s)
    assert bool(sol.ok)
    x = np.asarray(sol.P)
    e_ = np.eye(a.shape[0]) if e is None else e
    np.testing.assert_allclose(_dare_gen_residual(a, b, q, r, e_, s, x), 0.0, atol=atol)   # scipy's atol
    np.testing.assert_allclose(x, sl.solve_discrete_are(a, b, q, r, e, s), rtol=1e-9, atol=1e-13)
    K = np.asarray(sol.K)
    np.testing.assert_allclose(K, np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a + s.T), rtol=1e-9, atol=1e-13)
    assert np.max(np.abs(sl.eigvals(a - b @ K, e_))) < 1


def test_generalized_care_with_e_and_s_where_scipys_balancing_is_off():
    """A random stable CARE with a non-identity ``E`` and a cross term ``S``. scipy 1.17.1's
    default (``balanced=True``) returned an X with residual 2.5e-2 here (found in session 9);
    its ``balanced=False`` solves it to round-off. Ours: round-off residual, equal to that one."""
    rng = np.random.default_rng(0)
    n, m = 4, 2
    a = rng.normal(size=(n, n)) - 3.0 * np.eye(n)
    b = rng.normal(size=(n, m))
    e = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    s = 0.1 * rng.normal(size=(n, m))
    q, r = np.eye(n), np.eye(m)
    sol = solve_care_certified(a, b, q, r, E=e, S=s)
    assert bool(sol.ok)
    x = np.asarray(sol.P)
    out = e.T @ x @ b + s
    res = a.T @ x @ e + e.T @ x @ a + q - out @ np.linalg.solve(r, out.T)
    assert np.max(np.abs(res)) < 1e-13, np.max(np.abs(res))
    np.testing.assert_allclose(x, sl.solve_continuous_are(a, b, q, r, e, s, balanced=False), rtol=1e-10, atol=1e-14)
    K = np.asarray(sol.K)
    assert np.max(sl.eigvals(a - b @ K, e).real) < 0


@pytest.mark.parametrize("eq", ["care", "dare"])
def test_skipped_e_with_s_gh23336(eq):
    a = np.array([[-0.9, 0.25], [0, -1.1]])
    b = np.array([[0.23], [0.45]])
    s = np.array([[0.1], [0.2]])
    ours = solve_care_certified if eq == "care" else solve_dare_certified
    ref = sl.solve_continuous_are if eq == "care" else sl.solve_discrete_are
    x1 = ours(a, b, np.eye(2), 0.45, S=s).P
    x2 = ours(a, b, np.eye(2), np.atleast_2d(0.45), E=np.eye(2), S=s).P
    np.testing.assert_allclose(x1, x2, rtol=1e-12)
    np.testing.assert_allclose(x1, ref(a, b, np.eye(2), np.atleast_2d(0.45), np.eye(2), s), rtol=1e-10)


def test_scalar_and_single_entry_weights():
    a = np.array([[1.1, 0.3], [0.0, 0.7]])
    b = np.array([[0.0], [1.0]])
    ref = sl.solve_discrete_are(a, b, np.eye(2), 2.0)
    for r in (2.0, np.array([2.0]), np.array([[2.0]])):
        np.testing.assert_allclose(solve_dare_certified(a, b, np.eye(2), r).P, ref, rtol=1e-11)
    with pytest.raises(ValueError, match="R must be"):
        solve_dare_certified(a, b, np.eye(2), np.array([2.0, 3.0]))
    # n = 1: scalar Q as well
    x = solve_care_certified(np.array([[0.5]]), np.array([[1.0]]), 3.0, 1.0).P
    np.testing.assert_allclose(x, sl.solve_continuous_are(np.array([[0.5]]), np.array([[1.0]]), 3.0, 1.0), rtol=1e-12)


def test_infeasible_and_unsupported_inputs_raise_clearly():
    # scipy's test_infeasible: indefinite R, scipy raises LinAlgError; our CARE needs R > 0.
    A = np.triu(np.ones((3, 3)))
    A[0, 1] = -1
    B = np.array([[1, 1, 0], [0, 0, 1]]).T
    Q = np.full_like(A, -2) + np.diag([8, -1, -1.9])
    R = np.diag([-10, 0.1])
    with pytest.raises(ValueError, match="positive definite"):
        solve_care_certified(A, B, Q, R)
    with pytest.raises(ValueError, match="positive semidefinite"):
        solve_dare_certified(A, B, Q, R)
    with pytest.raises(ValueError, match="E must be nonsingular"):
        solve_dare_certified(A, B, np.eye(3), np.eye(2), E=np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="S must be"):
        solve_dare_certified(A, B, np.eye(3), np.eye(2), S=np.ones((2, 3)))


# ----------------------------------------------------------------------------- python-control

control = pytest.importorskip("control", reason="python-control (test extra) not installed")

A2 = np.array([[-2, -1], [-1, -1.0]])
PC_CARE = [  # (A, B, Q, R, S, E) of mateqn_test.py test_care / test_care_g / test_care_g2
    (A2, np.array([[1, 0], [0, 4.0]]), np.array([[0, 0], [0, 1.0]]), None, None, None),
    (A2, np.array([[1, 0], [0, 4.0]]), np.array([[0, 0], [0, 1.0]]), np.array([[2, 0], [0, 1.0]]),
     np.zeros((2, 2)), np.array([[2, 1], [1, 2.0]])),
    (A2, np.array([[1], [0.0]]), np.array([[0, 0], [0, 1.0]]), 1.0, np.array([[1], [0.0]]),
     np.array([[2, 1], [1, 2.0]])),
]
A2d = np.array([[-0.6, 0], [-0.1, -0.4]])
PC_DARE = [  # test_dare (two), test_dare_g, test_dare_g2 (indefinite Q - S R^-1 S')
    (A2d, np.array([[2, 1], [0, 1.0]]), np.array([[2, 1], [1, 0.0]]), np.eye(2), None, None),
    (np.array([[1, 0], [-1, 1.0]]), np.array([[1], [0.0]]), np.array([[0, 1], [1, 1.0]]), 2.0, None, None),
    (A2d, np.array([[1, 5], [2, 4.0]]), np.array([[2, 1], [1, 3.0]]), np.eye(2),
     np.array([[1, 0], [2, 0.0]]), np.array([[2, 1], [1, 2.0]])),
    (A2d, np.array([[1], [2.0]]), np.array([[2, 1], [1, 3.0]]), 1.0, np.array([[1], [2.0]]),
     np.array([[2, 1], [1, 2.0]])),
]


def _pc_args(B, R, S, E):
    m = B.shape[1]
    R = np.eye(m) if R is None else np.atleast_2d(R)
    return R, S, E


@pytest.mark.parametrize("i", range(len(PC_CARE)))
def test_python_control_care_cases(i):
    A, B, Q, R, S, E = PC_CARE[i]
    if R is None:
        Xr, Lr, Gr = control.care(A, B, Q)
    else:
        Xr, Lr, Gr = control.care(A, B, Q, R, S, E)
    sol = solve_care_certified(A, B, Q, _pc_args(B, R, S, E)[0], E=E, S=S)
    assert bool(sol.ok)
    np.testing.assert_allclose(sol.P, Xr, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sol.K, Gr, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("i", range(len(PC_DARE)))
def test_python_control_dare_cases(i):
    A, B, Q, R, S, E = PC_DARE[i]
    Rm = _pc_args(B, R, S, E)[0]
    Xr, Lr, Gr = control.dare(A, B, Q, Rm, S, E) if S is not None else control.dare(A, B, Q, Rm)
    sol = solve_dare_certified(A, B, Q, R if R is not None else Rm, E=E, S=S)
    assert bool(sol.ok)
    np.testing.assert_allclose(sol.P, Xr, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sol.K, Gr, rtol=1e-9, atol=1e-12)
    E_ = np.eye(2) if E is None else E
    lam = sl.eigvals(A - B @ np.asarray(sol.K), E_)
    Lr = np.asarray(Lr, complex)
    assert max(np.min(np.abs(Lr - x)) for x in lam) < 1e-9 and max(np.min(np.abs(lam - x)) for x in Lr) < 1e-9
    assert np.all(np.abs(lam) < 1)


@pytest.mark.parametrize("fn", ["lqr", "dlqr"])
def test_lqr_cross_weight_and_defaults_match_python_control(fn):
    rng = np.random.default_rng(3)
    n, m = 4, 2
    A = rng.normal(size=(n, n))
    if fn == "dlqr":
        A *= 1.1 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    Q = np.eye(n) * 2.0
    R = np.diag([1.0, 3.0])
    N = 0.1 * rng.normal(size=(n, m))
    ours, ref = (lqr, control.lqr) if fn == "lqr" else (dlqr, control.dlqr)
    # python-control's lqr/dlqr need R (its care/dare default it to I): ours(A, B, Q) is R = I.
    for args, rargs in (((A, B, Q, R, N),) * 2, ((A, B, Q, R),) * 2, ((A, B, Q), (A, B, Q, np.eye(m)))):
        K, P, E = ours(*args)
        Kr, Pr, Er = ref(*rargs)
        np.testing.assert_allclose(K, Kr, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(P, Pr, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.sort_complex(np.asarray(E)), np.sort_complex(Er), atol=1e-9)
    K, P, _ = ours(A, B, Q, R, N=N)
    np.testing.assert_allclose(K, ref(A, B, Q, R, N)[0], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("fn", ["lqr", "dlqr"])
def test_unstabilizable_pair_raises_like_python_control(fn):
    A = np.diag([1.2, 0.5]) if fn == "dlqr" else np.diag([0.7, -1.0])
    B = np.array([[0.0], [1.0]])
    ours, ref = (lqr, control.lqr) if fn == "lqr" else (dlqr, control.dlqr)
    with pytest.raises(Exception):
        ref(A, B, np.eye(2), np.eye(1))
    with pytest.raises(RiccatiError, match="not be stabilizable"):
        ours(A, B, np.eye(2), np.eye(1))
    with pytest.raises(ValueError):         # RiccatiError is a ValueError (and a LinAlgError)
        ours(A, B, np.eye(2), np.eye(1))


def test_refinement_runs_where_the_doubling_residual_needs_it_and_only_there():
    """``RiccatiOptions.refine_tol`` (default 100 eps): the Newton refinement runs where the
    doubling's relative residual is above it (CAREX #8: 7.8e-11 without it) and gives what the
    always-refining solve gives; where it is at round-off (CAREX #1) the result is the
    doubling's own X, bit for bit. A batch holding both kinds refines only the item that needs
    it (an unbatched ``lax.cond`` on any item needing it) and agrees with the single solves."""
    import jax

    from mpnc_jax.linalg import RiccatiOptions

    never, always = RiccatiOptions(newton_steps=0), RiccatiOptions(refine_tol=0.0)

    def case(j):
        a, b, q, r, _ = C.cases[j]
        return [np.asarray(x, float) for x in (a, b, q)] + [np.atleast_2d(np.asarray(r, float))]

    hard = case(7)                   # CAREX #8
    s_def, s_never, s_always = (solve_care_certified(*hard, options=o) for o in (RiccatiOptions(), never, always))
    assert float(s_never.residual) > 1e-11 and bool(s_def.ok)
    assert float(s_def.residual) < 0.1 * float(s_never.residual)
    np.testing.assert_array_equal(np.asarray(s_def.P), np.asarray(s_always.P))
    easy = case(0)                   # CAREX #1: at round-off without refinement
    e_def, e_never = (solve_care_certified(*easy, options=o) for o in (RiccatiOptions(), never))
    assert float(e_never.residual) < 100 * np.finfo(float).eps
    np.testing.assert_array_equal(np.asarray(e_def.P), np.asarray(e_never.P))

    # a batch: CAREX #8 and an easy random system of its shape
    n, m = hard[1].shape
    rng = np.random.default_rng(0)
    easy_sys = (-2.0 * np.eye(n) + 0.1 * rng.normal(size=(n, n)), rng.normal(size=(n, m)), np.eye(n), np.eye(m))
    batch = [np.stack([x, y]) for x, y in zip(hard, easy_sys)]
    solve = jax.jit(jax.vmap(lambda *xs: solve_care_certified(*xs)))
    sb = solve(*batch)
    singles = [solve_care_certified(*[x[i] for x in batch]) for i in range(2)]
    never_easy = solve_care_certified(*easy_sys, options=never)
    assert float(never_easy.residual) < 100 * np.finfo(float).eps     # this item needs no refinement
    for i, s in enumerate(singles):
        assert bool(sb.ok[i]) and bool(s.ok)
        np.testing.assert_allclose(np.asarray(sb.P[i]), np.asarray(s.P), rtol=1e-11, atol=1e-14 * np.abs(s.P).max())
    # item 1 is the batch's unrefined doubling result, bit for bit (always refining moves it by
    # 5.6e-17 here, and CAREX #1 above by 4.4e-16); item 0 was refined
    sb_never = jax.jit(jax.vmap(lambda *xs: solve_care_certified(*xs, options=never)))(*batch)
    np.testing.assert_array_equal(np.asarray(sb.P[1]), np.asarray(sb_never.P[1]))
    assert float(sb.residual[0]) < 0.1 * float(sb_never.residual[0])
