"""Autograd-free forward and backward passes of the MLP Q-networks (kinds "q" and "dueling").

Why: at batch 128 on one CPU thread a DQN gradient step holds ~0.4 ms of matmul arithmetic,
but autograd's graph recording, engine and per-op allocations roughly double the step
(bench/results/p1.json, docs in /work/notes). The networks are plain Linear/ReLU stacks, so
their gradients are a handful of matmuls written out here.

Bit-identical to autograd: every pass calls the aten kernel autograd calls, on the same
operands in the same order — forward ``addmm(b, x, Wᵀ)`` (what ``F.linear`` runs), weight
gradient ``gᵀ·x`` (``mm_mat2_backward`` for a transposed weight), input gradient ``g·W``,
bias gradient ``g.sum(0)``, ReLU gradient ``threshold_backward(g, relu_output, 0)``, and the
dueling aggregate's backward as autograd composes it. Gradients with two contributions are
added in either order (IEEE addition commutes). tests/test_agents_value.py compares every
gradient and a recorded loss trajectory with the autograd path.

Shapes: B = batch, A = actions. All functions expect ``torch.no_grad()``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from shieldkit.agents.networks import DuelingQNetwork, QNetwork, dueling_aggregate

__all__ = ["Layer", "linear_layers", "forward", "backward_", "MLPGrad"]

#: (weight (out, in), bias (out,), ReLU after the layer)
Layer = tuple[Tensor, Tensor, bool]

_threshold_backward = torch.ops.aten.threshold_backward


def linear_layers(*modules: nn.Module) -> list[Layer]:
    """The Linear layers of Linear/ReLU modules, in order, with a ReLU flag each."""
    out: list[list] = []
    for mod in modules:
        for m in (mod.modules() if isinstance(mod, nn.Sequential) else [mod]):
            if isinstance(m, nn.Linear):
                out.append([m.weight, m.bias, False])
            elif isinstance(m, nn.ReLU):
                out[-1][2] = True
    return [tuple(x) for x in out]


def forward(layers: list[Layer], x: Tensor, inputs: list | None = None) -> Tensor:
    """The stack's output; appends each layer's input to ``inputs`` (for :func:`backward_`)."""
    h = x
    for w, b, relu in layers:
        if inputs is not None:
            inputs.append(h)
        h = torch.addmm(b, h, w.t())
        if relu:
            h.relu_()  # in place: same values as autograd's relu, one allocation less
    return h


def _grad(p: Tensor) -> Tensor:
    if p.grad is None:
        p.grad = torch.empty_like(p)
    return p.grad


def backward_(layers: list[Layer], inputs: list[Tensor], g: Tensor, input_grad: bool = False):
    """Write each parameter's ``.grad`` (overwriting) from ``g`` = ∂loss/∂output (B, out).

    ``inputs`` from :func:`forward`, on B or more rows: the first B rows are the ones the
    loss saw (a forward on [obs; next_obs] serves the double-DQN argmax in the same pass).
    Returns ∂loss/∂input (B, in) — before the ReLU mask of whatever produced the input —
    when ``input_grad``, else None.
    """
    n = g.shape[0]
    for i in range(len(layers) - 1, -1, -1):
        w, b, _ = layers[i]
        h = inputs[i][:n]
        torch.mm(g.t(), h, out=_grad(w))
        torch.sum(g, 0, out=_grad(b))
        if i > 0:
            g = g.mm(w)
            if layers[i - 1][2]:
                g = _threshold_backward(g, h, 0)  # h is the ReLU output of layer i - 1
        elif input_grad:
            return g.mm(w)
    return None


class MLPGrad:
    """Forward (with saved inputs) and backward of a :class:`QNetwork` or
    :class:`DuelingQNetwork`; ``supports(net)`` says whether ``net`` is one."""

    def __init__(self, net: nn.Module):
        if not self.supports(net):
            raise TypeError(f"MLPGrad handles QNetwork and DuelingQNetwork, not {type(net).__name__}")
        self.dueling = isinstance(net, DuelingQNetwork)
        if self.dueling:
            self.trunk = linear_layers(net.trunk)
            self.value, self.advantage = linear_layers(net.value), linear_layers(net.advantage)
        else:
            self.trunk = linear_layers(net.trunk, net.head)

    @staticmethod
    def supports(net: nn.Module) -> bool:
        return type(net) in (QNetwork, DuelingQNetwork)

    def q(self, x: Tensor, saved: dict | None = None) -> Tensor:
        """Q (B, A) of obs (B, obs_dim); ``saved`` (a dict) collects what backward_ needs."""
        keep = saved is not None
        t_in = [] if keep else None
        z = forward(self.trunk, x, t_in)
        if keep:
            saved["trunk"] = t_in
        if not self.dueling:
            return z
        v_in, a_in = ([], []) if keep else (None, None)
        q = dueling_aggregate(forward(self.value, z, v_in), forward(self.advantage, z, a_in))
        if keep:
            saved.update(z=z, value=v_in, advantage=a_in)
        return q

    def backward_(self, gq: Tensor, saved: dict) -> None:
        """Write every parameter's ``.grad`` from ``gq`` = ∂loss/∂Q (B, A)."""
        if not self.dueling:
            backward_(self.trunk, saved["trunk"], gq)
            return
        # Q = (V + A) − mean_a A, as autograd differentiates it: V gets the row sum, A gets
        # gq plus the mean node's (−gq).sum / n_actions
        n_actions = gq.shape[1]
        g_v = gq.sum(1, keepdim=True)
        g_a = gq + (-gq).sum(1, keepdim=True).expand_as(gq) / n_actions
        g_z = (backward_(self.value, saved["value"], g_v, input_grad=True)
               + backward_(self.advantage, saved["advantage"], g_a, input_grad=True))
        z = saved["z"][: gq.shape[0]]
        backward_(self.trunk, saved["trunk"], _threshold_backward(g_z, z, 0))
