"""The GP band in the continuous (saturated-law) certificate (issue 8 §3): data at every force,
the band in the one-step bound and in the shield's per-cell radius."""

from __future__ import annotations

import numpy as np
import pytest

from shieldkit.config import parse_config
from shieldkit.offline import StageInputs, run_certify_continuous, run_gp, run_lmi

SMALL = {"n_transitions": 400, "continuous_transitions": 200, "max_points": 60, "zero_velocity_probes": 0.1}


@pytest.fixture(scope="module")
def stages(tmp_path_factory):
    out = tmp_path_factory.mktemp("gp_cont")
    cfg = parse_config({"gp": {"enabled": True, **SMALL}})
    inp = StageInputs(out)
    inp.results["lmi"] = run_lmi(cfg, inp)
    inp.results["gp"] = run_gp(cfg, inp)
    return cfg, inp


def test_the_band_has_data_at_intermediate_forces(stages):
    cfg, inp = stages
    gp = inp.get("gp")
    assert gp.meta["n_continuous_transitions"] == 200 and gp.meta["n_transitions"] == 600
    a = gp.arrays
    col = list(a["gp_feature_index"].astype(int)).index(4)  # the force input u
    u = a["gp_x_train"][:, col] * a["gp_x_scale"][col] + a["gp_x_mean"][col]
    inner = np.abs(u) < 9.0
    assert inner.sum() >= 5 and np.all(np.abs(u) <= 10.0 + 1e-9)


def test_no_continuous_data_without_the_continuous_certificate(tmp_path):
    cfg = parse_config({"gp": {"enabled": True, **SMALL}, "certify": {"continuous": False}})
    inp = StageInputs(tmp_path)
    inp.results["lmi"] = run_lmi(cfg, inp)
    gp = run_gp(cfg, inp)
    assert gp.meta["n_continuous_transitions"] == 0 and gp.meta["n_transitions"] == 400


def test_the_continuous_certificate_adds_the_band_to_every_cell(stages):
    """With the band each cell's bound on V(x⁺) is at least the robust one, and above it where the
    band is non-zero: the band enters the bound (a test that fails if it is dropped)."""
    cfg, inp = stages
    with_band = run_certify_continuous(cfg, inp)
    robust = run_certify_continuous(cfg.model_copy(update={"gp": cfg.gp.model_copy(update={"enabled": False})}), inp)
    assert with_band.meta["lyapunov"]["model_error"].startswith("parameter box + GP band")
    assert robust.meta["lyapunov"]["model_error"] == "robust over the parameter box"
    a, b = with_band.arrays["cell_upper_next_v"], robust.arrays["cell_upper_next_v"]
    both = np.isfinite(a) & np.isfinite(b)
    assert both.sum() > 100
    assert np.all(a[both] >= b[both]) and np.mean(a[both] > b[both]) > 0.5
    assert with_band.meta["c_n"] <= robust.meta["c_n"]
    # the shield's per-cell radius takes the band too (over the cell ⊕ δ and every force): never
    # smaller than the robust one, and still finite where the backup stays admissible for the shield
    ra, rb = with_band.arrays["cell_radius"], robust.arrays["cell_radius"]
    fa, fb = np.isfinite(ra), np.isfinite(rb)
    assert fb.sum() > 100 and not np.any(fa & ~fb) and fa.sum() >= 0.9 * fb.sum()
    assert np.all(ra[fa] >= rb[fa]) and np.any(ra[fa] > rb[fa])
