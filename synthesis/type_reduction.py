"""Type reduction of a zero-order IT2 fuzzy system: the exact (KM/EKM) interval, Nie-Tan, the sampled output.

A system with crisp consequents ``y_k`` and firing intervals ``[f_lower_k, f_upper_k]``
(arrays ``(N, R)``, batch first) is reduced by:

* :func:`exact_interval` -- the exact centroid interval ``[y_l, y_r]`` that the
  Karnik-Mendel (KM) and Enhanced KM (EKM) iterations converge to.  It is not
  an iteration: it sorts the consequents and evaluates all ``R + 1`` switch
  points, taking the min (``y_l``) and max (``y_r``).  That is exact because
  every switch-point configuration is a feasible weighted average and the
  optimum is attained at one of them; it is ``O(N R log R)`` and vectorizes.
* :func:`nie_tan` -- the Nie-Tan closed form
  ``sum y_k (f_lower_k + f_upper_k) / sum (f_lower_k + f_upper_k)``.
* :func:`sampled_output` -- the paper's approximation: the mean type-1 output
  over ``n_samples = 20`` inputs perturbed uniformly within ``+-delta``
  (:func:`sampled_offsets`); it needs the rule base itself, not only the firing.

**Zero firing.**  If every rule's upper firing is 0 for a sample, the interval is
``[0, 0]`` and every crisp output is 0; no NaN or warning is produced.  In
:func:`sampled_output`, perturbed inputs that fire no rule are left out of the
mean; if none of the ``n_samples`` fires but the IT2 interval is non-empty, the
Nie-Tan value is returned instead, so the output always stays inside ``[y_l, y_r]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np

from shieldkit.synthesis.errors import ConfigError

if TYPE_CHECKING:  # the rule base calls into this module; only its type is needed here
    from shieldkit.synthesis.fuzzy_rulebase import IT2RuleBase

__all__ = ["TypeReduction", "exact_interval", "nie_tan", "weighted_average", "sampled_offsets",
           "sampled_output"]

TypeReduction = Literal["nie-tan", "exact", "sampled"]


# Internally the rule axis comes first ("rules-major", arrays (R, N)): cumulative
# sums and reductions over a short rule axis then run as whole-row numpy ops over
# the batch, which is much faster than reducing a short last axis N times.


def _rules_major(f_lower, f_upper):
    fl = np.asarray(f_lower, dtype=float)
    fu = np.asarray(f_upper, dtype=float)
    if fl.shape != fu.shape or fl.ndim == 0:
        raise ValueError(f"f_lower {fl.shape} and f_upper {fu.shape} must have equal shape (..., R)")
    return np.moveaxis(fl, -1, 0), np.moveaxis(fu, -1, 0)


def _y_rules_major(y, shape):
    """Consequents as (R,) if shared by the batch, else (R, ...) for per-sample ones."""
    y = np.asarray(y, dtype=float)
    if y.ndim <= 1:
        return np.broadcast_to(y, shape[:1])
    return np.moveaxis(np.broadcast_to(y, shape[1:] + shape[:1]), -1, 0)


def exact_interval(
    f_lower: np.ndarray, f_upper: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact centroid interval ``(y_l, y_r)`` of crisp consequents ``y``.

    Args:
        f_lower, f_upper: firing intervals, shape ``(..., R)``, ``0 <= f_lower <= f_upper``.
        y: rule consequents, shape ``(R,)`` or broadcastable to ``(..., R)``.

    Returns:
        ``y_l, y_r`` of shape ``(...)``: the min and max of
        ``sum f_k y_k / sum f_k`` over ``f_k in [f_lower_k, f_upper_k]`` -- the
        values KM/EKM converge to.  Computed by enumerating all ``R + 1`` switch
        points of the sorted consequents (exact, vectorized).  Where every upper
        firing is 0 both are 0.
    """
    fl, fu = _rules_major(f_lower, f_upper)
    return _interval_rm(fl, fu, _y_rules_major(y, fl.shape))


