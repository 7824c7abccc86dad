"""Uniform-confidence β of the GP band (safety/gp.py): union bound over evaluation points and the
RKHS-style bound (Chowdhury & Gopalan 2017; Fiedler et al. 2021), exact values, coverage, storage."""

import math

import numpy as np
import pytest
from scipy.stats import norm

from shieldkit.safety.gp import (
    BETA_ASSUMPTIONS,
    GPBand,
    bonferroni_beta,
    fit_gp_band,
    rkhs_beta,
    union_beta,
)
from shieldkit.synthesis.errors import ArtifactError, ConfigError


def _data(n=200, seed=0, noise=1e-3):
    """A smooth model error in (θ, θ̇, u) with small Gaussian noise; output 1 only (others 0)."""
    rng = np.random.default_rng(seed)
    Z = np.column_stack([np.zeros(n), np.zeros(n), rng.uniform(-0.2, 0.2, n), rng.uniform(-1.5, 1.5, n),
                         rng.choice([-10.0, 10.0], n)])
    f = lambda Z: 0.01 * np.sin(5 * Z[:, 2]) + 0.004 * Z[:, 3] ** 2 + 0.0005 * Z[:, 4]  # noqa: E731
    G = np.zeros((n, 4))
    G[:, 1] = f(Z) + noise * rng.normal(size=n)
    return Z, G, f


def test_union_beta_exact_values():
    assert union_beta(0.95, 4, 1) == pytest.approx(bonferroni_beta(0.95, 4), rel=1e-12)
    assert union_beta(0.95, 4, 160_000) == pytest.approx(norm.isf(0.05 / (8 * 160_000)), rel=1e-12)
    assert union_beta(0.95, 4, 10) < union_beta(0.95, 4, 1000) < union_beta(0.95, 4, 10**6)
    with pytest.raises(ConfigError):
        union_beta(0.95, 4, 0)
    with pytest.raises(ConfigError):
        union_beta(1.0, 4, 10)


def test_rkhs_beta_equals_the_formula_with_numpy_logdet():
    Z, G, _ = _data()
    band = fit_gp_band(Z, G, confidence=0.95, seed=0, max_points=150, n_restarts=0, beta_mode="rkhs",
                       rkhs_norm=3.0)
    assert band.beta_mode == "rkhs"
    mod = band._models[1]
    lam = mod.noise + band.jitter
    K = mod.constant * np.exp(-0.5 * ((mod.xs[:, None, :] - mod.xs[None, :, :]) ** 2).sum(-1))
    _, logdet = np.linalg.slogdet(K / lam * max(1, lam) + max(1, lam) * np.eye(K.shape[0]))
    expected = 3.0 + 1.0 * math.sqrt(logdet + 2 * math.log(4 / 0.05))  # R = √λ by default
    assert band.info["rkhs"]["beta_per_output"][1] == pytest.approx(expected, rel=1e-9)
    assert band.beta == pytest.approx(max(band.info["rkhs"]["beta_per_output"]))
    # uniform over the set costs more than pointwise
    assert band.beta > bonferroni_beta(0.95, 4)
    # and the stated assumption travels with the band
    assert band.hyperparameters()["assumption"] == BETA_ASSUMPTIONS["rkhs"]


def test_rkhs_band_covers_the_true_function_uniformly_on_a_dense_grid():
    Z, G, f = _data(n=300, seed=1)
    band = fit_gp_band(Z, G, confidence=0.95, seed=0, max_points=300, n_restarts=0, beta_mode="rkhs",
                       rkhs_norm=3.0)
    th, td = np.meshgrid(np.linspace(-0.2, 0.2, 61), np.linspace(-1.5, 1.5, 61), indexing="ij")
    for u in (-10.0, 10.0):
        Q = np.column_stack([np.zeros(th.size), np.zeros(th.size), th.ravel(), td.ravel(), np.full(th.size, u)])
        mu, sd = band.predict(Q)
        assert np.all(np.abs(f(Q) - mu[:, 1]) <= band.beta * sd[:, 1])


def test_union_mode_and_storage_round_trip():
    Z, G, _ = _data(n=120)
    band = fit_gp_band(Z, G, confidence=0.9, seed=0, max_points=120, n_restarts=0, beta_mode="union",
                       n_points=5000)
    assert band.beta == pytest.approx(union_beta(0.9, 4, 5000))
    back = GPBand.from_arrays(band.to_arrays())
    assert back.beta_mode == "union" and back.beta == band.beta
    arrays = band.to_arrays()
    del arrays["gp_beta_mode_code"]  # bands written before the mode code: the fixed flag decides
    assert GPBand.from_arrays(arrays).beta_mode == "bonferroni"
    arrays = band.to_arrays()
    arrays["gp_beta_mode_code"] = np.array(7.0)
    with pytest.raises(ArtifactError):
        GPBand.from_arrays(arrays)


def test_bad_beta_configurations_are_refused():
    Z, G, _ = _data(n=60)
    with pytest.raises(ConfigError):
        fit_gp_band(Z, G, confidence=0.95, beta_mode="union")  # no n_points
    with pytest.raises(ConfigError):
        fit_gp_band(Z, G, confidence=0.95, beta_mode="rkhs")  # no B
    with pytest.raises(ConfigError):
        fit_gp_band(Z, G, beta=2.0, beta_mode="rkhs", rkhs_norm=1.0)
    with pytest.raises(ConfigError):
        fit_gp_band(Z, G, confidence=0.95, beta_mode="tight")
    band = fit_gp_band(Z, G, confidence=0.95, seed=0, max_points=60, n_restarts=0)
    with pytest.raises(ConfigError):
        rkhs_beta(band, 0.95, -1.0)
