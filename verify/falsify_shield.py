r"""Falsification of the shield users run: the true plant driven through ``ShieldFilter.filter_batch``.

No copy of the shield's logic lives here: every action executed on the simulated plant is the
one :meth:`~shieldkit.safety.shield.ShieldFilter.filter_batch` returns for the *measured*
states, with its own plan state (rows reset through ``reset=``).  The falsifier only samples
starts, parameters, noise and proposals, steps the plant and counts.

Setting (the certificate's assumptions): starts uniform in V(c_n) (or given; with an x-sliding
artifact, ``plans_x_shift_max`` = s_max > 0, uniform in S = ∪_{|s|≤s_max} V(c_n) + s·e₁ with the
shield's row shift set to each start's s = clip(argmin_s V(x − s·e₁), ±s_max)), true parameters
drawn per start uniformly from the artifact's uncertainty box (or a given box, e.g. one
outside it), sensor noise in ±δ every step (``noise_mode``: "uniform" or "vertex", a random
corner of the δ box).

Agents (the proposer at every step): "random" (uniform actions / forces), "adversarial" (the
action whose nominal next V at the measurement is largest; continuous: the larger of ±u_max),
"backup" (the artifact's backup action at the measurement), "none" (a malformed proposal:
the shield decides alone).

Counted: terminations (Gymnasium's test on the true state); *decisions* (steps whose reason is
not ``backup_plan``) with the true state outside V(c_n) (sliding: outside V(c_n) + s·e₁ for the
shield's s at that decision, ``records["shift"]``); decisions the shield made outside
the certificate (``outside_certificate``/``nan_observation``: the measured state was outside
— for a sound certificate and starts inside it, never); max V/c_n at decisions and at any step
(mid-plan excursions are allowed, inside the constraints).  Sound ⇔ all counts are 0.

The plant (:class:`~shieldkit.verify.falsify_plant.PlantUnderTest`) may carry friction, the effect
the nominal model lacks.  Two checks of :mod:`shieldkit.verify.falsify_plant` ride along: the
transitions' residuals against the artifact's GP band (``band``; the report's ``band`` entry
says ``outside the GP band`` when the plant is beyond the data the band was fitted on), and the
plans' k-step decrease V(x_k) ≤ (1 − ε) V(x_0) outside V(c_0) (``decrease``; on by default when
the artifact states c_0 < c_n and ``decrease_epsilon``; its violations make the run unsound).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np

from shieldkit.safety.artifact import Artifact
from shieldkit.safety.shield import REASON_CODE, REASONS, ShieldFilter
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import CartPoleParams, is_terminal, step
from shieldkit.synthesis.validate import PARAM_NAMES, param_intervals
from shieldkit.verify.falsify_plant import BandCheck, DecreaseCheck, PlantUnderTest, artifact_band

AGENTS = ("random", "adversarial", "wrong-sign", "backup", "none")
#: the issue's untuned bang-bang law sign(K x̂) (survives from 67 % of R); "wrong-sign" proposes its
#: opposite, the action that pushes the pole over
BANG_BANG_K = np.array([2.0, 4.0, 50.0, 10.0])


@dataclass(frozen=True)
class ShieldFalsificationReport:
    n_starts: int
    horizon: int
    agent: str
    noise_mode: str
    n_terminated: int
    n_decision_exits: int  # decisions with the true state outside V(c_n)
    n_outside_decisions: int  # decisions flagged outside_certificate / nan_observation
    max_v_ratio_decisions: float
    max_v_ratio_any: float
    intervention_rate: float
    plan_steps_fraction: float
    reasons: dict  # reason -> count over all live steps
    seconds: float
    plant: dict  # PlantUnderTest.describe()
    band: dict | None = None  # falsify_plant.band_report: residuals vs the GP band (None: no band)
    decrease: dict | None = None  # DecreaseCheck.summary (None: the artifact states no decrease)

    @property
    def n_decrease_violations(self) -> int:
        return 0 if self.decrease is None else int(self.decrease["n_violations"])

    @property
    def outside_band(self) -> bool:
        return self.band is not None and self.band.get("verdict") == "outside the GP band"

    @property
    def sound(self) -> bool:
        return (self.n_terminated == 0 and self.n_decision_exits == 0 and self.n_outside_decisions == 0
                and self.n_decrease_violations == 0)

    def summary(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)} | {
            "n_decrease_violations": self.n_decrease_violations, "outside_band": self.outside_band,
            "sound": self.sound}


def plant_params(art: Artifact) -> CartPoleParams:
    """The artifact's nominal plant constants as :class:`CartPoleParams`."""
    prm = art.manifest.plant.parameters
    return CartPoleParams(**{f.name: float(prm[f.name]) for f in fields(CartPoleParams) if f.name in prm})