def _interval_rm(fl, fu, y):
    """:func:`exact_interval` on rules-major arrays ``(R, ...)``; ``y`` is (R,) or (R, ...)."""
    if y.ndim == 1:  # shared consequents: one sort for the whole batch
        order = np.argsort(y, kind="stable")
        return sorted_interval_rm(fl[order], fu[order], y[order])
    order = np.argsort(y, axis=0, kind="stable")
    return sorted_interval_rm(np.take_along_axis(fl, order, 0), np.take_along_axis(fu, order, 0),
                               np.take_along_axis(y, order, 0))


def sorted_interval_rm(ls, us, ys):
    """Exact interval for rules-major firing ``(R, ...)`` with consequents sorted ascending."""
    r = ls.shape[0]
    if ys.ndim == 1:
        ys = ys.reshape((r,) + (1,) * (ls.ndim - 1))
    # a[:, i] = (y*lower, y*upper, lower, upper) of rule i
    a = np.empty((4,) + ls.shape)
    np.multiply(ys, ls, out=a[0])
    np.multiply(ys, us, out=a[1])
    a[2] = ls
    a[3] = us
    # pre[:, k] = sum over i < k, suf[:, k] = sum over i >= k, for switch points k = 0..R.
    # Suffixes are summed directly (not total - prefix), so an empty or all-zero sum is
    # exactly 0.  Explicit loops over the short rule axis beat np.cumsum along axis 1.
    pre = np.empty((4, r + 1) + ls.shape[1:])
    suf = np.empty_like(pre)
    pre[:, 0] = 0.0
    suf[:, r] = 0.0
    for k in range(r):
        np.add(pre[:, k], a[:, k], out=pre[:, k + 1])
    for k in range(r - 1, -1, -1):
        np.add(suf[:, k + 1], a[:, k], out=suf[:, k])
    # y_l: upper weights on the smallest consequents, lower on the rest; y_r: the opposite.
    den_l = pre[3] + suf[2]
    den_r = pre[2] + suf[3]
    # candidates with a zero denominator are excluded (+inf for the min, -inf for the max)
    cand_l = np.divide(pre[1] + suf[0], den_l, out=np.full(den_l.shape, np.inf), where=den_l > 0)
    cand_r = np.divide(pre[0] + suf[1], den_r, out=np.full(den_r.shape, -np.inf), where=den_r > 0)
    fired = suf[3, 0] > 0
    return np.where(fired, cand_l.min(axis=0), 0.0), np.where(fired, cand_r.max(axis=0), 0.0)


def wavg_rm(w, y):
    """Weighted average over the leading rule axis; 0 where the weights sum to 0."""
    den = w.sum(axis=0)
    if y.ndim == 1:
        num = np.tensordot(y, w, axes=(0, 0))
    else:
        num = (y * w).sum(axis=0)
    return np.divide(num, den, out=np.zeros(den.shape), where=den > 0)


