"""Artifact format v1: the one contract between the offline stages and the online loop.

An artifact is a directory holding two files:

* ``manifest.json`` — a :class:`Manifest` (pydantic v2, JSON Schema in
  ``shieldkit/schema/manifest.schema.json``);
* ``arrays.npz`` — plain numeric numpy arrays (never object arrays, loaded with
  ``allow_pickle=False``), each listed in ``manifest.arrays`` with its SHA-256,
  shape and dtype.

:func:`write_artifact` writes both atomically (a temporary directory renamed into
place); :func:`read_artifact` validates everything and returns an :class:`Artifact`,
or raises :class:`~shieldkit.synthesis.errors.ArtifactError` whose message names the
field or array at fault.  The format is documented in ``docs/artifact.md``.

Hash of an array ``a`` (what ``ArrayInfo.sha256`` holds)::

    sha256( f"{a.dtype.str}|{','.join(map(str, a.shape))}|".encode()
            + np.ascontiguousarray(a).tobytes() )
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib.resources import files
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, JsonValue, ValidationError, field_validator

from shieldkit.safety.bits import pack_admissible, unpack_admissible  # noqa: F401  (pack_admissible: re-exported)
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ArtifactError, ConfigError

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


def _check_plain(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in _ALLOWED_KINDS or a.dtype.fields is not None:
        raise ArtifactError(
            f"array '{name}': dtype {a.dtype} is not allowed (only bool/int/uint/float; "
            "object arrays would need pickle and are refused)"
        )
    return np.ascontiguousarray(a)


# --------------------------------------------------------------------------- writing


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _validation_message(exc: ValidationError, root: str = "manifest") -> str:
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"]
        msg = msg[:1].lower() + msg[1:]
        parts.append(f"{root}.{loc}: {msg}" if loc else f"{root}: {msg}")
    more = len(exc.errors()) - 5
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


def manifest_digest(manifest: Manifest) -> str:
    """SHA-256 of the canonical JSON of ``manifest`` without ``integrity`` and ``created``."""
    skip = {"integrity", "created"} | ({"safe_set"} if manifest.safe_set is None else set())
    body = manifest.model_dump(mode="json", exclude=skip)  # an absent safe_set: as before the field
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def build_manifest(arrays: Mapping[str, np.ndarray], **fields: Any) -> Manifest:
    """Validate ``fields`` into a :class:`Manifest`, filling derived fields from ``arrays``.

    Derived when absent: ``schema_version``, ``toolkit_version``, ``grid`` (from the
    ``grid_*`` arrays), ``noise_bound`` (from the ``noise_bound`` array), ``arrays``
    (hashes).  Passed values are checked against the arrays by :func:`validate_artifact`.
    """
    fields = dict(fields)
    if "arrays" in fields:
        raise ArtifactError("manifest.arrays: computed by write_artifact, do not pass it")
    fields.setdefault("schema_version", SCHEMA_VERSION)
    fields.setdefault("toolkit_version", _toolkit_version())
    if "grid" not in fields and all(f"grid_{k}" in arrays for k in ("lo", "hi", "shape")):
        g = Grid.from_arrays(arrays)
        fields["grid"] = dict(
            lo=g.lo.tolist(), hi=g.hi.tolist(), shape=g.shape.tolist(), spacing=g.spacing.tolist(),
            transform="grid_transform" in arrays,
        )
    if "noise_bound" not in fields and "noise_bound" in arrays:
        fields["noise_bound"] = np.asarray(arrays["noise_bound"], float).tolist()
    fields["arrays"] = {
        name: dict(sha256=array_sha256(a), shape=list(a.shape), dtype=a.dtype.str)
        for name, a in arrays.items()
    }
    fields.pop("integrity", None)  # always recomputed (a re-written manifest gets a fresh digest)
    try:
        manifest = Manifest.model_validate(fields)
    except ValidationError as exc:
        raise ArtifactError(_validation_message(exc)) from None
    return manifest.model_copy(update={"integrity": manifest_digest(manifest)})


def write_artifact(
    directory: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    *,
    created: str | bool | None = True,
    **fields: Any,
) -> Path:
    """Write an artifact directory (``manifest.json`` + ``arrays.npz``) atomically.

    Args:
        directory: target directory; replaced as a whole if it exists.
        arrays: name → numeric numpy array (object/structured dtypes are refused).
        created: ``True`` stamps the current UTC time, a string is used as is,
            ``None``/``False`` leaves it out (byte-identical manifests).
        fields: every other :class:`Manifest` field (``plant``, ``backup``,
            ``action_space``, ``c_n``, ``c_0``, ``solver``, …).

    The artifact is validated exactly as :func:`read_artifact` would (so an artifact
    that cannot be read is never written).  Files go to a temporary sibling
    directory first, are fsynced, and the directory is renamed into place: a crash
    leaves either the old artifact, the new one, or none, never a mix.

    Returns:
        the artifact directory.
    """
    target = Path(directory)
    arrs = {str(k): _check_plain(str(k), v) for k, v in arrays.items()}
    if created is True:
        fields["created"] = datetime.now(UTC).isoformat(timespec="seconds")
    elif isinstance(created, str):
        fields["created"] = created
    manifest = build_manifest(arrs, **fields)
    validate_artifact(manifest, arrs)  # refuse to write what we would refuse to read

    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        with open(tmp / ARRAYS_FILE, "wb") as fh:
            np.savez(fh, **arrs)
            fh.flush()
            os.fsync(fh.fileno())
        text = json.dumps(manifest.model_dump(mode="json"), indent=2, sort_keys=True, allow_nan=False)
        with open(tmp / MANIFEST_FILE, "w") as fh:
            fh.write(text + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.rmdir(old)
            os.rename(target, old)
        os.rename(tmp, target)
        _fsync_dir(target.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


# --------------------------------------------------------------------------- reading


def _load_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            out = {}
            for name in npz.files:
                try:
                    out[name] = npz[name]
                except ValueError as exc:  # object arrays need pickle
                    msg = str(exc)
                    if "pickle" in msg:
                        raise ArtifactError(
                            f"array '{name}': cannot be loaded without pickle ({msg}); refused"
                        ) from None
                    raise ArtifactError(f"array '{name}': unreadable ({msg})") from None
                except (OSError, zipfile.BadZipFile, EOFError) as exc:  # CRC errors, truncation
                    raise ArtifactError(f"array '{name}': corrupted ({exc})") from None
            return out
    except ArtifactError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ArtifactError(f"{ARRAYS_FILE}: unreadable ({exc})") from None


def _require(manifest: Manifest, arrays: Mapping[str, np.ndarray], name: str, why: str):
    if name not in arrays:
        raise ArtifactError(f"manifest.arrays: required array '{name}' is missing ({why})")
    return arrays[name]


def _expect_shape(name: str, a: np.ndarray, shape: tuple, kinds: str = "biuf") -> None:
    if a.shape != tuple(shape):
        raise ArtifactError(f"array '{name}': shape {a.shape}, expected {tuple(shape)}")
    if a.dtype.kind not in kinds:
        raise ArtifactError(f"array '{name}': dtype {a.dtype}, expected kind in '{kinds}'")


def validate_artifact(manifest: Manifest, arrays: Mapping[str, np.ndarray]) -> None:
    """Integrity and sanity checks shared by the writer and the reader."""
    listed, present = set(manifest.arrays), set(arrays)
    for name in sorted(present - listed):
        raise ArtifactError(f"array '{name}': present in {ARRAYS_FILE} but not listed in manifest.arrays")
    for name in sorted(listed - present):
        raise ArtifactError(f"array '{name}': listed in manifest.arrays but missing from {ARRAYS_FILE}")
    for name, info in manifest.arrays.items():
        a = arrays[name]
        if a.dtype.kind not in _ALLOWED_KINDS or a.dtype.fields is not None:
            raise ArtifactError(f"array '{name}': dtype {a.dtype} not allowed")
        if list(a.shape) != info.shape:
            raise ArtifactError(f"array '{name}': shape {list(a.shape)} != manifest {info.shape}")
        if a.dtype.str != info.dtype:
            raise ArtifactError(f"array '{name}': dtype {a.dtype.str} != manifest {info.dtype}")
        if array_sha256(a) != info.sha256:
            raise ArtifactError(f"array '{name}': SHA-256 mismatch (tampered or corrupted)")

    # ---- grid
    for k in ("lo", "hi", "shape"):
        _require(manifest, arrays, f"grid_{k}", "the certification grid")
    try:
        grid = Grid.from_arrays(arrays)
    except ConfigError as exc:
        raise ArtifactError(f"arrays grid_*: {exc}") from None
    n = grid.dim
    if arrays["grid_shape"].dtype.kind not in "iu":
        raise ArtifactError("array 'grid_shape': must be an integer array")
    g = manifest.grid
    if g.shape != grid.shape.tolist():
        raise ArtifactError(f"manifest.grid.shape {g.shape} != array grid_shape {grid.shape.tolist()}")
    for key, val in (("lo", grid.lo), ("hi", grid.hi), ("spacing", grid.spacing)):
        mv = np.asarray(getattr(g, key), float)
        if mv.shape != val.shape or not np.allclose(mv, val, rtol=1e-12, atol=0.0):
            raise ArtifactError(f"manifest.grid.{key} {mv.tolist()} != grid arrays {val.tolist()}")
    cells = grid.n_cells
    has_t = "grid_transform" in arrays
    if g.transform != has_t:
        raise ArtifactError(
            f"manifest.grid.transform is {g.transform} but array 'grid_transform' is "
            f"{'present' if has_t else 'absent'}"
        )
    if has_t:
        T = arrays["grid_transform"]
        _expect_shape("grid_transform", T, (n, n), "f")
        if not np.all(np.isfinite(T)) or abs(float(np.linalg.det(T))) < 1e-12:
            raise ArtifactError("array 'grid_transform': must be a finite invertible matrix")
    if len(manifest.plant.state_names) != n:
        raise ArtifactError(
            f"manifest.plant.state_names: {len(manifest.plant.state_names)} names for a {n}-d grid"
        )

    # ---- noise bound
    nb = _require(manifest, arrays, "noise_bound", "the sensor-noise bound δ")
    _expect_shape("noise_bound", nb, (n,), "f")
    if len(manifest.noise_bound) != n or not np.array_equal(
        np.asarray(manifest.noise_bound, float), nb.astype(float)
    ):
        raise ArtifactError(
            f"manifest.noise_bound {manifest.noise_bound} != array noise_bound {nb.tolist()}"
        )

    # ---- Lyapunov function
    P = _require(manifest, arrays, manifest.P, "the Lyapunov matrix (manifest.P)")
    _expect_shape(manifest.P, P, (n, n), "f")
    if not np.all(np.isfinite(P)):
        raise ArtifactError(f"array '{manifest.P}': P has non-finite entries")
    if not np.allclose(P, P.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(P).max()))):
        raise ArtifactError(f"array '{manifest.P}': P is not symmetric")
    if float(np.linalg.eigvalsh((P + P.T) / 2).min()) <= 0:
        raise ArtifactError(f"array '{manifest.P}': P is not positive definite")
    if not manifest.c_n >= 0:
        raise ArtifactError(f"manifest.c_n: must be >= 0, got {manifest.c_n}")
    if not 0 <= manifest.c_0 <= manifest.c_n:
        raise ArtifactError(f"manifest.c_0: need 0 <= c_0 <= c_n, got c_0={manifest.c_0}, c_n={manifest.c_n}")

    # ---- action space and backup
    asp, bk = manifest.action_space, manifest.backup
    if asp.kind == "discrete":
        if asp.n is None:
            raise ArtifactError("manifest.action_space.n: required for a discrete action space")
        m = 1
        k = asp.n
        if bk.action_map is None:
            raise ArtifactError("manifest.backup.action_map: required for a discrete action space")
        if sorted(bk.action_map) != [str(i) for i in range(k)]:
            raise ArtifactError(
                f"manifest.backup.action_map: keys must be '0'..'{k - 1}', got {sorted(bk.action_map)}"
            )
        if k > 8:
            raise ArtifactError(f"manifest.action_space.n: at most 8 actions (uint8 bit tables), got {k}")
    else:
        if asp.low is None or asp.high is None or len(asp.low) != len(asp.high) or not asp.low:
            raise ArtifactError("manifest.action_space.low/high: required, same non-zero length")
        if any(lo > hi for lo, hi in zip(asp.low, asp.high, strict=True)):
            raise ArtifactError("manifest.action_space.low: exceeds high")
        m = len(asp.low)
        if bk.kind == "table":
            raise ArtifactError("manifest.backup.kind: 'table' needs a discrete action space")
    K = _require(manifest, arrays, bk.gain, "the linear backup gain (manifest.backup.gain)")
    _expect_shape(bk.gain, K, (m, n), "f")
    if not np.all(np.isfinite(K)):
        raise ArtifactError(f"array '{bk.gain}': non-finite gain")

    if asp.kind == "discrete":
        table = bk.table or "cell_backup"
        tb = _require(manifest, arrays, table, "the per-cell backup action table")
        _expect_shape(table, tb, (cells,), "i")
        if tb.size and (tb.min() < -1 or tb.max() >= k):
            raise ArtifactError(f"array '{table}': actions must lie in -1..{k - 1}")
        adm = _require(manifest, arrays, "cell_admissible", "the invariance admissibility bits")
        for name in ("cell_admissible", "cell_admissible_decrease"):
            if name in arrays:
                a = arrays[name]
                _expect_shape(name, a, (cells,), "u")
                if a.size and int(a.max()) >= (1 << k):
                    raise ArtifactError(f"array '{name}': bits beyond action {k - 1} are set")
        cert = tb >= 0
        if bk.kind == "plan-table":
            _validate_plans(bk, arrays, tb, cells, k)
        elif np.any(cert) and np.any(((adm[cert].astype(np.int64) >> tb[cert].astype(np.int64)) & 1) == 0):
            bad = int(np.flatnonzero(cert)[np.flatnonzero(
                ((adm[cert].astype(np.int64) >> tb[cert].astype(np.int64)) & 1) == 0)[0]])
            raise ArtifactError(
                f"array '{table}': cell {bad} has backup action {int(tb[bad])} whose bit is not set in "
                "cell_admissible (the certified backup must be admissible)"
            )
        if "cell_upper_next_v" in arrays:
            _expect_shape("cell_upper_next_v", arrays["cell_upper_next_v"], (cells, k), "f")
    else:
        rad = _require(manifest, arrays, "cell_radius", "the per-cell error radius")
        _expect_shape("cell_radius", rad, (cells,), "f")
        if np.any(rad < 0):
            raise ArtifactError("array 'cell_radius': negative radius")
        if manifest.plant.name != "cartpole":
            raise ArtifactError(
                f"manifest.plant.name: continuous projection supports 'cartpole', got "
                f"'{manifest.plant.name}'"
            )

    if manifest.safe_set is not None and manifest.safe_set.kind == "cells":
        _cell_set(manifest, arrays)

    if bk.kind == "it2-lmi":
        c = manifest.controller
        for fld in ("gains", "breakpoints", "lower", "upper", "premise_index"):
            if getattr(c, fld) is None:
                raise ArtifactError(f"manifest.controller.{fld}: required for an it2-lmi backup")
        G = _require(manifest, arrays, c.gains, "IT2 gains")
        bp = _require(manifest, arrays, c.breakpoints, "controller breakpoints")
        lw = _require(manifest, arrays, c.lower, "lower memberships")
        up = _require(manifest, arrays, c.upper, "upper memberships")
        if G.ndim != 3 or G.shape[1:] != (m, n):
            raise ArtifactError(f"array '{c.gains}': shape {G.shape}, expected (c, {m}, {n})")
        nc = G.shape[0]
        if bp.ndim != 1 or bp.size < 1 or np.any(np.diff(bp) <= 0):
            raise ArtifactError(f"array '{c.breakpoints}': must be 1-d and strictly increasing")
        for nm, a in ((c.lower, lw), (c.upper, up)):
            _expect_shape(nm, a, (nc, bp.size), "f")
        if np.any(lw > up + 1e-12) or np.any(lw < 0):
            raise ArtifactError(f"array '{c.lower}': need 0 <= lower <= upper")
        if np.any(up.sum(axis=0) <= 0):
            raise ArtifactError(f"array '{c.upper}': memberships vanish at some breakpoint")
        if not 0 <= c.premise_index < n:
            raise ArtifactError(f"manifest.controller.premise_index: must be in 0..{n - 1}")


def _validate_plans(bk: BackupSpec, arrays: Mapping[str, np.ndarray], tb: np.ndarray, cells: int, k: int) -> None:
    """plan-table: cell_plan (cells, H) int, −1 padded after cell_plan_length actions; the table
    action is the plan's first action; a cell has a plan iff it has a table action."""
    if bk.plan_horizon is None:
        raise ArtifactError("manifest.backup.plan_horizon: required for a plan-table backup")
    H = bk.plan_horizon
    plan = _require(None, arrays, "cell_plan", "the per-cell backup plans")
    length = _require(None, arrays, "cell_plan_length", "the per-cell plan lengths")
    _expect_shape("cell_plan", plan, (cells, H), "i")
    _expect_shape("cell_plan_length", length, (cells,), "i")
    L = length.astype(np.int64)
    if L.size and (L.min() < 0 or L.max() > H):
        raise ArtifactError(f"array 'cell_plan_length': lengths must lie in 0..{H}")
    inside = np.arange(H)[None, :] < L[:, None]
    p = plan.astype(np.int64)
    if np.any(inside & ((p < 0) | (p >= k))) or np.any(~inside & (p != -1)):
        raise ArtifactError(
            f"array 'cell_plan': actions must lie in 0..{k - 1} within the plan length and be -1 after it")
    has = L > 0
    if "cell_plan_margin" in arrays:
        _expect_shape("cell_plan_margin", arrays["cell_plan_margin"], (cells,), "f")
        if np.any(arrays["cell_plan_margin"][has] < 0):
            raise ArtifactError("array 'cell_plan_margin': a certified plan has a negative margin")
    if np.any(has != (tb >= 0)) or np.any(tb[has] != p[has, 0]):
        raise ArtifactError("array 'cell_backup': must be the first plan action where a plan exists, -1 elsewhere")


