r"""Plant error models of the grid certificate: one small Protocol, four models.

A model answers one question for the driver (:mod:`.driver`): given cell centers ``z`` (N, d)
in grid coordinates, half widths ``h`` and grid multi-indices, what are the per-action bounds
(req, U, D, decreasing, V_min, V_max) of items 3–6 of :mod:`shieldkit.safety.certify`?  The
models differ only in how they predict the next center (ŷ, ε) and which increment bound
tightens D:

* :class:`GenericStep` — any x⁺ = step_fn(x, u) with a user bound of |∂f/∂x − I| (exact
  small cases, other plants);
* :class:`CartPoleBox` — the cart-pole over the parameter box (robust worst case at
  parameter samples + the sound sampling margin), with the exact-gradient bound 4';
* :class:`CartPoleGPBand` — the same with the GP band ŷ = h + μ, ε = βσ;
* :class:`SaturatedLaw` — the continuous law u = clip(K m, ±u_max): one action column,
  the closed-loop bound 4'' (box or GP band centre prediction).

Models are frozen dataclasses (picklable: the backends ship them to worker processes).  Build
the cart-pole ones with :func:`shieldkit.safety.certify.tables.cartpole_model`.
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
)
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.plant import CartPoleParams, step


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

    def increment(self, z, h, force, y, eps, eta, f, sub_idx):
        """A tighter bound of D (or None): item 4' for the cart-pole."""
        return None

    def eval_cells(self, z, h, idx, actions, f=1, sub_idx=None):
        blk = self.blocks_of(idx)
        abar = self.abar[blk[:, 0], blk[:, 1]]  # (N, d, d)
        eta = np.einsum("nij,j->ni", abar, h)
        acts = range(self.n_actions) if actions is None else [None]
        outs = []
        for a in acts:
            force = self.forces[actions] if a is None else np.full(z.shape[0], self.forces[a])
            y, eps = self.center_prediction(z, force, blk, f, sub_idx)
            U_abs, D, vmin, vmax = cell_bounds(self.P, self.absP, z, h, y, eps, eta)
            D1 = self.increment(z, h, force, y, eps, eta, f, sub_idx)
            if D1 is not None:
                D = np.minimum(D, D1)
            outs.append((*requirement(U_abs, D, vmin, vmax), D))
        req, U, dec, D = (np.stack([o[i] for o in outs], 1) for i in range(4))
        return req, U, D, dec, vmin, vmax


@dataclass(frozen=True)
class GenericStep(_Base):
    """x⁺ = step_fn(x, u) (batch (N, d), (N,) → (N, d)); ``model_error`` (x, u) → (N, d) bound of |f_true − f|."""

    step_fn: object = None
    model_error: object | None = None

    def center_prediction(self, z, force, blk, f=1, sub_idx=None):
        y = np.asarray(self.step_fn(z, force), float)
        eps = np.zeros_like(y) if self.model_error is None else np.asarray(self.model_error(z, force), float)
        return y, eps


@dataclass(frozen=True)
class _CartPole(_Base):
    params: CartPoleParams = None
    psamples: np.ndarray | None = None  # (Np, 4) over PARAM_NAMES
    pspacing: np.ndarray | None = None  # (4,)
    dpar: np.ndarray | None = None  # (nth, nthd, 4, 4) |∂f/∂p| blocks
    dE: np.ndarray | None = None  # (14, 7) global derivative bound of the Jacobian entries (lipschitz)
    T: np.ndarray | None = None  # grid coordinates y = T x (None = identity)
    Tinv: np.ndarray | None = None
    gp: object | None = None  # band with predict/beta/feature_index
    gp_tables: dict | None = None  # refine factor -> (mu (nth*f, nthd*f, k, 4), sig, forces); "beta"
    acc_tables: dict | None = None  # refine factor -> (mid (nth, nthd, k, 4), half, e4 (nth, nthd, k, ns, 4))

    def blocks_of(self, idx):
        if self.T is not None:
            return np.zeros((idx.shape[0], 2), np.int64)
        return idx[:, [2, 3]]

    def center_prediction(self, z, force, blk, f=1, sub_idx=None):
        """(ŷ, ε) at centers z (N, d) (grid coordinates) for per-row commanded forces ``force`` (N,)."""
        if self.T is not None:
            y, eps = self.center_prediction_x(z @ self.Tinv.T, force, blk, f, sub_idx)
            return y @ self.T.T, eps @ np.abs(self.T).T
        return self.center_prediction_x(z, force, blk, f, sub_idx)

    def center_prediction_x(self, z, force, blk, f=1, sub_idx=None):
        """Robust worst case over the parameter box (item 1, no GP), in state coordinates."""
        p = self.params
        if self.acc_tables is not None and sub_idx is not None and f in self.acc_tables:
            mid, half, _ = self.acc_tables[f]
            ai = np.argmax(force[:, None] == self.forces[None, :], axis=1)
            tau = p.tau
            y = z.copy()
            y[:, 0] += tau * z[:, 1]
            y[:, 2] += tau * z[:, 3]
            y += mid[sub_idx[:, 0], sub_idx[:, 1], ai]
            return y, half[sub_idx[:, 0], sub_idx[:, 1], ai]
        S = self.psamples  # (Np, 4)
        zz = z[:, None, :]
        ff = force[:, None] * S[None, :, 3]
        ys = step(np.broadcast_to(zz, (z.shape[0], S.shape[0], z.shape[1])), ff, p,
                  masspole=S[None, :, 0], length=S[None, :, 1], masscart=S[None, :, 2])
        ymin, ymax = ys.min(axis=1), ys.max(axis=1)
        dpar = self.dpar[blk[:, 0], blk[:, 1]]  # (N, 4, 4)
        eps = (ymax - ymin) / 2 + (dpar * (self.pspacing / 2)[None, None, :]).sum(-1)
        return (ymax + ymin) / 2, eps


