"""Configuration: TOML files validated by pydantic, with messages that name the field.

Every section and field has a default, so an empty file (or no file) is the
built-in cart-pole job. Unknown fields are refused, so a typo cannot silently
fall back to a default.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from shieldkit.agents.config import TrainConfig
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.lqr import PAPER_Q, PAPER_R, SAMPLED_LOOP_Q, SAMPLED_LOOP_R


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Interval = tuple[float, float]


def _check_interval(v: Interval | None, name: str) -> Interval | None:
    if v is None:
        return v
    lo, hi = v
    if not lo <= hi:
        raise ValueError(f"empty interval [{lo}, {hi}] for {name}: need lo <= hi")
    return v


class PlantConfig(_Section):
    """Nominal plant: Gymnasium ``CartPole-v1`` constants (SI units)."""

    name: Literal["cartpole"] = "cartpole"
    gravity: float = Field(9.8, gt=0)
    masscart: float = Field(1.0, gt=0)
    masspole: float = Field(0.1, gt=0)
    length: float = Field(0.5, gt=0, description="pole half-length (m)")
    force_mag: float = Field(10.0, gt=0)
    tau: float = Field(0.02, gt=0, description="Euler step (s)")


class UncertaintyConfig(_Section):
    """What the certificate must cover: parameter intervals and sensor noise."""

    masspole: Interval = (0.08, 0.12)
    length: Interval | None = None
    force_gain: Interval | None = None
    noise: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.01, 0.01), description="uniform sensor-noise bound per state component"
    )

    @field_validator("masspole", "length", "force_gain")
    @classmethod
    def _interval(cls, v, info):
        v = _check_interval(v, info.field_name)
        if v is not None and v[0] <= 0:
            raise ValueError(f"{info.field_name} must be positive, got {v}")
        return v

    @field_validator("noise")
    @classmethod
    def _noise(cls, v):
        if any(x < 0 for x in v):
            raise ValueError("noise bounds must be >= 0")
        return v


class LMIConfig(_Section):
    """IT2 T-S model and sub-FOU LMI synthesis (DESIGN §5)."""

    tau: int = Field(3, ge=0, le=63, description="sub-FOU count is tau + 1")
    theta_max: float = Field(0.2, gt=0, lt=1.5, description="premise region |theta| <= theta_max")
    model_rules: int = Field(2, ge=2, le=3)
    controller_rules: int = Field(2, ge=1, le=5)
    decay: float = Field(0.5, ge=0, description="guaranteed dV/dt <= -2 decay V (1/s)")
    u_max: float | None = Field(10.0, gt=0, description="input bound on the ellipsoid (N)")
    state_bounds: tuple[float, float, float, float] = Field(
        (2.4, 3.0, 0.2095, 3.0), description="|x_k| <= b_k on the ellipsoid (inf = none)"
    )
    solver: Literal["CLARABEL", "SCS"] = "CLARABEL"
    n_recheck: int = Field(1000, ge=1000, description="random membership vectors per sub-region")


class LQRConfig(_Section):
    """LQR alternative; ``weights`` picks a preset or the custom q/r below."""

    weights: Literal["sampled-loop", "paper", "custom"] = "sampled-loop"
    q: tuple[float, float, float, float] | None = None
    r: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _custom(self):
        if self.weights == "custom" and (self.q is None or self.r is None):
            raise ValueError("weights = 'custom' needs both q and r")
        return self

    def resolved(self) -> tuple[tuple[float, ...], float]:
        if self.weights == "paper":
            return PAPER_Q, PAPER_R
        if self.weights == "sampled-loop":
            return SAMPLED_LOOP_Q, SAMPLED_LOOP_R
        return tuple(self.q), float(self.r)


class LyapunovConfig(_Section):
    """How P of the discrete certificate is chosen (DESIGN §7, item 2)."""

    source: Literal["lqr", "search", "plan-search", "plan-fixed", "plan-wide"] = Field(
        "plan-fixed",
        description="lqr: the sampled-loop LQR P; search: (1+1) search of LQR weights; plan-search: "
        "Nelder-Mead over a Cholesky factor of P for the pointwise one-step worst case; plan-fixed: "
        "the stored result of such a search (safety.plans.PLAN_P, the plan certificate's default); plan-wide: "
        "a stored P whose x-sliding set is larger (8.7 % of the reference box at plan level 0.8; 11.3 % at 0.95 "
        "with plan_horizon 10, configs/cartpole_wide.toml; the default 6.5 %) but certifies no k-step decrease "
        "(synthesis.plan_lyapunov.PLAN_P_WIDE)",
    )
    search_budget: int = Field(30, ge=1, description="search: candidates; plan-search: Nelder-Mead iterations / 100")


class GPConfig(_Section):
    """GP model-error band (DESIGN §6): data on the true-plant variant, fitted residual, β.

    ``enabled = false`` is the purely robust certificate (the parameter box is the whole
    model error, the default); ``enabled = true`` adds the band to every step of the
    certificates that take a model error: the plans the signed μ ∓ βσ (drift + half width), the
    one-step table |μ| + βσ.
    """

    # on by default: the shipped certificates cover the friction plant's residual with the band.
    # The friction is Barto, Sutton & Anderson's (1983) mu_c = 5e-4, mu_p = 2e-6: there the plans
    # certify invariance and a k-step decrease (c_0 = 0.858 c_n) in ~50 s.  Measured with larger
    # friction (README, GP section): mu_c = 0.01 / 0.002 / 5e-4 with mu_p = 5e-4 certify invariance
    # only (c_0 = c_n; boxes that straddle x_dot = 0 take both friction signs)
    enabled: bool = True
    plant: Literal["friction", "nominal"] = Field(
        "friction", description="true-plant variant the data comes from: friction = CartPole-v1 with cart "
        "(Coulomb) and pole (viscous) friction, Florian 2007 (shieldkit/CartPoleFriction-v0); nominal = "
        "CartPole-v1 itself")
    friction_cart: float = Field(5e-4, ge=0, le=0.1, description="cart (Coulomb) friction coefficient mu_c (plant = friction; Barto et al. 1983)")
    friction_pole: float = Field(2e-6, ge=0, le=0.01, description="pole (viscous) friction mu_p in N m s (plant = friction; Barto et al. 1983)")
    n_transitions: int = Field(3000, ge=50)
    continuous_transitions: int = Field(
        1000, ge=0, description="extra transitions on the continuous-force variant of the plant (forces "
        "clip(K x) + uniform noise over the whole force range), so the band has data at every force the "
        "continuous certificate's saturated law applies; collected only when certify.continuous (0 = none)")
    max_points: int = Field(400, ge=20)
    exploration: float = Field(0.2, ge=0, le=1, description="probability of the other action")
    zero_velocity_probes: float = Field(
        0.15, ge=0, lt=1, description="fraction of the transitions that are one-step probes from x_dot = 0 "
        "exactly (the feature sgn(x_dot) = 0 the band is also asserted at; safety/data.py)")
    beta_mode: Literal["fixed", "bonferroni", "union", "rkhs"] | None = Field(
        "rkhs", description="rkhs: uniform over every input (Chowdhury & Gopalan 2017), assumes RKHS norm "
        "<= rkhs_norm and R-sub-Gaussian noise; union: simultaneous at union_points points (Bayesian; not a "
        "box statement); bonferroni: pointwise; fixed: beta as given; None: fixed if beta is set, else "
        "bonferroni (safety/gp_beta.py)")
    beta: float | None = Field(None, gt=0, description="fixed beta (beta_mode = 'fixed')")
    confidence: float = Field(0.99, gt=0, lt=1)
    rkhs_norm: float | None = Field(
        10.0, ge=0, description="rkhs: the assumed bound B on each normalized output's RKHS norm under the "
        "fitted kernel (the fitted posterior means measure ~4 on the friction data)")
    noise_subgaussian: float | None = Field(
        None, gt=0, description="rkhs: the noise's sub-Gaussian constant R in normalized target units "
        "(None: the fitted noise std)")
    union_points: int | None = Field(None, ge=1, description="union: the number N of evaluation points")
    feature_index: tuple[int, ...] = Field(
        (2, 3, 4, 5), description="GP inputs, indices into [x, x_dot, theta, theta_dot, u] or 5 = sgn(x_dot) "
        "(safety/gp_features.py): the cart's Coulomb friction depends on x_dot only through its sign; without "
        "it the sign jump lands in the white noise, with x_dot itself the fit is a near-step whose box "
        "enclosure is ~100x the pointwise band")

    @field_validator("feature_index")
    @classmethod
    def _features(cls, v):
        if not v or len(set(v)) != len(v) or any(not 0 <= i <= 5 for i in v):
            raise ValueError(f"need distinct indices in 0..5 (x, x_dot, theta, theta_dot, u, sgn(x_dot)), got {list(v)}")
        return v

    @model_validator(mode="after")
    def _friction_only_on_the_friction_plant(self):
        for name in ("friction_cart", "friction_pole"):
            if self.plant != "friction" and name in self.model_fields_set and getattr(self, name) != 0:
                raise ValueError(f"{name} is set but plant = {self.plant!r}: friction needs plant = 'friction'")
        return self

    @model_validator(mode="after")
    def _beta_mode_parameters(self):
        mode = self.resolved_beta_mode()
        if mode == "fixed" and self.beta is None:
            raise ValueError("beta_mode = 'fixed' needs beta (the fixed band width)")
        if mode != "fixed" and self.beta is not None:
            raise ValueError(f"beta is set but beta_mode = {mode!r}: a fixed beta needs beta_mode = 'fixed'")
        if mode == "rkhs" and self.rkhs_norm is None:
            raise ValueError("beta_mode = 'rkhs' needs rkhs_norm (the assumed RKHS norm bound B)")
        if mode == "union" and self.union_points is None:
            raise ValueError("beta_mode = 'union' needs union_points (the certificate's evaluation points)")
        return self

    def resolved_beta_mode(self) -> str:
        if self.beta_mode is not None:
            return self.beta_mode
        return "fixed" if self.beta is not None else "bonferroni"

    def fit_kwargs(self) -> dict:
        """The :func:`shieldkit.safety.gp.fit_gp_band` keywords of this section (besides Z, G, seed)."""
        mode = self.resolved_beta_mode()
        return dict(feature_index=tuple(self.feature_index), beta=self.beta, confidence=self.confidence,
                    beta_mode=mode, max_points=self.max_points,
                    n_points=self.union_points if mode == "union" else None,
                    rkhs_norm=self.rkhs_norm if mode == "rkhs" else None,
                    noise_subgaussian=self.noise_subgaussian if mode == "rkhs" else None)

    def collect_kwargs(self) -> dict:
        """The :func:`shieldkit.safety.data.collect_model_errors` keywords of this section."""
        return dict(exploration=self.exploration, zero_velocity_probes=self.zero_velocity_probes)

    def variant(self, masspole: tuple[float, float], noise) -> dict:
        """The :func:`shieldkit.safety.variants.make_true_plant` mapping of the data's plant."""
        out = {"masspole": [float(m) for m in masspole], "noise": [float(n) for n in noise]}
        if self.plant == "friction":
            out.update(friction_cart=float(self.friction_cart), friction_pole=float(self.friction_pole))
        return out


