r"""Class-indexed fibered cell sets: sensor noise without a centred radius.

Why.  With noise δ the old fibered rules (:mod:`shieldkit.safety.cells_fibered`) either
inflate each measured cell by δ and ask every true cell within a *centred* radius to agree, or
ask the same of the true cells; on CartPole both are empty at δθ = δθ̇ = 0.01.  Measured here:
even the float32 rounding of ẋ (≈ 1e-7) empties the set at 60×40×40 if a decision has to hold
for the two whole cells next to a face — a decision must be judged by where the true state
can really be, not by whole neighbour cells.

**Setting.**  S = {(x, z) : z ∈ Z, a(Z) ≤ x ≤ b(Z)} over a grid of z = (ẋ, θ, θ̇) cells, x exact
as in the fibered set.  The shield sees ẑ with |ẑ − z| ≤ δ' (δ + float32 rounding; the lookup
uses δ'' = δ'(1 + 1e-9) + 1e-9).  Each z axis has a mode:

* *face classes* (needs 2δ'' < w): class 2k is "ẑ within δ'' of the face f_k" (the true state
  lies in the face box f_k ± 2δ'', in cells k − 1 and k), class 2k + 1 is "ẑ in cell k, farther
  than δ'' from its faces" (the true state lies in cell k itself): 2n + 1 classes;
* *anchored windows* (width ``m = ⌈2δ''/w⌉ + 1``): class α + m − 1 for the anchor
  α = ⌊(ẑ − δ'' − lo)/w⌋; the true cell lies in α … α + m − 1 (each with its own enclosure).

**Certificate.**  An *enclosure cell* E is a start box: a cell on anchored axes, a face box or
cell on face axes.  I_u(E) is the x range from which choice u (an action or open-loop plan)
keeps every start in E in S and every step in the limits; the states E can hold have x in the
fiber hull H(E) of the true cells E meets, so the *forbidden* pieces are H(E) \ I_u(E).  Class c
admits u for x̂ ∈ [P_u(c), Q_u(c)], one interval that avoids every forbidden piece of every E
of c (grown by ε, the x error).  A true cell T keeps the x that every class it can be measured
in admits for some u (∪_u [P_u, Q_u] taken as one interval, shrunk by ε).  Endpoints live on a
lattice of step ``quantum``, so the iteration ends; at the fixed point, by induction, a true
state of S is measured in a class that admits some u for x̂, and every admitted u keeps it in S.

**Cost.**  "max a / min b over a successor's index box" is an O(1) sparse-table (range
max/min) query: ⌊log₂ reach⌋ + 1 layers per axis of int16 fiber indices, 8 gathers per box
whose flat indices are computed once.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from shieldkit.safety.cells_fibered import FiberSet, _covered, _one_interval, fiber_arrays
from shieldkit.safety.grid import Grid

#: int16 fiber index of an empty fiber (a = +EMPTY, b = −EMPTY)
EMPTY = 32767
#: relative slack of the runtime anchor arithmetic (δ'' = δ' (1 + SLACK) + SLACK ≫ float error)
SLACK = 1e-9


def anchor_width(delta, spacing) -> np.ndarray:
    """(d,) int ``m = ⌈2δ/w⌉ + 1``: cells an interval of width 2δ can meet."""
    return (np.ceil(2 * np.asarray(delta, float) / np.asarray(spacing, float) - 1e-12) + 1).astype(np.int64)


def runtime_delta(delta) -> np.ndarray:
    """δ'' used by the anchor lookup: δ' plus a slack far above the float error of x̂ − δ''."""
    d = np.asarray(delta, float)
    return d * (1 + SLACK) + SLACK


# --------------------------------------------------------------------------- range max / min


