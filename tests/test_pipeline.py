"""End to end: the offline pipeline writes a certified continuous-force artifact, and the
shield built from it alone keeps a random agent alive on the true plant (mismatch + noise)."""

import numpy as np
import pytest
from rich.console import Console

from shieldkit.config import parse_config
from shieldkit.pipeline import falsify_artifact, shield_demo, synthesize
from shieldkit.safety.artifact import read_artifact
from shieldkit.stages import read_stage


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    # GP off and the one-step table on a coarse grid keep this test short (the discrete backup
    # plans are tested end to end in test_shield.py); the continuous grid is the default
    cfg = parse_config({"gp": {"enabled": False},
                        "certify": {"discrete_backup": "table", "cells": [10, 10, 10, 10], "refine": 0}})
    synthesize(cfg, out, "all", Console(quiet=True))
    return out


def test_discrete_certificate_is_reported_and_no_empty_artifact_is_written(run_dir):
    meta, _ = read_stage(run_dir, "certify")
    assert meta["c_n"] >= 0 and meta["n_cells"] == 10**4
    if meta["c_n"] == 0:
        assert not (run_dir / "discrete").exists()


def test_continuous_artifact_is_certified_non_empty_and_readable(run_dir):
    art = read_artifact(run_dir / "continuous")
    assert art.manifest.action_space.kind == "continuous"
    assert art.c_n > 0
    assert art.manifest.uncertainty["masspole"] == (0.08, 0.12)
    assert np.allclose(art.noise_bound, [0, 0, 0.01, 0.01])
    # the certified set lies inside the termination box
    half = np.sqrt(art.c_n * np.diag(np.linalg.inv(art.P)))
    assert half[0] <= 2.4 and half[2] <= 0.2095


def test_falsification_finds_no_exit_from_the_certified_set(run_dir):
    res = falsify_artifact(run_dir / "continuous", n_starts=10_000, horizon=300, adversarial=True,
                           console=Console(quiet=True))
    for rep in (res["falsification"], res["adversarial"]):  # uniform starts; boundary starts
        assert rep["n_starts"] == 10_000
        assert rep["n_exits"] == 0 and rep["n_terminated"] == 0
        assert rep["max_v_ratio"] <= 1.0 + 1e-9  # shell starts lie on V = c_n up to rounding


def test_shield_keeps_a_random_agent_alive_and_the_bare_agent_falls(run_dir):
    res = shield_demo(run_dir / "continuous", episodes=10, console=Console(quiet=True))
    assert res["shielded"]["terminations"] == 0
    assert res["shielded"]["mean_length"] == 500
    assert res["unshielded"]["terminations"] == 10  # so the test cannot pass vacuously


def test_falsify_says_when_the_plant_is_outside_the_certified_bounds(run_dir):
    quiet = Console(quiet=True)
    inside = falsify_artifact(run_dir / "continuous", n_starts=200, horizon=20, masspole=(0.09, 0.11),
                              adversarial=False, console=quiet)
    outside = falsify_artifact(run_dir / "continuous", n_starts=200, horizon=20, masspole=(0.3, 0.3),
                               adversarial=False, console=quiet)
    assert inside["plant_within_certified_bounds"] is True
    assert outside["plant_within_certified_bounds"] is False


@pytest.mark.parametrize(
    "variant,field",
    [
        ({"force_gain": 0.3}, "force_gain"),
        ({"noise": [0.0, 0.0, 0.2, 0.2]}, "noise_bound"),
        ({"noise": [0.0, 0.0, 0.05, 0.02]}, "noise_bound"),  # the paper's noise is 5x the certified
        ({"masspole": [0.01, 0.02]}, "masspole"),  # drawn per episode, caught at construction/reset
    ],
)
def test_wrapper_refuses_a_plant_outside_the_certificate(run_dir, variant, field):
    from shieldkit.safety.variants import make_true_plant
    from shieldkit.safety.wrapper import ShieldWrapper
    from shieldkit.synthesis.errors import ArtifactError

    env = make_true_plant({"continuous": True, **variant})
    with pytest.raises(ArtifactError, match=field):
        shielded = ShieldWrapper(env, run_dir / "continuous")
        for seed in range(5):
            shielded.reset(seed=seed)


def test_wrapper_checks_every_episode_draw(run_dir):
    from shieldkit.safety.variants import make_true_plant
    from shieldkit.safety.wrapper import ShieldWrapper
    from shieldkit.synthesis.errors import ArtifactError

    # the interval straddles the certified one: construction sees the midpoint (inside),
    # a later reset draws outside and must be refused before the episode starts
    env = ShieldWrapper(make_true_plant({"continuous": True, "masspole": [0.09, 0.14]}), run_dir / "continuous")
    with pytest.raises(ArtifactError, match="masspole"):
        for seed in range(50):
            env.reset(seed=seed)


def test_an_edited_manifest_number_is_refused(run_dir, tmp_path):
    import json
    import shutil

    from shieldkit.synthesis.errors import ArtifactError

    copy = tmp_path / "edited"
    shutil.copytree(run_dir / "continuous", copy)
    read_artifact(copy)  # the untouched copy reads
    m = json.loads((copy / "manifest.json").read_text())
    m["c_n"] = 10 * m["c_n"]  # a larger claimed safe set, still passes every sanity check
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ArtifactError, match="manifest.integrity"):
        read_artifact(copy)


def test_the_artifact_states_its_assumption_and_inspect_prints_it(run_dir):
    """gp.enabled = false: the robust statement, worst-case parts only, no plant variant."""
    import io

    from shieldkit.summaries import inspect_artifact

    m = read_artifact(run_dir / "continuous").manifest
    assert m.assumption["kind"] == "robust" and m.assumption["probabilistic"] == []
    assert "pole mass in [0.08, 0.12] kg" in m.assumption["statement"]
    assert m.plant_variant == {}
    buf = io.StringIO()
    inspect_artifact(run_dir / "continuous", console=Console(file=buf, width=200))
    out = buf.getvalue()
    assert "assumption" in out and "robust" in out and "worst case" in out and "sensor noise" in out
