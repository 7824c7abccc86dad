"""The proven λ_max bound (safety/eigbound.py) and box_quad_sup built on it."""

from __future__ import annotations

import itertools

import flint
import numpy as np
import pytest

from shieldkit.safety.certify.bounds import box_quad_sup
from shieldkit.safety.eigbound import lambda_max_upper


def _arb_lambda_max_hi(A) -> float:
    """The upper end of Arb's enclosure of λ_max(A) (A exact as given), at 200 bits."""
    old = flint.ctx.prec
    flint.ctx.prec = 200
    try:
        M = flint.acb_mat([[flint.acb(float(v)) for v in row] for row in A])
        hi = max(float(flint.arb(e.real).upper()) for e in M.eig())
    finally:
        flint.ctx.prec = old
    return hi


def test_two_by_two_exact_eigenvalues():
    # [[a, b], [b, a]] has eigenvalues a ± b exactly
    A = np.array([[[3.0, 1.5], [1.5, 3.0]], [[-2.0, 0.5], [0.5, -2.0]], [[0.0, 0.0], [0.0, 0.0]]])
    ub = lambda_max_upper(A)
    assert ub[0] >= 4.5 and ub[0] - 4.5 <= 1e-14 * np.abs(A[0]).sum()
    assert ub[1] == 0.0  # max(λ_max, 0) with λ_max = −1.5
    assert ub[2] == 0.0


def test_contains_arb_on_random_symmetric_matrices():
    rng = np.random.default_rng(0)
    for d in (2, 4, 7, 16):
        for _ in range(5):
            B = rng.normal(size=(d, d)) * rng.choice([1e-3, 1.0, 1e3])
            A = 0.5 * (B + B.T)
            A[0, 0] += 1e3 * abs(A).max()  # make λ_max > 0 so the bound is not clipped at 0
            ub = float(lambda_max_upper(A))
            ref = _arb_lambda_max_hi(A)
            assert ub >= ref
            assert ub - ref <= 1e-12 * np.abs(A).sum()


def test_repeated_eigenvalues_and_nonfinite():
    A = np.stack([np.eye(5) * 2.0, np.zeros((5, 5)), np.full((5, 5), np.nan)])
    ub = lambda_max_upper(A)
    assert 2.0 <= ub[0] <= 2.0 + 1e-13
    assert ub[1] == 0.0
    assert ub[2] == np.inf
    with pytest.raises(ValueError, match="square"):
        lambda_max_upper(np.zeros((2, 3)))


def test_box_quad_sup_bounds_vertices_and_dense_samples():
    rng = np.random.default_rng(1)
    d = 4
    M = rng.normal(size=(30, d, d))  # not symmetric: dᵀMd only sees the symmetric part
    M[:10] = -np.eye(d) + 0.01 * M[:10]  # stable-like: negative definite, bound near 0
    h = np.array([0.3, 1.0, 2.0, 0.05])
    sup = box_quad_sup(M, h)
    V = np.array(list(itertools.product([-1.0, 1.0], repeat=d))) * h
    D = np.concatenate([V, rng.uniform(-1, 1, size=(20_000, d)) * h])
    vals = np.einsum("ni,kij,nj->kn", D, M, D).max(axis=1)
    assert np.all(sup >= vals)
    assert np.all(sup[:10] <= 1e-12)  # negative definite: the eigenvalue part proves ≤ 0
