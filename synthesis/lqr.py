"""LQR backup design: the paper's "practical approximation" (python-control)."""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from .errors import ConfigError, InfeasibleError

# The paper's weights (seed §2.2) and the weights tuned for the sampled bang-bang loop
# (DESIGN §7): the latter make V(c) invariant under the discrete +/-10 N backup.
PAPER_Q = (0.01, 0.01, 1.0, 0.1)
PAPER_R = 1e-4
SAMPLED_LOOP_Q = (11.0, 0.96, 59.0, 0.14)
SAMPLED_LOOP_R = 0.022


@dataclass(frozen=True)
class LQRResult:
    """Continuous-time LQR design.

    Attributes:
        K: (m, n) gain for ``u = K x`` (python-control returns ``u = -K_ctrl x``;
            we store ``K = -K_ctrl`` so the backup law is always ``u = K x``).
        P: (n, n) CARE solution, V(x) = xᵀ P x.
        poles: (n,) closed-loop eigenvalues of ``A + B K``.
        Q, R: the weights used.
    """

    K: np.ndarray
    P: np.ndarray
    poles: np.ndarray
    Q: np.ndarray
    R: np.ndarray

    @property
    def stable(self) -> bool:
        return bool(np.all(self.poles.real < 0))


def lqr_design(A: np.ndarray, B: np.ndarray, Q, R) -> LQRResult:
    """Solve the continuous-time LQR problem with python-control.

    Args:
        A: (n, n), B: (n, m) continuous-time model.
        Q: (n,) diagonal or (n, n) state weight, positive semidefinite.
        R: scalar, (m,) diagonal or (m, m) input weight, positive definite.
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n, m = A.shape[0], B.shape[1]
    Qm = np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.atleast_2d(np.asarray(Q, float))
    Rm = np.atleast_2d(np.diag(np.atleast_1d(R)) if np.ndim(R) <= 1 else np.asarray(R, float))
    if Qm.shape != (n, n):
        raise ConfigError(f"lqr.Q: expected {n} weights or an ({n}, {n}) matrix, got {Qm.shape}")
    if Rm.shape != (m, m):
        raise ConfigError(f"lqr.R: expected {m} weights or an ({m}, {m}) matrix, got {Rm.shape}")
    if np.min(np.linalg.eigvalsh((Qm + Qm.T) / 2)) < 0:
        raise ConfigError("lqr.Q: must be positive semidefinite")
    if np.min(np.linalg.eigvalsh((Rm + Rm.T) / 2)) <= 0:
        raise ConfigError("lqr.R: must be positive definite")
    try:
        k_ctrl, _, _ = control.lqr(A, B, Qm, Rm)
        p, _, _ = control.care(A, B, Qm, Rm)
    except Exception as exc:  # python-control raises several types for unstabilizable pairs
        raise InfeasibleError(
            f"LQR/CARE has no stabilizing solution ({exc}); check that (A, B) is stabilizable "
            "and (Q, A) detectable."
        ) from exc
    K = -np.asarray(k_ctrl, float)
    poles = np.linalg.eigvals(A + B @ K)
    return LQRResult(K=K, P=np.asarray(p, float), poles=poles, Q=Qm, R=Rm)