def sample_ellipsoid(P, c, n, rng):
    """Uniform samples in {xᵀPx <= c}: uniform in the unit ball mapped by sqrt(c) P^{-1/2}."""
    d = P.shape[0]
    u = rng.normal(size=(n, d))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= rng.random((n, 1)) ** (1.0 / d)
    L = np.linalg.cholesky(P)  # P = L Lᵀ, x = sqrt(c) L^{-T} u has xᵀPx = c |u|²
    return np.sqrt(c) * np.linalg.solve(L.T, u.T).T


def sample_sliding(P, c, s_max, n, rng, batch: int = 65536):
    """n starts uniform in S = ∪_{|s|≤s_max} (V(c) + s·e₁) and each one's shift s (the clipped
    argmin of V(x − s·e₁), so x − s·e₁ ∈ V(c)): rejection from S's bounding box."""
    from shieldkit.safety.shield_shift import shift_argmin

    b = np.sqrt(c * np.diag(np.linalg.inv(P)))
    b[0] += s_max
    out, shifts, got = [], [], 0
    while got < n:
        X = rng.uniform(-b, b, (batch, 4))
        s = np.clip(shift_argmin(P, X), -s_max, s_max)
        Y = X.copy()
        Y[:, 0] -= s
        ok = np.einsum("ni,ij,nj->n", Y, P, Y) <= c
        out.append(X[ok])
        shifts.append(s[ok])
        got += int(ok.sum())
    return np.concatenate(out)[:n], np.concatenate(shifts)[:n]


def sample_layer(layer, n: int, rng, batch: int = 65536) -> np.ndarray:
    """(n, 4) states uniform in T ∩ R (the layer's set, R the reference box), by rejection."""
    th = layer.params.theta_threshold
    lo, hi = np.array([-2.4, -2.0, -th, -2.0]), np.array([2.4, 2.0, th, 2.0])
    out, got = [], 0
    for _ in range(10_000):
        X = rng.uniform(lo, hi, (batch, 4))
        X = X[layer.contains(X)]
        out.append(X)
        got += len(X)
        if got >= n:
            return np.concatenate(out)[:n]
    raise ConfigError("start_set='layer': the layer's set T holds (almost) no state of the reference box")


def _shifted(X, s):
    """X − s·e₁ (a copy); s None: X itself."""
    if s is None:
        return X
    Y = X.copy()
    Y[:, 0] -= s
    return Y


def sample_params(params: CartPoleParams, param_box, n: int, rng) -> dict:
    """Per-start true parameters, uniform in the box: {name: (n,) array} over PARAM_NAMES."""
    pint = param_intervals(params, param_box)
    return {name: rng.uniform(lo, hi, n) for name, (lo, hi) in zip(PARAM_NAMES, pint, strict=True)}


def _proposals(agent, art, M, params, rng):
    n = M.shape[0]
    P = art.P
    if art.discrete:
        if agent == "random":
            return rng.integers(0, art.n_actions, n)
        if agent == "adversarial":
            vn = np.stack([np.einsum("ni,ij,nj->n", s, P, s) for s in (step(M, f, params) for f in art.forces)], 1)
            return vn.argmax(axis=1)
        if agent == "wrong-sign":
            return (M @ BANG_BANG_K < 0).astype(np.int64)  # action 1 pushes right: sign(Kx) > 0 wants it
        if agent == "backup":
            return art.backup_action(M).action
        return np.full(n, -1)
    lo, hi = float(art.low[0]), float(art.high[0])
    if agent == "random":
        return rng.uniform(lo, hi, (n, 1))
    if agent == "adversarial":
        v = [np.einsum("ni,ij,nj->n", s, P, s) for s in (step(M, u, params) for u in (lo, hi))]
        return np.where(v[0] >= v[1], lo, hi)[:, None]
    if agent == "wrong-sign":
        return np.where(M @ BANG_BANG_K > 0, lo, hi)[:, None]
    if agent == "backup":
        return art.backup_action(M).action
    return np.full((n, 1), np.nan)