def sparse_table(v: np.ndarray, reach, fn, fill) -> tuple[np.ndarray, tuple]:
    """Range-``fn`` table of a 3-d array: T[(p0, p1, p2), i] = fn over the box i + [0, 2^p)
    (``fill`` off the array), p_k ≤ ⌊log₂ reach_k⌋.  Returns (table (layers, n), levels)."""
    levels = tuple(int(np.floor(np.log2(max(int(r), 1)))) + 1 for r in reach)
    layers = [v]
    for axis, L in enumerate(levels):
        nxt = []
        for base in layers:
            cur = base
            nxt.append(cur)
            for p in range(1, L):
                s = 1 << (p - 1)
                sh = np.full_like(cur, fill)
                src = [slice(None)] * 3
                dst = [slice(None)] * 3
                src[axis], dst[axis] = slice(s, None), slice(0, cur.shape[axis] - s)
                sh[tuple(dst)] = cur[tuple(src)]
                cur = fn(cur, sh)
                nxt.append(cur)
        layers = nxt
    return np.stack([w.ravel() for w in layers]), levels


def sparse_index(levels, lo: np.ndarray, hi: np.ndarray, shape) -> np.ndarray:
    """(8, N) flat indices into a raveled :func:`sparse_table` of the 8 overlapping power-of-two
    boxes that cover the inclusive index boxes [lo, hi] (N, 3) (boxes fixed: computed once)."""
    e = hi - lo + 1
    p = np.floor(np.log2(np.maximum(e, 1))).astype(np.int64)
    combo = (p[:, 0] * levels[1] + p[:, 1]) * levels[2] + p[:, 2]
    far = hi - (1 << p) + 1
    n = int(np.prod(shape))
    out = np.empty((8, lo.shape[0]), np.int64)
    for j, corner in enumerate(itertools.product((0, 1), repeat=3)):
        idx = [far[:, k] if c else lo[:, k] for k, c in enumerate(corner)]
        out[j] = combo * n + np.ravel_multi_index(tuple(idx), tuple(shape))
    return out.astype(np.int32) if out.max(initial=0) < 2**31 - 1 else out


def sparse_query(T: np.ndarray, levels, lo: np.ndarray, hi: np.ndarray, shape, fn) -> np.ndarray:
    """``fn`` over inclusive index boxes [lo, hi] (N, 3), extents ≤ the table's reach."""
    return fn.reduce(np.take(T.ravel(), sparse_index(levels, lo, hi, shape)), axis=0)


# --------------------------------------------------------------------------- windows


def grow(v: np.ndarray, m, fn, fill) -> np.ndarray:
    """Cells → classes: out[c] = fn of v over c − m + 1 … c per axis (shape n + m − 1)."""
    out = v
    for axis, mk in enumerate(m):
        mk = int(mk)
        if mk == 1:
            continue
        pad = [(0, 0)] * out.ndim
        pad[axis] = (mk - 1, mk - 1)
        P = np.pad(out, pad, constant_values=fill)
        n = out.shape[axis] + mk - 1
        acc = np.take(P, np.arange(n), axis=axis)
        for s in range(1, mk):
            acc = fn(acc, np.take(P, np.arange(s, s + n), axis=axis))
        out = acc
    return out


def shrink(vc: np.ndarray, m, fn) -> np.ndarray:
    """Classes → cells: out[T] = fn of vc over the classes T … T + m − 1 per axis."""
    out = vc
    for axis, mk in enumerate(m):
        mk = int(mk)
        if mk == 1:
            continue
        n = out.shape[axis] - mk + 1
        acc = np.take(out, np.arange(n), axis=axis)
        for s in range(1, mk):
            acc = fn(acc, np.take(out, np.arange(s, s + n), axis=axis))
        out = acc
    return out


def expand_faces(v: np.ndarray, axis: int, fn, fill) -> np.ndarray:
    """Cells → face classes along ``axis`` (n → 2n + 1): class 2k + 1 is cell k, class 2k the
    face between cells k − 1 and k (``fn`` of both, ``fill`` off the grid)."""
    v = np.moveaxis(v, axis, 0)
    out = np.empty((2 * v.shape[0] + 1,) + v.shape[1:], v.dtype)
    out[1::2] = v
    pad = np.full((1,) + v.shape[1:], fill, v.dtype)
    out[0::2] = fn(np.concatenate([pad, v]), np.concatenate([v, pad]))
    return np.moveaxis(out, 0, axis)


