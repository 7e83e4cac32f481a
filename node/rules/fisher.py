"""Fisher-vector products of the policies on the reference network, in Gauss-Newton form.

At π = π_now the Hessian of the mean KL(π_now ‖ π) in the parameters θ is JᵀWJ (the term
with the network's second derivatives is multiplied by ∂KL/∂out, which is zero there): J
is the Jacobian of the network's output (the Gaussian mean, the categorical logits) at the
batch's states, W the Hessian of the KL in that output. ``PlanJacobian`` applies J (forward
mode) and Jᵀ (reverse mode) by hand, layer by layer of an inference plan, to k vectors at
once, from one forward pass kept per batch. Double backward through autograd computes the
same matrix with about twice the operations and one vector at a time, which made it most
of a MACPO iteration (docs/benchmarks.md, "The trust-region step").
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch.nn import functional as F

if TYPE_CHECKING:
    from node.agent.actors import Plan


class PlanJacobian:
    """J and Jᵀ of ``plan``'s output in its parameters, at ``obs``. Parameter vectors are
    flat, [k, P], in the order the plan holds them (a module's ``parameters()`` order)."""

    def __init__(self, plan: Plan, obs: torch.Tensor):
        self.layers: list[tuple] = []
        x = obs
        with torch.no_grad():
            for fn, args in plan:
                if fn is F.linear:
                    weight, bias = args
                    self.layers.append(("linear", x, weight, bias))
                    x = F.linear(x, weight, bias)
                elif fn is F.layer_norm:
                    _, weight, bias, eps = args
                    mean = x.mean(-1, keepdim=True)
                    inv = torch.rsqrt(x.var(-1, unbiased=False, keepdim=True) + eps)
                    normal = (x - mean) * inv
                    self.layers.append(("layer_norm", normal, inv, weight, bias))
                    x = normal * weight + bias
                elif fn is torch.relu:
                    self.layers.append(("relu", x > 0))
                    x = torch.relu(x)
                else:
                    raise TypeError(f"no Jacobian for a plan step {fn.__name__}")
        self.output = x
        self.sizes = [p.numel() for layer in self.layers for p in _params(layer)]

    @torch.no_grad()
    def jvp(self, v: torch.Tensor) -> torch.Tensor:
        """J v for each row of v [k, P]: the output's derivative along it, [k, B, out]."""
        tangents = iter(torch.split(v, self.sizes, dim=1))
        dx = None  # the states do not move: the first layer's input has no tangent
        for layer in self.layers:
            kind = layer[0]
            if kind == "linear":
                _, x, weight, bias = layer
                dw = next(tangents).view(-1, *weight.shape)
                db = next(tangents).unsqueeze(1)
                dy = x @ dw.transpose(1, 2) + db
                dx = dy if dx is None else dy + dx @ weight.T
            elif kind == "layer_norm":
                _, normal, inv, weight, _ = layer
                dg, dc = next(tangents).unsqueeze(1), next(tangents).unsqueeze(1)
                dy = normal * dg + dc
                if dx is not None:
                    dy = dy + _layer_norm_back(dx, normal, inv) * weight
                dx = dy
            else:
                dx = dx * layer[1]
        return dx

    @torch.no_grad()
    def vjp(self, u: torch.Tensor) -> torch.Tensor:
        """Jᵀ u for each of u [k, B, out]: [k, P]."""
        grads: list[torch.Tensor] = []
        du = u
        for i, layer in reversed(list(enumerate(self.layers))):
            kind = layer[0]
            if kind == "linear":
                _, x, weight, _ = layer
                grads += [du.sum(1), (du.transpose(1, 2) @ x).flatten(1)]
                du = du @ weight if i else None
            elif kind == "layer_norm":
                _, normal, inv, weight, _ = layer
                grads += [du.sum(1), (du * normal).sum(1)]
                du = _layer_norm_back(du * weight, normal, inv) if i else None
            else:
                du = du * layer[1]
        return torch.cat(grads[::-1], dim=1)


def _params(layer: tuple) -> tuple[torch.Tensor, ...]:
    if layer[0] == "linear":
        return layer[2], layer[3]
    if layer[0] == "layer_norm":
        return layer[3], layer[4]
    return ()


def _layer_norm_back(d: torch.Tensor, normal: torch.Tensor, inv: torch.Tensor) -> torch.Tensor:
    """The layer norm's Jacobian in its input applied to d (it is symmetric, so one
    formula serves J and Jᵀ)."""
    return inv * (d - d.mean(-1, keepdim=True) - normal * (d * normal).mean(-1, keepdim=True))
