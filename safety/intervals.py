r"""Vectorized interval arithmetic with outward rounding, and sound enclosures of the cart-pole step.

Every bound a certificate rests on is computed here, not sampled (docs/soundness.md).

**Number types** (all broadcast like numpy arrays; operands may be floats/arrays = exact points):

* :class:`Interval` ``(lo, hi)``: +, −, ×, ÷, ``sqr`` (also ``x**2``), ``sin``, ``cos``, ``sqrt``,
  ``abs``.  Each result is the float result pushed one ulp outward (``np.nextafter``); IEEE
  +, −, ×, ÷, sqrt are correctly rounded, so the exact real result set is contained.  ``sin`` and
  ``cos`` are widened by 4 ulps (libm is not correctly rounded; glibc's error is < 1 ulp).  The
  same enclosure therefore also contains the IEEE double evaluation *in the same operation
  order* (rounding is monotone): that is the reason the cart-pole functions below call the
  plant's own formula, :func:`shieldkit.synthesis.plant.accelerations`.
* :class:`Jet` — value, gradient (…, n) and optional Hessian (…, n, n), each an Interval:
  forward-mode automatic differentiation whose every coefficient is enclosed over the box.
* :class:`_Err` (internal) — running rounding-error analysis: the exact value V and the
  deviation E of the IEEE evaluation from it, both intervals, so ``f_float(X) ⊆ f_real(X) + E``.

**Cart-pole enclosures** (``lo``, ``hi``: (N, 4) boxes of (x, ẋ, θ, θ̇); ``force``: (N,) or
scalar nominal force in N, multiplied by the ``force_gain`` interval; ``params``: a dict with
keys ``masspole``, ``length``, ``masscart``, ``force_gain`` → (lo, hi) or a float, and
``tau``, ``gravity`` → float; missing keys take CartPole-v1's values, see :func:`param_dict`):

* ``cartpole_step_enclosure(lo, hi, force, params) -> (lo (N, 4), hi (N, 4))``: natural interval
  extension of Gymnasium's Euler step over box × parameter intervals.  Contains the exact step
  and Gymnasium's float64 step of every state in the box for every parameter in the intervals.
* ``cartpole_step_jacobian(lo, hi, force, params) -> (lo (N, 4, 4), hi (N, 4, 4))``: enclosure of
  ∂step/∂x (exact derivative) over the box and parameters.
* ``cartpole_step_centered(lo, hi, force, params) -> (lo (N, 4), hi (N, 4))``: the mean-value
  form f(c) + J(X)(X − c) ⊕ the float rounding bound, intersected with the natural enclosure
  (much tighter on small boxes).  Contains the same set as the natural enclosure.
* ``cartpole_rounding_bound(lo, hi, force, params) -> (N, 4)``: |float64 step − exact step|
  over the box.
* ``cartpole_derivative_enclosure(lo, hi, force, params, order=2)``: the Jets of the two
  accelerations w.r.t. ``JET_VARS`` = (θ, θ̇, masspole, length, masscart, force_gain), for the
  Lipschitz and Taylor-remainder bounds of the certifiers.
"""

from __future__ import annotations

import numpy as np

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, accelerations

_INF = np.inf
_U = 2.0**-53  # unit roundoff of float64
_ETA = 2.0**-1074  # smallest subnormal: the absolute underflow error of × and ÷
_LIBM_ULPS = 4  # outward widening of sin / cos results (glibc: < 1 ulp error)


def _dn(x, k=1):
    for _ in range(k):
        x = np.nextafter(x, -_INF)
    return x


def _up(x, k=1):
    for _ in range(k):
        x = np.nextafter(x, _INF)
    return x


