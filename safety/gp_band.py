"""The GP model-error band object: validation, exact and fast prediction, storage hooks.

Built by :func:`shieldkit.safety.gp.fit_gp_band`; the concept (targets, σ, β, exact
outputs, the fast posterior) is documented in :mod:`shieldkit.safety.gp`.  The posterior
kernels are in :mod:`shieldkit.safety.gp_posterior`, the arrays / JSON in
:mod:`shieldkit.safety.gp_storage`, β in :mod:`shieldkit.safety.gp_beta`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from shieldkit.safety.gp_beta import BETA_MODES
from shieldkit.safety.gp_features import check_feature_index, feature_matrix
from shieldkit.safety.gp_posterior import (
    JITTER,
    OutputModel,
    build_output_model,
    cross_kernel,
    eigen_weights,
    mean_std,
)
from shieldkit.safety.gp_storage import band_arrays, band_fields_from_arrays, band_summary
from shieldkit.synthesis.errors import ArtifactError, ConfigError

__all__ = ["GPBand", "band_violations"]


@dataclass(eq=False)
class GPBand:
    """Model-error band ``|g − μ(z)| ≤ β σ(z)`` (build with :func:`fit_gp_band`).

    Attributes:
        feature_index: columns of ``Z`` the GP sees, or 5 = the derived ``sgn(ẋ)``
            (:mod:`~shieldkit.safety.gp_features`).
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
        try:
            check_feature_index(self.feature_index, int(self.input_dim))
        except ConfigError as exc:
            raise ArtifactError(f"GP band: {exc}") from None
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
        self._models: list[OutputModel] = []
        with threadpool_limits(1):  # small factorizations: one thread is faster on a shared box
            self._build_models(n, d)

    def _build_models(self, n: int, d: int) -> None:
        for j in range(d):
            if self.exact_zero[j]:
                self._models.append(OutputModel(exact_zero=True))
                continue
            self._models.append(build_output_model(
                self.x_train, self.y_train[:, j], float(self.constant[j]), self.length_scale[j],
                float(self.noise_level[j]), float(self.y_mean[j]), float(self.y_std[j]), self.jitter))

    # ------------------------------------------------------------------ sizes

    @property
    def n_train(self) -> int:
        return int(self.x_train.shape[0])

    @property
    def n_outputs(self) -> int:
        return int(self.y_train.shape[1])

    # ------------------------------------------------------------------ prediction

    def features(self, Z: np.ndarray) -> np.ndarray:
        """Standardized GP features ``(φ(Z) − x_mean) / x_scale``, φ = the columns of
        ``feature_index`` (index 5: ``sgn(Z[:, 1])``, :func:`~shieldkit.safety.gp_features.feature_matrix`)."""
        z = np.asarray(Z, dtype=float)
        if z.ndim != 2 or z.shape[1] != self.input_dim:
            raise ConfigError(
                f"GP band predict: Z must have shape (M, {self.input_dim}), got {z.shape}"
            )
        xf = (feature_matrix(z, self.feature_index) - self.x_mean) / self.x_scale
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
                mu[s:s + chunk, j], sd[s:s + chunk, j] = mean_std(mod, xf[s:s + chunk])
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
                mu[s:s + chunk, j] = mean_std(mod, xf[s:s + chunk], with_std=False)[0]
        return mu

    _cross = staticmethod(cross_kernel)  # the name before the split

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
            w_r = eigen_weights(mod, int(rank))  # (n, r) = U_r / sqrt(λ_r)
            for s in range(0, m, chunk):
                kt = cross_kernel(mod, xf[s:s + chunk])
                mu[s:s + chunk, j] = mod.y_std * (kt @ mod.alpha) + mod.y_mean
                proj = kt @ w_r
                kept = np.einsum("ij,ij->i", proj, proj) * (1.0 - 1e-9)
                var = np.maximum((mod.constant + mod.noise) - kept, 0.0)
                sd[s:s + chunk, j] = np.sqrt(var) * mod.y_std
        return mu, sd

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
        return band_summary(self)

    def to_arrays(self, prefix: str = "gp_") -> dict[str, np.ndarray]:
        """Plain float64 arrays that fully determine the band (``allow_pickle=False`` safe)."""
        return band_arrays(self, prefix)

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "gp_") -> GPBand:
        """Rebuild a band from :meth:`to_arrays` output (dict or ``np.load`` result).

        The posterior (Cholesky factor, ``alpha``) is recomputed deterministically.
        Raises ``ArtifactError`` naming a missing or malformed array.
        """
        return cls(**band_fields_from_arrays(arrays, prefix))


def band_violations(band: GPBand, Z, residuals, per_output: bool = False) -> np.ndarray:
    """Which observed transitions fall outside the band ``|g − μ(z)| <= β σ(z)`` pointwise.

    Args:
        Z: (N, 5) inputs ``[x, u]`` of the transitions (the force convention of the fit).
        residuals: (N, d) observed model errors ``g = x⁺ − h(x, u)`` (the GP's targets).
        per_output: return the (N, d) mask instead of its row-wise any.

    Returns:
        (N,) bool (or (N, d)): True where some output lies outside ``[μ − βσ, μ + βσ]``
        (exact posterior, :meth:`GPBand.predict`; a pointwise check of data, not an enclosure).  A plant well beyond the fitted data
        (e.g. 10× the friction) shows up as a large flagged fraction.
    """
    g = np.asarray(residuals, dtype=float)
    z = np.asarray(Z, dtype=float)
    if g.ndim != 2 or g.shape != (z.shape[0], band.n_outputs):
        raise ConfigError(f"band_violations: residuals must be ({z.shape[0]}, {band.n_outputs}), got {g.shape}")
    mu, sd = band.predict(z)
    out = np.abs(g - mu) > band.beta * sd
    return out if per_output else out.any(axis=1)
