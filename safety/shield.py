"""Runtime shield: filter proposed actions through the certificate in an artifact.

Built only from an :class:`~shieldkit.safety.artifact.Artifact` (see ``docs/shield.md``).

Discrete actions (per-cell tables, O(1) per step):
  keep the proposal if its bit is set in the measured state's cell; else the
  admissible action with the best certified margin; else the cell's backup action.
  The sensor-noise margin δ is already inside the tables: certification inflates
  every cell by δ, so the table entry of the *measured* state's cell holds for every
  true state within δ of it.  The shield consumes the manifest's δ in its safe-set
  test: a measured state x̂ is inside the certificate when its cell is certified and
  √V(x̂) ≤ √c_n + max_{|e|≤δ} ‖e‖_P (a true state in V(c_n) may be measured that far
  out).

Continuous force (scalar input, closed form):
  the nominal Euler step is affine in the force, x⁺_nom = a(x̂) + b(x̂) u, and the
  artifact's ``cell_radius[cell]`` bounds ‖x⁺_true − x⁺_nom‖_P over the cell (inflated
  by δ), the parameter box, the GP band and the action bounds.  So
  V(x⁺) ≤ (‖a + b u‖_P + r)², and the admissible set
  {u ∈ [low, high] : ‖a + b u‖_P ≤ √level − r} is an interval (a quadratic in u).
  The minimal-norm projection of the proposal onto it is a clip.  A general
  m-input path solves the same convex problem with cvxpy (Clarabel).  An empty
  interval or a failed solve executes the backup and flags ``qp_failed``; the raw
  proposal is never passed through.

Outside the certificate (NaN/inf or malformed observation, off-grid, uncertified
cell, or beyond the safe set): the backup's action (the linear law where the table
has none), flagged ``nan_observation`` or ``outside_certificate``.  ``filter`` never
raises on bad observations or proposals.
"""

from __future__ import annotations

import math
import os
from typing import Any, NamedTuple

import numpy as np

from shieldkit.safety.artifact import Artifact, _bits_name, read_artifact
from shieldkit.synthesis import plant
from shieldkit.synthesis.errors import ArtifactError, ConfigError

REASONS = (
    "admissible",  # proposal kept
    "alternative",  # another admissible action (discrete) / projection onto the interval (continuous)
    "backup",  # no other admissible action: the certified backup
    "outside_certificate",  # off-grid, uncertified cell or beyond the (δ-inflated) safe set
    "qp_failed",  # continuous: empty admissible interval or solver failure -> backup
    "nan_observation",  # NaN/inf or malformed observation -> backup
    "backup_plan",  # plan-table artifact: a committed backup plan continues (measurement not used)
)
REASON_CODE = {r: i for i, r in enumerate(REASONS)}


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


# --------------------------------------------------------------------------- projection


def admissible_interval(a, b, P, rho, low, high):
    """Interval {u ∈ [low, high] : ‖a + b u‖_P ≤ rho} for scalar u, or None if empty.

    ``(a + b u)ᵀP(a + b u) ≤ rho²`` is the quadratic α u² + 2β u + γ ≤ 0 with
    α = bᵀPb, β = aᵀPb, γ = aᵀPa − rho².
    """
    a = np.asarray(a, float).ravel()
    b = np.asarray(b, float).ravel()
    P = np.asarray(P, float)
    return _interval(float(a @ P @ a), float(a @ P @ b), float(b @ P @ b), float(rho), float(low), float(high))


def _interval(aPa, aPb, bPb, rho, low, high):
    if not (rho >= 0.0) or not math.isfinite(rho):
        return None
    gamma = aPa - rho * rho
    if bPb <= 1e-300:  # u has no effect: admissible everywhere or nowhere
        return (low, high) if gamma <= 0.0 else None
    disc = aPb * aPb - bPb * gamma
    if disc < 0.0:
        return None
    sq = math.sqrt(disc)
    q = -(aPb + math.copysign(sq, aPb))  # numerically stable roots q/α and γ/q
    if q == 0.0:
        r1 = r2 = 0.0
    else:
        r1, r2 = q / bPb, gamma / q
    lo, hi = max(min(r1, r2), low), min(max(r1, r2), high)
    if lo > hi:
        return None
    return lo, hi