def collapse_faces(vc: np.ndarray, axis: int, fn) -> np.ndarray:
    """Face classes → cells along ``axis`` (2n + 1 → n): cell k is seen in classes 2k … 2k + 2."""
    v = np.moveaxis(vc, axis, 0)
    out = fn(fn(v[0:-1:2], v[1::2]), v[2::2])
    return np.moveaxis(out, 0, axis)


# --------------------------------------------------------------------------- the set


@dataclass(frozen=True, kw_only=True)  # its fields by name: a new FiberSet field cannot shift them
class AnchoredSet(FiberSet):
    """A fibered cell set whose decision table is indexed by measurement classes.

    Extra attributes: ``width`` (3,) int m_k (anchored axes; 1 elsewhere), ``face`` (3,) bool
    (face axes), ``delta`` (3,) δ'' of the lookup; ``adm_lo``/``adm_hi`` are (classes, U).
    """

    width: np.ndarray | None = None
    delta: np.ndarray | None = None
    face: np.ndarray | None = None

    @property
    def class_shape(self) -> tuple:
        return class_shape(self.zgrid.shape, self.width, self.face)

    def classes(self, measured_z: np.ndarray) -> np.ndarray:
        """(N,) flat class index of measured z (N, 3); −1 where no true state of the grid can
        be measured so (or NaN)."""
        g = self.zgrid
        z = np.atleast_2d(np.asarray(measured_z, float))
        face = np.asarray(self.face, bool)
        with np.errstate(invalid="ignore"):
            # anchored: α = ⌊(ẑ − δ'' − lo)/w⌋, class α + m − 1
            ca = np.floor((z - self.delta - g.lo) / g.spacing) + (self.width - 1)
            # face: the nearest face k within δ'' → class 2k, else the cell c → class 2c + 1
            k = np.rint((z - g.lo) / g.spacing)
            near = np.abs(z - (g.lo + k * g.spacing)) <= self.delta
            cf = np.where(near, 2 * k, 2 * np.floor((z - g.lo) / g.spacing) + 1)
        c = np.where(face, cf, ca)
        cs = np.asarray(self.class_shape)
        ok = np.all(np.isfinite(c) & (c >= 0) & (c < cs), axis=1)
        ci = np.where(ok[:, None], c, 0).astype(np.int64)
        return np.where(ok, np.ravel_multi_index(tuple(ci.T), self.class_shape), -1)

    def admissible(self, measured: np.ndarray) -> np.ndarray:
        """(N, U) bool: choices admitted at measured states (N, 4)."""
        s = np.atleast_2d(np.asarray(measured, float))
        c = self.classes(s[:, 1:])
        cc = np.maximum(c, 0)
        x = s[:, :1]
        ok = (c >= 0) & np.isfinite(s).all(axis=1)
        return ok[:, None] & (self.adm_lo[cc] <= x) & (x <= self.adm_hi[cc])


def class_shape(shape, width, face) -> tuple:
    """Decision classes per axis: 2n + 1 on face axes, n + m − 1 on anchored ones."""
    return tuple(int(2 * n + 1 if f else n + m - 1) for n, m, f in zip(shape, width, face, strict=True))


def enclosure_starts(zgrid: Grid, face, delta) -> list:
    """Per z axis the start intervals (lo, hi) of the enclosure cells: the cells on anchored
    axes; on face axes class 2k the face box f_k ± 2δ'' (within the grid) and 2k + 1 cell k."""
    out = []
    for k in range(3):
        e = zgrid.lo[k] + np.arange(zgrid.shape[k] + 1) * zgrid.spacing[k]
        if not face[k]:
            out.append((e[:-1], e[1:]))
            continue
        lo = np.empty(2 * e.size - 1)
        hi = np.empty_like(lo)
        lo[0::2] = np.maximum(e - 2 * delta[k], zgrid.lo[k])
        hi[0::2] = np.minimum(e + 2 * delta[k], zgrid.hi[k])
        lo[1::2], hi[1::2] = e[:-1], e[1:]
        out.append((lo, hi))
    return out


