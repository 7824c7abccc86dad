"""Fibered cell sets (safety/cells_fibered.py) on a discrete double integrator whose maximal
controlled-invariant set is known by hand, with and without measurement noise."""

from __future__ import annotations

import numpy as np
import pytest

from shieldkit.safety.cells import noise_radius_cells
from shieldkit.safety.cells_fibered import fibered_fixed_point
from shieldkit.safety.grid import Grid

TAU, ACC = 0.1, 5.0  # x⁺ = x + τv, v⁺ = v + τ·ACC·u, u ∈ {−1, +1}; |x| ≤ 1, |v| ≤ 1


def _succ(g: Grid, inflate: float = 0.0, v_offset: int | None = None) -> dict:
    """Successors of every v cell (⊕ inflate) as cartpole_fiber_successors returns them (z = (v, ·, ·));
    ``v_offset`` o: only the part of the start interval inside the true cell i + o."""
    e = g.lo[0] + np.arange(g.shape[0] + 1) * g.spacing[0]
    vl, vh = np.maximum(e[:-1] - inflate, g.lo[0]), np.minimum(e[1:] + inflate, g.hi[0])
    void = np.zeros(g.shape[0], bool)
    if v_offset is not None:
        i = np.arange(g.shape[0]) + v_offset
        ic = np.clip(i, 0, g.shape[0] - 1)
        void = (i < 0) | (i >= g.shape[0])
        vl, vh = np.where(void, vl, np.maximum(vl, e[ic])), np.where(void, vh, np.minimum(vh, e[ic + 1]))
    Z, U = g.n_cells, 2
    out = {k: np.zeros((Z, U, 3), np.int16) for k in ("zlo", "zhi")}
    out["valid"] = np.zeros((Z, U), bool)
    for u, f in enumerate((-1.0, 1.0)):
        lo, hi = vl + TAU * ACC * f, vh + TAU * ACC * f
        out["zlo"][:, u, 0] = np.clip(np.floor((lo - g.lo[0]) / g.spacing[0] - 1e-9), 0, g.shape[0] - 1)
        out["zhi"][:, u, 0] = np.clip(np.floor((hi - g.lo[0]) / g.spacing[0] + 1e-9), 0, g.shape[0] - 1)
        out["valid"][:, u] = (lo >= g.lo[0] - 1e-12) & (hi <= g.hi[0] + 1e-12) & ~void
    out["s_lo"] = np.repeat((TAU * vl)[:, None], U, 1) - 1e-12
    out["s_hi"] = np.repeat((TAU * vh)[:, None], U, 1) + 1e-12
    out["c_lo"], out["c_hi"] = -1.0 - out["s_lo"], 1.0 - out["s_hi"]
    return out


def _braking(v):
    """Exact overshoot of the position when braking from v > 0 at full force: τ Σ_{v − iτA > 0} (v − iτA)."""
    v = np.atleast_1d(np.asarray(v, float))
    k = np.arange(0, 100)
    terms = v[:, None] - k[None, :] * TAU * ACC
    return TAU * np.where(terms > 0, terms, 0).sum(axis=1)


def _solve(nv, noise=0.0, split=False, fiber_aware=False, prune=False):
    g = Grid([-1.0, 0.0, 0.0], [1.0, 1.0, 1.0], [nv, 1, 1])
    r = noise_radius_cells(g, [noise, 0.0, 0.0])
    succ = _succ(g)
    kw = {}
    if noise > 0 and split:  # one part per true v cell within the radius
        kw["measured"] = [dict(_succ(g, inflate=noise, v_offset=o), theta_offset=0, v_offset=o)
                          for o in range(-int(r[0]), int(r[0]) + 1)]
    elif noise > 0:
        m = _succ(g, inflate=noise)
        m["theta_offset"] = 0
        kw["measured"] = [m]
    return g, fibered_fixed_point(g, succ, r, x_limit=1.0, quantum=1e-4, fiber_aware=fiber_aware, prune=prune,
                                  **kw)


def _exact_area():
    v = np.linspace(-1, 1, 200_001)
    return float(np.trapezoid(np.clip(2 - _braking(np.abs(v)), 0, None), v))


@pytest.mark.parametrize("nv", [20, 80, 320])
def test_inside_the_hand_computed_set_and_converging(nv):
    g, fs = _solve(nv)
    ne = fs.a <= fs.b
    e = g.lo[0] + np.arange(nv + 1) * g.spacing[0]
    # every state of a fiber satisfies x ≤ 1 − d(v) and x ≥ −1 + d(−v) at the worst v of its cell
    assert np.all(fs.b[ne] <= 1 - _braking(np.maximum(e[1:][ne], 0)) + 1e-9)
    assert np.all(fs.a[ne] >= -1 + _braking(np.maximum(-e[:-1][ne], 0)) - 1e-9)
    area = float(np.where(ne, fs.b - fs.a, 0.0).sum() * g.spacing[0])
    assert area >= _exact_area() * {20: 0.97, 80: 0.99, 320: 0.998}[nv]  # measured 0.991, 0.998, 0.9995


@pytest.mark.parametrize(("split", "fiber_aware", "prune"),
                         [(False, False, False), (True, False, False), (True, True, False), (True, True, True)])
def test_closed_loop_stays_in_the_set_under_noise(split, fiber_aware, prune):
    g, clean = _solve(80)
    _, noisy = _solve(80, noise=0.02, split=split, fiber_aware=fiber_aware, prune=prune)
    assert np.all((noisy.a >= clean.a) | (noisy.a > noisy.b)) and np.all((noisy.b <= clean.b) | (noisy.a > noisy.b))
    assert (noisy.a <= noisy.b).sum() > 0
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-1, 1, 40000), rng.uniform(-1, 1, 40000), np.full(40000, 0.5), np.full(40000, 0.5)]
    X = X[noisy.contains(X)]
    assert len(X) > 1000
    for _ in range(60):
        Xm = X.copy()
        Xm[:, 1] = np.clip(X[:, 1] + rng.uniform(-0.02, 0.02, len(X)), -1, 1)
        adm = noisy.admissible(Xm)
        assert adm.any(axis=1).all()  # no decision outside the certificate
        u = np.where(adm[:, 1], 1.0, -1.0)  # the agent pushes +1 whenever that is admitted
        X = np.c_[X[:, 0] + TAU * X[:, 1], X[:, 1] + TAU * ACC * u, X[:, 2:]]
        assert noisy.contains(X).all()


def test_split_parts_keep_more_than_the_inflated_cell():
    """Cutting M ⊕ δ into its parts in the true cells near M never loses states (each part's
    start set is inside M ⊕ δ) and gains where M ⊕ δ reaches out of S."""
    _, clean = _solve(80)
    _, whole = _solve(80, noise=0.02)
    _, split = _solve(80, noise=0.02, split=True)
    ne_w, ne_s = whole.a <= whole.b, split.a <= split.b
    assert np.all(~ne_w | (ne_s & (split.a <= whole.a) & (split.b >= whole.b)))
    assert np.all(~ne_s | ((split.a >= clean.a) & (split.b <= clean.b)))

    def area(fs):
        return float(np.where(fs.a <= fs.b, fs.b - fs.a, 0.0).sum())

    assert area(split) > area(whole)
