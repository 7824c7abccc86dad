r"""A proven upper bound of the largest eigenvalue of symmetric float matrices (batched).

Why.  :func:`shieldkit.safety.certify.bounds.box_quad_sup` bounds sup dᵀMd over a box by the
largest eigenvalue of H M H.  LAPACK's ``eigvalsh`` is backward stable, but its constant is
only stated; a certificate needs a bound that is proven for the float matrix at hand.

How (a posteriori, from one float eigendecomposition A X ≈ X Λ̂):

1. E = XᵀAX − Λ̂ and F = XᵀX − I, computed in float.  Each entry of a float matrix product
   of inner dimension d errs by ≤ γ_d · (|X|ᵀ|A||X|)_ij (Higham, Lemma 3.5, for both products
   and the rounding of the first one carried through the second), the subtractions by one
   more u; so ‖E_exact‖₂ ≤ ‖ |fl E| + err_E ‖_F and likewise ω ≥ ‖F_exact‖₂.
2. Weyl: λ_max(XᵀAX) ≤ max Λ̂ + ‖E_exact‖₂.
3. Ostrowski: λ_max(XᵀAX) = θ λ_max(A) with θ ∈ [λ_min(XᵀX), λ_max(XᵀX)] and
   λ_min(XᵀX) ≥ 1 − ω > 0; so λ_max(A) ≤ max(λ_max(XᵀAX), 0) / (1 − ω) when ω < 1 (else +inf).

The few float operations of steps 1–3 themselves are covered by evaluating every error term
with γ of a larger N and rounding the result up by a relative 8u (each step is a handful of
monotone operations on non-negative numbers).  The bound is within ~1e-15·‖A‖ of λ_max.
"""

from __future__ import annotations

import numpy as np

#: unit roundoff of IEEE double (round to nearest)
U64 = 2.0**-53


def gamma(n: int) -> float:
    """γ_n = n u / (1 − n u) (Higham, Lemma 3.1)."""
    return n * U64 / (1 - n * U64)


def _fro_up(M) -> np.ndarray:
    """An upper bound of the Frobenius norm over the last two axes of a non-negative M (…, d, d)."""
    d2 = M.shape[-1] * M.shape[-2]
    s = np.sqrt((M * M).sum(axis=(-2, -1)))
    return s * (1 + gamma(d2 + 2))


def lambda_max_upper(A) -> np.ndarray:
    """(…,) a proven upper bound of max(λ_max(A), 0) for each symmetric float matrix A (…, d, d).

    +inf where the eigenvector matrix is too far from orthogonal to conclude (ω ≥ ½; never seen
    for LAPACK's output) or where A is not finite.
    """
    A = np.asarray(A, float)
    d = A.shape[-1]
    if A.shape[-2] != d:
        raise ValueError(f"lambda_max_upper: square matrices required, got shape {A.shape}")
    out = np.full(A.shape[:-2], np.inf)
    fin = np.isfinite(A).all(axis=(-2, -1))
    if not fin.any():
        return out
    A = A[fin]
    w, X = np.linalg.eigh(A)
    aA, aX = np.abs(A), np.abs(X)
    Xt, aXt = np.swapaxes(X, -1, -2), np.swapaxes(aX, -1, -2)
    AX = A @ X
    E = Xt @ AX
    idx = np.arange(d)
    E[..., idx, idx] -= w
    # |fl(AX) − AX| ≤ γ_d |A||X|;  |fl(Xᵀ fl(AX)) − Xᵀ fl(AX)| ≤ γ_d |X|ᵀ|fl(AX)|;  − Λ̂: ≤ u |fl E|
    g = gamma(2 * d + 4)
    err_E = g * (aXt @ (aA @ aX) + aXt @ np.abs(AX)) + g * np.abs(E)
    norm_E = _fro_up(np.abs(E) + err_E)
    F = Xt @ X
    F[..., idx, idx] -= 1.0
    err_F = g * (aXt @ aX) + g * np.abs(F)
    omega = _fro_up(np.abs(F) + err_F)
    # fl(a + b) has the sign of a + b, so clipping at 0 before rounding up loses nothing
    lam = np.maximum(w[..., -1] + norm_E, 0.0) * (1 + 8 * U64)
    with np.errstate(divide="ignore"):
        bound = np.where(omega < 0.5, lam / (1 - omega) * (1 + 8 * U64), np.inf)
    out[fin] = bound
    return out
