"""Geometry of the quadratic level sets V(c) = {x : xᵀPx ≤ c}: constraint level, volume.

Used by the P design (synthesis) and by the certificate's level search (safety).
"""

from __future__ import annotations

from math import gamma, pi

import numpy as np

from shieldkit.synthesis.plant import NOMINAL, CartPoleParams


def constraint_level(P, state_bounds: dict) -> float:
    """Largest c with the bounding box of V(c) inside |x_k| <= bound_k ({k: bound_k}; inf if none)."""
    Pinv = np.linalg.inv(np.asarray(P, float))
    cs = [b**2 / Pinv[k, k] for k, b in state_bounds.items()]
    return float(min(cs)) if cs else np.inf


def cartpole_state_bounds(params: CartPoleParams = NOMINAL) -> dict:
    """CartPole-v1's termination box as {state index: bound}: |x| ≤ x_threshold, |θ| ≤ theta_threshold."""
    return {0: params.x_threshold, 2: params.theta_threshold}


def ellipsoid_volume(P, c: float) -> float:
    """Volume of {xᵀPx <= c}."""
    P = np.asarray(P, float)
    d = P.shape[0]
    if not c > 0:
        return 0.0
    return float(pi ** (d / 2) / gamma(d / 2 + 1) * c ** (d / 2) / np.sqrt(np.linalg.det(P)))
