r"""Vectorized interval arithmetic with outward rounding, and sound enclosures of the cart-pole step.

Every bound a certificate rests on is computed here, not sampled (docs/soundness.md).

**Number types** (defined in :mod:`shieldkit.safety.interval_core`, re-exported here; all
broadcast like numpy arrays; operands may be floats/arrays = exact points):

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

from shieldkit.safety.interval_core import Interval, Jet, _Err, _Lib, _Ops  # noqa: F401  (re-exported)
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, accelerations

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
