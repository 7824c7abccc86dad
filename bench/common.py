"""Shared helper for benchmarks: write ``bench/results/<name>.json``.

Every result file has the same envelope::

    {"benchmark": name, "timestamp": ISO-8601 UTC, "machine": {...}, "results": payload}

``machine`` records what a reader needs to compare runs (platform, CPU count,
Python and numpy versions, host name).  numpy scalars/arrays in the payload are
converted to plain JSON.  The write is atomic (temporary file + rename).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import re
import socket
from pathlib import Path

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"
#: the main job's discrete plan artifact (``shieldkit synthesize --out artifacts/cartpole``)
DEFAULT_ARTIFACT = Path(__file__).resolve().parent.parent / "artifacts" / "cartpole" / "discrete"

__all__ = ["DEFAULT_ARTIFACT", "RESULTS_DIR", "ensure_artifact", "machine_info", "write_result"]


def ensure_artifact(path: Path = DEFAULT_ARTIFACT) -> Path:
    """``path`` if it holds an artifact; the default one is synthesized when missing (~1–4 min)."""
    path = Path(path)
    if (path / "manifest.json").is_file():
        return path
    if path != DEFAULT_ARTIFACT:
        raise SystemExit(f"no artifact at {path} (run: shieldkit synthesize --out {path.parent})")
    import subprocess
    import sys

    subprocess.run([sys.executable, "-m", "shieldkit.cli", "synthesize", "--out", str(path.parent)],
                   check=True)
    return path


def machine_info() -> dict:
    """Platform facts recorded next to every benchmark result."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return {
        "hostname": socket.gethostname(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "cpu_affinity": affinity,
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def write_result(name: str, payload: dict) -> Path:
    """Write ``payload`` to ``bench/results/<name>.json`` and return the path."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name or ""):
        raise ValueError(f"benchmark name must be a plain file stem, got {name!r}")
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    doc = {
        "benchmark": name,
        "timestamp": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "results": payload,
    }
    path = RESULTS_DIR / f"{name}.json"
    tmp = path.with_suffix(f".json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=2, default=_jsonable, allow_nan=True) + "\n")
    os.replace(tmp, path)
    return path
