"""The derived GP feature sgn(x_dot) (safety/gp_features.py): the feature map, the sign replicas of a
state box, the band's enclosure over boxes that straddle x_dot = 0 (dense samples with x_dot = 0
exactly, hypothesis boxes, Arb values), the x_dot = 0 probes of the data collection, and held-out
coverage on the friction plant."""

import numpy as np
import pytest

from shieldkit.safety.gp import GPBand, fit_gp_band
from shieldkit.safety.gp_enclosure import band_upper, mean_enclosure, std_upper
from shieldkit.safety.gp_features import (
    SIGN_X_DOT,
    check_feature_index,
    feature_boxes,
    feature_matrix,
)
from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import ArtifactError, ConfigError

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FI = (2, 3, 4, SIGN_X_DOT)
SPAN = np.array([0.5, 1.0, 0.2, 1.5])


def _data(n, seed=0, mu_c=0.01, zero_frac=0.15):
    """Friction-plant residuals at random states; a fraction with x_dot = 0 exactly."""
    from shieldkit.safety.friction import friction_step

    rng = np.random.default_rng(seed)
    X = rng.uniform(-SPAN, SPAN, (n, 4))
    X[: int(zero_frac * n), 1] = 0.0
    u = rng.choice([-10.0, 10.0], n)
    mp = rng.uniform(0.08, 0.12, n)
    G = friction_step(X, u, mu_c, 5e-4, masspole=mp) - plant.step(X, u, masspole=mp)
    return np.column_stack([X, u]), G


@pytest.fixture(scope="module")
def band():
    Z, G = _data(160)
    return fit_gp_band(Z, G, feature_index=FI, confidence=0.95, seed=0, n_restarts=0)


@pytest.fixture(scope="module")
def band_no_zero():
    """Fitted without x_dot = 0 data: at sgn = 0 the posterior is far from both sides (prior-like)."""
    Z, G = _data(160, zero_frac=0.0)
    return fit_gp_band(Z, G, feature_index=FI, confidence=0.95, seed=0, n_restarts=0)


def test_feature_matrix_and_index_checks():
    Z = np.array([[0, -0.3, 0.1, 0.2, 10], [0, 0.0, 0.1, 0.2, -10], [0, 2e-300, 0, 0, 10]], float)
    np.testing.assert_array_equal(feature_matrix(Z, (SIGN_X_DOT, 2)), [[-1, 0.1], [0, 0.1], [1, 0]])
    assert check_feature_index([2, 3, 4, 5]) == (2, 3, 4, 5)
    for bad in ([2, 2], [], [6], [-1]):
        with pytest.raises(ConfigError, match="gp.feature_index"):
            check_feature_index(bad)
    with pytest.raises(ConfigError, match="gp.feature_index"):
        check_feature_index([5], input_dim=3)  # sgn(x_dot) needs the cart-pole's [x, u]


@pytest.mark.parametrize(("xd_lo", "xd_hi", "signs"), [
    (0.1, 0.2, [1]), (-0.2, -0.1, [-1]), (0.0, 0.0, [0]), (0.0, 0.3, [0, 1]), (-0.3, 0.0, [-1, 0]),
    (-0.3, 0.3, [-1, 0, 1]), (-1e-300, 1e-300, [-1, 0, 1]), (5e-324, 1.0, [1]),
])
def test_sign_replicas_are_exactly_the_attained_signs(xd_lo, xd_hi, signs):
    lo = np.array([[0.0, xd_lo, 0.01, 0.0]])
    hi = np.array([[0.1, xd_hi, 0.02, 0.1]])
    q, owner = feature_boxes(FI, lo, hi, np.array([10.0]), np.array([10.0]))
    assert owner.tolist() == [0] * len(signs)
    assert sorted(q.lo[:, 3].tolist()) == signs and np.array_equal(q.lo[:, 3], q.hi[:, 3])
    np.testing.assert_array_equal(q.lo[:, :2], np.repeat([[0.01, 0.0]], len(signs), 0))


