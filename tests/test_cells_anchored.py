"""Anchored-window fibered cell sets (safety/cells_anchored.py): a brute-force fixed point on a
tiny grid equals the sparse-table one, the range queries and window maps against loops, the
double integrator's hand-computed set under noise, and the anchor lookup's soundness."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from shieldkit.safety.cells_anchored import (
    EMPTY,
    anchor_width,
    anchored_fixed_point,
    fiber_values,
    grow,
    runtime_delta,
    shrink,
    sparse_query,
    sparse_table,
)
from shieldkit.safety.cells_fibered import _one_interval
from shieldkit.safety.grid import Grid


def test_sparse_table_matches_loops():
    rng = np.random.default_rng(0)
    v = rng.integers(-50, 50, (7, 5, 9)).astype(np.int16)
    reach = (4, 5, 3)
    T, lev = sparse_table(v, reach, np.maximum, np.int16(EMPTY))
    lo = np.stack([rng.integers(0, s, 500) for s in v.shape], 1)
    hi = np.minimum(lo + np.stack([rng.integers(0, r, 500) for r in reach], 1), np.array(v.shape) - 1)
    got = sparse_query(T, lev, lo, hi, v.shape, np.maximum)
    want = [v[a0:b0 + 1, a1:b1 + 1, a2:b2 + 1].max() for (a0, a1, a2), (b0, b1, b2) in zip(lo, hi, strict=True)]
    assert np.array_equal(got, want)


def test_grow_and_shrink_match_loops():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(4, 6, 5))
    m = (1, 3, 2)
    g = grow(v, m, np.maximum, -np.inf)
    assert g.shape == (4, 8, 6)
    for c in itertools.product(*map(range, g.shape)):
        vals = [v[c[0], j, k] for j in range(c[1] - 2, c[1] + 1) for k in range(c[2] - 1, c[2] + 1)
                if 0 <= j < 6 and 0 <= k < 5]
        assert g[c] == max(vals, default=-np.inf)
    s = shrink(g, m, np.minimum)
    assert s.shape == v.shape
    for t in itertools.product(*map(range, v.shape)):
        assert s[t] == g[t[0], t[1]:t[1] + 3, t[2]:t[2] + 2].min()


def _met(e: int, n: int, face: bool) -> list:
    """Cells met by enclosure cell e along an axis: face axes 2k + 1 → k, 2k → k − 1, k."""
    if not face:
        return [e]
    return [e // 2] if e % 2 else [c for c in (e // 2 - 1, e // 2) if 0 <= c < n]


def _jittered_succ(shape, face, rng):
    """A double integrator on axis 2 (x⁺ = x + τv, v⁺ = v ± τ·ACC, boxes exact), axes 0 and 1
    static but contracting (face cells move one cell inward), over the enclosure cells of
    ``face``; the drift s jittered per enclosure cell and choice so that cells differ."""
    g = Grid([0.0, 0.0, -1.0], [1.0, 1.0, 1.0], shape)
    from shieldkit.safety.cells_anchored import enclosure_starts

    starts = enclosure_starts(g, face, np.full(3, 0.01))
    es = [len(st[0]) for st in starts]
    E = np.stack(np.unravel_index(np.arange(int(np.prod(es))), es), -1)
    vl, vh = starts[2][0][E[:, 2]], starts[2][1][E[:, 2]]
    out = _succ(g, vl, vh)
    for k in (0, 1):
        for e in range(es[k]):
            met = _met(e, shape[k], face[k])
            to = [min(max(c, 1), shape[k] - 2) if shape[k] > 2 else c for c in met]
            out["zlo"][E[:, k] == e, :, k] = min(to)
            out["zhi"][E[:, k] == e, :, k] = max(to)
    j = rng.uniform(-0.002, 0.002, out["s_lo"].shape)
    out["s_lo"], out["s_hi"] = out["s_lo"] + j, out["s_hi"] + j
    out["c_lo"], out["c_hi"] = -1.0 - np.minimum(out["s_lo"], 0), 1.0 - np.maximum(out["s_hi"], 0)
    return g, out


def _brute(shape, succ, m, face, x_limit, x_eps, q):
    """The module docstring's rule written out with loops over cells, enclosure cells, classes."""
    cells = list(itertools.product(*map(range, shape)))
    es = tuple(2 * n + 1 if f else n for n, f in zip(shape, face, strict=True))
    encl = list(itertools.product(*map(range, es)))
    cs = tuple(2 * n + 1 if f else n + mk - 1 for n, mk, f in zip(shape, m, face, strict=True))
    classes = list(itertools.product(*map(range, cs)))
    U = succ["valid"].shape[1]
    kmax = round(x_limit / q)
    ka, kb = {c: -kmax for c in cells}, {c: kmax for c in cells}

    def val(k):
        return np.inf if k >= EMPTY else -np.inf if k <= -EMPTY else min(max(k * q, -x_limit), x_limit)

    for _ in range(500):
        pieces, hull = {}, {}
        for i, E in enumerate(encl):
            near = list(itertools.product(*[_met(e, n, f) for e, n, f in zip(E, shape, face, strict=True)]))
            ha, hb = min(val(ka[c]) for c in near), max(val(kb[c]) for c in near)
            hull[E] = (ha, hb)
            for u in range(U):
                box = list(itertools.product(*[range(int(a), int(b) + 1)
                                               for a, b in zip(succ["zlo"][i, u], succ["zhi"][i, u], strict=True)]))
                A, B = max(val(ka[c]) for c in box), min(val(kb[c]) for c in box)
                L = max(A - succ["s_lo"][i, u], succ["c_lo"][i, u])
                H = min(B - succ["s_hi"][i, u], succ["c_hi"][i, u])
                bad = not succ["valid"][i, u] or not L <= H or not max(L, ha) <= min(H, hb)
                up, dn = (lambda v: np.nextafter(v, np.inf)), (lambda v: np.nextafter(v, -np.inf))
                pieces[E, u] = ([] if not ha <= hb else [("whole", ha, hb)] if bad else
                                [("lower", ha, dn(L))] * int(L > ha) + [("upper", up(H), hb)] * int(H < hb))
        P = np.full((len(classes), U), -np.inf)
        Q = np.full((len(classes), U), np.inf)
        ca, cb = np.full(len(classes), np.inf), np.full(len(classes), -np.inf)
        eset = set(encl)
        for j, c in enumerate(classes):
            win = [E for E in itertools.product(*[[ck] if f else range(ck - mk + 1, ck + 1)
                                                  for ck, mk, f in zip(c, m, face, strict=True)]) if E in eset]
            for E in win:
                ca[j], cb[j] = min(ca[j], hull[E][0]), max(cb[j], hull[E][1])
            ref = 0.5 * (ca[j] + cb[j]) if np.isfinite(ca[j]) and np.isfinite(cb[j]) else 0.0
            for u in range(U):
                ps = [pc for E in win for pc in pieces[E, u]]
                # typed: every lower/whole piece below P, every upper/whole piece above Q
                Pt = max([np.nextafter(q_, np.inf) for k, _, q_ in ps if k != "upper"], default=-np.inf)
                Qt = min([np.nextafter(p_, -np.inf) for k, p_, _ in ps if k != "lower"], default=np.inf)
                # the gap around ref
                if any(p_ <= ref <= q_ for _, p_, q_ in ps):
                    Pr, Qr = np.inf, -np.inf
                else:
                    Pr = max([np.nextafter(q_, np.inf) for _, _, q_ in ps if q_ < ref], default=-np.inf)
                    Qr = min([np.nextafter(p_, -np.inf) for _, p_, _ in ps if p_ > ref], default=np.inf)
                cov_t = min(Qt, cb[j]) - max(Pt, ca[j])
                cov_r = min(Qr, cb[j]) - max(Pr, ca[j])
                P[j, u], Q[j, u] = ((Pr, Qr) if cov_r > cov_t else (Pt, Qt))
                P[j, u], Q[j, u] = P[j, u] + x_eps, Q[j, u] - x_eps
        lo_m, hi_m = _one_interval(P, Q, ca, cb)
        cidx = {c: j for j, c in enumerate(classes)}
        changed = 0
        na, nb = {}, {}
        for T in cells:
            seen = list(itertools.product(*[range(2 * t, 2 * t + 3) if f else range(t, t + mk)
                                            for t, mk, f in zip(T, m, face, strict=True)]))
            lo_t = max(lo_m[cidx[c]] + x_eps for c in seen)
            hi_t = min(hi_m[cidx[c]] - x_eps for c in seen)
            a_ = max(ka[T], int(np.ceil(min(max(lo_t, -1e4), 1e4) / q - 1e-9)))
            b_ = min(kb[T], int(np.floor(min(max(hi_t, -1e4), 1e4) / q + 1e-9)))
            a_ = a_ + 1 if a_ * q < lo_t else a_
            b_ = b_ - 1 if b_ * q > hi_t else b_
            a_, b_ = min(max(a_, -EMPTY), EMPTY), min(max(b_, -EMPTY), EMPTY)
            if a_ > b_:
                a_, b_ = EMPTY, -EMPTY
            changed += (a_, b_) != (ka[T], kb[T])
            na[T], nb[T] = a_, b_
        ka, kb = na, nb
        if not changed:
            break
    return np.array([val(ka[c]) for c in cells]), np.array([val(kb[c]) for c in cells]), P, Q


