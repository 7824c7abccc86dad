"""IT2 controller memberships, piecewise linear in one premise variable, and the blended law u = sum_j m_j G_j x.

Controller memberships (:class:`PiecewiseLinearMF`) are given by breakpoints and
lower/upper grades at the breakpoints, evaluated by ``np.interp`` (constant beyond
the end breakpoints), so that any reader of the artifact can evaluate the backup
policy.  The default controllers are type-1 (``lower == upper``) hat partitions
that sum to one exactly; all uncertainty lives in the model.  If ``lower !=
upper`` is given, the two are treated the same way as model grades: bounds on
normalized grades (``sum_j lower_j <= 1 <= sum_j upper_j`` is checked), and the
blended law evaluated by :meth:`PiecewiseLinearMF.grades` uses the mid grade
``(lower + upper) / 2`` renormalized to sum one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

__all__ = ["PiecewiseLinearMF"]


@dataclass(frozen=True, eq=False)
class PiecewiseLinearMF:
    """c controller memberships, piecewise linear in one premise variable.

    Attributes:
        breakpoints: (k,) strictly increasing premise values.
        lower, upper: (c, k) grades at the breakpoints (type-1 when equal).
        premise: which state component is the premise (e.g. 2 = theta).
    """

    breakpoints: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    premise: int = 2

    def __post_init__(self):
        bp = np.asarray(self.breakpoints, float)
        lo = np.atleast_2d(np.asarray(self.lower, float))
        up = np.atleast_2d(np.asarray(self.upper, float))
        if bp.ndim != 1 or bp.size < 2:
            raise ConfigError(f"PiecewiseLinearMF.breakpoints: expected (k,) with k >= 2, got {bp.shape}")
        if not np.all(np.isfinite(bp)) or np.any(np.diff(bp) <= 0):
            raise ConfigError("PiecewiseLinearMF.breakpoints: must be finite and strictly increasing")
        if lo.shape != up.shape or lo.shape[1] != bp.size:
            raise ConfigError(
                f"PiecewiseLinearMF.lower/upper: expected (c, {bp.size}) each, got {lo.shape} and {up.shape}"
            )
        if np.any(lo < 0) or np.any(up > 1) or np.any(lo > up):
            raise ConfigError("PiecewiseLinearMF.lower/upper: need 0 <= lower <= upper <= 1")
        if np.any(lo.sum(0) > 1 + 1e-9) or np.any(up.sum(0) < 1 - 1e-9):
            raise ConfigError(
                "PiecewiseLinearMF.lower/upper: normalized grades must be able to sum to one "
                "(sum lower <= 1 <= sum upper at every breakpoint)"
            )
        object.__setattr__(self, "breakpoints", bp)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", up)

    @property
    def c(self) -> int:
        return self.lower.shape[0]

    def _interp(self, table: np.ndarray, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, float).reshape(-1)
        return np.stack([np.interp(z, self.breakpoints, row) for row in table], axis=1)

    def lower_at(self, z: np.ndarray) -> np.ndarray:
        """Lower grades at premise values ``z (N,)`` -> (N, c)."""
        return self._interp(self.lower, z)

    def upper_at(self, z: np.ndarray) -> np.ndarray:
        """Upper grades at premise values ``z (N,)`` -> (N, c)."""
        return self._interp(self.upper, z)

    def grades(self, z: np.ndarray) -> np.ndarray:
        """Normalized grades used by the blended law, (N, c), rows sum to one."""
        g = 0.5 * (self.lower_at(z) + self.upper_at(z))
        return g / np.maximum(g.sum(axis=1, keepdims=True), 1e-300)

    def lipschitz(self) -> float:
        """Exact Lipschitz constant of the lower/upper grades (max breakpoint slope)."""
        d = np.diff(self.breakpoints)
        return float(max(np.abs(np.diff(self.lower, axis=1) / d).max(),
                         np.abs(np.diff(self.upper, axis=1) / d).max()))

    def control(self, x: np.ndarray, G: np.ndarray) -> np.ndarray:
        """Blended law ``u = sum_j m_j(z) G_j x`` on a batch: x (N, n), G (c, m, n) -> (N, m)."""
        x = np.atleast_2d(np.asarray(x, float))
        mj = self.grades(x[:, self.premise])
        return np.einsum("nj,jmk,nk->nm", mj, np.asarray(G, float), x)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"ctrl_breakpoints": self.breakpoints.copy(), "ctrl_lower": self.lower.copy(),
                "ctrl_upper": self.upper.copy()}

    @staticmethod
    def hats(nodes: Sequence[float], premise: int = 2) -> PiecewiseLinearMF:
        """Type-1 triangular partition with peaks at ``nodes`` (shoulders at the ends)."""
        nodes = np.asarray(nodes, float)
        eye = np.eye(nodes.size)
        return PiecewiseLinearMF(nodes, eye, eye.copy(), premise)

    @staticmethod
    def symmetric_hats(abs_nodes: Sequence[float], premise: int = 2) -> PiecewiseLinearMF:
        """Type-1 partition in ``|z|``: hats with peaks at ``0 = a_0 < a_1 < ...`` mirrored.

        E.g. ``symmetric_hats([0, 0.2])`` gives 2 rules, "centre" (1 at 0, 0 at ±0.2)
        and "outer" (0 at 0, 1 beyond ±0.2).  Breakpoints are ``[-a_k..-a_1, 0, a_1..a_k]``.
        """
        a = np.asarray(abs_nodes, float)
        if a.ndim != 1 or a.size < 2 or a[0] != 0 or np.any(np.diff(a) <= 0):
            raise ConfigError("symmetric_hats.abs_nodes: need 0 = a_0 < a_1 < ... (at least 2)")
        bp = np.concatenate([-a[:0:-1], a])
        eye = np.eye(a.size)
        tab = np.concatenate([eye[:, :0:-1], eye], axis=1)
        return PiecewiseLinearMF(bp, tab, tab.copy(), premise)
