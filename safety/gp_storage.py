"""Storage of a GP band: plain float64 arrays (``allow_pickle=False`` safe) and the JSON summary.

``band_arrays`` / ``band_fields_from_arrays`` are the two halves of ``GPBand.to_arrays`` /
``GPBand.from_arrays``: the arrays fully determine the band; the posterior is recomputed on
load.  ``band_summary`` is ``GPBand.hyperparameters`` (the manifest's ``gp`` block).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from shieldkit.safety.gp_beta import BETA_ASSUMPTIONS, BETA_MODES
from shieldkit.safety.gp_features import ZSTATE_NAMES, feature_names
from shieldkit.synthesis.errors import ArtifactError

if TYPE_CHECKING:
    from shieldkit.safety.gp_band import GPBand

__all__ = ["FORMAT_VERSION", "ZSTATE_NAMES", "band_arrays", "band_fields_from_arrays", "band_summary"]

FORMAT_VERSION = 1


def band_summary(band: GPBand) -> dict:
    """JSON-safe summary for the manifest (hyperparameters, β, sizes, diagnostics)."""
    outs = []
    for j, mod in enumerate(band._models):
        if mod.exact_zero:
            outs.append({"output": j, "model": "exact_zero", "mu": 0.0, "sigma": 0.0,
                         "reason": "structurally exact under the Euler step and all "
                                   "training targets within zero_tol of 0"})
        else:
            outs.append({
                "output": j, "model": "gp",
                "constant_value": float(mod.constant),
                "length_scale": [float(v) for v in mod.length_scale],
                "noise_level": float(mod.noise),
                "y_mean": float(mod.y_mean), "y_std": float(mod.y_std),
                "log_marginal_likelihood": float(mod.lml),
            })
    return {
        "kernel": "ConstantKernel * RBF(anisotropic) + WhiteKernel, normalize_y=True",
        "feature_index": list(band.feature_index),
        "features": feature_names(band.feature_index),
        "x_mean": [float(v) for v in band.x_mean],
        "x_scale": [float(v) for v in band.x_scale],
        "n_train": band.n_train,
        "input_dim": band.input_dim,
        "beta": float(band.beta),
        "confidence": float(band.confidence),
        "beta_mode": band.beta_mode,
        "assumption": BETA_ASSUMPTIONS[band.beta_mode],
        "jitter": float(band.jitter),
        "outputs": outs,
        "fit": _json_safe(band.info),
    }


def band_arrays(band: GPBand, prefix: str = "gp_") -> dict[str, np.ndarray]:
    """Plain float64 arrays that fully determine the band."""
    p = prefix
    return {
        f"{p}version": np.array(float(FORMAT_VERSION)),
        f"{p}feature_index": np.asarray(band.feature_index, dtype=float),
        f"{p}input_dim": np.array(float(band.input_dim)),
        f"{p}x_mean": band.x_mean.copy(),
        f"{p}x_scale": band.x_scale.copy(),
        f"{p}x_train": band.x_train.copy(),
        f"{p}y_train": band.y_train.copy(),
        f"{p}constant": band.constant.copy(),
        f"{p}length_scale": band.length_scale.copy(),
        f"{p}noise_level": band.noise_level.copy(),
        f"{p}y_mean": band.y_mean.copy(),
        f"{p}y_std": band.y_std.copy(),
        f"{p}exact_zero": band.exact_zero.astype(float),
        f"{p}beta": np.array(float(band.beta)),
        f"{p}confidence": np.array(float(band.confidence)),
        f"{p}beta_fixed": np.array(1.0 if band.beta_mode == "fixed" else 0.0),
        f"{p}beta_mode_code": np.array(float(BETA_MODES.index(band.beta_mode))),
        f"{p}jitter": np.array(float(band.jitter)),
    }


def band_fields_from_arrays(arrays: Mapping[str, np.ndarray], prefix: str = "gp_") -> dict:
    """The ``GPBand`` constructor arguments stored by :func:`band_arrays` (validated).

    Raises ``ArtifactError`` naming a missing or malformed array.
    """
    p = prefix
    names = ["version", "feature_index", "input_dim", "x_mean", "x_scale", "x_train",
             "y_train", "constant", "length_scale", "noise_level", "y_mean", "y_std",
             "exact_zero", "beta", "confidence", "beta_fixed", "jitter"]
    a = {}
    for n in names:
        if f"{p}{n}" not in arrays:
            raise ArtifactError(f"GP band: array '{p}{n}' is missing")
        arr = np.asarray(arrays[f"{p}{n}"])
        if arr.dtype == object:
            raise ArtifactError(f"GP band: array '{p}{n}' has object dtype")
        arr = arr.astype(float)
        if not np.all(np.isfinite(arr)):
            raise ArtifactError(f"GP band: array '{p}{n}' has non-finite values")
        a[n] = arr
    for n in ("version", "input_dim", "beta", "confidence", "beta_fixed", "jitter"):
        # scalars: 0-d in the stage files, (1,) in an artifact (both accepted; numpy 2 refuses int((1,)))
        if a[n].size != 1:
            raise ArtifactError(f"GP band: array '{p}{n}' must hold one value, got shape {a[n].shape}")
        a[n] = a[n].reshape(())
    if int(a["version"]) != FORMAT_VERSION:
        raise ArtifactError(f"GP band: '{p}version' is {a['version']}, expected {FORMAT_VERSION}")
    fi = a["feature_index"]
    if fi.ndim != 1 or np.any(fi != np.round(fi)):
        raise ArtifactError(f"GP band: '{p}feature_index' must be a 1-D integer array")
    x_train, y_train = a["x_train"], a["y_train"]
    if x_train.ndim != 2 or y_train.ndim != 2 or x_train.shape[0] != y_train.shape[0]:
        raise ArtifactError(
            f"GP band: '{p}x_train' {x_train.shape} and '{p}y_train' {y_train.shape} "
            "must be 2-D with the same number of rows"
        )
    return dict(
        feature_index=tuple(int(v) for v in fi), x_mean=a["x_mean"], x_scale=a["x_scale"],
        x_train=x_train, y_train=y_train, constant=a["constant"],
        length_scale=a["length_scale"], noise_level=a["noise_level"], y_mean=a["y_mean"],
        y_std=a["y_std"], exact_zero=a["exact_zero"] > 0.5, beta=float(a["beta"]),
        confidence=float(a["confidence"]),
        beta_mode=_mode_of(arrays, p, a["beta_fixed"]),
        input_dim=int(a["input_dim"]), jitter=float(a["jitter"]),
    )


def _mode_of(arrays, p, beta_fixed) -> str:
    """β mode from the optional code array (older bands: the fixed flag only)."""
    if f"{p}beta_mode_code" not in arrays:
        return "fixed" if beta_fixed > 0.5 else "bonferroni"
    code = np.asarray(arrays[f"{p}beta_mode_code"], float)
    if code.size != 1:
        raise ArtifactError(f"GP band: '{p}beta_mode_code' must hold one value, got shape {code.shape}")
    code = float(code.reshape(()))
    if code not in range(len(BETA_MODES)):
        raise ArtifactError(f"GP band: '{p}beta_mode_code' is {code}, expected 0..{len(BETA_MODES) - 1}")
    return BETA_MODES[int(code)]


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj
