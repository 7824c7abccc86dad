"""C51 projection and QR-DQN quantile Huber loss against hand computations."""

import numpy as np
import pytest
import torch

from shieldkit.agents.distributional import (
    c51_loss,
    c51_project,
    c51_support,
    quantile_huber_loss,
    quantile_midpoints,
    quantile_target,
)

# Support 0,1,2,3,4 (Δz = 1) so every shifted atom's split can be done in one's head.
Z5 = c51_support(0.0, 4.0, 5)


def test_support_and_midpoints():
    assert Z5.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert quantile_midpoints(4).tolist() == [0.125, 0.375, 0.625, 0.875]
    with pytest.raises(ValueError):
        c51_support(1.0, 1.0, 5)


def test_c51_projection_worked_example():
    p = torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.0],
                      [0.1, 0.2, 0.3, 0.4, 0.0],
                      [0.2, 0.2, 0.2, 0.2, 0.2],
                      [0.2, 0.2, 0.2, 0.2, 0.2]])
    r = torch.tensor([0.5, 2.3, 10.0, -10.0])
    d = torch.tensor([0.0, 1.0, 0.0, 0.0])
    out = c51_project(p, r, d, 0.5, Z5)
    # Row 0: T̂z = 0.5 + 0.5 z = 0.5, 1.0, 1.5, 2.0, 2.5.
    #   p0=.1 at 0.5 -> .05 to atom 0, .05 to atom 1;  p1=.2 at 1.0 -> .2 to atom 1;
    #   p2=.3 at 1.5 -> .15 to atoms 1 and 2;          p3=.4 at 2.0 -> .4 to atom 2;  p4 = 0.
    # Row 1: terminal, every atom lands at r = 2.3 -> .7 to atom 2, .3 to atom 3.
    # Row 2: all above v_max -> clipped to 4.  Row 3: all below v_min -> clipped to 0.
    expected = torch.tensor([[0.05, 0.40, 0.55, 0.0, 0.0],
                             [0.0, 0.0, 0.7, 0.3, 0.0],
                             [0.0, 0.0, 0.0, 0.0, 1.0],
                             [1.0, 0.0, 0.0, 0.0, 0.0]])
    assert torch.allclose(out, expected, atol=1e-6)


def test_c51_projection_conserves_mass():
    g = torch.Generator().manual_seed(0)
    support = c51_support(-10.0, 10.0, 51)
    p = torch.softmax(torch.randn(256, 51, generator=g) * 3, dim=1)
    r = torch.randn(256, generator=g) * 8
    d = (torch.rand(256, generator=g) < 0.3).float()
    out = c51_project(p, r, d, 0.99, support)
    assert (out >= 0).all()
    assert torch.allclose(out.sum(1), torch.ones(256), atol=1e-5)
    # Linear splitting keeps the mean when nothing is clipped: E[Φ T̂Z] = r + γ(1-d) E[Z].
    p_mid = torch.zeros(256, 51)
    p_mid[:, 15:36] = torch.softmax(torch.randn(256, 21, generator=g), dim=1)  # atoms in [-4, 4]
    r_mid = torch.rand(256, generator=g) * 4 - 2
    out = c51_project(p_mid, r_mid, d, 0.99, support)
    mean_in = r_mid + 0.99 * (1 - d) * (p_mid * support).sum(1)
    assert torch.allclose((out * support).sum(1), mean_in, atol=1e-4)


def test_c51_loss_is_cross_entropy():
    logits = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    target = torch.tensor([[1.0, 0.0], [0.25, 0.75]])
    per = c51_loss(logits, target, reduction="none")
    lse = np.log(np.e + 1.0)
    assert per[0].item() == pytest.approx(np.log(2.0))
    assert per[1].item() == pytest.approx(-(0.25 * (1 - lse) + 0.75 * (0 - lse)))
    assert c51_loss(logits, target).item() == pytest.approx(per.mean().item())


def _loop_qr_loss(pred, target, taus, kappa):
    """Direct transcription of Dabney et al. eq. 10 with Python loops and floats."""
    out = []
    for b in range(len(pred)):
        total = 0.0
        for i, t in enumerate(taus):
            acc = 0.0
            for tj in target[b]:
                u = tj - pred[b][i]
                h = 0.5 * u * u if abs(u) <= kappa else kappa * (abs(u) - 0.5 * kappa)
                acc += abs(t - (1.0 if u < 0 else 0.0)) * h / kappa
            total += acc / len(target[b])
        out.append(total)
    return out


def test_quantile_huber_loss_single_value():
    # u = 2, Huber(κ=1) = 1.5, weight |0.5 − 0| = 0.5 -> 0.75; negative u uses |τ − 1|.
    got = quantile_huber_loss(torch.tensor([[0.0]]), torch.tensor([[2.0]]), torch.tensor([0.5]))
    assert got.item() == pytest.approx(0.75)
    got = quantile_huber_loss(torch.tensor([[0.0]]), torch.tensor([[-0.5]]), torch.tensor([0.25]))
    assert got.item() == pytest.approx(0.75 * 0.125)


@pytest.mark.parametrize("kappa", [1.0, 0.5, 2.0])
def test_quantile_huber_loss_matches_loop(kappa):
    rng = np.random.default_rng(3)
    pred = rng.normal(size=(5, 4)) * 2
    target = rng.normal(size=(5, 6)) * 2
    taus = quantile_midpoints(4)
    got = quantile_huber_loss(torch.tensor(pred), torch.tensor(target), taus, kappa, reduction="none")
    want = _loop_qr_loss(pred.tolist(), target.tolist(), taus.tolist(), kappa)
    assert np.allclose(got.numpy(), want, rtol=1e-6)
    mean = quantile_huber_loss(torch.tensor(pred), torch.tensor(target), taus, kappa)
    assert mean.item() == pytest.approx(float(np.mean(want)))


def test_quantile_loss_gradient_only_through_prediction():
    pred = torch.zeros(1, 2, requires_grad=True)
    target = torch.tensor([[1.0, 1.0]], requires_grad=True)
    quantile_huber_loss(pred, target, quantile_midpoints(2)).backward()
    assert target.grad is None and pred.grad is not None
    # u = 1 for both: d/dpred_i of τ_i · ½u² summed over the mean of 2 targets = −τ_i · u.
    assert torch.allclose(pred.grad, torch.tensor([[-0.25, -0.75]]))


def test_quantile_target():
    q = torch.tensor([[1.0, 2.0], [1.0, 2.0]])
    out = quantile_target(q, torch.tensor([1.0, 1.0]), torch.tensor([0.0, 1.0]), 0.5)
    assert out.tolist() == [[1.5, 2.0], [1.0, 1.0]]
