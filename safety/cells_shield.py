"""The shield's decision on a cell safe set (``safe_set.kind = "cells"``, docs/artifact.md).

Hooked into :class:`shieldkit.safety.shield.ShieldFilter` (two calls): membership and the
admitted choices come from the measured state x̂ itself (its z cell and x̂₀ against the cell's
admitted ranges), not from the main grid's bits.  A choice is an action or, with
``cells_plans``, an open-loop plan that then runs to its end (the plan state machine of the
plan-table shield: ``backup_plan`` records, measurements unused).

Decision at a measured state:

1. not finite → the linear backup, ``nan_observation``; no choice admitted → the linear
   backup, ``outside_certificate`` (a true state of S is never measured there);
2. an admitted one-step choice equal to the proposal → kept, ``admissible``;
3. the shortest admitted plan that starts with the proposal → kept (``admissible``), the rest
   of the plan follows;
4. else the shortest admitted choice → its first action, ``alternative`` (its plan follows).
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.membership import register_membership
from shieldkit.safety.plan_state import PlanState
from shieldkit.safety.reasons import ADM, ALT, IS_BACKUP, NAN_OBS, OUT, PLAN


class CellMembership:
    """The membership hook for ``safe_set.kind = "cells"``: x̂ is inside iff its z cell admits a
    choice for x̂₀ (the main grid's cells are never "wholly inside": no fast path)."""

    kind = "cells"

    def __init__(self, art):
        self.cells = art.cell_set
        self.cell_inside = np.zeros(art.grid.n_cells, bool)

    def inside(self, X, cell):
        return self.cells.admissible(np.asarray(X, float)).any(axis=1)

    def inside_one(self, x, cell):
        return bool(self.cells.admissible(np.asarray(x, float)[None]).any())


register_membership("cells", CellMembership)


def init_cells(shield, art) -> None:
    """Set the shield up for a cell safe set (called from ``ShieldFilter._init_discrete``)."""
    shield._cells = art.cell_set
    plans = art.arrays.get("cells_plans")
    U = art.cell_set.adm_lo.shape[1]
    shield._choice_plans = (np.arange(U, dtype=np.int64)[:, None] if plans is None
                            else np.asarray(plans, np.int64))
    shield._choice_len = (shield._choice_plans >= 0).sum(axis=1)
    # shortest first (stable): the order in which admitted choices are preferred
    shield._choice_rank = np.argsort(np.argsort(shield._choice_len, kind="stable"), kind="stable")
    shield._fast4 = False  # the unrolled path reads the main grid's bits
    shield.plans = True
    shield._plan_np = shield._choice_plans
    shield._plan1 = PlanState(1, shield._choice_plans.shape[1])


def decide_cells(shield, X: np.ndarray, a: np.ndarray, plans: PlanState | None):
    """The decision of the module docstring on N measured states X (N, n), proposals a (N,)."""
    art = shield.artifact
    N = X.shape[0]
    fin = np.all(np.isfinite(X), axis=1)
    Xs = np.clip(np.nan_to_num(X, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)
    adm = shield._cells.admissible(Xs) & fin[:, None]  # (N, U)
    inside = adm.any(axis=1)
    first, L, rank = shield._choice_plans[:, 0], shield._choice_len, shield._choice_rank
    big = len(L) + 1
    starts_a = first[None, :] == a[:, None]
    own = np.where(adm & starts_a, rank[None, :], big)  # the proposal's shortest admitted choice
    anyc = np.where(adm, rank[None, :], big)
    order = np.argsort(rank)  # rank → choice
    u_own = order[np.minimum(own.min(axis=1), len(L) - 1)]
    u_any = order[np.minimum(anyc.min(axis=1), len(L) - 1)]
    keep = (a >= 0) & (own.min(axis=1) < big)
    u = np.where(keep, u_own, u_any)
    lin = art.nearest_action(art.linear_law(Xs))
    ex = np.where(keep, a, np.where(inside, first[u], lin)).astype(np.int64)
    code = np.where(~fin, NAN_OBS, np.where(~inside, OUT, np.where(keep, ADM, ALT))).astype(np.int64)
    margin = np.full(N, np.nan)
    if plans is not None:
        run = plans.override(ex, code, margin, PLAN)  # a started plan runs to its end
        start = ~run & inside & (L[u] > 1)
        if start.any():
            plans.start(start, shield._choice_plans[u[start]], L[u[start]], margin[start])
    return ex, shield._records(a, ex, ex != a, IS_BACKUP[code], margin, code)
