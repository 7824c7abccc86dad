"""Runtime shield: filter proposed actions through the certificate in an artifact.

Built only from an :class:`~shieldkit.safety.artifact.Artifact` (see ``docs/shield.md``).

**One decision.**  :meth:`ShieldFilter.filter_batch` is the reference: one vectorized
decision for N measured states (``_decide_discrete`` / ``_decide_continuous``).
:meth:`ShieldFilter.filter` runs the same function on one row; its only code of its own is an
unrolled hot path for the commonest case (a 4-d state in a cell wholly inside the safe set,
proposal admissible → kept) and the pop of a running plan, both tested equal to the reference.

Discrete actions (per-cell tables):
  outside the certificate (NaN/inf or malformed observation, off-grid, uncertified cell, or
  beyond the safe set by the artifact's membership test, :mod:`shieldkit.safety.membership`)
  → the backup's action (the linear law where the table has none), flagged, decided again at
  every step; else keep the proposal if its bit is set in the measured state's cell; else the
  admissible action with the best certified margin; else the cell's backup action.  The
  sensor-noise margin δ is inside the tables (certification inflates every cell by δ) and in
  the membership test (a true state of V(c_n) may be measured ρ_δ = max_{|e|≤δ} ‖e‖_P out).
  With a plan-table artifact, a ``backup`` decision *inside* the certificate starts the
  cell's plan, executed to its end whatever the measurements (``backup_plan``); a backup from
  outside the certificate never starts one (no certificate covers that start).  With a
  certified reset box (``manifest.reset_box`` > 0) an episode's first decision (after
  :meth:`ShieldFilter.reset` / ``reset=`` rows) also counts a measurement of R ⊕ δ as inside.
  With ``manifest.plans_x_shift_max`` > 0 (the x-sliding certificate) each row holds a shift s
  and every decision above is made on x̂ − s·e₁ (:mod:`shieldkit.safety.shield_shift`).
  A recovery layer (``layer_*`` arrays) takes the rows outside the certificate or *lost*
  (:mod:`shieldkit.safety.shield_layer`).

Continuous force (scalar input, closed form; :mod:`shieldkit.safety.projection`):
  V(x⁺) ≤ (‖a + b u‖_P + r)² with the artifact's ``cell_radius`` r, so the admissible set is
  an interval and the projection of the proposal a clip (or a QP with ``solver="qp"``).  An
  empty interval or a failed solve executes the backup and flags ``qp_failed``.

``filter`` never raises on bad observations or proposals.
"""

from __future__ import annotations

import os
from math import isfinite

import numpy as np

from shieldkit.safety.artifact import Artifact, _bits_name, read_artifact
from shieldkit.safety.bits import unpack_admissible
from shieldkit.safety.cells_shield import decide_cells, init_cells
from shieldkit.safety.membership import membership_for
from shieldkit.safety.plan_state import PlanState
from shieldkit.safety.projection import (  # noqa: F401  (re-exported: the documented import path)
    admissible_interval,
    cartpole_affine,
    project_interval,
    project_qp,
)
from shieldkit.safety.reasons import (  # noqa: F401  (REASON_CODE re-exported)
    ADM,
    ALT,
    BAK,
    IS_BACKUP,
    NAN_OBS,
    OUT,
    PLAN,
    REASON_CODE,
    REASONS,
)
from shieldkit.safety.shield_continuous import decide_continuous, init_continuous
from shieldkit.safety.shield_layer import decide_layer, mark_lost
from shieldkit.safety.shield_record import _NAN, ShieldRecord, _as_int_action, _new_record  # noqa: F401
from shieldkit.safety.shield_shift import ShiftRule
from shieldkit.synthesis.errors import ArtifactError, ConfigError

_ADM, _ALT, _BAK, _OUT, _NAN_OBS, _PLAN = ADM, ALT, BAK, OUT, NAN_OBS, PLAN