class Interval:
    """Arrays of closed intervals ``[lo, hi]`` (broadcasting shapes; lo <= hi, NaN refused)."""

    __slots__ = ("lo", "hi")

    def __init__(self, lo, hi=None):
        lo = np.asarray(lo, float)
        hi = lo if hi is None else np.asarray(hi, float)
        lo, hi = np.broadcast_arrays(lo, hi)
        if np.isnan(lo).any() or np.isnan(hi).any() or (lo > hi).any():
            raise ConfigError("Interval: need lo <= hi and no NaN")
        self.lo, self.hi = lo, hi

    __array_ufunc__ = None  # ndarray (op) Interval → our reflected operator

    @classmethod
    def _raw(cls, lo, hi) -> Interval:  # internal results: no validation pass
        out = object.__new__(cls)
        out.lo, out.hi = lo, hi
        return out

    # -- construction / inspection
    @staticmethod
    def of(x) -> Interval:
        return x if isinstance(x, Interval) else Interval(x)

    @property
    def shape(self):
        return self.lo.shape

    def mid(self) -> np.ndarray:
        return np.clip(self.lo + 0.5 * (self.hi - self.lo), self.lo, self.hi)

    def mag(self) -> np.ndarray:
        """max |x| over the interval (exact)."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def contains(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        return (self.lo <= x) & (x <= self.hi)

    def intersect(self, other) -> Interval:
        o = Interval.of(other)
        lo, hi = np.maximum(self.lo, o.lo), np.minimum(self.hi, o.hi)
        if (lo > hi).any():
            raise ArithmeticError("Interval.intersect: empty intersection (an enclosure is wrong)")
        return Interval(lo, hi)

    def hull(self, other) -> Interval:
        o = Interval.of(other)
        return Interval(np.minimum(self.lo, o.lo), np.maximum(self.hi, o.hi))

    def __getitem__(self, key) -> Interval:
        return Interval._raw(self.lo[key], self.hi[key])

    def sum(self, axis: int = -1) -> Interval:
        """Sequential outward-rounded sum along ``axis`` (each partial sum rounded)."""
        lo, hi = np.moveaxis(self.lo, axis, 0), np.moveaxis(self.hi, axis, 0)
        acc = Interval._raw(lo[0], hi[0])
        for k in range(1, lo.shape[0]):
            acc = acc + Interval._raw(lo[k], hi[k])
        return acc

    def __repr__(self) -> str:
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"

    # -- arithmetic
    def _other(self, o):
        if isinstance(o, _Ops):
            return None
        return Interval.of(o)

    def __neg__(self):
        return Interval._raw(-self.hi, -self.lo)

    def __add__(self, o):
        o = self._other(o)
        if o is None:
            return NotImplemented
        return Interval._raw(_dn(self.lo + o.lo), _up(self.hi + o.hi))

    __radd__ = __add__

    def __sub__(self, o):
        o = self._other(o)
        if o is None:
            return NotImplemented
        return Interval._raw(_dn(self.lo - o.hi), _up(self.hi - o.lo))

    def __rsub__(self, o):
        return Interval.of(o) - self

    def __mul__(self, o):
        o = self._other(o)
        if o is None:
            return NotImplemented
        with np.errstate(invalid="ignore"):  # 0 × inf: the other products decide
            p = np.stack(np.broadcast_arrays(self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi))
        lo, hi = np.fmin.reduce(p), np.fmax.reduce(p)
        return Interval._raw(_dn(lo), _up(hi))

    __rmul__ = __mul__

    def __truediv__(self, o):
        o = self._other(o)
        if o is None:
            return NotImplemented
        zero = (o.lo <= 0) & (o.hi >= 0)  # a divisor through 0: the whole line
        safe = Interval._raw(np.where(zero, 1.0, o.lo), np.where(zero, 1.0, o.hi))
        p = np.stack(np.broadcast_arrays(self.lo / safe.lo, self.lo / safe.hi, self.hi / safe.lo, self.hi / safe.hi))
        lo = np.where(zero, -_INF, _dn(np.fmin.reduce(p)))
        hi = np.where(zero, _INF, _up(np.fmax.reduce(p)))
        return Interval._raw(lo, hi)

    def __rtruediv__(self, o):
        return Interval.of(o) / self

    def __pow__(self, k):
        if k != 2:
            raise ConfigError("Interval: only x**2 is supported (use sqr)")
        return self.sqr()

    def sqr(self) -> Interval:
        a, b = self.lo * self.lo, self.hi * self.hi
        straddle = (self.lo <= 0) & (self.hi >= 0)
        return Interval._raw(np.where(straddle, 0.0, _dn(np.minimum(a, b))), _up(np.maximum(a, b)))

    def sqrt(self) -> Interval:
        if (self.lo < 0).any():
            raise ArithmeticError("Interval.sqrt: negative argument")
        return Interval._raw(np.maximum(_dn(np.sqrt(self.lo)), 0.0), _up(np.sqrt(self.hi)))

    def abs(self) -> Interval:
        straddle = (self.lo <= 0) & (self.hi >= 0)
        return Interval._raw(np.where(straddle, 0.0, np.minimum(np.abs(self.lo), np.abs(self.hi))), self.mag())

    def _trig(self, fn, at_max: float, at_min: float) -> Interval:
        a, b = fn(self.lo), fn(self.hi)
        m, M = np.minimum(a, b), np.maximum(a, b)
        lo = m - _LIBM_ULPS * np.spacing(np.abs(m))
        hi = M + _LIBM_ULPS * np.spacing(np.abs(M))
        two_pi = 2 * np.pi

        def hits(x0):  # does [lo, hi] contain x0 + 2πk for some k?  (errs towards yes)
            t_lo = (self.lo - x0) / two_pi - 1e-9
            t_hi = (self.hi - x0) / two_pi + 1e-9
            return np.floor(t_hi) >= np.ceil(t_lo)

        hi = np.where(hits(at_max), 1.0, np.minimum(hi, 1.0))
        lo = np.where(hits(at_min), -1.0, np.maximum(lo, -1.0))
        return Interval._raw(lo, hi)

    def sin(self) -> Interval:
        return self._trig(np.sin, np.pi / 2, -np.pi / 2)

    def cos(self) -> Interval:
        return self._trig(np.cos, 0.0, np.pi)


class _Ops:
    """Reflected and derived operators of the lifted number types (Jet, _Err)."""

    __slots__ = ()
    __array_ufunc__ = None

    def __radd__(self, o):
        return self + o

    def __sub__(self, o):
        return self + (-self._lift(o))

    def __rsub__(self, o):
        return self._lift(o) - self

    def __rmul__(self, o):
        return self * o

    def __rtruediv__(self, o):
        return self._lift(o) / self

    def __pow__(self, k):
        if k != 2:
            raise ConfigError(f"{type(self).__name__}: only x**2 is supported")
        return self.sqr()


def _outer(a: Interval, b: Interval) -> Interval:
    return a[..., :, None] * b[..., None, :]


class Jet(_Ops):
    """Interval-valued Taylor coefficients: value (…), grad (…, n), hess (…, n, n) or None."""

    __slots__ = ("v", "g", "h")

    def __init__(self, v: Interval, g: Interval, h: Interval | None):
        self.v, self.g, self.h = v, g, h

    @staticmethod
    def variable(x: Interval, i: int, n: int, order: int = 2) -> Jet:
        shape = x.shape
        g = np.zeros(shape + (n,))
        g[..., i] = 1.0
        h = Interval(np.zeros(shape + (n, n))) if order >= 2 else None
        return Jet(x, Interval(g), h)

    def _lift(self, o) -> Jet:
        if isinstance(o, Jet):
            return o
        x = Interval.of(o)
        n = self.g.shape[-1]
        h = Interval(np.zeros(x.shape + (n, n))) if self.h is not None else None
        return Jet(x, Interval(np.zeros(x.shape + (n,))), h)

    def __neg__(self):
        return Jet(-self.v, -self.g, None if self.h is None else -self.h)

    def __add__(self, o):
        o = self._lift(o)
        return Jet(self.v + o.v, self.g + o.g, None if self.h is None else self.h + o.h)

    def __mul__(self, o):
        o = self._lift(o)
        v = self.v * o.v
        g = self.v[..., None] * o.g + o.v[..., None] * self.g
        h = None
        if self.h is not None:
            h = (self.v[..., None, None] * o.h + o.v[..., None, None] * self.h
                 + _outer(self.g, o.g) + _outer(o.g, self.g))
        return Jet(v, g, h)

    def __truediv__(self, o):
        o = self._lift(o)
        w = self.v / o.v
        g = (self.g - w[..., None] * o.g) / o.v[..., None]
        h = None
        if self.h is not None:  # from u = w v: w'' = (u'' − w v'' − w'⊗v' − v'⊗w') / v
            h = (self.h - w[..., None, None] * o.h - _outer(g, o.g) - _outer(o.g, g)) / o.v[..., None, None]
        return Jet(w, g, h)

    def sqr(self) -> Jet:
        g = 2.0 * (self.v[..., None] * self.g)
        h = None if self.h is None else 2.0 * (_outer(self.g, self.g) + self.v[..., None, None] * self.h)
        return Jet(self.v.sqr(), g, h)

    def _chain(self, f0: Interval, f1: Interval, f2: Interval) -> Jet:
        h = None if self.h is None else f1[..., None, None] * self.h + f2[..., None, None] * _outer(self.g, self.g)
        return Jet(f0, f1[..., None] * self.g, h)

    def sin(self) -> Jet:
        s, c = self.v.sin(), self.v.cos()
        return self._chain(s, c, -s)

    def cos(self) -> Jet:
        s, c = self.v.sin(), self.v.cos()
        return self._chain(c, -s, -c)


class _Err(_Ops):
    """Exact value V and float deviation E (both Interval): the IEEE result lies in V + E."""

    __slots__ = ("V", "E")

    def __init__(self, V, E):
        self.V, self.E = V, E

    @staticmethod
    def _lift(o) -> _Err:
        return o if isinstance(o, _Err) else _Err(Interval.of(o), Interval(0.0))  # inputs are exact floats

    def _rounded(self, V, E, absolute=0.0):
        # fl(r) = r(1 + d), |d| <= u, plus the underflow term of × and ÷
        got = V + E
        return _Err(V, E + Interval(-1.0, 1.0) * (got.mag() * _U + absolute))

    def __neg__(self):
        return _Err(-self.V, -self.E)

    def __add__(self, o):
        o = self._lift(o)
        return self._rounded(self.V + o.V, self.E + o.E)

    def __mul__(self, o):
        o = self._lift(o)
        E = self.V * o.E + o.V * self.E + self.E * o.E
        return self._rounded(self.V * o.V, E, _ETA)

    def __truediv__(self, o):
        o = self._lift(o)
        # a/b − â/b̂ with â = a + ea, b̂ = b + eb:  (ea·b − a·eb) / (b·b̂)
        E = (self.E * o.V - self.V * o.E) / (o.V * (o.V + o.E))
        return self._rounded(self.V / o.V, E, _ETA)

    def sqr(self):
        return self * self  # numpy squares by one multiplication, same rounding

    def _libm(self, fn, dfn_mag):
        V = fn(self.V)
        # |f(a + e) − f(a)| <= max|f'|·|e|, then libm's own error
        E = Interval(-1.0, 1.0) * (dfn_mag * self.E.mag())
        return _Err(V, E + Interval(-1.0, 1.0) * ((V + E).mag() * (_LIBM_ULPS * 2 * _U) + _ETA))

    def sin(self):
        return self._libm(Interval.sin, 1.0)

    def cos(self):
        return self._libm(Interval.cos, 1.0)


class _Lib:
    """``lib`` for :func:`accelerations`: dispatches sin / cos to the number type's method."""

    @staticmethod
    def sin(x):
        return x.sin()

    @staticmethod
    def cos(x):
        return x.cos()


