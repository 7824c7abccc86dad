r"""The plant a falsification runs on, and the checks of its transitions against the artifact's claims.

* :class:`PlantUnderTest` — the true cart-pole of a run: the per-start parameters (drawn by the
  falsifier from a box) and, optionally, cart and pole friction (Florian 2007,
  :func:`shieldkit.safety.friction.friction_step`, the step of ``shieldkit/CartPoleFriction-v0``),
  the effect the frictionless nominal model lacks.  At zero friction it is
  :func:`shieldkit.synthesis.plant.step`, bit-identical to ``CartPole-v1``.
* :class:`BandCheck` — when the artifact carries a GP model-error band, each observed transition's
  residual g = x⁺ − step(x, u; the transition's own parameters) (the GP's targets,
  :func:`shieldkit.safety.data.model_error_targets`) is checked against |g − μ(z)| ≤ β σ(z)
  on a random subsample of the run's transitions (the GP costs O(n_train) a point).  A plant
  beyond the data the band was fitted on shows as a fraction outside it above 1 − confidence
  (the band's own claim): the report then says ``outside the GP band``.
* :class:`DecreaseCheck` — the k-step decrease the plan certificate states (DESIGN §7, issue 8
  §4): for every plan started at a true state x_0 with c_0 < V(x_0) ≤ c_n, the true state at the
  plan's end satisfies V(x_k) ≤ (1 − ε) V(x_0).  Plan starts and ends are read from the real
  shield's reasons (a ``backup`` decision in a cell with a plan, then ``backup_plan`` steps).

Units: states (x [m], ẋ [m/s], θ [rad], θ̇ [rad/s]), forces in N, V dimensionless.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from shieldkit.safety.data import model_error_targets
from shieldkit.safety.friction import DEFAULT_FRICTION, check_friction, friction_step
from shieldkit.safety.reasons import BAK, PLAN
from shieldkit.synthesis.plant import CartPoleParams, step

__all__ = ["BandCheck", "DecreaseCheck", "PlantUnderTest", "artifact_band", "falsify_plan_decrease", "plant_from_option"]

PER_START = ("masspole", "length", "masscart")  # the per-start parameters the step takes as arrays


@dataclass(frozen=True)
class PlantUnderTest:
    """The true plant: the cart-pole at per-start parameters, with cart (μ_c) and pole (μ_p, N·m·s) friction."""

    friction_cart: float = 0.0
    friction_pole: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "friction_cart", check_friction("friction_cart", self.friction_cart))
        object.__setattr__(self, "friction_pole", check_friction("friction_pole", self.friction_pole))

    @property
    def has_friction(self) -> bool:
        return self.friction_cart > 0 or self.friction_pole > 0

    def step(self, X: np.ndarray, force: np.ndarray, params: CartPoleParams, pv: Mapping) -> np.ndarray:
        """(N, 4) next true states; ``force`` (N,) in N (force gain applied), ``pv`` per-start arrays."""
        kw = {k: pv[k] for k in PER_START}
        if not self.has_friction:
            return step(X, force, params, **kw)
        return friction_step(X, force, self.friction_cart, self.friction_pole, tau=params.tau,
                             gravity=params.gravity, **kw)

    def describe(self) -> dict:
        if not self.has_friction:
            return {"variant": "nominal (frictionless)"}
        return {"variant": "friction", "friction_cart": self.friction_cart, "friction_pole": self.friction_pole}


def plant_from_option(name: str, friction_cart: float | None = None, friction_pole: float | None = None,
                      certified: Mapping | None = None) -> PlantUnderTest:
    """The plant of ``shieldkit falsify --plant``: ``"nominal"`` or ``"friction"``.

    Friction coefficients not given default to the certified variant's (``manifest.plant_variant``),
    else to :data:`~shieldkit.safety.friction.DEFAULT_FRICTION`.
    """
    from shieldkit.synthesis.errors import ConfigError

    if name == "nominal":
        if friction_cart or friction_pole:
            raise ConfigError("falsify: --friction-cart/--friction-pole need --plant friction")
        return PlantUnderTest()
    if name != "friction":
        raise ConfigError(f"falsify --plant: expected 'nominal' or 'friction', got {name!r}")
    cert = dict(certified or {})
    mc = friction_cart if friction_cart is not None else cert.get("friction_cart", DEFAULT_FRICTION[0])
    mp = friction_pole if friction_pole is not None else cert.get("friction_pole", DEFAULT_FRICTION[1])
    return PlantUnderTest(float(mc or 0.0), float(mp or 0.0))


def artifact_band(art):
    """The artifact's GP model-error band (arrays ``gp_*``), or None when it carries none."""
    if not any(str(k).startswith("gp_") for k in art.arrays):
        return None
    from shieldkit.safety.gp import GPBand

    return GPBand.from_arrays(dict(art.arrays), prefix="gp_")


