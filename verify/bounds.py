"""Sound output bounds of small policy networks over input sets: IBP and CROWN, in torch.

A network of CONTRACTS C (``trunk`` of Linear/ReLU, heads "q", "dueling", "qr",
"actor-critic"; SB3 MLPs with ReLU or Tanh) is first rewritten as one
:class:`LinearChain` ``f(x) = W_L σ(… σ(W_1 x + b_1) …) + b_L`` that computes the
same function: parallel streams (dueling value/advantage) become block-diagonal
layers, and every linear read-out after the last activation (Q = V + A − mean A,
the quantile mean) is folded into the last layer.  So the dueling combination is
bounded *linearly*, with no interval loss, and V cancels from Q differences.

Input sets are zonotopes ``{c + G e : e ∈ [−1, 1]^k}``: an axis-aligned cell in
transformed coordinates y = T x is ``c = T⁻¹ y_c``, ``G = T⁻¹ diag(h)``; adding the
sensor box ±δ appends ``diag(δ)`` as extra generators.  The first layer is linear,
so its pre-activations are bounded exactly.

* :func:`ibp_bounds` — interval bound propagation (the floor).
* :func:`crown_bounds` — CROWN (Zhang et al. 2018) backward linear bounds of
  ``C f(x)`` for a spec matrix C, with intermediate pre-activation bounds computed
  by CROWN too (intersected with IBP's).  Bounding ``Q_a − Q_b`` directly (rows of C)
  is what decides argmax action sets; it is much tighter than subtracting intervals.

All arithmetic is float64 on the float32 weights; callers compare with a small
tolerance (:data:`DECISION_TOL`) so float32 evaluation of the network cannot flip a
decision the bounds made.  C51 (softmax over atoms) is refused: :class:`BoundsError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from shieldkit.synthesis.errors import ShieldkitError

DECISION_TOL = 1e-5  # relative slack for float32 evaluation of a float64-bounded network


class BoundsError(ShieldkitError):
    """The network cannot be bounded (unsupported layer or head)."""


@dataclass(frozen=True)
class LinearChain:
    """``f(x) = W_L σ(… σ(W_1 x + b_1) …) + b_L``; ``weights[i]`` is (out, in), float64."""

    weights: tuple[torch.Tensor, ...]
    biases: tuple[torch.Tensor, ...]
    activation: str = "relu"  # "relu" | "tanh"

    @property
    def in_dim(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.weights[-1].shape[0])

    def act(self, z: torch.Tensor) -> torch.Tensor:
        return torch.relu(z) if self.activation == "relu" else torch.tanh(z)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, in) → (N, out), float64."""
        h = x.to(torch.float64)
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ W.T + b
            if i < len(self.weights) - 1:
                h = self.act(h)
        return h

    def compose_input(self, M: torch.Tensor) -> LinearChain:
        """The chain of x ↦ f(M x) (e.g. M = T⁻¹ to take inputs in grid coordinates)."""
        M = torch.as_tensor(M, dtype=torch.float64)
        return LinearChain((self.weights[0] @ M, *self.weights[1:]), self.biases, self.activation)


# --------------------------------------------------------------------------- network → chain


def _seq_layers(seq: nn.Module, where: str) -> tuple[list[nn.Linear], str | None]:
    """Linear layers of an alternating Linear/act Sequential and its activation name."""
    mods = list(seq) if isinstance(seq, nn.Sequential) else [seq]
    lins, act = [], None
    for i, m in enumerate(mods):
        if isinstance(m, nn.Linear):
            lins.append(m)
        elif isinstance(m, nn.ReLU | nn.Tanh):
            name = "relu" if isinstance(m, nn.ReLU) else "tanh"
            if act not in (None, name):
                raise BoundsError(f"{where}: mixed activations are not supported")
            act = name
        elif not isinstance(m, nn.Identity | nn.Flatten):
            raise BoundsError(f"{where}[{i}]: layer {type(m).__name__} is not supported (Linear/ReLU/Tanh only)")
    if not lins:
        raise BoundsError(f"{where}: no Linear layer")
    return lins, act


