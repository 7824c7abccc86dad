"""Gaussian-process model-error band (DESIGN §6, architecture "GP band contract").

The model error ``g = x⁺ − h(x, u)`` (true next state minus the nominal discrete
step) is learned with one scikit-learn ``GaussianProcessRegressor`` per output
dimension.  Kernel: ``ConstantKernel * RBF(anisotropic) + WhiteKernel`` on the
features ``Z[:, feature_index]`` (default θ, θ̇, u), standardized by their
training mean / std; targets normalized (``normalize_y=True``).

The band is ``|g_k − μ_k(z)| ≤ β σ_k(z)`` for every output ``k``.

* ``σ_k`` is scikit-learn's ``predict(return_std=True)`` standard deviation,
  which *includes* the fitted white-noise variance (the predictive std of a
  new observation, not of the latent mean).  That is what a band on observed
  targets needs: the per-episode parameter variation that the features do not
  see shows up as that noise.
* ``β`` (``beta_mode``; the assumption each states is :data:`BETA_ASSUMPTIONS`):

  - ``"fixed"``: a given β (``beta=2.0``, paper-like); the stored confidence is the one the
    caller states, or the Bonferroni-implied ``max(0, 1 − 2 d (1 − Φ(β)))``.
  - ``"bonferroni"``: ``β = Φ⁻¹(1 − (1 − confidence) / (2 d))``, a *pointwise* statement
    (one input, all d outputs).  Not a bound over a set.
  - ``"union"``: ``β = Φ⁻¹(1 − (1 − confidence) / (2 d N))``, a union bound over the N
    points at which a certificate evaluates the band (e.g. its grid cells × actions):
    holds simultaneously at all of them, under the Bayesian assumption that g is a sample
    of the fitted GP.
  - ``"rkhs"``: the frequentist bound of Chowdhury & Gopalan (2017), in the data-dependent
    form of Fiedler, Scherer & Trimpe (2021, Thm. 1): if each normalized output has RKHS
    norm ≤ B under the fitted kernel and the observation noise is R-sub-Gaussian, then with
    probability ≥ 1 − δ/d, for *every* input, |g − μ| ≤ β σ with
    ``β = B + (R/√λ) sqrt(ln det(λ̄/λ K + λ̄ I) + 2 ln(d/δ))`` (λ the noise variance of the
    posterior, λ̄ = max(1, λ), K the training Gram matrix).  σ here is the predictive std
    (≥ the latent one the theorem uses), so the band is conservative.  B and R are stated
    assumptions (``rkhs_norm``, ``noise_subgaussian``; R defaults to the fitted noise std).
    The largest β over the outputs is stored.

**Exact outputs.**  Under Gymnasium's explicit Euler step the position rows
are ``x⁺ = x + τ ẋ`` and ``θ⁺ = θ + τ θ̇`` for every value of the physical
parameters, so their model error is structurally zero.  An output listed in
``exact_outputs`` (default ``(0, 2)``) whose training targets are *all* within
``zero_tol`` (default 1e-12) of 0 gets a constant-zero model: ``μ = 0`` and
``σ = 0`` (flag ``exact_zero[k] = True``, reported by ``hyperparameters()``).
Both conditions are needed: an output that the structure does not declare
exact, or whose data are not zero, gets a regular GP.  This is sound only for
plant variants that keep the Euler position update (all of ``safety.variants``
do); a variant that changed the integrator would produce non-zero targets and
fall back to a GP automatically.

**Fast posterior.**  The band stores the (scaled) training inputs, the raw
targets, the kernel hyperparameters and the target normalization.  The
Cholesky factor and ``alpha`` are recomputed from these on construction and on
load (deterministic numpy/scipy, no pickle).  ``predict`` evaluates the exact
posterior with batched matrix products in chunks (bounded memory).  It is
tested equal to scikit-learn's ``predict(return_std=True)``.
``predict_mean`` is the mean alone (O(n) per point).  ``predict_upper`` gives
the exact mean and a sound *upper* bound on σ at O(n · rank) per point (top
eigenpairs of the training kernel; dropping terms of ``k K⁻¹ k`` only raises
the variance), for large certification grids.

**Processes.**  To hand a band to worker processes without pickling it, send
``to_arrays()`` and rebuild with ``GPBand.from_arrays`` in the worker (a few
ms at n = 400).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cholesky, solve_triangular
from scipy.spatial.distance import pdist, squareform
from scipy.stats import norm
from threadpoolctl import threadpool_limits

from shieldkit.synthesis.errors import ArtifactError, ConfigError, GPFitError

__all__ = ["GPBand", "fit_gp_band", "bonferroni_beta", "implied_confidence", "union_beta", "rkhs_beta",
           "BETA_ASSUMPTIONS"]

BETA_MODES = ("fixed", "bonferroni", "union", "rkhs")
BETA_ASSUMPTIONS = {
    "fixed": "a fixed band width; its confidence is stated by the user, not derived",
    "bonferroni": "pointwise: holds at one input (all outputs) with the stated probability if g is "
                  "a sample of the fitted GP; not uniform over a set",
    "union": "simultaneously at the certificate's N evaluation points (union bound) with the stated "
             "probability, if g is a sample of the fitted GP (Bayesian, hyperparameters taken as known)",
    "rkhs": "uniformly over every input with the stated probability, if each normalized output has "
            "RKHS norm <= B under the fitted kernel and the noise is R-sub-Gaussian (Chowdhury & "
            "Gopalan 2017; Fiedler et al. 2021); B and R are assumptions",
}

ZSTATE_NAMES = ("x", "x_dot", "theta", "theta_dot", "u")
FORMAT_VERSION = 1
JITTER = 1e-10  # scikit-learn's default ``alpha`` added to the kernel diagonal
MIN_POINTS = 10

# Hyperparameter bounds in standardized feature / normalized target units.
CONSTANT_BOUNDS = (1e-3, 1e4)
LENGTH_SCALE_BOUNDS = (1e-2, 1e3)
NOISE_BOUNDS = (1e-6, 1e1)


def bonferroni_beta(confidence: float, n_outputs: int = 4) -> float:
    """``Φ⁻¹(1 − (1 − confidence) / (2 d))``: two-sided, Bonferroni over ``d`` outputs."""
    if not (0.0 < confidence < 1.0):
        raise ConfigError(f"gp.confidence: must lie in (0, 1), got {confidence!r}")
    if n_outputs < 1:
        raise ConfigError(f"gp.n_outputs: must be >= 1, got {n_outputs!r}")
    return float(norm.ppf(1.0 - (1.0 - confidence) / (2.0 * n_outputs)))


def union_beta(confidence: float, n_outputs: int, n_points: int) -> float:
    """``Φ⁻¹(1 − (1 − confidence) / (2 d N))``: Bonferroni over d outputs and N evaluation points."""
    if int(n_points) < 1:
        raise ConfigError(f"gp.n_points: the union bound needs >= 1 evaluation point, got {n_points!r}")
    if not (0.0 < confidence < 1.0):
        raise ConfigError(f"gp.confidence: must lie in (0, 1), got {confidence!r}")
    return float(norm.isf((1.0 - confidence) / (2.0 * n_outputs * int(n_points))))


def rkhs_beta(band: GPBand, confidence: float, rkhs_norm, noise_subgaussian=None) -> tuple[float, list]:
    """RKHS-style uniform β (module docstring) for a fitted band: (max over outputs, per output)."""
    if not (0.0 < confidence < 1.0):
        raise ConfigError(f"gp.confidence: must lie in (0, 1), got {confidence!r}")
    d = band.n_outputs
    B = np.broadcast_to(np.asarray(rkhs_norm, float), (d,))
    if not np.all(np.isfinite(B)) or np.any(B < 0):
        raise ConfigError(f"gp.rkhs_norm: need finite values >= 0, got {rkhs_norm!r}")
    per = []
    for j, mod in enumerate(band._models):
        if mod.exact_zero:
            per.append(0.0)
            continue
        lam = mod.noise + band.jitter  # the posterior's noise variance (normalized units)
        R = math.sqrt(lam) if noise_subgaussian is None else float(np.broadcast_to(noise_subgaussian, (d,))[j])
        lam_bar = max(1.0, lam)
        n = mod.low.shape[0]
        # ln det(λ̄/λ K + λ̄ I) = n ln(λ̄/λ) + ln det(K + λ I), and K + λ I = L Lᵀ
        logdet = n * math.log(lam_bar / lam) + 2.0 * float(np.log(np.diag(mod.low)).sum())
        per.append(float(B[j] + R / math.sqrt(lam) * math.sqrt(max(logdet, 0.0) + 2.0 * math.log(d / (1 - confidence)))))
    return max(per), per


def implied_confidence(beta: float, n_outputs: int = 4) -> float:
    """Joint confidence a fixed β gives under the Bonferroni bound (clipped at 0)."""
    return float(max(0.0, 1.0 - 2.0 * n_outputs * norm.sf(beta)))


# --------------------------------------------------------------------------- kernel math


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
class _OutputModel:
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


@dataclass(eq=False)
class GPBand:
    """Model-error band ``|g − μ(z)| ≤ β σ(z)`` (build with :func:`fit_gp_band`).

    Attributes:
        feature_index: columns of ``Z`` the GP sees.
        x_mean, x_scale: feature standardization (training mean / std).
        x_train: (n, k) standardized training features.
        y_train: (n, d) raw training targets (model errors).
        constant, length_scale, noise_level: per-output kernel hyperparameters,
            (d,), (d, k), (d,), in standardized / normalized units.
        y_mean, y_std: per-output target normalization.
        exact_zero: (d,) bool, outputs with the constant-zero model (μ = σ = 0).
        beta, confidence: band width and its stated confidence.
        beta_mode: one of ``BETA_MODES`` (module docstring; ``BETA_ASSUMPTIONS`` states each).
        input_dim: number of columns ``Z`` must have.
    """

    feature_index: tuple[int, ...]
    x_mean: np.ndarray
    x_scale: np.ndarray
    x_train: np.ndarray
    y_train: np.ndarray
    constant: np.ndarray
    length_scale: np.ndarray
    noise_level: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    exact_zero: np.ndarray
    beta: float
    confidence: float
    beta_mode: str = "bonferroni"
    input_dim: int = 5
    jitter: float = JITTER
    info: dict = field(default_factory=dict)  # fit diagnostics (JSON-safe), not stored in arrays

    def __post_init__(self) -> None:
        self.feature_index = tuple(int(i) for i in self.feature_index)
        self.x_train = np.ascontiguousarray(self.x_train, dtype=float)
        self.y_train = np.ascontiguousarray(self.y_train, dtype=float)
        self.exact_zero = np.asarray(self.exact_zero, dtype=bool)
        n, k = self.x_train.shape
        d = self.y_train.shape[1]
        for name, arr, shape in [
            ("x_mean", self.x_mean, (k,)), ("x_scale", self.x_scale, (k,)),
            ("constant", self.constant, (d,)), ("length_scale", self.length_scale, (d, k)),
            ("noise_level", self.noise_level, (d,)), ("y_mean", self.y_mean, (d,)),
            ("y_std", self.y_std, (d,)), ("exact_zero", self.exact_zero, (d,)),
        ]:
            arr = np.asarray(arr)
            if arr.shape != shape:
                raise ArtifactError(f"GP band: {name} has shape {arr.shape}, expected {shape}")
        if len(self.feature_index) != k:
            raise ArtifactError(
                f"GP band: feature_index has {len(self.feature_index)} entries, x_train has {k} columns"
            )
        self.x_mean = np.asarray(self.x_mean, float)
        self.x_scale = np.asarray(self.x_scale, float)
        self.constant = np.asarray(self.constant, float)
        self.length_scale = np.asarray(self.length_scale, float)
        self.noise_level = np.asarray(self.noise_level, float)
        self.y_mean = np.asarray(self.y_mean, float)
        self.y_std = np.asarray(self.y_std, float)
        live = ~self.exact_zero
        for name, arr in [("constant", self.constant[live]), ("noise_level", self.noise_level[live]),
                          ("y_std", self.y_std[live]), ("length_scale", self.length_scale[live]),
                          ("x_scale", self.x_scale)]:
            if not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
                raise ArtifactError(f"GP band: {name} must be finite and > 0, got {arr.tolist()}")
        if self.beta_mode not in BETA_MODES:
            raise ArtifactError(f"GP band: beta_mode {self.beta_mode!r} not in {BETA_MODES}")
        if not (np.isfinite(self.beta) and self.beta > 0 and 0 <= self.confidence < 1):
            raise ArtifactError(
                f"GP band: beta {self.beta!r} must be > 0 and confidence {self.confidence!r} in [0, 1)"
            )
        self._models: list[_OutputModel] = []
        with threadpool_limits(1):  # small factorizations: one thread is faster on a shared box
            self._build_models(n, d)

    def _build_models(self, n: int, d: int) -> None:
        for j in range(d):
            if self.exact_zero[j]:
                self._models.append(_OutputModel(exact_zero=True))
                continue
            yn = (self.y_train[:, j] - self.y_mean[j]) / self.y_std[j]
            xs, low, alpha = _posterior(self.x_train, yn, float(self.constant[j]),
                                        self.length_scale[j], float(self.noise_level[j]),
                                        self.jitter)
            low_inv = solve_triangular(low, np.eye(n), lower=True, check_finite=False)
            self._models.append(_OutputModel(
                exact_zero=False, constant=float(self.constant[j]),
                length_scale=self.length_scale[j].copy(), noise=float(self.noise_level[j]),
                y_mean=float(self.y_mean[j]), y_std=float(self.y_std[j]), xs=xs,
                xs_sq=np.einsum("ij,ij->i", xs, xs), low=low, alpha=alpha, low_inv=low_inv,
                lml=float(-0.5 * yn @ alpha - np.log(np.diag(low)).sum() - 0.5 * n * math.log(2 * math.pi)),
            ))

    # ------------------------------------------------------------------ sizes

    @property
    def n_train(self) -> int:
        return int(self.x_train.shape[0])

    @property
    def n_outputs(self) -> int:
        return int(self.y_train.shape[1])

    # ------------------------------------------------------------------ prediction

    def features(self, Z: np.ndarray) -> np.ndarray:
        """Standardized GP features ``(Z[:, feature_index] − x_mean) / x_scale``."""
        z = np.asarray(Z, dtype=float)
        if z.ndim != 2 or z.shape[1] != self.input_dim:
            raise ConfigError(
                f"GP band predict: Z must have shape (M, {self.input_dim}), got {z.shape}"
            )
        xf = (z[:, list(self.feature_index)] - self.x_mean) / self.x_scale
        if not np.all(np.isfinite(xf)):
            bad = int((~np.isfinite(xf).all(axis=1)).sum())
            raise ConfigError(f"GP band predict: {bad} rows of Z have NaN or inf features")
        return xf

    def predict(self, Z: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and std of the model error: ``(M, d)``, ``(M, d)``.

        Exact (equal to scikit-learn's ``predict(return_std=True)``), computed in
        chunks of ``chunk`` rows with matrix products, so memory is
        ``O(chunk · n_train)`` whatever ``M``.
        """
        xf = self.features(Z)
        m = xf.shape[0]
        d = self.n_outputs
        mu = np.zeros((m, d))
        sd = np.zeros((m, d))
        chunk = max(1, int(chunk))
        for j, mod in enumerate(self._models):
            if mod.exact_zero:
                continue
            for s in range(0, m, chunk):
                kt = self._cross(mod, xf[s:s + chunk])  # (c, n)
                mu[s:s + chunk, j] = mod.y_std * (kt @ mod.alpha) + mod.y_mean
                v = kt @ mod.low_inv.T  # rows are (L⁻¹ k*)ᵀ
                var = (mod.constant + mod.noise) - np.einsum("ij,ij->i", v, v)
                np.maximum(var, 0.0, out=var)
                sd[s:s + chunk, j] = np.sqrt(var) * mod.y_std
        return mu, sd

    def predict_mean(self, Z: np.ndarray, chunk: int = 2048) -> np.ndarray:
        """Posterior mean only, ``(M, d)``: O(n_train) per point instead of O(n_train²)."""
        xf = self.features(Z)
        m = xf.shape[0]
        mu = np.zeros((m, self.n_outputs))
        chunk = max(1, int(chunk))
        for j, mod in enumerate(self._models):
            if mod.exact_zero:
                continue
            for s in range(0, m, chunk):
                mu[s:s + chunk, j] = mod.y_std * (self._cross(mod, xf[s:s + chunk]) @ mod.alpha) \
                    + mod.y_mean
        return mu

    @staticmethod
    def _cross(mod: _OutputModel, xf: np.ndarray) -> np.ndarray:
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

    def predict_upper(self, Z: np.ndarray, rank: int = 32,
                      chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """Exact mean and a *sound upper bound* on the std, at O(n · rank) per point.

        With ``K = U diag(λ) Uᵀ`` (training kernel incl. noise, λ descending), the
        exact variance is ``k** − Σ_i (u_iᵀ k)² / λ_i``; every term is ≥ 0, so
        keeping only the ``rank`` largest-λ terms can only *increase* the variance.
        The result is ≥ :meth:`predict`'s std (a 1e-9 relative guard on the kept sum
        absorbs rounding) and tight when the kernel spectrum decays (measured:
        ≤ 1 % inflation at rank 20 on the cart-pole band, n = 400).  ``rank >=
        n_train`` gives the exact std.  Use it for large certification grids.
        """
        if int(rank) < 1:
            raise ConfigError(f"GP band predict_upper: rank must be >= 1, got {rank!r}")
        xf = self.features(Z)
        m = xf.shape[0]
        mu = np.zeros((m, self.n_outputs))
        sd = np.zeros((m, self.n_outputs))
        chunk = max(1, int(chunk))
        for j, mod in enumerate(self._models):
            if mod.exact_zero:
                continue
            w_r = self._eigen(mod, int(rank))  # (n, r) = U_r / sqrt(λ_r)
            for s in range(0, m, chunk):
                kt = self._cross(mod, xf[s:s + chunk])
                mu[s:s + chunk, j] = mod.y_std * (kt @ mod.alpha) + mod.y_mean
                proj = kt @ w_r
                kept = np.einsum("ij,ij->i", proj, proj) * (1.0 - 1e-9)
                var = np.maximum((mod.constant + mod.noise) - kept, 0.0)
                sd[s:s + chunk, j] = np.sqrt(var) * mod.y_std
        return mu, sd

    def _eigen(self, mod: _OutputModel, rank: int) -> np.ndarray:
        cache = mod.__dict__.setdefault("_eig_cache", {})
        if "full" not in cache:  # one symmetric eigendecomposition per output, then sliced
            from scipy.linalg import eigh

            k = mod.constant * _rbf_train(mod.xs)
            k[np.diag_indices_from(k)] += mod.noise + self.jitter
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

    def predictive_bound(self, Z: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """``(μ, β σ)``: the band is ``|g − μ| ≤ β σ`` componentwise."""
        mu, sd = self.predict(Z, chunk=chunk)
        return mu, self.beta * sd

    def sklearn_models(self) -> list:
        """Fresh scikit-learn regressors with the stored (fixed) kernels, refitted with
        ``optimizer=None`` on the stored training data (``None`` for exact-zero outputs).

        For cross-checks; they take standardized features (:meth:`features`).
        """
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        out = []
        for j, mod in enumerate(self._models):
            if mod.exact_zero:
                out.append(None)
                continue
            kern = ConstantKernel(mod.constant, "fixed") * RBF(mod.length_scale.copy(), "fixed") \
                + WhiteKernel(mod.noise, "fixed")
            gpr = GaussianProcessRegressor(kernel=kern, alpha=self.jitter, optimizer=None,
                                           normalize_y=True)
            gpr.fit(self.x_train, self.y_train[:, j])
            out.append(gpr)
        return out

    # ------------------------------------------------------------------ storage

    def hyperparameters(self) -> dict:
        """JSON-safe summary for the manifest (hyperparameters, β, sizes, diagnostics)."""
        outs = []
        for j, mod in enumerate(self._models):
            if mod.exact_zero:
                outs.append({"output": j, "model": "exact_zero", "mu": 0.0, "sigma": 0.0,
                             "reason": "structurally exact under the Euler step and all "
                                       "training targets within zero_tol of 0"})
            else:
                outs.append({
                    "output": j, "model": "gp",
                    "constant_value": float(mod.constant),
                    "length_scale": [float(v) for v in mod.length_scale],
                    "noise_level": float(mod.noise),
                    "y_mean": float(mod.y_mean), "y_std": float(mod.y_std),
                    "log_marginal_likelihood": float(mod.lml),
                })
        return {
            "kernel": "ConstantKernel * RBF(anisotropic) + WhiteKernel, normalize_y=True",
            "feature_index": list(self.feature_index),
            "features": [ZSTATE_NAMES[i] if i < len(ZSTATE_NAMES) else f"z{i}"
                         for i in self.feature_index],
            "x_mean": [float(v) for v in self.x_mean],
            "x_scale": [float(v) for v in self.x_scale],
            "n_train": self.n_train,
            "input_dim": self.input_dim,
            "beta": float(self.beta),
            "confidence": float(self.confidence),
            "beta_mode": self.beta_mode,
            "assumption": BETA_ASSUMPTIONS[self.beta_mode],
            "jitter": float(self.jitter),
            "outputs": outs,
            "fit": _json_safe(self.info),
        }

    def to_arrays(self, prefix: str = "gp_") -> dict[str, np.ndarray]:
        """Plain float64 arrays that fully determine the band (``allow_pickle=False`` safe)."""
        p = prefix
        return {
            f"{p}version": np.array(float(FORMAT_VERSION)),
            f"{p}feature_index": np.asarray(self.feature_index, dtype=float),
            f"{p}input_dim": np.array(float(self.input_dim)),
            f"{p}x_mean": self.x_mean.copy(),
            f"{p}x_scale": self.x_scale.copy(),
            f"{p}x_train": self.x_train.copy(),
            f"{p}y_train": self.y_train.copy(),
            f"{p}constant": self.constant.copy(),
            f"{p}length_scale": self.length_scale.copy(),
            f"{p}noise_level": self.noise_level.copy(),
            f"{p}y_mean": self.y_mean.copy(),
            f"{p}y_std": self.y_std.copy(),
            f"{p}exact_zero": self.exact_zero.astype(float),
            f"{p}beta": np.array(float(self.beta)),
            f"{p}confidence": np.array(float(self.confidence)),
            f"{p}beta_fixed": np.array(1.0 if self.beta_mode == "fixed" else 0.0),
            f"{p}beta_mode_code": np.array(float(BETA_MODES.index(self.beta_mode))),
            f"{p}jitter": np.array(float(self.jitter)),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "gp_") -> GPBand:
        """Rebuild a band from :meth:`to_arrays` output (dict or ``np.load`` result).

        The posterior (Cholesky factor, ``alpha``) is recomputed deterministically.
        Raises ``ArtifactError`` naming a missing or malformed array.
        """
        p = prefix
        names = ["version", "feature_index", "input_dim", "x_mean", "x_scale", "x_train",
                 "y_train", "constant", "length_scale", "noise_level", "y_mean", "y_std",
                 "exact_zero", "beta", "confidence", "beta_fixed", "jitter"]
        a = {}
        for n in names:
            if f"{p}{n}" not in arrays:
                raise ArtifactError(f"GP band: array '{p}{n}' is missing")
            arr = np.asarray(arrays[f"{p}{n}"])
            if arr.dtype == object:
                raise ArtifactError(f"GP band: array '{p}{n}' has object dtype")
            arr = arr.astype(float)
            if not np.all(np.isfinite(arr)):
                raise ArtifactError(f"GP band: array '{p}{n}' has non-finite values")
            a[n] = arr
        if int(a["version"]) != FORMAT_VERSION:
            raise ArtifactError(f"GP band: '{p}version' is {a['version']}, expected {FORMAT_VERSION}")
        fi = a["feature_index"]
        if fi.ndim != 1 or np.any(fi != np.round(fi)):
            raise ArtifactError(f"GP band: '{p}feature_index' must be a 1-D integer array")
        x_train, y_train = a["x_train"], a["y_train"]
        if x_train.ndim != 2 or y_train.ndim != 2 or x_train.shape[0] != y_train.shape[0]:
            raise ArtifactError(
                f"GP band: '{p}x_train' {x_train.shape} and '{p}y_train' {y_train.shape} "
                "must be 2-D with the same number of rows"
            )
        return cls(
            feature_index=tuple(int(v) for v in fi), x_mean=a["x_mean"], x_scale=a["x_scale"],
            x_train=x_train, y_train=y_train, constant=a["constant"],
            length_scale=a["length_scale"], noise_level=a["noise_level"], y_mean=a["y_mean"],
            y_std=a["y_std"], exact_zero=a["exact_zero"] > 0.5, beta=float(a["beta"]),
            confidence=float(a["confidence"]),
            beta_mode=_mode_of(arrays, p, a["beta_fixed"]),
            input_dim=int(a["input_dim"]), jitter=float(a["jitter"]),
        )


def _mode_of(arrays, p, beta_fixed) -> str:
    """β mode from the optional code array (older bands: the fixed flag only)."""
    if f"{p}beta_mode_code" not in arrays:
        return "fixed" if beta_fixed > 0.5 else "bonferroni"
    code = float(np.asarray(arrays[f"{p}beta_mode_code"]))
    if code not in range(len(BETA_MODES)):
        raise ArtifactError(f"GP band: '{p}beta_mode_code' is {code}, expected 0..{len(BETA_MODES) - 1}")
    return BETA_MODES[int(code)]


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


# --------------------------------------------------------------------------- fitting


def fit_gp_band(
    Z: np.ndarray,
    G: np.ndarray,
    feature_index: Sequence[int] = (2, 3, 4),
    beta: float | None = None,
    confidence: float | None = 0.95,
    seed: int = 0,
    max_points: int = 500,
    n_restarts: int = 2,
    exact_outputs: Sequence[int] = (0, 2),
    zero_tol: float = 1e-12,
    blas_threads: int | None = 1,
    beta_mode: str | None = None,
    n_points: int | None = None,
    rkhs_norm=None,
    noise_subgaussian=None,
) -> GPBand:
    """Fit the model-error band.

    Args:
        Z: (N, D) inputs ``[x, u]`` (D = 5 for the cart-pole).
        G: (N, d) model errors ``x⁺ − h(x, u)``.
        feature_index: columns of ``Z`` the GP sees (default θ, θ̇, u: the cart-pole
            accelerations do not depend on x, ẋ).
        beta: fixed band width; ``None`` derives it from ``confidence`` (Bonferroni).
        confidence: stated joint confidence in (0, 1); with ``beta=None`` it sets β.
        seed: seeds the subsampling and scikit-learn's optimizer restarts.
        max_points: at most this many training points (seeded subsample without
            replacement); exact GP cost is O(n³) to fit, O(n²) per predicted point.
        n_restarts: scikit-learn ``n_restarts_optimizer``.
        exact_outputs: outputs the nominal structure says are exact (see module doc).
        zero_tol: all-|targets| bound for the exact-zero model of those outputs.
        beta_mode: ``BETA_MODES`` (module docstring); default "fixed" with ``beta``, else
            "bonferroni".  n_points: N of the "union" mode.  rkhs_norm: B (scalar or (d,)) of
            the "rkhs" mode; noise_subgaussian: its R (default: the fitted noise std).
        blas_threads: BLAS threads during the fit (``None``: library default).  The
            fit is many small O(n³) factorizations, for which one thread is
            several times faster than two on a shared machine.

    Raises:
        GPFitError: bad data (shapes, NaN/inf, too few points, constant or
            duplicated inputs) or a failed fit; the message names the problem.
        ConfigError: bad arguments (feature_index, beta, confidence, max_points).
    """
    t0 = time.perf_counter()
    try:
        z = np.asarray(Z, dtype=float)
        g = np.asarray(G, dtype=float)
    except (TypeError, ValueError) as exc:
        raise GPFitError(f"GP data: Z and G must be numeric arrays ({exc})") from None
    if z.ndim != 2:
        raise GPFitError(f"GP data: Z must be 2-D (N, D), got shape {z.shape}")
    if g.ndim == 1:
        g = g[:, None]
    if g.ndim != 2:
        raise GPFitError(f"GP data: G must be 2-D (N, d), got shape {g.shape}")
    if z.shape[0] != g.shape[0]:
        raise GPFitError(
            f"GP data: Z has {z.shape[0]} rows but G has {g.shape[0]}; they must match"
        )
    fi = tuple(int(i) for i in feature_index)
    if len(fi) == 0 or len(set(fi)) != len(fi) or min(fi) < 0 or max(fi) >= z.shape[1]:
        raise ConfigError(
            f"gp.feature_index: {list(fi)} must be distinct columns of Z (0..{z.shape[1] - 1})"
        )
    if max_points < MIN_POINTS:
        raise ConfigError(f"gp.max_points: must be >= {MIN_POINTS}, got {max_points}")
    d = g.shape[1]
    if beta_mode is not None and beta_mode not in BETA_MODES:
        raise ConfigError(f"gp.beta_mode: expected one of {BETA_MODES}, got {beta_mode!r}")
    if beta is not None and beta_mode not in (None, "fixed"):
        raise ConfigError(f"gp: a fixed beta and beta_mode={beta_mode!r} exclude each other")
    if beta is None:
        if confidence is None:
            raise ConfigError("gp: give beta (fixed band width) or confidence (β from it)")
        mode = beta_mode or "bonferroni"
        conf_v = float(confidence)
        if mode == "fixed":
            raise ConfigError("gp: beta_mode='fixed' needs beta")
        if mode == "union":
            if n_points is None:
                raise ConfigError("gp: beta_mode='union' needs n_points (the certificate's evaluation points)")
            beta_v = union_beta(conf_v, d, n_points)
        else:
            if mode == "rkhs" and rkhs_norm is None:
                raise ConfigError("gp: beta_mode='rkhs' needs rkhs_norm (the assumed RKHS norm bound B)")
            beta_v = bonferroni_beta(conf_v, d)  # rkhs: replaced after the fit
    else:
        beta_v = float(beta)
        if not (np.isfinite(beta_v) and beta_v > 0):
            raise ConfigError(f"gp.beta: must be a positive number, got {beta!r}")
        if confidence is not None and not (0.0 < float(confidence) < 1.0):
            raise ConfigError(f"gp.confidence: must lie in (0, 1), got {confidence!r}")
        conf_v = float(confidence) if confidence is not None else implied_confidence(beta_v, d)
        mode = "fixed"

    bad_z = ~np.isfinite(z[:, list(fi)]).all(axis=1)
    bad_g = ~np.isfinite(g).all(axis=1)
    if bad_z.any() or bad_g.any():
        raise GPFitError(
            f"GP data: {int(bad_z.sum())} rows of Z (features) and {int(bad_g.sum())} rows of G "
            "contain NaN or inf"
        )
    n_all = z.shape[0]
    if n_all < MIN_POINTS:
        raise GPFitError(f"GP data: too few points ({n_all}); need at least {MIN_POINTS}")

    idx = np.arange(n_all)
    if n_all > max_points:
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(n_all, size=max_points, replace=False))
    xf = z[idx][:, list(fi)]
    y = g[idx]
    n = xf.shape[0]

    x_mean = xf.mean(axis=0)
    x_std = xf.std(axis=0)
    const_cols = [ZSTATE_NAMES[i] if i < len(ZSTATE_NAMES) else f"z{i}"
                  for i, s in zip(fi, x_std, strict=True) if not s > 1e-12 * max(1.0, np.abs(x_mean).max())]
    if len(const_cols) == len(fi):
        raise GPFitError("GP data: all training inputs are identical; the GP would be singular")
    if const_cols:
        raise GPFitError(
            f"GP data: feature(s) {const_cols} are constant in the training data; the band "
            "could not generalize over them (collect data with varied inputs or drop the feature)"
        )
    n_unique = np.unique(np.round(xf, 12), axis=0).shape[0]
    if n_unique < MIN_POINTS:
        raise GPFitError(
            f"GP data: only {n_unique} distinct input points; need at least {MIN_POINTS}"
        )
    x_scale = x_std
    xs = (xf - x_mean) / x_scale

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    k = len(fi)
    constant = np.zeros(d)
    length_scale = np.ones((d, k))
    noise = np.zeros(d)
    y_mean = np.zeros(d)
    y_std = np.ones(d)
    exact_zero = np.zeros(d, dtype=bool)
    fit_info: dict = {"n_data": int(n_all), "n_train": int(n), "seed": int(seed),
                      "n_restarts": int(n_restarts), "outputs": []}
    exact = set(int(i) for i in exact_outputs)
    for j in range(d):
        yj = y[:, j]
        if j in exact and np.abs(g[:, j]).max() <= zero_tol:
            exact_zero[j] = True
            fit_info["outputs"].append({"output": j, "model": "exact_zero"})
            continue
        kern = ConstantKernel(1.0, CONSTANT_BOUNDS) * RBF(np.ones(k), LENGTH_SCALE_BOUNDS) \
            + WhiteKernel(1e-2, NOISE_BOUNDS)
        gpr = GaussianProcessRegressor(kernel=kern, alpha=JITTER, normalize_y=True,
                                       n_restarts_optimizer=n_restarts, random_state=seed)
        t1 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught, threadpool_limits(blas_threads):
            warnings.simplefilter("always", ConvergenceWarning)
            try:
                gpr.fit(xs, yj)
            except Exception as exc:  # noqa: BLE001 - sklearn/scipy raise many types
                raise GPFitError(
                    f"GP fit of output {j} failed: {type(exc).__name__}: {exc}"
                ) from None
        params = gpr.kernel_.get_params()
        constant[j] = float(params["k1__k1__constant_value"])
        length_scale[j] = np.broadcast_to(np.asarray(params["k1__k2__length_scale"], float), (k,))
        noise[j] = float(params["k2__noise_level"])
        y_mean[j] = float(np.atleast_1d(gpr._y_train_mean)[0])
        y_std[j] = float(np.atleast_1d(gpr._y_train_std)[0])
        at_bounds = []
        for name, val, (lo, hi) in [("constant_value", constant[j], CONSTANT_BOUNDS),
                                    ("noise_level", noise[j], NOISE_BOUNDS)] + \
                [(f"length_scale[{i}]", length_scale[j, i], LENGTH_SCALE_BOUNDS) for i in range(k)]:
            if val <= lo * 1.0001 or val >= hi / 1.0001:
                at_bounds.append(name)
        fit_info["outputs"].append({
            "output": j, "model": "gp", "fit_seconds": time.perf_counter() - t1,
            "log_marginal_likelihood": float(gpr.log_marginal_likelihood_value_),
            "at_bounds": at_bounds,
            "warnings": sorted({str(w.message)[:200] for w in caught
                                if issubclass(w.category, Warning)}),
        })
    fit_info["fit_seconds"] = time.perf_counter() - t0
    band = GPBand(
        feature_index=fi, x_mean=x_mean, x_scale=x_scale, x_train=xs, y_train=y,
        constant=constant, length_scale=length_scale, noise_level=noise, y_mean=y_mean,
        y_std=y_std, exact_zero=exact_zero, beta=beta_v, confidence=conf_v, beta_mode=mode,
        input_dim=int(z.shape[1]), info=fit_info,
    )
    if mode == "rkhs":  # needs the fitted Gram matrices
        band.beta, per = rkhs_beta(band, conf_v, rkhs_norm, noise_subgaussian)
        band.info["rkhs"] = {"beta_per_output": per, "rkhs_norm": np.broadcast_to(rkhs_norm, (d,)).tolist(),
                             "noise_subgaussian": None if noise_subgaussian is None else
                             np.broadcast_to(noise_subgaussian, (d,)).tolist()}
    return band
