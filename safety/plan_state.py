"""The state of running backup plans: one type for the single-state and the batched shield."""

from __future__ import annotations

import numpy as np


class PlanState:
    """Running backup plans of N rows — the one plan-state type (``filter`` uses N = 1).

    ``queue[i]`` is row i's plan (−1 padded), ``pos[i]`` the index of its next action,
    ``length[i]`` its length (a row runs a plan while pos < length), ``margin[i]`` c_n − the
    certified bound of V at the plan's end.
    """

    __slots__ = ("queue", "pos", "length", "margin")

    def __init__(self, n: int, horizon: int):
        self.queue = np.full((n, horizon), -1, np.int64)
        self.pos = np.zeros(n, np.int64)
        self.length = np.zeros(n, np.int64)
        self.margin = np.full(n, np.nan)

    @property
    def n(self) -> int:
        return self.pos.shape[0]

    def running(self) -> np.ndarray:
        return self.pos < self.length

    def advance(self, rows: np.ndarray) -> np.ndarray:
        """Next action of each running row in the mask ``rows``; moves them one step on."""
        acts = self.queue[rows, self.pos[rows]]
        self.pos[rows] += 1
        return acts

    def override(self, ex: np.ndarray, code: np.ndarray, margin: np.ndarray, plan_code: int) -> np.ndarray:
        """Rows with a running plan execute its next action whatever the measurement: set
        ``ex``, ``code`` (to ``plan_code``) and ``margin`` in place; return those rows' mask."""
        run = self.running()
        if run.any():
            ex[run] = self.advance(run)
            code[run] = plan_code
            margin[run] = self.margin[run]
        return run

    def start(self, rows: np.ndarray, plans: np.ndarray, lengths: np.ndarray, margins: np.ndarray) -> None:
        """Rows (mask) start plans whose first action executes now."""
        self.queue[rows] = plans
        self.length[rows] = lengths
        self.pos[rows] = 1
        self.margin[rows] = margins

    def start1(self, plan: np.ndarray, length: int, margin: float) -> None:
        """Row 0 starts a plan (the single-state path's :meth:`start`)."""
        self.queue[0] = plan
        self.length[0] = length
        self.pos[0] = 1
        self.margin[0] = margin

    def clear(self, rows=None) -> None:
        """Forget the plans of ``rows`` (indices or mask; None = all)."""
        sel = slice(None) if rows is None else rows
        self.pos[sel] = 0
        self.length[sel] = 0
        self.margin[sel] = np.nan
