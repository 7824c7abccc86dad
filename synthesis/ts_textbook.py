"""A 2-state textbook IT2 T-S example (Lam & Leung style) through the same API as the cart-pole."""

from __future__ import annotations

import numpy as np

from .errors import ConfigError
from .ts_base import IT2TSModel
from .ts_controller import PiecewiseLinearMF

__all__ = ["textbook_controller", "textbook_model"]


def textbook_model(
    a_param: float,
    b_param: float = 2.0,
    x1_max: float = 10.0,
    shift_interval: tuple[float, float] = (-1.0, 1.0),
    slope: float = 0.2,
) -> IT2TSModel:
    """A 2-state, 2-rule IT2 T-S example in the style of Lam & Leung.

    ``A_1 = [[2, -10], [1, 0]]``, ``B_1 = [[1], [0]]``, ``A_2 = [[a, -10], [1, 0]]``,
    ``B_2 = [[0], [b]]``; premise ``x_1`` on ``[-x1_max, x1_max]``.  The grade of rule 1
    is a sigmoid ``w_1 = 1 / (1 + exp(-slope (x_1 + s)))`` whose shift ``s`` is uncertain
    in ``shift_interval``; ``w_2 = 1 - w_1``.  Lower/upper grades are min/max over a
    dense sample of ``s`` (the sigmoid is monotone in s, so the sampled extremes are
    exact).  The two rules actuate different states, so the controller must know which
    rule dominates; with the (mismatched) ramp controller of :func:`textbook_controller`
    the LMIs are feasible only for ``a`` below a threshold that grows with tau (about
    -1.2 at tau = 0 and +2 at tau = 3 for the defaults): a bounded feasibility set in
    ``a`` that shows the sub-FOU effect.
    """
    s_lo, s_hi = (float(v) for v in shift_interval)
    if not (np.isfinite(s_lo) and np.isfinite(s_hi)) or s_hi < s_lo:
        raise ConfigError(f"textbook_model.shift_interval: empty or non-finite {shift_interval}")
    if not (np.isfinite(a_param) and np.isfinite(b_param)):
        raise ConfigError("textbook_model.a_param/b_param: must be finite")
    if not (np.isfinite(x1_max) and x1_max > 0):
        raise ConfigError(f"textbook_model.x1_max: need > 0, got {x1_max}")
    A = np.array([[[2.0, -10.0], [1.0, 0.0]], [[a_param, -10.0], [1.0, 0.0]]])
    B = np.array([[[1.0], [0.0]], [[0.0], [b_param]]])
    shifts = np.linspace(s_lo, s_hi, 41)

    def grade(z, s):
        x1 = np.asarray(z, float).reshape(-1)
        w1 = 1.0 / (1.0 + np.exp(-slope * (x1 + np.asarray(s, float))))
        return np.stack([w1, 1.0 - w1], axis=-1)

    def _all(z):
        x1 = np.asarray(z, float).reshape(-1)
        w1 = 1.0 / (1.0 + np.exp(-slope * (x1[:, None] + shifts[None, :])))
        return np.stack([w1, 1.0 - w1], axis=-1)

    meta = {"producer": "textbook_model", "a": float(a_param), "b": float(b_param),
            "x1_max": float(x1_max), "shift_interval": [s_lo, s_hi], "slope": float(slope)}
    return IT2TSModel(A, B, (0,), np.array([[-x1_max, x1_max]]),
                      lambda z: _all(z).min(axis=1), lambda z: _all(z).max(axis=1), meta,
                      grade=grade, uncertain=("shift", s_lo, s_hi))


def textbook_controller(x1_max: float = 10.0) -> PiecewiseLinearMF:
    """Two type-1 ramps in x_1 (deliberately not the model's sigmoids: imperfect matching)."""
    return PiecewiseLinearMF(np.array([-x1_max, x1_max]), np.array([[0.0, 1.0], [1.0, 0.0]]),
                             np.array([[0.0, 1.0], [1.0, 0.0]]), premise=0)
