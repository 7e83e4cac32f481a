"""Actor-update rules: how one agent turns its batch and the sequential factor M into a new
policy. PPO-clip is the base; a variant overrides the hooks it changes (the way OmniSafe's
``PPOLag(PPO)`` does). A new rule is a class here or in its own module (the trust-region
ones: node/rules/trust_region.py) and one ``RuleSpec`` in node/rules/registry.py's ``RULES``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from node.agent import optim
from node.agent.config import LearnerConfig
from node.agent.gae import normalize_advantages
from node.rules.lagrange import Lagrangian


def _clip_terms(
    ratio: torch.Tensor, advantage: torch.Tensor, clip: float
) -> tuple[torch.Tensor, torch.Tensor]:
    return ratio * advantage, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantage


def clipped_surrogate(
    ratio: torch.Tensor, advantage: torch.Tensor, factor: torch.Tensor, clip: float
) -> torch.Tensor:
    """Per-sample Scal-MAPPO-L objective M · min(r A, clip(r, 1±ε) A), to be maximised."""
    unclipped, clipped = _clip_terms(ratio, advantage, clip)
    return factor * torch.min(unclipped, clipped)


def clipped_surrogate_and_slope(
    ratio: torch.Tensor, advantage: torch.Tensor, factor: torch.Tensor, clip: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``clipped_surrogate`` and its derivative in the ratio, per sample: M·A where the
    unclipped term is the smaller (or the two are equal), 0 where the clip holds it. At a
    tie autograd splits the gradient between the two terms, and they sum to M·A again."""
    unclipped, clipped = _clip_terms(ratio, advantage, clip)
    objective = factor * torch.min(unclipped, clipped)
    return objective, factor * advantage * (unclipped <= clipped)


def compound_factor(ratios: list[np.ndarray]) -> np.ndarray | None:
    """The sequential factor M after the given predecessors: the product of their per-sample
    ratios; None (M = 1) when there are none."""
    if not ratios:
        return None
    factor = np.ones_like(ratios[0])
    for r in ratios:
        factor = factor * r
    return factor


@dataclass
class Batch:
    """One agent's training data of one iteration, flattened over the T·B samples."""

    obs: torch.Tensor  # [N, obs_dim] κ-hop inputs
    actions: torch.Tensor  # [N, act_dim]
    logp: torch.Tensor  # [N] log π_old(a | s)
    reward_advantage: np.ndarray  # [N] GAE of the reward (not normalised)
    reward_return: np.ndarray  # [N] the reward critic's targets (normalised units)
    cost_advantage: np.ndarray  # [N] GAE of the cost
    cost_return: np.ndarray  # [N] the cost critic's targets (normalised units)
    reward_value: np.ndarray  # [N] the reward critic's prediction at collection (normalised)
    cost_value: np.ndarray  # [N] the cost critic's, likewise
    episode_cost: float  # J_c: this agent's mean episode cost in the rollout
    cost_scale: float = 1.0  # σ̄ of the "running" cost advantage (node/agent/learner.py)

    def __len__(self) -> int:
        return len(self.logp)

    @staticmethod
    def rows(batch: Batch, idx: torch.Tensor) -> Batch:
        """The samples ``idx`` of ``batch`` (its episode cost kept)."""
        pick = idx.numpy()
        return Batch(
            batch.obs[idx],
            batch.actions[idx],
            batch.logp[idx],
            batch.reward_advantage[pick],
            batch.reward_return[pick],
            batch.cost_advantage[pick],
            batch.cost_return[pick],
            batch.reward_value[pick],
            batch.cost_value[pick],
            batch.episode_cost,
            batch.cost_scale,
        )


