"""The real ShieldFilter on a cells artifact (safety/cells_shield.py): membership and choices
from the measured state, plans run to their end, single and batched decisions agree."""

from __future__ import annotations

import numpy as np
from test_cells_artifact import _base

from shieldkit.safety.artifact import read_artifact, write_artifact
from shieldkit.safety.cells_fibered import FiberSet, fiber_arrays
from shieldkit.safety.shield import ShieldFilter

LO = np.array([-2.4, -2, -0.2095, -2])


def _shield(tmp_path, plans=None, ranges=((-1.5, 0.2), (-2.4, 1.5), (-0.5, 0.5))):
    """``ranges``: the admitted x̂₀ range of each choice, the same in every z cell."""
    fs, arrays, fields = _base()
    if plans is not None:
        Z = fs.a.size
        lo = np.array([r[0] for r in ranges])[None].repeat(Z, 0)
        hi = np.array([r[1] for r in ranges])[None].repeat(Z, 0)
        arrays.update(fiber_arrays(FiberSet(fs.zgrid, fs.a, fs.b, lo, hi, fs.radius, fs.x_eps), plans))
    art = read_artifact(write_artifact(tmp_path / "a", arrays, created=None, **fields))
    return ShieldFilter.from_artifact(art), art


def test_decisions_follow_the_cell_set(tmp_path):
    sh, art = _shield(tmp_path)
    rng = np.random.default_rng(0)
    X = rng.uniform(LO, -LO, (4000, 4))
    prop = rng.integers(0, 2, 4000)
    ex, rec = sh.filter_batch(X, prop)
    adm = art.admissible_mask(X)
    inside = adm.any(axis=1)
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(rec["reason"][~inside], "outside_certificate")
    keep = adm[np.arange(4000), prop]
    np.testing.assert_array_equal(rec["reason"][keep], "admissible")
    np.testing.assert_array_equal(ex[keep], prop[keep])
    alt = inside & ~keep
    assert alt.any() and np.all(rec["reason"][alt] == "alternative") and np.all(adm[alt, ex[alt]])
    for i in range(0, 4000, 97):  # the single-state path equals the batch
        sh.reset()
        e1, r1 = sh.filter(X[i], int(prop[i]))
        assert e1 == ex[i] and r1.reason == rec["reason"][i]
    e, r = sh.filter(np.array([np.nan, 0, 0, 0]), 1)
    assert r.reason == "nan_observation"


def test_plans_run_to_their_end(tmp_path):
    plans = np.array([[0, -1], [1, -1], [0, 1]], np.int8)
    sh, art = _shield(tmp_path, plans)
    x = np.array([1.0, 0.0, 0.0, 0.0])  # admits only action 1 (hi of choice 0 is 0.2) and not plan 2
    e, r = sh.filter(x, 0)
    assert (e, r.reason) == (1, "alternative") and not sh.plan_running
    x = np.array([0.0, 0.0, 0.0, 0.0])  # all three admitted: the one-step choice is kept
    assert sh.filter(x, 0)[1].reason == "admissible" and not sh.plan_running
    # where only the plan (0, 1) starts with the proposal 0, it is kept and its rest follows
    sh2, _ = _shield(tmp_path / "b", np.array([[1, -1], [0, 1]], np.int8), ((-2.4, 1.5), (-1.5, 1.5)))
    e, r = sh2.filter(np.array([0.0, 0.0, 0.0, 0.0]), 0)
    assert (e, r.reason) == (0, "admissible") and sh2.plan_running
    e, r = sh2.filter(np.array([np.nan] * 4), 0)
    assert (e, r.reason) == (1, "backup_plan")
    ex, rec = sh2.filter_batch(np.zeros((3, 4)), [0, 0, 1])
    assert rec["reason"].tolist() == ["admissible"] * 3
    ex, rec = sh2.filter_batch(np.zeros((3, 4)), [0, 0, 0])
    assert ex.tolist() == [1, 1, 0] and rec["reason"].tolist() == ["backup_plan", "backup_plan", "admissible"]
