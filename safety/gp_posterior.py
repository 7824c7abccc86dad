"""The fast exact posterior of one GP output: factorization, cross-kernel, mean / std kernels.

Kernel (scikit-learn's ``ConstantKernel * RBF(anisotropic) + WhiteKernel``, standardized
features, normalized targets): ``k(a, b) = c exp(−½ |(a − b) / ℓ|²) + (n + jitter) [a = b]``.
The Cholesky factor ``L`` of the training Gram matrix and ``alpha = K⁻¹ y`` are recomputed
from the stored hyperparameters and data (deterministic numpy/scipy, no pickle).  The
predictive variance at a new input is ``c + n − |L⁻¹ k*|²`` (scikit-learn's
``predict(return_std=True)``: it includes the white noise), evaluated with GEMMs on an
explicit ``L⁻¹``.  :func:`eigen_weights` serves the low-rank *upper* bound of
``GPBand.predict_upper``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cholesky, solve_triangular
from scipy.spatial.distance import pdist, squareform
from threadpoolctl import threadpool_limits

from shieldkit.synthesis.errors import GPFitError

__all__ = ["JITTER", "OutputModel", "build_output_model", "cross_kernel", "eigen_weights", "mean_std"]

JITTER = 1e-10  # scikit-learn's default ``alpha`` added to the kernel diagonal


def _rbf_train(xs: np.ndarray) -> np.ndarray:
    """RBF Gram matrix of already length-scaled inputs (scikit-learn's own formula)."""
    k = squareform(np.exp(-0.5 * pdist(xs, metric="sqeuclidean")))
    np.fill_diagonal(k, 1.0)
    return k


def _posterior(x_train: np.ndarray, y: np.ndarray, constant: float, length_scale: np.ndarray,
               noise: float, jitter: float = JITTER):
    """Cholesky factor and ``alpha`` of one output's posterior (normalized targets ``y``)."""
    xs = x_train / length_scale
    k = constant * _rbf_train(xs)
    k[np.diag_indices_from(k)] += noise + jitter
    try:
        low = cholesky(k, lower=True, check_finite=False)
    except np.linalg.LinAlgError as exc:
        raise GPFitError(
            f"GP kernel matrix is not positive definite ({exc}); the training inputs are "
            "(nearly) duplicated with too little noise"
        ) from None
    a = solve_triangular(low, y, lower=True, check_finite=False)
    alpha = solve_triangular(low, a, lower=True, trans="T", check_finite=False)
    return xs, low, alpha


@dataclass
class OutputModel:
    """Posterior of one output; ``exact_zero`` models have no GP."""

    exact_zero: bool
    constant: float = 0.0
    length_scale: np.ndarray | None = None
    noise: float = 0.0
    y_mean: float = 0.0
    y_std: float = 1.0
    # derived (recomputed, never stored)
    xs: np.ndarray | None = None  # training inputs / length_scale
    xs_sq: np.ndarray | None = None
    low: np.ndarray | None = None
    alpha: np.ndarray | None = None
    low_inv: np.ndarray | None = None  # explicit L⁻¹ for GEMM-based variances
    lml: float = float("nan")
    jitter: float = JITTER


_OutputModel = OutputModel  # the name before the split


def build_output_model(x_train: np.ndarray, y_raw: np.ndarray, constant: float, length_scale: np.ndarray,
                       noise: float, y_mean: float, y_std: float, jitter: float = JITTER) -> OutputModel:
    """Factorize one output's posterior from standardized inputs (n, k) and raw targets (n,)."""
    n = x_train.shape[0]
    yn = (y_raw - y_mean) / y_std
    xs, low, alpha = _posterior(x_train, yn, constant, length_scale, noise, jitter)
    low_inv = solve_triangular(low, np.eye(n), lower=True, check_finite=False)
    return OutputModel(
        exact_zero=False, constant=float(constant), length_scale=np.array(length_scale, float),
        noise=float(noise), y_mean=float(y_mean), y_std=float(y_std), xs=xs,
        xs_sq=np.einsum("ij,ij->i", xs, xs), low=low, alpha=alpha, low_inv=low_inv,
        lml=float(-0.5 * yn @ alpha - np.log(np.diag(low)).sum() - 0.5 * n * math.log(2 * math.pi)),
        jitter=float(jitter),
    )


def cross_kernel(mod: OutputModel, xf: np.ndarray) -> np.ndarray:
    """Cross-kernel ``k(x, X_train)`` (c, n); the white-noise part is 0 off the diagonal."""
    q = xf / mod.length_scale
    kt = q @ mod.xs.T  # in place from here on: memory traffic dominates
    kt *= -2.0
    kt += np.einsum("ij,ij->i", q, q)[:, None]
    kt += mod.xs_sq[None, :]
    np.maximum(kt, 0.0, out=kt)  # squared distances
    kt *= -0.5
    np.exp(kt, out=kt)
    kt *= mod.constant
    return kt


def mean_std(mod: OutputModel, xf: np.ndarray, with_std: bool = True):
    """Predictive mean and std (raw target units) at standardized features ``xf`` (c, k)."""
    kt = cross_kernel(mod, xf)
    mu = mod.y_std * (kt @ mod.alpha) + mod.y_mean
    if not with_std:
        return mu, None
    v = kt @ mod.low_inv.T  # rows are (L⁻¹ k*)ᵀ
    var = (mod.constant + mod.noise) - np.einsum("ij,ij->i", v, v)
    np.maximum(var, 0.0, out=var)
    return mu, np.sqrt(var) * mod.y_std


def eigen_weights(mod: OutputModel, rank: int) -> np.ndarray:
    """``U_r / sqrt(λ_r)`` (n, r) of the training kernel's top-``rank`` eigenpairs (cached)."""
    cache = mod.__dict__.setdefault("_eig_cache", {})
    if "full" not in cache:  # one symmetric eigendecomposition per output, then sliced
        from scipy.linalg import eigh

        k = mod.constant * _rbf_train(mod.xs)
        k[np.diag_indices_from(k)] += mod.noise + mod.jitter
        with threadpool_limits(1):
            lam, vec = eigh(k)
        if lam.min() <= 0:
            raise GPFitError("GP kernel matrix has a non-positive eigenvalue")
        cache["full"] = (lam[::-1], vec[:, ::-1])  # descending
    if rank not in cache:
        lam, vec = cache["full"]
        r = min(rank, lam.size)
        cache[rank] = np.ascontiguousarray(vec[:, :r] / np.sqrt(lam[:r]))
    return cache[rank]
