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
