"""Atomic checkpoints that load without pickle (``torch.load(weights_only=True)``).

A checkpoint is a dict of tensors, ndarrays, python scalars, strings, lists and dicts.
RNG states are converted to such plain values by :func:`rng_states` and restored by
:func:`set_rng_states`, so a resumed run draws the same numbers as an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path

import numpy as np
import torch

from shieldkit.synthesis.errors import ShieldkitError

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "rng_states", "set_rng_states"]


class CheckpointError(ShieldkitError):
    """A checkpoint is missing, truncated, corrupt or does not fit the run."""


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` to ``path`` atomically: a temporary file in the same folder, fsync,
    then ``os.replace`` (a crash leaves the previous checkpoint intact)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint with ``weights_only=True``; a bad file raises :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, bad magic, disallowed global, ...
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated and cannot be loaded "
                              f"({type(err).__name__}: {str(err).splitlines()[0][:200]})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} does not hold a dict of training state")
    return state


def check_same_run(path: str | os.PathLike, state: dict, run_info: dict, keys) -> None:
    """Refuse to resume from ``state`` (read from ``path``) when it was written for another run:
    any of ``keys`` of its stored ``run`` record differs from ``run_info``."""
    old = json.loads(state.get("run", "{}"))
    for k in keys:
        if old.get(k) != run_info[k]:
            raise CheckpointError(f"checkpoint {path} was written for another run "
                                  f"({k} differs); use a new --out or resume=False")


def rng_states(np_rng: np.random.Generator | None = None) -> dict:
    """Python, numpy (global and ``np_rng``) and torch RNG states as plain values."""
    version, internal, gauss = random.getstate()
    out = {"python": [version, list(internal), gauss], "torch": torch.get_rng_state()}
    if np_rng is not None:
        out["numpy"] = _np_state(np_rng.bit_generator.state)
    return out


def set_rng_states(states: dict, np_rng: np.random.Generator | None = None) -> None:
    """Inverse of :func:`rng_states`."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    torch.set_rng_state(states["torch"])
    if np_rng is not None and "numpy" in states:
        np_rng.bit_generator.state = states["numpy"]


def _np_state(s):
    # PCG64 states are nested dicts of (big) python ints and strings: already plain values
    if isinstance(s, dict):
        return {k: _np_state(v) for k, v in s.items()}
    if isinstance(s, np.ndarray):
        return s.tolist()
    return s
