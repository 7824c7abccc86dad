"""Fitting the GP model-error band with scikit-learn (DESIGN §6; concept in :mod:`shieldkit.safety.gp`)."""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from shieldkit.safety.gp_band import GPBand
from shieldkit.safety.gp_beta import (
    BETA_MODES,
    bonferroni_beta,
    implied_confidence,
    rkhs_beta,
    union_beta,
)
from shieldkit.safety.gp_features import check_feature_index, feature_matrix, feature_names
from shieldkit.safety.gp_posterior import JITTER
from shieldkit.synthesis.errors import ConfigError, GPFitError

__all__ = ["CONSTANT_BOUNDS", "LENGTH_SCALE_BOUNDS", "MIN_POINTS", "NOISE_BOUNDS", "fit_gp_band"]

MIN_POINTS = 10

# Hyperparameter bounds in standardized feature / normalized target units.
CONSTANT_BOUNDS = (1e-3, 1e4)
LENGTH_SCALE_BOUNDS = (1e-2, 1e3)
NOISE_BOUNDS = (1e-6, 1e1)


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
        feature_index: columns of ``Z`` the GP sees (θ, θ̇, u: the frictionless cart-pole's
            accelerations do not depend on x, ẋ), or 5 = the derived ``sgn(ẋ)``, through which
            alone a Coulomb cart friction depends on ẋ (:mod:`~shieldkit.safety.gp_features`).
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
    fi = check_feature_index(feature_index, z.shape[1])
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

    bad_z = ~np.isfinite(feature_matrix(z, fi)).all(axis=1)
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
    xf = feature_matrix(z[idx], fi)
    y = g[idx]
    n = xf.shape[0]

    x_mean = xf.mean(axis=0)
    x_std = xf.std(axis=0)
    const_cols = [name for name, s in zip(feature_names(fi), x_std, strict=True)
                  if not s > 1e-12 * max(1.0, np.abs(x_mean).max())]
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
