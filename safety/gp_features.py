r"""GP input features: raw columns of ``Z = [x, ẋ, θ, θ̇, u]`` and the derived ``sgn(ẋ)``.

A feature index ``i`` in ``feature_index`` is a column of ``Z`` (0..4, names
:data:`ZSTATE_NAMES`) or the derived feature :data:`SIGN_X_DOT` = 5, ``s = sgn(ẋ)``
(numpy's sign: ``sgn(0) = 0``).

**Why ``sgn(ẋ)``.**  The cart's Coulomb friction is ``−μ_c |N_c| sgn(ẋ)`` (Florian 2007,
:mod:`~shieldkit.safety.friction`), so the friction plant's one-step residual
``g = x⁺ − F(x, u; p)`` depends on ẋ *only through* ``s``: ``g = g(θ, θ̇, u, s; p)``.
Without a feature that sees ``s`` the jump lands in the fitted white noise (large σ, and the
held-out coverage fell short of the stated confidence, 97.2 % vs 0.99); with ẋ itself the
RBF fits a near-step in ẋ whose box enclosure is ~100× the pointwise band.  ``s`` makes the
residual a smooth function of the features.

**What the band asserts at ``s = 0`` and over boxes.**  The GP (and the β assumption, see
:mod:`~shieldkit.safety.gp_beta`) is a statement about ``g`` as a function of the feature
vector ``φ(z) = (θ, θ̇, u, sgn ẋ)``, at every feature value — including ``s = 0`` (ẋ exactly
0, where the plant's Coulomb term vanishes and no training point lies).  Over a state box
``[lo, hi]`` the possible values of ``s`` are the *finite* set

* ``{+1}`` if ``ẋ_lo > 0``, ``{−1}`` if ``ẋ_hi < 0``, ``{0}`` if ``ẋ_lo = ẋ_hi = 0``;
* ``{0, +1}`` if ``ẋ_lo = 0 < ẋ_hi``, ``{−1, 0}`` if ``ẋ_lo < 0 = ẋ_hi``;
* ``{−1, 0, +1}`` if the box straddles 0.

:func:`feature_boxes` returns one feature box per (state box, value of ``s``), with ``s`` a
point, and the owner index; the enclosure takes the maximum over a box's replicas.  So the
enclosure holds for every true state in the box, whatever ``sgn ẋ`` it has, exactly where the
band's pointwise statement holds — no value of ``s`` in between is asserted or needed (the
band is never evaluated at non-attained ``s``, which is tighter than the interval ``[−1, 1]``
and equally sound).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shieldkit.safety.interval_core import Interval
from shieldkit.synthesis.errors import ConfigError

__all__ = ["FEATURE_NAMES", "N_RAW", "SIGN_X_DOT", "ZSTATE_NAMES", "check_feature_index", "feature_boxes",
           "feature_matrix", "feature_names"]

ZSTATE_NAMES = ("x", "x_dot", "theta", "theta_dot", "u")
N_RAW = len(ZSTATE_NAMES)  # raw columns of Z
SIGN_X_DOT = 5  # derived feature index: sgn(ẋ) = sgn(Z[:, 1])
FEATURE_NAMES = (*ZSTATE_NAMES, "sgn_x_dot")


def check_feature_index(feature_index: Sequence[int], input_dim: int = N_RAW) -> tuple[int, ...]:
    """Validated ``feature_index``: distinct raw columns ``0..input_dim−1`` or the derived 5 (needs
    ``input_dim == 5``, the cart-pole's ``[x, u]``).  Raises ``ConfigError`` naming ``gp.feature_index``."""
    fi = tuple(int(i) for i in feature_index)
    allowed = set(range(input_dim)) | ({SIGN_X_DOT} if input_dim == N_RAW else set())
    if len(fi) == 0 or len(set(fi)) != len(fi) or not set(fi) <= allowed:
        raise ConfigError(f"gp.feature_index: {list(fi)} must be distinct columns of Z (0..{input_dim - 1})"
                          + (f" or {SIGN_X_DOT} (sgn(x_dot))" if input_dim == N_RAW else ""))
    return fi


def feature_names(feature_index: Sequence[int]) -> list[str]:
    return [FEATURE_NAMES[i] if i < len(FEATURE_NAMES) else f"z{i}" for i in feature_index]


def feature_matrix(Z: np.ndarray, feature_index: Sequence[int]) -> np.ndarray:
    """(N, k) raw (unstandardized) features of ``Z`` (N, D): columns, and ``sgn(Z[:, 1])`` for index 5."""
    z = np.asarray(Z, dtype=float)
    cols = [np.sign(z[:, 1]) if i == SIGN_X_DOT else z[:, i] for i in feature_index]
    return np.column_stack(cols) if cols else np.empty((z.shape[0], 0))


def _sign_values(xd_lo: np.ndarray, xd_hi: np.ndarray) -> list[np.ndarray]:
    """Per value v in (−1, 0, +1): the boxes whose ẋ range attains sgn = v."""
    return [xd_lo < 0, (xd_lo <= 0) & (xd_hi >= 0), xd_hi > 0]


def feature_boxes(feature_index: Sequence[int], lo: np.ndarray, hi: np.ndarray, f_lo: np.ndarray,
                  f_hi: np.ndarray) -> tuple[Interval, np.ndarray]:
    """Raw feature boxes of state boxes ``lo, hi`` (n, 4) and forces ``[f_lo, f_hi]`` (n,).

    Returns ``(Interval (m, k), owner (m,))``: without the derived feature m = n and owner =
    arange(n); with ``sgn(ẋ)`` each box is replicated once per attained sign value (module
    docstring), ``s`` a point interval, and ``owner`` names the state box of each replica.
    """
    cols_lo = np.column_stack([lo, f_lo])
    cols_hi = np.column_stack([hi, f_hi])
    fi = list(feature_index)
    if SIGN_X_DOT not in fi:
        return Interval(cols_lo[:, fi], cols_hi[:, fi]), np.arange(lo.shape[0])
    los, his, owners = [], [], []
    for v, attained in zip((-1.0, 0.0, 1.0), _sign_values(lo[:, 1], hi[:, 1]), strict=True):
        idx = np.flatnonzero(attained)
        if idx.size == 0:
            continue
        b_lo = np.column_stack([cols_lo[idx], np.full(idx.size, v)])
        b_hi = np.column_stack([cols_hi[idx], np.full(idx.size, v)])
        los.append(b_lo[:, fi])
        his.append(b_hi[:, fi])
        owners.append(idx)
    if not owners:
        raise ConfigError("gp feature boxes: no sign value attained (lo > hi in x_dot?)")
    return Interval(np.concatenate(los), np.concatenate(his)), np.concatenate(owners)
