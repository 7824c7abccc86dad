"""β of the GP band: the band width and the confidence statement each mode makes.

Modes (``BETA_MODES``; the assumption each states is :data:`BETA_ASSUMPTIONS`):

* ``"fixed"``: a given β (``beta=2.0``, paper-like); the stored confidence is the one the
  caller states, or the Bonferroni-implied ``max(0, 1 − 2 d (1 − Φ(β)))``.
* ``"bonferroni"``: ``β = Φ⁻¹(1 − (1 − confidence) / (2 d))``, a *pointwise* statement
  (one input, all d outputs).  Not a bound over a set.
* ``"union"``: ``β = Φ⁻¹(1 − (1 − confidence) / (2 d N))``, a union bound over the N
  points at which a certificate evaluates the band (e.g. its grid cells × actions):
  holds simultaneously at all of them, under the Bayesian assumption that g is a sample
  of the fitted GP.
* ``"rkhs"``: the frequentist bound of Chowdhury & Gopalan (2017), in the data-dependent
  form of Fiedler, Scherer & Trimpe (2021, Thm. 1): if each normalized output has RKHS
  norm ≤ B under the fitted kernel and the observation noise is R-sub-Gaussian, then with
  probability ≥ 1 − δ/d, for *every* input, |g − μ| ≤ β σ with
  ``β = B + (R/√λ) sqrt(ln det(λ̄/λ K + λ̄ I) + 2 ln(d/δ))`` (λ the noise variance of the
  posterior, λ̄ = max(1, λ), K the training Gram matrix).  σ here is the predictive std
  (≥ the latent one the theorem uses), so the band is conservative.  B and R are stated
  assumptions (``rkhs_norm``, ``noise_subgaussian``; R defaults to the fitted noise std).
  The largest β over the outputs is stored.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import norm

from shieldkit.synthesis.errors import ConfigError

if TYPE_CHECKING:
    from shieldkit.safety.gp_band import GPBand

__all__ = ["BETA_ASSUMPTIONS", "BETA_MODES", "bonferroni_beta", "implied_confidence", "rkhs_beta",
           "union_beta"]

BETA_MODES = ("fixed", "bonferroni", "union", "rkhs")
BETA_ASSUMPTIONS = {
    "fixed": "a fixed band width; its confidence is stated by the user, not derived",
    "bonferroni": "pointwise: holds at one input (all outputs) with the stated probability if g is "
                  "a sample of the fitted GP; not uniform over a set",
    "union": "simultaneously at the certificate's N evaluation points (union bound) with the stated "
             "probability, if g is a sample of the fitted GP (Bayesian, hyperparameters taken as known)",
    "rkhs": "uniformly over every input with the stated probability, if each normalized output has "
            "RKHS norm <= B under the fitted kernel and the noise is R-sub-Gaussian (Chowdhury & "
            "Gopalan 2017; Fiedler et al. 2021); B and R are assumptions",
}



def bonferroni_beta(confidence: float, n_outputs: int = 4) -> float:
    """``Φ⁻¹(1 − (1 − confidence) / (2 d))``: two-sided, Bonferroni over ``d`` outputs."""
    if not (0.0 < confidence < 1.0):
        raise ConfigError(f"gp.confidence: must lie in (0, 1), got {confidence!r}")
    if n_outputs < 1:
        raise ConfigError(f"gp.n_outputs: must be >= 1, got {n_outputs!r}")
    return float(norm.ppf(1.0 - (1.0 - confidence) / (2.0 * n_outputs)))


def union_beta(confidence: float, n_outputs: int, n_points: int) -> float:
    """``Φ⁻¹(1 − (1 − confidence) / (2 d N))``: Bonferroni over d outputs and N evaluation points."""
    if int(n_points) < 1:
        raise ConfigError(f"gp.n_points: the union bound needs >= 1 evaluation point, got {n_points!r}")
    if not (0.0 < confidence < 1.0):
        raise ConfigError(f"gp.confidence: must lie in (0, 1), got {confidence!r}")
    return float(norm.isf((1.0 - confidence) / (2.0 * n_outputs * int(n_points))))


def rkhs_beta(band: GPBand, confidence: float, rkhs_norm, noise_subgaussian=None) -> tuple[float, list]:
    """RKHS-style uniform β (module docstring) for a fitted band: (max over outputs, per output)."""
    if not (0.0 < confidence < 1.0):
        raise ConfigError(f"gp.confidence: must lie in (0, 1), got {confidence!r}")
    d = band.n_outputs
    B = np.broadcast_to(np.asarray(rkhs_norm, float), (d,))
    if not np.all(np.isfinite(B)) or np.any(B < 0):
        raise ConfigError(f"gp.rkhs_norm: need finite values >= 0, got {rkhs_norm!r}")
    per = []
    for j, mod in enumerate(band._models):
        if mod.exact_zero:
            per.append(0.0)
            continue
        lam = mod.noise + band.jitter  # the posterior's noise variance (normalized units)
        R = math.sqrt(lam) if noise_subgaussian is None else float(np.broadcast_to(noise_subgaussian, (d,))[j])
        lam_bar = max(1.0, lam)
        n = mod.low.shape[0]
        # ln det(λ̄/λ K + λ̄ I) = n ln(λ̄/λ) + ln det(K + λ I), and K + λ I = L Lᵀ
        logdet = n * math.log(lam_bar / lam) + 2.0 * float(np.log(np.diag(mod.low)).sum())
        per.append(float(B[j] + R / math.sqrt(lam) * math.sqrt(max(logdet, 0.0) + 2.0 * math.log(d / (1 - confidence)))))
    return max(per), per


def implied_confidence(beta: float, n_outputs: int = 4) -> float:
    """Joint confidence a fixed β gives under the Bonferroni bound (clipped at 0)."""
    return float(max(0.0, 1.0 - 2.0 * n_outputs * norm.sf(beta)))