def _wb(lin: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
    W = lin.weight.detach().to(torch.float64).clone()
    b = (lin.bias.detach().to(torch.float64).clone() if lin.bias is not None
         else torch.zeros(W.shape[0], dtype=torch.float64))
    return W, b


def _block_diag_streams(streams: list[list[nn.Linear]]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Parallel equal-depth streams reading the same input → stacked, then block-diagonal layers."""
    Ws, bs = [], []
    for depth in range(len(streams[0])):
        parts = [_wb(s[depth]) for s in streams]
        W = torch.cat([p[0] for p in parts]) if depth == 0 else torch.block_diag(*[p[0] for p in parts])
        Ws.append(W)
        bs.append(torch.cat([p[1] for p in parts]))
    return Ws, bs


def chain_from_layers(hidden: list[nn.Linear], head_W: torch.Tensor, head_b: torch.Tensor,
                      activation: str, readout: torch.Tensor | None = None) -> LinearChain:
    """Chain of Linear/σ layers ``hidden`` then the head; ``readout`` (out', out) folds in after."""
    Ws = [_wb(lin)[0] for lin in hidden] + [head_W]
    bs = [_wb(lin)[1] for lin in hidden] + [head_b]
    if readout is not None:
        Ws[-1], bs[-1] = readout @ Ws[-1], readout @ bs[-1]
    return LinearChain(tuple(Ws), tuple(bs), activation)


def dueling_readout(n_actions: int) -> torch.Tensor:
    """(A, 1 + A): Q = V + A − mean(A) on the stacked [V; A]."""
    M = torch.zeros(n_actions, 1 + n_actions, dtype=torch.float64)
    M[:, 0] = 1.0
    M[:, 1:] = torch.eye(n_actions, dtype=torch.float64) - 1.0 / n_actions
    return M


def quantile_readout(n_actions: int, n_quantiles: int) -> torch.Tensor:
    """(A, A·n_q): the mean over quantiles of a head laid out as (A, n_q) per sample."""
    M = torch.zeros(n_actions, n_actions * n_quantiles, dtype=torch.float64)
    for a in range(n_actions):
        M[a, a * n_quantiles:(a + 1) * n_quantiles] = 1.0 / n_quantiles
    return M


def network_to_chain(net: nn.Module, spec: dict) -> LinearChain:
    """Rewrite a CONTRACTS C network (by its ``spec["kind"]``) as an equivalent :class:`LinearChain`.

    The result is tested equal to ``net.q_values`` (the policy's argmax scores).
    """
    kind = spec.get("kind")
    if not hasattr(net, "trunk"):
        raise BoundsError("network: no 'trunk' module (CONTRACTS C layer names expected)")
    trunk, act = _seq_layers(net.trunk, "trunk")
    act = act or "relu"
    n_act = int(spec.get("n_actions", 2))
    if kind in ("q", "qr", "actor-critic"):
        head = net.actor if kind == "actor-critic" else net.head
        hW, hb = _wb(head)
        readout = quantile_readout(n_act, int(spec["n_quantiles"])) if kind == "qr" else None
        return chain_from_layers(trunk, hW, hb, act, readout)
    if kind == "dueling":
        v, va = _seq_layers(net.value, "value")
        a, aa = _seq_layers(net.advantage, "advantage")
        if len(v) != len(a) or (va or act) != act or (aa or act) != act:
            raise BoundsError("dueling: value and advantage streams must have equal depth and the trunk's activation")
        Ws, bs = _block_diag_streams([v, a])
        M = dueling_readout(n_act)
        Ws[-1], bs[-1] = M @ Ws[-1], M @ bs[-1]
        Wt = [_wb(lin) for lin in trunk]
        return LinearChain(tuple([w for w, _ in Wt] + Ws), tuple([b for _, b in Wt] + bs), act)
    if kind == "c51":
        raise BoundsError(
            "network kind 'c51': Q = Σ softmax(logits)·support is not bounded by this verifier "
            "(softmax relaxation not implemented); verify a q, dueling, qr or actor-critic policy"
        )
    raise BoundsError(f"network kind {kind!r}: expected q, dueling, qr or actor-critic")


# --------------------------------------------------------------------------- IBP


def _as_zonotope(center, gens):
    c = torch.as_tensor(center, dtype=torch.float64)
    G = torch.as_tensor(gens, dtype=torch.float64)
    if G.dim() == 2:
        G = G.expand(c.shape[0], *G.shape)
    return c, G


def _first_layer(chain: LinearChain, c, G):
    W, b = chain.weights[0], chain.biases[0]
    mid = c @ W.T + b
    rad = torch.einsum("oi,nik->nok", W, G).abs().sum(-1)
    return mid - rad, mid + rad


def ibp_bounds(chain: LinearChain, center, gens) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval bounds (N, out) of f over the zonotopes ``center`` (N, d) + ``gens`` (N or -, d, k)."""
    c, G = _as_zonotope(center, gens)
    lo, hi = _first_layer(chain, c, G)
    for W, b in zip(chain.weights[1:], chain.biases[1:], strict=True):
        lo, hi = chain.act(lo), chain.act(hi)
        mid, rad = (hi + lo) / 2, (hi - lo) / 2
        m = mid @ W.T + b
        r = rad @ W.abs().T
        lo, hi = m - r, m + r
    return lo, hi


# --------------------------------------------------------------------------- CROWN


def _relax(lo: torch.Tensor, hi: torch.Tensor, activation: str):
    """Linear bounds ``a_l z + c_l ≤ σ(z) ≤ a_u z + c_u`` on [lo, hi] (elementwise, sound).

    ReLU: the triangle relaxation (upper = chord, lower slope 1 or 0, the smaller area).
    Tanh: two parallel lines with the chord's slope s and exact offsets, i.e. the max and
    min of tanh(z) − s z over [lo, hi] (at the ends or where tanh' = s).
    """
    if activation == "relu":
        pos, neg = lo >= 0, hi <= 0
        amb = ~(pos | neg)
        width = torch.where(amb, hi - lo, torch.ones_like(lo))
        su = torch.where(amb, hi / width, pos.to(lo.dtype))
        cu = torch.where(amb, -lo * hi / width, torch.zeros_like(lo))
        sl = torch.where(amb, (hi >= -lo).to(lo.dtype), pos.to(lo.dtype))
        return sl, torch.zeros_like(lo), su, cu
    width = hi - lo
    same = width <= 1e-12
    s = torch.where(same, 1 - torch.tanh(lo) ** 2, (torch.tanh(hi) - torch.tanh(lo)) / torch.where(same, 1.0, width))
    s = s.clamp(1e-15, 1.0)
    cand = [lo, hi]
    zs = torch.atanh(torch.sqrt((1 - s).clamp(0, 1 - 1e-16)))
    for z in (zs, -zs):
        cand.append(torch.minimum(torch.maximum(z, lo), hi))
    g = torch.stack([torch.tanh(z) - s * z for z in cand])
    return s, g.min(0).values, s, g.max(0).values


def _backward(chain: LinearChain, spec: torch.Tensor, upto: int, relax: list, c, G):
    """Lower and upper bounds of ``spec @ z_upto`` (z_upto = pre-activation of layer ``upto``,
    0-based; ``upto = len(weights) − 1`` is the output) over the zonotope.

    spec: (N, m, n_upto).  relax[j]: the relaxation of σ after layer j (j < upto).
    """
    bounds = []
    for sign in (1.0, -1.0):  # lower bound of spec·z, then lower bound of −spec·z
        Lam = sign * spec
        const = Lam @ chain.biases[upto]
        Lam = Lam @ chain.weights[upto]  # coefficients on σ(z_{upto−1})
        for j in range(upto - 1, -1, -1):
            sl, cl, su, cu = relax[j]
            pos, neg = Lam.clamp(min=0), Lam.clamp(max=0)
            const = const + (pos * cl[:, None, :]).sum(-1) + (neg * cu[:, None, :]).sum(-1)
            Lam = pos * sl[:, None, :] + neg * su[:, None, :]  # coefficients on z_j
            const = const + Lam @ chain.biases[j]
            Lam = Lam @ chain.weights[j]  # on z_{j−1} activations, or on x when j == 0
        coef = torch.einsum("nmi,nik->nmk", Lam, G)
        val = const + torch.einsum("nmi,ni->nm", Lam, c) - coef.abs().sum(-1)
        bounds.append(sign * val)
        if sign > 0:  # the input vertex minimizing the linear lower bound: a good place to look
            argmin = c[:, None, :] - torch.einsum("nik,nmk->nmi", G, torch.sign(coef))
    return bounds[0], bounds[1], argmin


def _forward_intermediate(chain: LinearChain, c, G):
    """Relaxations of every hidden activation from forward linear bounds in the generators e.

    Each pre-activation z carries ``Lz e + lz ≤ z ≤ Uz e + uz`` (e ∈ [−1, 1]^k); with k = 4–8
    input generators this costs O(N n² k), far less than backward CROWN per neuron, and is
    intersected with IBP's interval.
    """
    W0, b0 = chain.weights[0], chain.biases[0]
    Lc = torch.einsum("oi,nik->nok", W0, G)
    lc = c @ W0.T + b0
    Uc, uc = Lc, lc
    lo = lc - Lc.abs().sum(-1)
    hi = uc + Uc.abs().sum(-1)
    relax = []
    for W, b in zip(chain.weights[1:-1], chain.biases[1:-1], strict=True):
        sl, cl, su, cu = _relax(lo, hi, chain.activation)
        relax.append((sl, cl, su, cu))
        # σ(z) ≥ sl·z + cl ≥ sl·(Lz e + lz) + cl (slopes ≥ 0), likewise above
        Lh, lh = sl[..., None] * Lc, sl * lc + cl
        Uh, uh = su[..., None] * Uc, su * uc + cu
        # W⁺L + W⁻U = W·mid + |W|·rad with mid = (L+U)/2, rad = (L−U)/2: two products, not four
        Wa = W.abs()
        mid_c = torch.einsum("oi,nik->nok", W, (Lh + Uh) / 2)
        rad_c = torch.einsum("oi,nik->nok", Wa, (Lh - Uh) / 2)
        Lc, Uc = mid_c + rad_c, mid_c - rad_c
        mid_0, rad_0 = ((lh + uh) / 2) @ W.T, ((lh - uh) / 2) @ Wa.T
        lc, uc = mid_0 + rad_0 + b, mid_0 - rad_0 + b
        ilo, ihi = chain.act(lo), chain.act(hi)
        mid, rad = (ihi + ilo) / 2, (ihi - ilo) / 2
        m, r = mid @ W.T + b, rad @ W.abs().T
        lo = torch.maximum(lc - Lc.abs().sum(-1), m - r)
        hi = torch.minimum(uc + Uc.abs().sum(-1), m + r)
    relax.append(_relax(lo, hi, chain.activation))
    return relax


def crown_bounds(chain: LinearChain, center, gens, spec=None, return_argmin: bool = False):
    """CROWN bounds (N, m) of ``spec @ f(x)`` over zonotopes; spec (m, out) or (N, m, out), default I.

    ``return_argmin``: also the input points (N, m, d) where each row's linear lower bound
    is smallest (the attack point a falsifier should try first).

    The output is bounded by a backward pass (Zhang et al. 2018) through the relaxations;
    the hidden pre-activation bounds those relaxations need come from forward linear
    bounds (:func:`_forward_intermediate`) intersected with IBP, and are exact for layer 1.
    """
    c, G = _as_zonotope(center, gens)
    N = c.shape[0]
    relax = _forward_intermediate(chain, c, G)
    S = torch.eye(chain.out_dim, dtype=torch.float64) if spec is None else torch.as_tensor(spec, dtype=torch.float64)
    if S.dim() == 2:
        S = S.expand(N, *S.shape)
    lo, hi, argmin = _backward(chain, S, len(chain.weights) - 1, relax, c, G)
    return (lo, hi, argmin) if return_argmin else (lo, hi)


def pairwise_spec(n_actions: int) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """Rows e_b − e_a for every ordered pair a ≠ b: ``lower > 0`` proves b beats a (a never argmax)."""
    pairs = [(a, b) for a in range(n_actions) for b in range(n_actions) if a != b]
    S = torch.zeros(len(pairs), n_actions, dtype=torch.float64)
    for r, (a, b) in enumerate(pairs):
        S[r, b], S[r, a] = 1.0, -1.0
    return S, pairs