def weighted_average(f: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Type-1 output ``sum f_k y_k / sum f_k`` over the last axis; 0 where ``sum f = 0``."""
    f = np.moveaxis(np.asarray(f, dtype=float), -1, 0)
    return wavg_rm(f, _y_rules_major(y, f.shape))


def nie_tan(f_lower: np.ndarray, f_upper: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nie-Tan closed form ``sum y (f_l + f_u) / sum (f_l + f_u)``; 0 where nothing fires."""
    fl, fu = _rules_major(f_lower, f_upper)
    return wavg_rm(fl + fu, _y_rules_major(y, fl.shape))


def sampled_offsets(
    delta: Sequence[float] | np.ndarray,
    n_samples: int = 20,
    rng: np.random.Generator | int | None = 0,
    batch: int | None = None,
    antithetic: bool = False,
) -> np.ndarray:
    """Input perturbations, each uniform in ``[-delta, delta]``.

    Shape ``(n_samples, d)``, or ``(batch, n_samples, d)`` if ``batch`` is given.
    ``rng`` is a Generator (consumed) or a seed (deterministic).  With
    ``antithetic=True`` half the offsets are drawn and the other half are their
    negatives (for odd ``n_samples`` the last draw is left unpaired), so the
    offsets have mean zero: a fixed set of offsets then adds no systematic bias.
    """
    n = int(n_samples)
    if n < 1:
        raise ConfigError(f"n_samples must be >= 1, got {n_samples}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    d = np.asarray(delta, dtype=float).reshape(-1)
    lead = () if batch is None else (int(batch),)
    if not antithetic:
        return gen.uniform(-1.0, 1.0, size=lead + (n, d.size)) * d
    half = gen.uniform(-1.0, 1.0, size=lead + ((n + 1) // 2, d.size))
    both = np.concatenate([half, -half[..., : n // 2, :]], axis=-2)
    return both * d


def sampled_output(
    rulebase: IT2RuleBase,
    x: np.ndarray,
    *,
    n_samples: int = 20,
    rng: np.random.Generator | int | None = 0,
    offsets: np.ndarray | None = None,
    shared: bool = True,
) -> np.ndarray:
    """The paper's approximation: mean type-1 output over perturbed inputs.

    Each input ``x`` (``(N, d)``) is perturbed by ``n_samples`` offsets drawn
    uniformly in ``[-delta, delta]`` (per input variable), the type-1 system is
    evaluated at each perturbed input, and the outputs are averaged.

    Args:
        offsets: explicit offsets ``(n, d)`` (shared by the batch) or ``(N, n, d)``;
            if given, ``rng``/``n_samples`` are ignored.
        rng: Generator (consumed) or seed; the result is deterministic given it.
        shared: if True (default) one set of ``n_samples`` offsets is drawn and
            used for every row (common random numbers: the output is then a
            deterministic function of ``x``, and a batch equals its rows one by
            one); if False, every row draws its own.  Note that a fixed set of
            offsets whose mean is not zero shifts the whole controller by that
            mean (for the cart-pole teacher, seed 0 gives a 0.01 rad bias, enough to drive
            the cart off the track); pass antithetic offsets from
            :func:`sampled_offsets` (``antithetic=True``), as the teacher does.

    Perturbed inputs that fire no rule are left out of the mean; rows where none
    fires fall back to Nie-Tan (0 if nothing fires in the FOU at all).  The result
    lies in ``[y_l, y_r]``: every perturbed input stays in the FOU, so its type-1
    firing lies in the firing interval.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != rulebase.n_inputs:
        raise ValueError(f"inputs must have shape (N, {rulebase.n_inputs}), got {x.shape}")
    n, d = x.shape
    if offsets is None:
        offsets = sampled_offsets(rulebase.delta, n_samples, rng, batch=None if shared else n)
    off = np.asarray(offsets, dtype=float)
    if off.ndim == 2:
        off = np.broadcast_to(off, (n,) + off.shape)
    if off.ndim != 3 or off.shape[0] != n or off.shape[2] != d:
        raise ValueError(f"offsets must have shape (n, {d}) or ({n}, n, {d}), got {np.shape(offsets)}")
    if np.any(np.abs(off) > rulebase.delta + 1e-15):
        raise ValueError("offsets must lie within [-delta, delta]")
    m = off.shape[1]
    xp = (x[:, None, :] + off).reshape(n * m, d)
    f = rulebase.firing(xp).T.reshape(rulebase.n_rules, n, m)  # rules-major view, no copy
    den = f.sum(axis=0)
    fired = den > 0
    vals = wavg_rm(f, rulebase.consequents)  # (n, m), 0 where nothing fires
    count = fired.sum(axis=-1)
    mean = vals.sum(axis=-1) / np.maximum(count, 1)
    if np.all(count > 0):
        return mean
    fallback = nie_tan(*rulebase.firing_interval(x), rulebase.consequents)
    return np.where(count > 0, mean, fallback)
