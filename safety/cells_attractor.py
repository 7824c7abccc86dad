r"""A core-seeded attractor with plan memory: a cell safe set that the noise enters once per plan.

Why.  The greatest fixed point of :mod:`shieldkit.safety.cells` is empty with δθ = δθ̇ = 0.01
on every grid tried: a memoryless shield re-measures at every step, so the noise (one θ cell
wide) enters at every decision and the abstraction's adversary walks out.  Here the shield
measures once per *plan* and the set is built as layers around a core that is already
certified.

**Setting.**  The core K = V(c_n) of the plan certificate (:mod:`shieldkit.safety.plans`) is
invariant under its own shield given the true state is in it.  A tensor grid over a box inside
the constraints X (:class:`GradedGrid`: fine cells near K, where the targets are thin, coarse
far out); a measured cell m's start set is m ⊕ δ (δ with the float32 rounding of the
observation, :func:`~shieldkit.safety.cell_enclosures.observation_noise`), ∩ the grid box.
For every measured cell m and open-loop plan p (every sequence of ≤ H actions, as the plan
certificate) a sound enclosure E(m, p) of the true end state, with every intermediate true
state in X — the plan certificate's own bounds (first-order zonotope + interval Lagrange
remainder over the parameter box, :mod:`shieldkit.safety.plan_bounds`), so E ⊆ K is its
return check and elsewhere E is the zonotope's interval hull.

**Layers (measured cells).**  good_1 = {m : some plan has E(m, p) ⊆ K}.  good_k adds the m with
a plan whose end box *inflated by δ* (every measurement of every end state) lies in ∪good_{k−1}
(an O(1) prefix-sum count).  E does not depend on the target, so it is computed once; the
layers are containment checks only; they stop when nothing is added.  The set is

    T = {x : every x̂ with |x̂ − x| ≤ δ lies in a good measured cell},   S = K ∪ T.

**The shield (1 bit of memory: ``in_core``).**  True after a reset (the plan certificate
covers the reset box) and after a layer-1 plan (E ⊆ K).  With ``in_core`` the plan-table
shield decides as today.  Without it, the shield runs the measured cell's layer plan to its
end and decides again.

**Claim.**  With ``in_core`` the true state is in K at every decision (the plan certificate).
Without it the true state x is in T; its measured cell m is good, at some layer j.  j = 1: the
plan keeps X and ends in K (``in_core`` is set).  j > 1: it keeps X and ends at x' with
x' ⊕ δ ⊆ ∪good_{j−1}, so x' ∈ T and every measurement of x' lies in a cell of layer ≤ j − 1.
The layer of the measured cell strictly decreases from plan to plan, so within j plans the
state is in K; no true state of S ever leaves X: zero terminations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from shieldkit.safety.cell_enclosures import F32_ABS
from shieldkit.safety.cells import box_counts, prefix_sums
from shieldkit.safety.grid import Grid
from shieldkit.safety.lipschitz import global_derivative_bound, hessian_enclosure
from shieldkit.safety.plan_bounds import (
    F32_REL,
    SLACK,
    _node_checks,
    _param_subboxes,
    _PlanCtx,
    _start_generators,
    _step_node,
)
from shieldkit.safety.plan_search import sequences
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams

#: relative slack of the core test V ≤ c (the end box is rounded outward already)
CORE_SLACK = 1e-9


class GradedGrid:
    """A tensor grid with its own cell edges per axis (fine near the core, coarse far out).

    ``edges``: d increasing arrays; cell (i_1, …, i_d) is the closed box of
    [e_k[i_k], e_k[i_k + 1]]; flat indices are C-order, as :class:`~shieldkit.safety.grid.Grid`.
    """

    def __init__(self, edges):
        self.edges = tuple(np.asarray(e, float) for e in edges)
        for k, e in enumerate(self.edges):
            if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0):
                raise ConfigError(f"cells grid: edges of axis {k} must increase strictly (>= 2 of them)")
        self.dim = len(self.edges)
        self.shape = np.array([e.size - 1 for e in self.edges])
        self.n_cells = int(np.prod(self.shape))
        self.lo = np.array([e[0] for e in self.edges])
        self.hi = np.array([e[-1] for e in self.edges])

    @classmethod
    def uniform(cls, lo, hi, shape) -> GradedGrid:
        return cls([np.linspace(a, b, int(n) + 1) for a, b, n in zip(lo, hi, shape, strict=True)])

    @classmethod
    def graded(cls, fine_half, fine_width, half, coarse_width) -> GradedGrid:
        """Symmetric axes: cells of ``fine_width`` on [−fine_half, fine_half], then cells of at
        most ``coarse_width`` out to ±half (each per axis)."""
        edges = []
        for a, wf, b, wc in zip(fine_half, fine_width, half, coarse_width, strict=True):
            nf = max(1, int(round(a / wf)))
            inner = np.linspace(0.0, a, nf + 1)
            nc = int(np.ceil((b - a) / wc - 1e-9)) if b > a else 0
            outer = np.linspace(a, b, nc + 1)[1:] if nc else np.empty(0)
            pos = np.r_[inner, outer]
            edges.append(np.r_[-pos[:0:-1], pos])
        return cls(edges)

    def unravel(self, idx) -> np.ndarray:
        return np.stack(np.unravel_index(np.asarray(idx), tuple(self.shape)), -1)

    def centers(self, idx) -> np.ndarray:
        u = self.unravel(idx)
        return np.stack([(e[u[:, k]] + e[u[:, k] + 1]) / 2 for k, e in enumerate(self.edges)], -1)

    def half_widths(self, idx) -> np.ndarray:
        u = self.unravel(idx)
        return np.stack([(e[u[:, k] + 1] - e[u[:, k]]) / 2 for k, e in enumerate(self.edges)], -1)

    def width_class(self) -> np.ndarray:
        """(cells,) int: cells with equal widths along every axis share a class (their start
        generators are equal)."""
        per = []
        for e in self.edges:
            w = np.round(np.diff(e), 12)
            per.append(np.unique(w, return_inverse=True)[1])
        grids = np.meshgrid(*per, indexing="ij")
        key = np.stack([g.ravel() for g in grids], -1)
        return np.unique(key, axis=0, return_inverse=True)[1].ravel()

    def cell_index(self, X) -> np.ndarray:
        """(N,) flat cell of each point (N, d), −1 off the grid or non-finite (a point on a face
        goes to the upper cell, the last face to the last cell)."""
        X = np.atleast_2d(np.asarray(X, float))
        ok = np.all(np.isfinite(X), axis=1)
        idx = np.zeros(X.shape[0], np.int64)
        for k, e in enumerate(self.edges):
            v = np.where(ok, X[:, k], e[0])
            ok &= (v >= e[0]) & (v <= e[-1])
            i = np.clip(np.searchsorted(e, v, side="right") - 1, 0, e.size - 2)
            idx = idx * (e.size - 1) + i
        return np.where(ok, idx, -1)

    def index_boxes(self, lo, hi):
        """Cells met by closed boxes [lo, hi] (N, d) → (il, ih, inside), as
        :func:`shieldkit.safety.cells.index_boxes` (a point on a face counts in both cells)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        inside = np.all((lo >= self.lo) & (hi <= self.hi), axis=-1) & np.all(np.isfinite(lo) & np.isfinite(hi), axis=-1)
        il = np.empty(lo.shape, np.int64)
        ih = np.empty(hi.shape, np.int64)
        for k, e in enumerate(self.edges):
            il[..., k] = np.clip(np.searchsorted(e, np.nan_to_num(lo[..., k]), side="left") - 1, 0, e.size - 2)
            ih[..., k] = np.clip(np.searchsorted(e, np.nan_to_num(hi[..., k]), side="right") - 1, 0, e.size - 2)
        return il, ih, inside & np.all(ih >= il, axis=-1)


