"""Errors a user can cause. Each message names the field, region or constraint.

The CLI prints them as a short message with exit code 2 instead of a traceback.
"""


class ShieldkitError(Exception):
    """Base class of every user-facing error in shieldkit."""


class ConfigError(ShieldkitError, ValueError):
    """A configuration file or argument is malformed; the message names the field."""


class InfeasibleError(ShieldkitError):
    """An LMI problem is infeasible or numerically unusable.

    ``diagnostic`` says which sub-region or constraint fails and what to try.
    """

    def __init__(self, message: str, diagnostic: dict | None = None):
        super().__init__(message)
        self.diagnostic = diagnostic or {}


class ArtifactError(ShieldkitError):
    """An artifact is missing, malformed, tampered with or of the wrong version."""


class GPFitError(ShieldkitError):
    """The Gaussian-process band could not be fitted (NaNs, singular data, ...)."""


class CertificationError(ShieldkitError):
    """A certificate could not be established (e.g. empty safe set)."""