class BandCheck:
    """Residuals of observed transitions against the GP band, on ~``n_target`` sampled transitions."""

    def __init__(self, band, params: CartPoleParams, n_target: int, horizon: int, rng: np.random.Generator):
        self.band, self.params, self.rng = band, params, rng
        self.per_step = max(1, math.ceil(n_target / max(horizon, 1)))
        self.Z, self.G = [], []

    def observe(self, X, force_cmd, Xn, pv, alive) -> None:
        """One step of the run: X (N, 4) true states, commanded forces (N,), next true states."""
        rows = np.flatnonzero(alive)
        if rows.size == 0:
            return
        rows = self.rng.choice(rows, min(self.per_step, rows.size), replace=False)
        Z = np.column_stack([X[rows], force_cmd[rows]])
        self.Z.append(Z)
        self.G.append(model_error_targets(Z, Xn[rows], self.params, {k: pv[k][rows] for k in PER_START}))

    def summary(self) -> dict:
        Z = np.concatenate(self.Z) if self.Z else np.zeros((0, 5))
        G = np.concatenate(self.G) if self.G else np.zeros((0, 4))
        return band_report(self.band, Z, G)


def band_report(band, Z: np.ndarray, G: np.ndarray) -> dict:
    """Fraction of residuals G (N, 4) at Z (N, 5) outside |g − μ| ≤ β σ in some component
    (:func:`~shieldkit.safety.gp_enclosure.band_violations`); the largest |g − μ| / (β σ); the verdict."""
    from shieldkit.safety.gp_band import band_violations

    n = int(Z.shape[0])
    conf = float(band.confidence)
    if n == 0:
        return {"n_checked": 0, "n_outside": 0, "fraction_outside": 0.0, "verdict": "no transitions"}
    per_output = band_violations(band, Z, G, per_output=True)
    outside = per_output.any(axis=1)
    mu, sig = band.predict(Z)
    width = band.beta * np.asarray(sig)
    ratio = np.where(width > 0, np.abs(G - mu) / np.maximum(width, 1e-300), 0.0)
    frac = float(outside.mean())
    allowed = 1.0 - conf
    return {"n_checked": n, "n_outside": int(outside.sum()), "fraction_outside": frac,
            "allowed_fraction": allowed, "max_ratio": float(ratio.max()),
            "outside_per_output": [int(v) for v in per_output.sum(axis=0)],
            "beta": float(band.beta), "confidence": conf,
            "verdict": "outside the GP band" if frac > allowed else "within the GP band"}


class DecreaseCheck:
    """V(x_k) ≤ (1 − ε) V(x_0) at every plan's end, for true plan starts with c_0 < V(x_0) ≤ c_n."""

    def __init__(self, art, c_0: float, epsilon: float, n: int):
        self.P, self.c_n, self.c_0, self.eps = art.P, float(art.c_n), float(c_0), float(epsilon)
        self.plan_len = np.asarray(art.cell_plan_length)
        self.plan_first = np.asarray(art.cell_plan)[:, 0]
        self.cell_index = art.cell_index
        self.v0 = np.full(n, np.nan)  # V(x_0) of the running plan's start, NaN when none runs
        self.n_checked = self.n_violations = self.n_starts = 0
        self.worst = 0.0  # max V(x_k) / ((1 − ε) V(x_0))

    def observe(self, V, code, ex, M, alive, V_end=None) -> None:
        """One decision step: V (N,) of the true states, the shield's reason codes, executed actions,
        measurements M.  ``V_end``: V of the true states in the frame the last plan ran in (the
        x-sliding shield may switch its shift at this decision; None: V)."""
        end = alive & np.isfinite(self.v0) & (code != PLAN)  # a new decision: the last plan ended here
        if end.any():
            V_end = V if V_end is None else V_end
            bound = (1.0 - self.eps) * self.v0[end]
            self.n_checked += int(end.sum())
            self.n_violations += int((V_end[end] > bound).sum())
            self.worst = max(self.worst, float(np.max(V_end[end] / np.maximum(bound, 1e-300))))
            self.v0[end] = np.nan
        start = alive & (code == BAK)
        if start.any():  # a backup decision in a cell with a plan starts it (see ShieldFilter)
            cell = self.cell_index(M[start])
            c0 = np.maximum(cell, 0)
            has_plan = (cell >= 0) & (self.plan_len[c0] > 0) & (ex[start] == self.plan_first[c0])
            rows = np.flatnonzero(start)[has_plan]
            self.n_starts += rows.size
            v = V[rows]
            self.v0[rows] = np.where((v > self.c_0) & (v <= self.c_n), v, np.nan)

    def drop(self, rows) -> None:
        """Rows whose episode ended (terminated) before the plan did: nothing to check."""
        self.v0[rows] = np.nan

    def summary(self) -> dict:
        return {"c_0": self.c_0, "c_n": self.c_n, "epsilon": self.eps, "n_plan_starts": self.n_starts,
                "n_checked": self.n_checked, "n_violations": self.n_violations, "worst_ratio": self.worst}


