"""Falsification on the true plant with the unmodeled effect (friction), through the real shield.

Known answers: a GP band fitted on the certified friction plant (Barto et al.'s constants, the
shipped config's) holds on that plant and is flagged on a plant with 10x the friction; a deliberately false k-step decrease claim is
flagged and the claim the plan certificate implies (V(x_k) <= c_n) is not; the friction
plant driven by the backup, a random and an adversarial agent through ``ShieldFilter``
(10 000 starts each) has no termination and no decision outside the set.
"""

from __future__ import annotations

import numpy as np
import pytest

from shieldkit.checks import falsify_artifact, falsify_flags
from shieldkit.safety.artifact import read_artifact
from shieldkit.safety.friction import friction_step
from shieldkit.synthesis.errors import ConfigError
from shieldkit.synthesis.plant import NOMINAL, step
from shieldkit.verify.falsify_plant import (
    PlantUnderTest,
    artifact_band,
    band_report,
    plant_from_option,
)
from shieldkit.verify.falsify_shield import falsify_shield

DEFAULT = PlantUnderTest(5e-4, 2e-6)  # the certified variant of the shipped config
TEN_X = PlantUnderTest(5e-3, 2e-5)


@pytest.fixture(scope="module")
def art(ART):  # noqa: N803
    return read_artifact(ART)


@pytest.fixture(scope="module")
def band(art):
    """The shipped artifact's own GP band, fitted on safe data of the certified friction plant."""
    b = artifact_band(art)
    assert b is not None  # the shipped plan artifact carries its band
    return b


def test_plant_under_test_is_the_nominal_step_without_friction_and_florian_with_it():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.2, 0.2, (64, 4))
    F = rng.choice([-10.0, 10.0], 64)
    pv = {"masspole": rng.uniform(0.08, 0.12, 64), "length": np.full(64, 0.5), "masscart": np.full(64, 1.0)}
    assert np.array_equal(PlantUnderTest().step(X, F, NOMINAL, pv), step(X, F, NOMINAL, **pv))
    want = friction_step(X, F, 5e-3, 2e-5, tau=0.02, gravity=9.8, **pv)
    assert np.array_equal(TEN_X.step(X, F, NOMINAL, pv), want)
    assert not np.allclose(want, step(X, F, NOMINAL, **pv))
    assert TEN_X.describe() == {"variant": "friction", "friction_cart": 5e-3, "friction_pole": 2e-5}


def test_plant_option_defaults_to_the_certified_variant_and_refuses_bad_input():
    assert plant_from_option("nominal") == PlantUnderTest()
    assert plant_from_option("friction", certified={"friction_cart": 0.02}) == PlantUnderTest(0.02, 5e-4)
    assert plant_from_option("friction", 0.3, 0.0) == PlantUnderTest(0.3, 0.0)
    with pytest.raises(ConfigError, match="nominal"):
        plant_from_option("mud")
    with pytest.raises(ConfigError, match="--plant friction"):
        plant_from_option("nominal", friction_cart=0.1)
    with pytest.raises(ConfigError, match="friction_cart"):
        PlantUnderTest(-0.1)


def test_band_holds_on_its_plant_and_flags_ten_times_the_friction(art, band):
    kw = dict(agent="backup", n_starts=1000, horizon=40, seed=1, band=band, n_band=2000)
    ok = falsify_shield(art, plant=DEFAULT, **kw)
    bad = falsify_shield(art, plant=TEN_X, **kw)
    assert ok.band["n_checked"] == 2000 and ok.band["verdict"] == "within the GP band"
    assert ok.band["fraction_outside"] <= ok.band["allowed_fraction"] and not ok.outside_band
    assert bad.outside_band and bad.band["fraction_outside"] > 0.9
    assert bad.band["outside_per_output"][0] == bad.band["outside_per_output"][2] == 0  # x, θ are exact
    assert any("outside the GP band" in f for f in falsify_flags("backup", bad))
    assert not any("GP band" in f for f in falsify_flags("backup", ok))


def test_band_report_counts_by_hand():
    class Band:  # μ = 0, σ = 1, β = 2: |g| <= 2 in every component
        beta, confidence, n_outputs = 2.0, 0.9, 4

        def predict(self, Z):
            return np.zeros((len(Z), 4)), np.ones((len(Z), 4))

    G = np.zeros((10, 4))
    G[0, 1], G[1, 3], G[2, 3] = 2.5, -3.0, 1.9
    r = band_report(Band(), np.zeros((10, 5)), G)
    assert (r["n_outside"], r["outside_per_output"], r["max_ratio"]) == (2, [0, 1, 0, 1], 1.5)
    assert r["fraction_outside"] == pytest.approx(0.2) and r["verdict"] == "outside the GP band"
    assert band_report(Band(), np.zeros((8, 5)), G[2:])["verdict"] == "within the GP band"


def test_decrease_check_flags_a_false_claim_and_passes_the_implied_one(art):
    c0 = 0.3 * art.c_n
    kw = dict(agent="backup", n_starts=1500, horizon=80, seed=2, plant=DEFAULT)
    false = falsify_shield(art, decrease=(c0, 0.5), **kw)  # V halves over every plan: not certified
    implied = falsify_shield(art, decrease=(c0, 1.0 - art.c_n / c0), **kw)  # V(x_k) <= c_n: certified
    assert false.decrease["n_checked"] > 100 and false.n_decrease_violations > 0 and not false.sound
    assert any("k-step decrease fails" in f for f in falsify_flags("backup", false))
    assert implied.decrease["n_checked"] == false.decrease["n_checked"]  # same seed, same runs
    assert implied.n_decrease_violations == 0 and implied.decrease["worst_ratio"] <= 1.0


@pytest.mark.parametrize(("agent", "noise_mode"), [("backup", "uniform"), ("random", "uniform"),
                                                   ("adversarial", "vertex")])
def test_friction_plant_through_the_shield_has_no_termination_and_no_outside_decision(art, agent, noise_mode):
    rep = falsify_shield(art, agent=agent, n_starts=10_000, horizon=60, seed=3, noise_mode=noise_mode, plant=DEFAULT,
                         decrease=(0.3 * art.c_n, 1.0 - 1 / 0.3))
    assert rep.plant["variant"] == "friction" and rep.n_starts == 10_000
    assert rep.n_terminated == 0 and rep.n_decision_exits == 0 and rep.n_outside_decisions == 0
    assert rep.n_decrease_violations == 0 and rep.sound
    if agent != "backup":
        assert rep.intervention_rate > 0.05  # the shield did act


def test_falsify_command_flags_friction_beyond_the_certified_variant(ART, capsys):  # noqa: N803
    res = falsify_artifact(ART, n_starts=300, horizon=30, adversarial=False, plant="friction", friction_cart=0.1,
                           friction_pole=5e-3)
    assert res["plant_within_certified_bounds"] is False and res["plant"]["friction_cart"] == 0.1
    assert any("more friction than the certified variant" in f for f in res["flags"])
    nominal = falsify_artifact(ART, n_starts=300, horizon=30, adversarial=False)
    assert nominal["flags"] == [] and nominal["plant_within_certified_bounds"] is True
    assert "more friction" in capsys.readouterr().out
