"""Float derivative entries and their proven rounding bound (safety/float_partials.py)."""

from __future__ import annotations

import flint
import numpy as np

from shieldkit.safety.float_partials import _entries, entry_rounding_bound, point_entries
from shieldkit.safety.interval_core import _Lib
from shieldkit.safety.lipschitz import _eval_point_entries
from shieldkit.synthesis.plant import NOMINAL

TAU, G = NOMINAL.tau, NOMINAL.gravity
PLO = np.array([0.08, 0.45, 0.9, 0.95])
PHI = np.array([0.12, 0.55, 1.1, 1.05])


def _points(n, rng, theta=0.3, theta_dot=3.0):
    return np.column_stack([
        rng.uniform(-theta, theta, n), rng.uniform(-theta_dot, theta_dot, n), rng.choice([-10.0, 10.0], n),
        *(rng.uniform(PLO[k], PHI[k], n) for k in range(4))])


def test_entries_are_casadis_derivatives():
    V = _points(500, np.random.default_rng(0))
    ours, ref = point_entries(TAU, G, V), _eval_point_entries(TAU, G, V)
    assert ours.shape == (500, 14)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-14 * np.abs(ref).max())


def test_the_rounding_bound_contains_arbs_exact_entries():
    bound = entry_rounding_bound(0.3, 3.0, [-10.0, 10.0], PLO, PHI, TAU, G, blocks=8)
    assert np.all(bound > 0) and np.all(bound < 1e-13)
    V = _points(60, np.random.default_rng(1))
    fl = point_entries(TAU, G, V)
    old = flint.ctx.prec
    flint.ctx.prec = 200
    try:
        for row, x in zip(fl, V, strict=True):
            ex = _entries([flint.arb(float(v)) for v in x], TAU, G, _Lib)
            for k, e in enumerate(ex):
                err = abs(flint.arb(float(row[k])) - e)
                assert float(err.upper()) <= bound[k], (k, float(err.upper()), bound[k])
    finally:
        flint.ctx.prec = old


def test_the_bound_grows_with_the_region():
    small = entry_rounding_bound(0.1, 1.0, [10.0], PLO, PHI, TAU, G, blocks=4)
    large = entry_rounding_bound(0.3, 3.0, [-10.0, 10.0], PLO, PHI, TAU, G, blocks=4)
    assert np.all(large >= small)
