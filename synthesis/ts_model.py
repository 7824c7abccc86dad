"""Interval type-2 Takagi–Sugeno models, controller memberships and sub-FOU bounds.

Model (DESIGN §5)::

    dx/dt = sum_i w~_i(z) (A_i x + B_i u),      z = x[premise_index]

Grade convention.  ``lower(z)`` and ``upper(z)`` bound the *normalized* model
grades: for every admissible parameter value the true grades satisfy
``lower_i(z) <= w~_i(z) <= upper_i(z)`` and ``sum_i w~_i(z) = 1``.  (Both
producers below build grades that sum to one for each fixed parameter, so the
min/max over the parameter interval are bounds on normalized grades directly;
no separate type reduction is needed.)

Controller memberships (:class:`PiecewiseLinearMF`) are piecewise linear in one
premise variable, given by breakpoints and lower/upper grades at the
breakpoints, evaluated by ``np.interp`` (constant beyond the end breakpoints).
The default controllers here are type-1 (``lower == upper``) hat partitions
that sum to one exactly; all uncertainty lives in the model.  If ``lower !=
upper`` is given, the two are treated the same way as model grades: bounds on
normalized grades (``sum_j lower_j <= 1 <= sum_j upper_j`` is checked), and the
blended law evaluated by :meth:`PiecewiseLinearMF.grades` uses the mid grade
``(lower + upper) / 2`` renormalized to sum one.

Sub-FOU bounds (:func:`sub_fou_bounds`) split the premise range of the
controller's premise variable into ``tau + 1`` equal sub-regions and give
constants ``delta_lower[l, i, j] <= h~_ij(x) <= delta_upper[l, i, j]`` with
``h~_ij = w~_i m~_j``, valid in region ``l`` for every admissible parameter.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError
from .plant import NOMINAL, CartPoleParams, continuous_rhs

GradeFn = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- model


@dataclass(frozen=True, eq=False)
class IT2TSModel:
    """An IT2 T-S model with p rules, n states, m inputs and q premise variables.

    Attributes:
        A: (p, n, n) local state matrices.
        B: (p, n, m) local input matrices.
        premise_index: which state components are premise variables (length q).
        premise_bounds: (q, 2) premise domain ``[lo, hi]`` on which the grades are valid.
        lower, upper: callables ``z (N, q) -> (N, p)``, bounds on normalized grades.
        meta: JSON-safe description (producer, parameters, intervals) for the artifact.
        grade: optional ``(z (N, q), params (N,) parameter values) -> (N, p)`` true
            normalized grade at given uncertain-parameter values (used by tests and
            the residual); ``None`` when not known.
        uncertain: optional ``(name, lo, hi)`` of the uncertain parameter.
    """

    A: np.ndarray
    B: np.ndarray
    premise_index: tuple[int, ...]
    premise_bounds: np.ndarray
    lower: GradeFn
    upper: GradeFn
    meta: dict = field(default_factory=dict)
    grade: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    uncertain: tuple[str, float, float] | None = None

    def __post_init__(self):
        A = np.asarray(self.A, dtype=float)
        B = np.asarray(self.B, dtype=float)
        if A.ndim != 3 or A.shape[1] != A.shape[2]:
            raise ConfigError(f"IT2TSModel.A: expected shape (p, n, n), got {A.shape}")
        p, n, _ = A.shape
        if p < 1:
            raise ConfigError("IT2TSModel.A: need at least one rule")
        if B.ndim != 3 or B.shape[0] != p or B.shape[1] != n or B.shape[2] < 1:
            raise ConfigError(f"IT2TSModel.B: expected shape ({p}, {n}, m), got {B.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            raise ConfigError("IT2TSModel.A/B: entries must be finite")
        idx = tuple(int(i) for i in self.premise_index)
        if len(idx) < 1 or any(i < 0 or i >= n for i in idx) or len(set(idx)) != len(idx):
            raise ConfigError(
                f"IT2TSModel.premise_index: expected distinct state indices in [0, {n}), got {idx}"
            )
        pb = np.asarray(self.premise_bounds, dtype=float)
        if pb.shape != (len(idx), 2):
            raise ConfigError(
                f"IT2TSModel.premise_bounds: expected shape ({len(idx)}, 2), got {pb.shape}"
            )
        if not np.all(np.isfinite(pb)) or np.any(pb[:, 1] <= pb[:, 0]):
            raise ConfigError("IT2TSModel.premise_bounds: each row must be finite with lo < hi")
        if not callable(self.lower) or not callable(self.upper):
            raise ConfigError("IT2TSModel.lower/upper: must be callables z (N, q) -> (N, p)")
        if self.uncertain is not None:
            name, lo, hi = self.uncertain
            if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
                raise ConfigError(f"IT2TSModel.uncertain: empty or non-finite interval for {name}")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "premise_index", idx)
        object.__setattr__(self, "premise_bounds", pb)
        # probe the grade callables once so shape errors surface here, not in a solver
        z = np.linspace(pb[:, 0], pb[:, 1], 5)
        for name, fn in (("lower", self.lower), ("upper", self.upper)):
            g = np.asarray(fn(z), dtype=float)
            if g.shape != (5, p):
                raise ConfigError(
                    f"IT2TSModel.{name}: z of shape (5, {len(idx)}) must give (5, {p}), got {g.shape}"
                )
        lo_g, up_g = np.asarray(self.lower(z)), np.asarray(self.upper(z))
        if np.any(lo_g > up_g + 1e-12) or np.any(lo_g < -1e-12) or np.any(up_g > 1 + 1e-12):
            raise ConfigError("IT2TSModel.lower/upper: need 0 <= lower <= upper <= 1")

    @property
    def p(self) -> int:
        return self.A.shape[0]

    @property
    def n(self) -> int:
        return self.A.shape[1]

    @property
    def m(self) -> int:
        return self.B.shape[2]

    def mid_grades(self, z: np.ndarray) -> np.ndarray:
        """``(lower + upper) / 2`` renormalized to sum one: the nominal grade, (N, p)."""
        g = 0.5 * (np.asarray(self.lower(z)) + np.asarray(self.upper(z)))
        return g / np.maximum(g.sum(axis=1, keepdims=True), 1e-300)

    def premise(self, x: np.ndarray) -> np.ndarray:
        """Premise values ``z (N, q)`` of states ``x (N, n)``."""
        return np.asarray(x, float)[..., list(self.premise_index)]

    def field(self, x: np.ndarray, u: np.ndarray, grades: np.ndarray | None = None) -> np.ndarray:
        """T-S vector field ``sum_i w_i (A_i x + B_i u)`` on a batch (default: mid grades)."""
        x = np.atleast_2d(np.asarray(x, float))
        u = np.asarray(u, float).reshape(x.shape[0], self.m)
        w = self.mid_grades(self.premise(x)) if grades is None else grades
        loc = np.einsum("pij,nj->npi", self.A, x) + np.einsum("pij,nj->npi", self.B, u)
        return np.einsum("np,npi->ni", w, loc)


# --------------------------------------------------------------------------- controller


@dataclass(frozen=True, eq=False)
class PiecewiseLinearMF:
    """c controller memberships, piecewise linear in one premise variable.

    Attributes:
        breakpoints: (k,) strictly increasing premise values.
        lower, upper: (c, k) grades at the breakpoints (type-1 when equal).
        premise: which state component is the premise (e.g. 2 = theta).
    """

    breakpoints: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    premise: int = 2

    def __post_init__(self):
        bp = np.asarray(self.breakpoints, float)
        lo = np.atleast_2d(np.asarray(self.lower, float))
        up = np.atleast_2d(np.asarray(self.upper, float))
        if bp.ndim != 1 or bp.size < 2:
            raise ConfigError(f"PiecewiseLinearMF.breakpoints: expected (k,) with k >= 2, got {bp.shape}")
        if not np.all(np.isfinite(bp)) or np.any(np.diff(bp) <= 0):
            raise ConfigError("PiecewiseLinearMF.breakpoints: must be finite and strictly increasing")
        if lo.shape != up.shape or lo.shape[1] != bp.size:
            raise ConfigError(
                f"PiecewiseLinearMF.lower/upper: expected (c, {bp.size}) each, got {lo.shape} and {up.shape}"
            )
        if np.any(lo < 0) or np.any(up > 1) or np.any(lo > up):
            raise ConfigError("PiecewiseLinearMF.lower/upper: need 0 <= lower <= upper <= 1")
        if np.any(lo.sum(0) > 1 + 1e-9) or np.any(up.sum(0) < 1 - 1e-9):
            raise ConfigError(
                "PiecewiseLinearMF.lower/upper: normalized grades must be able to sum to one "
                "(sum lower <= 1 <= sum upper at every breakpoint)"
            )
        object.__setattr__(self, "breakpoints", bp)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", up)

    @property
    def c(self) -> int:
        return self.lower.shape[0]

    def _interp(self, table: np.ndarray, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, float).reshape(-1)
        return np.stack([np.interp(z, self.breakpoints, row) for row in table], axis=1)

    def lower_at(self, z: np.ndarray) -> np.ndarray:
        """Lower grades at premise values ``z (N,)`` -> (N, c)."""
        return self._interp(self.lower, z)

    def upper_at(self, z: np.ndarray) -> np.ndarray:
        """Upper grades at premise values ``z (N,)`` -> (N, c)."""
        return self._interp(self.upper, z)

    def grades(self, z: np.ndarray) -> np.ndarray:
        """Normalized grades used by the blended law, (N, c), rows sum to one."""
        g = 0.5 * (self.lower_at(z) + self.upper_at(z))
        return g / np.maximum(g.sum(axis=1, keepdims=True), 1e-300)

    def lipschitz(self) -> float:
        """Exact Lipschitz constant of the lower/upper grades (max breakpoint slope)."""
        d = np.diff(self.breakpoints)
        return float(max(np.abs(np.diff(self.lower, axis=1) / d).max(),
                         np.abs(np.diff(self.upper, axis=1) / d).max()))

    def control(self, x: np.ndarray, G: np.ndarray) -> np.ndarray:
        """Blended law ``u = sum_j m_j(z) G_j x`` on a batch: x (N, n), G (c, m, n) -> (N, m)."""
        x = np.atleast_2d(np.asarray(x, float))
        mj = self.grades(x[:, self.premise])
        return np.einsum("nj,jmk,nk->nm", mj, np.asarray(G, float), x)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"ctrl_breakpoints": self.breakpoints.copy(), "ctrl_lower": self.lower.copy(),
                "ctrl_upper": self.upper.copy()}

    @staticmethod
    def hats(nodes: Sequence[float], premise: int = 2) -> PiecewiseLinearMF:
        """Type-1 triangular partition with peaks at ``nodes`` (shoulders at the ends)."""
        nodes = np.asarray(nodes, float)
        eye = np.eye(nodes.size)
        return PiecewiseLinearMF(nodes, eye, eye.copy(), premise)

    @staticmethod
    def symmetric_hats(abs_nodes: Sequence[float], premise: int = 2) -> PiecewiseLinearMF:
        """Type-1 partition in ``|z|``: hats with peaks at ``0 = a_0 < a_1 < ...`` mirrored.

        E.g. ``symmetric_hats([0, 0.2])`` gives 2 rules, "centre" (1 at 0, 0 at ±0.2)
        and "outer" (0 at 0, 1 beyond ±0.2).  Breakpoints are ``[-a_k..-a_1, 0, a_1..a_k]``.
        """
        a = np.asarray(abs_nodes, float)
        if a.ndim != 1 or a.size < 2 or a[0] != 0 or np.any(np.diff(a) <= 0):
            raise ConfigError("symmetric_hats.abs_nodes: need 0 = a_0 < a_1 < ... (at least 2)")
        bp = np.concatenate([-a[:0:-1], a])
        eye = np.eye(a.size)
        tab = np.concatenate([eye[:, :0:-1], eye], axis=1)
        return PiecewiseLinearMF(bp, tab, tab.copy(), premise)


# --------------------------------------------------------------------------- cart-pole producer


def _cartpole_terms(theta: np.ndarray, mp: np.ndarray, params: CartPoleParams):
    """Coefficients of theta_ddot = a th + b u and x_ddot = c th + d u (theta_dot^2 dropped)."""
    g, mc, l = params.gravity, params.masscart, params.length
    mt = mc + mp
    th = np.asarray(theta, float)
    cos = np.cos(th)
    sinc = np.sinc(th / np.pi)  # sin(th)/th, = 1 at 0
    D = l * (4.0 / 3.0 - mp * cos**2 / mt)
    a = g * sinc / D
    b = -cos / (mt * D)
    c = -mp * l * cos * a / mt
    d = (1.0 - mp * l * cos * b) / mt
    return a, b, c, d


def _hat_weights(s: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation weights of s on nodes: sum_i w_i nodes_i == s exactly."""
    eye = np.eye(nodes.size)
    return np.stack([np.interp(s, nodes, eye[i]) for i in range(nodes.size)], axis=-1)


