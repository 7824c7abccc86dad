"""Formal check of a greedy policy, unshielded, against a discrete artifact's cell tables.

For every certified measured cell m (``cell_backup[m] ≥ 0``) the policy sees a measured
state x̂ whose grid coordinates y = T x̂ lie in m's box.  Bounding ``Q_b − Q_a`` over that
box with CROWN (the grid map T is folded into the first layer, so the box is propagated
exactly) gives the actions the policy may take there; undecided cells are split
(branch and bound, widest influence first) up to ``depth`` times, and actions seen at
cell points are *witnessed*, so a cell whose possible set equals its witnessed set is
exact.  The artifact's bits are already valid for every true state within δ of the
measured cell, so the policy's input set is the cell itself; ``inflate_noise=True``
adds ±δ anyway (the stricter reading, for a policy fed the true state).

Results:

* the share of V(c_n) by volume in cells where every possible action is admissible,
  i.e. the shield provably never intervenes there;
* the cells where an inadmissible action is possible (flagged), and plan-only cells
  (no single action is admissible: the shield always runs its plan there);
* the largest level c ≤ c_n that the policy alone keeps invariant: every measured cell
  a true state of V(c) can be read in (box within √c + ρ_δ of the origin in y) must
  bound V(x⁺) ≤ c for every possible action (``cell_upper_next_v``; without that
  array only c_n itself can be tested, with the bits).  It may be "none".
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from shieldkit.verify.bounds import DECISION_TOL, crown_bounds, pairwise_spec
from shieldkit.verify.policy_io import VerifiedPolicy

STATUS = ("certified", "flagged", "plan_only")


@dataclass(frozen=True)
class PolicyCheck:
    """Per certified cell (arrays of length n = number of certified cells) and totals."""

    cells: np.ndarray  # (n,) flat cell indices
    possible: np.ndarray  # (n, A) bool: the policy may take a somewhere in the cell (sound superset)
    witnessed: np.ndarray  # (n, A) bool: the policy takes a at a point of the cell (proved)
    admissible: np.ndarray  # (n, A) bool: the artifact's invariance bits
    status: np.ndarray  # (n,) int8 index into STATUS
    volume: np.ndarray  # (n,) share of vol V(c_n) inside the cell
    certified_share: float  # Σ volume over certified cells (shield provably idle)
    flagged_share: float
    plan_share: float
    exact_cells: float  # fraction of cells with possible == witnessed
    invariant_level: float | None  # largest c ≤ c_n invariant under the policy alone, None = none
    invariant_reason: str
    failing_at_cn: np.ndarray  # flat cells that break invariance of V(c_n) under the policy
    inflate_noise: bool
    depth: int
    seconds: float
    extra: dict = field(default_factory=dict)


def _cell_geometry(art, cells):
    g = art.grid
    return g.centers(cells), np.broadcast_to(g.half_widths, (len(cells), g.dim))


def ball_volume_share(art, cells, sub: int = 4, chunk: int = 4096) -> np.ndarray:
    """Share of vol V(c_n) in each cell (V = ‖y‖² in grid coordinates when T is Cholesky).

    Cells wholly inside or outside the ball are exact; boundary cells use a midpoint
    rule on sub^d points.  In x the ratio is the same (T is linear).
    """
    g = art.grid
    T = np.eye(g.dim) if art.transform is None else art.transform
    Ti = np.linalg.inv(T)
    Py = Ti.T @ art.P @ Ti  # V in grid coordinates (identity for the Cholesky T)
    c, h = _cell_geometry(art, cells)
    d = g.dim
    frac = np.zeros(len(cells))
    u = (np.stack(np.meshgrid(*[(np.arange(sub) + 0.5) / sub * 2 - 1] * d, indexing="ij"), -1).reshape(-1, d))
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * d, indexing="ij")).reshape(d, -1).T
    rh = math.sqrt(float(np.max(np.einsum("ni,ij,nj->n", signs * h[0], Py, signs * h[0]))))
    vc = np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", c, Py, c), 0))
    r = math.sqrt(art.c_n)
    inside, outside = vc + rh <= r, vc - rh >= r
    frac[inside] = 1.0
    border = np.flatnonzero(~inside & ~outside)
    for s in range(0, len(border), max(1, chunk // len(u) + 1)):
        b = border[s:s + max(1, chunk // len(u) + 1)]
        pts = c[b, None, :] + u[None] * h[b, None, :]
        frac[b] = (np.einsum("nki,ij,nkj->nk", pts, Py, pts) <= art.c_n).mean(1)
    cell_vol = float(np.prod(2 * g.half_widths)) / abs(float(np.linalg.det(T)))
    ell_vol = math.pi ** (d / 2) / math.gamma(d / 2 + 1) * art.c_n ** (d / 2) / math.sqrt(np.linalg.det(art.P))
    return frac * cell_vol / ell_vol


def _decide(chain, yc, half, extra_G, S, pairs, n_act, tol):
    """Actions not excluded by CROWN on boxes yc ± half (plus extra generators): (N, A) bool,
    and the attack points (N, m, d) minimizing each pair's lower bound (grid coordinates)."""
    G = torch.diag_embed(torch.tensor(np.asarray(half), dtype=torch.float64))
    if extra_G is not None:
        G = torch.cat([G, extra_G.expand(G.shape[0], *extra_G.shape)], dim=-1)
    lo, _, pts = crown_bounds(chain, torch.tensor(np.asarray(yc), dtype=torch.float64), G, S, return_argmin=True)
    lo = lo.numpy()
    possible = np.ones((len(yc), n_act), bool)
    for r, (a, _b) in enumerate(pairs):
        possible[:, a] &= ~(lo[:, r] > tol)
    return possible, pts.numpy()