class CertifyConfig(_Section):
    """Grid certification (DESIGN §7, §11)."""

    discrete_backup: Literal["plans", "table"] = Field(
        "plans",
        description="plans: per-cell open-loop backup plans (safety/plans.py); table: one-step "
        "constant-action table (empty on CartPole-v1 with sensor noise, DESIGN section 7)",
    )
    plan_horizon: int = Field(7, ge=1, le=10, description="longest backup plan (steps)")
    plan_cells: tuple[int, int, int, int] = (20, 20, 20, 20)
    plan_levels: tuple[float, ...] = Field((0.8, 0.7, 0.6), description="levels tried, x the constraint level")
    plan_split: int = Field(7, ge=0, le=8, description="start-set splitting rounds for cells without a plan (each round splits finer, on the cells still without one)")
    decrease_epsilon: float = Field(
        0.02, ge=0, lt=1, description="k-step decrease V(x_k) <= (1 - epsilon) V(x_0) that the plans certify "
        "outside the inner level c_0 (the smallest c_0 that holds is searched and reported)")
    decrease_c0: float | None = Field(
        None, ge=0, le=1, description="plan search: look deeper / split finer for cells whose plan needs "
        "c_0 above this fraction of c_n (None: every cell keeps its first returning plan)")
    decrease_levels: tuple[float, ...] = Field(
        (0.9, 0.85, 0.8, 0.75, 0.7), description="decrease phase after invariance: descending targets for c_0 (fractions of c_n); only "
        "the cells above a target are searched again; stops at the first target some cell misses (): no phase")
    decrease_search_split: int = Field(
        3, ge=0, le=6, description="decrease phase: finer start-set splits its plan search also tries")
    decrease_split: int = Field(
        2, ge=0, le=6, description="decrease phase: finer splits on which a plan's decrease figures are recomputed")
    # 8 gave the same c_0 on the default config at +33 % CPU (report_H3.md): plan_horizon by default
    decrease_horizon: int | None = Field(
        None, ge=1, le=10, description="decrease phase: depth of its plan search (>= plan_horizon; None: plan_horizon)")
    # 2.0: the default plans certify c_n = 0.2851 unchanged at s_max = 1.8, 1.9, 2.0 and 2.05 (the
    # reduced x bound 0.4 stays above V(c_n)'s x extent 0.298; c_cap binds only below 0.333)
    x_shift_max: float = Field(
        2.0, ge=0, lt=2.4, allow_inf_nan=False, description="x-sliding plan certificate: the plans keep "
        "|x| <= 2.4 - this, so V(c_n) shifted along x by any |s| <= this is certified, the shield holding s "
        "(safety/shield_shift.py); 0: the unshifted ellipsoid")
    layer: bool = Field(True, description="also certify the layer of cells around the x-sliding plan set: "
                        "plans from (xdot, theta, theta_dot) cells outside it into it (safety/plan_layer.py); "
                        "skipped without that set unless set here")
    layer_cells: tuple[int, int, int] = Field((40, 84, 80), description="layer grid cells over (xdot, theta, "
                                             "theta_dot) in the reference box's shadow [+-2.0, +-theta_max, +-2.0]")
    layer_horizon: int = Field(12, ge=1, le=16, description="longest layer plan (steps)")
    layer_beam: int = Field(8, ge=1, le=64, description="plan prefixes the layer search keeps per cell and depth")
    layer_levels: int = Field(32, ge=1, le=64, description="1: layer plans end in the core; k > 1: then plans "
                              "ending in the lower levels' cells, for the cells still without one (stops early "
                              "when a level adds none)")
    layer_steps: bool = Field(True, description="also certify one-step moves inside the layer T "
                              "(safety/layer_steps.py), so the agent may roam in K u T; false: T is a recovery "
                              "set only")
    cells: tuple[int, int, int, int] = (24, 24, 24, 24)
    refine: int = Field(1, ge=0, le=3)
    continuous: bool = Field(True, description="also certify the continuous-force saturated LMI law")
    continuous_cells: tuple[int, int, int, int] = (16, 16, 16, 16)
    backend: Literal["local", "ray"] = "local"
    workers: int = Field(2, ge=1)
    ray_address: str | None = None
    # 32768: the (chunk, samples, 4) float64 temporaries stay below malloc's mmap threshold
    # (bench/results/certify.json: 2.7x more cells per CPU-second than 65536)
    chunk_size: int = Field(32768, ge=256)

    @field_validator("decrease_levels")
    @classmethod
    def _decrease_levels(cls, v):
        if any(not 0 <= f <= 1 for f in v) or list(v) != sorted(v, reverse=True):
            raise ValueError(f"need descending fractions of c_n in [0, 1], got {list(v)}")
        return v

    @field_validator("plan_levels")
    @classmethod
    def _levels(cls, v):
        if not v or any(not 0 < f <= 1 for f in v):
            raise ValueError(f"need one or more fractions in (0, 1], got {list(v)}")
        return v

    @field_validator("layer_cells")
    @classmethod
    def _layer_cells(cls, v):
        if any(n < 1 or n > 1024 for n in v):
            raise ValueError(f"every entry must be between 1 and 1024 cells, got {list(v)}")
        return v

    @field_validator("cells", "continuous_cells", "plan_cells")
    @classmethod
    def _cells(cls, v):
        # two of the cells are a spare margin around the ellipsoid's bounding box
        if any(n < 4 or n > 512 for n in v):
            raise ValueError(f"every entry must be between 4 and 512 cells, got {list(v)}")
        return v


