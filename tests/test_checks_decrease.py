"""`shieldkit falsify` tests the stated k-step decrease directly (shieldkit/checks.py)."""

from __future__ import annotations

from rich.console import Console

from shieldkit import checks
from shieldkit.safety.artifact import read_artifact
from shieldkit.verify.falsify_shield import artifact_decrease


def test_falsify_reports_the_decrease_check_of_the_default_artifact(ART):
    art = read_artifact(ART)
    assert artifact_decrease(art) is not None  # the default config states a decrease (c_0 < c_n)
    res = checks.falsify_artifact(ART, n_starts=400, horizon=20, adversarial=False, console=Console(quiet=True),
                                  show_json=False)
    for mode in ("uniform", "vertex"):
        dec = res[f"plan_decrease_{mode}"]
        assert dec["n_starts"] == 400 and dec["noise_mode"] == mode
        assert dec["sound"] and dec["n_violations"] == 0 and dec["worst_ratio"] <= 1.0
    assert res["flags"] == []


def test_a_failed_decrease_check_is_flagged(ART, monkeypatch):
    import shieldkit.verify.falsify_plant as fp

    real = fp.falsify_plan_decrease

    def broken(*a, **k):  # the real check, then a violation the report must not hide
        out = real(*a, **k)
        return {**out, "n_violations": 3, "sound": False}

    monkeypatch.setattr(fp, "falsify_plan_decrease", broken)
    res = checks.falsify_artifact(ART, n_starts=200, horizon=10, adversarial=False, console=Console(quiet=True),
                                  show_json=False)
    assert sum("k-step decrease" in f and "3 of 200" in f for f in res["flags"]) == 2