@pytest.mark.parametrize("seed,m,face", [(0, (1, 1, 2), (True, False, False)), (1, (1, 3, 1), (False, False, True)),
                                         (2, (2, 1, 1), (False, True, True))])
def test_brute_force_fixed_point_equals_sparse_table_one(seed, m, face):
    rng = np.random.default_rng(seed)
    xl, q = 1.0, 0.01
    g, succ = _jittered_succ((3, 3, 24), face, rng)
    fs = anchored_fixed_point(g, succ, m, face, x_limit=xl, x_eps=0.003, quantum=q)
    a, b, P, Q = _brute(tuple(g.shape), succ, m, face, xl, 0.003, q)
    assert fs.stats["converged"]
    # the fast path rounds L, H outward by 1e-12 relative: compare up to that
    assert np.allclose(fs.a, a, atol=1e-9, rtol=0) and np.allclose(fs.b, b, atol=1e-9, rtol=0)
    assert np.allclose(fs.adm_lo, P, atol=1e-9, rtol=0) and np.allclose(fs.adm_hi, Q, atol=1e-9, rtol=0)
    ne = fs.a <= fs.b
    assert ne.any() and np.any(ne & ((fs.a > -xl) | (fs.b < xl)))  # neither trivial outcome


def test_fiber_values_empty_and_clip():
    k = np.array([EMPTY, -EMPTY, 2400, -2401, 5], np.int16)
    assert fiber_values(k, 1e-3, 2.4).tolist() == [np.inf, -np.inf, 2.4, -2.4, 0.005]


