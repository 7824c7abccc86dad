"""Rigorous enclosure of the GP band over state boxes (safety/gp_enclosure.py, interface I1):
dense samples inside, Arb (python-flint) values inside, an exact one-point case, band_upper_global,
band_violations."""

import numpy as np
import pytest

from shieldkit.safety.gp import GPBand, fit_gp_band
from shieldkit.safety.gp_band import band_violations
from shieldkit.safety.gp_enclosure import (
    band_upper,
    band_upper_global,
    mean_enclosure,
    std_upper,
)
from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import ConfigError

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


def _data(n, seed=0, mu_c=0.01):
    from shieldkit.safety.friction import friction_step

    rng = np.random.default_rng(seed)
    X = rng.uniform([-0.5, -1, -0.2, -1.5], [0.5, 1, 0.2, 1.5], (n, 4))
    u = rng.choice([-10.0, 10.0], n)
    mp = rng.uniform(0.08, 0.12, n)
    G = friction_step(X, u, mu_c, 5e-4, masspole=mp) - plant.step(X, u, masspole=mp)
    return np.column_stack([X, u]), G


@pytest.fixture(scope="module")
def band():
    Z, G = _data(120)
    return fit_gp_band(Z, G, feature_index=(1, 2, 3, 4), confidence=0.95, seed=0, n_restarts=0)


def _samples_inside(band, lo, hi, f, n, rng):
    S = np.vstack([rng.uniform(lo, hi, (n, 4)), lo, hi])
    mu, sd = band.predict(np.column_stack([S, np.full(len(S), f)]))
    return mu, sd


@pytest.mark.parametrize("rank", [8, None])
def test_dense_samples_lie_inside_the_enclosure(band, rank):
    rng = np.random.default_rng(1)
    c = rng.uniform([-0.5, -1, -0.2, -1.5], [0.5, 1, 0.2, 1.5], (40, 4))
    w = rng.uniform(0, 1, (40, 4)) * np.array([0.5, 0.4, 0.06, 0.4])
    w[:5] = 0.0  # degenerate boxes (points)
    w[5:10] *= 8  # large boxes: the natural form is used
    lo, hi = c - w / 2, c + w / 2
    f = rng.choice([-10.0, 10.0], 40)
    U = band_upper(band, lo, hi, f, rank=rank)
    ml, mh = mean_enclosure(band, lo, hi, f, rank=rank)
    su = std_upper(band, lo, hi, f, rank=rank)
    assert U.shape == (40, 4) and np.all(U[:, [0, 2]] == 0)  # exact-zero position rows
    for i in range(40):
        mu, sd = _samples_inside(band, lo[i], hi[i], f[i], 300, rng)
        assert np.all(ml[i] <= mu) and np.all(mu <= mh[i])
        assert np.all(sd <= su[i])
        assert np.all(np.abs(mu) + band.beta * sd <= U[i])
    # tight on points with the full W: a degenerate box's bound is within 1e-6 relative of the value
    mu0, sd0 = band.predict(np.column_stack([lo[:5], f[:5]]))
    val = np.abs(mu0) + band.beta * sd0
    if rank is None:
        assert np.all(U[:5, [1, 3]] <= val[:, [1, 3]] * (1 + 1e-6) + 1e-12)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4), st.lists(st.floats(0, 0.3), min_size=4, max_size=4),
       st.sampled_from([-10.0, 10.0]))
def test_hypothesis_random_boxes(band, center, width, force):
    c = np.array(center) * np.array([0.5, 1, 0.2, 1.5])
    w = np.array(width) * np.array([1, 1, 0.2, 1])
    lo, hi = (c - w)[None], (c + w)[None]
    U = band_upper(band, lo, hi, force)[0]
    mu, sd = _samples_inside(band, lo[0], hi[0], force, 200, np.random.default_rng(0))
    assert np.all(np.abs(mu) + band.beta * sd <= U)


def test_force_interval_and_bad_input(band):
    lo, hi = np.array([[0, -0.1, 0.0, -0.1]]), np.array([[0.1, 0.1, 0.02, 0.1]])
    U = band_upper(band, lo, hi, -10.0, force_hi=10.0)
    rng = np.random.default_rng(3)
    for f in np.linspace(-10, 10, 9):
        mu, sd = _samples_inside(band, lo[0], hi[0], f, 100, rng)
        assert np.all(np.abs(mu) + band.beta * sd <= U[0])
    for bad in [(hi, lo, 10.0, None), (lo[:, :3], hi[:, :3], 10.0, None), (lo, hi, np.nan, None),
                (lo, hi, 10.0, -10.0)]:
        with pytest.raises(ConfigError):
            band_upper(band, *bad[:3], force_hi=bad[3])


