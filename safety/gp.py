"""Gaussian-process model-error band (DESIGN §6, architecture "GP band contract").

The model error ``g = x⁺ − h(x, u)`` (true next state minus the nominal discrete
step) is learned with one scikit-learn ``GaussianProcessRegressor`` per output
dimension.  Kernel: ``ConstantKernel * RBF(anisotropic) + WhiteKernel`` on the
features ``Z[:, feature_index]`` (default θ, θ̇, u), standardized by their
training mean / std; targets normalized (``normalize_y=True``).

The band is ``|g_k − μ_k(z)| ≤ β σ_k(z)`` for every output ``k``.

* ``σ_k`` is scikit-learn's ``predict(return_std=True)`` standard deviation,
  which *includes* the fitted white-noise variance (the predictive std of a
  new observation, not of the latent mean).  That is what a band on observed
  targets needs: the per-episode parameter variation that the features do not
  see shows up as that noise.
* ``β`` (``beta_mode``: "fixed", "bonferroni" (pointwise), "union" (over the N points a
  certificate evaluates) or "rkhs" (uniform, Chowdhury & Gopalan 2017 / Fiedler et al. 2021));
  the formulas are in :mod:`shieldkit.safety.gp_beta`, the assumption each states in
  :data:`BETA_ASSUMPTIONS`.

**Exact outputs.**  Under Gymnasium's explicit Euler step the position rows
are ``x⁺ = x + τ ẋ`` and ``θ⁺ = θ + τ θ̇`` for every value of the physical
parameters, so their model error is structurally zero.  An output listed in
``exact_outputs`` (default ``(0, 2)``) whose training targets are *all* within
``zero_tol`` (default 1e-12) of 0 gets a constant-zero model: ``μ = 0`` and
``σ = 0`` (flag ``exact_zero[k] = True``, reported by ``hyperparameters()``).
Both conditions are needed: an output that the structure does not declare
exact, or whose data are not zero, gets a regular GP.  This is sound only for
plant variants that keep the Euler position update (all of ``safety.variants``
do); a variant that changed the integrator would produce non-zero targets and
fall back to a GP automatically.

**Fast posterior.**  The band stores the (scaled) training inputs, the raw
targets, the kernel hyperparameters and the target normalization.  The
Cholesky factor and ``alpha`` are recomputed from these on construction and on
load (deterministic numpy/scipy, no pickle).  ``predict`` evaluates the exact
posterior with batched matrix products in chunks (bounded memory).  It is
tested equal to scikit-learn's ``predict(return_std=True)``.
``predict_mean`` is the mean alone (O(n) per point).  ``predict_upper`` gives
the exact mean and a sound *upper* bound on σ at O(n · rank) per point (top
eigenpairs of the training kernel; dropping terms of ``k K⁻¹ k`` only raises
the variance), for large certification grids.

**Modules.**  This module is the API (every name below is importable from here):
:mod:`~shieldkit.safety.gp_band` (``GPBand``), :mod:`~shieldkit.safety.gp_fit`
(``fit_gp_band``), :mod:`~shieldkit.safety.gp_beta` (β), :mod:`~shieldkit.safety.gp_posterior`
(the posterior kernels), :mod:`~shieldkit.safety.gp_storage` (arrays / JSON) and
:mod:`~shieldkit.safety.gp_enclosure` (rigorous bounds of the band over a state box).

**Processes.**  To hand a band to worker processes without pickling it, send
``to_arrays()`` and rebuild with ``GPBand.from_arrays`` in the worker (a few
ms at n = 400).
"""

from shieldkit.safety.gp_band import GPBand
from shieldkit.safety.gp_beta import (
    BETA_ASSUMPTIONS,
    BETA_MODES,
    bonferroni_beta,
    implied_confidence,
    rkhs_beta,
    union_beta,
)
from shieldkit.safety.gp_fit import (
    CONSTANT_BOUNDS,
    LENGTH_SCALE_BOUNDS,
    MIN_POINTS,
    NOISE_BOUNDS,
    fit_gp_band,
)
from shieldkit.safety.gp_posterior import JITTER, OutputModel, _OutputModel, _posterior, _rbf_train
from shieldkit.safety.gp_storage import FORMAT_VERSION, ZSTATE_NAMES

__all__ = ["BETA_ASSUMPTIONS", "BETA_MODES", "CONSTANT_BOUNDS", "FORMAT_VERSION", "GPBand", "JITTER",
           "LENGTH_SCALE_BOUNDS", "MIN_POINTS", "NOISE_BOUNDS", "OutputModel", "ZSTATE_NAMES",
           "_OutputModel", "_posterior", "_rbf_train", "bonferroni_beta", "fit_gp_band",
           "implied_confidence", "rkhs_beta", "union_beta"]
