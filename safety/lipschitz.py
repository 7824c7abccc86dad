"""Elementwise Jacobian and Hessian enclosures, and Lipschitz constants, for the grid certificates.

The cart-pole Euler step is ``f(x, u; p) = x + tau * phi(theta, theta_dot, u; p)``
with ``phi = (x_dot, x_acc, theta_dot, theta_acc)``.  Its state Jacobian is the
identity plus ``tau * d phi / d x``, and the only non-constant entries depend on
``v = (theta, theta_dot, u, p)`` alone (``u`` the nominal force, applied as ``u * force_gain``):

    (J - I)[1, 2] = tau d x_acc / d theta       (J - I)[1, 3] = tau d x_acc / d theta_dot
    (J - I)[3, 2] = tau d th_acc / d theta      (J - I)[3, 3] = tau d th_acc / d theta_dot
    (J - I)[0, 1] = (J - I)[2, 3] = tau         (all other entries 0).

``E`` (14,) collects these 4 entries, ``tau d acc / d p`` for both accelerations (4 + 4) and
``tau d acc / d u`` (2); ``dE`` (14, 7) is the derivative of each entry w.r.t. ``v``, i.e. the
second derivatives (Hessian) of the dynamics.

**Soundness: enclosures, not samples.**  Every bound here is computed by interval arithmetic
with outward rounding (:mod:`shieldkit.safety.intervals`): forward-mode automatic
differentiation whose coefficients are intervals, evaluated on the plant's own formula over a
box of ``(theta, theta_dot)`` × the parameter intervals × the force (each discrete force, or
the continuous force interval).  The result contains ``|E(v)|`` / ``|dE(v)|`` for *every* ``v``
in the box, with no sampling, margin or safety factor.  A region is split into blocks and the
worst block taken only for tightness (the union of the blocks is the region).

Per-block bounds: the certificates use one bound per (theta, theta_dot) grid block
(:func:`block_entry_bounds`), much tighter than one bound on the whole box because
``d x_acc / d theta`` etc. vary strongly with theta.

Lipschitz constants (:func:`lipschitz_constants`), stored with the certificate:

* ``L_v = 2 sqrt(lambda_max(P) c_n)``: max of ``|grad V| = |2 P x|`` on V(c_n);
* ``L_f = ||J_bar||_2``: every matrix ``J`` with ``|J| <= J_bar`` elementwise has
  ``||J||_2 <= || |J| ||_2 <= ||J_bar||_2`` (Perron–Frobenius monotonicity);
* ``L_pi`` (0 for the per-cell table, ``||K||_2`` for linear feedback);
* ``L_dv = L_v L_f (L_pi + 1) + L_v`` and ``tau`` = Euclidean cell diameter.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from shieldkit.safety.eigbound import gamma, lambda_max_upper
from shieldkit.safety.intervals import Interval, cartpole_derivative_enclosure, param_dict
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams, accelerations
from shieldkit.synthesis.validate import param_intervals

#: uncertain parameters the cart-pole bounds understand (``force_gain`` scales the force).
PARAM_NAMES = ("masspole", "length", "masscart", "force_gain")
#: entries of ``J - I`` that depend on v, as (row, col)
VARIABLE_ENTRIES = ((1, 2), (1, 3), (3, 2), (3, 3))


def _symbolic_entries(tau: float, gravity: float):
    """casadi symbol v = (theta, theta_dot, u, masspole, length, masscart, gain) and E(v) (14,)."""
    v = ca.SX.sym("v", 7)
    th, thd, u, mp, ln, mc, gain = (v[i] for i in range(7))
    xacc, thacc = accelerations(th, thd, gain * u, gravity=gravity, masscart=mc, masspole=mp, length=ln, lib=ca)
    f1, f3 = tau * xacc, tau * thacc  # rows 1 and 3 of f - x, minus the constant x_dot / theta_dot parts
    e = ca.vertcat(ca.jacobian(f1, th), ca.jacobian(f1, thd), ca.jacobian(f3, th), ca.jacobian(f3, thd),
                   ca.jacobian(f1, v[3:7]).T, ca.jacobian(f3, v[3:7]).T, ca.jacobian(f1, u), ca.jacobian(f3, u))
    return v, e


@lru_cache(maxsize=8)
def _entry_function(tau: float, gravity: float) -> ca.Function:
    """casadi ``v -> (E, dE/dv)`` (point values; the tests' reference for the enclosures)."""
    v, e = _symbolic_entries(tau, gravity)
    return ca.Function("E", [v], [e, ca.jacobian(e, v)])


@lru_cache(maxsize=8)
def _jac_function(tau: float, gravity: float) -> ca.Function:
    """casadi ``v -> the 4 variable entries of J - I`` (no derivatives; the hot path)."""
    v, e = _symbolic_entries(tau, gravity)
    return ca.Function("J4", [v], [e[:4]])


@lru_cache(maxsize=8)
def _point_function(tau: float, gravity: float) -> ca.Function:
    """casadi ``v -> E (14,)`` at a point (no derivatives of E; the plan certificate's hot path)."""
    v, e = _symbolic_entries(tau, gravity)
    return ca.Function("E14", [v], [e])


@lru_cache(maxsize=256)
def _mapped(kind: str, tau: float, gravity: float, n: int) -> ca.Function:
    """The casadi function mapped over n points, built once per (kind, n): the plan search calls
    with the same few point counts thousands of times, and ``Function.map`` rebuilds each call."""
    fn = (_point_function if kind == "point" else _jac_function)(tau, gravity)
    return fn.map(n)


def _eval_point_entries(tau: float, gravity: float, V: np.ndarray) -> np.ndarray:
    """(N, 7) points → (N, 14) entries E (exact derivatives at the points, float), by casadi: the
    tests' independent reference for :func:`shieldkit.safety.float_partials.point_entries`, which
    the plan certificate uses (its rounding is bounded)."""
    return np.asarray(_mapped("point", float(tau), float(gravity), V.shape[0])(V.T).full(), float).T


def _eval_jac_entries(tau: float, gravity: float, V: np.ndarray) -> np.ndarray:
    """(N, 7) points → (N, 4) variable entries of the step Jacobian minus I."""
    return np.asarray(_mapped("jac", float(tau), float(gravity), V.shape[0])(V.T).full(), float).T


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
    return param_intervals(params, param_box)


def _axis(lo: float, hi: float, n: int) -> tuple[np.ndarray, float]:
    if hi <= lo:
        return np.array([lo]), 0.0
    return np.linspace(lo, hi, n), (hi - lo) / (n - 1)


#: (acceleration, JET_VARS index) of each of the 14 entries of E
_ENTRY_VARS = ((0, 0), (0, 1), (1, 0), (1, 1), (0, 3), (0, 4), (0, 5), (0, 6),
               (1, 3), (1, 4), (1, 5), (1, 6), (0, 2), (1, 2))


#: pieces a continuous force range is split into (the union is the range; each piece is an
#: interval, so this only limits the dependency overestimation of the natural extension)
FORCE_PIECES = 16


def _force_arg(forces, continuous: bool):
    """Discrete force values (each its own enclosure), or interval pieces of a continuous range."""
    f = np.unique(np.asarray(forces, float).ravel())
    if continuous:
        edges = np.linspace(f.min(), f.max(), FORCE_PIECES + 1)
        edges[0], edges[-1] = f.min(), f.max()
        return [Interval(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return [float(v) for v in f]


def _block_jets(te, de, force, params, param_box, order):
    """Jets of (x_acc, θ_acc) on every (θ, θ̇) block of the edges (n_th * n_thd blocks, θ-major)."""
    te, de = np.asarray(te, float), np.asarray(de, float)
    T0, D0 = np.meshgrid(te[:-1], de[:-1], indexing="ij")
    T1, D1 = np.meshgrid(te[1:], de[1:], indexing="ij")
    lo = np.zeros((T0.size, 4))
    hi = np.zeros((T0.size, 4))
    lo[:, 2], lo[:, 3], hi[:, 2], hi[:, 3] = T0.ravel(), D0.ravel(), T1.ravel(), D1.ravel()
    return cartpole_derivative_enclosure(lo, hi, force, param_dict(params, param_box), order=order)


@dataclass(frozen=True)
class DerivativeBound:
    """Enclosure of |dE/dv| over a whole region: (14, 7) (rows: entries of E, cols: v)."""

    dE: np.ndarray
    region: dict


def global_derivative_bound(
    theta_range, theta_dot_range, forces, params: CartPoleParams = NOMINAL, param_box=None,
    n_sub: int = 16, continuous: bool = False,
) -> DerivativeBound:
    """Enclosure of max |dE/dv| (the dynamics' second derivatives) over the region (14, 7).

    The region is θ ∈ ``theta_range`` × θ̇ ∈ ``theta_dot_range`` × the parameter box × the
    forces (every value, or their interval hull when ``continuous``); it is split into
    ``n_sub`` × ``n_sub`` blocks for tightness.
    """
    te = np.linspace(*theta_range, n_sub + 1)
    de = np.linspace(*theta_dot_range, n_sub + 1)
    tau = params.tau
    dE = np.zeros((14, 7))
    for f in _force_arg(forces, continuous):
        jets = _block_jets(te, de, f, params, param_box, order=2)
        for k, (a, i) in enumerate(_ENTRY_VARS):
            dE[k] = np.maximum(dE[k], (tau * jets[a].h[:, i, :]).mag().max(axis=0))
    region = {"theta": [float(v) for v in theta_range], "theta_dot": [float(v) for v in theta_dot_range],
              "param_box": {k: list(v) for k, v in (param_box or {}).items()}}
    return DerivativeBound(dE=dE, region=region)


def block_entry_bounds(
    theta_edges, theta_dot_edges, forces, params: CartPoleParams = NOMINAL, param_box=None,
    continuous: bool = False,
) -> np.ndarray:
    """Enclosures of |E| per (theta, theta_dot) block: (n_th, n_thd, 14).

    ``theta_edges`` (n_th + 1,), ``theta_dot_edges`` (n_thd + 1,): block boundaries.
    ``forces``: the nominal forces of the actions (each scaled by ``force_gain`` in the
    dynamics, so a force-gain interval is a parameter interval); with ``continuous`` the
    force ranges over their interval hull.  Each entry holds for every state of the block,
    every force and every parameter in the box.
    """
    te, de = np.asarray(theta_edges, float), np.asarray(theta_dot_edges, float)
    tau = params.tau
    E = np.zeros(((te.size - 1) * (de.size - 1), 14))
    for f in _force_arg(forces, continuous):
        jets = _block_jets(te, de, f, params, param_box, order=1)
        for k, (a, i) in enumerate(_ENTRY_VARS):
            E[:, k] = np.maximum(E[:, k], (tau * jets[a].g[:, i]).mag())
    return E.reshape(te.size - 1, de.size - 1, 14)


def hessian_bounds(dE: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(14, 7) derivative bound of the entries → (H1, H3) (4, 4): bounds of the (θ, θ̇) Hessian
    of rows 1 and 3 of the step (zero elsewhere), for the Taylor remainder ½ dᵀH d."""
    dE = np.asarray(dE)
    H1 = np.zeros((4, 4))
    H3 = np.zeros((4, 4))
    H1[2, 2], H1[2, 3], H1[3, 2], H1[3, 3] = dE[0, 0], max(dE[0, 1], dE[1, 0]), max(dE[0, 1], dE[1, 0]), dE[1, 1]
    H3[2, 2], H3[2, 3], H3[3, 2], H3[3, 3] = dE[2, 0], max(dE[2, 1], dE[3, 0]), max(dE[2, 1], dE[3, 0]), dE[3, 1]
    return H1, H3


def hessian_enclosure(dE: np.ndarray, pidx=()) -> tuple[np.ndarray, np.ndarray]:
    """(14, 7) enclosure of |dE/dv| → (H1, H3) (2 + r, 2 + r): |Hessian| of rows 1 and 3 of the step
    in the variables (θ, θ̇, p_i for i in ``pidx``) (parameter order of ``PARAM_NAMES``).

    A mixed partial is enclosed twice (∂_a of entry b and ∂_b of entry a; equal by Schwarz):
    the smaller enclosure is taken, both being sound.
    """
    dE = np.asarray(dE)
    pidx = [int(i) for i in pidx]
    out = []
    for first, par in ((0, 4), (2, 8)):  # entry rows of (θ, θ̇) and of the parameters
        rows = [first, first + 1] + [par + i for i in pidx]
        cols = [0, 1] + [3 + i for i in pidx]
        M = dE[np.ix_(rows, cols)]
        out.append(np.minimum(M, M.T))
    return out[0], out[1]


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
    n_blocks: int = 1, continuous: bool = False,
) -> np.ndarray:
    """Elementwise bound J_bar (4, 4) of |d f / d x| of the true step over the whole region.

    ``|J| <= I + |J - I|``, so J_bar = I + A_bar with A_bar the sound bound of |J - I|.
    """
    te = np.linspace(*theta_range, n_blocks + 1)
    de = np.linspace(*theta_dot_range, n_blocks + 1)
    E = block_entry_bounds(te, de, forces, params, param_box, continuous).max(axis=(0, 1))
    return np.eye(4) + entries_to_abar(E, params.tau)


def lipschitz_constants(P: np.ndarray, c_n: float, J_bar: np.ndarray, half_widths: np.ndarray,
                        L_pi: float = 0.0) -> dict:
    """The stored constants (see the module docstring). ``J_bar`` (4, 4) or (…, 4, 4) blocks."""
    P = np.asarray(P, float)
    Jb = np.asarray(J_bar, float).reshape(-1, P.shape[0], P.shape[0])
    Jmax = Jb.max(axis=0)
    # proven upper bounds (eigbound), not LAPACK's float eigenvalue / singular value
    L_v = float(np.nextafter(2.0 * np.sqrt(float(lambda_max_upper(P)) * max(c_n, 0.0) * (1 + 2**-50)), np.inf))
    JtJ = Jmax.T @ Jmax
    aJ = np.abs(Jmax)
    rnd = gamma(Jmax.shape[0] + 2) * float(np.sqrt(((aJ.T @ aJ) ** 2).sum()))  # ‖fl(JᵀJ) − JᵀJ‖_F
    L_f = float(np.nextafter(np.sqrt((float(lambda_max_upper(JtJ)) + rnd) * (1 + 2**-50)), np.inf))
    L_dv = L_v * L_f * (L_pi + 1.0) + L_v
    tau = float(2.0 * np.linalg.norm(np.asarray(half_widths, float)))
    return {"L_v": L_v, "L_f": L_f, "L_pi": float(L_pi), "L_dv": L_dv, "tau": tau,
            "J_bar": Jmax.tolist()}
