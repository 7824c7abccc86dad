"""The k-step decrease of the real plan-table artifact, falsified directly (verify/falsify_plant.py
``falsify_plan_decrease``): 10⁴ true starts in the annulus c_0 < V ≤ c_n, float32 measurements
with noise, each runs its cell's plan on the true plant at a pole mass from the box."""

import pytest

from shieldkit.safety.artifact import read_artifact
from shieldkit.synthesis.errors import ConfigError
from shieldkit.verify.falsify_plant import falsify_plan_decrease


@pytest.fixture(scope="module")
def art(ART):  # noqa: N803
    return read_artifact(ART)


@pytest.mark.parametrize("noise_mode", ["uniform", "vertex"])
def test_the_default_artifact_states_a_decrease_that_ten_thousand_plan_ends_confirm(art, noise_mode):
    assert art.manifest.decrease_epsilon is not None and art.c_0 < art.c_n  # a decrease is stated
    rep = falsify_plan_decrease(art, n_starts=10_000, seed=3, noise_mode=noise_mode)
    assert rep["n_without_plan"] == 0 and rep["n_terminated"] == 0 and rep["n_outside_set"] == 0
    assert rep["n_violations"] == 0 and rep["worst_ratio"] <= 1.0 and rep["sound"]


def test_a_false_decrease_claim_is_caught(art, monkeypatch):
    """The same starts against a claimed ε = 0.3 (V drops by 30 % over every plan): refuted."""
    import shieldkit.verify.falsify_shield as fs

    monkeypatch.setattr(fs, "artifact_decrease", lambda a: (float(a.c_0), 0.3))
    rep = falsify_plan_decrease(art, n_starts=10_000, seed=3)
    assert rep["n_violations"] > 100 and rep["worst_ratio"] > 1.0 and not rep["sound"]


def test_no_stated_decrease_or_a_bad_noise_mode_is_refused(art, monkeypatch):
    import shieldkit.verify.falsify_shield as fs

    with pytest.raises(ConfigError, match="noise_mode"):
        falsify_plan_decrease(art, n_starts=10, noise_mode="gaussian")
    monkeypatch.setattr(fs, "artifact_decrease", lambda a: None)
    with pytest.raises(ConfigError, match="no k-step decrease"):
        falsify_plan_decrease(art, n_starts=10)
