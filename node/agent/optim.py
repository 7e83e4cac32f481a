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
    """``optimiser.step()`` without importing the compiler stack."""
    with torch.no_grad():
        _ADAM_STEP(optimiser)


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
