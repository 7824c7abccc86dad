"""Known-answer policies for the formal check and the Monte Carlo / falsification runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from verify_cases import constant_net, sampled_artifact

from shieldkit.safety.artifact import read_artifact
from shieldkit.verify.adversarial import falsify_policy
from shieldkit.verify.policy_check import ball_volume_share, check_policy, failing_table
from shieldkit.verify.policy_io import policy_from_network, table_policy
from shieldkit.verify.robustness import proportion_ci, robustness_sweep

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    return read_artifact(sampled_artifact(tmp_path_factory.mktemp("v") / "ideal", ideal=True))


@pytest.fixture(scope="module")
def sampled(tmp_path_factory):
    return read_artifact(sampled_artifact(tmp_path_factory.mktemp("v") / "sampled"))


def test_cell_volumes_sum_to_the_whole_set(ideal):
    v = ball_volume_share(ideal, np.arange(ideal.grid.n_cells))
    assert v.sum() == pytest.approx(1.0, abs=2e-3)  # the grid covers V(c_n); midpoint rule on boundary cells


def test_the_certified_backup_gets_the_whole_set_certified(ideal):
    pol = table_policy(ideal, np.maximum(ideal.cell_backup, 0))
    ck = check_policy(pol, ideal)
    assert (ck.status == 0).all() and ck.flagged_share == 0 and ck.plan_share == 0
    assert ck.certified_share == pytest.approx(1.0, abs=2e-3)
    assert ck.invariant_level == pytest.approx(ideal.c_n) and len(ck.failing_at_cn) == 0
    assert ck.exact_cells == 1.0


def test_the_backup_as_a_network_is_certified_too(ideal):
    """A network reproducing the table action on every cell center: the bounds must agree
    wherever the network is constant over the cell; this one is (a constant policy on an
    artifact whose table says "push +x" everywhere it is needed)."""
    pol = policy_from_network(constant_net(1), {"kind": "q", "obs_dim": 4, "n_actions": 2})
    tab = table_policy(ideal, np.ones(ideal.grid.n_cells, np.int64))
    a, b = check_policy(pol, ideal), check_policy(tab, ideal)
    assert (a.possible == b.possible).all() and (a.status == b.status).all()
    assert a.certified_share == pytest.approx(b.certified_share)


def test_always_push_plus_x_is_unsafe_unshielded_and_safe_shielded(ideal, sampled):
    pol = policy_from_network(constant_net(1), {"kind": "q", "obs_dim": 4, "n_actions": 2})
    ck = check_policy(pol, ideal)
    assert (ck.possible == np.array([False, True])).all()
    flagged = ck.status == 1
    assert flagged.any() and ck.flagged_share > 0.2
    assert (~ck.admissible[flagged, 1]).all() and (ck.admissible[ck.status == 0, 1]).all()
    assert ck.invariant_level is None or ck.invariant_level < ideal.c_n
    rows = failing_table(ck, ideal, limit=3)
    assert rows and all(r["possible"] == [1] and 1 not in r["admissible"] and r["proved"] for r in rows)
    # Monte Carlo on the sampled (physical) table: unshielded it always falls, shielded never
    rob = robustness_sweep(pol, sampled, n_episodes=10, noise_levels=(0.0, 1.0), masspoles=(0.08, 0.12),
                           lengths=(0.5,))
    off = [r for r in rob if not r.shielded]
    on = [r for r in rob if r.shielded and r.in_box]
    assert all(r.terminations == r.n and r.mean_length < 30 for r in off)
    assert all(r.terminations == 0 and r.successes == r.n and r.intervention_rate > 0.2 for r in on)


def test_falsification_breaks_push_plus_x_not_the_shield(sampled):
    pol = policy_from_network(constant_net(1), {"kind": "q", "obs_dim": 4, "n_actions": 2})
    w0 = falsify_policy(pol, sampled, shielded=False, horizon=100, popsize=3, maxiter=2)
    w1 = falsify_policy(pol, sampled, shielded=True, horizon=100, popsize=3, maxiter=2)
    assert w0.terminated and w0.score > 1
    assert not w1.terminated and w1.score <= 1
    assert w0.evaluations == w1.evaluations > 0


def test_wilson_and_clopper_pearson_intervals():
    lo, hi, clo, chi = proportion_ci(0, 20)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.1611, abs=1e-3)
    assert clo == 0.0 and chi == pytest.approx(0.1684, abs=1e-3)
    lo, hi, _, _ = proportion_ci(20, 20)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.8389, abs=1e-3)