@dataclass(frozen=True)
class Attractor:
    """Outcome of :func:`core_attractor`.

    The certified set is S = K ∪ T with T = {x : every x̂ with |x̂ − x| ≤ δ lies in a good
    measured cell} (:meth:`contains`).

    Attributes:
        grid: the 4-d cell grid (:class:`GradedGrid`, state coordinates).
        plan: (cells,) int16 measured cell → index into ``plans`` of its layer plan, −1: not good.
        layer: (cells,) int16 measured cell → the layer at which it became good (1: into K).
        to_core: (cells,) bool, the layer plan's end set lies in K (the shield sets in_core).
        plans: (P, H) int8 the plan table (−1 padded).
        noise: (4,) δ incl. float32 rounding (state coordinates).
        history: good measured cells after each layer.
    """

    grid: GradedGrid
    plan: np.ndarray
    layer: np.ndarray
    to_core: np.ndarray
    plans: np.ndarray
    noise: np.ndarray
    history: tuple
    stats: dict = field(default_factory=dict)
    transform: np.ndarray | None = None  # T: cells in y = T x (None: y = x)
    state_box: np.ndarray | None = None  # (4,) T holds within |x_i| <= state_box_i (the plans' bound)

    @property
    def good(self) -> np.ndarray:
        return self.plan >= 0

    def contains(self, X, P=None, c=None) -> np.ndarray:
        """(N,) bool: true states in T ∩ the state box (and, given the core's P and c, in K ∪ T)."""
        X = np.atleast_2d(np.asarray(X, float))
        T = np.eye(4) if self.transform is None else self.transform
        Y, r = X @ T.T, np.abs(T) @ self.noise  # the box of y over every measurement (a superset)
        il, ih, inside = self.grid.index_boxes(Y - r, Y + r)
        S = prefix_sums(self.good.reshape(tuple(self.grid.shape)))
        vol = np.prod(ih - il + 1, axis=-1)
        out = inside & (box_counts(S, il, ih) == vol)
        if self.state_box is not None:
            out &= np.all(np.abs(X) <= self.state_box, axis=1)
        if P is not None:
            out |= np.einsum("ni,ij,nj->n", X, P, X) <= c
        return out

    def inner_cells(self) -> np.ndarray:
        """(cells,) bool: cells wholly in T (every cell within one cell along an axis with
        noise, and the cell itself, is good): a cell-aligned inner bound of T."""
        shape = tuple(self.grid.shape)
        fp = tuple(3 if d > 0 else 1 for d in self.noise)
        return ndimage.minimum_filter(self.good.reshape(shape).astype(np.uint8), size=fp, mode="constant",
                                      cval=0).ravel().astype(bool)