class ShieldFilter:
    """Runtime safety filter built from an artifact.

    Args:
        artifact: a validated :class:`Artifact`.
        mode: ``"invariance"`` (certificate: V(x⁺) ≤ c_n) or ``"decrease"``
            (discrete: the ``cell_admissible_decrease`` table as certified — the certifier
            already lets invariance suffice on cells inside V(c_0); continuous: V(x⁺) below
            a lower bound of V(x) minus ``decrease_margin``, invariance where the true
            state is surely inside V(c_0)).
        solver: continuous only: ``"closed-form"`` (scalar input), ``"qp"`` (cvxpy), or
            ``"auto"`` (closed form for m = 1, QP otherwise).
    """

    def __init__(self, artifact: Artifact, mode: str = "invariance", solver: str = "auto"):
        if not isinstance(artifact, Artifact):
            raise ArtifactError(f"ShieldFilter needs an Artifact, got {type(artifact).__name__}")
        if mode not in ("invariance", "decrease"):
            raise ConfigError(f"shield.mode: expected 'invariance' or 'decrease', got {mode!r}")
        if solver not in ("auto", "closed-form", "qp"):
            raise ConfigError(f"shield.solver: expected 'auto', 'closed-form' or 'qp', got {solver!r}")
        self.artifact = art = artifact
        self.mode = mode
        self.discrete = art.discrete
        self.n = art.state_dim
        self.c_n = art.c_n
        self.c_0 = art.c_0
        self.membership = membership_for(art)
        # δ consumed here: the measured state may be up to ‖δ‖_P beyond the level set.
        self.noise_radius = art.noise_radius
        self.v_outside = (np.sqrt(art.c_n) + self.noise_radius) ** 2
        # measured V below which the true state is surely in V(c_0) (continuous decrease mode)
        self.v_inner = max(0.0, np.sqrt(art.c_0) - self.noise_radius) ** 2
        self._plan1 = self._planN = self._shift = self._layer = None
        self._layer_steps = False
        self.x_shift_max = 0.0  # s_max of the x-sliding certificate (0: none)
        if self.discrete:
            self._init_discrete(art, mode)
        else:
            self._init_continuous(art, mode, solver)

    def _init_discrete(self, art, mode):
        self.k = art.n_actions
        name = _bits_name(mode)
        if name not in art.arrays:
            raise ArtifactError(f"manifest.arrays: shield mode '{mode}' needs array '{name}'")
        self._bits_np = art.arrays[name].astype(np.uint8)
        self._table_np = art.cell_backup.astype(np.int64)
        up = art.arrays.get("cell_upper_next_v")
        self._upper_np = None if up is None else np.asarray(up, float)
        # hot path (filter): the bits of cells certified and wholly inside the safe set, as a
        # bytes object (indexing gives a Python int with no numpy overhead); 0 elsewhere, which
        # sends the state to the reference decision
        sure = self.membership.cell_inside & (self._table_np >= 0)
        self._fast_bits = np.where(sure, self._bits_np, 0).astype(np.uint8).tobytes()
        self._sure = sure.astype(np.uint8).tobytes()
        self._bits = self._bits_np.tobytes()
        self._table1 = (self._table_np + 1).astype(np.uint8).tobytes()  # 0 = uncertified
        self._upper = None if up is None else memoryview(np.ascontiguousarray(self._upper_np).ravel())
        self._K = tuple(float(v) for v in art.K[0])
        self._forces = tuple(float(f) for f in art.forces)
        self._linear_fast = art.manifest.backup.kind != "it2-lmi"
        g = art.grid
        T = art.transform  # cells in y = T x when the certificate used a transformed grid
        self._T = None if T is None else tuple(tuple(float(v) for v in row) for row in T)
        strides = np.cumprod((1,) + tuple(int(s) for s in g.shape[:0:-1]))[::-1]
        self._geom = (tuple(float(v) for v in g.lo), tuple(float(h - lo) for lo, h in zip(g.lo, g.hi, strict=True)),
                      tuple(int(s) for s in g.shape), tuple(int(s) for s in strides))
        self._fast4 = self.n == 4
        self.plans = art.cell_plan is not None
        if self.plans:
            self._plan_np = art.cell_plan.astype(np.int64)
            self._plan_len_np = art.cell_plan_length.astype(np.int64)
            pm = art.arrays.get("cell_plan_margin")
            self._plan_margin_np = np.full(self._plan_len_np.size, np.nan) if pm is None else np.asarray(pm, float)
            # the x-sliding certificate (plans_x_shift_max > 0): each row holds a shift s
            self._shift = ShiftRule.from_artifact(art)
            self.x_shift_max = 0.0 if self._shift is None else self._shift.s_max
            self._layer = art.layer  # the recovery layer around the sliding core (None: none)
            self._layer_steps = self._layer is not None and self._layer.step_xrange is not None
            self._queue_h = max(self._plan_np.shape[1], 0 if self._layer is None else self._layer.plan.shape[1])
            # one queue width for both kinds of plans (the layer's may be longer)
            self._plan_np = np.pad(self._plan_np, ((0, 0), (0, self._queue_h - self._plan_np.shape[1])),
                                   constant_values=-1)
            self._plan1 = PlanState(1, self._queue_h)
        # the certified reset box R = [−r, r]^n (manifest.reset_box, validated against the plan
        # certificate): at an episode's first decision a measurement within R ⊕ δ ⊕ float32
        # rounding counts as covered — the plans and bits of every cell a state of R can be
        # measured in hold for every true start in (cell ⊕ δ) ∩ (S ∪ R)
        r = float(art.manifest.reset_box)
        self._reset_meas = None
        if r > 0 and self.plans:
            d = np.asarray(art.noise_bound, float)
            # |x̂ − x| ≤ δ + 2⁻²³(|x| + δ) (two float32 casts); 2⁻²² keeps a factor 2 of slack,
            # which is harmless: a measurement of a true state of R never falls outside it
            self._reset_meas = r + d + 2.0**-22 * (r + d) + 1e-30
        self._cells = None
        if art.cell_set is not None:  # a cell safe set decides membership and choices per x̂
            init_cells(self, art)

    def _init_continuous(self, art, mode, solver):
        init_continuous(self, art, mode, solver)

    @classmethod
    def from_artifact(cls, path_or_artifact: str | os.PathLike | Artifact, mode: str = "invariance",
                      solver: str = "auto") -> ShieldFilter:
        """Build from an artifact directory (validated by :func:`read_artifact`) or object."""
        art = path_or_artifact if isinstance(path_or_artifact, Artifact) else read_artifact(path_or_artifact)
        return cls(art, mode=mode, solver=solver)

    # ------------------------------------------------------------------ plan state
    def reset(self) -> None:
        """Forget every running backup plan, of :meth:`filter` and of :meth:`filter_batch` (the
        wrappers call it at every reset; a batch may then change its size)."""
        if self._plan1 is not None:
            self._plan1.clear()
        self._planN = None

    def reset_batch(self, rows=None) -> None:
        """Forget running plans of :meth:`filter_batch` (``rows``: indices or bool mask; None = all)."""
        if self._planN is not None:
            self._planN.clear(rows)

    def set_shift(self, s: float) -> None:
        """Set :meth:`filter`'s x shift s (safety/shield_shift.py).  The caller asserts that the
        true state is in V(c_n) + s·e₁ at the next decision; this drops the reset-box claim."""
        self._set_shifts(self._plan1, [s])

    def set_shift_batch(self, s) -> None:
        """:meth:`set_shift` for every row of :meth:`filter_batch` ((N,) shifts; sizes the batch)."""
        s = np.asarray(s, float).reshape(-1)
        self._set_shifts(self._batch_plans(s.size), s)

    def _set_shifts(self, plans, s) -> None:
        if self._shift is None:
            raise ConfigError("set_shift: the artifact certifies no x shift (manifest.plans_x_shift_max = 0)")
        if plans.running().any():
            raise ConfigError("set_shift: a backup plan is running; its shift is fixed until it ends")
        plans.shift[:] = self._shift.check(s)
        plans.first[:] = False

    def mark_lost(self) -> None:
        """The next :meth:`filter` takes the recovery layer first (safety/shield_layer.py)."""
        mark_lost(self, self._plan1, None)

    def mark_lost_batch(self, rows=None, n: int | None = None) -> None:
        """:meth:`mark_lost` for ``rows`` (None: all) of :meth:`filter_batch` (``n``: a new batch's size)."""
        mark_lost(self, self._planN if n is None else self._batch_plans(int(n)), rows)

    @property
    def shift(self) -> float:
        """:meth:`filter`'s current x shift s (0 without a sliding certificate)."""
        return 0.0 if self._plan1 is None else float(self._plan1.shift[0])

    @property
    def plan_running(self) -> bool:
        """A plan started by :meth:`filter` has actions left."""
        p = self._plan1
        return p is not None and bool(p.pos[0] < p.length[0])

    def _batch_plans(self, N: int) -> PlanState | None:
        if not (self.discrete and self.plans):
            return None
        if self._planN is None or self._planN.n != N:
            if self._planN is not None and self._planN.running().any():
                raise ConfigError(
                    f"filter_batch: the batch size changed from {self._planN.n} to {N} while backup plans "
                    "run; rows would inherit another row's plan. Call reset_batch() first.")
            self._planN = PlanState(N, self._plan_np.shape[1])  # padded to the layer's plans too
        return self._planN

    # ------------------------------------------------------------------ one state
    def filter(self, x, proposed):
        """Filter one proposed action at measured state ``x`` → ``(executed, ShieldRecord)``.

        The reference decision of :meth:`filter_batch` on one row.  With a plan-table
        artifact the shield has state: once the backup starts a plan, the next calls execute
        the rest of it whatever the measurement (``reason="backup_plan"``); call
        :meth:`reset` at every episode start (the wrappers do).
        """
        if not self.discrete:
            return self._filter_continuous(x, proposed)
        a = proposed if type(proposed) is int and 0 <= proposed < self.k else _as_int_action(proposed, self.k)
        p = self._plan1
        if p is not None and p.pos[0] < p.length[0]:  # a running plan: pop (PlanState.advance on row 0)
            ex = int(p.queue[0, p.pos[0]])
            p.pos[0] += 1
            return ex, _new_record(ShieldRecord, (a, ex, ex != a, True, float(p.margin[0]), "backup_plan"))
        raw = x
        if self._shift is not None:  # the sliding certificate decides on x̂ − s·e₁ (shield_shift)
            x = self._shift.apply1(x, p, self._row)
        if (self._fast4 and (p is None or not (p.first[0] or p.lost[0])) and type(x) is np.ndarray
                and x.shape == (4,) and x.dtype.kind in "fiub"):
            x0, x1, x2, x3 = x.tolist()
            if isfinite(x0) and isfinite(x1) and isfinite(x2) and isfinite(x3):
                out = self._decide4(x0, x1, x2, x3, a)
                if out is not None:
                    return out
        ex, rec = self._decide_discrete(self._row(x), np.array([a], np.int64), p,
                                        raw=None if self._layer is None else self._row(raw))
        return int(ex[0]), _new_record(ShieldRecord, (a, int(ex[0]), bool(rec["intervened"][0]), bool(
            rec["backup_used"][0]), float(rec["margin"][0]), REASONS[rec["reason_code"][0]]))

    def _decide4(self, x0, x1, x2, x3, a):
        """:meth:`_decide_discrete` for one finite 4-d state, unrolled in plain Python (no numpy call).

        An optimization of the reference, tested equal to it (tests/test_shield_decision.py).
        """
        cell = self._cell4(x0, x1, x2, x3)
        up = self._upper
        k = self.k
        if cell >= 0:
            if a >= 0 and (self._fast_bits[cell] >> a) & 1:  # certified, wholly inside: V not needed
                return a, _new_record(ShieldRecord, (a, a, False, False, _NAN if up is None else
                                                     self.c_n - up[cell * k + a], "admissible"))
            t = self._table1[cell] - 1
            inside = t >= 0 and (self._sure[cell] or self.membership.inside_one((x0, x1, x2, x3), cell))
        else:
            t, inside = -1, False
        if not inside:
            if self._layer is not None:  # the recovery layer decides (the reference path)
                return None
            ex = t if t >= 0 else self._linear_action((x0, x1, x2, x3))
            m = _NAN if up is None or cell < 0 else self.c_n - up[cell * k + ex]
            return ex, _new_record(ShieldRecord, (a, ex, ex != a, True, m, "outside_certificate"))
        bits = self._bits[cell]
        if a >= 0 and (bits >> a) & 1:
            return a, _new_record(ShieldRecord, (a, a, False, False, _NAN if up is None else
                                                 self.c_n - up[cell * k + a], "admissible"))
        if self._layer_steps:  # the proposal may still be admissible in the layer T (the reference path)
            return None
        if bits:
            cands = [i for i in range(k) if (bits >> i) & 1]
            if up is not None:  # best certified margin, ties → lowest index (argmin)
                ex = min(cands, key=lambda i: (up[cell * k + i], i))
            else:
                ex = t if t in cands else cands[0]
            return ex, _new_record(ShieldRecord, (a, ex, True, False, _NAN if up is None else
                                                  self.c_n - up[cell * k + ex], "alternative"))
        ex = t
        if self.plans and self._plan_len_np[cell] > 0 and ex == self._plan_np[cell, 0]:
            self._plan1.start1(self._plan_np[cell], self._plan_len_np[cell], self._plan_margin_np[cell])
        return ex, _new_record(ShieldRecord, (a, ex, ex != a, True, _NAN if up is None else
                                              self.c_n - up[cell * k + ex], "backup"))

    def _linear_action(self, xs) -> int:
        """Nearest action to the linear law K x (ties → lower index), as art.nearest_action(art.linear_law)."""
        if self._linear_fast:
            u = 0.0
            for kk, v in zip(self._K, xs, strict=True):
                u += kk * v
            best, bd = 0, abs(u - self._forces[0])
            for i in range(1, self.k):
                d = abs(u - self._forces[i])
                if d < bd:
                    best, bd = i, d
            return best
        return int(self.artifact.nearest_action(self.artifact.linear_law(np.asarray(xs, float)))[0])

    def _cell4(self, x0, x1, x2, x3) -> int:
        """Flat cell of a 4-d state in pure Python, −1 off the grid or NaN (same arithmetic as Grid.cell_index)."""
        (l0, l1, l2, l3), (s0, s1, s2, s3), (n0, n1, n2, n3), (t0, t1, t2, t3) = self._geom
        if self._T is None:
            r0 = (x0 - l0) / s0
            r1 = (x1 - l1) / s1
            r2 = (x2 - l2) / s2
            r3 = (x3 - l3) / s3
        else:
            (q0, q1, q2, q3), (q4, q5, q6, q7), (q8, q9, qa, qb), (qc, qd, qe, qf) = self._T
            r0 = (q0 * x0 + q1 * x1 + q2 * x2 + q3 * x3 - l0) / s0
            r1 = (q4 * x0 + q5 * x1 + q6 * x2 + q7 * x3 - l1) / s1
            r2 = (q8 * x0 + q9 * x1 + qa * x2 + qb * x3 - l2) / s2
            r3 = (qc * x0 + qd * x1 + qe * x2 + qf * x3 - l3) / s3
        if not (0.0 <= r0 <= 1.0 and 0.0 <= r1 <= 1.0 and 0.0 <= r2 <= 1.0 and 0.0 <= r3 <= 1.0):
            return -1
        j0 = int(r0 * n0)
        j1 = int(r1 * n1)
        j2 = int(r2 * n2)
        j3 = int(r3 * n3)
        return ((j0 if j0 < n0 else n0 - 1) * t0 + (j1 if j1 < n1 else n1 - 1) * t1
                + (j2 if j2 < n2 else n2 - 1) * t2 + (j3 if j3 < n3 else n3 - 1) * t3)

    def _row(self, x) -> np.ndarray:
        """One observation → (1, n) float array; malformed → a NaN row (flagged nan_observation)."""
        if np.iscomplexobj(x):
            return np.full((1, self.n), np.nan)
        try:
            arr = np.asarray(x, float).reshape(1, -1)
        except (TypeError, ValueError):
            return np.full((1, self.n), np.nan)
        return arr if arr.shape[1] == self.n else np.full((1, self.n), np.nan)

    def _filter_continuous(self, x, proposed):
        try:
            uh = np.asarray(proposed, float).reshape(-1)
            if uh.size != self.m:
                raise ValueError
        except (TypeError, ValueError):
            uh = np.full(self.m, np.nan)
        ex, rec = self._decide_continuous(self._row(x), uh[None, :])
        e = ex[0]
        return e, ShieldRecord(tuple(float(v) for v in uh), tuple(e.tolist()), bool(rec["intervened"][0]),
                               bool(rec["backup_used"][0]), float(rec["margin"][0]), REASONS[rec["reason_code"][0]])

    # ------------------------------------------------------------------ batch (the reference)
    def filter_batch(self, X, proposed, reset=None):
        """Vectorized filter for N states: ``(executed (N,) or (N, m), records)``.

        ``records`` is a dict of arrays: proposed, executed, intervened, backup_used,
        margin, reason (str array) and reason_code (int8 index into :data:`REASONS`).
        ``reset``: rows (indices or bool mask) that start a new episode at this call — their
        running plans are dropped first (vector envs: pass the previous step's done flags, or
        use :class:`~shieldkit.safety.wrapper.ShieldVectorWrapper`, which does).
        """
        try:
            X = np.asarray(X, float)
        except (TypeError, ValueError):
            X = np.empty((0,))
        if X.ndim == 1 and X.size == self.n:
            X = X[None, :]
        if X.ndim != 2 or X.shape[1] != self.n:  # malformed: every row is a NaN observation
            n_rows = len(np.atleast_1d(np.asarray(proposed, dtype=object))) if self.discrete else (
                np.asarray(proposed, dtype=object).size // self.m)
            X = np.full((n_rows, self.n), np.nan)
        N = X.shape[0]
        if not self.discrete:
            try:
                U = np.asarray(proposed, float).reshape(N, self.m)
            except (TypeError, ValueError):
                U = np.full((N, self.m), np.nan)
            return self._decide_continuous(X, U)
        plans = self._batch_plans(N)
        if plans is not None and reset is not None:
            plans.clear(reset)
        if self._shift is None:
            return self._decide_discrete(X, self._proposals(proposed, N), plans)
        ex, rec = self._decide_discrete(self._shift.apply(X, plans), self._proposals(proposed, N), plans, raw=X)
        rec["shift"] = plans.shift.copy()  # each row's s at this decision (safety/shield_shift.py)
        return ex, rec

    def _proposals(self, proposed, N: int) -> np.ndarray:
        """(N,) proposed actions → int64, −1 where malformed."""
        try:
            p = np.asarray(proposed, float).reshape(-1)
        except (TypeError, ValueError):
            return np.full(N, -1, np.int64)
        if p.size != N:
            return np.full(N, -1, np.int64)
        valid = np.isfinite(p) & (p == np.round(p)) & (p >= 0) & (p < self.k)
        return np.where(valid, np.nan_to_num(p), -1).astype(np.int64)

    def _records(self, prop, ex, intervened, backup, margin, code):
        code = np.asarray(code, np.int8)
        return {
            "proposed": prop,
            "executed": ex,
            "intervened": np.asarray(intervened, bool),
            "backup_used": np.asarray(backup, bool),
            "margin": np.asarray(margin, float),
            "reason": np.asarray(REASONS)[code],
            "reason_code": code,
        }

    def _prepare(self, X):
        """(finite rows, X with NaN/inf replaced and clipped, flat cell or −1, cell clipped to ≥ 0)."""
        fin = np.all(np.isfinite(X), axis=1)
        Xs = np.clip(np.nan_to_num(X, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)
        cell = self.artifact.cell_index(X)
        return fin, Xs, cell, np.maximum(cell, 0)

    def _inside(self, X, fin, cell, ok):
        """Finite, on the grid, ``ok`` (certified) and inside the safe set by the membership test."""
        inside = fin & (cell >= 0) & ok
        if inside.any():
            inside[inside] = self.membership.inside(X[inside], cell[inside])
        return inside

    def _decide_discrete(self, X, a, plans: PlanState | None, raw=None):
        """The discrete decision (docs/shield.md, steps 1–5, then the plan state machine); ``raw``:
        the measurements before the x shift (the recovery layer reads x̂₀ itself)."""
        first = None if plans is None else plans.take_first()  # every row decides now
        if self._cells is not None:  # safe_set.kind = "cells" (safety/cells_shield.py)
            return decide_cells(self, X, a, plans)
        art = self.artifact
        N = X.shape[0]
        fin, Xs, cell, c0 = self._prepare(X)
        tab = np.where(cell >= 0, self._table_np[c0], -1)
        inside = self._inside(Xs, fin, cell, tab >= 0)
        if first is not None and self._reset_meas is not None and first.any():
            # an episode's first decision: a measurement consistent with a true start in R
            inside |= first & fin & (tab >= 0) & np.all(np.abs(Xs) <= self._reset_meas, axis=1)
        mask = unpack_admissible(np.where(inside, self._bits_np[c0], 0), self.k)  # (N, k)
        rows = np.arange(N)
        keep = (a >= 0) & mask[rows, np.maximum(a, 0)]
        if self._upper_np is not None:  # the admissible action with the best certified margin
            score = np.where(mask, self._upper_np[c0], np.inf)
        else:  # prefer the table's action, then the lowest index
            score = np.where(mask, np.arange(self.k)[None, :] + 0.0, np.inf)
            t0 = np.maximum(tab, 0)
            score[rows, t0] = np.where(mask[rows, t0], -1.0, np.inf)
        alt = np.argmin(score, axis=1)
        has_alt = mask.any(axis=1)  # implies inside
        lin = art.nearest_action(art.linear_law(Xs))
        ex = np.where(keep, a, np.where(has_alt, alt, np.where(tab >= 0, tab, lin))).astype(np.int64)
        code = np.where(~fin, _NAN_OBS, np.where(~inside, _OUT, np.where(keep, _ADM, np.where(has_alt, _ALT, _BAK))))
        if self._upper_np is not None:
            margin = np.where((cell >= 0) & fin, self.c_n - self._upper_np[c0, ex], np.nan)
        else:
            margin = np.full(N, np.nan)
        if plans is not None:
            run = plans.override(ex, code, margin, _PLAN)  # a started plan runs to its end
            if self._layer is not None:
                decide_layer(self, X if raw is None else raw, fin & ~run, a, ex, code, margin, plans)
            # a backup decision inside the certificate starts the cell's plan (never from outside)
            start = (code == _BAK) & (self._plan_len_np[c0] > 0) & (ex == self._plan_np[c0, 0])
            if start.any():
                cs = c0[start]
                plans.start(start, self._plan_np[cs], self._plan_len_np[cs], self._plan_margin_np[cs])
        backup = IS_BACKUP[code]
        return ex, self._records(a, ex, ex != a, backup, margin, code)

    def _decide_continuous(self, X, U):
        return decide_continuous(self, X, U)
