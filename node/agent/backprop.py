"""The gradient of a loss in a plan network's output, backpropagated by hand.

A PPO minibatch step on the reference network is a few dozen ops on tensors of a few
dozen rows, so autograd's bookkeeping (recording the graph in the forward pass, then the
engine's scheduling in the backward) is most of its cost. ``PlanTape`` runs the forward
pass of an inference plan with the fused kernels torch's own backward uses
(``native_layer_norm`` and its backward, ``mm``, ``threshold_backward``), keeps what
their backward needs, and applies the transposed Jacobian to the loss's gradient in the
output. The gradients are autograd's to float32 rounding (tests/test_backprop.py), not bit
for bit: autograd sums some terms in another order.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch.nn import functional as F

if TYPE_CHECKING:
    from node.agent.actors import Plan

_aten = torch.ops.aten


class PlanTape:
    """``plan``'s output at ``obs`` (``output``) with what its backward needs."""

    @torch.no_grad()
    def __init__(self, plan: Plan, obs: torch.Tensor):
        self.layers: list[tuple] = []
        x = obs
        for fn, args in plan:
            if fn is F.linear:
                weight, bias = args
                self.layers.append(("linear", x, weight))
                x = F.linear(x, weight, bias)
            elif fn is F.layer_norm:
                shape, weight, bias, eps = args
                y, mean, rstd = _aten.native_layer_norm(x, shape, weight, bias, eps)
                self.layers.append(("layer_norm", x, mean, rstd, weight, bias, shape))
                x = y
            elif fn is torch.relu:
                x = torch.relu(x)
                self.layers.append(("relu", x))
            else:
                raise TypeError(f"no backward for a plan step {fn.__name__}")
        self.output = x

    @torch.no_grad()
    def gradient(self, d_output: torch.Tensor) -> list[torch.Tensor]:
        """The gradient in the plan's parameters (their order) of a loss whose gradient in
        ``output`` is ``d_output``."""
        grads: list[torch.Tensor] = []
        d = d_output
        for i in range(len(self.layers) - 1, -1, -1):
            layer = self.layers[i]
            if layer[0] == "linear":
                _, x, weight = layer
                grads += [d.sum(0), d.t().mm(x)]
                if i:
                    d = d.mm(weight)
            elif layer[0] == "layer_norm":
                _, x, mean, rstd, weight, bias, shape = layer
                d, d_weight, d_bias = _aten.native_layer_norm_backward(
                    d, x, shape, mean, rstd, weight, bias, [i > 0, True, True]
                )
                grads += [d_bias, d_weight]
            else:
                d = _aten.threshold_backward(d, layer[1], 0)
        return grads[::-1]
