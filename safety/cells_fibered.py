r"""Fibered cell safe sets: grid cells in (ẋ, θ, θ̇), the cart position x kept exact.

Why.  A uniform 4-D grid at CartPole's τ = 0.02 s is empty (measured: 20⁴ … 40⁴ and
80×40×24×30 cells, with or without noise, and with plans of up to 10 steps).  The cart moves
τẋ ≈ 0.01 m per step, far less than an x cell, so a box successor covers the neighbouring x
cell whenever ẋ's cell touches 0, and the abstraction's adversary walks x one cell per step
while the real cart stands still.  x never enters the dynamics (x⁺ = x + τẋ), so it does not
have to be gridded: S is stored as one x-interval [a(Z), b(Z)] per cell Z of a 3-D grid over
z = (ẋ, θ, θ̇) — an adaptive grid in x, exact to the float.

**Certificate.**  S = {(x, z) : z ∈ Z, a(Z) ≤ x ≤ b(Z)}.  For z-cell Z and action (or plan) u
(:func:`shieldkit.safety.cell_enclosures.cartpole_fiber_successors`): z⁺ ∈ box(Z, u),
x⁺ − x ∈ [s_lo, s_hi], intermediate x in the limits iff x ∈ [c_lo, c_hi].  Then u is safe from
(x, Z) iff x ∈ I_u(Z) = [max_{box} a − s_lo, min_{box} b − s_hi] ∩ [c_lo, c_hi].

Noise (z only; x̂ = x up to float32 rounding ε): the shield in measured cell M with measured x̂
may use u iff x̂ ∈ [P_u(M), Q_u(M)], a single interval that avoids every *forbidden* piece
[a, b] \ I_u(Z') of every true cell Z' within ``radius`` of M (lower pieces lie below P, upper
pieces above Q, an empty I_u forbids the whole fiber on both sides), shrunk by ε.  The true
cell Z keeps the x that every measured cell M within ``radius`` allows for some u
(∪_u [P_u, Q_u], taken as one interval: the hull where the two overlap, else the piece that
keeps more of [a, b]).  Iterate until nothing changes; endpoints move on a lattice of step
``quantum`` (a moved endpoint moves at least one step), so the iteration stops.

At the fixed point every true state of S measured anywhere has an admissible u, and every
admissible u keeps the true state in S and every step in the limits: an induction.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from shieldkit.safety.grid import Grid


@dataclass(frozen=True)
class FiberSet:
    """A certified fibered cell set (docs/artifact.md, ``safe_set.kind = "cells"``).

    Attributes:
        zgrid: 3-d grid over (ẋ, θ, θ̇).
        a, b: (Z,) x-interval of S per z-cell (a > b: empty).
        adm_lo, adm_hi: (Z, U) measured cell M admits u for x̂ ∈ [adm_lo, adm_hi].
        radius: (3,) measurement radius in z cells; x_eps: x measurement error bound.
        zmap: (3, 3) or None: the grid's coordinates are z = zmap @ (ẋ, θ, θ̇) (None: identity;
            :func:`shieldkit.safety.cells_qcoord.q_map`: q = ẋ + k θ̇).  ``radius`` counts cells
            of the mapped measurement error.
    """

    zgrid: Grid
    a: np.ndarray
    b: np.ndarray
    adm_lo: np.ndarray
    adm_hi: np.ndarray
    radius: np.ndarray
    x_eps: float
    stats: dict = field(default_factory=dict)
    zmap: np.ndarray | None = None

    def zcoords(self, states: np.ndarray) -> np.ndarray:
        """(N, 3) grid coordinates of states (N, 4)."""
        s = np.atleast_2d(np.asarray(states, float))
        return s[:, 1:] if self.zmap is None else s[:, 1:] @ np.asarray(self.zmap, float).T

    def contains(self, states: np.ndarray) -> np.ndarray:
        """(N,) bool: true states (N, 4) in S."""
        s = np.atleast_2d(np.asarray(states, float))
        z = self.zgrid.cell_index(self.zcoords(s))
        zc = np.maximum(z, 0)
        return (z >= 0) & (self.a[zc] <= s[:, 0]) & (s[:, 0] <= self.b[zc])

    def admissible(self, measured: np.ndarray) -> np.ndarray:
        """(N, U) bool: actions admissible at measured states (N, 4)."""
        s = np.atleast_2d(np.asarray(measured, float))
        with np.errstate(invalid="ignore", over="ignore"):
            z = self.zgrid.cell_index(self.zcoords(s))
        zc = np.maximum(z, 0)
        x = s[:, :1]
        fin = np.isfinite(s).all(axis=1)
        return ((z >= 0) & fin)[:, None] & (self.adm_lo[zc] <= x) & (x <= self.adm_hi[zc])

    def volume_fraction(self, box_lo, box_hi) -> float:
        """Volume of S ∩ box / volume of box, box (4,) in state units (exact: per cell, the x
        fiber's length × the area of the cell's (ẋ, θ̇) or (q, θ̇) face inside the box × θ)."""
        g = self.zgrid
        if self.zmap is not None:
            return self._volume_q(box_lo, box_hi)
        w = np.ones(tuple(g.shape))
        for k in range(3):
            e = g.lo[k] + np.arange(g.shape[k] + 1) * g.spacing[k]
            frac = np.clip(e[1:], box_lo[k + 1], box_hi[k + 1]) - np.clip(e[:-1], box_lo[k + 1], box_hi[k + 1])
            w = w * frac.reshape([-1 if j == k else 1 for j in range(3)])
        length = np.clip(np.minimum(self.b, box_hi[0]) - np.maximum(self.a, box_lo[0]), 0, None)
        return float((w.ravel() * length).sum() / np.prod(np.asarray(box_hi) - np.asarray(box_lo)))

    def _volume_q(self, box_lo, box_hi) -> float:
        """volume_fraction for zmap = q_map(k): the face {q ∈ [q0, q1], w ∈ [w0, w1],
        ẋ = q − k w ∈ [v_lo, v_hi]} has a q-length piecewise linear in w: trapezoid sums over its
        breakpoints are exact."""
        g, A = self.zgrid, np.asarray(self.zmap, float)
        k = float(A[0, 2])
        if not np.allclose(A, [[1, 0, k], [0, 1, 0], [0, 0, 1]], rtol=0, atol=0) or k == 0:
            raise ValueError("volume_fraction: only the q = ẋ + k θ̇ map is supported")
        vlo, vhi = float(box_lo[1]), float(box_hi[1])
        e = [g.lo[j] + np.arange(g.shape[j] + 1) * g.spacing[j] for j in range(3)]
        we = np.clip(e[2], box_lo[3], box_hi[3])
        q0, q1, w0, w1 = np.broadcast_arrays(e[0][:-1, None], e[0][1:, None], we[None, :-1], we[None, 1:])
        bp = [w0, w1] + [np.clip((q - v) / k, w0, w1) for q in (q0, q1) for v in (vlo, vhi)]
        W = np.sort(np.stack(bp), axis=0)
        L = np.clip(np.minimum(q1, vhi + k * W) - np.maximum(q0, vlo + k * W), 0, None)
        area = (0.5 * (L[1:] + L[:-1]) * np.diff(W, axis=0)).sum(axis=0)  # (nq, nw)
        th = np.clip(e[1][1:], box_lo[2], box_hi[2]) - np.clip(e[1][:-1], box_lo[2], box_hi[2])
        wcell = area[:, None, :] * th[None, :, None]
        length = np.clip(np.minimum(self.b, box_hi[0]) - np.maximum(self.a, box_lo[0]), 0, None)
        return float((wcell.ravel() * length).sum() / np.prod(np.asarray(box_hi) - np.asarray(box_lo)))

    def extents(self) -> list[tuple[float, float]]:
        ne = self.a <= self.b
        if not ne.any():
            return [(0.0, 0.0)] * 4
        g = self.zgrid
        idx = g.unravel(np.flatnonzero(ne))
        lo = g.lo + idx.min(axis=0) * g.spacing
        hi = g.lo + (idx.max(axis=0) + 1) * g.spacing
        return [(float(self.a[ne].min()), float(self.b[ne].max()))] + [
            (float(p), float(q)) for p, q in zip(lo, hi, strict=True)]


def _shifted(v: np.ndarray, axis: int, e: int, fill: float) -> np.ndarray:
    """v moved by −e along ``axis`` (out[i] = v[i + e]), padded with ``fill``."""
    out = np.full_like(v, fill)
    src = [slice(None)] * v.ndim
    dst = [slice(None)] * v.ndim
    src[axis], dst[axis] = slice(e, None), slice(0, v.shape[axis] - e)
    out[tuple(dst)] = v[tuple(src)]
    return out


def window_extremes(values: np.ndarray, shape, reach, fn, fill: float) -> np.ndarray:
    """W (r0·r1·r2, Z): W[(e0−1, e1−1, e2−1), cell] = fn of ``values`` over the box of extents
    (e0, e1, e2) anchored at the cell (lower corner).  Built axis by axis, one ``fn`` pass per
    extent, so a box query is one gather (the boxes of the successors are small)."""
    layers = [values.reshape(shape)]
    for axis, r in enumerate(reach):
        nxt = []
        for base in layers:
            acc = base
            nxt.append(acc)
            for e in range(1, r):
                acc = fn(acc, _shifted(base, axis, e, fill))
                nxt.append(acc)
        layers = nxt
    return np.stack([w.ravel() for w in layers])


def _box_query(W: np.ndarray, lo: np.ndarray, hi: np.ndarray, shape, reach) -> np.ndarray:
    """fn over inclusive index boxes [lo, hi] (N, 3) from :func:`window_extremes` tables."""
    e = hi - lo  # extents − 1, each < reach
    combo = (e[:, 0] * reach[1] + e[:, 1]) * reach[2] + e[:, 2]
    flat = np.ravel_multi_index(tuple(lo.T), tuple(shape))
    return W[combo, flat]


def fibered_fixed_point(zgrid: Grid, succ: dict, radius, x_limit: float = 2.4, x_eps: float = 0.0,
                        quantum: float = 1e-3, max_iter: int = 20_000, progress=None,
                        measured: dict | list | None = None, zmap=None, init=None,
                        fiber_aware: bool = False, prune: bool = False) -> FiberSet:
    """Greatest fixed point of the fibered abstraction (module docstring).

    Args:
        zgrid: (ẋ, θ, θ̇) grid; succ: :func:`cartpole_fiber_successors` output.
        radius: (3,) measurement radius in z cells.
        x_eps: bound on |x̂ − x| (float32 rounding of the cart position).
        quantum: lattice step of the fiber endpoints (m).
        progress: optional ``progress(iteration, nonempty_cells, changed_cells)`` callback.
        measured: optional successors of the *measured* cells (``inflate`` = δ): the admitted
            x̂ range of M and u is then read off them directly (every true state measured in M
            is covered by M ⊕ δ), instead of from the true cells near M.  ``succ`` is unused
            but for the reach; ``radius`` still says which M a true cell can be seen in.  A list
            of parts (``theta_offset`` o each: the true states of M ⊕ δ in θ cell k + o) is the
            tighter form: a part whose true cells hold no state of S is skipped.
        zmap: the grid's coordinate map (:class:`FiberSet`), stored on the result.
        fiber_aware: with ``measured``: a true cell near M forbids only x̂ near its own fiber
            (:func:`_measured_ranges`).
        prune: with ``measured``: the measured rule is not monotone (a true cell T' about to
            die still makes the measured cells near it serve it, and so kills its neighbours).
            Phase 1 counts as occupied only the x each T' keeps by its own part (M = T', the
            part of offset 0) for some u; phase 2 then runs the unpruned rule from phase 1's
            set to its fixed point, so the result is a fixed point of the sound rule.
        init: optional (a, b) start fibers (an outer bound of the fixed point, e.g. for one
            diagnostic step from another set); default: the whole x range in every cell.
    """
    t0 = time.perf_counter()
    shape = tuple(int(s) for s in zgrid.shape)
    n = int(np.prod(shape))
    U = succ["valid"].shape[1]
    a = np.full(n, -x_limit) if init is None else np.asarray(init[0], float).copy()
    b = np.full(n, x_limit) if init is None else np.asarray(init[1], float).copy()
    valid = succ["valid"]
    zlo = succ["zlo"].astype(np.int64)
    zhi = np.where(valid[..., None], succ["zhi"], succ["zlo"]).astype(np.int64)  # invalid: never used
    reach = tuple(int(r) for r in (zhi - zlo).max(axis=(0, 1)) + 1)
    foot = tuple(2 * int(r) + 1 for r in radius)
    if measured is not None:
        parts = [measured] if isinstance(measured, dict) else list(measured)
        mtabs = []
        for part in parts:
            mv = part["valid"]
            ml = part["zlo"].astype(np.int64)
            mh = np.where(mv[..., None], part["zhi"], part["zlo"]).astype(np.int64)
            mtabs.append((mv, ml, mh, tuple(int(r) for r in (mh - ml).max(axis=(0, 1)) + 1)))
    history = []
    phase = 1 if (prune and measured is not None) else 2
    if phase == 1:
        own = [i for i, p in enumerate(parts) if int(p.get("theta_offset", 0)) == 0
               and p.get("v_offset", 0) == 0 and p.get("w_offset", 0) == 0][0]
    for it in range(1, max_iter + 1):
        empty = a > b
        Wa = window_extremes(a, shape, reach, np.maximum, np.inf)
        Wb = window_extremes(b, shape, reach, np.minimum, -np.inf)
        Plo = np.empty((n, U))
        Qhi = np.empty((n, U))
        for u in range(U if measured is None else 0):
            A = _box_query(Wa, zlo[:, u], zhi[:, u], shape, reach)
            B = _box_query(Wb, zlo[:, u], zhi[:, u], shape, reach)
            L = np.maximum(A - succ["s_lo"][:, u], succ["c_lo"][:, u])
            H = np.minimum(B - succ["s_hi"][:, u], succ["c_hi"][:, u])
            bad = ~valid[:, u] | (L > H) | (np.maximum(L, a) > np.minimum(H, b))
            # forbidden pieces of true cell Z': [a, L) below, (H, b] above; all of it if bad
            low_end = np.where(empty, -np.inf, np.where(bad, b, np.where(L > a, L, -np.inf)))
            high_start = np.where(empty, np.inf, np.where(bad, a, np.where(H < b, H, np.inf)))
            # (true cells off the grid hold no state of S: they forbid nothing)
            Plo[:, u] = ndimage.maximum_filter(low_end.reshape(shape), size=foot, mode="constant",
                                               cval=-np.inf).ravel() + x_eps
            Qhi[:, u] = ndimage.minimum_filter(high_start.reshape(shape), size=foot, mode="constant",
                                               cval=np.inf).ravel() - x_eps
        if measured is not None:
            oa, ob = a, b
            if phase == 1:  # occupancy: what each true cell keeps by its own part
                op, oq = _measured_ranges([parts[own]], [mtabs[own]], a, b, empty, shape, reach,
                                          np.zeros(3, np.int64), x_eps, U, fiber_aware)
                lo_o, hi_o = _one_interval(op, oq, a, b)
                oa, ob = np.maximum(a, lo_o - x_eps), np.minimum(b, hi_o + x_eps)
                dead_o = oa > ob
                oa, ob = np.where(dead_o, np.inf, oa), np.where(dead_o, -np.inf, ob)
            Plo[:], Qhi[:] = _measured_ranges(parts, mtabs, a, b, empty, shape, reach, radius, x_eps, U,
                                              fiber_aware, occ=(oa, ob))
        # the true cell keeps the x every measured neighbour allows (one interval per M)
        lo_m, hi_m = _one_interval(Plo, Qhi, a, b)
        lo_m, hi_m = lo_m + x_eps, hi_m - x_eps  # every x̂ within ε of a kept x is admitted
        # measured cells off the grid allow nothing: pad with an empty interval
        lo_t = ndimage.maximum_filter(lo_m.reshape(shape), size=foot, mode="constant", cval=np.inf).ravel()
        hi_t = ndimage.minimum_filter(hi_m.reshape(shape), size=foot, mode="constant", cval=-np.inf).ravel()
        na = np.maximum(a, np.ceil(np.maximum(lo_t, -1e9) / quantum) * quantum)
        nb = np.minimum(b, np.floor(np.minimum(hi_t, 1e9) / quantum) * quantum)
        na = np.where(na > a, na, a)
        nb = np.where(nb < b, nb, b)
        if measured is not None and phase == 1:  # a true cell keeps at most what its own part keeps
            na = np.maximum(na, np.ceil(np.maximum(oa, -1e9) / quantum) * quantum)
            nb = np.minimum(nb, np.floor(np.minimum(ob, 1e9) / quantum) * quantum)
        dead = na > nb
        na[dead], nb[dead] = np.inf, -np.inf
        changed = int(((na != a) | (nb != b)).sum())
        a, b = na, nb
        history.append(int((a <= b).sum()))
        if progress is not None:
            progress(it, history[-1], changed)
        if changed == 0 and phase == 1:
            phase = 2  # the unpruned (sound) rule from here to its own fixed point
            continue
        if changed == 0:
            break
    stats = {"reach": list(reach), "iterations": it, "seconds": time.perf_counter() - t0, "nonempty_history": history[-5:]}
    return FiberSet(zgrid, a, b, Plo, Qhi, np.asarray(radius, np.int64), float(x_eps), stats, zmap)


def _shift3(v: np.ndarray, off, fill: float) -> np.ndarray:
    """out[i] = v[i + off] over a 3-d array (off a 3-tuple of ints), ``fill`` off the grid."""
    out = np.full_like(v, fill)
    src, dst = [], []
    for o, n in zip(off, v.shape, strict=True):
        src.append(slice(max(o, 0), n + min(o, 0)))
        dst.append(slice(max(-o, 0), n - max(o, 0)))
    out[tuple(dst)] = v[tuple(src)]
    return out


def _measured_ranges(parts, mtabs, a, b, empty, shape, reach, radius, x_eps, U, fiber_aware=False, occ=None):
    """Admitted x̂ range [P, Q] (Z, U) of every measured cell M.

    A true state of S measured in M lies in a nonempty true cell T' = M + (dv, o, dw) (within
    ``radius``), and its part of M ⊕ δ lies in the start box of part o of the measured cell
    M' = M + (dv, 0, dw) (same ẋ and θ̇ cells as T', θ inside cell k + o).  A part with a
    ``v_offset`` ov (its start box also cut to the true ẋ cell i + ov) serves T' = M + (ov, o, dw)
    from M' = M + (0, 0, dw): T' ∩ (M ⊕ δ) lies in it, and M ⊕ δ's sliver outside S is not used
    (``w_offset`` likewise on the θ̇ axis).  So M admits u for x̂ in the intersection, over the
    nonempty T', of the ranges that part (M', o) guarantees.

    ``fiber_aware``: a true cell T' holds states only at x ∈ [a', b'], measured within ε: its
    part forbids x̂ ∈ [a' − ε, b' + ε] minus [p, q] only (below the admitted interval, above it,
    or all of it when [p, q] misses it), as the true-cell rule does; else all x̂ outside [p, q].
    ``occ``: (a, b) of the true cells to serve, when not the targets' own fibers.
    """
    n = a.size
    P = np.full((n, U), -np.inf)
    Q = np.full((n, U), np.inf)
    oa, ob = (a, b) if occ is None else occ  # the fibers that must be served (targets: a, b)
    full = (oa <= ob).reshape(shape)
    tables = {}  # window tables per reach (parts of equal reach share them)
    for part, (mv, ml, mh, mr) in zip(parts, mtabs, strict=True):
        o = int(part.get("theta_offset", 0))
        ov = part.get("v_offset")  # a part of the true ẋ (q) cell i + ov only: T' = M + (ov, o, ·)
        ow = part.get("w_offset")  # a part of the true θ̇ cell j + ow only: T' = M + (·, o, ow)
        if mr not in tables:
            tables[mr] = (window_extremes(a, shape, mr, np.maximum, np.inf),
                          window_extremes(b, shape, mr, np.minimum, -np.inf))
        Wa, Wb = tables[mr]
        for u in range(U):
            A = _box_query(Wa, ml[:, u], mh[:, u], shape, mr)
            B = _box_query(Wb, ml[:, u], mh[:, u], shape, mr)
            p_ = np.maximum(A - part["s_lo"][:, u], part["c_lo"][:, u]) + x_eps
            q_ = np.minimum(B - part["s_hi"][:, u], part["c_hi"][:, u]) - x_eps
            dead_u = ~mv[:, u] | (p_ > q_)
            p_[dead_u], q_[dead_u] = np.inf, -np.inf
            p3, q3 = p_.reshape(shape), q_.reshape(shape)
            for dv in (range(-int(radius[0]), int(radius[0]) + 1) if ov is None else (int(ov),)):
                sv = dv if ov is None else 0  # the measured cell whose part holds T' ∩ (M ⊕ δ)
                for dw in (range(-int(radius[2]), int(radius[2]) + 1) if ow is None else (int(ow),)):
                    sw = dw if ow is None else 0
                    occ = _shift3(full, (dv, o, dw), False).ravel()
                    if not occ.any():
                        continue
                    pp = _shift3(p3, (sv, 0, sw), np.inf).ravel()
                    qq = _shift3(q3, (sv, 0, sw), -np.inf).ravel()
                    if fiber_aware:  # T' forbids only [a' − ε, b' + ε] \ [p, q] (its own fiber)
                        at = _shift3(oa.reshape(shape), (dv, o, dw), np.inf).ravel() - x_eps
                        bt = _shift3(ob.reshape(shape), (dv, o, dw), -np.inf).ravel() + x_eps
                        bad = (pp > qq) | (pp > bt) | (qq < at)
                        pp = np.where(bad, np.nextafter(bt, np.inf), np.where(pp > at, pp, -np.inf))
                        qq = np.where(bad, np.nextafter(at, -np.inf), np.where(qq < bt, qq, np.inf))
                    P[occ, u] = np.maximum(P[occ, u], pp[occ])
                    Q[occ, u] = np.minimum(Q[occ, u], qq[occ])
    return P, Q


def _one_interval(P: np.ndarray, Q: np.ndarray, a: np.ndarray, b: np.ndarray):
    """∪_u [P_u, Q_u] as one sound interval per row: the hull of overlapping pieces, else the
    piece that keeps most of [a, b] (rows: measured cells; a, b: the cell's own fiber)."""
    order = np.argsort(P, axis=1)
    Ps = np.take_along_axis(P, order, 1)
    Qs = np.take_along_axis(Q, order, 1)
    lo, hi = Ps[:, 0].copy(), Qs[:, 0].copy()
    best_lo, best_hi = lo.copy(), hi.copy()
    for u in range(1, P.shape[1]):
        joins = (Ps[:, u] <= hi) & (Ps[:, u] <= Qs[:, u])
        lo = np.where(joins, lo, Ps[:, u])
        hi = np.where(joins, np.maximum(hi, Qs[:, u]), Qs[:, u])
        keep = np.clip(np.minimum(hi, b) - np.maximum(lo, a), -1, None) > np.clip(
            np.minimum(best_hi, b) - np.maximum(best_lo, a), -1, None)
        best_lo = np.where(keep, lo, best_lo)
        best_hi = np.where(keep, hi, best_hi)
    return best_lo, best_hi


# --------------------------------------------------------------------------- artifact arrays

ARRAY_NAMES = ("cells_grid_lo", "cells_grid_hi", "cells_grid_shape", "cells_fiber_lo", "cells_fiber_hi",
               "cells_admissible_lo", "cells_admissible_hi")


def fiber_arrays(fs: FiberSet, plans: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The artifact arrays of a fibered cell set (docs/artifact.md, safe_set.kind = "cells");
    ``plans`` (U, H): choice u is that open-loop plan (absent: choice u is action u)."""
    empty = ~(fs.a <= fs.b)
    extra = {} if plans is None else {"cells_plans": np.asarray(plans, np.int8)}
    if fs.zmap is not None:
        extra["cells_grid_map"] = np.asarray(fs.zmap, float)
    return {**extra, "cells_grid_lo": fs.zgrid.lo, "cells_grid_hi": fs.zgrid.hi,
            "cells_grid_shape": fs.zgrid.shape.astype(np.int64),
            "cells_fiber_lo": np.where(empty, np.inf, fs.a), "cells_fiber_hi": np.where(empty, -np.inf, fs.b),
            "cells_admissible_lo": np.asarray(fs.adm_lo, float), "cells_admissible_hi": np.asarray(fs.adm_hi, float)}


def _covered(lo, hi, P, Q):
    """(N,) bool: [lo, hi] ⊆ ∪_u [P_u, Q_u] (rows of P, Q (N, U)), by a sweep over sorted pieces."""
    order = np.argsort(P, axis=1)
    Ps, Qs = np.take_along_axis(P, order, 1), np.take_along_axis(Q, order, 1)
    cov = np.asarray(lo, float).copy()  # the union covers [lo, cov] once ``started``
    started = np.zeros(cov.shape, bool)
    for u in range(P.shape[1]):
        take = (Ps[:, u] <= cov) & (Qs[:, u] >= cov)
        cov = np.where(take, Qs[:, u], cov)
        started |= take
    return started & (cov >= hi)


def fiber_set_from_arrays(arrays, noise, fiber_axis: int, radius, fiber_eps: float, n_actions: int,
                          x_limit: float, error) -> FiberSet:
    """Validate the cell arrays of an artifact and build the :class:`FiberSet`.

    Refused (``error(message)`` is raised) when shapes or dtypes are wrong, a fiber leaves the
    x limits, the radius is smaller than the noise needs, or the set is inconsistent: some
    true state of S can be measured in a cell (within ``radius``) where no action is admitted.
    """
    for name in ARRAY_NAMES:
        if name not in arrays:
            raise error(f"manifest.arrays: required array '{name}' is missing (safe_set.kind 'cells')")
    shape = np.asarray(arrays["cells_grid_shape"])
    if shape.dtype.kind not in "iu" or shape.ndim != 1:
        raise error("array 'cells_grid_shape': must be a 1-d integer array")
    try:
        g = Grid(arrays["cells_grid_lo"], arrays["cells_grid_hi"], shape)
    except Exception as exc:  # ConfigError from Grid
        raise error(f"arrays cells_grid_*: {exc}") from None
    n = g.dim + 1
    if not 0 <= fiber_axis < n or fiber_axis != 0:
        raise error(f"manifest.safe_set.fiber_axis: only axis 0 (x) is supported, got {fiber_axis}")
    Z, k = g.n_cells, n_actions
    if "cells_plans" in arrays:  # the choices are open-loop plans of actions 0..n−1, −1 padded
        pl = np.asarray(arrays["cells_plans"])
        if pl.ndim != 2 or pl.dtype.kind != "i" or pl.shape[0] < 1:
            raise error(f"array 'cells_plans': need a 2-d integer array, got {pl.shape} {pl.dtype}")
        L = (pl >= 0).sum(axis=1)
        inside = np.arange(pl.shape[1])[None, :] < L[:, None]
        if np.any(L < 1) or np.any(inside & (pl >= n_actions)) or np.any(~inside & (pl != -1)):
            raise error(f"array 'cells_plans': each row is 1..{pl.shape[1]} actions in 0..{n_actions - 1}, then -1")
        k = pl.shape[0]
    if "cells_anchor_width" in arrays:  # decisions per anchored measurement class (cells_anchored.py)
        from shieldkit.safety.cells_anchored import anchored_set_from_arrays

        fl, fh = np.asarray(arrays["cells_fiber_lo"]), np.asarray(arrays["cells_fiber_hi"])
        if np.any((fl <= fh) & ((fl < -x_limit) | (fh > x_limit))):
            raise error(f"array 'cells_fiber_lo': a fiber leaves the limits ±{x_limit}")
        return anchored_set_from_arrays(arrays, noise, radius, fiber_eps, k, g, error)
    for name, want in (("cells_fiber_lo", (Z,)), ("cells_fiber_hi", (Z,)),
                       ("cells_admissible_lo", (Z, k)), ("cells_admissible_hi", (Z, k))):
        a = arrays[name]
        if a.shape != want or a.dtype.kind != "f":
            raise error(f"array '{name}': shape {a.shape} dtype {a.dtype}, expected float {want}")
        if np.isnan(a).any():
            raise error(f"array '{name}': NaN entries")
    lo, hi = arrays["cells_fiber_lo"], arrays["cells_fiber_hi"]
    ne = lo <= hi
    if np.any(~ne & ~((lo == np.inf) & (hi == -np.inf))):
        raise error("array 'cells_fiber_lo': an empty fiber must be (+inf, -inf)")
    if np.any(ne & ((lo < -x_limit) | (hi > x_limit))):
        raise error(f"array 'cells_fiber_lo': a fiber leaves the limits ±{x_limit}")
    radius = np.asarray(radius, np.int64)
    zmap = None
    dz = np.asarray(noise, float)[1:]
    if "cells_grid_map" in arrays:  # z = map @ (ẋ, θ, θ̇): the noise maps by |map|
        zmap = np.asarray(arrays["cells_grid_map"])
        if zmap.shape != (g.dim, g.dim) or zmap.dtype.kind != "f" or not np.all(np.isfinite(zmap)):
            raise error(f"array 'cells_grid_map': need a finite float ({g.dim}, {g.dim}) matrix")
        if abs(np.linalg.det(zmap)) < 1e-9:
            raise error("array 'cells_grid_map': singular")
        dz = np.abs(zmap) @ dz
    need = np.ceil(dz / g.spacing - 1e-9).clip(0)
    if radius.shape != (g.dim,) or np.any(radius < need):
        raise error(f"manifest.safe_set.radius: {radius.tolist()} is smaller than the noise needs ({need.astype(int).tolist()})")
    P, Q = arrays["cells_admissible_lo"], arrays["cells_admissible_hi"]
    idx = g.unravel(np.flatnonzero(ne))
    tl, th = lo[ne] - fiber_eps, hi[ne] + fiber_eps
    for off in itertools.product(*[range(-int(r), int(r) + 1) for r in radius]):
        m = idx + np.asarray(off)
        on = np.all((m >= 0) & (m < g.shape), axis=1)
        if not on.all():
            raise error("array 'cells_fiber_lo': a state of S can be measured off the cell grid")
        mf = np.ravel_multi_index(tuple(m.T), tuple(g.shape))
        ok = _covered(tl, th, P[mf], Q[mf])
        if not ok.all():
            bad = int(np.flatnonzero(ne)[np.flatnonzero(~ok)[0]])
            raise error(f"array 'cells_admissible_lo': inconsistent cell set: states of S in cell {bad} can be "
                        f"measured in cell {int(mf[np.flatnonzero(~ok)[0]])}, which admits no action for them")
    return FiberSet(g, np.where(ne, lo, np.inf), np.where(ne, hi, -np.inf), P.copy(), Q.copy(), radius,
                    float(fiber_eps), zmap=None if zmap is None else zmap.copy())
