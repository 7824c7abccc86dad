"""Bound propagation: IBP and CROWN enclose dense samples; CROWN is tighter; the rewritten
chains equal the networks; action sets equal an exact MILP answer on a tiny network."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import Bounds, LinearConstraint, milp
from torch import nn
from verify_cases import TinyQ, sampled_artifact

from shieldkit.agents.networks import build_network, default_spec
from shieldkit.safety.artifact import read_artifact
from shieldkit.verify.bounds import (
    BoundsError,
    crown_bounds,
    ibp_bounds,
    network_to_chain,
    pairwise_spec,
)
from shieldkit.verify.policy_check import action_sets
from shieldkit.verify.policy_io import policy_from_network

torch.set_num_threads(1)


def _samples(c, G, n=3000, seed=0):
    g = torch.Generator().manual_seed(seed)
    e = torch.rand(n, G.shape[-1], generator=g, dtype=torch.float64) * 2 - 1
    e[:16] = torch.sign(e[:16])  # some vertices
    return c[:, None, :] + torch.einsum("nik,sk->nsi", G, e)


@pytest.mark.parametrize("act", [nn.ReLU, nn.Tanh])
def test_dense_samples_lie_inside_ibp_and_crown(act):
    torch.manual_seed(1)
    net = TinyQ(hidden=(16, 16), act=act)
    pol = policy_from_network(net, {"kind": "q", "obs_dim": 4, "n_actions": 2})
    N = 40
    c = torch.randn(N, 4, dtype=torch.float64)
    G = torch.rand(N, 4, 6, dtype=torch.float64) * 0.3  # zonotopes with 6 generators
    x = _samples(c, G)
    y = pol.chain.forward(x.reshape(-1, 4)).reshape(N, -1, 2)
    il, ih = ibp_bounds(pol.chain, c, G)
    cl, ch = crown_bounds(pol.chain, c, G)
    S, _ = pairwise_spec(2)
    dl, dh = crown_bounds(pol.chain, c, G, S)
    d = y @ S.T
    eps = 1e-9
    assert (y >= il[:, None] - eps).all() and (y <= ih[:, None] + eps).all()
    assert (y >= cl[:, None] - eps).all() and (y <= ch[:, None] + eps).all()
    assert (d >= dl[:, None] - eps).all() and (d <= dh[:, None] + eps).all()
    assert (ch - cl).mean() < 0.8 * (ih - il).mean()  # CROWN tighter on average
    assert ((ch - cl) <= (ih - il) + 1e-9).float().mean() > 0.9


@pytest.mark.parametrize("kind", ["q", "dueling", "qr"])
def test_chain_equals_contract_network_and_bounds_hold(kind):
    torch.manual_seed(2)
    spec = default_spec(kind, hidden=(32, 32), stream_hidden=16, n_quantiles=5 if kind == "qr" else None)
    net = build_network(spec)
    chain = network_to_chain(net, spec)
    x = torch.randn(200, 4)
    assert torch.allclose(chain.forward(x.double()), net.q_values(x).double(), atol=1e-5)
    c, G = torch.zeros(1, 4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)[None] * 0.2
    lo, hi = crown_bounds(chain, c, G)
    y = chain.forward(_samples(c, G)[0])
    assert (y >= lo - 1e-9).all() and (y <= hi + 1e-9).all()


def test_c51_is_refused_with_a_clear_error():
    spec = default_spec("c51", hidden=(8,), n_atoms=5, v_min=0.0, v_max=1.0)
    with pytest.raises(BoundsError, match="c51"):
        network_to_chain(build_network(spec), spec)


def _milp_range(chain, lo_y, hi_y, row):
    """Exact min and max of row·f(y) over the box [lo_y, hi_y] (big-M ReLU MILP, HiGHS)."""
    Ws, bs = [w.numpy() for w in chain.weights], [b.numpy() for b in chain.biases]
    d = lo_y.size
    # variables: y (d), then per hidden layer: z (n), h (n), s (n)
    sizes = [w.shape[0] for w in Ws[:-1]]
    nvar = d + 3 * sum(sizes)
    A, lb, ub = [], [], []
    vlo, vhi = np.full(nvar, -np.inf), np.full(nvar, np.inf)
    vlo[:d], vhi[:d] = lo_y, hi_y
    integ = np.zeros(nvar)
    prev, prev_lo, prev_hi, off = list(range(d)), lo_y, hi_y, d
    for W, b, n in zip(Ws[:-1], bs[:-1], sizes, strict=True):
        z, h, s = np.arange(off, off + n), np.arange(off + n, off + 2 * n), np.arange(off + 2 * n, off + 3 * n)
        off += 3 * n
        mid, rad = (prev_lo + prev_hi) / 2, (prev_hi - prev_lo) / 2
        zl, zh = W @ mid + b - np.abs(W) @ rad, W @ mid + b + np.abs(W) @ rad
        for j in range(n):
            r = np.zeros(nvar)
            r[z[j]] = 1
            r[prev] = -W[j]
            A.append(r), lb.append(b[j]), ub.append(b[j])  # z = W h_prev + b
            r = np.zeros(nvar)
            r[h[j]], r[z[j]] = 1, -1
            A.append(r), lb.append(0), ub.append(np.inf)  # h ≥ z
            r = np.zeros(nvar)
            r[h[j]], r[z[j]], r[s[j]] = 1, -1, -zl[j]
            A.append(r), lb.append(-np.inf), ub.append(-zl[j])  # h ≤ z − zl (1 − s)
            r = np.zeros(nvar)
            r[h[j]], r[s[j]] = 1, -max(zh[j], 0)
            A.append(r), lb.append(-np.inf), ub.append(0)  # h ≤ zh s
        vlo[h], vhi[h] = 0, np.maximum(zh, 0)
        vlo[z], vhi[z] = zl, zh
        vlo[s], vhi[s] = 0, 1
        integ[s] = 1
        prev, prev_lo, prev_hi = list(h), np.maximum(zl, 0), np.maximum(zh, 0)
    wout = row @ Ws[-1]
    cst = float(row @ bs[-1])
    obj = np.zeros(nvar)
    obj[prev] = wout
    cons = LinearConstraint(np.array(A), lb, ub)
    res = [milp(sg * obj, constraints=cons, integrality=integ, bounds=Bounds(vlo, vhi)) for sg in (1, -1)]
    assert all(r.success for r in res)
    return res[0].fun + cst, -res[1].fun + cst


def test_action_sets_equal_exact_milp_on_tiny_network(tmp_path):
    art = read_artifact(sampled_artifact(tmp_path / "a", shape=(4, 4, 4, 4)))
    torch.manual_seed(3)
    net = TinyQ(hidden=(6, 6))
    with torch.no_grad():  # steep, and Q1 − Q0 = 0 at x = 0: the argmax switches inside the grid
        net.trunk[0].weight.mul_(10.0)
        q = net.q_values(torch.zeros(1, 4))[0]
        net.head.bias[1] -= q[1] - q[0]
    pol = policy_from_network(net, {"kind": "q", "obs_dim": 4, "n_actions": 2})
    cells = np.flatnonzero(art.cell_backup >= 0)
    possible, witnessed = action_sets(pol, art, cells, depth=20)
    chain_y = pol.chain.compose_input(torch.as_tensor(np.linalg.inv(art.transform)))
    g = art.grid
    row = np.array([-1.0, 1.0])  # Q1 − Q0
    n_checked = 0
    for i, cell in enumerate(cells):
        yc = g.centers(np.array([cell]))[0]
        dmin, dmax = _milp_range(chain_y, yc - g.half_widths, yc + g.half_widths, row)
        exact = np.array([dmin < 0, dmax > 0])  # action 0 wins where Q1 − Q0 ≤ 0, 1 where > 0
        if min(abs(dmin), abs(dmax)) > 1e-6:  # (at an exact tie the float32 argmax decides)
            assert (witnessed[i] <= exact).all() and (exact <= possible[i]).all(), (cell, dmin, dmax)
        if min(abs(dmin), abs(dmax)) < 0.01 * (dmax - dmin):
            continue  # near-tie: 20 splits may not resolve a margin under 1 % of the cell's range
        assert (possible[i] == exact).all() and (witnessed[i] == exact).all(), (cell, dmin, dmax, possible[i])
        n_checked += 1
    assert n_checked >= 0.9 * len(cells) and np.any(possible.sum(1) == 2) and np.any(possible.sum(1) == 1)