# --------------------------------------------------------------------------- double integrator

TAU, ACC = 0.1, 5.0  # x⁺ = x + τv, v⁺ = v + τ·ACC·u, u ∈ {−1, +1}; |x| ≤ 1, |v| ≤ 1


def _succ(g: Grid, vl=None, vh=None) -> dict:
    """Successors of v start intervals [vl, vh] (default: every cell of g; z = (·, ·, v))."""
    if vl is None:
        e = g.lo[2] + np.arange(g.shape[2] + 1) * g.spacing[2]
        k = g.unravel(np.arange(g.n_cells))[:, 2]
        vl, vh = e[:-1][k], e[1:][k]
    Z, U = len(vl), 2
    out = {k: np.zeros((Z, U, 3), np.int16) for k in ("zlo", "zhi")}
    out["valid"] = np.zeros((Z, U), bool)
    for u, f in enumerate((-1.0, 1.0)):
        lo, hi = vl + TAU * ACC * f, vh + TAU * ACC * f
        out["zlo"][:, u, 2] = np.clip(np.floor((lo - g.lo[2]) / g.spacing[2] - 1e-9), 0, g.shape[2] - 1)
        out["zhi"][:, u, 2] = np.clip(np.floor((hi - g.lo[2]) / g.spacing[2] + 1e-9), 0, g.shape[2] - 1)
        out["valid"][:, u] = (lo >= g.lo[2] - 1e-12) & (hi <= g.hi[2] + 1e-12)
    out["s_lo"] = np.repeat((TAU * vl)[:, None], U, 1) - 1e-12
    out["s_hi"] = np.repeat((TAU * vh)[:, None], U, 1) + 1e-12
    out["c_lo"], out["c_hi"] = -1.0 - out["s_lo"], 1.0 - out["s_hi"]
    return out


def _braking(v):
    v = np.atleast_1d(np.asarray(v, float))
    k = np.arange(0, 100)
    terms = v[:, None] - k[None, :] * TAU * ACC
    return TAU * np.where(terms > 0, terms, 0).sum(axis=1)


