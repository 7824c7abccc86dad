"""``REPORT/summary.json``: the pydantic schema of every number in a verification report.

The models are strict (unknown fields refused) and round-trip: ``VerifySummary.
model_validate_json(path.read_text())`` equals the summary that was written.
``VerifyConfig`` is the ``[verify]`` table of a TOML config (``shieldkit verify --config``).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

SUMMARY_VERSION = 1


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VerifyConfig(_M):
    """Knobs of ``shieldkit verify`` (``quick`` overrides the expensive ones)."""

    depth: int = Field(4, ge=0, le=12, description="branch-and-bound splits per undecided cell")
    inflate_noise_check: bool = Field(True, description="also run the check on δ-inflated cells")
    episodes: int = Field(100, ge=1, le=100_000, description="Monte Carlo episodes per sweep point")
    horizon: int = Field(500, ge=1, le=10_000)
    noise_levels: list[float] = Field(default_factory=lambda: [0.0, 0.5, 1.0, 2.0, 3.0])
    masspoles: list[float] | None = None
    lengths: list[float] | None = None
    falsify_popsize: int = Field(8, ge=2, le=100)
    falsify_maxiter: int = Field(15, ge=1, le=1000)
    falsify_horizon: int = Field(500, ge=1, le=10_000)
    attribution_states: int = Field(4000, ge=10, le=1_000_000)


class CertificateInfo(_M):
    path: str
    backup_kind: str
    c_n: float
    c_0: float
    grid_shape: list[int]
    grid_transform: bool
    cells: int
    certified_cells: int
    noise_bound: list[float]
    uncertainty: dict[str, list[float]]
    assumption: str
    beta: float | None
    confidence: float | None
    volume_share_of_reference_box: float
    manifest_integrity: str | None
    array_sha256: dict[str, str]
    toolkit_version: str


class PolicyInfo(_M):
    source: str
    kind: str
    obs_dim: int
    n_actions: int
    layers: list[list[int]]
    activation: str


class FailingCell(_M):
    cell: int
    center: list[float]
    V_center: float
    possible: list[int]
    admissible: list[int]
    proved: bool
    volume_share: float


class CheckSummary(_M):
    method: str
    depth: int
    inflate_noise: bool
    cells: int
    certified_cells: int
    flagged_cells: int
    plan_only_cells: int
    certified_share: float
    flagged_share: float
    plan_share: float
    exact_cells: float
    invariant_level: float | None
    invariant_level_ratio: float | None
    invariant_reason: str
    failing_at_cn: int
    failing_cells: list[FailingCell]
    seconds: float


class RobustRow(_M):
    """One sweep point × shield setting of the Monte Carlo (verify.robustness)."""

    kind: str
    value: float
    in_box: bool
    shielded: bool
    n: int
    successes: int
    terminations: int
    success_rate: float
    wilson_lo: float
    wilson_hi: float
    cp_lo: float
    cp_hi: float
    mean_length: float
    intervention_rate: float


class WorstCaseModel(_M):
    """The worst case an adversarial search found (verify.adversarial); score > 1 = counterexample."""

    target: str
    score: float
    terminated: bool
    length: int
    max_v_ratio: float
    start: list[float]
    masspole: float
    noise_segments: list[list[float]]
    segment: int
    length_m: float
    evaluations: int
    seconds: float


class AttributionModel(_M):
    names: list[str]
    phi: list[float]
    raw: list[float]
    n_states: int


class Timing(_M):
    load_s: float
    check_s: float
    robustness_s: float
    falsify_s: float
    attribution_s: float
    figures_s: float
    total_s: float


class VerifySummary(_M):
    summary_version: int = SUMMARY_VERSION
    toolkit_version: str
    seed: int
    quick: bool
    config: VerifyConfig
    certificate: CertificateInfo
    policy: PolicyInfo
    check: CheckSummary
    check_inflated: CheckSummary | None
    robustness: list[RobustRow]
    falsification: list[WorstCaseModel]
    attribution: AttributionModel | None
    timing: Timing
