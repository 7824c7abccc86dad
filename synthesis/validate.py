"""Shared validators of certificate and design inputs (one copy, used by synthesis/ and safety/).

Every function returns the cleaned value or raises :class:`ConfigError` naming the argument.
"""

from __future__ import annotations

import numpy as np

from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams


def check_P(P, d: int) -> np.ndarray:
    """(d, d) symmetric positive definite matrix (symmetrized), else ConfigError."""
    P = np.asarray(P, float)
    if P.shape != (d, d):
        raise ConfigError(f"P: expected a ({d}, {d}) matrix, got {P.shape}")
    if not np.allclose(P, P.T, rtol=1e-9, atol=1e-12):
        raise ConfigError("P: must be symmetric")
    P = (P + P.T) / 2
    if np.linalg.eigvalsh(P).min() <= 0:
        raise ConfigError("P: must be positive definite")
    return P


def check_noise(noise, d: int) -> np.ndarray:
    """(d,) non-negative finite sensor-noise bound δ (None → zeros), else ConfigError."""
    n = np.zeros(d) if noise is None else np.asarray(noise, float).ravel()
    if n.shape != (d,) or np.any(n < 0) or not np.all(np.isfinite(n)):
        raise ConfigError(f"noise: expected ({d},) non-negative finite bounds, got {noise!r}")
    return n


def params_of(plant) -> CartPoleParams:
    """The nominal plant: None → NOMINAL, a CartPoleParams instance → itself.

    The class itself is still accepted (it meant "nominal" in older call sites) but new code
    passes None or an instance.
    """
    if plant is None or plant is CartPoleParams:
        return NOMINAL
    if isinstance(plant, CartPoleParams):
        return plant
    raise ConfigError(f"plant: expected CartPoleParams (instance) or None, got {plant!r}")


#: the uncertain parameters of a parameter box, in the order of every (…, 4) parameter array
PARAM_NAMES = ("masspole", "length", "masscart", "force_gain")


def param_intervals(params: CartPoleParams, param_box: dict | None) -> np.ndarray:
    """(4, 2) intervals of (masspole, length, masscart, force_gain); missing keys = nominal point."""
    nominal = {"masspole": params.masspole, "length": params.length, "masscart": params.masscart, "force_gain": 1.0}
    box = dict(param_box or {})
    unknown = set(box) - set(PARAM_NAMES)
    if unknown:
        raise ConfigError(f"param_box: unknown parameter(s) {sorted(unknown)}; allowed {PARAM_NAMES}")
    out = np.empty((4, 2))
    for i, name in enumerate(PARAM_NAMES):
        lo, hi = box.get(name, (nominal[name], nominal[name]))
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
            raise ConfigError(f"param_box.{name}: need finite lo <= hi, got ({lo}, {hi})")
        if lo <= 0:
            raise ConfigError(f"param_box.{name}: must be positive, got lo={lo}")
        out[i] = (lo, hi)
    return out
