"""Floating point in the plan certificate's final comparisons (safety/plan_bounds.py, issue 8 §2):
half of SLACK is a proven float margin, checked per node by ``fp_covered``.

* The guard refuses a node whose compared quantity cancels huge terms: there the float error
  may exceed the slack, and without the guard the node would pass.
* The stated bound γ_N · FP_TERMS · (aᵀ|P|a + bᵀ|P|b + cap) covers the float error of the
  increment bound, computed again in exact rational arithmetic.
"""

from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest

from shieldkit.safety.grid import Grid
from shieldkit.safety.plan_bounds import (
    FP_CHAIN,
    FP_GAMMA,
    FP_TERMS,
    SLACK,
    U64,
    _box_ok,
    _node_checks,
    _PlanCtx,
    fp_covered,
)
from shieldkit.safety.plans import PLAN_P
from shieldkit.synthesis.plant import NOMINAL

P = np.array(PLAN_P)
FP_FLOOR_ = 1e-12  # the floor of plan_bounds (imported below to check they agree)


def _ctx(G, c=0.28, eps=0.0):
    grid = Grid(lo=-np.ones(4), hi=np.ones(4), shape=(4, 4, 4, 4))
    return _PlanCtx(P=P, absP=np.abs(P), c=c, grid=grid, Tinv=np.eye(4), G=G, forces=np.array([-10.0, 10.0]),
                    params=NOMINAL, S=np.array([[0.1, 0.5, 1.0, 1.0]]), pidx=np.zeros(0, int), rp=np.zeros(0),
                    H1=np.zeros((2, 2)), H3=np.zeros((2, 2)), bound=np.full(4, np.inf),
                    valid=np.array([np.inf, np.inf, 1.0, 10.0]), sb=np.full(4, np.inf), horizon=7, decrease_eps=eps)


def test_the_stated_constants():
    assert FP_GAMMA == pytest.approx(FP_CHAIN * U64 / (1 - FP_CHAIN * U64), rel=1e-15)
    # the guard is the stated inequality, not a tolerance
    lim = 0.5 * SLACK / (FP_TERMS * FP_GAMMA)
    assert fp_covered(lim * 0.999, 1.0) and not fp_covered(lim * 1.001, 1.0)
    assert fp_covered(1e300, np.inf)  # no limit: nothing to cover


def test_a_return_that_cancels_huge_terms_is_refused():
    """Start center and end center at V = 1e9 · c, equal: the increment form reads
    V(z) − V(x_c) = 0 and cap = ½ c, so the float bound says "returns", but V(z) and V(x_c) carry
    float errors of ~1e9 c · 1e-16 ≫ SLACK · c.  The guard refuses; without it the node passes."""
    G = np.diag([1e-6, 1e-6, 1e-6, 1e-6])
    ctx = _ctx(G)
    v = np.array([1.0, -1.0, 0.5, -2.0])
    xc = v * np.sqrt(1e9 * ctx.c / (v @ P @ v))
    z = (xc * (1 + 2**-52))[None, None]  # one ulp away: the cancellation is real
    MG = G[None, None].copy()
    e = np.zeros((1, 1, 4))
    verdict = _node_checks(ctx, xc[None], z, MG, e, np.array([0.5 * ctx.c]))
    assert not verdict.return_ok[0] and np.isinf(verdict.next_v[0]) and np.isinf(verdict.increment[0])
    # the same node at a sane magnitude passes: the guard is not what refuses it
    xs = v * np.sqrt(0.3 * ctx.c / (v @ P @ v))
    ok = _node_checks(ctx, xs[None], xs[None, None], MG, e, np.array([0.5 * ctx.c]))
    assert ok.return_ok[0]
    # and the margin used without the guard would have accepted the huge node
    raw = np.einsum("i,ij,j->", z[0, 0], P, z[0, 0]) - np.einsum("i,ij,j->", xc, P, xc)
    assert 0.5 * ctx.c + raw <= ctx.c * (1 - SLACK)


def test_a_box_check_whose_magnitude_swamps_the_limit_is_refused():
    """A start center at θ = 1e8 and an end center at 0: the start-box form x_0 + (x_j − x_0)
    cancels 1e8 against 1e8, so its float value (≈ 0) may be off by ~1e-8, far above the slack
    of a 1e-4 limit.  The box check passes without the guard, the guard refuses it."""
    G = np.diag([1e-6, 1e-6, 1e-6, 1e-6])
    ctx = replace(_ctx(G), bound=np.array([np.inf, np.inf, 1e-4, np.inf]), sb=np.full(4, 1e9))
    z = np.zeros((1, 1, 4))
    MG = G[None, None].copy()
    e = np.zeros((1, 1, 4))
    assert _box_ok(ctx, np.zeros((1, 4)), z, MG, e)[0]  # a sane node passes
    far = np.array([[0.0, 0.0, 1e8, 0.0]])
    assert not _box_ok(ctx, far, z, MG, e)[0]
    # the unguarded comparison would accept it
    lo = max(-1e-6, (far[0, 2] - 1e-6) + (0.0 - far[0, 2]) - 1e-6)
    hi = min(1e-6, (far[0, 2] + 1e-6) + (0.0 - far[0, 2]) + 1e-6)
    assert max(abs(lo), abs(hi)) <= 1e-4 * (1 - SLACK)


def _F(x):
    return np.vectorize(Fraction, otypes=[object])(np.asarray(x, float))