def plan_context(grid: GradedGrid, P, c: float, forces, param_box: dict, noise, params: CartPoleParams = NOMINAL,
                 horizon: int = 6, transform=None, state_half=None, theta_margin: float = 0.03,
                 theta_dot_max: float | None = None):
    """The plan certificate's bound context (:mod:`shieldkit.safety.plan_bounds`) for start sets
    m ⊕ δ of the cells of ``grid`` (in coordinates y = T x, ``transform`` T; None: y = x),
    target V(c).  Returns (ctx, rounding (4,)).

    ``state_half`` (4,): every true state considered lies in [−state_half, state_half] (default:
    the grid's box, which needs T = None); the start set is clipped to it and its float32
    rounding bounded on it.  The derivative bounds hold for |θ| ≤ θ_max + ``theta_margin`` and
    |θ̇| ≤ ``theta_dot_max`` (default 1.5 × state_half's θ̇); plans whose true states or Taylor
    points leave that region fail (the checks of ``plan_bounds._node_checks``).
    """
    P = np.asarray(P, float)
    noise = np.asarray(noise, float)
    forces = np.asarray(forces, float)
    T = np.eye(4) if transform is None else np.asarray(transform, float)
    if state_half is None:
        if transform is not None or not np.allclose(grid.lo, -grid.hi):
            raise ConfigError("cells grid: state_half is needed unless the grid is in state coordinates and centred")
        state_half = grid.hi
    state_half = np.asarray(state_half, float)
    rounding = F32_REL * (state_half + noise)
    th_max = params.theta_threshold
    th_valid = th_max + float(theta_margin)
    thd_max = (1.5 * float(state_half[3]) if theta_dot_max is None else float(theta_dot_max)) + noise[3] + rounding[3]
    S, pidx, rp = _param_subboxes(params, param_box, 1)
    deriv = global_derivative_bound((-th_valid, th_valid), (-thd_max, thd_max), forces, params, param_box)
    H1, H3 = hessian_enclosure(deriv.dE, pidx)
    # every true state on the way stays in X and in the box of the states considered (the next
    # plan's start is clipped to that box)
    bound = np.minimum(np.array([params.x_threshold, np.inf, th_max, thd_max]), state_half)
    valid = np.array([np.inf, np.inf, th_valid, thd_max])
    Tinv = np.linalg.inv(T)
    # the generators of one width class (plan_end_boxes replaces them per class)
    G = _start_generators(Tinv, T, grid.half_widths(np.zeros(1, np.int64))[0], noise, rounding)
    return _PlanCtx(P=P, absP=np.abs(P), c=float(c), grid=grid, Tinv=Tinv, G=G, forces=forces, params=params,
                    S=S, pidx=pidx, rp=rp, H1=H1, H3=H3, bound=bound, valid=valid,
                    sb=state_half * (1 + SLACK), horizon=int(horizon)), rounding