def project_interval(u_hat, a, b, P, rho, low, high):
    """Closed-form minimal-norm projection of a scalar proposal: clip onto the interval.

    Returns the projected u (float) or None if the admissible interval is empty.
    """
    iv = admissible_interval(a, b, P, rho, low, high)
    if iv is None:
        return None
    return float(min(max(float(u_hat), iv[0]), iv[1]))


def project_qp(u_hat, a, B, P, rho, low, high, solver: str = "CLARABEL"):
    """General m-input projection: min ‖u − û‖² s.t. ‖a + B u‖_P ≤ rho, low ≤ u ≤ high.

    Solved with cvxpy (Clarabel by default).  Returns u (m,) or None when the problem
    is infeasible or the solver fails (the caller then uses the backup).
    """
    import cvxpy as cp  # heavy import: only on this path

    u_hat = np.atleast_1d(np.asarray(u_hat, float))
    a = np.asarray(a, float).ravel()
    B = np.asarray(B, float).reshape(a.size, -1)
    m = B.shape[1]
    if not np.all(np.isfinite(u_hat)) or not (rho >= 0) or not np.isfinite(rho):
        return None
    L = np.linalg.cholesky((np.asarray(P, float) + np.asarray(P, float).T) / 2).T  # P = LᵀL
    u = cp.Variable(m)
    cons = [cp.norm(L @ a + (L @ B) @ u, 2) <= rho, u >= np.broadcast_to(low, (m,)),
            u <= np.broadcast_to(high, (m,))]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_hat)), cons)
    try:
        prob.solve(solver=solver)
    except Exception:
        return None
    if prob.status not in ("optimal",) or u.value is None:
        return None
    out = np.clip(np.asarray(u.value, float), low, high)
    # The solver's tolerance may leave u slightly outside the ball: shrink toward
    # feasibility by re-checking; refuse if it is violated by more than 1e-7 relative.
    val = float(np.sqrt(max(0.0, (a + B @ out) @ P @ (a + B @ out))))
    if val > rho * (1 + 1e-7) + 1e-9:
        return None
    return out


# --------------------------------------------------------------------------- cart-pole model


def _cartpole_affine_one(xs, prm):
    """Nominal Euler step of CartPole at state ``xs`` as ``a + b u`` (pure Python floats).

    The accelerations are affine in the force, so two evaluations of the plant's own
    formula (at u = 0 and u = 1) give ``a`` and ``b`` exactly up to rounding.
    """
    g, mc, mp, ln, tau = prm
    x, xd, th, thd = xs
    xa0, tha0 = plant.accelerations(th, thd, 0.0, g, mc, mp, ln, lib=math)
    xa1, tha1 = plant.accelerations(th, thd, 1.0, g, mc, mp, ln, lib=math)
    a = (x + tau * xd, xd + tau * xa0, th + tau * thd, thd + tau * tha0)
    b = (0.0, tau * (xa1 - xa0), 0.0, tau * (tha1 - tha0))
    return a, b


def cartpole_affine(X, params: dict) -> tuple[np.ndarray, np.ndarray]:
    """Batch ``(a, b)`` with ``plant.step(X, u) = a + b u`` at nominal ``params``: (N,4), (N,4)."""
    X = np.atleast_2d(np.asarray(X, float))
    prm = plant.CartPoleParams(**{k: params[k] for k in ("gravity", "masscart", "masspole", "length", "tau")})
    a = plant.step(X, np.zeros(len(X)), prm)
    b = plant.step(X, np.ones(len(X)), prm) - a
    return a, b


