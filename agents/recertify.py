"""Re-certification during training: the paper's S_n update, optional and off by default.

Every ``every`` episodes :func:`agents.train.train` (when given a :class:`RecertifyConfig`)
hands the run's own executed transitions — true states before and after each shielded step
and the executed force, i.e. data collected safely inside the certificate — to
:func:`recertify`, which

1. (``model="gp"``) refits the GP model-error band on them (``safety.gp.fit_gp_band`` with the
   pipeline's [gp] defaults: rkhs β, inputs θ, θ̇, u, sgn(ẋ); targets
   ``x⁺ − F(x, u; nominal)`` by ``safety.data.model_error_targets``) and passes its rigorous
   box enclosure (``safety.gp_enclosure.band_upper``) to the plan certificate as the additive
   model error; ``param_box="nominal"`` lets the band replace the artifact's parameter box
   (the data then decide how far the plant may deviate), ``"artifact"`` keeps the box and adds
   the band on top (the set can then only stay or shrink);
   (``model="robust"``) keeps the artifact's parameter box as the whole model error: the same
   inputs, re-certified at ``levels`` — the data do not enter;
2. re-runs the backup-plan certificate (``safety.plans.certify_backup_plans``) with the
   artifact's P, grid, horizon, forces, noise and reset box, trying the ``levels`` fractions
   of the constraint level, largest first;
3. writes the result as a new artifact (``safety.artifact.write_artifact``) and reads it back
   (``read_artifact``: every hash and consistency check). Only a certified, non-empty result
   that reads back is returned as ``accepted``; the caller then swaps its shield to it.

The artifact is the only contract: agents import ``shieldkit.safety.*`` here, never the
verifier or the pipeline.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from shieldkit.synthesis.errors import ConfigError

__all__ = ["RecertifyConfig", "RecertResult", "TransitionLog", "recertify"]


class RecertifyConfig(BaseModel):
    """Settings of the re-certification hook: off unless given as ``[train.recertify]``
    (``TrainConfig.recertify``), ``shieldkit train --recertify`` or ``train(recertify=...)``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    every: int = Field(10, ge=1, description="episodes between re-certifications")
    model: Literal["robust", "gp"] = Field("robust", description="model error of the new certificate")
    param_box: Literal["nominal", "artifact"] = Field(
        "nominal", description="gp only: the band replaces the parameter box, or adds to it")
    levels: tuple[float, ...] = Field((0.9, 0.8), min_length=1,
                                      description="fractions of the constraint level, largest first")
    min_transitions: int = Field(200, ge=10, description="skip while fewer transitions are logged")
    max_points: int = Field(500, ge=10, description="GP training points (seeded subsample)")
    # the GP settings mirror the pipeline's [gp] defaults (shieldkit/config.py GPConfig): the
    # rkhs beta is uniform over every input, the only mode that is a statement about a box
    confidence: float = Field(0.99, gt=0, lt=1, description="GP band confidence")
    beta_mode: Literal["rkhs", "bonferroni"] = Field(
        "rkhs", description="GP band width: rkhs (uniform, Chowdhury & Gopalan 2017) or bonferroni (pointwise)")
    rkhs_norm: float = Field(10.0, ge=0, description="rkhs: the assumed RKHS-norm bound B")
    feature_index: tuple[int, ...] = Field(
        (2, 3, 4, 5), min_length=1, description="GP inputs: indices into [x, x_dot, theta, theta_dot, u], "
        "5 = sgn(x_dot) (the Coulomb cart friction depends on x_dot only through its sign)")
    max_split: int = Field(5, ge=0, description="start-set splitting rounds (the config's plan_split)")
    workers: int = Field(1, ge=1, description="processes of the certificate (the loop runs on one)")

    @field_validator("feature_index")
    @classmethod
    def _features(cls, v):
        if len(set(v)) != len(v) or any(not 0 <= i <= 5 for i in v):
            raise ValueError(f"need distinct indices in 0..5 (x, x_dot, theta, theta_dot, u, sgn(x_dot)), got {list(v)}")
        return v

    @field_validator("levels")
    @classmethod
    def _levels(cls, v):
        # a level above 1 x c_box leaves the constraint box: no plan can be certified there
        if any(not 0 < f <= 1 for f in v):
            raise ValueError(f"need fractions in (0, 1], got {list(v)}")
        if list(v) != sorted(v, reverse=True):
            raise ValueError(f"need the largest first (the first that certifies is kept), got {list(v)}")
        return v