def start_generators(ctx: _PlanCtx, idx: np.ndarray, noise, rounding) -> np.ndarray:
    """(4, q) generators (x coordinates) of the start set m ⊕ δ ⊕ float32 rounding of cells
    ``idx`` (one width class)."""
    h = ctx.grid.half_widths(idx[:1])[0]
    T = np.linalg.inv(ctx.Tinv)
    return _start_generators(ctx.Tinv, T, h, np.asarray(noise, float), rounding)


def plan_end_boxes(ctx: _PlanCtx, idx: np.ndarray, seqs: list, inflate=0.0) -> tuple[dict, np.ndarray]:
    """End boxes of every plan from the measured cells ``idx`` of one width class (``ctx.G``
    their start generators, :func:`start_generators`) (first-order zonotope with the
    Lagrange remainder of the plan certificate, its interval hull per coordinate).

    Returns ({plan: (cells (n_p,), lo (n_p, 4) int16, hi (n_p, 4) int16)}, the cells met by the
    end box ⊕ ``inflate`` (every measurement of every end state) for the (cell, plan) pairs
    whose every intermediate true state lies in X and whose inflated end box lies in the grid,
    core (n, P) bool: the end set lies in V(c) (and every state on the way in X)).
    """
    n = idx.size
    k = ctx.forces.size
    order = {sq: i for i, sq in enumerate(seqs)}
    core = np.zeros((n, len(seqs)), bool)
    boxes = {}
    xc = ctx.grid.centers(idx) @ ctx.Tinv.T
    T = np.linalg.inv(ctx.Tinv)
    G0 = np.concatenate([ctx.G, np.zeros((4, ctx.pidx.size))], axis=1)
    ctx0 = replace(ctx, G=G0)
    q = ctx.G.shape[1]
    r0 = np.sqrt(np.ones(q) @ np.abs(ctx.G.T @ ctx.P @ ctx.G) @ np.ones(q))
    vmax0 = (np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", xc, ctx.P, xc), 0.0)) + r0) ** 2 * (1 + SLACK)
    # the start set must lie in the region of validity (as plans._plan_chunk requires)
    ok0 = (np.all(np.minimum(np.abs(xc) + np.abs(ctx.G).sum(-1), ctx.sb) <= ctx.bound * (1 - SLACK), axis=1)
           & np.all(np.abs(xc) <= ctx.valid, axis=1))
    ns = ctx.S.shape[0]

    def visit(sel, z, MG, e, prefix):
        for a in range(k):
            seq = prefix + (a,)
            z1, MG1, e1 = _step_node(ctx0, z, MG, e, a)
            verdict = _node_checks(ctx0, xc[sel], z1, MG1, e1, vmax0[sel])
            box_ok, ret_ok = verdict.box_ok, verdict.return_ok
            j = order[seq]
            core[sel, j] = ret_ok
            # the hull in grid coordinates y = T x of z + MG d + ε
            zy = z1 @ T.T
            rad = np.abs(np.matmul(T, MG1)).sum(-1) + e1 @ np.abs(T).T
            lo, hi = (zy - rad).min(axis=1), (zy + rad).max(axis=1)
            il, ih, inside = ctx.grid.index_boxes(lo - inflate, hi + inflate)
            keep = box_ok & inside & ~ret_ok
            if keep.any():
                boxes[seq] = (idx[sel[keep]].astype(np.int32), il[keep].astype(np.int16), ih[keep].astype(np.int16))
            if len(seq) < ctx.horizon and box_ok.any():
                visit(sel[box_ok], z1[box_ok], MG1[box_ok], e1[box_ok], seq)

    todo = np.flatnonzero(ok0)
    if todo.size:
        z0 = np.broadcast_to(xc[todo, None, :], (todo.size, ns, 4)).copy()
        MG0 = np.broadcast_to(G0, (todo.size, ns) + G0.shape).copy()
        visit(todo, z0, MG0, np.zeros((todo.size, ns, 4)), ())
    return boxes, core


def attractor_layers(shape, into_core: np.ndarray, pending: list, max_layers: int = 10_000, progress=None):
    """The layer iteration of the module docstring, on flat C-order cells of a grid of ``shape``.

    Args:
        into_core: (cells,) int, per measured cell the plan whose end set lies in the core
            (−1: none) — layer 1.
        pending: [(plan, cells (n_p,), lo (n_p, d), hi (n_p, d))]: the valid (measured cell,
            plan) pairs with the inclusive index box of the cells every measurement of every
            end state can fall in (the end box ⊕ δ); the plan is taken when all are good.

    Returns:
        plan (cells,) int16 per measured cell (−1: not good), layer (cells,) int16 (the layer
        at which the measured cell became good), history (good cells per layer).
    """
    shape = tuple(int(s) for s in shape)
    plan_of = np.asarray(into_core).astype(np.int16).copy()
    layer = np.where(plan_of >= 0, 1, 0).astype(np.int16)
    pending = sorted(pending, key=lambda t: t[0])  # lowest plan index (shortest) first
    history = [int((plan_of >= 0).sum())]
    k = 1
    while k < max_layers:
        k += 1
        S = prefix_sums((plan_of >= 0).reshape(shape))
        new = 0
        for i, (p, cand, lo, hi) in enumerate(pending):
            open_ = plan_of[cand] < 0
            if not open_.any():
                continue
            cc, ll, hh = cand[open_], lo[open_], hi[open_]
            vol = np.prod(hh.astype(np.int64) - ll + 1, axis=-1)
            hit = box_counts(S, ll, hh) == vol
            plan_of[cc[hit]], layer[cc[hit]] = p, k
            new += int(hit.sum())
            keep = plan_of[cand] < 0  # a good measured cell never needs another plan
            pending[i] = (p, cand[keep], lo[keep], hi[keep])
        if progress is not None:
            progress({"layer": k, "good": int((plan_of >= 0).sum()), "new": new})
        if not new:
            break
        history.append(int((plan_of >= 0).sum()))
    return plan_of, layer, tuple(history)


def core_attractor(grid: GradedGrid, P, c: float, forces, param_box: dict, noise, params: CartPoleParams = NOMINAL,
                   horizon: int = 5, transform=None, state_half=None, chunk: int = 8192,
                   max_layers: int = 10_000, progress=None) -> Attractor:
    """The layers of the module docstring on ``grid`` (4-d cells in y = T x).

    Args:
        transform: T (4, 4) of the grid coordinates (None: the state itself; the Cholesky factor
            of P makes the core a ball, so that cells near it are equally thin in V).
        state_half: the box of the true states considered (:func:`plan_context`).
        P, c: the core V(c) = {x : xᵀPx ≤ c} (the plan certificate's S).
        forces: (A,) N per action.  param_box: intervals (keys of ``PARAM_NAMES``).
        noise: (4,) δ (the float32 rounding of the observation is added here).
        horizon: longest plan H (every sequence of 1 … H actions).
    """
    t0 = time.perf_counter()
    if grid.dim != 4:
        raise ConfigError(f"cells grid: the cart-pole attractor needs a 4-d grid, got {grid.dim}")
    if isinstance(grid, Grid):
        grid = GradedGrid.uniform(grid.lo, grid.hi, grid.shape)
    ctx, rounding = plan_context(grid, P, c, forces, param_box, noise, params, horizon, transform, state_half)
    seqs = sequences(np.asarray(forces).size, int(horizon))
    T = np.linalg.inv(ctx.Tinv)
    # every measurement of a true state: |x̂ − x| ≤ δ + float32 rounding; in y: |T| times that
    nobs = np.asarray(noise, float) + rounding + F32_ABS
    nobs_y = np.abs(T) @ nobs
    shape = tuple(int(s) for s in grid.shape)
    n = grid.n_cells
    # target-independent part, once: per measured cell the shortest plan into K, and the
    # valid (cell, plan) pairs with their end boxes for the containment checks
    plan_of = np.full(n, -1, np.int16)
    to_core = np.zeros(n, bool)
    parts: dict = {}
    cls = grid.width_class()
    jobs = [ix[s0:s0 + chunk] for c_ in np.unique(cls) for ix in [np.flatnonzero(cls == c_)]
            for s0 in range(0, ix.size, chunk)]
    done = 0
    for idx in jobs:
        boxes, core = plan_end_boxes(replace(ctx, G=start_generators(ctx, idx, noise, rounding)), idx, seqs, nobs_y)
        first = np.where(core.any(axis=1), np.argmax(core, axis=1), -1)  # shortest plan into K
        plan_of[idx] = first
        to_core[idx] = first >= 0
        for sq, v in boxes.items():
            parts.setdefault(sq, []).append(v)
        done += idx.size
        if progress is not None:
            progress({"boxes": done, "of": int(n)})
    pending = [(seqs.index(sq), *(np.concatenate([v[i] for v in vs]) for i in range(3))) for sq, vs in parts.items()]
    del parts
    t_boxes = time.perf_counter() - t0
    plan_of, layer, history = attractor_layers(shape, plan_of, pending, max_layers, progress)
    plans = np.full((len(seqs), int(horizon)), -1, np.int8)
    for i, sq in enumerate(seqs):
        plans[i, : len(sq)] = sq
    stats = {"layers": len(history), "n_cells": int(n), "horizon": int(horizon),
             "n_plans": len(seqs), "good_measured": int((plan_of >= 0).sum()), "to_core": int(to_core.sum()),
             "seconds": time.perf_counter() - t0, "boxes_s": t_boxes}
    to_core &= layer == 1
    return Attractor(grid, plan_of, layer, to_core, plans, nobs, history, stats,
                     None if transform is None else T, ctx.bound.copy())


def volume_fraction(att: Attractor, box_lo, box_hi, P=None, c=None, n_samples: int = 0, seed: int = 0) -> dict:
    """Volume fractions of the box (4,): ``inner`` = cells wholly in T (exact over cells);
    with ``n_samples`` > 0 Monte-Carlo estimates of T, of K ∪ T and of K (uniform samples)."""
    g = att.grid
    w = np.ones(tuple(g.shape))
    for k, e in enumerate(g.edges):  # the length of each cell's overlap with the box, per axis
        frac = np.clip(e[1:], box_lo[k], box_hi[k]) - np.clip(e[:-1], box_lo[k], box_hi[k])
        w = w * frac.reshape([-1 if j == k else 1 for j in range(4)])
    vol = float(np.prod(np.asarray(box_hi, float) - np.asarray(box_lo, float)))
    out = {"inner": float((w.ravel() * att.inner_cells()).sum() / vol) if att.transform is None else float("nan")}
    if n_samples:
        X = np.random.default_rng(seed).uniform(box_lo, box_hi, (int(n_samples), 4))
        out["T_mc"] = float(att.contains(X).mean())
        if P is not None:
            out["K_or_T_mc"] = float(att.contains(X, P, c).mean())
            out["K_mc"] = float((np.einsum("ni,ij,nj->n", X, P, X) <= c).mean())
    return out


def falsify_attractor(att: Attractor, P, c: float, n_starts: int = 200, masspole=(0.08, 0.12),
                      noise=(0.0, 0.0, 0.01, 0.01), seed: int = 0, max_plans: int = 1000) -> dict:
    """The claim on Gymnasium's own CartPole: from true states of T \\ K (rejection samples in K's
    4 c box), measurements at the corners of δ (float32, cast twice), the measured cell's layer
    plans run to their ends until a layer-1 plan ends; counts terminations, measurements in a
    cell that is not good, plan ends outside T and layer-1 ends outside K (all must be 0)."""
    import itertools

    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    rng = np.random.default_rng(seed)
    P = np.asarray(P, float)
    T = np.eye(4) if att.transform is None else att.transform
    box = np.sqrt(4 * c * np.diag(np.linalg.inv(P)))
    starts = np.empty((0, 4))
    for _ in range(20):
        if len(starts) >= n_starts:
            break
        X = rng.uniform(-box, box, (200_000, 4))
        starts = np.r_[starts, X[att.contains(X) & (np.einsum("ni,ij,nj->n", X, P, X) > c)]]
    starts = starts[:n_starts]
    d = np.asarray(noise, float)
    corners = np.array(list(itertools.product(*[(-v, v) if v else (0.0,) for v in d])))
    env = CartPoleEnv()
    env.reset(seed=seed)
    out = {"starts": len(starts), "runs": 0, "terminations": 0, "not_good": 0, "left_T": 0, "missed_core": 0,
           "plans_max": 0}
    for x0, mp in itertools.product(starts, masspole):
        env.masspole, env.total_mass, env.polemass_length = mp, mp + env.masscart, mp * env.length
        x, k = x0.copy(), 0
        while k < max_plans:
            xh = (x.astype(np.float32) + corners[rng.integers(len(corners))]).astype(np.float32).astype(float)
            m = att.grid.cell_index((xh @ T.T)[None])[0]
            if m < 0 or att.plan[m] < 0:
                out["not_good"] += 1
                break
            env.state, term = x.copy(), False
            for a in att.plans[att.plan[m]]:
                if a < 0 or term:
                    break
                env.steps_beyond_terminated = None
                term = env.step(int(a))[2]
            x, k = np.array(env.state, float), k + 1
            if term:
                out["terminations"] += 1
                break
            if att.layer[m] == 1:
                out["missed_core"] += int(x @ P @ x > c)
                break
            if not att.contains(x[None])[0]:
                out["left_T"] += 1
                break
        out["runs"] += 1
        out["plans_max"] = max(out["plans_max"], k)
    return out
