"""Attribution of a Q-network's decisions to the state variables (DESIGN §10).

φ_i = E|∂Q(s, a)/∂s_i|, the expectation over states s drawn uniformly in the certified
set V(c_n) and over both actions, normalized to Σ φ_i = 1.  The dependence data is the
"push +x" score Q(s, 1) against θ, to be coloured by θ̇.  Gradients come from torch
autograd on the verified :class:`~shieldkit.verify.bounds.LinearChain` (the same function
the bounds are about).  A lookup-table policy has no gradient: the attribution is None.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shieldkit.verify.falsify import sample_ellipsoid


@dataclass(frozen=True)
class Attribution:
    names: tuple[str, ...]
    phi: np.ndarray  # (d,) normalized, Σ = 1
    raw: np.ndarray  # (d,) E|∂Q/∂s_i| in Q units per state unit
    states: np.ndarray  # (N, d) the sample (for the dependence plot)
    q_push: np.ndarray  # (N,) Q(s, push +x)


def attribution(policy, art, *, n: int = 4000, seed: int = 0, push_action: int = 1) -> Attribution | None:
    """φ over ``n`` uniform states of V(c_n); None for policies without a network."""
    if policy.chain is None:
        return None
    rng = np.random.default_rng(seed)
    S = sample_ellipsoid(art.P, art.c_n, n, rng)
    x = torch.tensor(S.astype(np.float32), dtype=torch.float64, requires_grad=True)
    q = policy.chain.forward(x)
    grads = []
    for a in range(q.shape[1]):
        (g,) = torch.autograd.grad(q[:, a].sum(), x, retain_graph=True)
        grads.append(g.abs())
    raw = torch.stack(grads).mean(dim=(0, 1)).numpy()
    phi = raw / raw.sum() if raw.sum() > 0 else raw
    names = tuple(art.manifest.plant.state_names or ("x", "x_dot", "theta", "theta_dot"))
    return Attribution(names, phi, raw, S, q[:, push_action].detach().numpy())
