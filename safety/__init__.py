"""Certificates and the runtime shield: GP band, grid certification, artifact, shield.

``ShieldWrapper``, ``ShieldFilter``, ``read_artifact`` and ``Artifact`` are
re-exported lazily so that importing the package stays cheap.
"""

_EXPORTS = {
    "ShieldWrapper": "shieldkit.safety.wrapper",
    "ShieldFilter": "shieldkit.safety.shield",
    "ShieldRecord": "shieldkit.safety.shield",
    "read_artifact": "shieldkit.safety.artifact",
    "write_artifact": "shieldkit.safety.artifact",
    "Artifact": "shieldkit.safety.artifact",
    "Grid": "shieldkit.safety.grid",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'shieldkit.safety' has no attribute {name!r}")