def fiber_values(k: np.ndarray, quantum: float, x_limit: float) -> np.ndarray:
    """Fiber end values of int lattice indices (±EMPTY map to ±inf), clipped to ±x_limit."""
    v = np.clip(k.astype(float) * quantum, -x_limit, x_limit)
    return np.where(k >= EMPTY, np.inf, np.where(k <= -EMPTY, -np.inf, v))


def _to_enclosure(v, face, fn, fill):
    for axis in range(3):
        if face[axis]:
            v = expand_faces(v, axis, fn, fill)
    return v


def _to_cells(vc, m, face, fn):
    out = shrink(vc, m, fn)  # m = 1 on face axes: untouched there
    for axis in range(3):
        if face[axis]:
            out = collapse_faces(out, axis, fn)
    return out


def _pieces(ha, hb, L, H, bad, hull_empty):
    """The forbidden x pieces [p, q] (closed; NaN: none) of each enclosure cell for one choice:
    below I_u = [L, H] within the hull [ha, hb], above it, or all of the hull where u is bad."""
    ok = ~hull_empty & ~bad
    nan = np.full_like(ha, np.nan)
    lower = (np.where(ok & (L > ha), ha, nan), np.where(ok & (L > ha), np.nextafter(L, -np.inf), nan))
    upper = (np.where(ok & (H < hb), np.nextafter(H, np.inf), nan), np.where(ok & (H < hb), hb, nan))
    whole = (np.where(bad, ha, nan), np.where(bad, hb, nan))
    return lower, upper, whole


def _admitted(ha, hb, L, H, bad, hull_empty, es, cs, m, ref, ca, cb, x_eps):
    """[P, Q] per class for one choice: one x̂ interval that avoids every forbidden piece (grown
    by ε) of every enclosure cell of the class.  Two sound candidates, the one covering more
    of the class hull [ca, cb] kept: the *typed* one (every lower piece below P, every upper
    piece above Q) and the gap around the hull's midpoint ``ref`` (a piece below ``ref`` bounds
    P, one above bounds Q, one across it leaves nothing) — the latter keeps a cell whose whole
    fiber lies far from the others' from cutting their x range."""
    pieces = _pieces(ha, hb, L, H, bad, hull_empty)
    Pt = np.full(cs, -np.inf)
    Qt = np.full(cs, np.inf)
    Pr = np.full(cs, -np.inf)
    Qr = np.full(cs, np.inf)
    block = np.zeros(cs, bool)
    offsets = itertools.product(*[range(int(mk)) for mk in m])
    for off in offsets:  # enclosure cell E = c − off of class c (anchored axes; 0 on face axes)
        sl = tuple(slice(o, o + n) for o, n in zip(off, es, strict=True))
        for kind, (p, q) in enumerate(pieces):
            pc = np.full(cs, np.nan)
            qc = np.full(cs, np.nan)
            pc[sl], qc[sl] = p.reshape(es), q.reshape(es)
            has = ~np.isnan(pc)
            if kind != 1:  # lower or whole piece: bounds P from above its top (typed rule)
                Pt = np.where(has, np.maximum(Pt, np.nextafter(qc, np.inf)), Pt)
            if kind != 0:  # upper or whole piece: bounds Q below its bottom
                Qt = np.where(has, np.minimum(Qt, np.nextafter(pc, -np.inf)), Qt)
            below, above = has & (qc < ref), has & (pc > ref)
            Pr = np.where(below, np.maximum(Pr, np.nextafter(qc, np.inf)), Pr)
            Qr = np.where(above, np.minimum(Qr, np.nextafter(pc, -np.inf)), Qr)
            block |= has & ~below & ~above
    Pr, Qr = np.where(block, np.inf, Pr), np.where(block, -np.inf, Qr)
    a3, b3 = ca.reshape(cs), cb.reshape(cs)
    cover_t = np.minimum(Qt, b3) - np.maximum(Pt, a3)
    cover_r = np.minimum(Qr, b3) - np.maximum(Pr, a3)
    use_r = cover_r > cover_t
    P = np.where(use_r, Pr, Pt).ravel() + x_eps
    Q = np.where(use_r, Qr, Qt).ravel() - x_eps
    return P, Q