def cartpole_ts_model(
    params: CartPoleParams = NOMINAL,
    theta_max: float = 0.2,
    masspole_interval: tuple[float, float] | None = None,
    rules: int = 2,
    n_param_samples: int = 41,
    n_fit: int = 81,
) -> IT2TSModel:
    """IT2 T-S model of the cart-pole near upright, premise theta, pole mass uncertain.

    Construction (all numbers computed, none by hand):

    * With theta_dot^2 terms dropped (they go to the model error), the cart-pole is
      ``theta_dd = a(th) th + b(th) u``, ``x_dd = c(th) th + d(th) u`` with
      ``a = g sinc(th)/D``, ``b = -cos th/(M D)``, ``c = -m l cos th a / M``,
      ``d = (1 - m l cos th b)/M``, ``D = l (4/3 - m cos^2 th / M)``, M = total mass.
    * The dominant term ``a(th; m)`` is the scheduling variable.  Its range over
      ``|th| <= theta_max`` and ``m`` in the interval is split by ``rules`` equally
      spaced nodes ``s_1 < ... < s_p``; grades are the piecewise-linear (hat)
      interpolation weights of ``a`` on the nodes, so ``sum_i w_i s_i = a`` exactly,
      ``sum_i w_i = 1``, ``w_i >= 0``.  For ``rules = 2`` this is the classic sector
      nonlinearity ``w_1 = (a - a_min) / (a_max - a_min)``.
    * Local models: the ``a`` entry of ``A_i`` is ``s_i``; the ``b, c, d`` entries at the
      nodes are least-squares fitted so that ``sum_i w_i f_i`` best matches ``f`` over a
      dense (theta, m) sample (their leftover is model error, see :func:`model_residual`).
    * Lower/upper grades: min/max of the grade over the pole-mass interval.  The range
      ``[a_lo(th), a_hi(th)]`` of the scheduling term over the interval is evaluated on
      ``n_param_samples`` pole masses (dense sample, not derived by hand; ``a`` is smooth
      and, here, monotone in m, so the sampled extremes are the true ones); the grade's
      min/max over that range is then exact because each hat is quasi-concave in ``a``
      (min at an end point; max = 1 if its node lies inside, else at an end point).
      Sampling the grade itself at finitely many masses would miss the hat peaks for
      ``rules >= 3``.
    """
    if masspole_interval is None:
        masspole_interval = (0.8 * params.masspole, 1.2 * params.masspole)
    m_lo, m_hi = (float(v) for v in masspole_interval)
    if not (np.isfinite(m_lo) and np.isfinite(m_hi)) or m_lo <= 0 or m_hi < m_lo:
        raise ConfigError(
            f"cartpole_ts_model.masspole_interval: need 0 < lo <= hi, got {masspole_interval}"
        )
    if not (0 < theta_max < np.pi / 2):
        raise ConfigError(f"cartpole_ts_model.theta_max: need 0 < theta_max < pi/2, got {theta_max}")
    if int(rules) != rules or rules < 2:
        raise ConfigError(f"cartpole_ts_model.rules: need an integer >= 2, got {rules}")
    rules = int(rules)
    m_samples = np.linspace(m_lo, m_hi, max(2, n_param_samples))
    th_fit = np.linspace(-theta_max, theta_max, n_fit)
    TH, MP = np.meshgrid(th_fit, m_samples, indexing="ij")
    a, b, c, d = _cartpole_terms(TH.ravel(), MP.ravel(), params)
    s_min, s_max = float(a.min()), float(a.max())
    if s_max - s_min < 1e-12:  # degenerate sector: widen a hair so the grades are defined
        s_min, s_max = s_min - 1e-9, s_max + 1e-9
    nodes = np.linspace(s_min, s_max, rules)
    W = _hat_weights(a, nodes)  # (K, p)
    fitted = [np.linalg.lstsq(W, f, rcond=None)[0] for f in (b, c, d)]
    A = np.zeros((rules, 4, 4))
    B = np.zeros((rules, 4, 1))
    A[:, 0, 1] = 1.0
    A[:, 2, 3] = 1.0
    A[:, 3, 2] = nodes
    A[:, 1, 2] = fitted[1]
    B[:, 3, 0] = fitted[0]
    B[:, 1, 0] = fitted[2]

    def grade(z: np.ndarray, mp: np.ndarray) -> np.ndarray:
        th = np.clip(np.asarray(z, float).reshape(-1), -theta_max, theta_max)
        aa = _cartpole_terms(th, np.broadcast_to(np.asarray(mp, float), th.shape), params)[0]
        return _hat_weights(aa, nodes)

    def _a_range(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th = np.clip(np.asarray(z, float).reshape(-1), -theta_max, theta_max)
        aa = _cartpole_terms(th[:, None], m_samples[None, :], params)[0]  # (N, S)
        return aa.min(axis=1), aa.max(axis=1)

    def lower(z: np.ndarray) -> np.ndarray:
        # hats are quasi-concave in a: their min over [a_lo, a_hi] is at an end point
        a_lo, a_hi = _a_range(z)
        return np.minimum(_hat_weights(a_lo, nodes), _hat_weights(a_hi, nodes))

    def upper(z: np.ndarray) -> np.ndarray:
        # ... and their max is 1 when the peak (node) lies inside, else at an end point
        a_lo, a_hi = _a_range(z)
        peak = (nodes[None, :] >= a_lo[:, None]) & (nodes[None, :] <= a_hi[:, None])
        ends = np.maximum(_hat_weights(a_lo, nodes), _hat_weights(a_hi, nodes))
        return np.where(peak, 1.0, ends)

    meta = {
        "producer": "cartpole_ts_model",
        "params": params.as_dict(),
        "theta_max": float(theta_max),
        "masspole_interval": [m_lo, m_hi],
        "rules": rules,
        "scheduling_term": "a(theta; m) = g sinc(theta) / D(theta; m)",
        "nodes": nodes.tolist(),
        "n_param_samples": int(m_samples.size),
    }
    return IT2TSModel(A, B, (2,), np.array([[-theta_max, theta_max]]), lower, upper, meta,
                      grade=grade, uncertain=("masspole", m_lo, m_hi))


def default_cartpole_controller(theta_max: float = 0.2, c: int = 2) -> PiecewiseLinearMF:
    """c symmetric type-1 hat memberships in theta (centre ... outer), mirrored in |theta|."""
    if int(c) != c or c < 1:
        raise ConfigError(f"default_cartpole_controller.c: need an integer >= 1, got {c}")
    if c == 1:
        return PiecewiseLinearMF(np.array([-theta_max, theta_max]), np.ones((1, 2)), np.ones((1, 2)))
    return PiecewiseLinearMF.symmetric_hats(np.linspace(0.0, theta_max, int(c)))


def model_residual(
    model: IT2TSModel,
    params_true_samples: Sequence[CartPoleParams],
    region: np.ndarray,
    u_max: float = 10.0,
    n_samples: int = 20000,
    rng: np.random.Generator | int | None = 0,
    rhs: Callable | None = None,
) -> dict:
    """Max and RMS of ``||F(x, u) - sum_i w~_i (A_i x + B_i u)||_2`` over a region.

    ``F`` is the true nonlinear continuous field (``plant.continuous_rhs`` unless ``rhs``
    is given), evaluated for states uniform in ``region`` (n, 2), inputs uniform in
    ``[-u_max, u_max]`` and a parameter set drawn uniformly from ``params_true_samples``.
    ``w~`` is the mid grade ``(lower + upper) / 2`` renormalized (the model's nominal
    grade; the true grade for each parameter lies in [lower, upper]).
    """
    region = np.asarray(region, float)
    if region.shape != (model.n, 2) or np.any(region[:, 1] < region[:, 0]):
        raise ConfigError(f"model_residual.region: expected ({model.n}, 2) with lo <= hi, got {region.shape}")
    if len(params_true_samples) == 0:
        raise ConfigError("model_residual.params_true_samples: empty")
    rng = np.random.default_rng(rng)
    rhs = rhs or continuous_rhs
    x = rng.uniform(region[:, 0], region[:, 1], size=(n_samples, model.n))
    u = rng.uniform(-u_max, u_max, size=(n_samples, model.m))
    which = rng.integers(len(params_true_samples), size=n_samples)
    F = np.empty_like(x)
    for k, prm in enumerate(params_true_samples):
        sel = which == k
        if np.any(sel):
            F[sel] = rhs(x[sel], u[sel, 0] if model.m == 1 else u[sel], prm)
    err = np.linalg.norm(F - model.field(x, u), axis=1)
    return {"max": float(err.max()), "rms": float(np.sqrt(np.mean(err**2))),
            "n_samples": int(n_samples)}


# --------------------------------------------------------------------------- textbook producer


def textbook_model(
    a_param: float,
    b_param: float = 2.0,
    x1_max: float = 10.0,
    shift_interval: tuple[float, float] = (-1.0, 1.0),
    slope: float = 0.2,
) -> IT2TSModel:
    """A 2-state, 2-rule IT2 T-S example in the style of Lam & Leung.

    ``A_1 = [[2, -10], [1, 0]]``, ``B_1 = [[1], [0]]``, ``A_2 = [[a, -10], [1, 0]]``,
    ``B_2 = [[0], [b]]``; premise ``x_1`` on ``[-x1_max, x1_max]``.  The grade of rule 1
    is a sigmoid ``w_1 = 1 / (1 + exp(-slope (x_1 + s)))`` whose shift ``s`` is uncertain
    in ``shift_interval``; ``w_2 = 1 - w_1``.  Lower/upper grades are min/max over a
    dense sample of ``s`` (the sigmoid is monotone in s, so the sampled extremes are
    exact).  The two rules actuate different states, so the controller must know which
    rule dominates; with the (mismatched) ramp controller of :func:`textbook_controller`
    the LMIs are feasible only for ``a`` below a threshold that grows with tau (about
    -1.2 at tau = 0 and +2 at tau = 3 for the defaults): a bounded feasibility set in
    ``a`` that shows the sub-FOU effect.
    """
    s_lo, s_hi = (float(v) for v in shift_interval)
    if not (np.isfinite(s_lo) and np.isfinite(s_hi)) or s_hi < s_lo:
        raise ConfigError(f"textbook_model.shift_interval: empty or non-finite {shift_interval}")
    if not (np.isfinite(a_param) and np.isfinite(b_param)):
        raise ConfigError("textbook_model.a_param/b_param: must be finite")
    if not (np.isfinite(x1_max) and x1_max > 0):
        raise ConfigError(f"textbook_model.x1_max: need > 0, got {x1_max}")
    A = np.array([[[2.0, -10.0], [1.0, 0.0]], [[a_param, -10.0], [1.0, 0.0]]])
    B = np.array([[[1.0], [0.0]], [[0.0], [b_param]]])
    shifts = np.linspace(s_lo, s_hi, 41)

    def grade(z, s):
        x1 = np.asarray(z, float).reshape(-1)
        w1 = 1.0 / (1.0 + np.exp(-slope * (x1 + np.asarray(s, float))))
        return np.stack([w1, 1.0 - w1], axis=-1)

    def _all(z):
        x1 = np.asarray(z, float).reshape(-1)
        w1 = 1.0 / (1.0 + np.exp(-slope * (x1[:, None] + shifts[None, :])))
        return np.stack([w1, 1.0 - w1], axis=-1)

    meta = {"producer": "textbook_model", "a": float(a_param), "b": float(b_param),
            "x1_max": float(x1_max), "shift_interval": [s_lo, s_hi], "slope": float(slope)}
    return IT2TSModel(A, B, (0,), np.array([[-x1_max, x1_max]]),
                      lambda z: _all(z).min(axis=1), lambda z: _all(z).max(axis=1), meta,
                      grade=grade, uncertain=("shift", s_lo, s_hi))


def textbook_controller(x1_max: float = 10.0) -> PiecewiseLinearMF:
    """Two type-1 ramps in x_1 (deliberately not the model's sigmoids: imperfect matching)."""
    return PiecewiseLinearMF(np.array([-x1_max, x1_max]), np.array([[0.0, 1.0], [1.0, 0.0]]),
                             np.array([[0.0, 1.0], [1.0, 0.0]]), premise=0)


# --------------------------------------------------------------------------- sub-FOU bounds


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
