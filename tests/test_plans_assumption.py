"""The certificate's stated assumption (shieldkit/assumptions.py): robust vs GP, which parts are
worst case and which probabilistic, and the plant variant the GP data came from."""

from shieldkit.assumptions import assumption, plant_variant
from shieldkit.config import RunConfig, parse_config

GP_META = {"confidence": 0.99, "beta": 3.02, "beta_mode": "bonferroni", "assumption": "g is a sample of the fitted GP"}


def test_robust_statement_is_worst_case_only():
    a = assumption(RunConfig(), None, certificate="V(c_n) is invariant under the backup plans")
    assert a["kind"] == "robust" and a["probabilistic"] == []
    assert "pole mass in [0.08, 0.12] kg" in a["statement"] and "frictionless" in a["statement"]
    assert any("sensor noise" in w for w in a["worst_case"]) and any("float32" in w for w in a["worst_case"])
    assert plant_variant(RunConfig(), gp_used=False) == {}


def test_gp_statement_names_the_confidence_the_variant_and_the_decrease():
    cfg = RunConfig()
    a = assumption(cfg, GP_META, certificate="V(c_n) is invariant under the backup plans",
                   decrease="every plan from c_0 < V <= c_n ends with V <= 0.95 V(x_0)")
    assert a["kind"] == "gp" and a["confidence"] == 0.99
    assert a["statement"].startswith("V(c_n) is invariant under the backup plans with probability >= 0.99 "
                                     "under the GP model of the friction residual")
    assert "every sensor noise within delta" in a["statement"] and a["decrease"] in a["statement"]
    assert "on the nominal frictionless plant itself (g = 0) it holds worst case" in a["statement"]
    assert len(a["probabilistic"]) == 1 and "g is a sample of the fitted GP" in a["probabilistic"][0]
    assert not any("GP" in w for w in a["worst_case"])
    v = plant_variant(cfg, gp_used=True)
    assert v["name"] == "friction" and v["friction_cart"] == 5e-4 and v["env_id"] == "shieldkit/CartPoleFriction-v0"
    vc = plant_variant(cfg, gp_used=True, continuous=True)
    assert vc["env_id"] == "shieldkit/CartPoleContinuousFriction-v0" and vc["friction_pole"] == 2e-6
    assert "continuous certificate: |mu| + beta sigma" in a["probabilistic"][0]


def test_uncertain_length_and_gain_are_listed():
    cfg = parse_config({"uncertainty": {"length": [0.45, 0.55], "force_gain": [0.9, 1.1]}})
    a = assumption(cfg, None, certificate="x")
    assert "pole half-length in [0.45, 0.55] m" in a["worst_case"][0] and "force gain in [0.9, 1.1]" in a["statement"]


def test_gp_statement_states_the_sign_feature_and_the_rkhs_parameters():
    meta = {"confidence": 0.99, "beta": 17.3, "beta_mode": "rkhs", "assumption": "uniformly over every input",
            "features": ["theta", "theta_dot", "u", "sgn_x_dot"],
            "fit": {"rkhs": {"rkhs_norm": [10.0, 10.0, 10.0, 10.0], "noise_subgaussian": None}}}
    a = assumption(RunConfig(), meta, certificate="V(c_n) is invariant under the backup plans")
    assert "rkhs" in a["statement"] and "17.3" in a["statement"]
    text = " ".join(a["probabilistic"])
    assert "sgn_x_dot" in text and "0 included" in text and "B = 10" in text and "fitted noise std" in text
    meta["fit"]["rkhs"]["noise_subgaussian"] = [0.0, 0.02, 0.0, 0.03]
    assert "R = 0.03-sub-Gaussian" in " ".join(assumption(RunConfig(), meta, certificate="x")["probabilistic"])
