"""The tabulated band enclosure (safety/gp_table.py): sound on dense samples (boxes on edges, across
x_dot = 0, point boxes), the sparse-table range maximum equals the brute-force maximum, boxes it does
not cover take the direct path bit for bit, and it is within a few % of the direct enclosure."""

import numpy as np
import pytest

from shieldkit.safety.gp import fit_gp_band
from shieldkit.safety.gp_enclosure import band_interval, band_upper
from shieldkit.safety.gp_features import SIGN_X_DOT
from shieldkit.safety.gp_table import BandTable, _auto_table, build_table
from shieldkit.synthesis import plant

SPAN = np.array([0.5, 1.0, 0.2, 1.5])


@pytest.fixture(scope="module")
def band():
    from shieldkit.safety.friction import friction_step

    rng = np.random.default_rng(0)
    X = rng.uniform(-SPAN, SPAN, (200, 4))
    X[:30, 1] = 0.0
    u = rng.choice([-10.0, 10.0], 200)
    mp = rng.uniform(0.08, 0.12, 200)
    G = friction_step(X, u, 0.01, 5e-4, masspole=mp) - plant.step(X, u, masspole=mp)
    return fit_gp_band(np.column_stack([X, u]), G, feature_index=(2, 3, 4, SIGN_X_DOT), confidence=0.95,
                       seed=0, n_restarts=0, beta_mode="rkhs", rkhs_norm=10.0)


def test_the_table_is_built_once_over_the_training_range(band):
    t = _auto_table(band)
    assert t is _auto_table(band) and t.forces.tolist() == [-10.0, 10.0] and not t.force_free
    assert t.e_theta[0] < -0.2 and t.e_theta[-1] > 0.2 and t.e_theta_dot[-1] > 1.5


def test_dense_samples_lie_inside_the_tabulated_bound(band):
    rng = np.random.default_rng(2)
    t = _auto_table(band)
    n = 60
    c = rng.uniform(-SPAN, SPAN, (n, 4))
    c[:25, 1] = rng.uniform(-0.03, 0.03, 25)  # across x_dot = 0
    w = rng.uniform(0, 1, (n, 4)) * np.array([0.3, 0.1, 0.04, 0.3])
    w[:6] = 0.0
    c[:3, 2], c[:3, 3] = t.e_theta[[10, 20, 30]], t.e_theta_dot[[5, 6, 7]]  # point boxes on table edges
    c[3:6, 1] = 0.0
    lo, hi = c - w / 2, c + w / 2
    lo[6:9, 2], hi[6:9, 2] = t.e_theta[[3, 4, 5]], t.e_theta[[5, 7, 9]]  # boxes spanning whole cells
    f = rng.choice([-10.0, 10.0], n)
    for i in range(n):
        U = band_upper(band, lo[i:i + 1], hi[i:i + 1], float(f[i]))[0]
        S = np.vstack([rng.uniform(lo[i], hi[i], (300, 4)), lo[i], hi[i]])
        S[:40, 1] = np.where(lo[i, 1] <= 0 <= hi[i, 1], 0.0, S[:40, 1])
        mu, sd = band.predict(np.column_stack([S, np.full(len(S), f[i])]))
        assert np.all(np.abs(mu) + band.beta * sd <= U)


def test_tabulated_vs_direct_on_certificate_size_boxes(band):
    rng = np.random.default_rng(3)
    c = rng.uniform(-SPAN, SPAN, (3000, 4))
    hw = rng.uniform(0, 1, (3000, 4)) * np.array([0.05, 0.05, 0.01, 0.1])
    Ut = band_upper(band, c - hw, c + hw, 10.0)
    Ud = band_upper(band, c - hw, c + hw, 10.0, table=False)
    r = Ut[:, [1, 3]] / Ud[:, [1, 3]]
    assert np.median(r) < 1.01 and r.max() < 1.25  # the price of one cell's variation
    assert np.all(Ut[:, [0, 2]] == 0)


