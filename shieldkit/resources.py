"""Files shipped inside the package, found through :mod:`importlib.resources` (never the repo layout).

* :func:`default_config_path` — ``shieldkit/configs/cartpole.toml``, the default job's config
  and the one source of ``configs/cartpole.toml`` (a link to it in the repository);
* :func:`schema_path` — ``shieldkit/schema/manifest.schema.json``, the artifact manifest's
  JSON Schema.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def _packaged(*parts: str) -> Path:
    # a wheel or an editable install unpacks the package into a directory, so the resource is a file
    return Path(str(files("shieldkit").joinpath(*parts)))


def default_config_path() -> Path:
    """The packaged default config (what every command uses without ``--config``)."""
    return _packaged("configs", "cartpole.toml")


def schema_path() -> Path:
    """The packaged manifest JSON Schema."""
    return _packaged("schema", "manifest.schema.json")
