r"""A tabulated, still rigorous, enclosure of the GP band for the plan certificate's many small boxes.

The plan certificate asks :func:`~shieldkit.safety.gp_enclosure.band_upper` for ``|μ| + βσ`` over
one box per node and step — millions of boxes, ~22 µs each at n_train = 400.  The band's features
(θ, θ̇, u, sgn ẋ) take a box to a rectangle in (θ, θ̇) at a point force and a finite set of signs,
so the bound can be read from a table:

* **Table.**  Edges ``E_θ`` (``n_theta + 1``) and ``E_θ̇`` (``n_theta_dot + 1``) over a region,
  and for each tabulated force ``u`` and sign ``s ∈ {−1, 0, +1}`` the rigorous bound
  ``T[u, s, i, j] = band_upper`` over the cell ``[E_θ[i], E_θ[i+1]] × [E_θ̇[j], E_θ̇[j+1]]``
  (the very float edges), with ẋ fixed to a value of sign ``s``.
* **Query.**  For a box with ``θ ∈ [a, b]``, ``θ̇ ∈ [c, d]``: ``i0`` = the last edge ``≤ a``,
  ``i1`` = the first edge ``≥ b`` (exact float comparisons, ``np.searchsorted``), likewise
  ``j0, j1``; the cells ``i0 .. i1 − 1`` × ``j0 .. j1 − 1`` cover the box, so the maximum of ``T``
  over them and over the box's attained signs bounds ``|μ| + βσ`` at every point of the box.
* **Fallback.**  A box outside the region, with a force that is not tabulated, with a force
  interval, or covering more than ``max_cells`` cells per dimension, goes to ``band_upper``
  itself.  So the result is sound for every box; the table only changes the cost (and loosens the
  bound by at most the variation of the band over one cell, measured in the tests).

The table needs features ⊆ (θ, θ̇, u, sgn ẋ) (raw x and ẋ are not features, so they do not
enter); other bands always take the direct path.  :func:`tabulated_band_upper` builds the table
lazily, once per band object (and once per worker process), over the training data's θ, θ̇
range widened by ``widen``: one table over the distinct training forces when there are at most 4,
else one per queried point force (up to ``MAX_FORCE_TABLES``; the shipped band is trained on
±10 N and continuous forces, and the plan certificate queries ±10 N only: its GP-band run took
2.3× longer before these per-force tables, as every box took the direct path).
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.gp_band import GPBand
from shieldkit.safety.gp_features import SIGN_X_DOT
from shieldkit.safety.interval_core import _dn, _up

__all__ = ["BandTable", "build_table", "tabulated_band_interval", "tabulated_band_upper"]

_TABLE_FEATURES = {2, 3, 4, SIGN_X_DOT}


class BandTable:
    """``T`` (n_force, 3, n_theta, n_theta_dot, channels) over the edges; signs in the order (−1, 0, +1);
    a lookup returns each channel's maximum over the cells and signs that cover a box.

    Range maxima come from a 2-D sparse table: ``S[kx][ky][..., i, j]`` = max of ``T`` over the
    ``2^kx × 2^ky`` cells from ``(i, j)``; a query range is covered by four (overlapping) such
    blocks, so its maximum is exact (max is idempotent).
    """

    def __init__(self, forces, e_theta, e_theta_dot, T, max_cells: int, force_free: bool = False):
        self.forces = np.asarray(forces, float)
        self.force_free = bool(force_free)  # u is not a feature: one table serves every force
        self.e_theta, self.e_theta_dot = np.asarray(e_theta, float), np.asarray(e_theta_dot, float)
        self.T = np.asarray(T, float)
        self.max_cells = int(max_cells)
        self._build_sparse()

    def __getstate__(self):  # the sparse table is 16x T: rebuilt after unpickling (worker processes)
        return {k: v for k, v in self.__dict__.items() if k != "S"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._build_sparse()

    def _build_sparse(self) -> None:
        levels = int(np.floor(np.log2(max(self.max_cells, 1)))) + 1
        self.S = []
        rows = [self.T]
        for _ in range(1, levels):  # doubling along θ: S_k[i] = max(S_{k−1}[i], S_{k−1}[i + 2^{k−1}])
            prev, h = rows[-1], 2 ** (len(rows) - 1)
            nxt = prev.copy()
            nxt[..., :-h, :, :] = np.maximum(prev[..., :-h, :, :], prev[..., h:, :, :])
            rows.append(nxt)
        for r in rows:
            cols = [r]
            for _ in range(1, levels):
                prev, h = cols[-1], 2 ** (len(cols) - 1)
                nxt = prev.copy()
                nxt[..., :-h, :] = np.maximum(prev[..., :-h, :], prev[..., h:, :])
                cols.append(nxt)
            self.S.append(cols)

    def lookup(self, lo, hi, force) -> tuple[np.ndarray, np.ndarray]:
        """(n, channels) maxima from the table and the (n,) mask of the boxes it serves (the rest: NaN)."""
        n, d = lo.shape[0], self.T.shape[-1]
        out = np.full((n, d), np.nan)
        fi = np.array([0]) if self.force_free else np.flatnonzero(self.forces == force)
        if fi.size == 0:
            return out, np.zeros(n, bool)
        f = int(fi[0])
        et, ed = self.e_theta, self.e_theta_dot
        i0 = np.searchsorted(et, lo[:, 2], "right") - 1  # et[i0] <= θ_lo
        i1 = np.searchsorted(et, hi[:, 2], "left")  # et[i1] >= θ_hi
        j0 = np.searchsorted(ed, lo[:, 3], "right") - 1
        j1 = np.searchsorted(ed, hi[:, 3], "left")
        # a point range on an edge (i1 == i0: θ_lo = θ_hi = et[i0]) is in cell i0
        i1 = np.maximum(i1, i0 + 1)
        j1 = np.maximum(j1, j0 + 1)
        ok = (i0 >= 0) & (i1 <= et.size - 1) & (j0 >= 0) & (j1 <= ed.size - 1)
        ok &= (i1 - i0 <= self.max_cells) & (j1 - j0 <= self.max_cells)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return out, ok
        a0, a1, b0, b1 = i0[idx], i1[idx], j0[idx], j1[idx]
        kx = np.floor(np.log2(a1 - a0)).astype(int)  # 2^kx <= length < 2^(kx+1)
        ky = np.floor(np.log2(b1 - b0)).astype(int)
        xd_lo, xd_hi = lo[idx, 1], hi[idx, 1]
        attained = (xd_lo < 0, (xd_lo <= 0) & (xd_hi >= 0), xd_hi > 0)
        best = np.full((idx.size, d), -np.inf)
        for gx in np.unique(kx):
            for gy in np.unique(ky[kx == gx]):
                g = np.flatnonzero((kx == gx) & (ky == gy))
                Sg = self.S[gx][gy][f]  # (3, n_theta, n_theta_dot, d)
                ia, ib = a0[g], a1[g] - 2 ** gx
                ja, jb = b0[g], b1[g] - 2 ** gy
                for s in range(3):
                    m = attained[s][g]
                    if not m.any():
                        continue
                    gs, Ss = g[m], Sg[s]
                    v = np.maximum(np.maximum(Ss[ia[m], ja[m]], Ss[ia[m], jb[m]]),
                                   np.maximum(Ss[ib[m], ja[m]], Ss[ib[m], jb[m]]))
                    best[gs] = np.maximum(best[gs], v)
        out[idx] = best
        return out, ok


def build_table(band: GPBand, theta_range, theta_dot_range, forces, n_theta: int = 64,
                n_theta_dot: int = 64, max_cells: int = 12, force_free: bool = False) -> BandTable:
    """Tabulate the band's enclosure over the (θ, θ̇) cells of the ranges, per force and sign.

    Channels (3d): ``−μ_lo``, ``μ_hi`` and ``σ_up`` of every output (so one range *maximum* gives
    the mean's interval and the std's bound over a box), from the direct enclosure of each cell.
    """
    from shieldkit.safety.gp_enclosure import _enclose, one_thread

    et = np.linspace(theta_range[0], theta_range[1], int(n_theta) + 1)
    ed = np.linspace(theta_dot_range[0], theta_dot_range[1], int(n_theta_dot) + 1)
    I, J = np.meshgrid(np.arange(n_theta), np.arange(n_theta_dot), indexing="ij")
    I, J = I.ravel(), J.ravel()
    m = I.size
    d = band.n_outputs
    T = np.empty((len(forces), 3, n_theta, n_theta_dot, 3 * d))
    for f, u in enumerate(forces):
        for s, xd in enumerate((-1.0, 0.0, 1.0)):  # ẋ of sign s: the only way ẋ enters the band
            lo = np.column_stack([np.zeros(m), np.full(m, xd), et[I], ed[J]])
            hi = np.column_stack([np.zeros(m), np.full(m, xd), et[I + 1], ed[J + 1]])
            with one_thread():
                (ml, mh), _, su = _enclose(band, lo, hi, float(u), None, 32, 1024)
            T[f, s] = np.concatenate([-ml, mh, su], axis=1).reshape(n_theta, n_theta_dot, 3 * d)
    return BandTable(forces, et, ed, T, max_cells, force_free)


#: at most this many single-force tables per band (a band trained on continuous forces gets one per
#: queried discrete force, e.g. ±10 N; other point forces take the direct path)
MAX_FORCE_TABLES = 8


def _table_spec(band: GPBand, widen: float = 0.5):
    """(θ range, θ̇ range, training forces or None, force_free) of the band's tables, or None (none applies)."""
    cache = band.__dict__.setdefault("_table_cache", {})
    if "spec" in cache:
        return cache["spec"]
    spec = None
    if set(band.feature_index) <= _TABLE_FEATURES and band.input_dim == 5:
        fi = list(band.feature_index)
        raw = band.x_train * band.x_scale + band.x_mean  # the training features, raw units
        cols = {f: raw[:, k] for k, f in enumerate(fi)}
        if 2 in cols and 3 in cols:
            rng = []
            for f in (2, 3):
                a, b = float(cols[f].min()), float(cols[f].max())
                w = (b - a) * widen
                rng.append((a - w, b + w))
            # the discrete training forces (±10 N after the round trip) share one table; with more
            # (continuous-force data too) each queried force gets its own.  Any tabulated value is
            # sound, since a query is served only at a force exactly equal to one
            u = np.unique(np.round(cols[4], 9)) if 4 in cols else np.array([0.0])
            spec = (rng[0], rng[1], u if u.size <= 4 else None, 4 not in cols)
    cache["spec"] = spec
    return spec


