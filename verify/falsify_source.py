"""What a falsifier reads from a certificate: one typed view per backup kind, from any source.

``source`` is an :class:`~shieldkit.safety.artifact.Artifact` (the documented contract), a
:class:`~shieldkit.safety.certify.CertificateResult` (straight from the certifier) or the view
itself.  :func:`backup_table` gives the per-cell table of a discrete certificate
(:class:`BackupTable`), :func:`saturated_law` the continuous law u = clip(K m, ±u_max)
(:class:`SaturatedLaw`); both carry the certified parameter box and nominal plant.  No
attribute is guessed: an unsupported source is a :class:`ConfigError` naming its type.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shieldkit.safety.artifact import Artifact
from shieldkit.safety.certify.result import CertificateResult
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, CartPoleParams
from shieldkit.verify.falsify_shield import plant_params

__all__ = ["BackupTable", "SaturatedLaw", "Source", "backup_table", "certificate_view", "saturated_law",
           "table_and_box"]


@dataclass(frozen=True)
class BackupTable:
    """A certified per-cell backup table: what :func:`falsify_backup` and :func:`adversarial_search` test.

    Build it from a :class:`CertificateResult` or an :class:`Artifact` with :func:`backup_table`.
    """

    grid: Grid
    P: np.ndarray
    c_n: float
    cell_backup: np.ndarray  # (cells,) int, −1 = no certified action
    forces: np.ndarray  # (k,) force of each action
    noise: np.ndarray  # (d,) δ
    transform: np.ndarray | None = None  # cells live in y = T x
    param_box: dict | None = None  # the certified parameter box
    params: CartPoleParams | None = None  # the certified nominal plant (None: not stated, NOMINAL)
    lipschitz: dict = field(default_factory=dict)  # the certificate's constants (J_bar, ...)


@dataclass(frozen=True)
class SaturatedLaw:
    """A certified continuous backup u = clip(K m, ±u_max): what :func:`falsify_saturated_linear` tests."""

    P: np.ndarray
    c_n: float
    K: np.ndarray  # (n,) gain of the certified law
    u_max: float = 10.0
    noise: np.ndarray | None = None  # (n,) δ
    param_box: dict | None = None
    params: CartPoleParams | None = None


Source = Artifact | CertificateResult | BackupTable | SaturatedLaw


def _box(box) -> dict | None:
    return {k: tuple(v) for k, v in box.items()} if box else None


def _type_error(source) -> ConfigError:
    return ConfigError(f"falsify: expected an Artifact, CertificateResult, BackupTable or SaturatedLaw, "
                       f"got {type(source).__name__}")


def backup_table(source: Source) -> BackupTable:
    """The backup table of a certificate result or a (discrete) artifact."""
    if isinstance(source, BackupTable):
        return source
    if isinstance(source, CertificateResult):
        return BackupTable(source.grid, np.asarray(source.P, float), float(source.c_n), np.asarray(source.cell_backup),
                           np.asarray(source.forces, float), np.asarray(source.noise, float), source.transform,
                           _box(source.info.get("param_box")), None, dict(source.lipschitz))
    if isinstance(source, Artifact):
        if not source.discrete:
            raise ConfigError("falsify: the artifact has a continuous action space (use falsify_saturated_linear)")
        return BackupTable(source.grid, source.P, source.c_n, np.asarray(source.cell_backup), source.forces,
                           source.noise_bound, source.transform, _box(source.manifest.uncertainty),
                           plant_params(source), dict(source.manifest.lipschitz))
    if isinstance(source, SaturatedLaw):
        raise ConfigError("falsify: a SaturatedLaw has no backup table (use falsify_saturated_linear)")
    raise _type_error(source)


def saturated_law(source: Source, K=None) -> SaturatedLaw:
    """The continuous backup law of a (continuous) artifact or a saturated-linear certificate result.

    A :class:`CertificateResult` does not carry the gain: pass the certified ``K``.
    """
    if isinstance(source, SaturatedLaw):
        return source
    if isinstance(source, Artifact):
        if source.discrete:
            raise ConfigError("falsify: the artifact has a discrete action space (use falsify_backup / falsify_shield)")
        return SaturatedLaw(source.P, source.c_n, np.asarray(source.K, float).ravel() if K is None else
                            np.asarray(K, float).ravel(), float(source.high[0]), source.noise_bound,
                            _box(source.manifest.uncertainty), plant_params(source))
    if isinstance(source, CertificateResult):
        if K is None:
            raise ConfigError("falsify_saturated_linear: a CertificateResult needs the certified gain K")
        return SaturatedLaw(np.asarray(source.P, float), float(source.c_n), np.asarray(K, float).ravel(),
                            noise=np.asarray(source.noise, float), param_box=_box(source.info.get("param_box")))
    if isinstance(source, BackupTable):
        raise ConfigError("falsify: a BackupTable is a discrete table (use falsify_backup)")
    raise _type_error(source)


def table_and_box(source, param_box, params):
    """(table, parameter box, nominal plant) with the certified defaults; refuses an empty certificate."""
    t = backup_table(source)
    if not t.c_n > 0:
        raise ConfigError("falsify: the certificate is empty (c_n = 0); nothing to falsify")
    params = (t.params or NOMINAL) if params is None else params
    return t, (t.param_box if param_box is None else param_box), params


def certificate_view(source: Source) -> BackupTable | SaturatedLaw:
    """The view that fits the source: the continuous law for a continuous artifact or a SaturatedLaw, else the table."""
    if isinstance(source, SaturatedLaw) or (isinstance(source, Artifact) and not source.discrete):
        return saturated_law(source)
    return backup_table(source)

