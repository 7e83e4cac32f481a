"""torch's fused Adam without the compiler stack.

``torch.optim`` wraps ``step``, ``zero_grad``, ``add_param_group`` and the state-dict
methods in guards for ``torch.compile``; their first call imports ``torch._dynamo``, which
pulls in sympy and some 800 modules (about 70 MB of a learner process, a fifth of it).
Outside ``torch.compile`` the guards do nothing, so here they are passed over: the
methods are marked as already guarded, and ``step`` calls Adam's own step under
``no_grad`` as the guard would. The arithmetic is torch's fused kernel, bit for bit."""

from __future__ import annotations

import inspect
from collections.abc import Iterable

import torch

# Adam.step itself, under the profiling and grad-mode wrappers torch puts around it
_ADAM_STEP = inspect.unwrap(torch.optim.Adam.step)


def _mark_guards_done() -> None:
    for cls in (torch.optim.Optimizer, torch.optim.Adam):
        for attr in vars(cls).values():
            fn = getattr(attr, "__wrapped__", None)
            code = getattr(attr, "__code__", None)
            if fn is not None and code is not None and code.co_filename.endswith("_compile.py"):
                # what torch._compile's guard caches after importing torch._dynamo
                fn.__dynamo_disable = fn


_mark_guards_done()


def adam(params: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """The learners' optimiser: fused Adam (one kernel per step instead of a dozen ops per
    parameter), ε = 1e-5 as in MAPPO."""
    return torch.optim.Adam(params, lr=lr, eps=1e-5, fused=True)


def step(optimiser: torch.optim.Adam) -> None:
    """``optimiser.step()`` without importing the compiler stack. Once every parameter has
    its Adam state, the fused kernel is called as Adam's own step calls it, without the
    per-step regrouping of the state (a tenth of a small actor's minibatch step)."""
    with torch.no_grad():
        direct = _direct_step_arguments(optimiser)
        if direct is None:
            _ADAM_STEP(optimiser)
            return
        params, grads, exp_avgs, exp_avg_sqs, steps, group = direct
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params, grads, exp_avgs, exp_avg_sqs, [], steps,
            amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2,
            weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
            grad_scale=None, found_inf=None,
        )  # fmt: skip


def _direct_step_arguments(optimiser: torch.optim.Adam) -> tuple | None:
    """The fused kernel's lists, or None where Adam's own step must run (a first step, a
    parameter without a gradient, an option the direct call does not take)."""
    if len(optimiser.param_groups) != 1:
        return None
    group = optimiser.param_groups[0]
    if not group["fused"] or group["amsgrad"] or group["maximize"] or group["differentiable"]:
        return None
    if group.get("decoupled_weight_decay") or isinstance(group["lr"], torch.Tensor):
        return None
    params, state = group["params"], optimiser.state
    grads = [p.grad for p in params]
    if any(g is None for g in grads) or any(p not in state for p in params):
        return None
    states = [state[p] for p in params]
    exp_avgs = [s["exp_avg"] for s in states]
    exp_avg_sqs = [s["exp_avg_sq"] for s in states]
    return params, grads, exp_avgs, exp_avg_sqs, [s["step"] for s in states], group


def clip_grad_norm(parameters: Iterable[torch.nn.Parameter], max_norm: float) -> None:
    """``torch.nn.utils.clip_grad_norm_(parameters, max_norm, foreach=True)`` for the CPU
    float32 parameters of one network, without its per-call grouping of the tensors by
    device and dtype (a fifth of a small actor's minibatch step): the same kernels in the
    same order, so the same gradients bit for bit (tests/test_learner.py)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return
    with torch.no_grad():
        total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
        torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))


def set_gradients(parameters: list[torch.nn.Parameter], grads: list[torch.Tensor]) -> None:
    """Give each parameter its gradient (computed by hand: node/agent/backprop.py)."""
    if len(parameters) != len(grads):
        raise ValueError(f"{len(grads)} gradients for {len(parameters)} parameters")
    for p, g in zip(parameters, grads):
        p.grad = g
