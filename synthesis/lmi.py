"""Sub-FOU LMI synthesis of an IT2 fuzzy state-feedback controller (cvxpy + Clarabel/SCS).

Closed loop (DESIGN §5): ``dx/dt = sum_ij h_ij (A_i + B_i G_j) x`` with
``h_ij = w~_i m~_j >= 0``, ``sum_ij h_ij = 1``.  With ``P = X^-1``, ``G_j = N_j X^-1`` and

    Q_ij = A_i X + X A_i^T + B_i N_j + N_j^T B_i^T + 2 alpha X ,

``V = x^T P x`` has ``dV/dt + 2 alpha V = x^T (sum_ij h_ij (A_cl_ij^T P + P A_cl_ij) + 2 alpha P) x``
with ``A_cl_ij = A_i + B_i G_j``; the congruence ``X (.) X`` of that matrix is
``sum_ij h_ij Q_ij`` (because ``B_i G_j X = B_i N_j``).  So ``sum_ij h_ij Q_ij < 0`` for every
admissible h implies ``dV/dt < -2 alpha V`` away from 0.

Exact conditions solved here (``eps`` = the internal ``solver_margin``, by default
``2 margin``; the re-check then verifies them with ``margin``; all matrices n x n):

* ``X >= eps I``;
* for every sub-region l and every i, j:    ``Q_ij + W_ijl + M_l >= eps I``,  ``W_ijl >= eps I``
  (``W >= 0`` suffices for the proof; asking ``eps I`` keeps the solver's tolerance from
  leaving a slightly negative W);
* for every sub-region l:  ``S_l = sum_ij [ du_ijl (Q_ij + W_ijl + M_l) - dl_ijl W_ijl ] - M_l <= -eps I``;

where ``dl_ijl <= h_ij <= du_ijl`` in region l (:func:`sub_fou_bounds`).  ``S_l`` is DESIGN's
``sum_ij [du Q + (du - dl) W + du M] - M`` regrouped.  Sufficiency, for h admissible in l:

    sum h Q = sum h (Q + W + M) - sum h W - M          (sum h = 1)
            <= sum du (Q + W + M) - sum dl W - M = S_l  (h <= du and Q+W+M > 0; h >= dl and W >= 0)
            <  0.

The chain is also monotone in the bounds (a tighter [dl, du] makes ``S_l`` smaller), so
refining the partition can only enlarge the feasible set.

Additions:

* input bound on ``E = {x^T X^-1 x <= 1}``: ``[[X, N_j^T], [N_j, u_max^2 I]] >= 0`` gives
  ``||G_j x|| <= u_max`` on E for every j, hence for the blended law;
* state bounds ``c_k^T X c_k <= b_k^2`` (``max_{x in E} c_k^T x = sqrt(c_k^T X c_k)``); the
  premise region is always added (E inside the region where the grades are valid);
* ``X <= ball_radius^2 I`` keeps the log det bounded when the state bounds do not;
* objective ``maximize log det X`` (``objective="logdet"``) or pure feasibility.

The solver status never certifies: :func:`shieldkit.synthesis.recheck.recheck_lmi` does.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from .errors import ConfigError, InfeasibleError
from .recheck import RecheckReport, make_cartpole_simulator, recheck_lmi
from .ts_model import IT2TSModel, PiecewiseLinearMF, SubFOUBounds, sub_fou_bounds

SOLVERS = ("CLARABEL", "SCS")
_OK = ("optimal", "optimal_inaccurate")


@dataclass(frozen=True, eq=False)
class LMIResult:
    """A solved sub-FOU LMI problem.

    ``certified`` is set only by the numpy re-check (``recheck``), never by the solver status.
    """

    X: np.ndarray
    P: np.ndarray
    N: np.ndarray  # (c, m, n)
    G: np.ndarray  # (c, m, n), u = sum_j m_j(z) G_j x
    M: np.ndarray  # (tau + 1, n, n)
    W: np.ndarray  # (tau + 1, p, c, n, n)
    status: str
    solver: str
    solve_time: float  # seconds: cvxpy build + solve (wall), summed over attempts
    tau: int
    decay: float
    margin: float
    bounds: SubFOUBounds
    objective_value: float
    shrink: float = 1.0  # post-solve scaling applied (1 = none)
    solver_margin: float = 0.0  # eps used inside the solver for the returned solution
    attempts: int = 1  # solves done (re-solves with a larger internal margin)
    certified: bool = False
    recheck: RecheckReport | None = None
    recheck_time: float = 0.0

    def blended_gain(self, controller: PiecewiseLinearMF, z: float) -> np.ndarray:
        """``sum_j m_j(z) G_j`` (m, n) at premise value z (e.g. K at z = 0)."""
        mj = controller.grades(np.array([z]))[0]
        return np.einsum("j,jmn->mn", mj, self.G)


def _is_flat_vector(v, n: int) -> bool:
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return False
    return arr.shape == (n,)


def _state_bound_rows(model: IT2TSModel, state_bounds) -> list[tuple[np.ndarray, float, str]]:
    """Normalize state bounds to [(c_k, b_k, label)], adding the premise region."""
    n = model.n
    rows: list[tuple[np.ndarray, float, str]] = []
    if state_bounds is not None:
        if isinstance(state_bounds, dict):
            items = list(state_bounds.items())
            for k, b in items:
                if not (isinstance(k, (int, np.integer)) and 0 <= k < n):
                    raise ConfigError(f"state_bounds: key {k!r} is not a state index in [0, {n})")
                c = np.zeros(n)
                c[int(k)] = 1.0
                rows.append((c, float(b), f"state_bound[x{k}]"))
        elif _is_flat_vector(state_bounds, n):
            for k, b in enumerate(np.asarray(state_bounds, float)):
                if np.isfinite(b):
                    c = np.zeros(n)
                    c[k] = 1.0
                    rows.append((c, float(b), f"state_bound[x{k}]"))
        else:
            for r, item in enumerate(state_bounds):
                try:
                    c, b = item
                    c = np.asarray(c, float).reshape(-1)
                except (TypeError, ValueError) as exc:
                    raise ConfigError(f"state_bounds[{r}]: expected (c (n,), b)") from exc
                if c.shape != (n,):
                    raise ConfigError(f"state_bounds[{r}].c: expected shape ({n},), got {c.shape}")
                rows.append((c, float(b), f"state_bound[{r}]"))
    for _c, b, lab in rows:
        if not np.isfinite(b) or b <= 0:
            raise ConfigError(f"{lab}: bound must be finite and > 0, got {b}")
    for q, idx in enumerate(model.premise_index):
        lo, hi = model.premise_bounds[q]
        if not (lo < 0 < hi):
            raise ConfigError(
                f"IT2TSModel.premise_bounds[{q}]: the premise region [{lo}, {hi}] must contain 0 "
                "(the equilibrium) to put E inside it"
            )
        c = np.zeros(n)
        c[idx] = 1.0
        rows.append((c, float(min(-lo, hi)), f"premise_region[x{idx}]"))
    return rows


class _Problem:
    """Builds the cvxpy problem for a subset of regions and constraint groups."""

    def __init__(self, model, controller, bounds, decay, margin, u_max, rows, ball_radius,
                 regions, with_input=True, with_state=True, objective="logdet", backoff=0.0):
        import cvxpy as cp

        n, m, p, c = model.n, model.m, model.p, controller.c
        A, B = model.A, model.B
        eps = float(margin)
        I = np.eye(n)
        self.X = X = cp.Variable((n, n), symmetric=True, name="X")
        self.N = [cp.Variable((m, n), name=f"N{j}") for j in range(c)]
        cons = [X >> eps * I, X << ball_radius**2 * I]
        self.labels = ["X > 0", "X <= ball_radius^2 I"]
        Q = [[None] * c for _ in range(p)]
        for i in range(p):
            for j in range(c):
                e = A[i] @ X + B[i] @ self.N[j]
                Q[i][j] = e + e.T + 2.0 * decay * X
        self.M = {}
        self.W = {}
        for l in regions:
            Ml = cp.Variable((n, n), symmetric=True, name=f"M{l}")
            self.M[l] = Ml
            S = -Ml
            for i in range(p):
                for j in range(c):
                    Wijl = cp.Variable((n, n), symmetric=True, name=f"W{i}{j}{l}")
                    self.W[(l, i, j)] = Wijl
                    cons.append(Wijl >> eps * I)
                    self.labels.append(f"region {l}: W_{i}{j}{l} >= 0")
                    T = Q[i][j] + Wijl + Ml
                    cons.append(0.5 * (T + T.T) >> eps * I)
                    self.labels.append(f"region {l}: Q_{i}{j} + W_{i}{j}{l} + M_{l} > 0")
                    du, dl = bounds.delta_upper[l, i, j], bounds.delta_lower[l, i, j]
                    S = S + du * T - dl * Wijl
            cons.append(0.5 * (S + S.T) << -eps * I)
            self.labels.append(f"region {l}: sum-condition S_{l} < 0")
        if with_input and u_max is not None:
            for j in range(c):
                ub = float(u_max) ** 2 * (1.0 - backoff)
                blk = cp.bmat([[X, self.N[j].T], [self.N[j], ub * np.eye(m)]])
                cons.append(0.5 * (blk + blk.T) >> 0)
                self.labels.append(f"input bound |u| <= {u_max} on E (rule {j})")
        if with_state:
            for cvec, b, lab in rows:
                cons.append(cvec @ X @ cvec <= b**2 * (1.0 - backoff))
                self.labels.append(f"{lab}: c^T X c <= {b}^2")
        obj = cp.Maximize(cp.log_det(X)) if objective == "logdet" else cp.Minimize(0)
        self.problem = cp.Problem(obj, cons)
        self.constraints = cons

    def solve(self, solver):
        import cvxpy as cp

        kw = {}
        if solver == "SCS":
            kw = dict(eps_abs=1e-5, eps_rel=1e-5, max_iters=10000)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                self.problem.solve(solver=getattr(cp, solver), **kw)
            except cp.error.SolverError as exc:
                return f"solver_error: {exc}"
            except (ValueError, ArithmeticError) as exc:
                return f"solver_error: {exc}"
        return self.problem.status


def _diagnose(model, controller, bounds, decay, margin, u_max, rows, ball_radius, solver, status):
    """On failure: find which sub-region (alone) or constraint group fails."""
    tau = bounds.tau
    failing = []
    for l in range(tau + 1):
        pr = _Problem(model, controller, bounds, decay, margin, u_max, rows, ball_radius, [l],
                      with_input=False, with_state=False, objective="feasibility")
        st = pr.solve(solver)
        if st not in _OK:
            failing.append(l)
    edges = bounds.edges
    diag = {
        "status": status,
        "solver": solver,
        "tau": tau,
        "decay": decay,
        "failing_regions": [
            {"region": l, "premise_interval": [float(edges[l]), float(edges[l + 1])],
             "constraint": f"region {l}: Q_ij + W_ijl + M_l > 0 and S_{l} < 0 (alone, no bounds)"}
            for l in failing
        ],
    }
    if failing:
        diag["failing_constraint"] = "sub-region stability LMIs"
        diag["try"] = [
            "shrink the premise region (smaller theta_max / x1_max) around the failing sub-region",
            f"increase tau (now {tau}) to tighten the sub-FOU bounds",
            "reduce the parameter uncertainty (narrower interval)",
            "lower the decay rate" if decay > 0 else "use more controller rules (c) or better-matched memberships",
        ]
        return diag
    regions = list(range(tau + 1))
    pr = _Problem(model, controller, bounds, decay, margin, u_max, rows, ball_radius, regions,
                  with_input=False, with_state=False, objective="feasibility")
    st = pr.solve(solver)
    if st not in _OK:
        diag["failing_constraint"] = "common Lyapunov matrix across sub-regions (each region alone is feasible)"
        diag["try"] = [f"increase tau (now {tau})", "reduce the uncertainty", "shrink the region",
                       "lower the decay rate"]
        return diag
    for with_input, with_state, name in ((True, False, "input bound"), (False, True, "state bounds")):
        pr = _Problem(model, controller, bounds, decay, margin, u_max, rows, ball_radius, regions,
                      with_input=with_input, with_state=with_state, objective="feasibility")
        st = pr.solve(solver)
        if st not in _OK:
            diag["failing_constraint"] = name
            diag["try"] = [f"relax the {name}", "lower the decay rate", "increase u_max"]
            return diag
    diag["failing_constraint"] = "combination of input and state bounds, or numerical trouble"
    diag["try"] = ["relax u_max or the state bounds", "try the other solver", "increase margin scaling"]
    return diag


def synthesize_it2_lmi(
    model: IT2TSModel,
    controller: PiecewiseLinearMF,
    tau: int = 3,
    decay: float = 0.0,
    u_max: float | None = None,
    state_bounds: dict[int, float] | Sequence | None = None,
    solver: str = "CLARABEL",
    margin: float = 1e-6,
    objective: str = "logdet",
    ball_radius: float = 10.0,
    bounds: SubFOUBounds | None = None,
    recheck: bool = True,
    n_random: int = 1000,
    simulate: Callable | None | str = "auto",
    rng: np.random.Generator | int | None = 0,
    diagnose: bool = True,
    solver_margin: float | None = None,
    max_resolves: int = 2,
) -> LMIResult:
    """Solve the sub-FOU LMIs; return gains, X, P and the numpy re-check.

    Args:
        model, controller: the IT2 T-S model and the controller memberships.
        tau: sub-FOU partition parameter (tau + 1 sub-regions).
        decay: alpha >= 0, guaranteed ``dV/dt <= -2 alpha V``.
        u_max: input bound on E (``None``: no bound).
        state_bounds: ``{state_index: b}``, an (n,) array of per-state bounds (inf = none)
            or a list of ``(c_k, b_k)``; the premise region is always added.
        solver: "CLARABEL" (default) or "SCS".
        margin: eps of the strict inequalities (``>= eps I`` / ``<= -eps I``).
        objective: "logdet" (maximize log det X) or "feasibility".
        ball_radius: ``X <= ball_radius^2 I`` (bounds the log det).
        bounds: precomputed sub-FOU bounds (else :func:`sub_fou_bounds` with ``tau``).
        recheck: run :func:`recheck_lmi` (sets ``certified``).
        simulate: closed-loop simulator for the re-check; "auto" builds the cart-pole one
            for models from :func:`cartpole_ts_model`, ``None`` skips simulation.
        diagnose: on failure, solve per-region problems to name the failing part.
        solver_margin: eps used inside the solver for the strict LMIs and ``W >= eps I``
            (default: ``2 margin`` for Clarabel, ``max(2 margin, 1e-3)`` for SCS, which also
            backs off the input/state bounds by a relative 1e-3); the re-check uses
            ``margin``, so the solver's own tolerance has room.
        max_resolves: when the re-check fails on a numerical check (not the simulation),
            re-solve with a 10x larger ``solver_margin``, at most this many times.

    Raises:
        ConfigError: wrong shapes, bad arguments, unknown solver.
        InfeasibleError: infeasible or numerically unusable; ``diagnostic`` names the
            failing sub-region / constraint and what to try.
    """
    if not isinstance(model, IT2TSModel):
        raise ConfigError("synthesize_it2_lmi.model: expected an IT2TSModel")
    if not isinstance(controller, PiecewiseLinearMF):
        raise ConfigError("synthesize_it2_lmi.controller: expected a PiecewiseLinearMF")
    solver = str(solver).upper()
    if solver not in SOLVERS:
        raise ConfigError(f"synthesize_it2_lmi.solver: expected one of {SOLVERS}, got {solver!r}")
    if objective not in ("logdet", "feasibility"):
        raise ConfigError(f"synthesize_it2_lmi.objective: 'logdet' or 'feasibility', got {objective!r}")
    if not (np.isfinite(decay) and decay >= 0):
        raise ConfigError(f"synthesize_it2_lmi.decay: need alpha >= 0, got {decay}")
    if not (np.isfinite(margin) and margin > 0):
        raise ConfigError(f"synthesize_it2_lmi.margin: need > 0, got {margin}")
    if u_max is not None and not (np.isfinite(u_max) and u_max > 0):
        raise ConfigError(f"synthesize_it2_lmi.u_max: need > 0, got {u_max}")
    if not (np.isfinite(ball_radius) and ball_radius > 0):
        raise ConfigError(f"synthesize_it2_lmi.ball_radius: need > 0, got {ball_radius}")
    if bounds is None:
        bounds = sub_fou_bounds(model, controller, tau)
    tau = bounds.tau
    if bounds.delta_lower.shape != (tau + 1, model.p, controller.c) or \
            bounds.delta_upper.shape != bounds.delta_lower.shape:
        raise ConfigError(
            f"synthesize_it2_lmi.bounds: expected delta arrays of shape {(tau + 1, model.p, controller.c)}, "
            f"got {bounds.delta_lower.shape}"
        )
    if np.any(bounds.delta_lower > bounds.delta_upper):
        raise ConfigError("synthesize_it2_lmi.bounds: delta_lower > delta_upper somewhere")
    rows = _state_bound_rows(model, state_bounds)

    regions = list(range(tau + 1))
    # SCS (first order) is accurate to ~1e-5 only: solve a tightened problem (larger strict
    # margin, input/state bounds backed off by a relative 1e-3) so that its solution still
    # satisfies the stated margin.
    if solver_margin is None:
        solver_margin = 2.0 * margin if solver == "CLARABEL" else max(2.0 * margin, 1e-3)
    backoff = 0.0 if solver == "CLARABEL" else 1e-3
    sim = simulate
    if isinstance(sim, str):
        sim = None
        if simulate == "auto" and model.meta.get("producer") == "cartpole_ts_model":
            sim = make_cartpole_simulator(model, controller)

    total_solve = 0.0
    total_recheck = 0.0
    res = None
    # When the re-check finds that the solver's tolerance ate the stated margin (the LMI
    # blocks are within ~1e-7 relative of it), re-solve with a 10x larger internal margin,
    # at most ``max_resolves`` times.  The last re-checked solution is returned either way.
    for attempt in range(max_resolves + 1):
        t0 = time.perf_counter()
        prob = _Problem(model, controller, bounds, decay, solver_margin, u_max, rows,
                        ball_radius, regions, objective=objective, backoff=backoff)
        status = prob.solve(solver)
        total_solve += time.perf_counter() - t0
        out = _extract(prob, status, model, controller, u_max, rows, ball_radius, regions, tau)
        if out is None:
            if res is not None:  # a larger margin made it infeasible: keep the previous one
                break
            diag = {"status": status, "solver": solver, "tau": tau}
            if diagnose:
                diag = _diagnose(model, controller, bounds, decay, margin, u_max, rows,
                                 ball_radius, solver, status)
            where = diag.get("failing_constraint", "unknown")
            regs = [r["region"] for r in diag.get("failing_regions", [])]
            msg = (f"IT2 sub-FOU LMIs not solved ({solver} status: {status}); failing: {where}"
                   + (f" in sub-region(s) {regs}" if regs else "")
                   + (f". Try: {'; '.join(diag['try'])}" if "try" in diag else ""))
            raise InfeasibleError(msg, diag)
        Xs, P, N, G, M, W, shrink = out
        res = LMIResult(X=Xs, P=P, N=N, G=G, M=M, W=W, status=status, solver=solver,
                        solve_time=total_solve, tau=tau, decay=float(decay),
                        margin=float(margin), bounds=bounds,
                        objective_value=float(prob.problem.value), shrink=float(shrink),
                        solver_margin=float(solver_margin), attempts=attempt + 1)
        if not recheck:
            break
        t1 = time.perf_counter()
        rep = recheck_lmi(model, controller, bounds, Xs, N, decay, margin, n_random=n_random,
                          rng=rng, simulate=sim, M=M, W=W, u_max=u_max,
                          state_bounds=[(c, b) for c, b, _ in rows])
        total_recheck += time.perf_counter() - t1
        res = replace(res, certified=rep.certified, recheck=rep, recheck_time=total_recheck)
        numeric = {"blocks_Q+W+M", "blocks_sum", "W_psd", "random_memberships",
                   "pointwise_memberships", "input_bound", "state_bounds"}
        failed = {k for k, v in rep.checks.items() if not v}
        if rep.certified or not (failed & numeric) or "simulation" in failed:
            break
        solver_margin *= 10.0
    return res


def _extract(prob, status, model, controller, u_max, rows, ball_radius, regions, tau):
    """Solution arrays, or None when the solve is unusable (no/invalid X)."""
    X = None if prob.X.value is None else np.asarray(prob.X.value, float)
    if status not in _OK or X is None or not np.all(np.isfinite(X)):
        return None
    Xs = 0.5 * (X + X.T)
    ev = np.linalg.eigvalsh(Xs)
    if not (ev.min() > 0 and ev.max() / ev.min() < 1e12):
        return None
    N = np.stack([np.asarray(v.value, float) for v in prob.N])
    P = np.linalg.inv(Xs)
    P = 0.5 * (P + P.T)
    G = np.einsum("jmn,nk->jmk", N, P)
    M = np.stack([np.asarray(prob.M[l].value, float) for l in regions])
    W = np.zeros((tau + 1, model.p, controller.c, model.n, model.n))
    for (l, i, j), v in prob.W.items():
        W[l, i, j] = v.value
    # Post-solve shrink: the stability LMIs are homogeneous in (X, N, M, W), the input,
    # state and ball bounds are not.  Scaling everything by s <= 1 keeps the former (margins
    # scale by s ~ 1) and restores the latter exactly where the solver's tolerance left a
    # ~1e-6 relative violation (SCS especially).  G = N X^-1 is unchanged.
    ratios = [ev[-1] / ball_radius**2]
    if u_max is not None:
        ratios += [np.linalg.eigvalsh(N[j] @ P @ N[j].T)[-1] / u_max**2 for j in range(controller.c)]
    ratios += [float(cv @ Xs @ cv) / b**2 for cv, b, _ in rows]
    shrink = min(1.0, (1.0 - 1e-7) / max(ratios))
    if shrink < 1.0:
        Xs, N, M, W = shrink * Xs, shrink * N, shrink * M, shrink * W
        P = P / shrink
    return Xs, P, N, G, M, W, shrink
