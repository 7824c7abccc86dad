"""Session fixtures shared by every test file: the real artifacts, built once per session.

The real discrete certificate (backup plans, ±10 N, pole mass 0.08–0.12, δθ = δθ̇ = 0.01)
and the real continuous-force certificate come from the pipeline's default stages (the
shipped config: both certificates take the GP band of the friction plant; about a minute),
with one change: the layer of cells around the sliding set on a 20 × 42 × 40 grid, not the
default's 40 × 84 × 80 (that one takes ~4 min and ~4 GB; tests/test_layer_steps.py and
tests/test_plan_layer.py test the layer's certificate on their own grids). xdist workers share the base temp's parent: the
first worker builds under a file lock, the other waits and reuses the files. Nothing is
skipped when a file is missing — the fixture builds it, on a bare machine too (CI).

``$SHIELDKIT_E2E_ARTIFACT`` (a discrete artifact directory, with an optional sibling
``continuous/``) skips the build for local iteration.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

#: the default config's layer grid, coarser for the session's artifacts (module docstring)
TEST_LAYER_CELLS = (20, 42, 40)


def session_config():
    """The session artifacts' config: the default with the coarser layer grid."""
    from shieldkit.config import parse_config

    return parse_config({"certify": {"layer_cells": list(TEST_LAYER_CELLS)}})


def _build(out: Path) -> Path:
    from filelock import FileLock
    from rich.console import Console

    from shieldkit.pipeline import synthesize

    with FileLock(str(out) + ".lock"):
        if not ((out / "discrete" / "manifest.json").is_file()
                and (out / "continuous" / "manifest.json").is_file()):
            synthesize(session_config(), out, "all", Console(quiet=True))
    return out


@pytest.fixture(scope="session")
def real_artifacts(tmp_path_factory) -> Path:
    """Directory holding ``discrete/`` (plan-table) and ``continuous/`` real artifacts."""
    env = os.environ.get("SHIELDKIT_E2E_ARTIFACT")
    if env:
        return Path(env).parent
    # keyed on the config the build runs: a cached build of other defaults (another branch, an
    # older default such as certify.x_shift_max = 0) is not reused
    import hashlib


    key = hashlib.sha256(session_config().model_dump_json().encode()).hexdigest()[:12]
    return _build(tmp_path_factory.getbasetemp().parent / f"e2e_real_artifacts_{key}")


@pytest.fixture(scope="session")
def ART(real_artifacts) -> Path:  # noqa: N802  (the name the training tests read best with)
    """The real discrete plan-table artifact directory."""
    return Path(os.environ.get("SHIELDKIT_E2E_ARTIFACT") or real_artifacts / "discrete")


@pytest.fixture(scope="session")
def CONT(real_artifacts) -> Path:  # noqa: N802
    """The real continuous-force artifact directory."""
    return real_artifacts / "continuous"
