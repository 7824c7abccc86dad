from pathlib import Path

import pytest

from shieldkit.config import RunConfig, load_config, parse_config
from shieldkit.synthesis.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_default_config_file_loads_and_equals_builtin_defaults_where_given():
    cfg = load_config(ROOT / "configs" / "cartpole.toml")
    assert cfg.uncertainty.masspole == (0.08, 0.12)
    assert cfg.lmi.tau == 3
    assert cfg == RunConfig()  # the shipped file states the defaults


@pytest.mark.parametrize(
    "data,field",
    [
        ({"lmi": {"tau": -1}}, "lmi.tau"),
        ({"lmi": {"tua": 3}}, "lmi.tua"),
        ({"uncertainty": {"masspole": [0.2, 0.1]}}, "uncertainty.masspole"),
        ({"uncertainty": {"noise": [0, 0, -0.1, 0]}}, "uncertainty.noise"),
        ({"lqr": {"weights": "custom"}}, "lqr"),
        ({"certify": {"backend": "spark"}}, "certify.backend"),
        ({"gp": {"confidence": 1.5}}, "gp.confidence"),
        ({"certify": {"cells": [0, 1, 2, 3]}}, "certify.cells"),
        ({"certify": {"continuous_cells": [16, 16, 16]}}, "certify.continuous_cells"),
        ({"gp": {"plant": "ice"}}, "gp.plant"),
        ({"gp": {"friction_cart": -0.1}}, "gp.friction_cart"),
        ({"gp": {"plant": "nominal", "friction_pole": 0.001}}, "friction_pole"),
        ({"gp": {"feature_index": [1, 1, 5]}}, "gp.feature_index"),
        ({"certify": {"decrease_epsilon": 1.0}}, "certify.decrease_epsilon"),
        ({"certify": {"decrease_c0": 2.0}}, "certify.decrease_c0"),
        ({"certify": {"x_shift_max": -0.1}}, "certify.x_shift_max"),
        ({"certify": {"x_shift_max": 2.4}}, "certify.x_shift_max"),
        ({"certify": {"x_shift_max": float("inf")}}, "certify.x_shift_max"),
        ({"gp": {"enabled": True, "feature_index": [0, 2, 3, 4]}}, "certify.x_shift_max"),
    ],
)
def test_bad_fields_are_named(data, field):
    with pytest.raises(ConfigError) as exc:
        parse_config(data)
    assert field in str(exc.value)


def test_malformed_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[lmi\ntau = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_the_gp_plant_variant_and_the_robust_switch():
    cfg = RunConfig()
    assert cfg.gp.plant == "friction"
    assert cfg.gp.variant((0.08, 0.12), (0, 0, 0.01, 0.01)) == {
        "masspole": [0.08, 0.12], "noise": [0.0, 0.0, 0.01, 0.01], "friction_cart": 5e-4, "friction_pole": 2e-6}
    nominal = parse_config({"gp": {"plant": "nominal"}}).gp
    assert "friction_cart" not in nominal.variant((0.08, 0.12), (0, 0, 0, 0))
    assert cfg.gp.enabled is True  # the shipped certificates take the GP band
    assert parse_config({"gp": {"enabled": False}}).gp.enabled is False  # the robust certificate, one switch


def test_plan_wide_names_its_stored_p_and_an_unknown_source_is_refused_by_field():
    import numpy as np

    from shieldkit.offline import _data_lyapunov
    from shieldkit.synthesis.plan_lyapunov import PLAN_P, PLAN_P_WIDE

    lmi = {"P_lqr": np.eye(4), "K_lqr": np.ones(4)}
    wide = parse_config({"lyapunov": {"source": "plan-wide"}})
    assert np.array_equal(_data_lyapunov(wide, lmi)[0], PLAN_P_WIDE)
    assert np.array_equal(_data_lyapunov(parse_config({}), lmi)[0], PLAN_P)
    assert np.all(np.linalg.eigvalsh(PLAN_P_WIDE) > 0) and np.array_equal(PLAN_P_WIDE, PLAN_P_WIDE.T)
    with pytest.raises(ConfigError, match="lyapunov.source"):
        parse_config({"lyapunov": {"source": "plan-huge"}})
