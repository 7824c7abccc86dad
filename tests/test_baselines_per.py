"""Sum tree and prioritized replay: sampling frequencies, exact importance weights, β schedule."""

import numpy as np
import pytest
import torch
from scipy.stats import chisquare

from shieldkit.agents.buffers import Batch, ReplayBuffer
from shieldkit.agents.per import PrioritizedReplay, SumTree


def _filled(n, **kw):
    buf = PrioritizedReplay(n, 4, **kw)
    for i in range(n):
        buf.add(np.full(4, i, np.float32), i % 2, float(i), np.full(4, i + 1, np.float32), False)
    return buf


def test_sum_tree_sums_and_duplicate_updates():
    t = SumTree(6)  # 8 leaves internally, 2 unused
    t.update([0, 1, 2, 3, 4, 5], [1.0, 2.0, 3.0, 4.0, 0.0, 10.0])
    assert t.total == 20.0
    t.update([2, 2, 5], [7.0, 5.0, 1.0])  # a repeated slot keeps its last value
    assert t.leaves.tolist() == [1.0, 2.0, 5.0, 4.0, 0.0, 1.0]
    assert t.total == 13.0
    assert t.nodes[8 // 2 + 1] == 5.0 + 4.0  # parent of leaves 2 and 3
    # interval boundaries: slot i owns [cumsum_{i-1}, cumsum_i)
    assert t.find([0.0, 0.999, 1.0, 2.999, 3.0, 7.999, 8.0, 11.999, 12.0, 12.999]).tolist() == [
        0, 0, 1, 1, 2, 2, 3, 3, 5, 5]
    with pytest.raises(ValueError):
        t.update([0], [-1.0])
    with pytest.raises(IndexError):
        t.update([6], [1.0])


def test_sum_tree_frequencies_match_priorities():
    pri = np.array([1.0, 2.0, 3.0, 4.0, 0.0, 10.0, 0.5])
    t = SumTree(len(pri))
    t.update(np.arange(len(pri)), pri)
    rng = np.random.default_rng(12345)
    idx = t.find(rng.random(50_000) * t.total)
    counts = np.bincount(idx, minlength=len(pri))
    assert counts[4] == 0  # zero priority: never drawn
    nz = pri > 0
    expected = pri[nz] / pri[nz].sum() * len(idx)
    assert chisquare(counts[nz], expected).pvalue > 0.01


def test_prioritized_sample_frequencies_match_priorities():
    buf = _filled(5, alpha=1.0)
    buf.update_priorities(np.arange(5), np.array([1.0, 2.0, 3.0, 4.0, 5.0]) - 1e-6)
    rng = np.random.default_rng(7)
    counts = np.zeros(5)
    for _ in range(400):
        counts += np.bincount(buf.sample(32, rng).indices.numpy(), minlength=5)
    expected = np.arange(1, 6) / 15 * counts.sum()
    assert chisquare(counts, expected).pvalue > 0.01


def test_importance_weights_exact():
    # α = 1, priorities 1, 2, 4 -> P = 1/7, 2/7, 4/7; n = 3, β = 0.5:
    # w = (3P)^(-1/2) = sqrt(7/3), sqrt(7/6), sqrt(7/12); divided by the max sqrt(7/3): 1, 1/√2, 1/2.
    buf = _filled(3, alpha=1.0, eps=1e-6)
    td = torch.tensor([1.0, -2.0, 4.0], dtype=torch.float64)  # the sign of δ does not matter
    buf.update_priorities(torch.tensor([0, 1, 2]), td - 1e-6 * td.sign())
    assert buf.tree.leaves.tolist() == pytest.approx([1.0, 2.0, 4.0], abs=1e-12)
    w = buf.importance_weights([2, 1, 0, 0], beta=0.5)
    assert w == pytest.approx([0.5, 2 ** -0.5, 1.0, 1.0], rel=1e-6)
    # α = 0.5 squashes priorities: p = sqrt(raw) -> 1, √2, 2; β = 1: w = p_min / p
    buf = _filled(3, alpha=0.5, eps=1e-6)
    buf.update_priorities([0, 1, 2], np.array([1.0, 2.0, 4.0]) - 1e-6)
    assert buf.importance_weights([0, 1, 2], beta=1.0) == pytest.approx([1.0, 2 ** -0.5, 0.5], rel=1e-6)


def test_sample_returns_batch_with_weights_and_slots():
    buf = _filled(4, alpha=0.6)
    buf.update_priorities([0, 1, 2, 3], [0.1, 0.2, 0.3, 10.0])
    b = buf.sample(8, torch.Generator().manual_seed(0))
    assert isinstance(b, Batch)
    assert b.obs.shape == (8, 4) and b.weights.dtype == torch.float32
    assert torch.equal(b.obs[:, 0].long(), b.indices)  # obs rows come from the drawn slots
    assert (b.weights > 0).all() and (b.weights <= 1).all()
    # the least-priority slot (0) carries the max weight 1
    w0 = buf.importance_weights([0], buf.beta)
    assert w0[0] == pytest.approx(1.0)


def test_beta_anneals_linearly_to_one():
    buf = _filled(4, beta0=0.4, beta_steps=4)
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(6):
        seen.append(buf.beta)
        buf.sample(2, rng)
    assert seen == pytest.approx([0.4, 0.55, 0.7, 0.85, 1.0, 1.0])


def test_new_transitions_get_max_priority():
    buf = _filled(4, alpha=0.5)
    buf.update_priorities([1], [8.0])
    buf.add(np.zeros(4), 0, 0.0, np.zeros(4), True)  # overwrites slot 0 (ring)
    assert buf.tree.leaves[0] == pytest.approx((8.0 + 1e-6) ** 0.5)
    assert isinstance(buf, ReplayBuffer) and len(buf) == 4
    with pytest.raises(ValueError):
        buf.update_priorities([0], [float("nan")])


def test_state_dict_round_trip_resamples_identically():
    a = _filled(6)
    a.update_priorities([0, 3, 5], [2.0, 0.1, 5.0])
    a.sample(4, np.random.default_rng(1))
    b = PrioritizedReplay(6, 4)
    b.load_state_dict(a.state_dict())
    assert b.n_sampled == a.n_sampled and b.max_priority == a.max_priority
    ba, bb = a.sample(16, np.random.default_rng(9)), b.sample(16, np.random.default_rng(9))
    assert torch.equal(ba.indices, bb.indices) and torch.equal(ba.weights, bb.weights)