def _samples(band, lo, hi, f, n, rng, zero=True):
    S = np.vstack([rng.uniform(lo, hi, (n, 4)), lo, hi])
    if zero and lo[1] <= 0 <= hi[1]:  # states with x_dot = 0 exactly (sgn = 0)
        Z0 = rng.uniform(lo, hi, (n // 4, 4))
        Z0[:, 1] = 0.0
        S = np.vstack([S, Z0])
    mu, sd = band.predict(np.column_stack([S, np.full(len(S), f)]))
    return mu, sd


@pytest.mark.parametrize("which", ["band", "band_no_zero"])
def test_dense_samples_of_straddling_boxes_lie_inside(which, request):
    b = request.getfixturevalue(which)
    rng = np.random.default_rng(1)
    c = rng.uniform(-SPAN, SPAN, (30, 4))
    c[:20, 1] = rng.uniform(-0.05, 0.05, 20)  # most boxes straddle x_dot = 0
    w = rng.uniform(0, 1, (30, 4)) * np.array([0.5, 0.2, 0.06, 0.4])
    w[:3] = 0.0
    w[:2, 1] = 0.0
    c[:2, 1] = 0.0  # point boxes at x_dot = 0
    lo, hi = c - w / 2, c + w / 2
    f = rng.choice([-10.0, 10.0], 30)
    U = band_upper(b, lo, hi, f)
    ml, mh = mean_enclosure(b, lo, hi, f)
    su = std_upper(b, lo, hi, f)
    for i in range(30):
        mu, sd = _samples(b, lo[i], hi[i], f[i], 300, rng)
        assert np.all(ml[i] <= mu) and np.all(mu <= mh[i]) and np.all(sd <= su[i])
        assert np.all(np.abs(mu) + b.beta * sd <= U[i])


def test_the_zero_replica_matters_without_zero_data(band_no_zero):
    """A box straddling x_dot = 0 must include the band at sgn = 0: without x_dot = 0 data the value
    there exceeds both sides, so a bound from the +-1 replicas alone would be violated."""
    b = band_no_zero
    lo, hi = np.array([[0.0, -0.1, 0.02, 0.1]]), np.array([[0.0, 0.1, 0.02, 0.1]])
    U = band_upper(b, lo, hi, 10.0)[0]
    pos = band_upper(b, np.array([[0.0, 1e-9, 0.02, 0.1]]), hi, 10.0)[0]  # sgn = +1 only
    neg = band_upper(b, lo, np.array([[0.0, -1e-9, 0.02, 0.1]]), 10.0)[0]  # sgn = -1 only
    sides = np.maximum(pos, neg)
    mu0, sd0 = b.predict(np.array([[0.0, 0.0, 0.02, 0.1, 10.0]]))
    val0 = np.abs(mu0[0]) + b.beta * sd0[0]
    assert np.all(val0[[1, 3]] > sides[[1, 3]])  # the value at sgn = 0 is outside the sides' bound
    assert np.all(val0 <= U)


def test_zero_data_tightens_the_band_at_zero(band, band_no_zero):
    z0 = np.array([[0.0, 0.0, 0.02, 0.1, 10.0]])
    assert np.all(band.predict(z0)[1][0, [1, 3]] < 0.2 * band_no_zero.predict(z0)[1][0, [1, 3]])


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4), st.lists(st.floats(0, 0.3), min_size=4, max_size=4),
       st.sampled_from([-10.0, 10.0]), st.sampled_from([0.0, 0.02, 1.0]))
def test_hypothesis_boxes_with_the_sign_feature(band, center, width, force, xdot_scale):
    c = np.array(center) * SPAN
    c[1] *= xdot_scale  # 0: boxes centred on x_dot = 0; 0.02: near it; 1: anywhere
    w = np.array(width) * np.array([1, 1, 0.2, 1])
    lo, hi = (c - w)[None], (c + w)[None]
    U = band_upper(band, lo, hi, force)[0]
    mu, sd = _samples(band, lo[0], hi[0], force, 200, np.random.default_rng(0))
    assert np.all(np.abs(mu) + band.beta * sd <= U)


def test_storage_round_trip_and_validation(band):
    b2 = GPBand.from_arrays(band.to_arrays())
    assert b2.feature_index == FI
    Z, _ = _data(50, seed=3)
    np.testing.assert_array_equal(b2.predict(Z)[0], band.predict(Z)[0])
    assert band.hyperparameters()["features"] == ["theta", "theta_dot", "u", "sgn_x_dot"]
    arrs = band.to_arrays()
    arrs["gp_input_dim"] = np.array(4.0)  # a 4-column Z has no x_dot to take the sign of... (index 5)
    with pytest.raises(ArtifactError, match="feature_index"):
        GPBand.from_arrays(arrs)


def _arb_posterior(flint, b, j):
    """Exact posterior of output j in Arb for a k-feature band: raw feature vector -> (μ, σ)."""
    arb = flint.arb
    mod = b._models[j]
    n, k = mod.xs.shape
    xs = [[arb(float(v)) for v in row] for row in mod.xs]
    yn = [(arb(float(v)) - arb(mod.y_mean)) / arb(mod.y_std) for v in b.y_train[:, j]]
    c, nu = arb(mod.constant), arb(mod.noise) + arb(b.jitter)

    def kern(a, bb):
        return c * (-sum((a[d] - bb[d]) ** 2 for d in range(k)) / 2).exp()

    K = flint.arb_mat([[kern(xs[p], xs[q]) + (nu if p == q else 0) for q in range(n)] for p in range(n)])
    alpha = K.solve(flint.arb_mat([[v] for v in yn]))

    def mean_sd(feat):
        qv = [(arb(float(feat[d])) - arb(float(b.x_mean[d]))) / arb(float(b.x_scale[d]))
              / arb(float(mod.length_scale[d])) for d in range(k)]
        kv = flint.arb_mat([[kern(qv, xs[p])] for p in range(n)])
        mu = (kv.transpose() * alpha)[0, 0] * arb(mod.y_std) + arb(mod.y_mean)
        var = c + arb(mod.noise) - (kv.transpose() * K.solve(kv))[0, 0]
        return mu, var.sqrt() * arb(mod.y_std)

    return mean_sd