#: uncertain-parameter names (as in :mod:`shieldkit.safety.lipschitz`); the Jet variables
PARAM_KEYS = ("masspole", "length", "masscart", "force_gain")
JET_VARS = ("theta", "theta_dot", "force") + PARAM_KEYS  # the order of lipschitz's v


def param_dict(plant=NOMINAL, param_box: dict | None = None) -> dict:
    """CartPoleParams + intervals → the ``params`` dict of the enclosure functions."""
    nominal = {"masspole": plant.masspole, "length": plant.length, "masscart": plant.masscart, "force_gain": 1.0}
    box = dict(param_box or {})
    bad = set(box) - set(PARAM_KEYS)
    if bad:
        raise ConfigError(f"param_box: unknown parameter(s) {sorted(bad)}; allowed {PARAM_KEYS}")
    out = {k: tuple(map(float, box.get(k, (v, v)))) for k, v in nominal.items()}
    out.update(tau=float(plant.tau), gravity=float(plant.gravity))
    return out


def _params(params: dict) -> tuple[dict, float, float]:
    full = param_dict(NOMINAL)
    for k, v in (params or {}).items():
        if k not in full:
            raise ConfigError(f"params: unknown key {k!r}; allowed {sorted(full)}")
        full[k] = v
    iv = {}
    for k in PARAM_KEYS:
        lo, hi = (full[k], full[k]) if np.ndim(full[k]) == 0 else full[k]
        if not (np.all(np.isfinite([lo, hi])) and np.all(np.asarray(lo) <= hi) and np.all(np.asarray(lo) > 0)):
            raise ConfigError(f"params.{k}: need finite 0 < lo <= hi, got ({lo}, {hi})")
        iv[k] = Interval(lo, hi)
    return iv, float(full["tau"]), float(full["gravity"])


