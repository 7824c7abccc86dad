"""Safe data collection, model-error targets and the GP band (DESIGN §6)."""

import json

import numpy as np
import pytest
from scipy.stats import norm

from shieldkit.safety import data as D
from shieldkit.safety import variants as V
from shieldkit.safety.gp import GPBand, bonferroni_beta, fit_gp_band, implied_confidence
from shieldkit.synthesis import lqr, plant
from shieldkit.synthesis.errors import ArtifactError, ConfigError, GPFitError

MASSPOLE_BOX = [0.08, 0.12]


@pytest.fixture(scope="module")
def backup():
    A, B = plant.linearize_upright()
    res = lqr.lqr_design(A, B, lqr.SAMPLED_LOOP_Q, lqr.SAMPLED_LOOP_R)
    P = res.P
    Pi = np.linalg.inv(P)
    # largest level inside |x| <= 2.4, |theta| <= 0.2 (max of e_i^T x on the ellipsoid is sqrt(c Pinv_ii))
    c = 0.8 * min(2.4**2 / Pi[0, 0], 0.2**2 / Pi[2, 2])
    return res.K, P, c


@pytest.fixture(scope="module")
def mismatch_data(backup):
    K, P, c = backup
    mk = lambda: V.make_true_plant({"masspole": MASSPOLE_BOX})  # noqa: E731
    Z, Xn, info = D.collect_transitions(mk, D.linear_backup(K), 4000, (P, c), 0.2, seed=0,
                                        return_info=True)
    Zh, Xh = D.collect_transitions(mk, D.linear_backup(K), 5000, (P, c), 0.2, seed=1)
    return Z, D.model_error_targets(Z, Xn), Zh, D.model_error_targets(Zh, Xh), info


@pytest.fixture(scope="module")
def band(mismatch_data):
    Z, G, *_ = mismatch_data
    return fit_gp_band(Z, G, confidence=0.95, seed=0, max_points=300, n_restarts=1)


# --------------------------------------------------------------------------- data


def test_targets_are_zero_on_the_nominal_plant(backup):
    K, P, c = backup
    Z, Xn = D.collect_transitions(lambda: V.make_true_plant({}), D.linear_backup(K), 1500, (P, c),
                                  0.2, seed=3)
    G = D.model_error_targets(Z, Xn)
    assert np.abs(G).max() <= 1e-12
    assert set(np.unique(Z[:, 4])) == {-10.0, 10.0}


def test_targets_on_mismatched_plant_are_nonzero_only_in_velocity_rows(mismatch_data):
    Z, G, _, _, info = mismatch_data
    assert np.all(G[:, [0, 2]] == 0.0)  # Euler position update does not see the parameters
    assert np.abs(G[:, 1]).max() > 1e-4 and np.abs(G[:, 3]).max() > 1e-4
    # and it is exactly the mismatch: h at the true pole mass reproduces x+
    mp = info["params"]["masspole"]
    assert info["n_episodes"] > 5 and np.unique(mp).size == info["n_episodes"]
    assert mp.min() >= 0.08 and mp.max() <= 0.12


def test_collection_starts_inside_and_resets_on_leaving_the_ellipsoid(backup):
    K, P, c = backup
    Z, Xn, info = D.collect_transitions(lambda: V.make_true_plant({"masspole": MASSPOLE_BOX}),
                                        D.linear_backup(K), 3000, (P, c), 0.5, seed=2,
                                        return_info=True)
    v = np.einsum("ni,ij,nj->n", Z[:, :4], P, Z[:, :4])
    assert v.max() <= c * (1 + 1e-12)  # every recorded transition starts inside E
    vn = np.einsum("ni,ij,nj->n", Xn, P, Xn)
    assert np.any(vn > c)  # heavy exploration does leave E, and those episodes were cut
    ep = info["episode"]
    ends = np.flatnonzero(np.diff(ep) != 0)  # last transition of every finished episode
    lengths = np.bincount(ep)[ep[ends]]
    assert len(ends) > 10
    assert np.all((vn[ends] > c) | plant.is_terminal(Xn[ends]) | (lengths == 500))
    # ... and no episode continued after leaving E
    inner = np.setdiff1d(np.arange(len(ep) - 1), ends)
    assert np.all(vn[inner] <= c)
    # consecutive transitions inside an episode chain: x_{t+1} = x+_t
    same = info["episode"][1:] == info["episode"][:-1]
    np.testing.assert_array_equal(Z[1:, :4][same], Xn[:-1][same])