@dataclass(frozen=True)
class RecertResult:
    """One re-certification: ``accepted`` when ``artifact`` (the new one) may replace the old."""

    accepted: bool
    reason: str
    c_old: float
    c_new: float
    n_transitions: int
    gp_s: float
    certify_s: float
    artifact_dir: Path | None

    def row(self, episode: int) -> dict:
        return {"episode": episode, "accepted": self.accepted, "reason": self.reason, "c_old": self.c_old,
                "c_new": self.c_new, "volume_ratio": (self.c_new / self.c_old) ** 2 if self.c_old else None,
                "n_transitions": self.n_transitions, "gp_s": self.gp_s, "certify_s": self.certify_s,
                "artifact": None if self.artifact_dir is None else str(self.artifact_dir)}


class TransitionLog:
    """Executed transitions in preallocated, doubling arrays: Z (N, 5) = [x, u], X⁺ (N, 4)."""

    def __init__(self, capacity: int = 4096):
        self.z = np.empty((capacity, 5))
        self.xn = np.empty((capacity, 4))
        self.n = 0

    def add(self, x, force: float, x_next) -> None:
        if self.n == len(self.z):
            self.z = np.concatenate([self.z, np.empty_like(self.z)])
            self.xn = np.concatenate([self.xn, np.empty_like(self.xn)])
        self.z[self.n, :4], self.z[self.n, 4] = x, force
        self.xn[self.n] = x_next
        self.n += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self.z[: self.n], self.xn[: self.n]

    def state_dict(self) -> dict:
        import torch
        return {"z": torch.from_numpy(self.z[: self.n].copy()), "xn": torch.from_numpy(self.xn[: self.n].copy())}

    def load_state_dict(self, s: dict) -> None:
        z, xn = s["z"].numpy(), s["xn"].numpy()
        self.z, self.xn, self.n = np.array(z, float), np.array(xn, float), len(z)


def _plan_inputs(art) -> dict:
    m = art.manifest
    if m.backup.kind != "plan-table":
        raise ConfigError(f"re-certification needs a plan-table artifact (backup kind {m.backup.kind!r})")
    from shieldkit.synthesis.plant import CartPoleParams

    amap = m.backup.action_map or {}
    plans = m.certificate.get("plans", {}) if isinstance(m.certificate, dict) else {}
    return dict(P=np.asarray(art.arrays["P"], float), cells=list(m.grid.shape),
                forces=tuple(float(amap[k]) for k in sorted(amap, key=int)),
                plant=CartPoleParams(**m.plant.parameters), param_box={k: tuple(v) for k, v in m.uncertainty.items()},
                noise=np.asarray(m.noise_bound, float),
                # the invariance search's H: plan_horizon is the widest plan, which a decrease
                # phase may make longer (older artifacts store no invariance_horizon)
                horizon=int(plans.get("invariance_horizon", m.backup.plan_horizon)),
                reset_box=float(m.reset_box or plans.get("reset_box", 0.0)))


def _gp_model_error(z, xn, params, cfg: RecertifyConfig, seed: int):
    try:
        from shieldkit.safety.gp_enclosure import band_upper
    except ImportError as err:
        raise ConfigError(f"recertify.model = 'gp' needs shieldkit.safety.gp_enclosure.band_upper "
                          f"(the GP-in-plans interface, CONTRACTS I1): {err}") from None
    from shieldkit.safety.data import model_error_targets
    from shieldkit.safety.gp import fit_gp_band

    band = fit_gp_band(z, model_error_targets(z, xn, params), feature_index=cfg.feature_index,
                       confidence=cfg.confidence, beta_mode=cfg.beta_mode, seed=seed, max_points=cfg.max_points,
                       rkhs_norm=cfg.rkhs_norm if cfg.beta_mode == "rkhs" else None)
    return band, functools.partial(band_upper, band)  # picklable: the certificate's workers get it


