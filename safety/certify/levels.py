r"""Level search of the grid certificate (the "Level search" paragraph of :mod:`shieldkit.safety.certify`).

:func:`shift_reduce` is the neighbour filter (measured cell m ↔ true cells within the noise
radius), :func:`sortsearch` the exact largest level for fixed requirements, and
:class:`LevelSearch` the fixed-point iteration over c with the exact feasibility check.
"""

from __future__ import annotations

import itertools

import numpy as np

#: (op, fill) pairs where fill is op's identity: the box neighbourhood then factors into one
#: pass per axis (Σ (2 r_k + 1) shifted ops instead of Π (2 r_k + 1); same values)
_IDENTITY = ((np.maximum, -np.inf), (np.minimum, np.inf), (np.logical_or, False), (np.logical_and, True))


def _is_identity(op, fill) -> bool:
    return any(op is o and fill == f for o, f in _IDENTITY)


def shift_reduce(arr, shape, radius, op, fill):
    """out[m] = op over neighbours t with |t_k - m_k| <= radius_k of arr[t] (out-of-grid ignored)."""
    shape = tuple(int(s) for s in shape)
    extra = arr.shape[1:]
    a = arr.reshape(shape + extra)
    if not np.any(np.asarray(radius) > 0):
        return arr.copy()
    if _is_identity(op, fill):
        return _separable(a, shape, radius, op).reshape(arr.shape)
    out = np.full(a.shape, fill, dtype=a.dtype)
    for off in itertools.product(*[range(-r, r + 1) for r in radius]):
        dst, src = [], []
        for o, n in zip(off, shape, strict=False):
            dst.append(slice(max(0, -o), n - max(0, o)))
            src.append(slice(max(0, o), n - max(0, -o)))
        dst, src = tuple(dst), tuple(src)
        out[dst] = op(out[dst], a[src])
    return out.reshape(arr.shape)


def _separable(a, shape, radius, op):
    """The box neighbourhood reduction axis by axis (op associative, commutative, idempotent)."""
    for ax, r in enumerate(radius):
        n = shape[ax]
        if r <= 0 or n < 2:
            continue
        out = a.copy()
        for o in range(1, min(int(r), n - 1) + 1):
            lo = [slice(None)] * a.ndim
            hi = [slice(None)] * a.ndim
            lo[ax], hi[ax] = slice(0, n - o), slice(o, n)
            lo, hi = tuple(lo), tuple(hi)
            out[lo] = op(out[lo], a[hi])  # neighbour at +o
            out[hi] = op(out[hi], a[lo])  # neighbour at -o
        a = out
    return a


def sortsearch(g, vmin_m, c_cap, order=None):
    """Largest c <= c_cap with g[m] <= c for every m with vmin_m[m] <= c (g fixed). 0.0 if none.

    ``order``: optional (o, vs, nxt) of :func:`_vmin_order` (vmin_m's stable sort, reused by
    :class:`LevelSearch` across its iterations; the same floats as sorting again).
    """
    if not c_cap > 0:
        return 0.0
    o, vs, nxt = _vmin_order(vmin_m) if order is None else order
    G = np.maximum.accumulate(g[o])
    upper = np.minimum(c_cap, np.nextafter(nxt, -np.inf))
    lower = np.maximum(G, vs)
    valid = (lower <= upper) & np.isfinite(lower)
    # prefix must be a real prefix: cells with equal vmin enter together
    valid &= vs < nxt
    if not valid.any():
        return 0.0
    return float(upper[valid].max())


def _vmin_order(vmin_m):
    """(stable argsort o, sorted values vs, the next sorted value or inf) of vmin_m."""
    o = np.argsort(vmin_m, kind="stable")
    vs = vmin_m[o]
    return o, vs, np.append(vs[1:], np.inf)


class LevelSearch:
    """Level-search state on the full arrays (main process)."""

    def __init__(self, shape, radius, vmin_t, req, action_sets=None):
        self.shape, self.radius = shape, radius
        self.vmin_t = vmin_t
        self.req = req
        self.sets = action_sets  # None = table mode (min over actions), else (cells, k) bool
        self.vmin_m = shift_reduce(vmin_t, shape, radius, np.minimum, np.inf)
        self._order = None

    @property
    def order(self):
        """vmin_m's sort (computed once: the search calls :func:`sortsearch` up to 12 times)."""
        if self._order is None:
            self._order = _vmin_order(self.vmin_m)
        return self._order

    def R(self, c):
        masked = np.where((self.vmin_t <= c)[:, None], self.req, -np.inf)
        return shift_reduce(masked, self.shape, self.radius, np.maximum, -np.inf)

    def g(self, R):
        if self.sets is None:
            return R.min(axis=1)
        return np.where(self.sets, R, -np.inf).max(axis=1)

    def feasible(self, c, c_cap):
        if c > c_cap:
            return False
        gg = self.g(self.R(c))
        need = self.vmin_m <= c
        return bool(np.all(gg[need] <= c))

    def search(self, c_cap, max_iter=12):
        best, c = 0.0, c_cap
        for _ in range(max_iter):
            cn = sortsearch(self.g(self.R(c)), self.vmin_m, c_cap, self.order)
            if cn <= c:
                verified = True
            else:
                verified = self.feasible(cn, c_cap)
            if not verified:
                break
            if cn > best:
                best = cn
            if cn == c:
                break
            c = cn
        return best