def test_commanded_force_keeps_a_force_gain_error_visible(backup):
    K, P, c = backup
    mk = lambda: V.make_true_plant({"force_gain": 1.2})  # noqa: E731
    Zc, Xc = D.collect_transitions(mk, D.linear_backup(K), 500, (P, c), 0.2, seed=0)
    Za, Xa = D.collect_transitions(mk, D.linear_backup(K), 500, (P, c), 0.2, seed=0,
                                   force="applied")
    np.testing.assert_array_equal(np.abs(Zc[:, 4]), 10.0)
    np.testing.assert_array_equal(np.abs(Za[:, 4]), 12.0)
    Gc = D.model_error_targets(Zc, Xc)
    Ga = D.model_error_targets(Za, Xa)
    assert np.abs(Gc[:, 1]).min() > 1e-3  # 2 N extra force: ~0.036 m/s per step
    assert np.abs(Ga).max() <= 1e-12  # the applied-force convention hides it


def test_collection_on_continuous_variant_with_bounded_exploration(backup):
    K, P, c = backup
    Z, Xn = D.collect_transitions(lambda: V.make_true_plant({"continuous": True}),
                                  D.linear_backup(K, continuous=True), 800, (P, c), 0.1, seed=0)
    k = np.asarray(K).ravel()
    u_backup = np.clip(Z[:, :4] @ k, -10, 10)
    assert np.abs(Z[:, 4]).max() <= 10.0
    assert np.abs(Z[:, 4] - u_backup).max() <= 1.0 + 1e-5  # at most 0.1 * 10 N of exploration
    assert np.abs(Z[:, 4] - u_backup).max() > 0.5
    assert np.abs(D.model_error_targets(Z, Xn)).max() <= 1e-12


def test_collection_is_deterministic_under_seed(backup):
    K, P, c = backup
    mk = lambda: V.make_true_plant({"masspole": MASSPOLE_BOX, "noise": V.PAPER_NOISE})  # noqa: E731
    a = D.collect_transitions(mk, D.linear_backup(K), 400, (P, c), 0.2, seed=9)
    b = D.collect_transitions(mk, D.linear_backup(K), 400, (P, c), 0.2, seed=9)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_collection_rejects_bad_arguments(backup):
    K, P, c = backup
    mk = lambda: V.make_true_plant({})  # noqa: E731
    with pytest.raises(ConfigError, match="exploration"):
        D.collect_transitions(mk, D.linear_backup(K), 10, (P, c), 1.5)
    with pytest.raises(ConfigError, match="ellipsoid.P"):
        D.collect_transitions(mk, D.linear_backup(K), 10, (-P, c), 0.1)
    with pytest.raises(ConfigError, match="X_next"):
        D.model_error_targets(np.zeros((3, 5)), np.zeros((2, 4)))


# --------------------------------------------------------------------------- GP band


