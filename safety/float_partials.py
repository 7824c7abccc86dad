r"""The cart-pole's point derivative entries in float, with a proven bound of their rounding.

Why.  The plan certificate linearizes each step at its centre trajectory with the Jacobian
and parameter derivatives evaluated in float at the centre (14 entries per point, the layout
of :func:`shieldkit.safety.lipschitz._symbolic_entries`).  Their float error enters the
propagated error; a certificate needs it *bounded*, not tested at sample points.  casadi's
evaluation order is opaque, so the entries are computed here by first-order forward-mode
automatic differentiation written once, generically, over the number type:

* over numpy float64 arrays (:func:`point_entries`): the values the certificate uses;
* over :class:`shieldkit.safety.interval_core._Err` (running error analysis: exact value V and
  float deviation E, both intervals) on blocks of the region (:func:`entry_rounding_bound`):
  the *same* operations in the *same* order, so ``|fl(entry) − entry| ≤ E`` for every point in
  the block — a rigorous bound (libm's sin/cos error as stated in interval_core).

Forward-mode AD is exact in real arithmetic, so ``entry`` (the real-number value of the
procedure) is the exact derivative of Gymnasium's formula (:func:`shieldkit.synthesis.plant.
accelerations`, its operation order and its float constants).  Structurally zero partials are
``None`` in both modes (the same operations are skipped in both).

Variables v = (θ, θ̇, u, m_pole, length, m_cart, force_gain), the force = gain · u.  Entries:
τ∂ẍ/∂θ, τ∂ẍ/∂θ̇, τ∂θ̈/∂θ, τ∂θ̈/∂θ̇, τ∂ẍ/∂(m_p, l, m_c, gain), τ∂θ̈/∂(…), τ∂ẍ/∂u, τ∂θ̈/∂u.
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.interval_core import Interval, _Err, _Lib
from shieldkit.synthesis.plant import accelerations

#: variable order of the 7 inputs
NVAR = 7


class _Dual:
    """First-order dual number: value ``v`` and partials ``g`` (list of NVAR, None = exact zero),
    generic over the component type (numpy arrays or ``_Err``); ``clib`` gives sin/cos of it."""

    __slots__ = ("v", "g", "clib")
    __array_ufunc__ = None  # numpy scalars/arrays on the left defer to our reflected operators

    def __init__(self, v, g, clib):
        self.v, self.g, self.clib = v, g, clib

    def __neg__(self):
        return _Dual(-self.v, [None if a is None else -a for a in self.g], self.clib)

    def __add__(self, o):
        if not isinstance(o, _Dual):
            return _Dual(self.v + o, self.g, self.clib)
        g = [b if a is None else (a if b is None else a + b) for a, b in zip(self.g, o.g, strict=True)]
        return _Dual(self.v + o.v, g, self.clib)

    def __radd__(self, o):
        return _Dual(o + self.v, self.g, self.clib)

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if not isinstance(o, _Dual):
            return _Dual(self.v * o, [None if a is None else a * o for a in self.g], self.clib)
        g = []
        for a, b in zip(self.g, o.g, strict=True):
            t1 = None if b is None else self.v * b
            t2 = None if a is None else o.v * a
            g.append(t2 if t1 is None else (t1 if t2 is None else t1 + t2))
        return _Dual(self.v * o.v, g, self.clib)

    def __rmul__(self, o):
        return self * o

    def __truediv__(self, o):
        if not isinstance(o, _Dual):
            return _Dual(self.v / o, [None if a is None else a / o for a in self.g], self.clib)
        w = self.v / o.v
        g = []
        for a, b in zip(self.g, o.g, strict=True):
            t = None if b is None else w * b
            num = a if t is None else (-t if a is None else a - t)
            g.append(None if num is None else num / o.v)
        return _Dual(w, g, self.clib)

    def __rtruediv__(self, o):
        w = o / self.v
        return _Dual(w, [None if b is None else (-(w * b)) / self.v for b in self.g], self.clib)

    def __pow__(self, k):
        if k != 2:
            raise ValueError("_Dual: only x**2 is supported")
        return _Dual(self.v * self.v, [None if a is None else (self.v * a) * 2.0 for a in self.g], self.clib)

    def sin(self):
        c = self.clib.cos(self.v)
        return _Dual(self.clib.sin(self.v), [None if a is None else c * a for a in self.g], self.clib)

    def cos(self):
        s = self.clib.sin(self.v)
        return _Dual(self.clib.cos(self.v), [None if a is None else (-s) * a for a in self.g], self.clib)


def _entries(vals, tau: float, gravity: float, clib) -> list:
    """The 14 entries from the 7 inputs ``vals`` (components of the number type)."""
    var = [_Dual(x, [None] * i + [1.0] + [None] * (NVAR - 1 - i), clib) for i, x in enumerate(vals)]
    th, thd, u, mp, ln, mc, gain = var
    xacc, thacc = accelerations(th, thd, gain * u, gravity=gravity, masscart=mc, masspole=mp, length=ln,
                                lib=_Lib)  # _Lib dispatches to the number's own sin/cos
    f1, f3 = xacc * tau, thacc * tau
    order = [(f1, 0), (f1, 1), (f3, 0), (f3, 1)] + [(f1, i) for i in range(3, 7)] + \
        [(f3, i) for i in range(3, 7)] + [(f1, 2), (f3, 2)]
    return [f.g[i] for f, i in order]


def point_entries(tau: float, gravity: float, V: np.ndarray) -> np.ndarray:
    """(N, 7) points → (N, 14) float entries (the layout of ``lipschitz._eval_point_entries``)."""
    V = np.asarray(V, float)
    cols = [V[:, i] for i in range(NVAR)]
    ent = _entries(cols, float(tau), float(gravity), np)
    return np.column_stack([np.zeros(V.shape[0]) if e is None else np.broadcast_to(e, V.shape[0]) for e in ent])


def entry_rounding_bound(theta: float, theta_dot: float, forces, param_lo, param_hi, tau: float,
                         gravity: float, blocks: int = 16) -> np.ndarray:
    """(14,) proven bound of |point_entries − exact entries| over |θ| ≤ theta, |θ̇| ≤ theta_dot,
    every force in ``forces`` (the actions' commanded forces, exact floats) and every parameter
    (m_pole, length, m_cart, gain) in [param_lo, param_hi] (4,): running error analysis of the
    same operations on ``blocks`` × ``blocks`` (θ, θ̇) blocks, the parameters as intervals."""
    th = np.linspace(-theta, theta, blocks + 1)
    thd = np.linspace(-theta_dot, theta_dot, blocks + 1)
    A, B = (a.ravel() for a in np.meshgrid(np.arange(blocks), np.arange(blocks), indexing="ij"))
    n = A.size
    plo, phi = np.asarray(param_lo, float), np.asarray(param_hi, float)

    def exact(lo, hi):
        return _Err(Interval(np.asarray(lo, float), np.asarray(hi, float)), Interval(0.0))

    out = np.zeros(14)
    for f in np.atleast_1d(np.asarray(forces, float)):
        vals = [exact(th[A], th[A + 1]), exact(thd[B], thd[B + 1]), exact(np.full(n, f), np.full(n, f))]
        vals += [exact(np.full(n, plo[k]), np.full(n, phi[k])) for k in range(4)]
        ent = _entries(vals, float(tau), float(gravity), _Lib)
        mags = np.array([0.0 if e is None else float(np.max(e.E.mag())) for e in ent])
        out = np.maximum(out, mags)
    return np.nextafter(out, np.inf)


__all__ = ["NVAR", "point_entries", "entry_rounding_bound"]
