"""The shield's record vocabulary: why an action was executed (CONTRACTS §F; docs/shield.md)."""

from __future__ import annotations

import numpy as np

REASONS = (
    "admissible",  # proposal kept
    "alternative",  # another admissible action (discrete) / projection onto the interval (continuous)
    "backup",  # no other admissible action: the certified backup
    "outside_certificate",  # off-grid, uncertified cell or beyond the (δ-inflated) safe set
    "qp_failed",  # continuous: empty admissible interval or solver failure -> backup
    "nan_observation",  # NaN/inf or malformed observation -> backup
    "backup_plan",  # plan-table artifact: a committed backup plan continues (measurement not used)
    "layer_plan",  # recovery layer (safety/plan_layer.py): outside the core, a plan into it starts
    "layer_admissible",  # proposal kept: its one step stays in the layer T (safety/layer_steps.py)
    "layer_alternative",  # in T, the proposal's step is not certified: another action's is
)
REASON_CODE = {r: i for i, r in enumerate(REASONS)}
ADM, ALT, BAK, OUT, QPF, NAN_OBS, PLAN, LAYER, LADM, LALT = range(len(REASONS))
#: backup_used by reason code
IS_BACKUP = np.array([False, False, True, True, True, True, True, True, False, False])