def test_contains_arb_values_with_the_sign_feature():
    flint = pytest.importorskip("flint")
    arb = flint.arb
    rng = np.random.default_rng(4)
    Z, G = _data(14, seed=5, zero_frac=0.3)
    Z[:, [0, 3]] = 0.0  # features theta, sgn(x_dot): a small exact case
    b = fit_gp_band(Z, G, feature_index=(2, SIGN_X_DOT), beta=2.0, seed=0, n_restarts=0, max_points=14)
    flint.ctx.prec = 200
    for j in (1, 3):
        arb_mean_sd = _arb_posterior(flint, b, j)
        for _ in range(4):
            cen, rad = float(rng.uniform(-0.2, 0.2)), float(rng.uniform(0, 0.02))
            xd = float(rng.uniform(-0.05, 0.05))
            lo, hi = np.array([[0, xd - 0.06, cen - rad, 0]]), np.array([[0, xd + 0.06, cen + rad, 0]])
            ml, mh = mean_enclosure(b, lo, hi, 10.0, rank=None)
            su = std_upper(b, lo, hi, 10.0, rank=None)
            for th in (cen - rad, cen, cen + rad):
                for s in (-1.0, 0.0, 1.0):  # the box straddles x_dot = 0: every sign is attained
                    mu, sd = arb_mean_sd((th, s))
                    assert arb(ml[0, j]) < mu < arb(mh[0, j])
                    assert sd < arb(su[0, j])


def test_zero_velocity_probes_in_the_collection():
    from shieldkit.safety.data import collect_model_errors, collect_transitions, linear_backup
    from shieldkit.synthesis.plan_lyapunov import PLAN_P

    P = np.array(PLAN_P)
    K = np.array([[1.0, 2.0, 30.0, 5.0]])
    var = {"friction_cart": 0.01, "friction_pole": 5e-4, "masspole": [0.08, 0.12], "noise": [0, 0, 0.01, 0.01],
           "noise_seed": 0}
    Z, Xn, G, info = collect_model_errors(var, K, 200, (P, 0.3), seed=1, zero_velocity_probes=0.25)
    probes = slice(150, 200)
    assert np.all(Z[probes, 1] == 0.0) and np.count_nonzero(Z[:150, 1] == 0.0) == 0
    assert np.all(np.einsum("ij,jk,ik->i", Z[probes, :4], P, Z[probes, :4]) <= 0.3)  # safe starts
    ep = info["episode"]
    assert len(np.unique(ep[probes])) == 50 and ep[150] > ep[149]  # one episode per probe
    assert len(np.unique(info["params"]["masspole"][probes])) > 40  # the mass is drawn per probe
    # at x_dot = 0 the Coulomb term vanishes: the residual is the pole friction's alone (tiny)
    assert np.abs(G[probes, 1]).max() < 0.2 * np.abs(G[:150, 1]).max()
    with pytest.raises(ConfigError, match="zero_velocity_probes"):
        collect_transitions(lambda: None, linear_backup(K), 10, zero_velocity_probes=0.5)
    with pytest.raises(ConfigError, match="zero_velocity_probes"):
        collect_model_errors(var, K, 10, (P, 0.3), zero_velocity_probes=1.0)


def test_held_out_coverage_of_the_uniform_band_on_the_friction_plant():
    """rkhs β (the config default) on (θ, θ̇, u, sgn ẋ): held-out coverage reaches the stated confidence,
    also on the x_dot = 0 rows; the pointwise (bonferroni) β does not (the mass spread is not Gaussian)."""
    Z, G = _data(600, seed=11)
    Zh, Gh = _data(3000, seed=12)
    from shieldkit.safety.gp_band import band_violations

    b = fit_gp_band(Z, G, feature_index=FI, confidence=0.99, seed=0, n_restarts=0, max_points=300,
                    beta_mode="rkhs", rkhs_norm=10.0)
    viol = band_violations(b, Zh, Gh)
    assert 1 - viol.mean() >= 0.99 and not viol[Zh[:, 1] == 0].any()
    assert b.beta_mode == "rkhs" and b.beta > 10.0