def recertify(art, z: np.ndarray, xn: np.ndarray, cfg: RecertifyConfig, out_dir: str | Path,
              seed: int = 0) -> RecertResult:
    """Re-certify ``art`` (an :class:`Artifact` with a plan table) on transitions ``z`` (N, 5)
    = [x, u] (true state, executed force in N) and ``xn`` (N, 4) true next states; write the
    new artifact to ``out_dir``. Returns :class:`RecertResult` (never raises on an empty or
    unreadable result: it is rejected, the old artifact stays in use)."""
    from shieldkit.safety.artifact import read_artifact, write_artifact
    from shieldkit.safety.plans import certify_backup_plans
    from shieldkit.synthesis.errors import ShieldkitError

    c_old, n = float(art.manifest.c_n), int(len(z))
    if n < cfg.min_transitions:
        return RecertResult(False, f"only {n} transitions (< {cfg.min_transitions})", c_old, 0.0, n, 0.0, 0.0, None)
    inp = _plan_inputs(art)
    t0 = time.perf_counter()
    band, model_error, box = None, None, inp["param_box"]
    if cfg.model == "gp":
        band, model_error = _gp_model_error(z, xn, inp["plant"], cfg, seed)
        if cfg.param_box == "nominal":
            box = {k: (getattr(inp["plant"], k),) * 2 for k in box}
    t1 = time.perf_counter()
    res = certify_backup_plans(
        inp["P"], cells=inp["cells"], forces=inp["forces"], plant=inp["plant"], param_box=box or None,
        noise=inp["noise"], horizon=inp["horizon"], level_fractions=cfg.levels, reset_box=inp["reset_box"],
        n_workers=cfg.workers, max_split=cfg.max_split, model_error=model_error)
    t2 = time.perf_counter()
    if not res.certified or res.c <= 0:
        return RecertResult(False, f"not certified at {[round(f, 3) for f in cfg.levels]} x c_box "
                            f"({res.n_failed} of {res.n_needed} cells without a plan)", c_old, 0.0, n,
                            t1 - t0, t2 - t1, None)
    fields = art.manifest.model_dump(mode="json")
    for k in ("schema_version", "toolkit_version", "created", "arrays", "integrity", "grid", "noise_bound"):
        fields.pop(k, None)
    summ = res.summary()
    cert = {**fields.get("certificate", {}), "c_n": res.c, "c_0": res.c, "n_inside": res.n_needed,
            "n_failing": res.n_failed, "plans": {k: v for k, v in summ.items() if k != "region"},
            "recertified": {"model": cfg.model, "param_box": cfg.param_box if band else "artifact",
                            "n_transitions": n, "levels": list(cfg.levels), "from_c_n": c_old}}
    # no decrease phase is re-run: the new artifact states none (c_0 = c_n), whatever the old one did
    fields.update(c_n=res.c, c_0=res.c, certificate=cert, uncertainty={k: list(v) for k, v in box.items()},
                  reset_box=inp["reset_box"], decrease_epsilon=None, decrease_margin=None,
                  backup={**fields["backup"], "plan_horizon": inp["horizon"]})
    arrays = {**res.to_arrays(), "K": np.asarray(art.arrays["K"], float)}
    if band is not None:
        fields.update(beta=float(band.beta), confidence=cfg.confidence,
                      gp_hyperparameters=band.hyperparameters(),
                      assumption={"kind": "gp", "statement": (
                          f"model error of each step within the GP band ({cfg.beta_mode} beta sigma) refit on the training run's "
                          f"{n} executed transitions; parameter box {cfg.param_box}")})
        arrays.update(band.to_arrays(prefix="gp_"))
    try:
        write_artifact(out_dir, arrays, **fields)
        read_artifact(out_dir)
    except ShieldkitError as err:
        return RecertResult(False, f"new artifact refused: {err}", c_old, res.c, n, t1 - t0, t2 - t1, None)
    return RecertResult(True, "certified and verified", c_old, float(res.c), n, t1 - t0, t2 - t1, Path(out_dir))