def anchored_fixed_point(zgrid: Grid, succ: dict, width, face=(False, False, False), x_limit: float = 2.4,
                         x_eps: float = 0.0, quantum: float = 1e-3, delta=None, max_iter: int = 20_000,
                         progress=None, snapshot=None) -> AnchoredSet:
    """Greatest fixed point of the class-indexed fibered abstraction (module docstring).

    Args:
        zgrid: (ẋ, θ, θ̇) grid.
        succ: :func:`shieldkit.safety.cell_enclosures.cartpole_fiber_successors` output over
            the enclosure cells (``starts`` = :func:`enclosure_starts`): the cells on anchored
            axes, the 2n + 1 face boxes and cells on face axes.
        width: (3,) int m_k ≥ 1 (1 on face axes); face: (3,) bool.
        x_eps: bound on |x̂ − x|; quantum: lattice step of the fiber ends (m);
        delta: (3,) δ'' of the runtime lookup (stored in the result).
        progress: optional ``progress(iteration, nonempty_cells, changed_cells)``;
        snapshot: optional ``snapshot(iteration, ka, kb)`` with the int16 fiber lattice indices
            (to see where a collapse starts).
    """
    t0 = time.perf_counter()
    m = np.asarray(width, np.int64)
    face = np.asarray(face, bool)
    if np.any(m < 1) or np.any(face & (m != 1)):
        raise ValueError(f"width {m.tolist()} / face {face.tolist()}: need m >= 1, and m = 1 on face axes")
    if round(x_limit / quantum) >= EMPTY:
        raise ValueError(f"quantum: x_limit / quantum = {x_limit / quantum:g} must stay below {EMPTY}")
    if delta is not None and np.any(face & (2 * np.asarray(delta, float) >= zgrid.spacing)):
        raise ValueError(f"face: face classes need 2δ'' < w on their axes (δ'' = {np.asarray(delta).tolist()}, "
                         f"w = {zgrid.spacing.tolist()})")
    shape = tuple(int(s) for s in zgrid.shape)
    es = tuple(int(2 * n + 1) if f else int(n) for n, f in zip(shape, face, strict=True))
    n = int(np.prod(shape))
    U = succ["valid"].shape[1]
    if succ["valid"].shape[0] != int(np.prod(es)):
        raise ValueError(f"succ: {succ['valid'].shape[0]} enclosure cells, expected {int(np.prod(es))} ({es})")
    valid = succ["valid"]
    zlo = succ["zlo"].astype(np.int64)
    zhi = np.where(valid[..., None], succ["zhi"], succ["zlo"]).astype(np.int64)
    reach = tuple(int(v) for v in (zhi - zlo).max(axis=(0, 1)) + 1)
    kmax = int(np.floor(x_limit / quantum + 1e-9))
    ka = np.full(n, -kmax, np.int16)
    kb = np.full(n, kmax, np.int16)
    history = []
    lev = tuple(int(np.floor(np.log2(max(int(v), 1)))) + 1 for v in reach)
    gidx = [sparse_index(lev, zlo[:, u], zhi[:, u], shape) for u in range(U)]
    del zlo, zhi
    cs = class_shape(shape, m, face)
    for it in range(1, max_iter + 1):
        Ta, lev = sparse_table(ka.reshape(shape), reach, np.maximum, np.int16(EMPTY))
        Tb, _ = sparse_table(kb.reshape(shape), reach, np.minimum, np.int16(-EMPTY))
        # fiber hull of the true cells an enclosure cell meets (two at a face box)
        ha = fiber_values(_to_enclosure(ka.reshape(shape), face, np.minimum, EMPTY).ravel(), quantum, x_limit)
        hb = fiber_values(_to_enclosure(kb.reshape(shape), face, np.maximum, -EMPTY).ravel(), quantum, x_limit)
        hull_empty = ~(ha <= hb)
        nc = int(np.prod(cs))
        P = np.empty((nc, U))
        Q = np.empty((nc, U))
        ca = grow(ha.reshape(es), m, np.minimum, np.inf).ravel()
        cb = grow(hb.reshape(es), m, np.maximum, -np.inf).ravel()
        ref = np.where(np.isfinite(ca) & np.isfinite(cb), 0.5 * (ca + cb), 0.0).reshape(cs)
        for u in range(U):
            A = fiber_values(np.take(Ta.ravel(), gidx[u]).max(axis=0), quantum, x_limit)
            B = fiber_values(np.take(Tb.ravel(), gidx[u]).min(axis=0), quantum, x_limit)
            with np.errstate(invalid="ignore"):
                L = np.maximum(_up(A - succ["s_lo"][:, u]), succ["c_lo"][:, u])
                H = np.minimum(_down(B - succ["s_hi"][:, u]), succ["c_hi"][:, u])
            bad = ~hull_empty & (~valid[:, u] | ~(L <= H) | ~(np.maximum(L, ha) <= np.minimum(H, hb)))
            P[:, u], Q[:, u] = _admitted(ha, hb, L, H, bad, hull_empty, es, cs, m, ref, ca, cb, x_eps)
        lo_m, hi_m = _one_interval(P, Q, ca, cb)
        lo_m, hi_m = lo_m + x_eps, hi_m - x_eps
        # every class a true cell can be measured in must admit its x
        lo_t = _to_cells(lo_m.reshape(cs), m, face, np.maximum).ravel()
        hi_t = _to_cells(hi_m.reshape(cs), m, face, np.minimum).ravel()
        with np.errstate(invalid="ignore"):
            na = np.ceil(np.clip(lo_t, -1e4, 1e4) / quantum - 1e-9)
            nb = np.floor(np.clip(hi_t, -1e4, 1e4) / quantum + 1e-9)
        # the lattice value k·q must itself satisfy the bound (guard the ±1e-9 of the rounding)
        na = np.where(na * quantum < lo_t, na + 1, na)
        nb = np.where(nb * quantum > hi_t, nb - 1, nb)
        na = np.maximum(ka, np.clip(na, -EMPTY, EMPTY)).astype(np.int16)
        nb = np.minimum(kb, np.clip(nb, -EMPTY, EMPTY)).astype(np.int16)
        dead = na > nb
        na[dead], nb[dead] = EMPTY, -EMPTY
        changed = int(((na != ka) | (nb != kb)).sum())
        ka, kb = na, nb
        history.append(int((ka <= kb).sum()))
        if progress is not None:
            progress(it, history[-1], changed)
        if snapshot is not None:
            snapshot(it, ka, kb)
        if changed == 0:
            break
    a, b = fiber_values(ka, quantum, x_limit), fiber_values(kb, quantum, x_limit)
    # not converged: the tables were computed for fibers that have moved since (unsound)
    stats = {"converged": changed == 0, "reach": list(reach), "iterations": it, "seconds": time.perf_counter() - t0,
             "nonempty_history": history[-5:], "classes": nc, "enclosure_cells": int(np.prod(es))}
    d = np.zeros(3) if delta is None else np.asarray(delta, float)
    return AnchoredSet(zgrid, a, b, P, Q, np.zeros(3, np.int64), float(x_eps), stats, width=m, delta=d, face=face)


