r"""Plant error models of the grid certificate: one small Protocol, three models.

A model answers one question for the driver (:mod:`.driver`): given cell centers ``z`` (N, d)
in grid coordinates, half widths ``h`` and grid multi-indices, what are the per-action bounds
(req, U, D, decreasing, V_min, V_max) of items 3–6 of :mod:`shieldkit.safety.certify`?  The
models differ only in how they predict the next center (ŷ, ε) and which increment bound
tightens D:

* :class:`GenericStep` — any x⁺ = step_fn(x, u) with a user bound of |∂f/∂x − I| (exact
  small cases, other plants);
* :class:`CartPoleBox` — the cart-pole over the parameter box (interval enclosures on
  parameter sub-boxes, :mod:`.tables`), ⊕ an optional additive model error (the GP band's
  rigorous bound over the cell's state box), with the exact-gradient bound 4';
* :class:`SaturatedLaw` — the continuous law u = clip(K m, ±u_max): one action column,
  the closed-loop bound 4'', the same centre prediction.

Every bound gets the float terms of :mod:`.fp`: the env's float64 step error (``fp_env``,
enclosed over the region), the floor of our own centre arithmetic, the float32 observation
rounding (in ``noise`` / ``hpad``) and the comparison slack (D + SLACK·V_max; U, V_min,
V_max in :func:`.bounds.cell_bounds`).

Models are frozen dataclasses (picklable: the backends ship them to worker processes; a
``model_error`` callable must be picklable for the process backends).  Build the cart-pole
ones with :func:`shieldkit.safety.certify.tables.cartpole_model`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from shieldkit.safety.certify.bounds import (
    cell_bounds,
    increment_first_order,
    increment_saturated,
    requirement,
    v_range,
)
from shieldkit.safety.certify.fp import FP_FLOOR, SLACK, interval_mid_rad
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import CartPoleParams


class ErrorModel(Protocol):
    """What the certification driver needs from a plant error model."""

    P: np.ndarray  # (d, d) in grid coordinates
    noise: np.ndarray  # (d,) δ in grid coordinates
    continuous: ClassVar[bool]  # True: one action column, cap-targeted refinement (saturated law)

    @property
    def grid(self) -> Grid: ...

    @property
    def n_actions(self) -> int: ...

    def sub_index(self, idx: np.ndarray, offs: np.ndarray | None = None, kf: int = 1) -> np.ndarray | None:
        """(θ, θ̇) table indices at refine factor kf of (sub-)cells, or None (no tables)."""

    def eval_cells(self, z, h, idx, actions, f=1, sub_idx=None) -> tuple:
        """(req, U, D, dec) (N, k) and (V_min, V_max) (N,); ``actions`` (N,) or None = every action."""

    def v_range(self, z, h) -> tuple:
        """(V_min, V_max) (N,) exactly as :meth:`eval_cells` returns them, without the bounds."""


def _checked_error(me, lo, hi, force) -> np.ndarray:
    """The additive model-error bound (n, 4) of a callable, validated (finite, ≥ 0, right shape).

    ``force``: the (n,) commanded forces, or a pair (f_lo, f_hi) of (n,) arrays (the saturated
    law's input interval on each cell), passed as ``me(lo, hi, f_lo, force_hi=f_hi)`` — the
    signature of :func:`shieldkit.safety.gp_enclosure.band_upper` (I1).
    """
    out = me(lo, hi, force[0], force_hi=force[1]) if isinstance(force, tuple) else me(lo, hi, force)
    out = np.asarray(out, float)
    if out.shape != lo.shape or not np.all(np.isfinite(out)) or np.any(out < 0):
        raise ConfigError(f"model_error: must return finite values >= 0 of shape {lo.shape}, got shape {out.shape}")
    return out


@dataclass(frozen=True)
class _Base:
    P: np.ndarray
    absP: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    shape: np.ndarray
    noise: np.ndarray
    abar: np.ndarray  # (nth, nthd, d, d) blocks of |∂f/∂x − I|, or (1, 1, d, d)
    forces: np.ndarray  # (k,) force of each discrete action (unused by the saturated law)
    hpad: np.ndarray | None = None  # (d,) widening of every true cell (float32 rounding, cell geometry)

    continuous: ClassVar[bool] = False

    @property
    def grid(self) -> Grid:
        return Grid(self.lo, self.hi, self.shape)

    @property
    def n_actions(self) -> int:
        return int(self.forces.size)

    def blocks_of(self, idx):
        return np.zeros((idx.shape[0], 2), np.int64)

    def sub_index(self, idx, offs=None, kf=1):
        return None

    def v_range(self, z, h):
        """(V_min, V_max) (N,) of the true cells z ± h as :meth:`eval_cells` computes them (cheap)."""
        if self.hpad is not None:
            h = h + self.hpad
        return v_range(self.P, self.absP, z, h)

    def predict(self, z, h, force, f, sub_idx):
        """(ŷ, ε, extra): next-centre enclosure in grid coordinates; ``extra`` feeds ``increment``."""
        raise NotImplementedError

    def increment(self, z, h, y, eps, eta, extra, parts=None):
        """A tighter bound of D (or None): item 4' for the cart-pole (``parts``: from cell_bounds)."""
        return None

    def eval_cells(self, z, h, idx, actions, f=1, sub_idx=None):
        if self.hpad is not None:
            h = h + self.hpad
        blk = self.blocks_of(idx)
        abar = self.abar[blk[:, 0], blk[:, 1]]  # (N, d, d)
        eta = np.einsum("nij,j->ni", abar, h)
        acts = range(self.n_actions) if actions is None else [None]
        outs = []
        for a in acts:
            force = self.forces[actions] if a is None else np.full(z.shape[0], self.forces[a])
            y, eps, extra = self.predict(z, h, force, f, sub_idx)
            parts = {}
            U_abs, D, vmin, vmax = cell_bounds(self.P, self.absP, z, h, y, eps, eta, parts)
            D1 = self.increment(z, h, y, eps, eta, extra, parts)
            if D1 is not None:
                D = np.minimum(D, D1)
            D = D + SLACK * vmax  # the increment's own float error (fp.SLACK)
            outs.append((*requirement(U_abs, D, vmin, vmax), D))
        req, U, dec, D = (np.stack([o[i] for o in outs], 1) for i in range(4))
        return req, U, D, dec, vmin, vmax


@dataclass(frozen=True)
class GenericStep(_Base):
    """x⁺ = step_fn(x, u) (batch (N, d), (N,) → (N, d)); ``model_error`` (x, u) → (N, d) bound of |f_true − f|."""

    step_fn: object = None
    model_error: object | None = None

    def predict(self, z, h, force, f, sub_idx):
        y = np.asarray(self.step_fn(z, force), float)
        eps = np.zeros_like(y) if self.model_error is None else np.asarray(self.model_error(z, force), float)
        return y, eps, None


@dataclass(frozen=True)
class _CartPole(_Base):
    params: CartPoleParams = None
    plo: np.ndarray | None = None  # (ns, 4) parameter sub-boxes over PARAM_NAMES (lower corners)
    phi: np.ndarray | None = None  # (ns, 4) upper corners
    dE: np.ndarray | None = None  # (14, 7) enclosure of the Jacobian entries' derivatives over the region
    T: np.ndarray | None = None  # grid coordinates y = T x (None = identity)
    Tinv: np.ndarray | None = None
    model_error: object | None = None  # additive per-step bound (lo, hi, force) -> (n, 4), state coordinates
    fp_env: np.ndarray | None = None  # (4,) |fl64 step − step| over the region (the env's own rounding)
    acc_tables: dict | None = None  # refine factor -> (mid, rad (nth, nthd, k, 4), e4 mid, e4 rad (…, ns, 4))

    def blocks_of(self, idx):
        if self.T is not None:
            return np.zeros((idx.shape[0], 2), np.int64)
        return idx[:, [2, 3]]

    def _to_x(self, z, h):
        """Cell centres and the half widths of their state-space bounding boxes."""
        if self.T is None:
            return z, np.broadcast_to(h, z.shape)
        return z @ self.Tinv.T, np.broadcast_to(np.abs(self.Tinv) @ h, z.shape)

    def _finish(self, yx, epsx, zx, hx, me_force):
        """Add the env rounding, our float floor and the additive model error; map to grid coordinates."""
        eps = epsx + self.fp_env + FP_FLOOR * (1 + np.abs(yx))
        if self.model_error is not None:
            eps = eps + _checked_error(self.model_error, zx - hx, zx + hx, me_force)
        if self.T is None:
            return yx, eps
        y = yx @ self.T.T
        return y, eps @ np.abs(self.T).T + FP_FLOOR * (1 + np.abs(y))

    def _jets_x(self, zx, force):
        """Interval AD at the centres (state coordinates) over every parameter sub-box."""
        from shieldkit.safety.certify.tables import hull_increment, point_jets

        jets = point_jets(zx[:, 2], zx[:, 3], force, self.params, self.plo, self.phi, self.dE)
        inc_m, inc_r = hull_increment(jets["tacc"])
        return jets, inc_m, inc_r

    def _positions(self, zx, inc_m):
        tau = self.params.tau
        y = zx.copy()
        y[:, 0] += tau * zx[:, 1]
        y[:, 2] += tau * zx[:, 3]
        return y + inc_m


@dataclass(frozen=True)
class CartPoleBox(_CartPole):
    """Discrete forces on the cart-pole: parameter-box enclosure (item 1) ⊕ model error, bound 4' on D."""

    def sub_index(self, idx, offs=None, kf=1):
        if offs is None:
            return idx[:, [2, 3]]
        return (idx[:, None, [2, 3]] * kf + offs[None][:, :, [2, 3]]).reshape(-1, 2)

    def predict(self, z, h, force, f, sub_idx):
        zx, hx = self._to_x(z, h)
        if self.acc_tables is not None and sub_idx is not None and f in self.acc_tables and self.T is None:
            mid, rad, em, er = self.acc_tables[f]
            ai = np.argmax(force[:, None] == self.forces[None, :], axis=1)
            i, j = sub_idx[:, 0], sub_idx[:, 1]
            inc_m, inc_r, e4m, e4r = mid[i, j, ai], rad[i, j, ai], em[i, j, ai], er[i, j, ai]
        else:
            jets, inc_m, inc_r = self._jets_x(zx, force)
            e4m, e4r = interval_mid_rad(*jets["e4"])
        y, eps = self._finish(self._positions(zx, inc_m), inc_r, zx, hx, force)
        return y, eps, (e4m, e4r)

    def increment(self, z, h, y, eps, eta, extra, parts=None):
        if self.dE is None:
            return None
        return increment_first_order(self, z, h, y, eps, eta, *extra, parts=parts)


@dataclass(frozen=True)
class SaturatedLaw(_CartPole):
    """u = clip(K m, ±u_max) on the measured state m: one action column, bound 4'' on D."""

    K: np.ndarray | None = None  # (4,) state coordinates
    u_max: float = 0.0
    dinp: np.ndarray | None = None  # (nth, nthd, 4) |∂f/∂u| blocks
    noise_x: np.ndarray | None = None  # |measured − true| in state coordinates (the input noise is K n)

    continuous: ClassVar[bool] = True

    @property
    def n_actions(self) -> int:
        return 1

    def eval_cells(self, z, h, idx, actions, f=1, sub_idx=None):
        if self.hpad is not None:
            h = h + self.hpad
        blk = self.blocks_of(idx)
        eta_x = np.einsum("nij,j->ni", self.abar[blk[:, 0], blk[:, 1]], h)
        K = self.K  # state coordinates
        Ky = K if self.T is None else K @ self.Tinv
        nx = self.noise if self.noise_x is None else self.noise_x
        kz = z @ Ky
        w = np.abs(Ky) @ h + np.abs(K) @ nx
        w = w * (1 + SLACK) + SLACK * np.abs(kz)  # |K(m − z)| bound, float error of kz and w
        um = self.u_max
        uc = np.clip(kz, -um, um)
        ulo, uhi = np.clip(kz - w, -um, um), np.clip(kz + w, -um, um)
        du = np.maximum(uc - ulo, uhi - uc)
        eta = eta_x + self.dinp[blk[:, 0], blk[:, 1]] * du[:, None]
        zx, hx = self._to_x(z, h)
        jets, inc_m, inc_r = self._jets_x(zx, uc)
        y, eps = self._finish(self._positions(zx, inc_m), inc_r, zx, hx, (ulo, uhi))
        U_abs, D, vmin, vmax = cell_bounds(self.P, self.absP, z, h, y, eps, eta)
        if self.dE is not None:
            e4 = interval_mid_rad(*jets["e4"])
            b = interval_mid_rad(*jets["b"])
            D = np.minimum(D, increment_saturated(self, z, h, kz, uc, du, y, eps, eta, *e4, *b))
        D = D + SLACK * vmax
        req, U, dec = requirement(U_abs, D, vmin, vmax)
        return req[:, None], U[:, None], D[:, None], dec[:, None], vmin, vmax