class PPOClip:
    """PPO-clip on the reward advantage: maximise E[M · min(r A, clip(r, 1±ε) A)] plus the
    entropy bonus, epochs of minibatches."""

    def __init__(self, cfg: LearnerConfig):
        self.cfg = cfg

    # hooks a variant overrides
    def advantage(
        self, reward: torch.Tensor, cost: torch.Tensor, lagrange: Lagrangian
    ) -> torch.Tensor:
        return reward

    def after_minibatch(
        self, batch: Batch, ratio: torch.Tensor, cost: torch.Tensor, lagrange: Lagrangian
    ) -> None:
        pass

    def before_epochs(self, batch: Batch, lagrange: Lagrangian) -> None:
        pass

    def weights(
        self, batch: Batch, factor: np.ndarray | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The factor M per sample (1 for the first agent), the normalised reward advantage
        and the cost advantage, normalised or on its running scale
        (``learner.cost_advantage``)."""
        n = len(batch)
        m = torch.ones(n) if factor is None else torch.tensor(factor, dtype=torch.float32)
        adv_r = normalize_advantages(torch.as_tensor(batch.reward_advantage, dtype=torch.float32))
        adv_c = torch.as_tensor(batch.cost_advantage, dtype=torch.float32)
        if self.cfg.cost_advantage == "running":
            adv_c = (adv_c - adv_c.mean()) / (batch.cost_scale + 1e-8)
        else:
            adv_c = normalize_advantages(adv_c)
        return m, adv_r, adv_c

    # the update itself
    def update(
        self,
        actor: nn.Module,
        optimiser: torch.optim.Optimizer,
        batch: Batch,
        factor: np.ndarray | None,
        minibatches: Iterable[torch.Tensor],
        lagrange: Lagrangian,
    ) -> tuple[np.ndarray, dict]:
        """Returns this agent's ratio π_new/π_old on the whole batch (for the next agent's
        M) and the update's statistics."""
        cfg = self.cfg
        self.before_epochs(batch, lagrange)
        m, adv_r, adv_c = self.weights(batch, factor)
        params = list(actor.parameters())
        # λ holds still over the epochs unless the rule steps it per minibatch
        fixed = None if lagrange.steps_per_minibatch else self.advantage(adv_r, adv_c, lagrange)
        stats = []
        for idx in minibatches:
            with torch.no_grad():
                policy = actor.tape(batch.obs[idx], batch.actions[idx])
                ratio = torch.exp(policy.logp - batch.logp[idx])
                if fixed is None:
                    advantage = self.advantage(adv_r[idx], adv_c[idx], lagrange)
                else:
                    advantage = fixed[idx]
                objective, slope = clipped_surrogate_and_slope(ratio, advantage, m[idx], cfg.clip)
                loss = -objective.mean() - cfg.entropy_coef * policy.entropy
                d_logp = slope * ratio * (-1.0 / len(ratio))
                optim.set_gradients(params, policy.gradient(d_logp, -cfg.entropy_coef))
            optim.clip_grad_norm(params, cfg.max_grad_norm)
            optim.step(optimiser)
            self.after_minibatch(batch, ratio, adv_c[idx], lagrange)
            kl = (batch.logp[idx] - policy.logp).mean()
            stats.append(torch.stack([loss, policy.entropy, kl]))
        with torch.no_grad():
            logp = actor.log_prob(batch.obs, batch.actions)
            new_ratio = torch.exp(logp - batch.logp).numpy().astype(np.float64)
        loss, ent, kl = torch.stack(stats).mean(0).tolist()
        return new_ratio, {"actor_loss": loss, "entropy": ent, "kl": kl}


class PPOLagrangian(PPOClip):
    """PPO-clip on the Lagrangian advantage, with λ moved by its rule
    (``learner.lagrange.rule``): A − λ·A_c under MAPPO-L's rule, which steps λ after each
    minibatch; (A − λ·A_c)/(1 + λ) under the adaptive ones, whose λ can grow large and
    which step it once per iteration on this rollout's J_c before the actor's epochs (as
    OmniSafe's PPOLag does), so that the actor weighs the cost of the rollout it learns
    from."""

    def advantage(
        self, reward: torch.Tensor, cost: torch.Tensor, lagrange: Lagrangian
    ) -> torch.Tensor:
        lam = lagrange.value
        return (reward - lam * cost) / (1 + lam) if lagrange.adaptive else reward - lam * cost

    def after_minibatch(
        self, batch: Batch, ratio: torch.Tensor, cost: torch.Tensor, lagrange: Lagrangian
    ) -> None:
        if not lagrange.steps_per_minibatch:
            return  # the adaptive rules step λ once, before the epochs
        ratio_cost = float((ratio * cost).mean())
        lagrange.minibatch_step(batch.episode_cost, self.cfg.cost_limit, ratio_cost)

    def before_epochs(self, batch: Batch, lagrange: Lagrangian) -> None:
        lagrange.iteration_step(batch.episode_cost, self.cfg.cost_limit)


class ScorePolicyGradient:
    """The primal-dual actor-critic's step (node/networked/primal_dual.py): one plain
    policy-gradient step on −mean(score · log π(a | s)), the score per sample given (no
    ratio, no clip, no baseline, as the reference's)."""

    def __init__(self, cfg: LearnerConfig):
        self.cfg = cfg

    def step(
        self,
        actor: nn.Module,
        optimiser: torch.optim.Optimizer,
        obs: torch.Tensor,
        actions: torch.Tensor,
        score: np.ndarray,
    ) -> dict:
        logp = actor.log_prob(obs, actions)
        loss = -(torch.as_tensor(score, dtype=torch.float32) * logp).mean()
        optimiser.zero_grad()
        loss.backward()
        optim.clip_grad_norm(actor.parameters(), self.cfg.max_grad_norm)
        optim.step(optimiser)
        with torch.no_grad():
            entropy = actor.entropy(obs)
            kl = (logp.detach() - actor.log_prob(obs, actions)).mean()
        return {"actor_loss": float(loss.detach()), "entropy": float(entropy), "kl": float(kl)}
