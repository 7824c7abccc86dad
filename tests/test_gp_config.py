"""The [gp] section (shieldkit/config.py): beta_mode and its parameters, validated with messages that name
the field; fit_kwargs / collect_kwargs hand exactly them to fit_gp_band / collect_model_errors."""

import pytest

from shieldkit.config import parse_config
from shieldkit.synthesis.errors import ConfigError


def test_defaults_are_the_uniform_rkhs_band_on_the_sign_feature():
    gc = parse_config({}).gp
    assert gc.feature_index == (2, 3, 4, 5) and gc.resolved_beta_mode() == "rkhs"
    kw = gc.fit_kwargs()
    assert kw == {"feature_index": (2, 3, 4, 5), "beta": None, "confidence": 0.99, "beta_mode": "rkhs",
                  "max_points": 400, "n_points": None, "rkhs_norm": 10.0, "noise_subgaussian": None}
    assert gc.collect_kwargs() == {"exploration": 0.2, "zero_velocity_probes": 0.15}


@pytest.mark.parametrize(("gp", "words"), [
    ({"beta": 2.0}, "beta_mode = 'fixed'"),
    ({"beta_mode": "fixed"}, "needs beta"),
    ({"beta_mode": "union"}, "union_points"),
    ({"rkhs_norm": None}, "rkhs_norm"),
    ({"beta_mode": "pointwise"}, "gp.beta_mode"),
    ({"rkhs_norm": -1.0}, "gp.rkhs_norm"),
    ({"noise_subgaussian": 0.0}, "gp.noise_subgaussian"),
    ({"union_points": 0, "beta_mode": "union"}, "gp.union_points"),
    ({"zero_velocity_probes": 1.0}, "gp.zero_velocity_probes"),
    ({"feature_index": [2, 3, 6]}, "gp.feature_index"),
])
def test_bad_values_name_the_field(gp, words):
    with pytest.raises(ConfigError, match=words.replace("(", r"\(")):
        parse_config({"gp": gp})


def test_the_other_modes_pass_their_parameters():
    u = parse_config({"gp": {"beta_mode": "union", "union_points": 1000}}).gp.fit_kwargs()
    assert u["beta_mode"] == "union" and u["n_points"] == 1000 and u["rkhs_norm"] is None
    f = parse_config({"gp": {"beta_mode": "fixed", "beta": 2.5}}).gp.fit_kwargs()
    assert f["beta"] == 2.5 and f["beta_mode"] == "fixed"
    legacy = parse_config({"gp": {"beta_mode": None, "beta": 2.0}}).gp  # None: fixed with a beta
    assert legacy.resolved_beta_mode() == "fixed"
    assert parse_config({"gp": {"beta_mode": None}}).gp.resolved_beta_mode() == "bonferroni"
    r = parse_config({"gp": {"noise_subgaussian": 0.05, "rkhs_norm": 6.0}}).gp.fit_kwargs()
    assert r["noise_subgaussian"] == 0.05 and r["rkhs_norm"] == 6.0


def test_fit_kwargs_are_accepted_by_fit_gp_band():
    import numpy as np

    from shieldkit.safety.gp import fit_gp_band

    rng = np.random.default_rng(0)
    Z = np.column_stack([rng.normal(size=(40, 4)), rng.choice([-10.0, 10.0], 40)])
    G = np.zeros((40, 4))
    G[:, 1] = 1e-3 * np.sign(Z[:, 1]) + 1e-4 * Z[:, 2]
    G[:, 3] = 2e-3 * np.sign(Z[:, 1])
    kw = parse_config({"gp": {"max_points": 40}}).gp.fit_kwargs()
    b = fit_gp_band(Z, G, seed=0, n_restarts=0, **kw)
    assert b.beta_mode == "rkhs" and b.beta > 10.0 and b.feature_index == (2, 3, 4, 5)
