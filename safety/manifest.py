"""The artifact manifest (format v1): pydantic models, JSON Schema, array hashes and the
integrity digest. ``docs/artifact.md`` documents every field; :mod:`shieldkit.safety.artifact`
writes and reads artifacts with it."""

from __future__ import annotations

import hashlib
import json
import os
from importlib.resources import files
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, JsonValue, ValidationError, field_validator

SCHEMA_VERSION = 1
MANIFEST_FILE = "manifest.json"
ARRAYS_FILE = "arrays.npz"
#: the packaged manifest schema (importlib.resources: valid in a wheel as in the repository)
SCHEMA_PATH = Path(str(files("shieldkit").joinpath("schema", "manifest.schema.json")))

# dtype kinds allowed in arrays.npz: bool, signed/unsigned int, float.  Never objects.
_ALLOWED_KINDS = frozenset("biuf")


def _toolkit_version() -> str:
    try:
        from shieldkit import __version__

        return str(__version__)
    except Exception:  # pragma: no cover - namespace always importable in the repo
        return "unknown"


# --------------------------------------------------------------------------- manifest


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ArrayInfo(_Strict):
    """Integrity record of one array in ``arrays.npz``."""

    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256 over dtype|shape|bytes")
    shape: list[int] = Field(description="array shape")
    dtype: str = Field(description="numpy dtype string, e.g. '<f8', '|i1'")


class PlantSpec(_Strict):
    name: str = Field(description="plant identifier, e.g. 'cartpole'")
    parameters: dict[str, float] = Field(
        description="nominal physical parameters (cart-pole: gravity, masscart, masspole, "
        "length, force_mag, tau, x_threshold, theta_threshold)"
    )
    state_names: list[str] = Field(default_factory=lambda: ["x", "x_dot", "theta", "theta_dot"])


class ControllerSpec(_Strict):
    """IT2 controller u = Σ_j m_j(z) G_j x, memberships piecewise linear in one premise z.

    m_j(z) ∝ ν·lower_j(z) + (1 − ν)·upper_j(z), normalized to sum 1, with lower/upper
    linearly interpolated between the breakpoints (held constant outside them).
    """

    premise_index: int | None = Field(None, description="state index of the premise variable z")
    gains: str | None = Field(None, description="array name of the gains G (c, m, n)")
    breakpoints: str | None = Field(None, description="array name of the breakpoints (k,)")
    lower: str | None = Field(None, description="array name of lower memberships (c, k)")
    upper: str | None = Field(None, description="array name of upper memberships (c, k)")
    lower_weight: float = Field(0.5, ge=0.0, le=1.0, description="ν of the blend")


class BackupSpec(_Strict):
    kind: Literal["it2-lmi", "lqr", "table", "plan-table"] = Field(
        description="it2-lmi: blended IT2 gains; lqr: u = K x; table: per-cell action table "
        "(cell_backup) with u = K x where a cell has none; plan-table: per-cell open-loop backup "
        "plans (cell_plan, cell_plan_length), executed to their end once started"
    )
    gain: str = Field("K", description="array name of the linear gain K (m, n), u = K x")
    table: str | None = Field(None, description="array name of the per-cell action table")
    plan_horizon: int | None = Field(None, ge=1, le=10, description="plan-table: longest plan H (actions)")
    action_map: dict[str, float] | None = Field(
        None, description="discrete: force per action index, e.g. {'0': -10.0, '1': 10.0}"
    )
    design: dict[str, JsonValue] = Field(
        default_factory=dict, description="how the backup and P were chosen (weights, search)"
    )


class SafeSetSpec(_Strict):
    """The set the certificate keeps the true state in (absent: the ellipsoid V(x) ≤ c_n).

    ``cells``: a fibered cell set (docs/artifact.md): cells of a grid over every state axis but
    ``fiber_axis``, each carrying an exact interval of that axis (arrays ``cells_*``).
    """

    kind: Literal["ellipsoid", "cells"] = "ellipsoid"
    fiber_axis: int = Field(0, ge=0, description="cells: the state axis kept exact (0 = cart position x)")
    radius: list[int] = Field(default_factory=list, description="cells: measurement radius in cells per grid axis")
    fiber_eps: float = Field(0.0, ge=0, description="cells: bound on |x̂ − x| along the fiber axis")
    certificate: dict[str, JsonValue] = Field(default_factory=dict, description="cells: statistics")


class ActionSpaceSpec(_Strict):
    kind: Literal["discrete", "continuous"]
    n: int | None = Field(None, ge=1, description="discrete: number of actions")
    low: list[float] | None = Field(None, description="continuous: lower bounds (m,)")
    high: list[float] | None = Field(None, description="continuous: upper bounds (m,)")


class GridSpec(_Strict):
    """Certification grid.  With ``transform`` the cells live in y = T x, T the array
    ``grid_transform`` (n, n); lo/hi/spacing are then in y coordinates."""

    lo: list[float]
    hi: list[float]
    shape: list[int]
    spacing: list[float]
    transform: bool = Field(False, description="cells are in y = T x, T = array 'grid_transform'")


class SolverSpec(_Strict):
    name: str = Field(description="e.g. 'clarabel', 'python-control care'")
    status: str = Field(description="solver status as reported")
    recheck_margins: dict[str, float] = Field(
        default_factory=dict, description="independent numpy re-check margins (min eigenvalues…)"
    )
    details: dict[str, JsonValue] = Field(default_factory=dict)


