r"""Vectorized interval arithmetic with outward rounding: the number types of the enclosures.

* :class:`Interval` ``(lo, hi)``: +, −, ×, ÷, ``sqr`` (also ``x**2``), ``sin``, ``cos``, ``sqrt``,
  ``abs``; each result pushed one ulp outward (``np.nextafter``), sin / cos by 4 ulps.
* :class:`Jet` — interval-valued forward-mode AD (value, gradient, optional Hessian).
* :class:`_Err` — running rounding-error analysis (exact value V, float deviation E).

The cart-pole enclosures built on them, and the soundness argument, are in
:mod:`shieldkit.safety.intervals` (which re-exports these names).
"""

from __future__ import annotations

import numpy as np

from shieldkit.synthesis.errors import ConfigError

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