def falsify_plan_decrease(art, n_starts: int = 10_000, seed: int = 0, noise_mode: str = "uniform",
                          plant: PlantUnderTest | None = None, param_box: Mapping | None = None) -> dict:
    """Direct test of the stated k-step decrease, one plan per start (:class:`DecreaseCheck` only sees
    the plans the shield happens to start, a few hundred per 10⁴ episodes).

    ``n_starts`` true states uniform in the annulus c_0 < V ≤ c_n (rejection from the ellipsoid),
    measured as Gymnasium does (float32 of x + n, |n_i| ≤ δ_i: ``uniform`` or ``vertex`` noise),
    each runs its measured cell's plan open loop on the true plant at a parameter vector drawn
    from the box.  Counted: mid-plan terminations, plan ends outside V(c_n), and plan ends with
    V(x_k) > (1 − ε) V(x_0); ``worst_ratio`` is max V(x_k) / ((1 − ε) V(x_0)) (≤ 1 when the claim
    holds).  Returns a summary dict; ``sound`` is False on any of the three.  An x-sliding artifact
    (``plans_x_shift_max`` = s_max > 0): each start is shifted along x by s (a third at ±s_max, the
    rest uniform), measured at the shifted state, its plan chosen on fl(x̂ − s), its end judged
    in V(c_n) + s·e₁ and its steps against |x| ≤ 2.4 itself.
    """
    from shieldkit.synthesis.errors import ConfigError
    from shieldkit.synthesis.plant import is_terminal
    from shieldkit.verify.falsify import sample_ellipsoid
    from shieldkit.verify.falsify_shield import artifact_decrease, plant_params, sample_params

    dec = artifact_decrease(art)
    if dec is None:
        raise ConfigError("falsify: the artifact states no k-step decrease (decrease_epsilon = null or c_0 = c_n)")
    if noise_mode not in ("uniform", "vertex"):
        raise ConfigError(f"noise_mode: expected 'uniform' or 'vertex', got {noise_mode!r}")
    c_0, eps = dec
    rng = np.random.default_rng(seed)
    P, c_n, noise = art.P, float(art.c_n), np.asarray(art.noise_bound, float)
    params = plant_params(art)
    box = {k: tuple(v) for k, v in art.manifest.uncertainty.items()} if param_box is None else param_box
    plant = PlantUnderTest() if plant is None else plant
    X0 = np.zeros((0, 4))
    while X0.shape[0] < n_starts:  # the annulus holds 1 − (c_0/c_n)² of the ellipsoid's volume
        X = sample_ellipsoid(P, c_n, 4 * n_starts, rng)
        v = np.einsum("ni,ij,nj->n", X, P, X)
        X0 = np.concatenate([X0, X[(v > c_0) & (v <= c_n)]])
    X0 = X0[:n_starts]
    nz = rng.uniform(-1, 1, X0.shape) if noise_mode == "uniform" else rng.choice([-1.0, 1.0], X0.shape)
    pv = sample_params(params, box, n_starts, rng)
    # an x-sliding artifact: each start shifted by s (a third at ±s_max, the rest uniform), measured
    # as Gymnasium does at the shifted state, the plan chosen on fl(x̂ − s) as the shield does
    s_max = float(getattr(art, "x_shift_max", 0.0))
    sh = np.zeros(n_starts)
    if s_max > 0:
        sh = np.where(rng.random(n_starts) < 1 / 3, s_max * rng.choice([-1.0, 1.0], n_starts),
                      rng.uniform(-s_max, s_max, n_starts))
    e1 = np.eye(4)[0]
    M = (X0 + sh[:, None] * e1 + nz * noise).astype(np.float32).astype(float)
    M[:, 0] -= sh
    cell = art.cell_index(M)
    ok = cell >= 0
    L = np.where(ok, np.asarray(art.cell_plan_length)[np.maximum(cell, 0)], 0).astype(int)
    plan = np.asarray(art.cell_plan)[np.maximum(cell, 0)]
    X = X0 + sh[:, None] * e1
    term = np.zeros(n_starts, bool)
    for j in range(int(L.max(initial=0))):
        run = (L > j) & ~term
        f = art.forces[np.maximum(plan[:, j], 0)] * pv["force_gain"]
        X = np.where(run[:, None], plant.step(X, f, params, pv), X)
        term |= run & is_terminal(X, params)
    v0 = np.einsum("ni,ij,nj->n", X0, P, X0)
    Xk = X - sh[:, None] * e1
    vk = np.einsum("ni,ij,nj->n", Xk, P, Xk)
    has = L > 0
    bound = (1.0 - eps) * v0
    viol = has & ~term & (vk > bound)
    out = has & ~term & (vk > c_n)
    return {"c_0": c_0, "c_n": c_n, "epsilon": eps, "n_starts": int(n_starts), "noise_mode": noise_mode,
            "plant": plant.describe(), "n_without_plan": int((~has).sum()), "n_terminated": int(term.sum()),
            "n_outside_set": int(out.sum()), "n_violations": int(viol.sum()),
            "worst_ratio": float(np.max(np.where(has, vk / bound, 0.0))),
            "mean_ratio_vk_v0": float(np.mean((vk / v0)[has])) if has.any() else float("nan"),
            "x_shift_max": s_max, "plan_lengths": {str(k): int((L == k).sum()) for k in range(1, int(L.max(initial=0)) + 1) if (L == k).any()},
            "sound": bool(has.all() and not term.any() and not out.any() and not viol.any())}
