"""Trust-region actor updates (docs/algorithm.md, "Trust-region rules"). HATRPO: per agent in
the sequential order, maximise the surrogate E[M · r · A] subject to the mean
KL(π_old ‖ π_new) ≤ δ, by one natural-gradient step found with conjugate gradient on
Fisher-vector products, scaled to the KL bound, then a backtracking line search that takes
the first step meeting the bound and improving the surrogate enough. Defaults follow HARL's
HATRPO ([learner.trust_region]).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import torch
from torch import nn

from node.algo import LagrangeMultiplier, normalize_advantages
from node.update import Batch, PPOClip


def flat(tensors: Iterable[torch.Tensor]) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def set_flat(module: nn.Module, values: torch.Tensor) -> None:
    """Write a flat vector back into ``module``'s parameters, in their order."""
    start = 0
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(values[start : start + p.numel()].view_as(p))
            start += p.numel()


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iterations: int, tol: float
) -> torch.Tensor:
    """x with A x ≈ b for a symmetric positive definite A given as ``matvec``."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iterations):
        if rr < tol:
            break
        ap = matvec(p)
        alpha = rr / (p @ ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def fisher_vector_product(
    actor: nn.Module, obs: torch.Tensor, damping: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    """v ↦ (F + damping·I) v, with F the Hessian of the mean KL(π_now ‖ π) at π = π_now
    (the Fisher matrix), by double backward."""
    params = list(actor.parameters())
    now = actor.snapshot(obs)
    grad = flat(torch.autograd.grad(actor.kl_from(now, obs).mean(), params, create_graph=True))

    def product(v: torch.Tensor) -> torch.Tensor:
        hv = torch.autograd.grad(grad @ v, params, retain_graph=True)
        return flat(hv) + damping * v

    return product


class HATRPO(PPOClip):
    """HATRPO's step on the reward advantage; a Lagrangian variant overrides ``advantage``
    and the λ hooks as PPO-Lagrangian does."""

    name = "hatrpo"

    def surrogate(self, actor, batch: Batch, m: torch.Tensor, adv: torch.Tensor) -> torch.Tensor:
        ratio = torch.exp(actor.log_prob(batch.obs, batch.actions) - batch.logp)
        return (m * ratio * adv).mean()

    def update(
        self,
        actor: nn.Module,
        optimiser: torch.optim.Optimizer,
        batch: Batch,
        factor: np.ndarray | None,
        minibatches: Iterable[torch.Tensor],
        lagrange: LagrangeMultiplier,
    ) -> tuple[np.ndarray, dict]:
        """One trust-region step on the whole batch (no optimiser, no minibatches)."""
        tr = self.cfg.trust_region
        n = len(batch)
        m = torch.ones(n) if factor is None else torch.tensor(factor, dtype=torch.float32)
        adv_r = normalize_advantages(torch.as_tensor(batch.reward_advantage, dtype=torch.float32))
        adv_c = normalize_advantages(torch.as_tensor(batch.cost_advantage, dtype=torch.float32))
        adv = self.advantage(adv_r, adv_c, lagrange)
        params = list(actor.parameters())
        old = actor.snapshot(batch.obs)
        loss = self.surrogate(actor, batch, m, adv)
        grad = flat(torch.autograd.grad(loss, params))
        fvp = fisher_vector_product(actor, batch.obs, tr.damping)
        direction = conjugate_gradient(fvp, grad, tr.cg_iterations, tr.cg_residual_tol)
        shs = float(0.5 * (direction @ fvp(direction)))
        start, base = flat(params).detach().clone(), float(loss.detach())
        fraction, accepted, kl, improve = 1.0, False, 0.0, 0.0
        # no direction (a batch without signal): no step, rather than a step of 0 / 0
        searches = tr.line_search_steps if shs > 0 and np.isfinite(shs) else 0
        step = np.sqrt(tr.kl_threshold / shs) * direction if searches else direction
        expected = float(grad @ step)
        for _ in range(searches):
            set_flat(actor, start + fraction * step)
            with torch.no_grad():
                improve = float(self.surrogate(actor, batch, m, adv)) - base
                kl = float(actor.kl_from(old, batch.obs).mean())
            if kl < tr.kl_threshold and improve > 0 and improve / expected > tr.accept_ratio:
                accepted = True
                break
            expected *= tr.backtrack
            fraction *= tr.backtrack
        if not accepted:
            set_flat(actor, start)
            kl, improve = 0.0, 0.0
        self.after_minibatch(batch, self._ratio(actor, batch), adv_c, lagrange)
        self.after_epochs(batch, lagrange)
        with torch.no_grad():
            entropy = float(actor.entropy(batch.obs))
        stats = {
            "actor_loss": -(base + improve),
            "entropy": entropy,
            "kl": kl,
            "step_accepted": float(accepted),
        }
        return self._ratio(actor, batch).numpy().astype(np.float64), stats

    @staticmethod
    def _ratio(actor, batch: Batch) -> torch.Tensor:
        with torch.no_grad():
            return torch.exp(actor.log_prob(batch.obs, batch.actions) - batch.logp)