def _solve(nv, noise, face=False):
    """The double integrator's set with v measured within ``noise``: anchored windows, or face
    classes (``face``; needs 2δ < w)."""
    from shieldkit.safety.cells_anchored import enclosure_starts

    g = Grid([0.0, 0.0, -1.0], [1.0, 1.0, 1.0], [1, 1, nv])
    d = runtime_delta(np.array([0.0, 0.0, noise])) if noise > 0 else np.zeros(3)
    fa = np.array([False, False, face])
    m = np.array([1, 1, anchor_width(d[2:], g.spacing[2:])[0] if noise > 0 and not face else 1])
    vl, vh = enclosure_starts(g, fa, d)[2]
    return g, anchored_fixed_point(g, _succ(g, vl, vh), m, fa, x_limit=1.0, quantum=1e-4, delta=d)


@pytest.mark.parametrize("nv,face", [(40, False), (160, False), (40, True), (48, True)])
def test_double_integrator_inside_hand_set_and_closed_loop_under_noise(nv, face):
    noise = 0.02
    g, fs = _solve(nv, noise, face)
    ne = fs.a <= fs.b
    e = g.lo[2] + np.arange(nv + 1) * g.spacing[2]
    assert ne.sum() > nv // 2
    assert np.all(fs.b[ne] <= 1 - _braking(np.maximum(e[1:][ne], 0)) + 1e-9)
    assert np.all(fs.a[ne] >= -1 + _braking(np.maximum(-e[:-1][ne], 0)) - 1e-9)
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-1, 1, 40000), np.full(40000, 0.5), np.full(40000, 0.5), rng.uniform(-1, 1, 40000)]
    X = X[fs.contains(X)]
    assert len(X) > 1000
    for _ in range(60):
        Xm = X.copy()
        Xm[:, 3] = X[:, 3] + rng.choice([-1.0, 1.0], len(X)) * noise * rng.uniform(0.9, 1, len(X))
        adm = fs.admissible(Xm)
        assert adm.any(axis=1).all()  # no decision outside the certificate
        u = np.where(adm[:, 1], 1.0, -1.0)  # the agent pushes +1 whenever that is admitted
        X = np.c_[X[:, 0] + TAU * X[:, 3], X[:, 1:3], X[:, 3] + TAU * ACC * u]
        assert fs.contains(X).all()


def _area(fs, g):
    return float(np.where(fs.a <= fs.b, fs.b - fs.a, 0).sum() * g.spacing[2])


def test_noise_costs_little_once_the_grid_is_fine():
    """At 160 cells (w = 0.0125, 2δ = 0.04: windows of 5 cells) the noisy set keeps most of the
    clean area; face classes at 48 cells (2δ < w) keep at least as much as windows at 48."""
    _, clean = _solve(160, 0.0)
    g, noisy = _solve(160, 0.02)
    assert 0.8 * _area(clean, g) <= _area(noisy, g) <= _area(clean, g) + 1e-9
    g48, win = _solve(48, 0.02)
    _, fc = _solve(48, 0.02, face=True)
    assert _area(fc, g48) >= _area(win, g48) > 0
    with pytest.raises(ValueError, match="face classes need"):
        _solve(80, 0.02, face=True)