def test_uncovered_boxes_and_other_forces_take_the_direct_path(band):
    lo = np.array([[0.0, 0.1, 0.5, 0.0], [0.0, 0.1, 0.0, 0.0], [0.0, -0.1, -0.01, -2.0]])
    hi = np.array([[0.0, 0.2, 0.6, 0.1], [0.0, 0.2, 0.01, 0.1], [0.0, 0.1, 0.01, 2.0]])
    # row 0: θ outside the region; row 2: wider than max_cells in θ̇
    # the direct path on exactly the uncovered rows (a BLAS product's last bit may depend on how
    # many rows share the call, so the reference is computed on the same rows)
    direct = band_upper(band, lo[[0, 2]], hi[[0, 2]], 10.0, table=False)
    tab = band_upper(band, lo, hi, 10.0)
    np.testing.assert_array_equal(tab[[0, 2]], direct)
    np.testing.assert_array_equal(band_upper(band, lo, hi, 3.0), band_upper(band, lo, hi, 3.0, table=False))
    np.testing.assert_array_equal(band_upper(band, lo, hi, 10.0, force_hi=10.0),
                                  band_upper(band, lo, hi, 10.0, force_hi=10.0, table=False))
    np.testing.assert_array_equal(band_upper(band, lo, hi, 10.0, rank=8), band_upper(band, lo, hi, 10.0, rank=8,
                                                                                     table=False))


def test_sparse_range_max_equals_brute_force():
    rng = np.random.default_rng(4)
    T = rng.uniform(0, 1, (1, 3, 20, 16, 2))
    et, ed = np.linspace(-1, 1, 21), np.linspace(-2, 2, 17)
    tab = BandTable([5.0], et, ed, T, max_cells=9)
    for _ in range(300):
        i0, j0 = rng.integers(0, 20), rng.integers(0, 16)
        i1, j1 = rng.integers(i0 + 1, min(i0 + 9, 20) + 1), rng.integers(j0 + 1, min(j0 + 9, 16) + 1)
        s_lo, s_hi = sorted(rng.choice([-1.0, 0.0, 1.0], 2))
        lo = np.array([[0.0, s_lo, et[i0], ed[j0]]])
        hi = np.array([[0.0, s_hi, et[i1], ed[j1]]])
        got, ok = tab.lookup(lo, hi, 5.0)
        signs = [k for k, v in enumerate((-1.0, 0.0, 1.0)) if s_lo <= v <= s_hi]
        want = T[0][signs][:, i0:i1, j0:j1].max(axis=(0, 1, 2))
        assert ok[0]
        np.testing.assert_array_equal(got[0], want)
    assert not tab.lookup(lo, hi, 4.0)[1].any()  # an untabulated force


