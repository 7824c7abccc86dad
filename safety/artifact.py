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

import json
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
from pydantic import ValidationError

from shieldkit.safety.artifact_validate import _cell_set, validate_artifact  # noqa: F401
from shieldkit.safety.bits import pack_admissible, unpack_admissible  # noqa: F401  (pack_admissible: re-exported)
from shieldkit.safety.grid import Grid
from shieldkit.safety.manifest import (  # noqa: F401  (re-exported: the artifact API)
    _ALLOWED_KINDS,
    ARRAYS_FILE,
    MANIFEST_FILE,
    SCHEMA_PATH,
    SCHEMA_VERSION,
    ActionSpaceSpec,
    ArrayInfo,
    BackupSpec,
    ControllerSpec,
    GridSpec,
    Manifest,
    PlantSpec,
    SafeSetSpec,
    SolverSpec,
    _toolkit_version,
    _validation_message,
    array_sha256,
    manifest_digest,
    manifest_json_schema,
    write_manifest_schema,
)
from shieldkit.synthesis.errors import ArtifactError, ConfigError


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


def _layer(manifest: Manifest, arrays: Mapping[str, np.ndarray], art):
    """The ``layer_*`` arrays, checked against the artifact's sliding plan core (ArtifactError)."""
    from shieldkit.safety.plan_layer import PlanLayer
    from shieldkit.synthesis.plant import CartPoleParams

    if art.cell_plan is None or not art.x_shift_max > 0:
        raise ArtifactError("array 'layer_plan': a recovery layer needs the x-sliding plan-table backup "
                            "(manifest.plans_x_shift_max > 0)")
    known = {f for f in CartPoleParams.__dataclass_fields__}
    params = CartPoleParams(**{k: float(v) for k, v in manifest.plant.parameters.items() if k in known})
    return PlanLayer.from_arrays(arrays, art.P, art.c_n, art.x_shift_max, params, art.n_actions, ArtifactError)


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
        self.x_shift_max = float(manifest.plans_x_shift_max)  # the sliding certificate's s_max (0: none)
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
        #: the recovery layer around the sliding core (safety/plan_layer.py), or None
        self.layer = _layer(manifest, frozen, self) if "layer_plan" in frozen else None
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