@dataclass(frozen=True)
class CartPoleBox(_CartPole):
    """Discrete forces on the cart-pole, parameter-box worst case (item 1), bound 4' on D."""

    def sub_index(self, idx, offs=None, kf=1):
        if offs is None:
            return idx[:, [2, 3]]
        return (idx[:, None, [2, 3]] * kf + offs[None][:, :, [2, 3]]).reshape(-1, 2)

    def increment(self, z, h, force, y, eps, eta, f, sub_idx):
        if self.dE is None:
            return None
        return increment_first_order(self, z, h, force, y, eps, eta, f, sub_idx)


@dataclass(frozen=True)
class CartPoleGPBand(CartPoleBox):
    """Discrete forces, GP band: ŷ = h_nom(z, u) + μ(z, u), ε = β σ(z, u) (item 1, GP)."""

    def center_prediction_x(self, z, force, blk, f=1, sub_idx=None):
        y = step(z, force, self.params)
        mu = np.empty_like(y)
        sig = np.empty_like(y)
        for fv in np.unique(force):
            sel = force == fv
            mu[sel], sig[sel] = self._lookup(z[sel], fv, f, sub_idx[sel] if sub_idx is not None else None)
        beta = float(self.gp.beta if self.gp is not None else self.gp_tables["beta"])
        return y + mu, beta * np.asarray(sig)

    def _lookup(self, z, a_force, f, sub_idx):
        """GP mean/std at centers z for one action force; ``sub_idx`` (N, 2) (θ, θ̇) indices at factor f."""
        if self.gp_tables is not None and f in self.gp_tables:
            mu_t, sig_t, forces = self.gp_tables[f]
            ai = int(np.flatnonzero(np.isclose(forces, a_force))[0])
            return mu_t[sub_idx[:, 0], sub_idx[:, 1], ai], sig_t[sub_idx[:, 0], sub_idx[:, 1], ai]
        Z = np.column_stack([z, np.broadcast_to(a_force, z.shape[:1])])
        feats = list(getattr(self.gp, "feature_index", range(Z.shape[1])))
        uniq, inv = np.unique(Z[:, feats], axis=0, return_inverse=True)
        Zu = np.zeros((uniq.shape[0], Z.shape[1]))
        Zu[:, feats] = uniq
        mu, sig = self.gp.predict(Zu)
        inv = np.asarray(inv).ravel()
        return np.asarray(mu)[inv], np.asarray(sig)[inv]


@dataclass(frozen=True)
class SaturatedLaw(_CartPole):
    """u = clip(K m, ±u_max) on the measured state m: one action column, bound 4'' on D."""

    K: np.ndarray | None = None  # (4,) state coordinates
    u_max: float = 0.0
    dinp: np.ndarray | None = None  # (nth, nthd, 4) |∂f/∂u| blocks
    noise_x: np.ndarray | None = None  # δ in state coordinates (the input noise is K n)

    continuous: ClassVar[bool] = True

    @property
    def n_actions(self) -> int:
        return 1

    def center_prediction_x(self, z, force, blk, f=1, sub_idx=None):
        if self.gp is None:
            return super().center_prediction_x(z, force, blk, f, sub_idx)
        y = step(z, force, self.params)
        mu, sig = self.gp.predict(np.column_stack([z, force]))
        return y + mu, float(self.gp.beta) * np.asarray(sig)

    def eval_cells(self, z, h, idx, actions, f=1, sub_idx=None):
        blk = self.blocks_of(idx)
        eta_x = np.einsum("nij,j->ni", self.abar[blk[:, 0], blk[:, 1]], h)
        K = self.K  # state coordinates
        Ky = K if self.T is None else K @ self.Tinv
        nx = self.noise if self.noise_x is None else self.noise_x
        kz = z @ Ky
        w = np.abs(Ky) @ h + np.abs(K) @ nx
        um = self.u_max
        uc = np.clip(kz, -um, um)
        du = np.maximum(uc - np.clip(kz - w, -um, um), np.clip(kz + w, -um, um) - uc)
        eta = eta_x + self.dinp[blk[:, 0], blk[:, 1]] * du[:, None]
        y, eps = self.center_prediction(z, uc, blk, f, sub_idx)
        U_abs, D, vmin, vmax = cell_bounds(self.P, self.absP, z, h, y, eps, eta)
        if self.dE is not None:
            D = np.minimum(D, increment_saturated(self, z, h, kz, uc, du, y, eps, eta))
        req, U, dec = requirement(U_abs, D, vmin, vmax)
        return req[:, None], U[:, None], D[:, None], dec[:, None], vmin, vmax