class Manifest(_Strict):
    """manifest.json of an artifact, schema version 1."""

    schema_version: Literal[1]
    toolkit_version: str
    created: str | None = Field(None, description="ISO timestamp; excluded from determinism")
    plant: PlantSpec
    uncertainty: dict[str, tuple[float, float]] = Field(
        default_factory=dict, description="certified parameter intervals, e.g. masspole: [lo, hi]"
    )
    noise_bound: list[float] = Field(description="sensor-noise bound δ per state (abs)")
    ts_model: dict[str, JsonValue] = Field(default_factory=dict, description="T-S model spec")
    controller: ControllerSpec = Field(default_factory=ControllerSpec)
    backup: BackupSpec
    action_space: ActionSpaceSpec
    P: str = Field("P", description="array name of the Lyapunov matrix, V = xᵀPx")
    c_n: float = Field(description="certified level: the safe set is V(x) ≤ c_n")
    c_0: float = Field(description="inner level: decrease holds on c_0 < V ≤ c_n")
    decrease_margin: float | None = Field(
        None, description="L_Δv·τ; continuous decrease mode requires V(x⁺) ≤ V(x) − this"
    )
    grid: GridSpec
    safe_set: SafeSetSpec | None = Field(None, description="absent: the ellipsoid V(x) <= c_n")
    lipschitz: dict[str, float] = Field(default_factory=dict)
    beta: float | None = None
    confidence: float | None = None
    gp_hyperparameters: dict[str, JsonValue] = Field(default_factory=dict)
    # fields added after schema v1 shipped; at their defaults they are left out of the digest,
    # so artifacts written before them keep verifying (see _OPTIONAL_DEFAULTS)
    reset_box: float = Field(
        0.0, ge=0, description="half width r of the env's reset box R = [-r, r]^n, certified as an extra "
        "start set: a decision at an episode's first step may start from R (0: none)")
    plans_x_shift_max: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="x-sliding plan certificate: V(c_n) + s e_1 is certified for "
        "every |s| <= this, the shield holding s per row (safety/shield_shift.py); 0: none")
    decrease_epsilon: float | None = Field(
        None, description="k-step decrease: every plan from c_0 < V(x_0) <= c_n ends with "
        "V(x_k) <= (1 - epsilon) V(x_0) (None: not certified)")
    assumption: dict[str, JsonValue] = Field(
        default_factory=dict, description="under which assumption the certificate holds: "
        "{'kind': 'robust' | 'gp', 'statement': str, 'worst_case': [...], 'probabilistic': [...]}")
    plant_variant: dict[str, JsonValue] = Field(
        default_factory=dict, description="the true-plant variant the model-error data came from, "
        "e.g. {'friction_cart': 0.05, 'friction_pole': 0.002}")
    solver: SolverSpec
    certificate: dict[str, JsonValue] = Field(
        default_factory=dict, description="certification statistics (cells, failures, margins)"
    )
    arrays: dict[str, ArrayInfo]
    integrity: str | None = Field(
        None,
        pattern=r"^[0-9a-f]{64}$",
        description="SHA-256 of the canonical manifest JSON without `integrity` and `created` "
        "(with the array hashes, this binds c_n, intervals and every other number to the arrays)",
    )

    @field_validator("noise_bound")
    @classmethod
    def _nonneg(cls, v):
        if any(d < 0 for d in v):
            raise ValueError("every entry must be >= 0")
        return v

    @field_validator("uncertainty")
    @classmethod
    def _intervals(cls, v):
        for k, (lo, hi) in v.items():
            if lo > hi:
                raise ValueError(f"{k}: interval lower bound {lo} > upper bound {hi}")
        return v


def manifest_json_schema() -> dict:
    """The JSON Schema of :class:`Manifest` (what ``shieldkit/schema`` commits)."""
    return Manifest.model_json_schema()


def write_manifest_schema(path: str | os.PathLike | None = None) -> Path:
    """Write the manifest JSON Schema (default: the committed ``shieldkit/schema`` file)."""
    p = Path(path) if path is not None else SCHEMA_PATH
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(manifest_json_schema(), indent=2, sort_keys=True) + "\n")
    return p


# --------------------------------------------------------------------------- hashing


def array_sha256(a: np.ndarray) -> str:
    """SHA-256 over the dtype string, the shape and the exact C-order bytes of ``a``."""
    a = np.asarray(a)
    h = hashlib.sha256()
    h.update(f"{a.dtype.str}|{','.join(map(str, a.shape))}|".encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _validation_message(exc: ValidationError, root: str = "manifest") -> str:
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"]
        msg = msg[:1].lower() + msg[1:]
        parts.append(f"{root}.{loc}: {msg}" if loc else f"{root}: {msg}")
    more = len(exc.errors()) - 5
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


#: fields added after v1 shipped, with the value at which they are left out of the digest
_OPTIONAL_DEFAULTS: dict[str, object] = {"reset_box": 0.0, "decrease_epsilon": None, "assumption": {},
                                         "plant_variant": {}, "plans_x_shift_max": 0.0}


def manifest_digest(manifest: Manifest) -> str:
    """SHA-256 of the canonical JSON of ``manifest`` without ``integrity`` and ``created``."""
    skip = {"integrity", "created"} | ({"safe_set"} if manifest.safe_set is None else set())
    skip |= {k for k, default in _OPTIONAL_DEFAULTS.items() if getattr(manifest, k) == default}
    body = manifest.model_dump(mode="json", exclude=skip)  # an absent safe_set: as before the field
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