class FalsifyConfig(_Section):
    n_starts: int = Field(10_000, ge=1)
    horizon: int = Field(500, ge=1)


class RunConfig(_Section):
    """The whole job."""

    name: str = Field("cartpole", pattern=r"^[A-Za-z0-9_.-]+$")
    seed: int = 0
    plant: PlantConfig = PlantConfig()
    uncertainty: UncertaintyConfig = UncertaintyConfig()
    lmi: LMIConfig = LMIConfig()
    lqr: LQRConfig = LQRConfig()
    lyapunov: LyapunovConfig = LyapunovConfig()
    gp: GPConfig = GPConfig()
    certify: CertifyConfig = CertifyConfig()
    falsify: FalsifyConfig = FalsifyConfig()
    train: TrainConfig = TrainConfig()

    @model_validator(mode="after")
    def _sliding_needs_dynamics_free_of_x(self):
        # the x-sliding certificate rests on x entering no dynamics; a GP band fed x breaks that
        if self.certify.x_shift_max > 0 and self.gp.enabled and 0 in self.gp.feature_index:
            raise ValueError("certify.x_shift_max: the x-sliding certificate needs a model free of x, but the GP "
                             "band reads x (gp.feature_index holds 0); set certify.x_shift_max = 0 or drop x")
        return self

    @model_validator(mode="after")
    def _layer_needs_the_sliding_plans(self):
        # on by default: without the sliding set it is skipped; asked for by name, it is refused
        if "layer" not in self.certify.model_fields_set:
            return self
        if self.certify.layer and not (self.certify.discrete_backup == "plans" and self.certify.x_shift_max > 0):
            raise ValueError("certify.layer: the recovery layer enters the x-sliding plan set; it needs "
                             "certify.discrete_backup = 'plans' and certify.x_shift_max > 0")
        return self


def _format_errors(err: ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown field (typo?)"
        lines.append(f"  {loc}: {msg}")
    return f"invalid configuration {source}:\n" + "\n".join(lines)


def parse_config(data: dict, source: str = "<dict>") -> RunConfig:
    """Validate a config mapping; raise :class:`ConfigError` naming each bad field."""
    try:
        return RunConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source)) from None


def load_config(path: str | Path | None) -> RunConfig:
    """Read and validate a TOML config; ``None`` gives the built-in defaults."""
    if path is None:
        return RunConfig()
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"config {p} is not valid TOML: {err}") from None
    return parse_config(data, source=str(p))
