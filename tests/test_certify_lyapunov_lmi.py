"""The noise-invariant ellipsoid LMI: the direct Clarabel conic data equal cvxpy's formulation."""

import itertools

import numpy as np
import pytest

from shieldkit.synthesis.sampled_lyapunov import _solve_clarabel, _solve_cvxpy, _svec, _sym_basis
from tests.cases import SAT_K, SAT_NOISE


def _jacobians(n=24, seed=0):
    """A small Jacobian family around the upright cart-pole closed loop (not the real sample set)."""
    from shieldkit.synthesis.plant import NOMINAL, step

    eye = np.eye(4) * 1e-6
    Js, bs = [], []
    for th, u in itertools.islice(itertools.product(np.linspace(-0.2, 0.2, 6), np.linspace(-10, 10, 4)), n):
        x = np.array([0.0, 0.0, th, 0.0])
        J = ((step(x + eye, np.full(4, u), NOMINAL) - step(x - eye, np.full(4, u), NOMINAL)) / 2e-6).T
        b = step(x, u + 1.0, NOMINAL) - step(x, u, NOMINAL)
        Js.append(J + np.outer(b, SAT_K))
        bs.append(b)
    return Js, bs


def test_svec_is_an_isometry_of_the_symmetric_basis():
    """<svec A, svec B> = trace(A B) for symmetric A, B: the PSD-triangle scaling is right."""
    rng = np.random.default_rng(1)
    A, B = (M + M.T for M in rng.normal(size=(2, 5, 5)))
    assert _svec(A) @ _svec(B) == pytest.approx(np.trace(A @ B), rel=1e-12)
    E = _sym_basis(4)
    P = rng.normal(size=(4, 4))
    P = P + P.T
    assert np.allclose(np.einsum("k,kab->ab", P[np.triu_indices(4)], E), P)


@pytest.mark.parametrize("lam", [0.975, 0.99])
def test_direct_clarabel_matches_cvxpy(lam):
    Js, bs = _jacobians()
    wbar = float(np.abs(SAT_K) @ SAT_NOISE)
    cons = ((np.eye(4)[0], 2.4), (np.eye(4)[2], 0.2), (SAT_K, 10.0 - wbar))
    a = _solve_clarabel(Js, bs, wbar, lam, cons, "CLARABEL")
    b = _solve_cvxpy(Js, bs, wbar, lam, cons, "CLARABEL")
    assert (a is None) == (b is None)
    if a is not None:
        # the optimum μ is the same; P need not be (on this small family the optimal face is not a point)
        assert a[1] == pytest.approx(b[1], rel=1e-4, abs=1e-6)  # interior-point tolerance
        # the returned P satisfies every constraint to solver tolerance
        assert np.linalg.eigvalsh(a[0]).min() >= 1e-6 * (1 - 1e-6)
        for c, bnd in cons:
            assert c @ np.linalg.solve(a[0], c) <= bnd**2 * (1 + 1e-6)
        for J in Js:
            M = J.T @ a[0] @ J - lam * a[0]  # the leading block of the 5x5 LMI (ν enters only the corner)
            assert np.linalg.eigvalsh(M).max() <= 1e-6 * np.abs(a[0]).max()


def test_infeasible_lambda_returns_none():
    Js, bs = _jacobians()
    wbar = float(np.abs(SAT_K) @ SAT_NOISE)
    cons = ((np.eye(4)[0], 2.4), (np.eye(4)[2], 0.2), (SAT_K, 10.0 - wbar))
    assert _solve_clarabel(Js, bs, wbar, 0.5, cons, "CLARABEL") is None
