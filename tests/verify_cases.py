"""Shared cases of the verify tests: a small sampled table artifact and tiny networks.

``sampled_artifact`` is *empirical*, not a certificate: per measured cell of a 6⁴ grid in
Cholesky coordinates y = T x (V = ‖y‖²), the next-V bound is the maximum over sampled true
states (measured point in the cell minus noise in ±δ, kept when inside V(c)) and the two
ends of the pole-mass box.  It gives the checker, the shield and the Monte Carlo a table
with the real artifact's layout (grid_transform, bits, cell_upper_next_v) in well under a second.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from shieldkit.safety.artifact import pack_admissible, write_artifact
from shieldkit.safety.grid import Grid
from shieldkit.synthesis.lqr import SAMPLED_LOOP_Q, SAMPLED_LOOP_R, lqr_design
from shieldkit.synthesis.plant import NOMINAL, action_to_force, linearize_upright, step

NOISE = np.array([0.0, 0.0, 0.005, 0.005])


def sampled_artifact(path, shape=(6, 6, 6, 6), noise=NOISE, n_samples=48, seed=0, ideal=False):
    """The sampled table artifact; ``ideal=True`` rewrites the tables into a certificate *by
    construction* (every cell a state of V(c) can be read in gets its sampled best action with
    next-V bound c/2, the other action 2c): the known answers of the checker are then exact."""
    A, B = linearize_upright()
    lq = lqr_design(A, B, SAMPLED_LOOP_Q, SAMPLED_LOOP_R)
    P, K = lq.P, lq.K
    T = np.linalg.cholesky(P).T  # P = Tᵀ T, V = ‖T x‖²
    Pi = np.linalg.inv(P)
    c = 0.5 * min(2.4 ** 2 / Pi[0, 0], NOMINAL.theta_threshold ** 2 / Pi[2, 2])
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 4)).reshape(4, -1).T
    rho = float(np.sqrt(np.max(np.einsum("ni,ij,nj->n", signs * noise, P, signs * noise))))
    r = 1.05 * (np.sqrt(c) + rho)
    grid = Grid(lo=[-r] * 4, hi=[r] * 4, shape=shape)
    rng = np.random.default_rng(seed)
    n = grid.n_cells
    yc = grid.centers(np.arange(n))
    y = yc[:, None, :] + rng.uniform(-1, 1, (n, n_samples, 4)) * grid.half_widths
    y[:, 0] = yc
    xm = np.linalg.solve(T, y.reshape(-1, 4).T).T
    xt = xm - rng.uniform(-1, 1, xm.shape) * noise
    vt = np.einsum("ni,ij,nj->n", xt, P, xt)
    xt = xt * np.sqrt(np.minimum(1.0, c / np.maximum(vt, 1e-300)))[:, None]  # true states in V(c)
    dmin = np.linalg.norm(np.maximum(np.abs(yc) - grid.half_widths, 0.0), axis=1)
    keep = np.repeat((dmin <= np.sqrt(c) + rho)[:, None], n_samples, 1)  # cells a state of V(c) is read in
    U = np.full((n, 2), -np.inf)
    for a in (0, 1):
        for mp in (0.08, 0.12):
            nx = step(xt, action_to_force(np.full(len(xt), a)), masspole=mp)
            v = np.einsum("ni,ij,nj->n", nx, P, nx).reshape(n, n_samples)
            U[:, a] = np.maximum(U[:, a], np.where(keep, v, -np.inf).max(1))
    needed = keep.any(1)
    U = np.where(needed[:, None], U, np.inf)
    if ideal:
        best = np.argmin(np.where(np.isfinite(U), U, 0.0), 1)
        U = np.where(needed[:, None], np.where(np.eye(2, dtype=bool)[best], c / 2, 2 * c), np.inf)
    adm = U <= c
    backup = np.where(needed & adm.any(1), np.argmin(U, 1), -1).astype(np.int8)
    arrays = {"P": P, "K": K, **grid.to_arrays(), "grid_transform": T, "noise_bound": np.asarray(noise, float),
              "cell_backup": backup, "cell_admissible": pack_admissible(adm),
              "cell_admissible_decrease": pack_admissible(adm), "cell_upper_next_v": U}
    return write_artifact(
        path, arrays, plant={"name": "cartpole", "parameters": NOMINAL.as_dict()},
        uncertainty={"masspole": (0.08, 0.12)},
        backup={"kind": "table", "table": "cell_backup", "action_map": {"0": -10.0, "1": 10.0}},
        action_space={"kind": "discrete", "n": 2}, c_n=c, c_0=c, lipschitz={"L_v": 1.0},
        solver={"name": "sampled (test)", "status": "empirical"}, certificate={"synthetic": True})


class TinyQ(nn.Module):
    """CONTRACTS C layer names: trunk (Linear/ReLU) + head."""

    def __init__(self, hidden=(8, 8), obs_dim=4, n_actions=2, act=nn.ReLU):
        super().__init__()
        layers, d = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(d, h), act()]
            d = h
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(d, n_actions)

    def q_values(self, x):
        return self.head(self.trunk(x))


def constant_net(action: int, n_actions: int = 2) -> TinyQ:
    """Always prefers ``action`` (zero weights, bias 1 on it): an exact known answer."""
    net = TinyQ(hidden=(4,), n_actions=n_actions)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.head.bias[action] = 1.0
    return net