def _auto_table(band: GPBand, force: float = 0.0, widen: float = 0.5) -> BandTable | None:
    """The table that serves ``force``: one over the training forces when they are few (≤ 4), else
    one per queried force (at most ``MAX_FORCE_TABLES``), built lazily once per band and process."""
    spec = _table_spec(band, widen)
    if spec is None:
        return None
    cache = band.__dict__["_table_cache"]
    rt, rd, u, force_free = spec
    if u is not None or force_free:
        if "auto" not in cache:
            cache["auto"] = build_table(band, rt, rd, np.array([0.0]) if u is None else u, force_free=force_free)
        return cache["auto"]
    if not np.isfinite(force):  # no table for a non-finite force (NaN keys never match): the direct path decides
        return None
    key = ("force", float(force))
    if key not in cache:
        if sum(1 for k in cache if isinstance(k, tuple)) >= MAX_FORCE_TABLES:
            return None
        cache[key] = build_table(band, rt, rd, np.array([float(force)]))
    return cache[key]


def _tabulated(band: GPBand, lo, hi, force):
    """(μ_lo, μ_hi, σ_up) (n, d) each over the boxes via the table, or None (no table applies)."""
    if np.ndim(force) != 0:
        return None
    table = _auto_table(band, float(force))
    if table is None:
        return None
    out, ok = table.lookup(lo, hi, float(force))
    d = band.n_outputs
    if not ok.all():
        from shieldkit.safety.gp_enclosure import _enclose, one_thread

        rest = np.flatnonzero(~ok)
        with one_thread():
            (ml, mh), _, su = _enclose(band, lo[rest], hi[rest], float(force), None, 32, 1024)
        out[rest] = np.concatenate([-ml, mh, su], axis=1)
    return -out[:, :d], out[:, d:2 * d], out[:, 2 * d:]


def tabulated_band_upper(band: GPBand, lo, hi, force) -> np.ndarray | None:
    """``band_upper`` through the band's table for a scalar point force (None: no table applies)."""
    t = _tabulated(band, lo, hi, force)
    if t is None:
        return None
    ml, mh, su = t
    out = _up(np.maximum(-ml, mh) + _up(band.beta * su))  # |μ| <= max(−μ_lo, μ_hi) as μ_lo <= μ_hi
    out[:, band.exact_zero] = 0.0
    return out


def tabulated_band_interval(band: GPBand, lo, hi, force) -> tuple[np.ndarray, np.ndarray] | None:
    """``(g_lo, g_hi)`` (n, d): ``μ_lo − βσ_up <= g <= μ_hi + βσ_up`` over each box, via the table."""
    t = _tabulated(band, lo, hi, force)
    if t is None:
        return None
    ml, mh, su = t
    bs = _up(band.beta * su)
    g_lo, g_hi = _dn(ml - bs), _up(mh + bs)
    g_lo[:, band.exact_zero] = 0.0
    g_hi[:, band.exact_zero] = 0.0
    return g_lo, g_hi