def artifact_decrease(art: Artifact) -> tuple[float, float] | None:
    """(c_0, ε) of the k-step decrease the artifact states, or None (c_0 = c_n, no ε, or no plans)."""
    eps = art.manifest.decrease_epsilon
    if eps is None or not art.c_0 < art.c_n or art.cell_plan is None:
        return None
    return float(art.c_0), float(eps)


def falsify_shield(art: Artifact, agent: str = "random", n_starts: int = 10_000, horizon: int = 500,
                   seed: int = 0, param_box: dict | None = None, noise_mode: str = "uniform",
                   starts: np.ndarray | None = None, mode: str = "invariance",
                   plant: PlantUnderTest | None = None, band="artifact", n_band: int = 20_000,
                   decrease="artifact", start_shifts: np.ndarray | None = None,
                   start_set: str = "core") -> ShieldFalsificationReport:
    """Run the real shield on the true plant (module docstring); ``param_box`` defaults to the manifest's.

    ``plant``: the plant under test (default: frictionless).  ``band``: ``"artifact"`` (the
    artifact's GP band if it has one), a :class:`~shieldkit.safety.gp.GPBand`, or None;
    ``n_band`` transitions are checked against it.  ``decrease``: ``"artifact"``
    (:func:`artifact_decrease`), ``(c_0, ε)`` or None.  ``start_shifts``: with given ``starts`` on
    an x-sliding artifact, each start's shift s (the caller asserts x − s·e₁ ∈ V(c_n); default 0).
    ``start_set="layer"`` (an artifact with a recovery layer): starts uniform in the layer's set T ∩ R
    (R the reference box), every row marked lost (:meth:`ShieldFilter.mark_lost_batch`: the shield
    must find the layer itself); a ``layer_plan`` decision counts as an exit when the true state is
    outside T, a step in T (``layer_admissible`` / ``layer_alternative``) when it is outside K ∪ T,
    every other decision as before.
    """
    if not isinstance(art, Artifact):
        raise ConfigError(f"falsify_shield: expected an Artifact (read_artifact), got {type(art).__name__}")
    if agent not in AGENTS:
        raise ConfigError(f"agent: expected one of {AGENTS}, got {agent!r}")
    if noise_mode not in ("uniform", "vertex"):
        raise ConfigError(f"noise_mode: expected 'uniform' or 'vertex', got {noise_mode!r}")
    if not art.c_n > 0:
        raise ConfigError("falsify: the certificate is empty (c_n = 0); nothing to falsify")
    if start_set not in ("core", "layer"):
        raise ConfigError(f"start_set: expected 'core' or 'layer', got {start_set!r}")
    layer = getattr(art, "layer", None)
    if start_set == "layer" and layer is None:
        raise ConfigError("start_set='layer': the artifact has no recovery layer (layer_* arrays)")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    shield = ShieldFilter(art, mode=mode)
    params = plant_params(art)
    P, c, noise = art.P, art.c_n, art.noise_bound
    box = {k: tuple(v) for k, v in art.manifest.uncertainty.items()} if param_box is None else param_box
    s_max = float(getattr(art, "x_shift_max", 0.0)) if art.discrete and art.cell_plan is not None else 0.0
    if start_set == "layer" and starts is None:
        X, sh = sample_layer(layer, n_starts, rng), None
    elif starts is None:
        X, sh = sample_sliding(P, c, s_max, n_starts, rng) if s_max > 0 else (sample_ellipsoid(P, c, n_starts, rng), None)
    else:
        X = np.array(starts, float)
        sh = None if s_max == 0 else np.zeros(len(X)) if start_shifts is None else np.asarray(start_shifts, float)
    n = X.shape[0]
    if start_set == "layer":
        shield.mark_lost_batch(None, n=n)  # no claim about the core: the shield must take the layer
    elif sh is not None:
        shield.set_shift_batch(sh)  # the start is in V(c_n) + s·e₁ (sampled so)
    pv = sample_params(params, box, n, rng)
    plant = PlantUnderTest() if plant is None else plant
    if isinstance(band, str) and band == "artifact":
        # the certified model-error set is the band joined with 0 (gp_enclosure.band_interval_or_nominal,
        # band_upper), so a frictionless plant (g = 0) is inside it by construction: no residual check
        variant = dict(art.manifest.plant_variant or {})
        nominal_covered = not plant.has_friction and variant.get("name") == "friction"
        band = None if nominal_covered else artifact_band(art)
    checker = None if band is None else BandCheck(band, params, n_band, horizon, np.random.default_rng(seed + 7))
    decrease = artifact_decrease(art) if isinstance(decrease, str) and decrease == "artifact" else decrease
    if decrease is not None and not art.discrete:
        raise ConfigError("falsify: the decrease check reads backup plans (a discrete plan-table artifact)")
    decr = None if decrease is None else DecreaseCheck(art, *decrease, n)
    alive = np.ones(n, bool)
    counts = np.zeros(len(REASONS), np.int64)
    n_term = n_exit = n_out = n_int = n_total = 0
    vmax_dec = vmax_any = 0.0
    code_plan, outside = REASON_CODE["backup_plan"], (REASON_CODE["outside_certificate"], REASON_CODE["nan_observation"])
    code_layer = REASON_CODE["layer_plan"]
    code_tstep = [REASON_CODE["layer_admissible"], REASON_CODE["layer_alternative"]]
    for _ in range(horizon):
        if not alive.any():
            break
        nz = rng.uniform(-1, 1, X.shape) if noise_mode == "uniform" else rng.choice([-1.0, 1.0], X.shape)
        # Gymnasium's CartPole returns float32 observations: the shield sees the rounded measurement
        M = (X + nz * noise).astype(np.float32).astype(np.float64)
        # the agents propose against the shield's frame (its shift before this decision)
        ex, rec = shield.filter_batch(M, _proposals(agent, art, _shifted(M, sh), params, rng))
        code = rec["reason_code"]
        Xs = _shifted(X, rec.get("shift"))  # the true state in the frame of the shield's s now
        v = np.einsum("ni,ij,nj->n", Xs, P, Xs) / c
        if decr is not None:  # a plan ending here was run (and is judged) at the previous shift
            Xp = _shifted(X, sh)
            decr.observe(v * c, code, ex, _shifted(M, rec.get("shift")), alive,
                         V_end=None if sh is None else np.einsum("ni,ij,nj->n", Xp, P, Xp))
        sh = rec.get("shift", sh)
        lay = alive & (code == code_layer)  # a layer plan starts: certified for true states in T
        # a step in T (layer_steps.py): certified while the true state is in S = K ∪ T
        tstep = alive & np.isin(code, code_tstep)
        dec = alive & (code != code_plan) & ~lay & ~tstep
        vmax_any = max(vmax_any, float(v[alive & ~lay & ~tstep].max(initial=0.0)))
        vmax_dec = max(vmax_dec, float(v[dec].max(initial=0.0)))
        n_exit += int((v[dec] > 1.0).sum())
        if lay.any():
            n_exit += int((~layer.contains(X[lay])).sum())
        if tstep.any():
            n_exit += int((~(layer.contains(X[tstep]) | layer.in_core(X[tstep]))).sum())
        n_out += int(np.isin(code[dec], outside).sum())
        counts += np.bincount(code[alive], minlength=len(REASONS))
        n_int += int(rec["intervened"][alive].sum())
        n_total += int(alive.sum())
        commanded = art.forces[ex] if art.discrete else ex[:, 0]
        Xn = plant.step(X, commanded * pv["force_gain"], params, pv)
        if checker is not None:
            checker.observe(X, commanded, Xn, pv, alive)
        X = np.where(alive[:, None], Xn, X)  # a terminated row stays where it ended
        term = alive & is_terminal(X, params)
        n_term += int(term.sum())
        alive &= ~term
        if decr is not None:
            decr.drop(term)
    return ShieldFalsificationReport(
        n_starts=n, horizon=horizon, agent=agent, noise_mode=noise_mode, n_terminated=n_term,
        n_decision_exits=n_exit, n_outside_decisions=n_out, max_v_ratio_decisions=vmax_dec,
        max_v_ratio_any=vmax_any, intervention_rate=n_int / max(n_total, 1),
        plan_steps_fraction=float(counts[code_plan]) / max(n_total, 1),
        reasons={r: int(k) for r, k in zip(REASONS, counts, strict=True) if k},
        seconds=time.perf_counter() - t0, plant=plant.describe(),
        band=None if checker is None else checker.summary(), decrease=None if decr is None else decr.summary())
