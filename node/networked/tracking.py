"""The actor-update rule of ``safe-dec-pg`` (node/networked/dec_pg.py): consensus on the copies of
the joint policy, gradient tracking, and the perturbed dual step. Plain numpy."""

from __future__ import annotations

import numpy as np

from node.agent.config import LearnerConfig


def metropolis_weights(links: tuple[tuple[int, ...], ...], agent: int) -> dict[int, float]:
    """Row ``agent`` of the Metropolis mixing matrix of the graph whose closed
    neighbourhoods are ``links``: W_ij = 1 / (1 + max(deg i, deg j)) on an edge, the rest of
    the row's mass on W_ii. Symmetric and doubly stochastic."""
    degree = [len(hood) - 1 for hood in links]
    row = {j: 1.0 / (1 + max(degree[agent], degree[j])) for j in links[agent] if j != agent}
    row[agent] = 1.0 - sum(row.values())
    return row


class GradientTracking:
    """Decentralised gradient ascent with gradient tracking on θ, projected perturbed
    gradient descent on λ (the template of Safe Dec-PG; docs/algorithm.md)."""

    def __init__(self, cfg: LearnerConfig):
        self.cfg = cfg

    def step(
        self,
        weights: dict[int, float],
        copies: dict[int, np.ndarray],
        gradient: np.ndarray,
        last_gradient: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(θ_i, y_i) of the next iteration from the neighbours' (θ_j, y_j) (each one flat
        vector, θ then y): y_i ← Σ_j W_ij y_j + ĝ_i − ĝ_i^prev, θ_i ← Σ_j W_ij θ_j + α y_i."""
        mixed = sum(w * copies[j] for j, w in sorted(weights.items()))
        size = gradient.size
        tracker = mixed[size:].reshape(gradient.shape) + gradient - last_gradient
        theta = mixed[:size].reshape(gradient.shape) + self.cfg.dec_pg.step * tracker
        return theta, tracker

    def dual_step(self, lam: float, episode_cost: float, rounds: int) -> float:
        """λ ← clip((1 − β γ_r) λ + β (Ĵ_c − d), 0, λ_max) with γ_r = γ_0 / √r: gradient
        descent on the Lagrangian perturbed by −(γ_r/2) λ² (r ≥ 1, the iterations done)."""
        dp = self.cfg.dec_pg
        perturbation = dp.perturbation / np.sqrt(rounds)
        lam = (1 - dp.dual_lr * perturbation) * lam + dp.dual_lr * (
            episode_cost - self.cfg.cost_limit
        )
        return float(np.clip(lam, 0.0, dp.lambda_max))