def test_identical_feature_boxes_are_evaluated_once_and_agree(band):
    lo = np.array([[0.0, -0.1, 0.0, -0.1], [2.0, -0.1, 0.0, -0.1]])  # differ in x only (not a feature)
    U = band_upper(band, lo, lo + [0.1, 0.2, 0.02, 0.2], 10.0)
    np.testing.assert_array_equal(U[0], U[1])


def _one_point_band(c=0.5, noise=0.1, y=0.3, ls=0.7):
    zeros = np.zeros(4)
    return GPBand(feature_index=(2,), x_mean=np.zeros(1), x_scale=np.ones(1), x_train=np.zeros((1, 1)),
                  y_train=np.array([[0.0, y, 0.0, y]]), constant=np.full(4, c), length_scale=np.full((4, 1), ls),
                  noise_level=np.full(4, noise), y_mean=zeros, y_std=np.ones(4),
                  exact_zero=np.array([True, False, True, False]), beta=2.0, confidence=0.9, beta_mode="fixed")


def test_exact_one_point_case():
    # one training point at θ = 0: μ(θ) = c y e^{−θ²/(2ℓ²)} / (c + ν + j), σ² = c + ν − c² e^{−θ²/ℓ²}/(c + ν + j)
    c, nu, y, ls, j = 0.5, 0.1, 0.3, 0.7, 1e-10
    b = _one_point_band(c, nu, y, ls)
    for th in (0.0, 0.35):
        lo = np.array([[0.0, 0.0, th, 0.0]])
        U = band_upper(b, lo, lo, 10.0, rank=None)[0]
        e = np.exp(-0.5 * (th / ls) ** 2)
        mu = c * y * e / (c + nu + j)
        sd = np.sqrt(c + nu - c * c * e * e / (c + nu + j))
        assert U[1] == pytest.approx(mu + 2.0 * sd, rel=1e-9) and U[1] >= mu + 2.0 * sd
        assert U[0] == 0.0 and U[1] == U[3]
    # over θ in [−0.05, 0.05] the maximum of |μ| + 2σ is at the ends (σ grows faster than μ falls);
    # the σ bound's Lipschitz step costs ~6 % here (hand computation: 1.177 vs 1.111)
    U = band_upper(b, np.array([[0, 0, -0.05, 0]]), np.array([[0, 0, 0.05, 0]]), 0.0, rank=None)[0]
    e = np.exp(-0.5 * (0.05 / ls) ** 2)
    exact = c * y * e / (c + nu + j) + 2 * np.sqrt(c + nu - c * c * e * e / (c + nu + j))
    assert exact <= U[1] <= exact * 1.07


def _arb_posterior(flint, b, j):
    """The exact posterior of output j in Arb ball arithmetic: theta (float or arb) -> (μ, σ)."""
    arb = flint.arb
    mod = b._models[j]
    n = mod.xs.shape[0]
    xs = [arb(float(v)) for v in mod.xs[:, 0]]
    yn = [(arb(float(v)) - arb(mod.y_mean)) / arb(mod.y_std) for v in b.y_train[:, j]]
    c, nu = arb(mod.constant), arb(mod.noise) + arb(b.jitter)
    K = flint.arb_mat([[c * (-(xs[p] - xs[q]) ** 2 / 2).exp() + (nu if p == q else 0) for q in range(n)]
                       for p in range(n)])
    alpha = K.solve(flint.arb_mat([[v] for v in yn]))

    def mean_sd(theta):
        qv = (arb(theta) - arb(float(b.x_mean[0]))) / arb(float(b.x_scale[0])) / arb(float(mod.length_scale[0]))
        kv = flint.arb_mat([[c * (-(qv - xs[p]) ** 2 / 2).exp()] for p in range(n)])
        mu = (kv.transpose() * alpha)[0, 0] * arb(mod.y_std) + arb(mod.y_mean)
        var = c + arb(mod.noise) - (kv.transpose() * K.solve(kv))[0, 0]
        return mu, var.sqrt() * arb(mod.y_std)

    return mean_sd