def _box(lo, hi) -> Interval:
    lo, hi = np.atleast_2d(np.asarray(lo, float)), np.atleast_2d(np.asarray(hi, float))
    if lo.shape != hi.shape or lo.shape[-1] != 4:
        raise ConfigError(f"box: need lo, hi of equal shape (N, 4), got {lo.shape} and {hi.shape}")
    return Interval(lo, hi)


def _euler(X, xacc, thacc, tau):
    """Gymnasium's Euler update, operation by operation, for any number type."""
    return [X[0] + tau * X[1], X[1] + tau * xacc, X[2] + tau * X[3], X[3] + tau * thacc]


def _accel(th, thd, force, p, gravity, lift=lambda x: x):
    f = lift(np.asarray(force, float)) * p["force_gain"]
    return accelerations(th, thd, f, gravity=gravity, masscart=p["masscart"], masspole=p["masspole"],
                         length=p["length"], lib=_Lib)


def _stack(parts) -> tuple[np.ndarray, np.ndarray]:
    parts = [Interval.of(q) for q in parts]
    return np.stack([q.lo for q in parts], -1), np.stack([q.hi for q in parts], -1)


def cartpole_step_enclosure(lo, hi, force, params: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Natural interval enclosure of the Euler step over a batch of boxes (module docstring)."""
    X = _box(lo, hi)
    p, tau, g = _params(params)
    cols = [X[:, i] for i in range(4)]
    xacc, thacc = _accel(cols[2], cols[3], force, p, g)
    return _stack(_euler(cols, xacc, thacc, tau))


def cartpole_rounding_bound(lo, hi, force, params: dict | None = None) -> np.ndarray:
    """(N, 4) bound of |float64 step − exact step| over the boxes (running error analysis)."""
    X = _box(lo, hi)
    p, tau, g = _params(params)
    # parameters: the float the env holds is the exact input (only derived quantities round)
    pe = {k: _Err(v, Interval(0.0)) for k, v in p.items()}
    cols = [_Err(X[:, i], Interval(0.0)) for i in range(4)]
    xacc, thacc = _accel(cols[2], cols[3], force, pe, g, lift=_Err._lift)
    return np.stack([q.E.mag() for q in _euler(cols, xacc, thacc, tau)], -1)


def cartpole_derivative_enclosure(lo, hi, force, params: dict | None = None, order: int = 2,
                                  wrt: tuple[str, ...] = JET_VARS):
    """Jets (xacc, thacc) of the two accelerations over the boxes, w.r.t. the names ``wrt``.

    ``force``: (N,) or scalar, or an :class:`Interval` (a continuous force range); the applied
    force is ``force × force_gain``.  Returns Jets whose ``.v`` (N,), ``.g`` (N, n) and
    ``.h`` (N, n, n) (order 2) enclose the exact value and derivatives (n = len(wrt), in the
    order of ``wrt``) for every state in the box, force and parameter in the intervals.
    """
    X = _box(lo, hi)
    p, _, g = _params(params)
    bad = set(wrt) - set(JET_VARS)
    if bad:
        raise ConfigError(f"wrt: unknown variable(s) {sorted(bad)}; allowed {JET_VARS}")
    n = len(wrt)
    shape = X.shape[:-1]
    base = {"theta": X[:, 2], "theta_dot": X[:, 3], "force": Interval.of(force), **p}

    def var(name):
        x = base[name]
        x = Interval._raw(np.broadcast_to(x.lo, shape), np.broadcast_to(x.hi, shape))
        if name in wrt:
            return Jet.variable(x, wrt.index(name), n, order)
        return Jet.variable(x, 0, n, order)._lift(x)  # a constant of the same shape

    v = {k: var(k) for k in JET_VARS}
    return accelerations(v["theta"], v["theta_dot"], v["force"] * v["force_gain"], gravity=g,
                         masscart=v["masscart"], masspole=v["masspole"], length=v["length"], lib=_Lib)


def cartpole_step_jacobian(lo, hi, force, params: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Enclosure (lo, hi) (N, 4, 4) of the exact state Jacobian ∂step/∂x over the boxes."""
    _, tau, _ = _params(params)
    xacc, thacc = cartpole_derivative_enclosure(lo, hi, force, params, order=1, wrt=("theta", "theta_dot"))
    n = xacc.v.shape[0]
    Jlo = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    Jlo[:, 0, 1] = Jlo[:, 2, 3] = tau
    Jhi = Jlo.copy()
    for row, acc in ((1, xacc), (3, thacc)):
        d = tau * acc.g[:, :2]  # ∂/∂θ, ∂/∂θ̇ (the step's rows 1, 3: identity + τ ∂acc)
        base = Interval(Jlo[:, row, 2:4]) + d
        Jlo[:, row, 2:4], Jhi[:, row, 2:4] = base.lo, base.hi
    return Jlo, Jhi


def cartpole_step_centered(lo, hi, force, params: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean-value enclosure f(c) + J(X)(X − c) + rounding, ∩ the natural one (module docstring)."""
    X = _box(lo, hi)
    c = X.mid()
    fc = Interval(*cartpole_step_enclosure(c, c, force, params))  # contains the exact f(c)
    J = Interval(*cartpole_step_jacobian(lo, hi, force, params))
    d = X - c  # (N, 4)
    inc = (J * d[:, None, :]).sum(axis=-1)  # row i: Σ_j J_ij (x_j − c_j), mean value theorem per row
    r = cartpole_rounding_bound(lo, hi, force, params)
    cen = fc + inc + Interval(-r, r)
    nat = Interval(*cartpole_step_enclosure(lo, hi, force, params))
    out = cen.intersect(nat)
    return out.lo, out.hi


__all__ = [
    "Interval", "Jet", "JET_VARS", "PARAM_KEYS", "param_dict", "cartpole_step_enclosure",
    "cartpole_rounding_bound", "cartpole_derivative_enclosure", "cartpole_step_jacobian",
    "cartpole_step_centered",
]
