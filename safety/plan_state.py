"""The state of running backup plans: one type for the single-state and the batched shield."""

from __future__ import annotations

import numpy as np


class PlanState:
    """Running backup plans of N rows — the one plan-state type (``filter`` uses N = 1).

    ``queue[i]`` is row i's plan (−1 padded), ``pos[i]`` the index of its next action,
    ``length[i]`` its length (a row runs a plan while pos < length), ``margin[i]`` c_n − the
    certified bound of V at the plan's end.  ``first[i]``: row i's next decision is its
    episode's first (set by :meth:`clear`, i.e. at every reset, and at construction unless
    ``first=False``; :meth:`take_first` consumes it) — the decision at which the true state may
    lie anywhere in the certified reset box (``manifest.reset_box``, docs/shield.md).
    ``shift[i]``: row i's x shift s of the sliding certificate (0 after :meth:`clear`; only an
    artifact with ``plans_x_shift_max`` > 0 moves it, :mod:`shieldkit.safety.shield_shift`).
    ``lost[i]``: row i's true state is not known to be in the core V(c_n) + s·e₁ (after an
    ``outside_certificate`` decision, or set by the caller); its next decision takes the recovery
    layer first (:mod:`shieldkit.safety.plan_layer`).  False after :meth:`clear`.
    """

    __slots__ = ("queue", "pos", "length", "margin", "first", "shift", "lost")

    def __init__(self, n: int, horizon: int, first: bool = True):
        self.queue = np.full((n, horizon), -1, np.int64)
        self.pos = np.zeros(n, np.int64)
        self.length = np.zeros(n, np.int64)
        self.margin = np.full(n, np.nan)
        self.first = np.full(n, bool(first))
        self.shift = np.zeros(n)
        self.lost = np.zeros(n, bool)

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

    def take_first(self) -> np.ndarray:
        """(n,) bool: the rows whose decision now is their episode's first; clears the flags
        (every row decides at every call)."""
        f = self.first.copy()
        self.first[:] = False
        return f

    def clear(self, rows=None) -> None:
        """Forget the plans of ``rows`` (indices or mask; None = all); their next decision is
        their episode's first."""
        sel = slice(None) if rows is None else rows
        self.pos[sel] = 0
        self.length[sel] = 0
        self.margin[sel] = np.nan
        self.first[sel] = True
        self.shift[sel] = 0.0
        self.lost[sel] = False