def _cell_set(manifest: Manifest, arrays: Mapping[str, np.ndarray]):
    """Validate and build the fibered cell set of a ``safe_set.kind = "cells"`` artifact."""
    from shieldkit.safety.cells_fibered import fiber_set_from_arrays

    ss = manifest.safe_set
    if manifest.action_space.kind != "discrete":
        raise ArtifactError("manifest.safe_set.kind: 'cells' needs a discrete action space")
    return fiber_set_from_arrays(
        arrays, manifest.noise_bound, ss.fiber_axis, ss.radius, ss.fiber_eps, int(manifest.action_space.n),
        float(manifest.plant.parameters.get("x_threshold", 2.4)), ArtifactError)


def read_artifact(directory: str | os.PathLike) -> Artifact:
    """Load and fully validate an artifact directory; raise ArtifactError naming the fault."""
    d = Path(directory)
    mpath, apath = d / MANIFEST_FILE, d / ARRAYS_FILE
    if not d.is_dir():
        raise ArtifactError(f"artifact directory '{d}' does not exist")
    for p in (mpath, apath):
        if not p.is_file():
            raise ArtifactError(f"{p.name}: missing in artifact '{d}'")
    try:
        raw = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{MANIFEST_FILE}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise ArtifactError(f"{MANIFEST_FILE}: must hold a JSON object")
    if "schema_version" not in raw:
        raise ArtifactError("manifest.schema_version: field required")
    if raw["schema_version"] != SCHEMA_VERSION:
        raise ArtifactError(
            f"manifest.schema_version: unsupported schema_version {raw['schema_version']!r}; "
            f"this toolkit reads {SCHEMA_VERSION}"
        )
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as exc:
        raise ArtifactError(_validation_message(exc)) from None
    arrays = _load_arrays(apath)
    validate_artifact(manifest, arrays)
    if manifest.integrity is None:
        raise ArtifactError("manifest.integrity: field required (the manifest's own SHA-256)")
    if manifest_digest(manifest) != manifest.integrity:
        raise ArtifactError(
            "manifest.integrity: the manifest's numbers (c_n, intervals, noise bound, plant, …) "
            "no longer match the digest written with them: the manifest was edited"
        )
    return Artifact(manifest, arrays, path=d)


