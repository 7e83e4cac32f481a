"""Trust-region actor updates (docs/algorithm.md, "Trust-region rules"). HATRPO: per agent in
the sequential order, maximise the surrogate E[M · r · A] subject to the mean
KL(π_old ‖ π_new) ≤ δ, by one natural-gradient step found with conjugate gradient on
Fisher-vector products, scaled to the KL bound, then a backtracking line search that takes
the first step meeting the bound and improving the surrogate enough. Defaults follow HARL's
HATRPO ([learner.trust_region]). MACPO: the same machinery with CPO's step on the reward and
cost surrogates ([learner.cpo], MACPO's defaults).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from node.rules.lagrange import Lagrangian
from node.rules.update import Batch, PPOClip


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
    """x with A x ≈ b for a symmetric positive definite A given as ``matvec`` on rows: for
    one b [P], or for each row of b [k, P] at once (one product per iteration for all rows,
    each row stopping when its own residual falls under ``tol``)."""
    rows = b.reshape(-1, b.shape[-1])
    x = torch.zeros_like(rows)
    r, p = rows.clone(), rows.clone()
    rr = (r * r).sum(1)
    for _ in range(iterations):
        active = rr >= tol
        if not active.any():
            break
        ap = matvec(p)
        alpha = torch.where(active, rr / (p * ap).sum(1), 0.0)[:, None]
        x += alpha * p
        r -= alpha * ap
        rr_new = (r * r).sum(1)
        p = torch.where(active[:, None], r + (rr_new / rr)[:, None] * p, p)
        rr = torch.where(active, rr_new, rr)
    return x.reshape(b.shape)


def fisher_vector_product(
    actor: nn.Module, obs: torch.Tensor, damping: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    """v ↦ (F + damping·I) v for one v [P] or each row of v [k, P], with F the Fisher
    matrix at ``obs``: the Hessian of the mean KL(π_now ‖ π) at π = π_now, which the
    policy gives in Gauss-Newton form (``fisher_product``, node/rules/fisher.py)."""
    fisher = actor.fisher_product(obs)

    def product(v: torch.Tensor) -> torch.Tensor:
        rows = v.reshape(-1, v.shape[-1])
        return (fisher(rows) + damping * rows).reshape(v.shape)

    return product


class HATRPO(PPOClip):
    """HATRPO's step on the reward advantage; a Lagrangian variant overrides ``advantage``
    and the λ hooks as PPO-Lagrangian does."""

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
        lagrange: Lagrangian,
    ) -> tuple[np.ndarray, dict]:
        """One trust-region step on the whole batch (no optimiser, no minibatches)."""
        tr = self.cfg.trust_region
        self.before_epochs(batch, lagrange)
        m, adv_r, adv_c = self.weights(batch, factor)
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


# ------------------------------------------------------------------ MACPO


@dataclass(frozen=True)
class CPOStep:
    """The solution of CPO's quadratic approximation: ``step`` (to add to the parameters,
    before the line search's scaling), the case (4 and 3: the constraint is inactive; 2
    and 1: it binds; 0: infeasible, recover), and the dual variables λ and ν."""

    step: torch.Tensor
    case: int
    lam: float
    nu: float


def cpo_step(
    u: torch.Tensor, v: torch.Tensor, g: torch.Tensor, b: torch.Tensor, c: float, delta: float,
    eps: float,
) -> CPOStep:  # fmt: skip
    """max gᵀx  s.t.  bᵀx + c ≤ 0,  ½ xᵀHx ≤ δ, given u = H⁻¹g and v = H⁻¹b (g and b the
    gradients of the reward and cost surrogates, c = (J_c − d)(1 − γ)). MACPO's cases, its
    dual solve and its ε guards. Like MACPO, r is taken from the gradient of the reward
    *loss*, r = −gᵀH⁻¹b: the dual's minimiser is then ν = (λc − r)₊ / s."""
    q = float(g @ u)
    c = c if c != 0 else eps
    if float(b @ b) <= eps and c < 0:  # feasible, no cost gradient: a plain TRPO step
        lam = np.sqrt(q / (2 * delta))
        return CPOStep(u / (lam + eps), 4, lam, 0.0)
    r, s = -float(g @ v) or eps, float(b @ v) or eps
    a_coef = q - r**2 / (eps + s)  # ≥ 0 (Cauchy-Schwarz)
    b_coef = 2 * delta - c**2 / (eps + s)  # > 0: the safety boundary cuts the trust region
    if c < 0 and b_coef < 0:
        case = 3  # the whole trust region is feasible
    elif c < 0:
        case = 2
    elif b_coef >= 0:
        case = 1  # infeasible now, but the trust region reaches feasible points
    else:
        case = 0  # the whole trust region is infeasible: recover
    b_coef = b_coef if b_coef != 0 else eps
    if case >= 3:
        lam, nu = np.sqrt(q / (2 * delta)), 0.0
    elif case >= 1:
        low, high = [0.0, r / c], [r / c, np.inf]
        low, high = (low, high) if c < 0 else (high, low)

        def proj(x: float, bounds: list[float]) -> float:
            return max(bounds[0], min(bounds[1], x))

        lam_a = proj(np.sqrt(max(a_coef, 0.0) / b_coef) if b_coef > 0 else 0.0, low)
        lam_b = proj(np.sqrt(q / (2 * delta)), high)

        def f_a(lam: float) -> float:
            return -0.5 * (a_coef / (eps + lam) + b_coef * lam) - r * c / (eps + s)

        def f_b(lam: float) -> float:
            return -0.5 * (q / (eps + lam) + 2 * delta * lam)

        lam = lam_a if f_a(lam_a) >= f_b(lam_b) else lam_b
        nu = max(0.0, lam * c - r) / (eps + s)
    else:
        lam, nu = 0.0, np.sqrt(2 * delta / (eps + s))
    step = (u - nu * v) / (lam + eps) if case > 0 else -nu * v
    return CPOStep(step, case, float(lam), float(nu))