def test_contains_arb_values_of_a_tiny_gp():
    flint = pytest.importorskip("flint")
    arb = flint.arb
    rng = np.random.default_rng(4)
    Z = np.column_stack([np.zeros((12, 2)), rng.uniform(-0.2, 0.2, 12), np.zeros((12, 2))])
    G = np.zeros((12, 4))
    G[:, 1] = np.sin(8 * Z[:, 2]) * 1e-3 + rng.normal(0, 1e-4, 12)
    G[:, 3] = Z[:, 2] ** 2 * 0.05
    b = fit_gp_band(Z, G, feature_index=(2,), beta=2.0, seed=0, n_restarts=0, max_points=12)
    flint.ctx.prec = 200
    for j in (1, 3):
        arb_mean_sd = _arb_posterior(flint, b, j)
        for _ in range(6):
            cen = float(rng.uniform(-0.2, 0.2))
            rad = float(rng.uniform(0, 0.02))
            lo, hi = np.array([[0, 0, cen - rad, 0]]), np.array([[0, 0, cen + rad, 0]])
            ml, mh = mean_enclosure(b, lo, hi, 0.0, rank=None)
            su = std_upper(b, lo, hi, 0.0, rank=None)
            for th in (cen - rad, cen, cen + rad, float(rng.uniform(cen - rad, cen + rad))):
                mu, sd = arb_mean_sd(th)
                assert arb(ml[0, j]) < mu < arb(mh[0, j])  # the Arb ball lies strictly inside
                assert sd < arb(su[0, j])
            # Arb's own enclosure of μ over the box (one ball) meets ours
            mu_ball, _ = arb_mean_sd(arb(cen, rad))
            assert float(mu_ball.mid()) + float(mu_ball.rad()) >= ml[0, j]
            assert float(mu_ball.mid()) - float(mu_ball.rad()) <= mh[0, j]


def test_band_upper_global_covers_its_box(band):
    lo, hi = np.array([-0.2, -0.5, -0.1, -0.5]), np.array([0.2, 0.5, 0.1, 0.5])
    g = band_upper_global(band, lo, hi, 10.0, splits=4)
    assert g.shape == (4,)
    rng = np.random.default_rng(5)
    mu, sd = _samples_inside(band, lo, hi, 10.0, 3000, rng)
    assert np.all((np.abs(mu) + band.beta * sd).max(axis=0) <= g)
    # finer splits never loosen much and stay sound
    assert np.all(band_upper_global(band, lo, hi, 10.0, splits=8) <= g * 1.01 + 1e-15)


def test_band_violations_flags_a_plant_with_ten_times_the_friction(band):
    Z, G = _data(400, seed=9)
    base = band_violations(band, Z, G).mean()  # held-out transitions of the fitted plant
    assert base < 0.2  # (120 points do not resolve the sgn(ẋ) jump everywhere; pointwise β)
    Z10, G10 = _data(400, seed=9, mu_c=0.1)
    flagged = band_violations(band, Z10, G10)
    assert flagged.mean() > 0.8 and flagged.mean() > 4 * base
    per = band_violations(band, Z10, G10, per_output=True)
    assert per.shape == (400, 4) and not per[:, [0, 2]].any() and np.array_equal(per.any(axis=1), flagged)
    with pytest.raises(ConfigError):
        band_violations(band, Z10, G10[:, :2])


def test_split_parts_cover_the_box_exactly():
    from shieldkit.safety.gp_enclosure import _split
    from shieldkit.safety.interval_core import Interval

    q = Interval(np.array([[0.0, -1.0, 0.3], [0.0, 0.0, 0.0]]), np.array([[0.1, 2.0, 0.3], [3.0, 0.5, 0.2]]))
    sub, owner = _split(q, np.array([1.0, 0.25, 1.0]), 0.5, 32)
    for b in range(2):
        s_lo, s_hi = sub.lo[owner == b], sub.hi[owner == b]
        assert np.all(s_lo >= q.lo[b]) and np.all(s_hi <= q.hi[b])
        for d in range(3):  # along each dimension the distinct edges chain from lo to hi
            edges = np.unique(np.concatenate([s_lo[:, d], s_hi[:, d]]))
            assert edges[0] == q.lo[b, d] and edges[-1] == q.hi[b, d]
            assert set(np.unique(s_lo[:, d])) | {q.hi[b, d]} == set(edges)
        assert len(s_lo) <= 32
    # box 0: 1 × 12 × 1 parts (half-width 1.5 / 0.25 = 6 length scales, 0.5 each); box 1: 3 × 2 × 1
    assert np.bincount(owner).tolist() == [12, 6]
    big = Interval(np.zeros((1, 3)), np.full((1, 3), 10.0))
    assert _split(big, np.ones(3), 0.5, 32)[0].shape[0] <= 32  # 20 × 20 × 20 wanted, capped


def test_one_thread_limits_blas_to_one_thread_with_one_controller_per_process():
    from threadpoolctl import threadpool_info

    import shieldkit.safety.gp_enclosure as enc

    with enc.one_thread():
        blas = [p for p in threadpool_info() if p["user_api"] == "blas"]
        assert blas and all(p["num_threads"] == 1 for p in blas)
    first = enc._POOLS
    assert first is not None
    with enc.one_thread():
        pass
    assert enc._POOLS is first