def _witness(policy, Ti, yc, half, rng, n_pts):
    """Actions the policy takes at the center and n_pts random points of each box (N, A)."""
    if not len(yc):
        return np.zeros((0, policy.n_actions), bool)
    N, d = yc.shape
    pts = [yc] + [yc + (rng.uniform(-1, 1, (N, d)) * 0.999) * half for _ in range(n_pts)]
    acts = np.stack([policy.act((p @ Ti.T).astype(np.float32)) for p in pts], 1)
    return np.stack([(acts == a).any(1) for a in range(policy.n_actions)], 1)


def action_sets(policy: VerifiedPolicy, art, cells, *, depth: int = 4, inflate_noise: bool = False,
                chunk: int = 256, block: int = 8, seed: int = 0, progress=None, max_boxes: int = 400_000):
    """(possible, witnessed) (n, A) bool for the cells; exact for table policies."""
    A = policy.n_actions
    if policy.chain is None:  # lookup policy: one known action per cell
        onehot = np.eye(A, dtype=bool)[policy.table[cells]]
        return onehot, onehot.copy()
    T = np.eye(art.state_dim) if art.transform is None else np.asarray(art.transform, float)
    Ti = np.linalg.inv(T)
    chain = policy.chain.compose_input(torch.as_tensor(Ti))  # network on grid coordinates y
    extra = torch.as_tensor(T @ np.diag(art.noise_bound)) if inflate_noise else None
    S, pairs = pairwise_spec(A)
    yc_all, h_all = _cell_geometry(art, cells)
    q0 = policy.q_values((yc_all[: min(len(cells), 4096)] @ Ti.T).astype(np.float32))
    tol = DECISION_TOL * (1.0 + float(np.max(np.abs(q0))))
    rng = np.random.default_rng(seed)
    possible = np.zeros((len(cells), A), bool)
    witnessed = _witness(policy, Ti, yc_all, np.asarray(h_all), rng, 0)

    def decide(yc, hh):
        if not len(yc):
            return np.zeros((0, A), bool), np.zeros((0, len(pairs), yc.shape[1]))
        out = [_decide(chain, yc[s:s + chunk], hh[s:s + chunk], extra, S, pairs, A, tol)
               for s in range(0, len(yc), chunk)]
        return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])

    # coarse to fine: a block of size³ cells decided to one action decides all its cells (exactly:
    # each cell takes at least one action); undecided blocks are halved down to single cells
    g = art.grid
    idx, active, size = g.unravel(cells), np.arange(len(cells)), block
    while size > 1 and len(active):
        keys, inv = np.unique(idx[active] // size, axis=0, return_inverse=True)
        lo_i = keys * size
        hi_i = np.minimum(lo_i + size, g.shape)
        poss, _ = decide(g.lo + (lo_i + hi_i) / 2 * g.spacing, (hi_i - lo_i) / 2 * g.spacing)
        single = poss.sum(1) == 1
        hit = single[inv.ravel()]
        possible[active[hit]] = poss[inv.ravel()[hit]]
        active = active[~hit]
        if progress is not None:
            progress(f"blocks of {size}", int(len(active)))
        size //= 2
    owner, yc, hh = active, yc_all[active], np.array(h_all, float)[active]
    W0 = chain.weights[0].abs().sum(0).numpy()  # influence of each y coordinate on layer 1
    for level in range(depth + 1):
        poss, attack = decide(yc, hh)
        wit = _witness(policy, Ti, yc, hh, rng, 2 if level == 0 else 1)
        for r in range(attack.shape[1]):  # the vertex minimizing each pair's linear lower bound
            # it lies in the input set (the box, or the δ-inflated zonotope); keep box points interior
            p = attack[:, r] if inflate_noise else yc + np.clip(attack[:, r] - yc, -hh * 0.999, hh * 0.999)
            wit |= np.eye(A, dtype=bool)[policy.act((p @ Ti.T).astype(np.float32))]
        np.logical_or.at(witnessed, owner, wit)
        undecided = (poss & ~witnessed[owner]).any(1)  # a cell with every possible action seen is exact
        last = level == depth or 2 * int(undecided.sum()) > max_boxes
        done = ~undecided | last
        np.logical_or.at(possible, owner[done], poss[done])
        if progress is not None:
            progress(f"split level {level}", int(undecided.sum()))
        if last or not undecided.any():
            break
        owner, yc, hh = owner[undecided], yc[undecided], hh[undecided]
        k = np.argmax(hh * W0, axis=1)  # split the coordinate with most first-layer influence
        step = np.zeros_like(hh)
        step[np.arange(len(k)), k] = hh[np.arange(len(k)), k] / 2
        hh = hh.copy()
        hh[np.arange(len(k)), k] /= 2
        owner, yc, hh = np.concatenate([owner, owner]), np.concatenate([yc - step, yc + step]), np.concatenate([hh, hh])
    possible |= witnessed
    return possible, witnessed


def invariant_level(art, possible_all: np.ndarray) -> tuple[float | None, str, np.ndarray]:
    """Largest c ≤ c_n kept invariant by a policy with per-cell possible actions (cells, A).

    Returns (level or None, the reason in words, flat cells failing invariance of V(c_n)).
    """
    g = art.grid
    cb = art.cell_backup
    up = art.arrays.get("cell_upper_next_v")
    if up is None:  # only c_n can be tested, through the bits
        raw = art.arrays["cell_admissible"].astype(np.int64)
        bits = ((raw[:, None] >> np.arange(art.n_actions)[None, :]) & 1).astype(bool)
        worst = np.where((possible_all & ~bits).any(1) | (cb < 0), np.inf, art.c_n)
        how = "bits only (no cell_upper_next_v): smaller levels cannot be certified"
    else:
        U = np.where(np.isfinite(up), up, np.inf)
        worst = np.where(possible_all, U, -np.inf).max(1)
        worst = np.where((cb >= 0) & possible_all.any(1), worst, np.inf)
        how = "cell_upper_next_v of every possible action"
    c, h = g.centers(np.arange(g.n_cells)), g.half_widths
    dmin = np.linalg.norm(np.maximum(np.abs(c) - h, 0.0), axis=1)  # box distance to 0 in y
    rho = art.noise_radius
    bound_dist = float(np.min(np.minimum(-g.lo, g.hi)))  # measured states beyond it are off the grid
    order = np.argsort(dmin, kind="stable")
    d_s, pm = dmin[order], np.maximum.accumulate(worst[order])
    nxt = np.append(d_s[1:], np.inf)
    cand = np.minimum(np.maximum(nxt - rho, 0.0) ** 2 * (1 - 1e-12), art.c_n)
    cand = np.minimum(cand, max(bound_dist - rho, 0.0) ** 2)
    ok = (pm <= cand) & (cand >= np.maximum(d_s - rho, 0.0) ** 2) & (cand > 0)
    needed_cn = dmin <= math.sqrt(art.c_n) + rho
    failing = np.flatnonzero(needed_cn & (worst > art.c_n))
    if not ok.any():
        return None, (f"none: the cells around the origin alone need c ≥ {pm[0]:.4g} (worst next-V of the "
                      f"policy's possible actions, {how}), and at every c up to c_n some cell read within "
                      "√c + ρ_δ has a larger bound or no certified action"), failing
    return float(cand[ok].max()), f"largest level from {how}", failing


def check_policy(policy: VerifiedPolicy, art, *, depth: int = 4, inflate_noise: bool = False,
                 seed: int = 0, progress=None) -> PolicyCheck:
    """Run the formal check (module docstring) of ``policy`` against artifact ``art``."""
    t0 = time.perf_counter()
    cells = np.flatnonzero(art.cell_backup >= 0)
    possible, witnessed = action_sets(policy, art, cells, depth=depth, inflate_noise=inflate_noise,
                                      seed=seed, progress=progress)
    bits = art.arrays["cell_admissible"][cells].astype(np.int64)
    adm = ((bits[:, None] >> np.arange(art.n_actions)[None, :]) & 1).astype(bool)
    status = np.where(~adm.any(1), 2, np.where((possible & ~adm).any(1), 1, 0)).astype(np.int8)
    vol = ball_volume_share(art, cells)
    poss_all = np.zeros((art.grid.n_cells, art.n_actions), bool)
    poss_all[cells] = possible
    level, reason, failing = invariant_level(art, poss_all)
    return PolicyCheck(
        cells=cells, possible=possible, witnessed=witnessed, admissible=adm, status=status, volume=vol,
        certified_share=float(vol[status == 0].sum()), flagged_share=float(vol[status == 1].sum()),
        plan_share=float(vol[status == 2].sum()),
        exact_cells=float(np.mean((possible == witnessed).all(1))) if len(cells) else 1.0,
        invariant_level=level, invariant_reason=reason, failing_at_cn=failing,
        inflate_noise=inflate_noise, depth=depth, seconds=time.perf_counter() - t0,
    )


def failing_table(check: PolicyCheck, art, limit: int = 10) -> list[dict]:
    """The flagged cells with the most volume: center (x coordinates), actions, V at center."""
    idx = np.flatnonzero(check.status == 1)
    idx = idx[np.argsort(-check.volume[idx], kind="stable")][:limit]
    Ti = np.eye(art.state_dim) if art.transform is None else np.linalg.inv(art.transform)
    rows = []
    for i in idx:
        x = art.grid.centers(np.array([check.cells[i]]))[0] @ Ti.T
        rows.append({"cell": int(check.cells[i]), "center": [float(v) for v in x],
                     "V_center": float(art.V(x)), "possible": np.flatnonzero(check.possible[i]).tolist(),
                     "admissible": np.flatnonzero(check.admissible[i]).tolist(),
                     "proved": bool((check.possible[i] & ~check.admissible[i] & check.witnessed[i]).any()),
                     "volume_share": float(check.volume[i])})
    return rows