def test_anchor_lookup_covers_every_true_cell():
    """The window of the anchor of x̂ = fl32(x + e) contains x's cell, |e| ≤ δ, floats near faces."""
    from shieldkit.safety.cell_enclosures import observation_noise

    g = Grid([-2.2, -0.2095, -2.2], [2.2, 0.2095, 2.2], (60, 40, 40))
    g4 = Grid(np.r_[-2.4, g.lo], np.r_[2.4, g.hi], np.r_[1, g.shape])
    d = runtime_delta(observation_noise([0, 0, 0.01, 0.01], g4)[1:])
    face = 2 * d < g.spacing  # x_dot, theta_dot: face classes; theta: anchored windows
    m = np.where(face, 1, anchor_width(d, g.spacing))
    from shieldkit.safety.cells_anchored import AnchoredSet

    s = AnchoredSet(g, np.zeros(g.n_cells), np.zeros(g.n_cells), np.zeros((1, 1)), np.zeros((1, 1)),
                    np.zeros(3, np.int64), 0.0, {}, width=m, delta=d, face=face)
    assert face.tolist() == [True, False, True]
    rng = np.random.default_rng(3)
    faces = g.lo + rng.integers(0, g.shape + 1, (200_000, 3)) * g.spacing  # states at and near cell faces
    z = np.clip(faces + rng.normal(0, 1e-7, faces.shape) * rng.choice([0, 1, 1e5], faces.shape), g.lo, g.hi)
    e = rng.choice([-1.0, 1.0], z.shape) * np.array([0, 0.01, 0.01]) * rng.choice([1.0, 0.999, 0.5], z.shape)
    zh = (z + e).astype(np.float32).astype(float)
    c = s.classes(zh)
    t = g.unravel(g.cell_index(z))
    assert np.all(c >= 0)
    ci = np.stack(np.unravel_index(c, s.class_shape), 1)
    # anchored: the window c − m + 1 … c holds the true cell; face axes: class 2k + 1 is cell k
    # itself, class 2k the face f_k, within 2δ'' of the true state
    assert np.all(face | ((ci - (m - 1) <= t) & (t <= ci)))
    fpos = g.lo + (ci // 2) * g.spacing
    assert np.all(~face | np.where(ci % 2 == 1, ci // 2 == t, np.abs(z - fpos) <= 2 * d))


def test_face_box_enclosures_contain_sampled_successors():
    """Plans from the face boxes and cells of :func:`enclosure_starts` (starts=): dense sampled
    true successors (pole mass across the box, the plant step tested equal to Gymnasium's) end
    in the z index box and at x + s, s ∈ [s_lo, s_hi], and stay within |x| ≤ 2.4 from x in
    [c_lo, c_hi]."""
    from shieldkit.safety.cell_enclosures import cartpole_fiber_successors
    from shieldkit.safety.cells_anchored import enclosure_starts
    from shieldkit.safety.cells_stage import plan_family
    from shieldkit.synthesis.plant import NOMINAL, step

    zg = Grid([-2.2, -0.2095, -2.2], [2.2, 0.2095, 2.2], (7, 6, 8))
    face = np.array([True, False, True])
    d = runtime_delta([1.3e-7, 0.01, 0.01])
    starts = enclosure_starts(zg, face, d)
    plans = plan_family((1, 3))
    succ = cartpole_fiber_successors(zg, plans, (-10.0, 10.0), {"masspole": (0.08, 0.12)}, starts=starts)
    es = [len(s[0]) for s in starts]
    assert succ["valid"].shape == (int(np.prod(es)), len(plans)) and succ["valid"].any()
    rng = np.random.default_rng(5)
    E = np.stack(np.unravel_index(np.arange(int(np.prod(es))), es), -1)
    lo = np.stack([starts[k][0][E[:, k]] for k in range(3)], 1)
    hi = np.stack([starts[k][1][E[:, k]] for k in range(3)], 1)
    n_checked = 0
    for p in range(len(plans)):
        ok = np.flatnonzero(succ["valid"][:, p])
        e = np.repeat(ok, 12)
        z = lo[e] + rng.choice([0.0, 1.0, 0.5, 0.1, 0.9], (e.size, 3)) * (hi[e] - lo[e])
        x0 = rng.uniform(succ["c_lo"][e, p], np.maximum(succ["c_hi"][e, p], succ["c_lo"][e, p]))
        m = rng.choice([0.08, 0.12, 0.1], e.size)
        X = np.c_[x0, z]
        path_ok = np.ones(e.size, bool)
        for a in plans[p][plans[p] >= 0]:
            X = step(X, np.full(e.size, (-10.0, 10.0)[a]), NOMINAL, masspole=m)
            path_ok &= np.abs(X[:, 0]) <= 2.4
        inside = succ["c_lo"][e, p] <= succ["c_hi"][e, p]
        assert path_ok[inside].all()
        s_ = X[:, 0] - x0
        assert np.all(s_ >= succ["s_lo"][e, p] - 1e-12) and np.all(s_ <= succ["s_hi"][e, p] + 1e-12)
        idx = zg.unravel(zg.cell_index(X[:, 1:]))
        assert np.all(zg.cell_index(X[:, 1:]) >= 0)
        assert np.all(idx >= succ["zlo"][e, p]) and np.all(idx <= succ["zhi"][e, p])
        n_checked += e.size
    assert n_checked > 5000
