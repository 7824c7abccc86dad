"""Elementwise Jacobian bounds and Lipschitz constants for the grid certificate.

The cart-pole Euler step is ``f(x, u; p) = x + tau * phi(theta, theta_dot, u; p)``
with ``phi = (x_dot, x_acc, theta_dot, theta_acc)``.  Its state Jacobian is the
identity plus ``tau * d phi / d x``, and the only non-constant entries depend on
``v = (theta, theta_dot, u, p)`` alone:

    (J - I)[1, 2] = tau d x_acc / d theta       (J - I)[1, 3] = tau d x_acc / d theta_dot
    (J - I)[3, 2] = tau d th_acc / d theta      (J - I)[3, 3] = tau d th_acc / d theta_dot
    (J - I)[0, 1] = (J - I)[2, 3] = tau         (all other entries 0).

**Bound over a box of v (the soundness argument).**  Let ``E(v)`` be any of these
entries (or a parameter / input derivative ``d f / d p_j``, ``d f / d u``).  We
evaluate ``E`` on a regular sample grid of the box with spacing ``s_k`` per
coordinate.  Every point of the box is within ``s_k / 2`` of a sample point in
every coordinate, so by the mean value theorem

    |E(v)| <= max_samples |E| + sum_k (s_k / 2) * max_box |dE / dv_k|.

The derivative bound ``max_box |dE/dv_k|`` is itself taken as ``safety`` (>= 2)
times the maximum of the exact casadi derivative (the Hessian of the dynamics)
on a dense grid of the whole region.  That factor is the one non-rigorous step:
it assumes the second derivatives of the smooth cart-pole accelerations vary by
less than a factor ``safety`` between dense sample points; the tests check the
result against much denser random sampling.  Coordinates that are exact
singletons (a parameter without uncertainty, the discrete forces without a
force-gain interval) get spacing 0 and add nothing.

Per-block bounds: the certificate uses one bound per (theta, theta_dot) grid
cell (:func:`cartpole_block_bounds`), which is much tighter than one bound on
the whole box because ``d x_acc / d theta`` etc. vary strongly with theta.

Lipschitz constants (:func:`lipschitz_constants`), stored with the certificate:

* ``L_v = 2 sqrt(lambda_max(P) c_n)``: max of ``|grad V| = |2 P x|`` on V(c_n);
* ``L_f = ||J_bar||_2``: every matrix ``J`` with ``|J| <= J_bar`` elementwise has
  ``||J||_2 <= || |J| ||_2 <= ||J_bar||_2`` (Perron–Frobenius monotonicity);
* ``L_pi`` (0 for the per-cell table, ``||K||_2`` for linear feedback);
* ``L_dv = L_v L_f (L_pi + 1) + L_v`` and ``tau`` = Euclidean cell diameter.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams, accelerations

#: uncertain parameters the cart-pole bounds understand (``force_gain`` scales the force).
PARAM_NAMES = ("masspole", "length", "masscart", "force_gain")
#: entries of ``J - I`` that depend on v, as (row, col)
VARIABLE_ENTRIES = ((1, 2), (1, 3), (3, 2), (3, 3))


@lru_cache(maxsize=8)
def _entry_function(tau: float, gravity: float) -> ca.Function:
    """casadi ``v -> (E, dE/dv)`` with v = (theta, theta_dot, u, masspole, length, masscart, gain).

    E = [4 variable entries of J - I, d f1/d p (4), d f3/d p (4), d f1/du, d f3/du] (14,).
    """
    v = ca.SX.sym("v", 7)
    th, thd, u, mp, ln, mc, gain = (v[i] for i in range(7))
    xacc, thacc = accelerations(th, thd, gain * u, gravity=gravity, masscart=mc, masspole=mp, length=ln, lib=ca)
    f1 = tau * xacc  # row 1 of f - x, minus the x_dot part (constant Jacobian)
    f3 = tau * thacc
    e = ca.vertcat(
        ca.jacobian(f1, th),
        ca.jacobian(f1, thd),
        ca.jacobian(f3, th),
        ca.jacobian(f3, thd),
        ca.jacobian(f1, v[3:7]).T,
        ca.jacobian(f3, v[3:7]).T,
        ca.jacobian(f1, u),
        ca.jacobian(f3, u),
    )
    return ca.Function("E", [v], [e, ca.jacobian(e, v)])


@lru_cache(maxsize=8)
def _jac_function(tau: float, gravity: float) -> ca.Function:
    """casadi ``v -> the 4 variable entries of J - I`` (no derivatives; the hot path)."""
    v = ca.SX.sym("v", 7)
    th, thd, u, mp, ln, mc, gain = (v[i] for i in range(7))
    xacc, thacc = accelerations(th, thd, gain * u, gravity=gravity, masscart=mc, masspole=mp, length=ln, lib=ca)
    f1, f3 = tau * xacc, tau * thacc
    e = ca.vertcat(ca.jacobian(f1, th), ca.jacobian(f1, thd), ca.jacobian(f3, th), ca.jacobian(f3, thd))
    return ca.Function("J4", [v], [e])


def _eval_jac_entries(tau: float, gravity: float, V: np.ndarray) -> np.ndarray:
    """(N, 7) points → (N, 4) variable entries of the step Jacobian minus I."""
    fn = _jac_function(float(tau), float(gravity))
    return np.array(fn.map(V.shape[0])(V.T), float).T


def _eval_entries(tau: float, gravity: float, V: np.ndarray, chunk: int = 200_000):
    """Evaluate E (N, 14) and dE/dv (N, 14, 7) on points V (N, 7)."""
    fn = _entry_function(float(tau), float(gravity))
    Es, Hs = [], []
    for s in range(0, V.shape[0], chunk):
        blk = V[s : s + chunk]
        n = blk.shape[0]
        e, h = fn.map(n)(blk.T)
        Es.append(np.array(e, float).T)
        Hs.append(np.array(h, float).reshape(14, n, 7).transpose(1, 0, 2))
    return np.concatenate(Es), np.concatenate(Hs)


def _param_intervals(params: CartPoleParams, param_box: dict | None) -> np.ndarray:
    """(4, 2) intervals of (masspole, length, masscart, force_gain)."""
    nominal = {"masspole": params.masspole, "length": params.length, "masscart": params.masscart, "force_gain": 1.0}
    box = dict(param_box or {})
    unknown = set(box) - set(PARAM_NAMES)
    if unknown:
        raise ConfigError(f"param_box: unknown parameter(s) {sorted(unknown)}; allowed {PARAM_NAMES}")
    out = np.empty((4, 2))
    for i, name in enumerate(PARAM_NAMES):
        lo, hi = box.get(name, (nominal[name], nominal[name]))
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
            raise ConfigError(f"param_box.{name}: need finite lo <= hi, got ({lo}, {hi})")
        if lo <= 0:
            raise ConfigError(f"param_box.{name}: must be positive, got lo={lo}")
        out[i] = (lo, hi)
    return out


def _axis(lo: float, hi: float, n: int) -> tuple[np.ndarray, float]:
    if hi <= lo:
        return np.array([lo]), 0.0
    return np.linspace(lo, hi, n), (hi - lo) / (n - 1)


@dataclass(frozen=True)
class DerivativeBound:
    """Global bound on |dE/dv| over the whole region (safety factor included): (14, 7)."""

    dE: np.ndarray
    safety: float


def global_derivative_bound(
    theta_range, theta_dot_range, forces, params: CartPoleParams = NOMINAL, param_box=None,
    n_dense: int = 41, n_param: int = 5, safety: float = 2.0,
) -> DerivativeBound:
    """``safety`` x max |dE/dv| on a dense grid of (theta, theta_dot, u, params)."""
    if safety < 2.0:
        raise ConfigError(f"safety: the derivative safety factor must be >= 2, got {safety}")
    pint = _param_intervals(params, param_box)
    ths, _ = _axis(*theta_range, n_dense)
    thds, _ = _axis(*theta_dot_range, n_dense)
    us = np.unique(np.asarray(forces, float))
    pax = [_axis(lo, hi, n_param)[0] for lo, hi in pint]
    V = np.array(list(itertools.product(ths, thds, us, *pax)))
    _, H = _eval_entries(params.tau, params.gravity, V)
    return DerivativeBound(dE=safety * np.abs(H).max(axis=0), safety=safety)


def block_entry_bounds(
    theta_edges, theta_dot_edges, forces, params: CartPoleParams = NOMINAL, param_box=None,
    n_block: int = 3, n_param: int = 3, deriv: DerivativeBound | None = None,
) -> np.ndarray:
    """Sound bounds of |E| per (theta, theta_dot) block: (n_th, n_thd, 14).

    ``theta_edges`` (n_th + 1,), ``theta_dot_edges`` (n_thd + 1,): block boundaries.
    ``forces``: the nominal forces of the actions (each scaled by ``force_gain``
    in the dynamics, so a force-gain interval is a parameter interval).
    """
    te = np.asarray(theta_edges, float)
    de = np.asarray(theta_dot_edges, float)
    if deriv is None:
        deriv = global_derivative_bound((te[0], te[-1]), (de[0], de[-1]), forces, params, param_box)
    pint = _param_intervals(params, param_box)
    us = np.unique(np.asarray(forces, float))
    paxes = [_axis(lo, hi, n_param) for lo, hi in pint]
    p_sp = np.array([s for _, s in paxes])
    pts_p = np.array(list(itertools.product(*[a for a, _ in paxes])))  # (np, 4)
    # relative in-block offsets
    t = np.linspace(0.0, 1.0, n_block)
    n_th, n_thd = te.size - 1, de.size - 1
    TH = te[:-1, None] + np.outer(np.diff(te), t)  # (n_th, n_block)
    TD = de[:-1, None] + np.outer(np.diff(de), t)
    # all sample points: (n_th, n_block, n_thd, n_block, n_u, n_p)
    th_g, ta_g, td_g, tb_g, u_g, p_g = np.meshgrid(
        np.arange(n_th), np.arange(n_block), np.arange(n_thd), np.arange(n_block),
        np.arange(us.size), np.arange(pts_p.shape[0]), indexing="ij",
    )
    V = np.column_stack([
        TH[th_g.ravel(), ta_g.ravel()], TD[td_g.ravel(), tb_g.ravel()], us[u_g.ravel()], pts_p[p_g.ravel()],
    ])
    E, _ = _eval_entries(params.tau, params.gravity, V)
    E = np.abs(E).reshape(n_th, n_block, n_thd, n_block, us.size * pts_p.shape[0], 14).max(axis=(1, 3, 4))
    # spacing per coordinate: theta/theta_dot sample spacing per block; u 0; params
    s_th = np.diff(te) / (n_block - 1)
    s_td = np.diff(de) / (n_block - 1)
    dE = deriv.dE  # (14, 7)
    margin = (
        (s_th[:, None, None] / 2) * dE[None, None, :, 0]
        + (s_td[None, :, None] / 2) * dE[None, None, :, 1]
        + (p_sp / 2 * dE[:, 3:7]).sum(axis=1)[None, None, :]
    )
    return E + margin


def hessian_bounds(dE: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(14, 7) derivative bound of the entries → (H1, H3) (4, 4): bounds of the (θ, θ̇) Hessian
    of rows 1 and 3 of the step (zero elsewhere), for the Taylor remainder ½ dᵀH d."""
    dE = np.asarray(dE)
    H1 = np.zeros((4, 4))
    H3 = np.zeros((4, 4))
    H1[2, 2], H1[2, 3], H1[3, 2], H1[3, 3] = dE[0, 0], max(dE[0, 1], dE[1, 0]), max(dE[0, 1], dE[1, 0]), dE[1, 1]
    H3[2, 2], H3[2, 3], H3[3, 2], H3[3, 3] = dE[2, 0], max(dE[2, 1], dE[3, 0]), max(dE[2, 1], dE[3, 0]), dE[3, 1]
    return H1, H3