def _up(v):
    return v + 1e-12 * np.abs(v) + 1e-15


def _down(v):
    return v - 1e-12 * np.abs(v) - 1e-15


# --------------------------------------------------------------------------- artifact arrays


def anchored_arrays(s: AnchoredSet, plans=None) -> dict[str, np.ndarray]:
    """The artifact arrays: the fibered ones plus ``cells_anchor_width`` (3,) int m_k,
    ``cells_anchor_face`` (3,) int 0/1 and ``cells_anchor_delta`` (3,) float δ'' of the lookup;
    the admissible tables are per class (C order over :func:`class_shape`)."""
    out = fiber_arrays(s, plans)
    out["cells_anchor_width"] = np.asarray(s.width, np.int64)
    out["cells_anchor_face"] = np.asarray(s.face, np.int64)
    out["cells_anchor_delta"] = np.asarray(s.delta, float)
    return out


def anchored_set_from_arrays(arrays, noise, radius, fiber_eps: float, k: int, g: Grid, error) -> AnchoredSet:
    """Validate the class arrays (shapes; δ'' against the noise plus float32 rounding; window
    widths and face conditions; and that every true state of S is measured only in classes that
    admit a choice for it) and build the :class:`AnchoredSet`.  ``radius`` is unused here."""
    from shieldkit.safety.cell_enclosures import observation_noise

    m = np.asarray(arrays["cells_anchor_width"])
    d = np.asarray(arrays.get("cells_anchor_delta", np.zeros(0)))
    f = np.asarray(arrays.get("cells_anchor_face", np.zeros(0)))
    if m.shape != (g.dim,) or m.dtype.kind not in "iu" or np.any(m < 1):
        raise error(f"array 'cells_anchor_width': need {g.dim} integers >= 1, got {m.tolist()}")
    if f.shape != (g.dim,) or f.dtype.kind not in "iub" or np.any((f != 0) & (f != 1)):
        raise error(f"array 'cells_anchor_face': need {g.dim} entries 0/1")
    if d.shape != (g.dim,) or d.dtype.kind != "f" or not np.all(np.isfinite(d)):
        raise error(f"array 'cells_anchor_delta': need {g.dim} finite floats")
    face = f.astype(bool)
    g4 = Grid(np.r_[-1.0, g.lo], np.r_[1.0, g.hi], np.r_[1, g.shape])
    need = observation_noise(np.asarray(noise, float), g4)[1:]
    if np.any(d < need):
        raise error(f"array 'cells_anchor_delta': {d.tolist()} smaller than the noise needs ({need.tolist()})")
    if np.any(~face & (m < anchor_width(d, g.spacing))):
        raise error(f"array 'cells_anchor_width': {m.tolist()} narrower than 2δ''/w + 1 on an anchored axis")
    if np.any(face & ((m != 1) | (2 * d >= g.spacing))):
        raise error("array 'cells_anchor_face': a face axis needs width 1 and 2δ'' < w")
    cs = class_shape(g.shape, m, face)
    nc = int(np.prod(cs))
    for name, want in (("cells_fiber_lo", (g.n_cells,)), ("cells_fiber_hi", (g.n_cells,)),
                       ("cells_admissible_lo", (nc, k)), ("cells_admissible_hi", (nc, k))):
        a = arrays[name]
        if a.shape != want or a.dtype.kind != "f" or np.isnan(a).any():
            raise error(f"array '{name}': shape {a.shape} dtype {a.dtype}, expected float {want} without NaN")
    lo, hi = arrays["cells_fiber_lo"], arrays["cells_fiber_hi"]
    ne = lo <= hi
    if np.any(~ne & ~((lo == np.inf) & (hi == -np.inf))):
        raise error("array 'cells_fiber_lo': an empty fiber must be (+inf, -inf)")
    Pa, Qa = arrays["cells_admissible_lo"], arrays["cells_admissible_hi"]
    idx = g.unravel(np.flatnonzero(ne))
    tl, th = lo[ne] - fiber_eps, hi[ne] + fiber_eps
    base = np.where(face, 2 * idx, idx)  # a true cell t is seen in classes 2t … 2t + 2 (face), t … t + m − 1
    for off in itertools.product(*[range(3) if fk else range(int(mk)) for fk, mk in zip(face, m, strict=True)]):
        cf = np.ravel_multi_index(tuple((base + np.asarray(off)).T), cs)
        ok = _covered(tl, th, Pa[cf], Qa[cf])
        if not ok.all():
            i = np.flatnonzero(~ok)[0]
            raise error(f"array 'cells_admissible_lo': inconsistent cell set: states of S in cell "
                        f"{int(np.flatnonzero(ne)[i])} can be measured in class {int(cf[i])}, which admits none")
    return AnchoredSet(g, np.where(ne, lo, np.inf), np.where(ne, hi, -np.inf), Pa.copy(), Qa.copy(),
                       np.zeros(g.dim, np.int64), float(fiber_eps), {}, width=m.astype(np.int64), delta=d.copy(),
                       face=face)
