"""The learning math of Scal-MAPPO-L, free of any I/O: GAE, value normalisation, the clipped
surrogate with the sequential factor, and the Lagrange multiplier rules."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from node.config import LagrangeConfig


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    done: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over [T, B] arrays.

    ``next_values[t]`` is V(s_{t+1}); where an episode ended at t it must be the value of the
    episode's final state (the bootstrap of a truncation), and ``terminated`` zeroes it. The
    advantage recursion is cut wherever ``done`` (terminated or truncated). Returns
    (advantages, returns = advantages + values).
    """
    T = len(rewards)
    adv = np.zeros_like(values, dtype=np.float64)
    running = np.zeros(values.shape[1:], dtype=np.float64)
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_values[t] * (1.0 - terminated[t]) - values[t]
        running = delta + gamma * lam * (1.0 - done[t]) * running
        adv[t] = running
    return adv, adv + values


@dataclass
class RunningNorm:
    """Running mean and variance (parallel Welford), for value normalisation."""

    mean: float = 0.0
    var: float = 1.0
    count: float = 1e-4

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).ravel()
        b_mean, b_var, b_count = x.mean(), x.var(), x.size
        delta, total = b_mean - self.mean, self.count + b_count
        self.mean += delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var, self.count = m2 / total, total

    @property
    def std(self) -> float:
        return float(np.sqrt(max(self.var, 1e-8)))

    def normalize(self, x):
        return (x - self.mean) / self.std

    def denormalize(self, x):
        return x * self.std + self.mean

    def state_dict(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var, self.count = state["mean"], state["var"], state["count"]


def normalize_advantages(adv: torch.Tensor) -> torch.Tensor:
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def clipped_surrogate(
    ratio: torch.Tensor, advantage: torch.Tensor, factor: torch.Tensor, clip: float
) -> torch.Tensor:
    """Per-sample Scal-MAPPO-L objective M · min(r A, clip(r, 1±ε) A), to be maximised."""
    unclipped = ratio * advantage
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantage
    return factor * torch.min(unclipped, clipped)


def compound_factor(ratios: list[np.ndarray]) -> np.ndarray | None:
    """The sequential factor M after the given predecessors: the product of their per-sample
    ratios; None (M = 1) when there are none."""
    if not ratios:
        return None
    factor = np.ones_like(ratios[0])
    for r in ratios:
        factor = factor * r
    return factor


ADAM_BETA1, ADAM_EPS = 0.9, 1e-8


@dataclass
class LagrangeMultiplier:
    """λ of one agent, moved by one of three rules against J_c (episode cost) and d:

    - "mappo-l" (MAPPO-L / SafePO's multi-agent scripts), per minibatch:
      λ ← max(0, λ + α_λ((1−γ)(J_c − d) + mean(r · A_c)));
    - "adam" (SafePO's and OmniSafe's PPO-Lag), per iteration: one Adam step of size α_λ on
      the loss −λ·e (β₁ 0.9, β₂ ``beta2``), then λ projected onto [0, λ_max], where e is
      J_c − d;
    - "pid" (Stooke et al., 2020), per iteration, on the error e = (J_c − d)/max(d, 1)
      normalised by the limit: I ← clip(I + e, 0, λ_max/K_i) (no windup either way),
      λ = clip(K_p e + K_i I + K_d max(0, e − e_prev), 0, λ_max).

    Every rule takes d as the tightened limit d·(1 − ``margin``). With ``error_clip`` c > 0
    the adaptive rules step on the error in units of d clipped to ±c, and they scale an
    error under the target (J_c < d) by ``fall_scale``, so that λ can fall slower than it
    rises.
    The adaptive rules ("adam", "pid") pair with the advantage (A − λA_c)/(1 + λ)."""

    rule: str = "mappo-l"
    value: float = 0.78
    lr: float = 1e-7
    gamma: float = 0.99
    kp: float = 0.1
    ki: float = 0.01
    kd: float = 0.01
    max_value: float = 100.0
    beta2: float = 0.999
    margin: float = 0.0
    error_clip: float = 0.0
    fall_scale: float = 1.0
    integral: float = 0.0
    prev_error: float = 0.0
    adam_m: float = 0.0
    adam_v: float = 0.0
    adam_t: int = 0

    @classmethod
    def of(cls, cfg: LagrangeConfig, gamma: float) -> LagrangeMultiplier:
        """λ₀ and the rule's settings from ``[learner.lagrange]``."""
        return cls(
            rule=cfg.rule,
            value=cfg.init,
            lr=cfg.lr,
            gamma=gamma,
            kp=cfg.kp,
            ki=cfg.ki,
            kd=cfg.kd,
            max_value=cfg.max,
            beta2=cfg.beta2,
            margin=cfg.margin,
            error_clip=cfg.error_clip,
            fall_scale=cfg.fall_scale,
        )

    @property
    def adaptive(self) -> bool:
        return self.rule != "mappo-l"

    def minibatch_step(self, episode_cost: float, limit: float, ratio_cost_adv: float) -> None:
        limit *= 1 - self.margin
        if self.rule == "mappo-l":
            step = (1 - self.gamma) * (episode_cost - limit) + ratio_cost_adv
            self.value = max(0.0, self.value + self.lr * step)

    def iteration_step(self, episode_cost: float, limit: float) -> None:
        limit *= 1 - self.margin
        in_limits = (episode_cost - limit) / max(limit, 1.0)  # the error in units of d
        if self.error_clip > 0:
            in_limits = float(np.clip(in_limits, -self.error_clip, self.error_clip))
        if self.rule == "pid":
            self._pid_step(self._scale_fall(in_limits))
        elif self.rule == "adam":
            error = in_limits if self.error_clip > 0 else episode_cost - limit
            self._adam_step(-self._scale_fall(error))  # d/dλ of the loss −λ·e

    def _scale_fall(self, error: float) -> float:
        return error * self.fall_scale if error < 0 else error

    def _pid_step(self, error: float) -> None:
        ceiling = self.max_value / self.ki if self.ki > 0 else float("inf")
        self.integral = min(max(0.0, self.integral + error), ceiling)
        derivative = max(0.0, error - self.prev_error)
        self.prev_error = error
        raw = self.kp * error + self.ki * self.integral + self.kd * derivative
        self.value = min(max(0.0, raw), self.max_value)

    def _adam_step(self, grad: float) -> None:
        b1, b2 = ADAM_BETA1, self.beta2
        self.adam_t += 1
        self.adam_m = b1 * self.adam_m + (1 - b1) * grad
        self.adam_v = b2 * self.adam_v + (1 - b2) * grad * grad
        m_hat = self.adam_m / (1 - b1**self.adam_t)
        v_hat = self.adam_v / (1 - b2**self.adam_t)
        step = self.lr * m_hat / (np.sqrt(v_hat) + ADAM_EPS)
        self.value = min(max(0.0, self.value - step), self.max_value)

    _STATE = ("value", "integral", "prev_error", "adam_m", "adam_v", "adam_t")

    def state_dict(self) -> dict:
        return {name: getattr(self, name) for name in self._STATE}

    def load_state_dict(self, state: dict) -> None:
        for name in self._STATE:
            setattr(self, name, state.get(name, getattr(type(self)(), name)))