def entries_to_abar(E: np.ndarray, tau: float) -> np.ndarray:
    """(…, 14) entry bounds → (…, 4, 4) bound of |J - I| (state Jacobian of the step minus I)."""
    E = np.asarray(E)
    A = np.zeros(E.shape[:-1] + (4, 4))
    A[..., 0, 1] = tau
    A[..., 2, 3] = tau
    for k, (i, j) in enumerate(VARIABLE_ENTRIES):
        A[..., i, j] = E[..., k]
    return A


def entries_to_param_bound(E: np.ndarray) -> np.ndarray:
    """(…, 14) → (…, 4, 4) bound of |d f / d p| (rows = state, cols = PARAM_NAMES)."""
    E = np.asarray(E)
    D = np.zeros(E.shape[:-1] + (4, 4))
    D[..., 1, :] = E[..., 4:8]
    D[..., 3, :] = E[..., 8:12]
    return D


def entries_to_input_bound(E: np.ndarray) -> np.ndarray:
    """(…, 14) → (…, 4) bound of |d f / d u| (for a unit gain; multiply by the gain bound)."""
    E = np.asarray(E)
    b = np.zeros(E.shape[:-1] + (4,))
    b[..., 1] = E[..., 12]
    b[..., 3] = E[..., 13]
    return b