# --------------------------------------------------------------------------- artifact


class BackupAction(NamedTuple):
    """Backup decision on a batch: ``action`` (N,) int or (N, m) float, ``fallback`` (N,) bool
    (True where the linear law was used because the cell has no certified action)."""

    action: np.ndarray
    fallback: np.ndarray


class Artifact:
    """A validated artifact.  Arrays are read-only numpy arrays."""

    def __init__(self, manifest: Manifest, arrays: Mapping[str, np.ndarray], path: Path | None = None):
        self.manifest = manifest
        self.path = path
        frozen = {}
        for name, a in arrays.items():
            a = np.array(a, copy=True)
            a.setflags(write=False)
            frozen[name] = a
        self.arrays: Mapping[str, np.ndarray] = MappingProxyType(frozen)
        self.grid = Grid.from_arrays(frozen)
        self.transform = frozen.get("grid_transform")  # cells in y = T x, or None
        self.P = frozen[manifest.P].astype(float)
        self.P.setflags(write=False)
        self.K = frozen[manifest.backup.gain].astype(float)
        self.K.setflags(write=False)
        self.c_n = float(manifest.c_n)
        self.c_0 = float(manifest.c_0)
        self.noise_bound = frozen["noise_bound"].astype(float)
        self.noise_bound.setflags(write=False)
        self.discrete = manifest.action_space.kind == "discrete"
        self.state_dim = self.grid.dim
        if self.discrete:
            self.n_actions = int(manifest.action_space.n)
            self.forces = np.array(
                [manifest.backup.action_map[str(i)] for i in range(self.n_actions)], float
            )
            self.action_dim = 1
            self.cell_backup = frozen[manifest.backup.table or "cell_backup"]
            self.low = self.high = None
            plans = manifest.backup.kind == "plan-table"
            self.cell_plan = frozen["cell_plan"] if plans else None  # (cells, H) int, -1 padded
            self.cell_plan_length = frozen["cell_plan_length"] if plans else None  # (cells,)
        else:
            self.n_actions = None
            self.forces = None
            self.low = np.asarray(manifest.action_space.low, float)
            self.high = np.asarray(manifest.action_space.high, float)
            self.action_dim = self.low.size
            self.cell_backup = None
            self.cell_plan = self.cell_plan_length = None
        ss = manifest.safe_set
        #: the fibered cell set (FiberSet: .contains(x), .admissible(x̂)) or None (ellipsoid)
        self.cell_set = _cell_set(manifest, frozen) if ss is not None and ss.kind == "cells" else None

    def __repr__(self) -> str:
        m = self.manifest
        return (
            f"Artifact(path={str(self.path)!r}, plant={m.plant.name!r}, backup={m.backup.kind!r}, "
            f"actions={m.action_space.kind!r}, c_n={self.c_n:.4g}, c_0={self.c_0:.4g}, "
            f"cells={self.grid.n_cells})"
        )

    # ---- Lyapunov function and safe set
    def V(self, x: np.ndarray) -> np.ndarray:
        """V(x) = xᵀPx on a batch (…, n) → (…)."""
        x = np.asarray(x, float)
        return np.einsum("...i,ij,...j->...", x, self.P, x)

    def in_safe_set(self, x: np.ndarray) -> np.ndarray:
        """Finite and V(x) ≤ c_n, on a batch (…, n) → (…) bool; with ``safe_set.kind = "cells"``
        the cell set instead (true states: x in the fiber of its cell)."""
        x = np.asarray(x, float)
        if self.cell_set is not None:
            flat = x.reshape(-1, x.shape[-1])
            ok = np.all(np.isfinite(flat), axis=-1) & self.cell_set.contains(np.nan_to_num(flat))
            return ok.reshape(x.shape[:-1])
        fin = np.all(np.isfinite(x), axis=-1)
        v = self.V(np.where(np.isfinite(x), x, 0.0))
        return fin & (v <= self.c_n)

    @property
    def noise_radius(self) -> float:
        """max over |e| ≤ δ of ‖e‖_P = √(eᵀPe) (attained at a vertex of the δ box)."""
        d = self.noise_bound
        if not np.any(d > 0):
            return 0.0
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * d.size, indexing="ij")).reshape(d.size, -1).T
        e = signs * d
        return float(math.sqrt(max(0.0, float(np.max(np.einsum("ni,ij,nj->n", e, self.P, e))))))

    def cell_index(self, x: np.ndarray) -> np.ndarray:
        """Flat cell index of states (…, n) → (…), −1 off the grid or NaN (honours grid_transform)."""
        x = np.asarray(x, float)
        return self.grid.cell_index(x if self.transform is None else x @ self.transform.T)

    # ---- backup policy
    def memberships(self, z: np.ndarray) -> np.ndarray:
        """Blended IT2 controller memberships (N, c) at premise values z (N,)."""
        c = self.manifest.controller
        bp = self.arrays[c.breakpoints]
        lw, up = self.arrays[c.lower], self.arrays[c.upper]
        z = np.asarray(z, float)
        lo = np.stack([np.interp(z, bp, lw[j]) for j in range(lw.shape[0])], axis=-1)
        hi = np.stack([np.interp(z, bp, up[j]) for j in range(up.shape[0])], axis=-1)
        w = c.lower_weight * lo + (1 - c.lower_weight) * hi
        return w / w.sum(axis=-1, keepdims=True)

    def linear_law(self, x: np.ndarray) -> np.ndarray:
        """Unsaturated backup law (N, m): K x, or Σ_j m_j(z) G_j x for an it2-lmi backup."""
        x = np.atleast_2d(np.asarray(x, float))
        if self.manifest.backup.kind == "it2-lmi":
            c = self.manifest.controller
            G = self.arrays[c.gains]
            mem = self.memberships(x[:, c.premise_index])
            return np.einsum("nc,cmi,ni->nm", mem, G, x)
        return x @ self.K.T

    def nearest_action(self, u: np.ndarray) -> np.ndarray:
        """Discrete action whose force is nearest the first input of ``u`` (N, m): sign(Kx)
        for a ±F action map (ties go to the lower index)."""
        return np.argmin(np.abs(np.asarray(u)[:, :1] - self.forces[None, :]), axis=1)

    def backup_action(self, x: np.ndarray) -> BackupAction:
        """Backup action on a batch (N, n).

        Discrete: the cell's certified action; where the table has −1 or the state is
        off the grid, the linear law mapped to the nearest action (``fallback`` True).
        Continuous: clip(linear law) to the action bounds (``fallback`` all False).
        Non-finite states are evaluated with NaN → 0 (the answer is then arbitrary but
        defined; the shield flags such observations).
        """
        x = np.atleast_2d(np.asarray(x, float))
        xs = np.clip(np.nan_to_num(x, nan=0.0, posinf=1e6, neginf=-1e6), -1e6, 1e6)
        u = self.linear_law(xs)
        if not self.discrete:
            return BackupAction(np.clip(u, self.low, self.high), np.zeros(len(x), bool))
        cell = self.cell_index(x)
        tab = np.where(cell >= 0, self.cell_backup[np.maximum(cell, 0)], -1).astype(np.int64)
        fb = tab < 0
        return BackupAction(np.where(fb, self.nearest_action(u), tab), fb)

    def admissible_mask(self, x: np.ndarray, mode: str = "invariance") -> np.ndarray:
        """(N, k) bool: action a admissible at the cell of each state (False off the grid
        or in an uncertified cell)."""
        if not self.discrete:
            raise ArtifactError("admissible_mask: artifact has a continuous action space")
        if self.cell_set is not None:  # cells: x̂ inside the cell's admitted interval of each action
            return self.cell_set.admissible(np.atleast_2d(np.asarray(x, float)))
        name = _bits_name(mode)
        if name not in self.arrays:
            raise ArtifactError(f"manifest.arrays: mode '{mode}' needs array '{name}', absent")
        x = np.atleast_2d(np.asarray(x, float))
        cell = self.cell_index(x)
        bits = np.where(cell >= 0, self.arrays[name][np.maximum(cell, 0)], 0).astype(np.int64)
        bits = np.where((cell >= 0) & (self.cell_backup[np.maximum(cell, 0)] >= 0), bits, 0)
        return unpack_admissible(bits, self.n_actions)


def _bits_name(mode: str) -> str:
    if mode == "invariance":
        return "cell_admissible"
    if mode == "decrease":
        return "cell_admissible_decrease"
    raise ConfigError(f"shield.mode: expected 'invariance' or 'decrease', got {mode!r}")


if __name__ == "__main__":  # pragma: no cover
    print(write_manifest_schema())
