"""Continuous-force projection of the shield: the admissible interval and the QP (docs/shield.md).

The cart-pole's Euler step is affine in the force, x⁺_nom = a(x̂) + b(x̂) u
(:func:`cartpole_affine`), so {u : ‖a + b u‖_P ≤ ρ} is an interval (:func:`admissible_interval`)
and the minimal-norm projection onto it is a clip; :func:`project_qp` solves the m-input case.
"""

from __future__ import annotations

import math

import numpy as np

from shieldkit.synthesis import plant


def admissible_interval(a, b, P, rho, low, high):
    """Interval {u ∈ [low, high] : ‖a + b u‖_P ≤ rho} for scalar u, or None if empty.

    ``(a + b u)ᵀP(a + b u) ≤ rho²`` is the quadratic α u² + 2β u + γ ≤ 0 with
    α = bᵀPb, β = aᵀPb, γ = aᵀPa − rho².
    """
    a = np.asarray(a, float).ravel()
    b = np.asarray(b, float).ravel()
    P = np.asarray(P, float)
    return _interval(float(a @ P @ a), float(a @ P @ b), float(b @ P @ b), float(rho), float(low), float(high))


def _interval(aPa, aPb, bPb, rho, low, high):
    if not (rho >= 0.0) or not math.isfinite(rho):
        return None
    gamma = aPa - rho * rho
    if bPb <= 1e-300:  # u has no effect: admissible everywhere or nowhere
        return (low, high) if gamma <= 0.0 else None
    disc = aPb * aPb - bPb * gamma
    if disc < 0.0:
        return None
    sq = math.sqrt(disc)
    q = -(aPb + math.copysign(sq, aPb))  # numerically stable roots q/α and γ/q
    if q == 0.0:
        r1 = r2 = 0.0
    else:
        r1, r2 = q / bPb, gamma / q
    lo, hi = max(min(r1, r2), low), min(max(r1, r2), high)
    if lo > hi:
        return None
    return lo, hi


def project_interval(u_hat, a, b, P, rho, low, high):
    """Closed-form minimal-norm projection of a scalar proposal: clip onto the interval.

    Returns the projected u (float) or None if the admissible interval is empty.
    """
    iv = admissible_interval(a, b, P, rho, low, high)
    if iv is None:
        return None
    return float(min(max(float(u_hat), iv[0]), iv[1]))


def project_qp(u_hat, a, B, P, rho, low, high, solver: str = "CLARABEL"):
    """General m-input projection: min ‖u − û‖² s.t. ‖a + B u‖_P ≤ rho, low ≤ u ≤ high.

    Solved with cvxpy (Clarabel by default).  Returns u (m,) or None when the problem
    is infeasible or the solver fails (the caller then uses the backup).
    """
    import cvxpy as cp  # heavy import: only on this path

    u_hat = np.atleast_1d(np.asarray(u_hat, float))
    a = np.asarray(a, float).ravel()
    B = np.asarray(B, float).reshape(a.size, -1)
    m = B.shape[1]
    if not np.all(np.isfinite(u_hat)) or not (rho >= 0) or not np.isfinite(rho):
        return None
    L = np.linalg.cholesky((np.asarray(P, float) + np.asarray(P, float).T) / 2).T  # P = LᵀL
    u = cp.Variable(m)
    cons = [cp.norm(L @ a + (L @ B) @ u, 2) <= rho, u >= np.broadcast_to(low, (m,)),
            u <= np.broadcast_to(high, (m,))]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_hat)), cons)
    try:
        prob.solve(solver=solver)
    except Exception:
        return None
    if prob.status not in ("optimal",) or u.value is None:
        return None
    out = np.clip(np.asarray(u.value, float), low, high)
    # The solver's tolerance may leave u slightly outside the ball: shrink toward
    # feasibility by re-checking; refuse if it is violated by more than 1e-7 relative.
    val = float(np.sqrt(max(0.0, (a + B @ out) @ P @ (a + B @ out))))
    if val > rho * (1 + 1e-7) + 1e-9:
        return None
    return out


def affine_terms(x, x_dot, theta, theta_dot, params: dict, lib=np):
    """``(a, b)`` as 4-tuples with ``plant.step(x, u) = a + b u`` at nominal ``params``.

    The Euler step of :func:`shieldkit.synthesis.plant.step` with the accelerations of
    :func:`~shieldkit.synthesis.plant.accelerations` (one formula) at u = 0 and u = 1; b is
    step(1) − step(0), component by component.  The arguments are (N,) arrays (``lib=np``) or
    Python floats (``lib=math``: the shield's one-state path, no numpy call).
    """
    kw = {k: params[k] for k in ("gravity", "masscart", "masspole", "length")}
    tau = params["tau"]
    xacc0, thacc0 = plant.accelerations(theta, theta_dot, 0.0, lib=lib, **kw)
    xacc1, thacc1 = plant.accelerations(theta, theta_dot, 1.0, lib=lib, **kw)
    a1, a3 = x_dot + tau * xacc0, theta_dot + tau * thacc0
    a = (x + tau * x_dot, a1, theta + tau * theta_dot, a3)
    zero = 0.0 * x
    return a, (zero, (x_dot + tau * xacc1) - a1, zero, (theta_dot + tau * thacc1) - a3)


def cartpole_affine(X, params: dict) -> tuple[np.ndarray, np.ndarray]:
    """Batch ``(a, b)`` with ``plant.step(X, u) = a + b u`` at nominal ``params``: (N,4), (N,4)."""
    X = np.atleast_2d(np.asarray(X, float))
    a, b = affine_terms(X[:, 0], X[:, 1], X[:, 2], X[:, 3], params)
    return np.stack(a, axis=-1), np.stack(b, axis=-1)