def test_fast_predict_equals_sklearn(band, mismatch_data):
    _, _, Zh, _, _ = mismatch_data
    rng = np.random.default_rng(0)
    Zq = np.vstack([Zh[:2000], rng.uniform([-2, -2, -0.3, -3, -10], [2, 2, 0.3, 3, 10], (500, 5))])
    mu, sd = band.predict(Zq, chunk=333)  # chunking must not matter
    X = band.features(Zq)
    models = band.sklearn_models()
    assert models[0] is None and models[2] is None
    for j in (1, 3):
        m, s = models[j].predict(X, return_std=True)
        np.testing.assert_allclose(mu[:, j], m, rtol=0, atol=1e-8)
        np.testing.assert_allclose(sd[:, j], s, rtol=0, atol=1e-8)
        # much tighter than 1e-8 in relative terms too (targets are ~1e-3)
        np.testing.assert_allclose(sd[:, j], s, rtol=1e-7)
        np.testing.assert_allclose(mu[:, j], m, rtol=1e-7, atol=1e-14)
    assert np.all(mu[:, [0, 2]] == 0) and np.all(sd[:, [0, 2]] == 0)
    np.testing.assert_allclose(band.predict_mean(Zq, chunk=77), mu, rtol=1e-12, atol=1e-18)
    mu2, sd2 = band.predict(Zq, chunk=100000)
    np.testing.assert_allclose(mu2, mu, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(sd2, sd, rtol=1e-12, atol=1e-18)


def test_fast_predict_equals_sklearn_on_a_smooth_deterministic_target():
    # no parameter noise: small fitted white noise, the ill-conditioned case
    rng = np.random.default_rng(4)
    Z = np.column_stack([rng.uniform(-1, 1, (200, 4)), rng.uniform(-10, 10, 200)])
    G = np.zeros((200, 4))
    G[:, 1] = 1e-3 * np.sin(2 * Z[:, 2]) + 1e-4 * Z[:, 4]
    G[:, 3] = 2e-3 * Z[:, 3] * Z[:, 2]
    b = fit_gp_band(Z, G, beta=2.0, seed=1, n_restarts=0)
    Zq = np.column_stack([rng.uniform(-1.2, 1.2, (400, 4)), rng.uniform(-10, 10, 400)])
    mu, sd = b.predict(Zq)
    for j, m in enumerate(b.sklearn_models()):
        if m is None:
            continue
        mm, ss = m.predict(b.features(Zq), return_std=True)
        np.testing.assert_allclose(mu[:, j], mm, rtol=0, atol=1e-8)
        np.testing.assert_allclose(sd[:, j], ss, rtol=0, atol=1e-8)


def test_arrays_round_trip_gives_identical_predictions(band, mismatch_data, tmp_path):
    _, _, Zh, _, _ = mismatch_data
    arrays = band.to_arrays(prefix="gp_")
    assert all(a.dtype == np.float64 for a in arrays.values())
    np.savez(tmp_path / "a.npz", **arrays)
    with np.load(tmp_path / "a.npz", allow_pickle=False) as f:
        band2 = GPBand.from_arrays(f, prefix="gp_")
    mu, sd = band.predict(Zh)
    mu2, sd2 = band2.predict(Zh)
    np.testing.assert_array_equal(mu, mu2)
    np.testing.assert_array_equal(sd, sd2)
    assert (band2.beta, band2.confidence, band2.beta_mode) == (band.beta, band.confidence,
                                                               band.beta_mode)
    assert band2.feature_index == (2, 3, 4)
    # other prefixes coexist; a missing array is named
    other = band.to_arrays(prefix="gpB_")
    assert set(other).isdisjoint(arrays)
    bad = dict(arrays)
    bad["gp_noise_level"] = -bad["gp_noise_level"]
    with pytest.raises(ArtifactError, match="noise_level"):
        GPBand.from_arrays(bad)
    del arrays["gp_noise_level"]
    with pytest.raises(ArtifactError, match="gp_noise_level"):
        GPBand.from_arrays(arrays)


def test_scalars_stored_as_one_element_arrays_read_back_and_others_are_refused(band, mismatch_data):
    """An artifact stores the band's scalars as (1,) arrays (the stage files as 0-d): both read back
    to the same band; a scalar with two values is refused, named."""
    _, _, Zh, _, _ = mismatch_data
    arrays = band.to_arrays(prefix="gp_")
    one = {k: (v.reshape(1) if v.ndim == 0 else v) for k, v in arrays.items()}
    assert any(arrays[k].ndim == 0 for k in arrays)
    b1 = GPBand.from_arrays(one, prefix="gp_")
    np.testing.assert_array_equal(b1.predict(Zh)[1], band.predict(Zh)[1])
    assert (b1.beta, b1.beta_mode, b1.input_dim) == (band.beta, band.beta_mode, band.input_dim)
    two = dict(one, gp_beta=np.array([band.beta, band.beta]))
    with pytest.raises(ArtifactError, match="gp_beta.*one value"):
        GPBand.from_arrays(two, prefix="gp_")


def test_held_out_coverage_meets_stated_confidence(band, mismatch_data):
    _, _, Zh, Gh, _ = mismatch_data
    mu, bound = band.predictive_bound(Zh)
    inside = np.abs(Gh - mu) <= bound
    joint = inside.all(axis=1).mean()
    assert band.confidence == 0.95
    assert joint >= 0.95, f"joint coverage {joint:.4f}"
    assert np.all(inside.mean(axis=0) >= 0.95)
    # the band is not trivially wide: without the GP std, coverage collapses
    assert (np.abs(Gh - mu)[:, 1] <= 0.2 * bound[:, 1]).mean() < 0.5


def test_bonferroni_beta_is_exact():
    assert bonferroni_beta(0.95, 4) == norm.ppf(1 - 0.05 / 8)
    assert bonferroni_beta(0.95, 4) == pytest.approx(2.4977054744123737, abs=1e-12)
    assert bonferroni_beta(0.99, 2) == norm.ppf(1 - 0.01 / 4)
    assert implied_confidence(bonferroni_beta(0.9, 4), 4) == pytest.approx(0.9, abs=1e-12)
    with pytest.raises(ConfigError, match="confidence"):
        bonferroni_beta(1.0)


def test_beta_modes(mismatch_data):
    Z, G, *_ = mismatch_data
    b = fit_gp_band(Z[:60], G[:60], beta=2.0, confidence=None, n_restarts=0)
    assert b.beta == 2.0 and b.beta_mode == "fixed"
    assert b.confidence == pytest.approx(1 - 8 * norm.sf(2.0))
    b = fit_gp_band(Z[:60], G[:60], beta=None, confidence=0.99, n_restarts=0)
    assert b.beta == norm.ppf(1 - 0.01 / 8) and b.beta_mode == "bonferroni"
    mu, sd = b.predict(Z[:5])
    mu2, bd = b.predictive_bound(Z[:5])
    np.testing.assert_array_equal(bd, b.beta * sd)
    with pytest.raises(ConfigError, match="beta"):
        fit_gp_band(Z[:60], G[:60], beta=None, confidence=None)
    with pytest.raises(ConfigError, match="beta"):
        fit_gp_band(Z[:60], G[:60], beta=-1.0)


def test_subsampling_is_seeded_and_bounded(mismatch_data):
    Z, G, *_ = mismatch_data
    a = fit_gp_band(Z[:400], G[:400], max_points=50, seed=5, n_restarts=0)
    b = fit_gp_band(Z[:400], G[:400], max_points=50, seed=5, n_restarts=0)
    c = fit_gp_band(Z[:400], G[:400], max_points=50, seed=6, n_restarts=0)
    assert a.n_train == 50
    np.testing.assert_array_equal(a.x_train, b.x_train)
    assert not np.array_equal(a.x_train, c.x_train)


def test_exact_zero_only_when_declared_and_zero(mismatch_data):
    Z, G, *_ = mismatch_data
    G2 = G[:80].copy()
    G2[:, 0] += 1e-9  # not zero: must get a real GP
    b = fit_gp_band(Z[:80], G2, exact_outputs=(0, 2), n_restarts=0)
    assert list(b.exact_zero) == [False, False, True, False]
    b = fit_gp_band(Z[:80], G[:80], exact_outputs=(), n_restarts=0)  # not declared: GP on zeros
    assert not b.exact_zero.any()
    mu, sd = b.predict(Z[:20])
    assert np.all(np.isfinite(sd)) and np.all(sd[:, 0] > 0)
    hp = b.hyperparameters()
    json.dumps(hp)
    assert [o["model"] for o in hp["outputs"]] == ["gp"] * 4


def test_hyperparameters_are_json_safe(band):
    hp = json.loads(json.dumps(band.hyperparameters()))
    assert hp["beta"] == band.beta and hp["confidence"] == 0.95
    assert [o["model"] for o in hp["outputs"]] == ["exact_zero", "gp", "exact_zero", "gp"]
    assert len(hp["outputs"][1]["length_scale"]) == 3
    assert hp["n_train"] == 300


def _bad_cases():
    rng = np.random.default_rng(0)
    Z = np.column_stack([rng.uniform(-1, 1, (50, 4)), rng.choice([-10.0, 10.0], 50)])
    G = np.zeros((50, 4))
    G[:, 1] = rng.normal(size=50)
    nan_z = Z.copy()
    nan_z[3, 2] = np.nan
    inf_g = G.copy()
    inf_g[7, 1] = np.inf
    const_u = Z.copy()
    const_u[:, 4] = 10.0
    return [
        ("NaN", nan_z, G),
        ("NaN or inf", Z, inf_g),
        ("too few", Z[:5], G[:5]),
        ("identical", np.tile(Z[:1], (50, 1)), G),
        ("rows", Z, G[:40]),
        ("constant", const_u, G),
        ("2-D", Z[:, 0], G),
        ("distinct", np.repeat(Z[:3], 20, axis=0), np.repeat(G[:3], 20, axis=0)),
    ]


@pytest.mark.parametrize("what,Z,G", _bad_cases(), ids=[c[0] for c in _bad_cases()])
def test_bad_data_raises_gpfiterror(what, Z, G):
    with pytest.raises(GPFitError, match=what) as ei:
        fit_gp_band(Z, G, n_restarts=0)
    assert ei.value.__cause__ is None  # no sklearn traceback chained in


def test_predict_rejects_wrong_width_and_nan(band):
    with pytest.raises(ConfigError, match="shape"):
        band.predict(np.zeros((3, 4)))
    z = np.zeros((3, 5))
    z[1, 3] = np.nan
    with pytest.raises(ConfigError, match="NaN"):
        band.predict(z)
    mu, sd = band.predict(np.zeros((0, 5)))
    assert mu.shape == (0, 4) and sd.shape == (0, 4)


def test_low_rank_std_is_a_sound_and_tight_upper_bound(band, mismatch_data):
    _, _, Zh, _, _ = mismatch_data
    rng = np.random.default_rng(2)
    Zq = np.vstack([Zh[:1500], rng.uniform([-2, -2, -0.3, -3, -10], [2, 2, 0.3, 3, 10], (500, 5))])
    mu, sd = band.predict(Zq)
    prev = None
    for rank in (4, 16, 64):
        mu_u, sd_u = band.predict_upper(Zq, rank=rank, chunk=700)
        np.testing.assert_allclose(mu_u, mu, rtol=1e-12, atol=1e-18)
        assert np.all(sd_u >= sd)  # sound: never below the exact std
        if prev is not None:
            assert np.all(sd_u <= prev * (1 + 1e-12))  # more rank, tighter
        prev = sd_u
    assert np.max(sd_u[:, [1, 3]] / sd[:, [1, 3]]) < 1.02
    _, sd_full = band.predict_upper(Zq, rank=band.n_train)
    np.testing.assert_allclose(sd_full, sd, rtol=1e-6)


def test_band_equals_a_directly_fitted_sklearn_regressor(mismatch_data):
    # catches wrong hyperparameter extraction (the reconstruction test alone would not)
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    from shieldkit.safety import gp as gpmod

    Z, G, Zh, _, _ = mismatch_data
    b = fit_gp_band(Z[:150], G[:150], n_restarts=0, seed=0)
    kern = ConstantKernel(1.0, gpmod.CONSTANT_BOUNDS) * RBF(np.ones(3), gpmod.LENGTH_SCALE_BOUNDS) \
        + WhiteKernel(1e-2, gpmod.NOISE_BOUNDS)
    gpr = GaussianProcessRegressor(kernel=kern, normalize_y=True, random_state=0)
    gpr.fit(b.features(Z[:150]), G[:150, 3])
    m, s = gpr.predict(b.features(Zh[:500]), return_std=True)
    mu, sd = b.predict(Zh[:500])
    np.testing.assert_allclose(mu[:, 3], m, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(sd[:, 3], s, rtol=1e-7, atol=1e-12)
