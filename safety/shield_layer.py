r"""The shield's recovery layer: rows whose true state is not known to be in the core.

**Why it is sound.**  The plan certificate's shield keeps the true state in E_s = V(c_n) + s·e₁
by induction from a reset (:mod:`shieldkit.safety.shield_shift`).  When the induction is broken
(an ``outside_certificate`` decision, or a start the caller marks with
:meth:`ShieldFilter.mark_lost`), the row is *lost*: the core's decisions no longer apply to it.
A lost row measured at x̂ in a layer cell m within m's x range runs m's plan to its end
whatever the measurements (:mod:`shieldkit.safety.plan_layer`: for every true state consistent
with x̂ the plan keeps the limits and ends in E_s with s = fl(x̂₀ + t_m)); the row's shift
becomes that s, and the induction holds again from the plan's end.  A plan of a higher level ends
with every measurement in a cell of a lower level: the row stays lost and its next decision takes
that cell's plan, so within ``level`` plans it is in the core.  A lost row that no layer cell
covers stays lost and is flagged ``outside_certificate``.

**Steps inside T** (an artifact with ``layer_step_xrange``, :mod:`shieldkit.safety.layer_steps`).
At a measurement in a good cell m within its x range, action a is *admissible in T* when x̂₀ lies
in I(m, a): every true successor then has every measurement covered by T again.  So K ∪ T is a set
the agent may roam in: a lost row keeps an admissible proposal (``layer_admissible``), else takes
another admissible action (``layer_alternative``, m's plan's first action first), else runs m's
plan (``layer_plan``) back into the core.  A core row whose proposal the core does not admit
(it would take an ``alternative`` or ``backup``) keeps it when it is admissible in T; the row is
then lost (its true successor is in T, no longer known in E_s) until a plan brings it back.
"""

from __future__ import annotations

import numpy as np

from shieldkit.safety.plan_state import PlanState
from shieldkit.safety.reasons import ALT, BAK, LADM, LALT, LAYER, NAN_OBS, OUT
from shieldkit.synthesis.errors import ConfigError


def decide_layer(shield, raw, free, a, ex, code, margin, plans: PlanState) -> None:
    """Rows ``free`` (finite, no plan popped now) that are outside the certificate or lost take the
    layer; with step intervals, core rows whose proposal ``a`` the core does not admit may take a
    step into T (in place: ``ex``, ``code``, ``margin``, the plan state and the rows' shifts).

    ``raw``: (N, 4) the measurements before the x shift (the layer reads x̂₀ itself).
    """
    layer = shield._layer
    steps = layer.step_xrange is not None
    lost = free & ((code == OUT) | plans.lost)
    cand = lost | (free & ((code == ALT) | (code == BAK))) if steps else lost
    if not cand.any():
        return
    rows = np.flatnonzero(cand)
    cell, s = layer.decide(raw[rows])
    got = cell >= 0
    todo = lost[rows]  # the rows the layer must decide (a core row keeps its decision unless it steps)
    if steps and got.any():
        g = np.flatnonzero(got)
        adm = layer.step_admissible(cell[g], raw[rows[g], 0])  # (n, k)
        ag = a[rows[g]]
        keep = (ag >= 0) & adm[np.arange(g.size), np.maximum(ag, 0)]
        first = layer.plan[cell[g], 0].astype(np.int64)
        # another admissible action: the plan's first one if admissible, else the lowest index
        alt = np.where(adm[np.arange(g.size), first], first, np.argmax(adm, axis=1))
        use_alt = ~keep & adm.any(axis=1) & todo[g]
        rk, ra = rows[g[keep]], rows[g[use_alt]]
        ex[rk], code[rk], margin[rk] = a[rk], LADM, np.nan
        ex[ra], code[ra], margin[ra] = alt[use_alt], LALT, np.nan
        plans.lost[rk] = True  # a core row that steps into T is no longer known in E_s
        todo[g[keep | use_alt]] = False
    rows, cell, s, got = rows[todo], cell[todo], s[todo], got[todo]
    if rows.size == 0:
        return
    r, cl = rows[got], cell[got]
    if r.size:
        q = np.full((r.size, plans.queue.shape[1]), -1, np.int64)
        q[:, : layer.plan.shape[1]] = layer.plan[cl]
        ex[r], code[r], margin[r] = q[:, 0], LAYER, np.nan
        plans.start(r, q, layer.length[cl].astype(np.int64), np.full(r.size, np.nan))
        # a level-1 plan ends in the core at s = x̂₀ + t; a higher level's in lower-level cells: still lost
        to_core = layer.level[cl] == 1
        plans.shift[r[to_core]] = s[got][to_core]
        plans.lost[r] = ~to_core
    miss = rows[~got]
    plans.lost[miss] = True
    code[miss] = np.where(code[miss] == NAN_OBS, NAN_OBS, OUT)


def mark_lost(shield, plans: PlanState | None, rows) -> None:
    """Mark ``rows`` (indices, mask or None = all) of ``plans`` lost (module docstring)."""
    if shield._layer is None:
        raise ConfigError("mark_lost: the artifact has no recovery layer (layer_* arrays)")
    if plans is None:
        raise ConfigError("mark_lost_batch: give the batch size n before the first filter_batch call")
    sel = slice(None) if rows is None else rows
    plans.lost[sel] = True
    plans.first[sel] = False  # a lost row's start is no reset: the reset-box claim does not hold


__all__ = ["decide_layer", "mark_lost"]
