r"""Level search of the grid certificate (the "Level search" paragraph of :mod:`shieldkit.safety.certify`).

:func:`shift_reduce` is the neighbour filter (measured cell m ↔ true cells within the noise
radius), :func:`sortsearch` the exact largest level for fixed requirements, and
:class:`LevelSearch` the fixed-point iteration over c with the exact feasibility check.
"""

from __future__ import annotations

import itertools

import numpy as np


def shift_reduce(arr, shape, radius, op, fill):
    """out[m] = op over neighbours t with |t_k - m_k| <= radius_k of arr[t] (out-of-grid ignored)."""
    shape = tuple(int(s) for s in shape)
    extra = arr.shape[1:]
    a = arr.reshape(shape + extra)
    if not np.any(np.asarray(radius) > 0):
        return arr.copy()
    out = np.full(a.shape, fill, dtype=a.dtype)
    for off in itertools.product(*[range(-r, r + 1) for r in radius]):
        dst, src = [], []
        for o, n in zip(off, shape, strict=False):
            dst.append(slice(max(0, -o), n - max(0, o)))
            src.append(slice(max(0, o), n - max(0, -o)))
        dst, src = tuple(dst), tuple(src)
        out[dst] = op(out[dst], a[src])
    return out.reshape(arr.shape)


def sortsearch(g, vmin_m, c_cap):
    """Largest c <= c_cap with g[m] <= c for every m with vmin_m[m] <= c (g fixed). 0.0 if none."""
    if not c_cap > 0:
        return 0.0
    o = np.argsort(vmin_m, kind="stable")
    vs = vmin_m[o]
    G = np.maximum.accumulate(g[o])
    nxt = np.append(vs[1:], np.inf)
    upper = np.minimum(c_cap, np.nextafter(nxt, -np.inf))
    lower = np.maximum(G, vs)
    valid = (lower <= upper) & np.isfinite(lower)
    # prefix must be a real prefix: cells with equal vmin enter together
    valid &= vs < nxt
    if not valid.any():
        return 0.0
    return float(upper[valid].max())


class LevelSearch:
    """Level-search state on the full arrays (main process)."""

    def __init__(self, shape, radius, vmin_t, req, action_sets=None):
        self.shape, self.radius = shape, radius
        self.vmin_t = vmin_t
        self.req = req
        self.sets = action_sets  # None = table mode (min over actions), else (cells, k) bool
        self.vmin_m = shift_reduce(vmin_t, shape, radius, np.minimum, np.inf)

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
            cn = sortsearch(self.g(self.R(c)), self.vmin_m, c_cap)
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