def _exact_increment(xc, z, MG, e, G):
    """V(z) − V(x_c) + |2(MGᵀPz − GᵀPx_c)|ᵀ1 + elementwise box sup of sym(MGᵀPMG − GᵀPG) + err, in Fractions."""
    Pf, aPf = _F(P), _F(np.abs(P))
    z, xc, MG, e, G = _F(z), _F(xc), _F(MG), _F(e), _F(G)
    Pz = Pf.dot(z)
    w = 2 * (MG.T.dot(Pz) - G.T.dot(Pf.dot(xc)))
    Q = MG.T.dot(Pf).dot(MG) - G.T.dot(Pf).dot(G)
    Q = (Q + Q.T) / 2
    q = Q.shape[0]
    quad = sum(max(Q[i, i], 0) if i == j else abs(Q[i, j]) for i in range(q) for j in range(q))
    absG1 = np.array([sum(abs(v) for v in row) for row in MG], dtype=object)
    err = 2 * sum(abs(a) * b for a, b in zip(Pz, e, strict=True)) + 2 * absG1.dot(aPf).dot(e) + e.dot(aPf).dot(e)
    return z.dot(Pz) - xc.dot(Pf).dot(xc) + sum(abs(v) for v in w) + quad + err


@pytest.mark.parametrize("seed", range(6))
def test_the_stated_bound_covers_the_float_error_of_the_increment_form(seed):
    """On random nodes (with cancellation: end near the start) the float increment bound is within
    FP_TERMS · γ_N · (aᵀ|P|a + bᵀ|P|b + cap) of the same formula in exact arithmetic."""
    rng = np.random.default_rng(seed)
    G = np.diag(rng.uniform(1e-4, 0.03, 4))
    ctx = _ctx(G, c=1e6)  # c large: the cheap elementwise box sup decides (no eigenvalue step)
    xc = rng.uniform(-1, 1, 4) * np.array([0.3, 1.2, 0.18, 1.6])
    z = xc + rng.normal(0, 1e-3, 4)
    MG = G @ (np.eye(4) + rng.normal(0, 0.2, (4, 4)))
    e = rng.uniform(0, 1e-5, 4)
    v = _node_checks(ctx, xc[None], z[None, None], MG[None, None], e[None, None], np.array([0.0]))
    exact = _exact_increment(xc, z, MG, e, G)
    a = np.abs(z) + np.abs(MG).sum(-1) + e
    b = np.abs(xc) + np.abs(G).sum(-1)
    mag = a @ np.abs(P) @ a + b @ np.abs(P) @ b
    err = abs(Fraction(float(v.increment[0])) - exact)
    assert err <= Fraction(FP_TERMS * FP_GAMMA * mag)
    # the bound is not vacuous: it is many orders above the error seen, and below the slack
    assert FP_TERMS * FP_GAMMA * mag <= 0.5 * SLACK * 1.0


def test_the_certificate_refuses_a_float_floor_below_the_step_rounding(monkeypatch):
    """The two step roundings are bounded rigorously over the region (running error analysis);
    a floor below twice that bound is refused, naming it."""
    import shieldkit.safety.plans as plans
    from shieldkit.synthesis.errors import CertificationError

    monkeypatch.setattr(plans, "FP_FLOOR", 1e-16)
    with pytest.raises(CertificationError, match="float floor"):
        plans.certify_backup_plans(P, cells=4, horizon=1, n_workers=1)


def test_the_float_jacobian_entries_are_within_their_proven_rounding_bound():
    """J_j of the center step (float, safety/float_partials.py) against the interval enclosure of
    the exact ∂step/∂x at the same point and pole mass: |J_float − J| ≤ the entry rounding bound
    the certificate adds (_entry_error), computed over the region the points lie in."""
    from shieldkit.safety.float_partials import entry_rounding_bound, point_entries
    from shieldkit.safety.intervals import cartpole_step_jacobian, param_dict

    rng = np.random.default_rng(5)
    n = 400
    th, thd = rng.uniform(-0.24, 0.24, n), rng.uniform(-2.8, 2.8, n)
    m = rng.uniform(0.08, 0.12, n)
    r = entry_rounding_bound(0.24, 2.8, [-10.0, 10.0], [0.08, 0.5, 1.0, 1.0], [0.12, 0.5, 1.0, 1.0],
                             NOMINAL.tau, NOMINAL.gravity)
    assert np.all(r[:4] < 1e-14)
    for u in (-10.0, 10.0):
        V7 = np.column_stack([th, thd, np.full(n, u), m, np.full(n, 0.5), np.full(n, 1.0), np.ones(n)])
        ent = point_entries(NOMINAL.tau, NOMINAL.gravity, V7)
        Jf = np.stack([ent[:, 0], ent[:, 1], ent[:, 2], 1.0 + ent[:, 3]], -1)
        for i in range(n):
            X = np.array([[0.0, 0.0, th[i], thd[i]]])
            lo, hi = cartpole_step_jacobian(X, X, u, param_dict(NOMINAL, {"masspole": (m[i], m[i])}))
            ex_lo = np.array([lo[0, 1, 2], lo[0, 1, 3], lo[0, 3, 2], lo[0, 3, 3]])
            ex_hi = np.array([hi[0, 1, 2], hi[0, 1, 3], hi[0, 3, 2], hi[0, 3, 3]])
            dev = np.maximum(ex_lo - Jf[i], Jf[i] - ex_hi).clip(0)
            # J[3, 3] = 1 + entry 3: the addition of 1 rounds by ≤ u, inside FP_FLOOR's relative term
            assert np.all(dev <= r[:4] + np.array([0, 0, 0, 2.0**-52])), (i, dev)


def test_the_floor_constant_is_the_one_the_kernel_uses():
    from shieldkit.safety.plan_bounds import FP_FLOOR

    assert FP_FLOOR == FP_FLOOR_
