r"""Action-aligned cell coordinates for the cart-pole: q = ẋ + k θ̇ instead of ẋ.

Why.  One action changes ẋ by τ·F·c_x(θ) and θ̇ by −τ·F·c_θ(θ) (c_x, c_θ > 0, the force
coefficients of Gymnasium's accelerations).  At θ = 0 their ratio is exactly
c_x / c_θ = (4/3)·l for every pole and cart mass (l = the pole's half length), so with
k = 4l/3 the combination q = ẋ + k θ̇ does not see the force at θ = 0, and nearly not
elsewhere (the force coefficient of q̇ is 1 − cos θ (4/3 − μ cos θ) / (4/3 − μ cos² θ) of ẍ's,
μ = m/(m + M): 2.4 % at |θ| = 0.21).  q moves by gravity through θ (q̇ ≈ g θ).  Axis-aligned
(ẋ, θ̇) cells cut this direction obliquely: every box successor spills over the q edge of S
whatever the action.  Cells over z = (q, θ, θ̇) keep it (safety/cells_fibered.py with
``FiberSet.zmap``).

Enclosures (exact reals first, then the float64 deviation of Gymnasium's step):

* q⁺ − q = τ (ẍ + k θ̈) + e_ẋ + k e_θ̇ (|e| ≤ :func:`cartpole_rounding_bound`'s ẋ, θ̇ parts):
  :func:`q_rate_enclosure` encloses ẍ + k θ̈ by the mean-value form in (θ, θ̇, parameters)
  around the box centre, where the force terms cancel numerically (point evaluation), ∩ the
  natural enclosure;
* x⁺ − x = τ ẋ = τ (q − k θ̇).
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.intervals import (
    PARAM_KEYS,
    Interval,
    cartpole_derivative_enclosure,
    cartpole_rounding_bound,
)
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams

#: margin added to the q measurement error: the shield's own float64 q̂ = ẋ̂ + k θ̂̇ (a few ulps of 4)
Q_ROUND = 1e-12


def action_gain(params: CartPoleParams = NOMINAL) -> float:
    """k = 4l/3: the ratio of ẍ's to −θ̈'s force coefficient at θ = 0 (any mass)."""
    return 4.0 * float(params.length) / 3.0


def q_map(k: float) -> np.ndarray:
    """(3, 3) z = A (ẋ, θ, θ̇): q = ẋ + k θ̇, θ and θ̇ unchanged (det 1: volume preserving)."""
    return np.array([[1.0, 0.0, float(k)], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def q_noise(d: np.ndarray, k: float) -> np.ndarray:
    """(3,) measurement bound in z = (q, θ, θ̇) from the (4,) bound d of (x, ẋ, θ, θ̇)."""
    d = np.asarray(d, float)
    return np.array([d[1] + abs(k) * d[3] + Q_ROUND, d[2], d[3]])


def q_rate_enclosure(tl, th, wl, wh, force, pd: dict, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (m,): ẍ + k θ̈ (exact reals) over the boxes [tl, th] × [wl, wh] of (θ, θ̇), every
    parameter in ``pd``'s intervals, at the nominal ``force`` (scalar or (m,))."""
    m = np.size(tl)
    z = np.zeros(m)
    lo = np.stack([z, z, tl, wl], -1)
    hi = np.stack([z, z, th, wh], -1)
    wrt = ("theta", "theta_dot") + PARAM_KEYS
    xa, ta = cartpole_derivative_enclosure(lo, hi, force, pd, order=1, wrt=wrt)
    comb = xa + ta * k
    # the centre point (state and parameters): the force terms cancel there to rounding
    pc = dict(pd)
    widths = []
    for key in PARAM_KEYS:
        a, b = pd[key]
        c = 0.5 * (a + b)
        pc[key] = (c, c)
        widths.append(Interval(a, b) - c)
    cs = 0.5 * (lo + hi)
    xc, tc = cartpole_derivative_enclosure(cs, cs, force, pc, order=1, wrt=("theta",))
    cen = xc.v + tc.v * k
    steps = [Interval(tl, th) - cs[:, 2], Interval(wl, wh) - cs[:, 3]] + widths
    for i, d in enumerate(steps):
        cen = cen + comb.g[:, i] * d  # mean value theorem in each variable
    nat = comb.v
    return np.maximum(cen.lo, nat.lo), np.minimum(cen.hi, nat.hi)


def q_step_increment(tl, th, wl, wh, force, pd: dict, k: float, v_max: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (m,) of q⁺ − q for Gymnasium's float64 step over the (θ, θ̇) boxes and |ẋ| ≤ v_max."""
    tau = float(pd["tau"])
    a, b = q_rate_enclosure(tl, th, wl, wh, force, pd, k)
    z = np.zeros(np.size(tl))
    lo = np.stack([z, z - v_max, tl, wl], -1)
    hi = np.stack([z, z + v_max, th, wh], -1)
    r = cartpole_rounding_bound(lo, hi, force, pd)
    e = r[:, 1] + abs(k) * r[:, 3]
    inc = Interval(a, b) * tau + Interval(-e, e)
    return inc.lo, inc.hi
