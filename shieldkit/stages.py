"""Intermediate outputs of the offline steps, so each step can also run alone.

``<out>/stages/<stage>.json`` holds the step's JSON-safe results plus a SHA-256
of every array in ``<out>/stages/<stage>.npz``. Reading verifies the hashes and
never unpickles. The final artifact is written by :mod:`shieldkit.safety.artifact`;
these files are only the hand-over between steps.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from shieldkit.safety.artifact import array_sha256
from shieldkit.synthesis.errors import ArtifactError


def _paths(out: Path, stage: str) -> tuple[Path, Path]:
    d = Path(out) / "stages"
    return d / f"{stage}.json", d / f"{stage}.npz"


def write_stage(out: Path, stage: str, meta: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write one step's results atomically (arrays first, then the JSON that names them)."""
    js, npz = _paths(out, stage)
    js.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}  # keeps 0-d arrays 0-d
    for k, v in arrays.items():
        if v.dtype.kind not in "biuf":
            raise ArtifactError(f"stage {stage}: array {k} has non-numeric dtype {v.dtype}")
    fd, tmp = tempfile.mkstemp(dir=js.parent, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, npz)
    record = {
        "stage": stage,
        "meta": meta,
        "arrays": {k: {"sha256": array_sha256(v), "shape": list(v.shape)} for k, v in arrays.items()},
    }
    fd, tmp = tempfile.mkstemp(dir=js.parent, suffix=".json.tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(record, fh, indent=2, sort_keys=True, default=float)
    os.replace(tmp, js)
    return js


def read_stage(out: Path, stage: str) -> tuple[dict, dict[str, np.ndarray]]:
    """Read one step's results; refuse missing, tampered or mismatched files."""
    js, npz = _paths(out, stage)
    if not js.is_file() or not npz.is_file():
        raise ArtifactError(
            f"step '{stage}' has no results in {js.parent}; run "
            f"`shieldkit synthesize --stage {stage} --out {out}` first"
        )
    try:
        record = json.loads(js.read_text())
        with np.load(npz, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (ValueError, OSError) as exc:
        raise ArtifactError(f"step '{stage}' results in {js.parent} are unreadable: {exc}") from None
    listed = record.get("arrays", {})
    if set(listed) != set(arrays):
        raise ArtifactError(
            f"step '{stage}': arrays on disk {sorted(arrays)} differ from the record {sorted(listed)}"
        )
    for k, info in listed.items():
        if array_sha256(arrays[k]) != info.get("sha256"):
            raise ArtifactError(f"step '{stage}': array {k} fails its SHA-256 check (tampered?)")
    return record.get("meta", {}), arrays