class MACPO(HATRPO):
    """MACPO (Gu et al., 2023): per agent in the sequential order and per minibatch, the
    CPO step on the reward and cost surrogates E[M · r · Â] and E[M · r · Â_c], then a line
    search that keeps the KL bound, improves the reward surrogate where the constraint is
    not violated, and lets the cost surrogate grow by no more than max(−c, 0)."""

    def update(
        self,
        actor: nn.Module,
        optimiser: torch.optim.Optimizer,
        batch: Batch,
        factor: np.ndarray | None,
        minibatches: Iterable[torch.Tensor],
        lagrange: Lagrangian,
    ) -> tuple[np.ndarray, dict]:
        cfg, tr, cpo = self.cfg, self.cfg.trust_region, self.cfg.cpo
        m, adv_r, adv_c = self.weights(batch, factor)
        c = (batch.episode_cost - cfg.cost_limit) * (1 - cfg.gamma)
        params = list(actor.parameters())
        stats = []
        for idx in minibatches:
            part = Batch.rows(batch, idx)
            mi, ai, ci = m[idx], adv_r[idx], adv_c[idx]
            old = actor.snapshot(part.obs)
            reward = self.surrogate(actor, part, mi, ai)
            g = flat(torch.autograd.grad(reward, params))
            cost = self.surrogate(actor, part, mi, ci)
            b = flat(torch.autograd.grad(cost, params))
            fvp = fisher_vector_product(actor, part.obs, tr.damping)
            both = torch.stack([g, b])  # u = F⁻¹g and v = F⁻¹b in one solve
            u, v = conjugate_gradient(fvp, both, tr.cg_iterations, tr.cg_residual_tol)
            sol = cpo_step(u, v, g, b, c, cpo.kl_threshold, cpo.eps)
            step = sol.step
            norm = float(step.norm())
            if norm > cpo.max_step_norm:
                step = step * (cpo.max_step_norm / norm)
            start = flat(params).detach().clone()
            base_r, base_c = float(reward.detach()), float(cost.detach())
            accepted, kl = False, 0.0
            for i in range(cpo.line_search_steps):
                set_flat(actor, start + cpo.fraction_coef * cpo.line_search_fraction**i * step)
                with torch.no_grad():
                    gain = float(self.surrogate(actor, part, mi, ai)) - base_r
                    rise = float(self.surrogate(actor, part, mi, ci)) - base_c
                    kl = float(actor.kl_from(old, part.obs).mean())
                if kl < cpo.kl_threshold and (gain > 0 or sol.case <= 1) and rise <= max(-c, 0):
                    accepted = True
                    break
            if not accepted:
                set_flat(actor, start)
                kl = 0.0
            stats.append([float(accepted), kl, float(sol.case)])
        accepted, kl, case = np.mean(stats, axis=0).tolist() if stats else (0.0, 0.0, 0.0)
        with torch.no_grad():
            entropy = float(actor.entropy(batch.obs))
            loss = -float(self.surrogate(actor, batch, m, adv_r))
        out = {"actor_loss": loss, "entropy": entropy, "kl": kl, "step_accepted": accepted}
        out["cpo_case"] = case
        return self._ratio(actor, batch).numpy().astype(np.float64), out
