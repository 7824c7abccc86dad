"""Sub-FOU bounds: constants delta_lower <= h~_ij = w~_i m~_j <= delta_upper on each premise sub-region.

:func:`sub_fou_bounds` splits the premise range of the controller's premise
variable into ``tau + 1`` equal sub-regions and gives constants
``delta_lower[l, i, j] <= h~_ij(x) <= delta_upper[l, i, j]``, valid in region ``l``
for every admissible parameter (the LMIs of :mod:`shieldkit.synthesis.lmi` use them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError
from .ts_base import IT2TSModel
from .ts_controller import PiecewiseLinearMF

__all__ = ["SubFOUBounds", "sub_fou_bounds"]


@dataclass(frozen=True, eq=False)
class SubFOUBounds:
    """Constant bounds on h~_ij = w~_i m~_j in each premise sub-region.

    Attributes:
        edges: (tau + 2,) region edges in the controller's premise variable.
        delta_lower, delta_upper: (tau + 1, p, c).
        premise: state index of the partitioned premise variable.
        margin: (tau + 1,) the sampling margin added per region.
    """

    edges: np.ndarray
    delta_lower: np.ndarray
    delta_upper: np.ndarray
    premise: int
    margin: np.ndarray

    @property
    def tau(self) -> int:
        return self.edges.size - 2

    def region_of(self, z: np.ndarray) -> np.ndarray:
        """Index of the sub-region containing each premise value (clipped to the domain)."""
        return np.clip(np.searchsorted(self.edges, z, side="right") - 1, 0, self.tau)


def _grid_bounds(model: IT2TSModel, controller: PiecewiseLinearMF, lo: float, hi: float,
                 n: int, q_pos: int, L_w: float, L_m: float):
    z1 = np.linspace(lo, hi, n)
    z1 = np.union1d(z1, controller.breakpoints[(controller.breakpoints > lo) & (controller.breakpoints < hi)])
    z = np.tile(0.5 * model.premise_bounds.sum(axis=1), (z1.size, 1))
    z[:, q_pos] = z1
    wl, wu = np.asarray(model.lower(z)), np.asarray(model.upper(z))
    ml, mu = controller.lower_at(z1), controller.upper_at(z1)
    hl = wl[:, :, None] * ml[:, None, :]
    hu = wu[:, :, None] * mu[:, None, :]
    h = np.max(np.diff(z1)) if z1.size > 1 else 0.0
    # |d(w m)/dz| <= L_w * 1 + 1 * L_m for grades in [0, 1]; every z in [lo, hi] is
    # within h/2 of a grid node.
    marg = (L_w + L_m) * h / 2.0
    return hl.min(axis=0) - marg, hu.max(axis=0) + marg, marg


def _lipschitz_estimate(model: IT2TSModel, q_pos: int, n: int = 4001, safety: float = 2.0) -> float:
    lo, hi = model.premise_bounds[q_pos]
    z1 = np.linspace(lo, hi, n)
    z = np.tile(0.5 * model.premise_bounds.sum(axis=1), (n, 1))
    z[:, q_pos] = z1
    dz = z1[1] - z1[0]
    slopes = [np.abs(np.diff(np.asarray(f(z)), axis=0)).max() / dz for f in (model.lower, model.upper)]
    return safety * float(max(slopes))


def sub_fou_bounds(
    model: IT2TSModel,
    controller: PiecewiseLinearMF,
    tau: int = 3,
    n_samples: int = 401,
    lipschitz_safety: float = 2.0,
) -> SubFOUBounds:
    """Sub-FOU bounds on ``h~_ij = w~_i m~_j`` over ``tau + 1`` equal premise sub-regions.

    The controller's premise variable (which must be one of the model's premise
    variables; with several model premises the others are not partitioned and must
    not affect the grades — only single-premise models are partitioned here) is split
    into ``tau + 1`` equal intervals of ``model.premise_bounds``.  In each interval:

    * ``delta_lower = min over a grid of w_lower_i(z) m_lower_j(z) - margin``,
      ``delta_upper = max over the grid of w_upper_i(z) m_upper_j(z) + margin``;
      since ``w_lower <= w~ <= w_upper`` and ``m_lower <= m~ <= m_upper`` with all
      grades in [0, 1], the products bound ``h~`` pointwise.
    * The grid has ``n_samples`` points plus the controller breakpoints; the margin is
      ``(L_w + L_m) h / 2`` with h the largest grid spacing, L_m the exact slope bound
      of the piecewise-linear controller grades and L_w = ``lipschitz_safety`` times the
      largest finite-difference slope of the model's lower/upper grades on a
      4001-point grid.  This is sound as long as the model grades' true Lipschitz
      constant is at most that (the smooth grades here vary on scales far above the
      grid spacing).
    * Bounds are clipped to [0, 1] and intersected with the whole-domain (tau = 0)
      bounds, so a refinement never loosens a bound (feasibility cannot shrink when the
      partition is refined, e.g. tau = 0 -> 1 -> 3 -> 7 -> 15).
    """
    if int(tau) != tau or tau < 0:
        raise ConfigError(f"sub_fou_bounds.tau: need an integer >= 0, got {tau}")
    tau = int(tau)
    if controller.premise not in model.premise_index:
        raise ConfigError(
            f"sub_fou_bounds.controller.premise: state {controller.premise} is not a model premise "
            f"{model.premise_index}"
        )
    if len(model.premise_index) != 1:
        raise ConfigError("sub_fou_bounds: only single-premise models can be partitioned")
    if n_samples < 2:
        raise ConfigError("sub_fou_bounds.n_samples: need at least 2")
    q_pos = model.premise_index.index(controller.premise)
    lo, hi = model.premise_bounds[q_pos]
    L_w = _lipschitz_estimate(model, q_pos, safety=lipschitz_safety)
    L_m = controller.lipschitz()
    g_lo, g_hi, _ = _grid_bounds(model, controller, lo, hi, 4 * n_samples, q_pos, L_w, L_m)
    edges = np.linspace(lo, hi, tau + 2)
    dl, du, mg = [], [], []
    for l in range(tau + 1):
        a, b, m = _grid_bounds(model, controller, edges[l], edges[l + 1], n_samples, q_pos, L_w, L_m)
        dl.append(np.maximum(a, g_lo))
        du.append(np.minimum(b, g_hi))
        mg.append(m)
    dl = np.clip(np.array(dl), 0.0, 1.0)
    du = np.clip(np.array(du), 0.0, 1.0)
    return SubFOUBounds(edges, dl, du, controller.premise, np.array(mg))
