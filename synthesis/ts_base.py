"""The IT2 Takagi-Sugeno model type: local (A_i, B_i), bounds on the normalized grades, its vector field.

Model (DESIGN §5)::

    dx/dt = sum_i w~_i(z) (A_i x + B_i u),      z = x[premise_index]

Grade convention.  ``lower(z)`` and ``upper(z)`` bound the *normalized* model
grades: for every admissible parameter value the true grades satisfy
``lower_i(z) <= w~_i(z) <= upper_i(z)`` and ``sum_i w~_i(z) = 1``.  (Both
producers, :mod:`~shieldkit.synthesis.ts_cartpole` and
:mod:`~shieldkit.synthesis.ts_textbook`, build grades that sum to one for each
fixed parameter, so the min/max over the parameter interval are bounds on
normalized grades directly; no separate type reduction is needed.)
:func:`model_residual` measures what the model leaves out against a true field.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError
from .plant import CartPoleParams, continuous_rhs

__all__ = ["GradeFn", "IT2TSModel", "model_residual"]

GradeFn = Callable[[np.ndarray], np.ndarray]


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