def jacobian_bound(
    theta_range, theta_dot_range, forces, params: CartPoleParams = NOMINAL, param_box=None,
    n_blocks: int = 1, **kw,
) -> np.ndarray:
    """Elementwise bound J_bar (4, 4) of |d f / d x| of the true step over the whole region.

    ``|J| <= I + |J - I|``, so J_bar = I + A_bar with A_bar the sound bound of |J - I|.
    """
    te = np.linspace(*theta_range, n_blocks + 1)
    de = np.linspace(*theta_dot_range, n_blocks + 1)
    E = block_entry_bounds(te, de, forces, params, param_box, **kw).max(axis=(0, 1))
    return np.eye(4) + entries_to_abar(E, params.tau)


def lipschitz_constants(P: np.ndarray, c_n: float, J_bar: np.ndarray, half_widths: np.ndarray,
                        L_pi: float = 0.0) -> dict:
    """The stored constants (see the module docstring). ``J_bar`` (4, 4) or (…, 4, 4) blocks."""
    P = np.asarray(P, float)
    Jb = np.asarray(J_bar, float).reshape(-1, P.shape[0], P.shape[0])
    Jmax = Jb.max(axis=0)
    L_v = 2.0 * float(np.sqrt(max(np.linalg.eigvalsh(P).max(), 0.0) * max(c_n, 0.0)))
    L_f = float(np.linalg.norm(Jmax, 2))
    L_dv = L_v * L_f * (L_pi + 1.0) + L_v
    tau = float(2.0 * np.linalg.norm(np.asarray(half_widths, float)))
    return {"L_v": L_v, "L_f": L_f, "L_pi": float(L_pi), "L_dv": L_dv, "tau": tau,
            "J_bar": Jmax.tolist()}
