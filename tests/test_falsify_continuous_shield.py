"""The continuous shield's one-state path (plain Python floats) decides exactly as the batch reference.

``ShieldFilter.filter`` on one row runs :func:`shieldkit.safety.shield_continuous._decision` on
floats, ``filter_batch`` on arrays: the same function.  Checked row by row on random states that
reach every reason (kept, projected, no admissible force, outside, NaN, backup for a NaN proposal).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shieldkit.safety.artifact import read_artifact
from shieldkit.safety.projection import affine_terms, cartpole_affine
from shieldkit.safety.shield import ShieldFilter
from shieldkit.safety.shield_continuous import _OneRow
from shieldkit.verify.falsify_shield import sample_ellipsoid


@pytest.fixture(scope="module")
def cont_art(CONT):  # noqa: N803
    return read_artifact(CONT)


@pytest.fixture(scope="module")
def synth_art(tmp_path_factory):
    """A small synthetic continuous artifact with a decrease margin (test_shield's builder)."""
    from test_shield import synthetic_continuous

    return read_artifact(synthetic_continuous(tmp_path_factory.mktemp("cont_fast"), noise=(0.0, 0.0, 0.01, 0.01)))


def _states(art, n, rng):
    """Inside V(c_n), around its boundary, far outside, off the grid and a few NaN rows."""
    X = sample_ellipsoid(art.P, art.c_n, n, rng)
    X[: n // 3] *= rng.uniform(0.9, 1.6, (n // 3, 1))  # straddle the boundary
    X[n // 3 : n // 3 + 20] *= 50.0  # off the grid
    X[-5:, 1] = np.nan
    return X


@pytest.mark.parametrize(("which", "mode"), [("real", "invariance"), ("synthetic", "invariance"),
                                           ("synthetic", "decrease")])
def test_one_state_filter_equals_filter_batch_row_by_row(cont_art, synth_art, which, mode):
    cont_art = cont_art if which == "real" else synth_art
    rng = np.random.default_rng(3)
    X = _states(cont_art, 1500, rng)
    U = rng.uniform(-15, 15, (X.shape[0], 1))
    U[::11] = np.nan  # a malformed proposal: the backup decides
    one, ref = ShieldFilter(cont_art, mode=mode), ShieldFilter(cont_art, mode=mode)
    assert _OneRow.of(one) is not None  # the float path is the one under test
    exb, recb = ref.filter_batch(X, U)
    reasons = []
    for i in range(X.shape[0]):
        ex, rec = one.filter(X[i], U[i])
        reasons.append(rec.reason)
        assert rec.reason == recb["reason"][i], i
        assert ex[0] == pytest.approx(exb[i, 0], rel=1e-12, abs=1e-12), i
        assert rec.intervened == recb["intervened"][i] and rec.backup_used == recb["backup_used"][i]
        m = recb["margin"][i]
        assert (math.isnan(rec.margin) and math.isnan(m)) or rec.margin == pytest.approx(m, rel=1e-9, abs=1e-12)
    # the sample reaches the decision's branches (else the comparison would prove little)
    assert {"admissible", "alternative", "outside_certificate", "nan_observation", "backup"} <= set(reasons)


def test_one_row_of_filter_batch_takes_the_float_path_and_matches(cont_art):
    sh = ShieldFilter(cont_art)
    x = 0.2 * sample_ellipsoid(cont_art.P, cont_art.c_n, 1, np.random.default_rng(0))
    ex1, rec1 = sh.filter_batch(x, [[25.0]])
    ex2, rec2 = sh.filter_batch(np.vstack([x, x]), [[25.0], [25.0]])
    assert rec1["reason"][0] == rec2["reason"][0] == "alternative"  # 25 N is beyond the action bound
    assert ex1[0, 0] == pytest.approx(ex2[0, 0], rel=1e-12) and abs(ex1[0, 0]) <= 10.0
    assert rec1["margin"].shape == (1,) and rec1["margin"][0] >= 0


def test_affine_terms_on_floats_equal_the_array_form():
    prm = {"gravity": 9.8, "masscart": 1.0, "masspole": 0.1, "length": 0.5, "tau": 0.02}
    X = np.random.default_rng(1).uniform(-0.3, 0.3, (50, 4))
    A, B = cartpole_affine(X, prm)
    for i, x in enumerate(X):
        a, b = affine_terms(*x.tolist(), prm, math)
        np.testing.assert_allclose(a, A[i], rtol=1e-14, atol=1e-16)
        np.testing.assert_allclose(b, B[i], rtol=1e-12, atol=1e-16)
    assert B[:, 0].tolist() == [0.0] * 50 and B[:, 2].tolist() == [0.0] * 50


def test_a_certified_cell_without_radius_runs_the_backup_inside_the_certificate(cont_art):
    """cell_radius = inf (no proposal provably admissible) inside V(c_n): the certified backup clip(K x̂),
    reason ``backup`` — a decision the invariance certificate covers, never ``outside_certificate``.
    The shipped continuous artifact has such cells (7 398 of 65 536 finite radii); before this
    fix the falsifier counted every decision in them as outside the certificate."""
    rng = np.random.default_rng(11)
    X = sample_ellipsoid(cont_art.P, cont_art.c_n, 20000, rng)
    r = cont_art.arrays["cell_radius"][cont_art.cell_index(X)]  # grid coordinates T x
    X = X[np.isinf(r)][:200]
    assert X.shape[0] >= 50  # the case exists in the real artifact
    U = rng.uniform(-10, 10, (X.shape[0], 1))
    sh = ShieldFilter(cont_art)
    exb, recb = sh.filter_batch(X, U)
    assert set(recb["reason"]) == {"backup"}
    np.testing.assert_array_equal(exb[:, 0], np.clip(X @ cont_art.K[0], -10.0, 10.0))
    for i in range(0, X.shape[0], 10):  # the one-state float path agrees
        ex, rec = sh.filter(X[i], U[i])
        assert rec.reason == "backup" and ex[0] == pytest.approx(exb[i, 0], rel=1e-12, abs=1e-12)


def test_falsify_the_continuous_shield_from_its_set_has_no_outside_decisions(cont_art):
    from shieldkit.verify.falsify_shield import falsify_shield

    res = falsify_shield(cont_art, n_starts=2000, horizon=200, seed=0, agent="random")
    assert res.n_terminated == 0 and res.n_decision_exits == 0
    assert res.n_outside_decisions == 0 and res.sound