# --------------------------------------------------------------------------- the filter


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
        g = art.grid
        self._lo = [float(v) for v in g.lo]
        self._span = [float(h - lo) for lo, h in zip(g.lo, g.hi, strict=True)]
        self._shape = [int(s) for s in g.shape]
        strides = []
        acc = 1
        for s in reversed(self._shape):
            strides.append(acc)
            acc *= s
        self._strides = list(reversed(strides))
        self._P = tuple(tuple(float(v) for v in row) for row in art.P)
        T = art.transform  # cells in y = T x when the certificate used a transformed grid
        self._T = None if T is None else tuple(tuple(float(v) for v in row) for row in T)
        self.c_n = art.c_n
        self.c_0 = art.c_0
        # δ consumed here: the measured state may be up to ‖δ‖_P beyond the level set.
        self.noise_radius = art.noise_radius
        self.v_outside = (math.sqrt(art.c_n) + self.noise_radius) ** 2
        # measured V below which the true state is surely in V(c_0) (continuous decrease mode)
        self.v_inner = max(0.0, math.sqrt(art.c_0) - self.noise_radius) ** 2
        if self.discrete:
            self.k = art.n_actions
            name = _bits_name(mode)
            if name not in art.arrays:
                raise ArtifactError(f"manifest.arrays: shield mode '{mode}' needs array '{name}'")
            self._bits_np = art.arrays[name].astype(np.uint8)
            self._table_np = art.cell_backup.astype(np.int64)
            # bytes objects: indexing gives a Python int with no numpy overhead
            self._bits = self._bits_np.tobytes()
            self._table1 = (self._table_np + 1).astype(np.uint8).tobytes()  # 0 = uncertified
            # Hot-path code per cell: bits 0-6 = table action + 1 (0 = uncertified); bit 7 set
            # when every point of the cell has V ≤ v_outside (then V need not be computed).
            # Bound: V ≤ (‖z‖_P + max_{e ∈ ±h} ‖e‖_P)² over the cell (triangle inequality;
            # the max of the convex ‖e‖_P over the box ±h is at a vertex).
            z = g.centers(np.arange(g.n_cells))
            h = g.half_widths
            Py = art.P if T is None else np.linalg.inv(T).T @ art.P @ np.linalg.inv(T)  # V in grid coords
            signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * self.n, indexing="ij")).reshape(self.n, -1).T
            rh = float(np.sqrt(np.max(np.einsum("ni,ij,nj->n", signs * h, Py, signs * h))))
            vmax = (np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", z, Py, z), 0.0)) + rh) ** 2
            safe = (vmax <= self.v_outside * (1 - 1e-9)) & (self._table_np >= 0)
            self._code = ((self._table_np + 1) | np.where(safe, 0x80, 0)).astype(np.uint8).tobytes()
            del z
            up = art.arrays.get("cell_upper_next_v")
            self._upper_np = None if up is None else np.asarray(up, float)
            # flat memoryview: indexing gives a Python float directly
            self._upper = None if up is None else memoryview(np.ascontiguousarray(self._upper_np).ravel())
            self._fast4 = self.n == 4
            self._geom = (tuple(self._lo), tuple(self._span), tuple(self._shape), tuple(self._strides))
            self._K = tuple(float(v) for v in art.K[0])
            self._forces = tuple(float(f) for f in art.forces)
            self._linear_fast = art.manifest.backup.kind != "it2-lmi"
            # plan-table: a started plan runs to its end (open loop); the queue is the state
            self.plans = art.cell_plan is not None
            self._queue: list[int] = []  # remaining actions of the running plan, last = next
            if self.plans:
                L = art.cell_plan_length.astype(np.int64)
                self._plan_rest = [tuple(int(v) for v in reversed(row[1:n])) if n > 1 else ()
                                   for row, n in zip(art.cell_plan.astype(np.int64), L, strict=True)]
                self._plan_np = art.cell_plan.astype(np.int64)
                self._plan_len_np = L
                pm = art.arrays.get("cell_plan_margin")
                self._plan_margin_np = np.full(L.size, np.nan) if pm is None else np.asarray(pm, float)
            self._plan_margin = _NAN  # c_n − bound of V at the end of the running plan
            self._bq = None  # batched plan state (filter_batch), allocated on first use
        else:
            self.m = art.action_dim
            self._low = art.low
            self._high = art.high
            rad = np.asarray(art.arrays["cell_radius"], float)
            self._radius_np = rad
            prm = art.manifest.plant.parameters
            missing = [k for k in ("gravity", "masscart", "masspole", "length", "tau") if k not in prm]
            if missing:
                raise ArtifactError(f"manifest.plant.parameters: missing {missing} for the continuous shield")
            self._params = dict(prm)
            self._prm = tuple(float(prm[k]) for k in ("gravity", "masscart", "masspole", "length", "tau"))
            if mode == "decrease" and art.manifest.decrease_margin is None:
                raise ArtifactError("manifest.decrease_margin: required for the continuous decrease mode")
            self._dmargin = float(art.manifest.decrease_margin or 0.0)
            self.solver = ("closed-form" if self.m == 1 else "qp") if solver == "auto" else solver
            if self.solver == "closed-form" and self.m != 1:
                raise ConfigError("shield.solver: the closed form needs a scalar input")
            if self.n != 4 or self.m != 1:
                raise ArtifactError(
                    "manifest.action_space: the continuous cart-pole shield needs a 4-d state and one "
                    f"force input, got {self.n}-d state and {self.m} inputs (project_qp handles m inputs "
                    "given a, B)"
                )

    @classmethod
    def from_artifact(cls, path_or_artifact: str | os.PathLike | Artifact, mode: str = "invariance",
                      solver: str = "auto") -> ShieldFilter:
        """Build from an artifact directory (validated by :func:`read_artifact`) or object."""
        art = path_or_artifact if isinstance(path_or_artifact, Artifact) else read_artifact(path_or_artifact)
        return cls(art, mode=mode, solver=solver)

    # ------------------------------------------------------------------ helpers
    def _state(self, x):
        """Observation → list of n finite floats, or None."""
        try:
            xs = [float(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
        except (TypeError, ValueError, OverflowError):
            return None
        if len(xs) != self.n:
            return None
        for v in xs:
            if not math.isfinite(v):
                return None
        return xs

    def _cell_V(self, xs):
        """(cell or −1, V) of a finite state, in pure Python (same arithmetic as Grid)."""
        flat = 0
        inside = True
        ys = xs if self._T is None else [sum(t * v for t, v in zip(row, xs, strict=True)) for row in self._T]
        for i in range(self.n):
            rel = (ys[i] - self._lo[i]) / self._span[i]
            if not 0.0 <= rel <= 1.0:
                inside = False
                break
            j = math.floor(rel * self._shape[i])
            if j >= self._shape[i]:
                j = self._shape[i] - 1
            flat += j * self._strides[i]
        v = 0.0
        P = self._P
        for i in range(self.n):
            row = P[i]
            s = 0.0
            for j in range(self.n):
                s += row[j] * xs[j]
            v += xs[i] * s
        return (flat if inside else -1), v

    def _safe_state_array(self, x) -> np.ndarray:
        try:
            arr = np.asarray(x, float).reshape(-1)
        except (TypeError, ValueError):
            arr = np.zeros(self.n)
        if arr.size != self.n:
            arr = np.zeros(self.n)
        return np.clip(np.nan_to_num(arr, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)

    # ------------------------------------------------------------------ single state
    def reset(self) -> None:
        """Forget a running backup plan (call at every episode start; the wrapper does)."""
        if self.discrete:
            self._queue = []
            self._bq = None
            self._plan_margin = _NAN

    @property
    def plan_running(self) -> bool:
        return bool(self.discrete and self._queue)

    def filter(self, x, proposed):
        """Filter one proposed action at measured state ``x`` → ``(executed, ShieldRecord)``.

        With a plan-table artifact the shield has state: once the backup starts a plan, the
        next calls execute the rest of it whatever the measurement (``reason="backup_plan"``).
        """
        if self.discrete:
            if self._queue:
                ex = self._queue.pop()
                a = _as_int_action(proposed, self.k)
                return ex, ShieldRecord(a, ex, ex != a, True, self._plan_margin, "backup_plan")
            ex, rec = self._filter_discrete(x, proposed)
            if self.plans and rec.backup_used and rec.reason != "nan_observation":
                cell = self._cell_of_record(x)
                if cell >= 0 and self._plan_len_np[cell] > 0 and ex == self._plan_np[cell, 0]:
                    self._queue = list(self._plan_rest[cell])
                    self._plan_margin = float(self._plan_margin_np[cell])
            return ex, rec
        return self._filter_continuous(x, proposed)

    def _cell_of_record(self, x) -> int:
        xs = self._state(x)
        return -1 if xs is None else self._cell_V(xs)[0]

    def _linear_action(self, xs) -> int:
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

    def _filter_discrete(self, x, proposed):
        if self._fast4 and type(x) is np.ndarray and x.shape == (4,) and x.dtype.kind in "fiub":
            return self._filter_discrete4(x, proposed)
        return self._filter_discrete_general(x, proposed)

    def _filter_discrete4(self, x, proposed):
        """Unrolled 4-d path (the cart-pole hot path); same arithmetic as Grid.cell_index."""
        x0, x1, x2, x3 = x.tolist()
        a = proposed if type(proposed) is int and 0 <= proposed < self.k else _as_int_action(proposed, self.k)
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
            return self._filter_discrete_general(x, proposed)  # off-grid or NaN: rare path
        j0 = int(r0 * n0)
        j1 = int(r1 * n1)
        j2 = int(r2 * n2)
        j3 = int(r3 * n3)
        cell = ((j0 if j0 < n0 else n0 - 1) * t0 + (j1 if j1 < n1 else n1 - 1) * t1
                + (j2 if j2 < n2 else n2 - 1) * t2 + (j3 if j3 < n3 else n3 - 1) * t3)
        code = self._code[cell]
        if code & 0x80:  # certified cell wholly inside the (δ-inflated) safe set: V not needed
            t1 = code & 0x7F
            bits = self._bits[cell]
            if a >= 0 and (bits >> a) & 1:
                up = self._upper
                return a, _new_record(
                    ShieldRecord, (a, a, False, False, _NAN if up is None else self.c_n - up[cell * self.k + a],
                                   "admissible"))
            return self._decide(cell, a, a, t1, False, None)
        (p00, p01, p02, p03), (p10, p11, p12, p13), (p20, p21, p22, p23), (p30, p31, p32, p33) = self._P
        v = (x0 * (p00 * x0 + p01 * x1 + p02 * x2 + p03 * x3)
             + x1 * (p10 * x0 + p11 * x1 + p12 * x2 + p13 * x3)
             + x2 * (p20 * x0 + p21 * x1 + p22 * x2 + p23 * x3)
             + x3 * (p30 * x0 + p31 * x1 + p32 * x2 + p33 * x3))
        return self._decide(cell, a, a, code & 0x7F, v > self.v_outside, (x0, x1, x2, x3))

    def _filter_discrete_general(self, x, proposed):
        a = _as_int_action(proposed, self.k)
        prop_rec = a
        xs = self._state(x)
        if xs is None:
            xb = self._safe_state_array(x).tolist()
            ex = self._linear_action(xb)
            return ex, ShieldRecord(prop_rec, ex, ex != a, True, _NAN, "nan_observation")
        cell, v = self._cell_V(xs)
        t1 = self._table1[cell] if cell >= 0 else 0
        return self._decide(cell, a, prop_rec, t1, v > self.v_outside, xs)

    def _decide(self, cell, a, prop, t1, outside, xs):
        """Steps 2-5 of the discrete rule (docs/shield.md) once the cell and V are known.

        ``t1`` is the cell's table action + 1 (0 = none); ``xs`` the state for the linear
        fallback when the cell has no certified action.
        """
        if t1 == 0 or outside:
            ex = t1 - 1 if t1 else self._linear_action(xs)
            return ex, ShieldRecord(prop, ex, ex != a, True, self._margin(cell, ex), "outside_certificate")
        bits = self._bits[cell]
        if a >= 0 and (bits >> a) & 1:
            return a, ShieldRecord(prop, a, False, False, self._margin(cell, a), "admissible")
        if bits:
            ex = self._best_alternative(cell, bits, t1 - 1)
            return ex, ShieldRecord(prop, ex, True, False, self._margin(cell, ex), "alternative")
        ex = t1 - 1
        return ex, ShieldRecord(prop, ex, ex != a, True, self._margin(cell, ex), "backup")

    def _margin(self, cell, a) -> float:
        if self._upper is None or cell < 0:
            return _NAN
        return self.c_n - self._upper[cell * self.k + a]

    def _best_alternative(self, cell, bits, table_action) -> int:
        cands = [i for i in range(self.k) if (bits >> i) & 1]
        if len(cands) == 1:
            return cands[0]
        if self._upper_np is not None:
            row = self._upper_np[cell]
            return min(cands, key=lambda i: (row[i], i))
        if table_action in cands:
            return table_action
        return cands[0]

    def _level(self, v: float) -> float:
        if self.mode == "invariance" or v <= self.v_inner:
            return self.c_n
        s = max(0.0, math.sqrt(v) - self.noise_radius)
        return min(self.c_n, s * s - self._dmargin)

    def _backup_u(self, x) -> np.ndarray:
        return self.artifact.backup_action(self._safe_state_array(x)[None, :]).action[0]

    def _filter_continuous(self, x, proposed):
        try:
            uh = np.asarray(proposed, float).reshape(-1)
            if uh.size != self.m:
                raise ValueError
        except (TypeError, ValueError):
            uh = np.full(self.m, np.nan)
        prop_rec = tuple(float(v) for v in uh)
        xs = self._state(x)
        if xs is None:
            ex = self._backup_u(x)
            return ex, ShieldRecord(prop_rec, tuple(ex.tolist()), True, True, _NAN, "nan_observation")
        cell, v = self._cell_V(xs)
        r = float(self._radius_np[cell]) if cell >= 0 else _NAN
        if cell < 0 or not math.isfinite(r) or v > self.v_outside:
            ex = self._backup_u(xs)
            return ex, ShieldRecord(prop_rec, tuple(ex.tolist()), True, True, _NAN, "outside_certificate")
        level = self._level(v)
        rho = math.sqrt(level) - r if level >= 0 else -1.0
        a, b = _cartpole_affine_one(xs, self._prm)
        P = self._P
        finite_prop = bool(np.all(np.isfinite(uh)))
        if self.solver == "closed-form":
            aPa = aPb = bPb = 0.0
            for i in range(4):
                pa = pb = 0.0
                row = P[i]
                for j in range(4):
                    pa += row[j] * a[j]
                    pb += row[j] * b[j]
                aPa += a[i] * pa
                aPb += a[i] * pb
                bPb += b[i] * pb
            iv = _interval(aPa, aPb, bPb, rho, float(self._low[0]), float(self._high[0]))
            if iv is None:
                ex = self._backup_u(xs)
                return ex, ShieldRecord(prop_rec, tuple(ex.tolist()), True, True, _NAN, "qp_failed")
            if finite_prop:
                u = min(max(float(uh[0]), iv[0]), iv[1])
                reason = "admissible" if u == float(uh[0]) else "alternative"
                backup = False
            else:
                u = min(max(float(self._backup_u(xs)[0]), iv[0]), iv[1])
                reason, backup = "backup", True
            q = math.sqrt(max(0.0, aPa + 2 * aPb * u + bPb * u * u))
            ex = np.array([u])
        else:
            an, bn = np.asarray(a), np.asarray(b)[:, None]
            target = uh if finite_prop else self._backup_u(xs)
            sol = project_qp(target, an, bn, self.artifact.P, rho, self._low, self._high)
            if sol is None:
                ex = self._backup_u(xs)
                return ex, ShieldRecord(prop_rec, tuple(ex.tolist()), True, True, _NAN, "qp_failed")
            ex = sol
            if finite_prop:
                same = bool(np.allclose(sol, uh, rtol=0, atol=1e-7))
                if same:
                    ex = uh.copy()
                reason = "admissible" if same else "alternative"
                backup = False
            else:
                reason, backup = "backup", True
            nx = an + (bn @ ex[:, None]).ravel()
            q = math.sqrt(max(0.0, float(nx @ self.artifact.P @ nx)))
        margin = level - (q + r) ** 2
        return ex, ShieldRecord(prop_rec, tuple(ex.tolist()), reason != "admissible", backup, margin, reason)

    # ------------------------------------------------------------------ batch
    def filter_batch(self, X, proposed):
        """Vectorized filter for N states: ``(executed (N,) or (N, m), records)``.

        ``records`` is a dict of arrays: proposed, executed, intervened, backup_used,
        margin, reason (str array) and reason_code (int8 index into :data:`REASONS`).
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
        if self.discrete:
            return self._batch_discrete(X, proposed)
        return self._batch_continuous(X, proposed)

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

    def reset_batch(self, rows=None) -> None:
        """Forget running plans of the batched filter (``rows``: indices or bool mask; None = all)."""
        if self._bq is None:
            return
        if rows is None:
            self._bq[1][:] = self._bq[2]
        else:
            self._bq[1][rows] = self._bq[2][rows]

    def _batch_discrete(self, X, proposed):
        ex, rec = self._batch_discrete_decide(X, proposed)
        if not self.plans:
            return ex, rec
        N = X.shape[0]
        H = self._plan_np.shape[1]
        if self._bq is None or self._bq[0].shape[0] != N:
            self._bq = (np.full((N, H), -1, np.int64), np.zeros(N, np.int64), np.zeros(N, np.int64),
                        np.full(N, np.nan))
        queue, pos, length, pmargin = self._bq
        running = pos < length
        if running.any():
            a = rec["proposed"]
            ex = ex.copy()
            ex[running] = queue[running, pos[running]]
            pos[running] += 1
            code = rec["reason_code"].copy()
            code[running] = REASON_CODE["backup_plan"]
            rec = self._records(a, ex, ex != a, rec["backup_used"] | running,
                                np.where(running, pmargin, rec["margin"]), code)
        cell = self.artifact.cell_index(X)
        c0 = np.maximum(cell, 0)
        start = (~running & rec["backup_used"] & (rec["reason_code"] != REASON_CODE["nan_observation"])
                 & (cell >= 0) & (self._plan_len_np[c0] > 0) & (ex == self._plan_np[c0, 0]))
        queue[start] = self._plan_np[c0[start]]
        length[start] = self._plan_len_np[c0[start]]
        pos[start] = 1
        pmargin[start] = self._plan_margin_np[c0[start]]
        return ex, rec

    def _batch_discrete_decide(self, X, proposed):
        art = self.artifact
        N = X.shape[0]
        p = np.asarray(proposed).reshape(N, -1)[:, 0] if np.asarray(proposed).size == N else np.full(N, -1)
        pf = np.asarray(p, float)
        valid = np.isfinite(pf) & (pf == np.round(pf)) & (pf >= 0) & (pf < self.k)
        a = np.where(valid, np.nan_to_num(pf), -1).astype(np.int64)
        fin = np.all(np.isfinite(X), axis=1)
        Xs = np.clip(np.nan_to_num(X, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)
        cell = art.cell_index(X)
        c0 = np.maximum(cell, 0)
        tab = np.where(cell >= 0, self._table_np[c0], -1)
        v = np.einsum("ni,ij,nj->n", Xs, art.P, Xs)
        inside = fin & (tab >= 0) & (v <= self.v_outside)
        bits = np.where(inside, self._bits_np[c0], 0).astype(np.int64)
        mask = ((bits[:, None] >> np.arange(self.k)[None, :]) & 1).astype(bool)  # (N, k)
        keep = valid & mask[np.arange(N), np.maximum(a, 0)] & (a >= 0)
        if self._upper_np is not None:
            score = np.where(mask, self._upper_np[c0], np.inf)
        else:  # prefer the table's action, then the lowest index
            score = np.where(mask, np.arange(self.k)[None, :] + 0.0, np.inf)
            score[np.arange(N), np.maximum(tab, 0)] = np.where(
                mask[np.arange(N), np.maximum(tab, 0)], -1.0, np.inf
            )
        alt = np.argmin(score, axis=1)
        has_alt = mask.any(axis=1)
        lin = art.nearest_action(art.linear_law(Xs))
        bk = np.where(tab >= 0, tab, lin)
        ex = np.where(keep, a, np.where(inside & has_alt, alt, bk)).astype(np.int64)
        code = np.where(
            ~fin, REASON_CODE["nan_observation"],
            np.where(~inside, REASON_CODE["outside_certificate"],
                     np.where(keep, REASON_CODE["admissible"],
                              np.where(has_alt, REASON_CODE["alternative"], REASON_CODE["backup"]))))
        backup = (code == REASON_CODE["nan_observation"]) | (code == REASON_CODE["outside_certificate"]) | (
            code == REASON_CODE["backup"])
        if self._upper_np is not None:
            margin = np.where((cell >= 0) & fin, self.c_n - self._upper_np[c0, ex], np.nan)
            margin = np.where(code == REASON_CODE["nan_observation"], np.nan, margin)
        else:
            margin = np.full(N, np.nan)
        return ex, self._records(a, ex, ex != a, backup, margin, code)

    def _batch_continuous(self, X, proposed):
        art = self.artifact
        N = X.shape[0]
        try:
            U = np.asarray(proposed, float).reshape(N, self.m)
        except (TypeError, ValueError):
            U = np.full((N, self.m), np.nan)
        if self.solver == "qp" or self.m != 1:
            outs = [self._filter_continuous(X[i], U[i]) for i in range(N)]
            ex = np.stack([o[0] for o in outs])
            recs = [o[1] for o in outs]
            return ex, self._records(U, ex, [r.intervened for r in recs], [r.backup_used for r in recs],
                                     [r.margin for r in recs], [REASON_CODE[r.reason] for r in recs])
        fin = np.all(np.isfinite(X), axis=1)
        Xs = np.clip(np.nan_to_num(X, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)
        cell = art.cell_index(X)
        c0 = np.maximum(cell, 0)
        r = np.where(cell >= 0, self._radius_np[c0], np.nan)
        P = art.P
        v = np.einsum("ni,ij,nj->n", Xs, P, Xs)
        inside = fin & (cell >= 0) & np.isfinite(r) & (v <= self.v_outside)
        if self.mode == "invariance":
            level = np.full(N, self.c_n)
        else:
            s = np.maximum(0.0, np.sqrt(v) - self.noise_radius)
            level = np.where(v <= self.v_inner, self.c_n, np.minimum(self.c_n, s * s - self._dmargin))
        with np.errstate(invalid="ignore"):
            rho = np.where(level >= 0, np.sqrt(np.maximum(level, 0)) - r, -1.0)
        a, b = cartpole_affine(Xs, self._params)
        aPa = np.einsum("ni,ij,nj->n", a, P, a)
        aPb = np.einsum("ni,ij,nj->n", a, P, b)
        bPb = np.einsum("ni,ij,nj->n", b, P, b)
        low, high = float(self._low[0]), float(self._high[0])
        with np.errstate(invalid="ignore", divide="ignore"):
            gamma = aPa - rho * rho
            disc = aPb * aPb - bPb * gamma
            sq = np.sqrt(np.maximum(disc, 0.0))
            q = -(aPb + np.copysign(sq, aPb))
            r1 = np.where(q != 0, q / bPb, 0.0)
            r2 = np.where(q != 0, gamma / q, 0.0)
            lo = np.maximum(np.minimum(r1, r2), low)
            hi = np.minimum(np.maximum(r1, r2), high)
        ok = inside & (rho >= 0) & (disc >= 0) & (lo <= hi) & (bPb > 1e-300)
        ub = art.backup_action(Xs).action[:, 0]
        uh = U[:, 0]
        finp = np.isfinite(uh)
        target = np.where(finp, uh, ub)
        u = np.where(ok, np.clip(target, lo, hi), ub)
        code = np.where(
            ~fin, REASON_CODE["nan_observation"],
            np.where(~inside, REASON_CODE["outside_certificate"],
                     np.where(~ok, REASON_CODE["qp_failed"],
                              np.where(~finp, REASON_CODE["backup"],
                                       np.where(u == uh, REASON_CODE["admissible"], REASON_CODE["alternative"])))))
        backup = code != REASON_CODE["admissible"]
        backup &= code != REASON_CODE["alternative"]
        qv = np.sqrt(np.maximum(0.0, aPa + 2 * aPb * u + bPb * u * u))
        margin = np.where(ok, level - (qv + r) ** 2, np.nan)
        ex = u[:, None]
        return ex, self._records(U, ex, code != REASON_CODE["admissible"], backup, margin, code)
