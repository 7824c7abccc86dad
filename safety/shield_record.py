"""The shield's per-step record and the proposal parser (shared by :mod:`shieldkit.safety.shield`)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class ShieldRecord(NamedTuple):
    """What the shield did on one step (immutable; a ``typing.NamedTuple`` because it is
    created on every env step and that is 5× cheaper than a frozen dataclass).

    proposed: the agent's action as received (int, or tuple of floats for continuous;
        ``-1`` / NaN if it was malformed).
    executed: the action sent to the plant.
    intervened: ``executed != proposed``.
    backup_used: the backup policy chose the action.
    margin: c_n − (certified upper bound of V(x⁺) for the executed action) for discrete
        actions when the artifact has ``cell_upper_next_v``; for continuous actions
        level − (‖a + b u‖_P + r)²; while a backup plan runs (``backup_plan``), c_n − the
        certified bound of V at the plan's end (``cell_plan_margin``); NaN when unknown.
    reason: one of :data:`REASONS`.
    """

    proposed: Any
    executed: Any
    intervened: bool
    backup_used: bool
    margin: float
    reason: str

    def as_dict(self) -> dict:
        return self._asdict()


_NAN = float("nan")
_new_record = tuple.__new__  # ShieldRecord without the Python-level NamedTuple __new__ frame


def _as_int_action(a, k: int) -> int:
    """Proposed discrete action → int in 0..k-1, or −1 if malformed."""
    try:
        if isinstance(a, np.ndarray):
            if a.size != 1:
                return -1
            a = a.reshape(()).item()
        ai = int(a)
        if ai != a or not 0 <= ai < k:
            return -1
        return ai
    except (TypeError, ValueError, OverflowError):
        return -1