def test_build_table_entries_are_the_direct_bounds(band):
    from shieldkit.safety.gp_enclosure import mean_enclosure, std_upper

    t = build_table(band, (-0.1, 0.1), (-1.0, 1.0), [10.0], n_theta=4, n_theta_dot=4)
    lo = np.array([[0.0, 0.0, t.e_theta[1], t.e_theta_dot[2]]])
    hi = np.array([[0.0, 0.0, t.e_theta[2], t.e_theta_dot[3]]])
    ml, mh = mean_enclosure(band, lo, hi, 10.0)
    # equal up to the GEMM's batch-dependent rounding (both are rigorous bounds)
    np.testing.assert_allclose(t.T[0, 1, 1, 2], np.concatenate([-ml[0], mh[0], std_upper(band, lo, hi, 10.0)[0]]),
                               rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("table", [True, False])
def test_band_interval_contains_the_band_at_dense_samples(band, table):
    rng = np.random.default_rng(6)
    c = rng.uniform(-SPAN, SPAN, (40, 4))
    c[:15, 1] = rng.uniform(-0.02, 0.02, 15)
    w = rng.uniform(0, 1, (40, 4)) * np.array([0.3, 0.1, 0.03, 0.2])
    lo, hi = c - w / 2, c + w / 2
    g_lo, g_hi = band_interval(band, lo, hi, 10.0, table=table)
    U = band_upper(band, lo, hi, 10.0, table=table)
    assert np.all(np.maximum(-g_lo, g_hi) <= U * (1 + 1e-12)) and np.all(g_lo[:, [0, 2]] == 0)
    for i in range(40):
        S = np.vstack([rng.uniform(lo[i], hi[i], (200, 4)), lo[i], hi[i]])
        S[:30, 1] = np.where(lo[i, 1] <= 0 <= hi[i, 1], 0.0, S[:30, 1])
        mu, sd = band.predict(np.column_stack([S, np.full(len(S), 10.0)]))
        assert np.all(g_lo[i] <= mu - band.beta * sd) and np.all(mu + band.beta * sd <= g_hi[i])
    # boxes of one sign: the interval's half width is far below |mu| + beta sigma (the drift is known)
    one = (lo[:, 1] > 0) | (hi[:, 1] < 0)
    half = (g_hi - g_lo)[one][:, [1, 3]] / 2
    assert np.median(half / U[one][:, [1, 3]]) < 0.5


def test_a_pickled_table_rebuilds_its_sparse_levels(band):
    import pickle

    t = _auto_table(band)
    blob = pickle.dumps(t)
    assert len(blob) < 1.2 * t.T.nbytes  # the sparse levels do not travel
    t2 = pickle.loads(blob)
    lo = np.array([[0.0, -0.05, -0.05, -0.4], [0.0, 0.1, 0.0, 0.0]])
    hi = np.array([[0.0, 0.05, 0.06, 0.5], [0.0, 0.2, 0.01, 0.1]])
    for a, b in zip(t.lookup(lo, hi, 10.0), t2.lookup(lo, hi, 10.0), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def band_mixed_forces():
    """Trained on ±10 N and continuous forces (the shipped band also serves the continuous variant)."""
    from shieldkit.safety.friction import friction_step

    rng = np.random.default_rng(7)
    X = rng.uniform(-SPAN, SPAN, (200, 4))
    u = np.where(rng.uniform(size=200) < 0.5, rng.choice([-10.0, 10.0], 200), rng.uniform(-10, 10, 200))
    G = friction_step(X, u, 0.01, 5e-4) - plant.step(X, u)
    return fit_gp_band(np.column_stack([X, u]), G, feature_index=(2, 3, 4, SIGN_X_DOT), confidence=0.95,
                       seed=0, n_restarts=0, beta_mode="rkhs", rkhs_norm=10.0)


def test_many_training_forces_get_one_table_per_queried_force(band_mixed_forces):
    from shieldkit.safety.gp_table import MAX_FORCE_TABLES

    b = band_mixed_forces
    t = _auto_table(b, 10.0)
    assert t is _auto_table(b, 10.0) and t.forces.tolist() == [10.0] and t is not _auto_table(b, -10.0)
    rng = np.random.default_rng(8)
    c = rng.uniform(-SPAN, SPAN, (30, 4))
    w = rng.uniform(0, 1, (30, 4)) * np.array([0.2, 0.1, 0.03, 0.2])
    lo, hi = c - w / 2, c + w / 2
    got, ok = t.lookup(lo, hi, 10.0)
    assert ok.mean() > 0.9  # the table serves these boxes (before: every box took the direct path)
    U = band_upper(b, lo, hi, 10.0)
    for i in range(30):
        S = np.vstack([rng.uniform(lo[i], hi[i], (200, 4)), lo[i], hi[i]])
        mu, sd = b.predict(np.column_stack([S, np.full(len(S), 10.0)]))
        assert np.all(np.abs(mu) + b.beta * sd <= U[i])
    assert _auto_table(b, float("nan")) is None  # builds nothing (a NaN key would never be found again)
    # the cap: past MAX_FORCE_TABLES forces a new force takes the direct path, bit for bit
    for f in np.linspace(-9.0, 9.0, MAX_FORCE_TABLES):
        _auto_table(b, float(f))
    assert _auto_table(b, 9.5) is None
    np.testing.assert_array_equal(band_upper(b, lo, hi, 9.5), band_upper(b, lo, hi, 9.5, table=False))
