"""λ of one agent: the controllers that move it against J_c (its episode cost) and the limit
d, one class per rule, each built from the fields of ``[learner.lagrange]`` it reads
(docs/algorithm.md, "λ update"):

- ``MappoLLambda`` (MAPPO-L / SafePO's multi-agent scripts), per minibatch:
  λ ← max(0, λ + α_λ((1−γ)(J_c − d) + mean(r · A_c)));
- ``AdamLambda`` (SafePO's and OmniSafe's PPO-Lag), per iteration: one Adam step of size
  α_λ on the loss −λ·e (β₁ 0.9, β₂ 0.999), then λ projected onto [0, λ_max], where e
  is J_c − d;
- ``PidLambda`` (Stooke et al., 2020), per iteration, on the error e = (J_c − d)/max(d, 1)
  normalised by the limit: I ← clip(I + e, 0, λ_max/K_i) (no windup either way),
  λ = clip(K_p e + K_i I + K_d max(0, e − e_prev), 0, λ_max).

With ``error_clip`` c > 0 the adaptive rules step on the error in units of d clipped to
±c, and they scale an error under the limit (J_c < d) by ``fall_scale``, so that λ can
fall slower than it rises.
The adaptive rules pair with the advantage (A − λA_c)/(1 + λ) (node/rules/update.py)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    from node.agent.config import LagrangeConfig

ADAM_BETA1, ADAM_BETA2, ADAM_EPS = 0.9, 0.999, 1e-8


@dataclass
class Lagrangian:
    """λ and the hooks the update rules call; a rule moves it in one of them."""

    value: float = 0.78

    adaptive: ClassVar[bool] = False  # (A − λA_c)/(1 + λ) rather than A − λA_c
    steps_per_minibatch: ClassVar[bool] = False  # whether minibatch_step moves λ
    _STATE: ClassVar[tuple[str, ...]] = ("value",)

    def minibatch_step(self, episode_cost: float, limit: float, ratio_cost_adv: float) -> None:
        pass

    def iteration_step(self, episode_cost: float, limit: float) -> None:
        pass

    def state_dict(self) -> dict:
        return {name: getattr(self, name) for name in self._STATE}

    def load_state_dict(self, state: dict) -> None:
        fresh = type(self)()
        for name in self._STATE:
            setattr(self, name, state.get(name, getattr(fresh, name)))


@dataclass
class MappoLLambda(Lagrangian):
    lr: float = 1e-7
    gamma: float = 0.99

    steps_per_minibatch: ClassVar[bool] = True

    @classmethod
    def of(cls, cfg: LagrangeConfig, gamma: float) -> MappoLLambda:
        return cls(value=cfg.init, lr=cfg.lr, gamma=gamma)

    def minibatch_step(self, episode_cost: float, limit: float, ratio_cost_adv: float) -> None:
        step = (1 - self.gamma) * (episode_cost - limit) + ratio_cost_adv
        self.value = max(0.0, self.value + self.lr * step)


@dataclass
class _AdaptiveLambda(Lagrangian):
    """What the per-iteration rules share: λ_max, the error in units of d and its clip,
    and the slower fall."""

    max_value: float = 100.0
    error_clip: float = 0.0
    fall_scale: float = 1.0

    adaptive: ClassVar[bool] = True

    @staticmethod
    def shared(cfg: LagrangeConfig) -> dict:
        """The fields every adaptive rule reads from ``[learner.lagrange]``."""
        return {
            "value": cfg.init,
            "max_value": cfg.max,
            "error_clip": cfg.error_clip,
            "fall_scale": cfg.fall_scale,
        }

    def in_limits(self, episode_cost: float, limit: float) -> float:
        """(J_c − d)/max(d, 1), clipped to ±error_clip if set."""
        error = (episode_cost - limit) / max(limit, 1.0)
        if self.error_clip > 0:
            error = float(np.clip(error, -self.error_clip, self.error_clip))
        return error

    def scale_fall(self, error: float) -> float:
        return error * self.fall_scale if error < 0 else error


@dataclass
class AdamLambda(_AdaptiveLambda):
    lr: float = 1e-7
    adam_m: float = 0.0
    adam_v: float = 0.0
    adam_t: int = 0

    _STATE: ClassVar[tuple[str, ...]] = ("value", "adam_m", "adam_v", "adam_t")

    @classmethod
    def of(cls, cfg: LagrangeConfig, gamma: float) -> AdamLambda:
        return cls(**cls.shared(cfg), lr=cfg.lr)

    def iteration_step(self, episode_cost: float, limit: float) -> None:
        # on the raw error (SafePO's and OmniSafe's) unless it is clipped in units of d
        error = self.in_limits(episode_cost, limit) if self.error_clip > 0 else episode_cost - limit
        grad = -self.scale_fall(error)  # d/dλ of the loss −λ·e
        b1, b2 = ADAM_BETA1, ADAM_BETA2
        self.adam_t += 1
        self.adam_m = b1 * self.adam_m + (1 - b1) * grad
        self.adam_v = b2 * self.adam_v + (1 - b2) * grad * grad
        m_hat = self.adam_m / (1 - b1**self.adam_t)
        v_hat = self.adam_v / (1 - b2**self.adam_t)
        step = self.lr * m_hat / (np.sqrt(v_hat) + ADAM_EPS)
        self.value = min(max(0.0, self.value - step), self.max_value)


@dataclass
class PidLambda(_AdaptiveLambda):
    kp: float = 0.1
    ki: float = 0.01
    kd: float = 0.01
    integral: float = 0.0
    prev_error: float = 0.0

    _STATE: ClassVar[tuple[str, ...]] = ("value", "integral", "prev_error")

    @classmethod
    def of(cls, cfg: LagrangeConfig, gamma: float) -> PidLambda:
        return cls(**cls.shared(cfg), kp=cfg.kp, ki=cfg.ki, kd=cfg.kd)

    def iteration_step(self, episode_cost: float, limit: float) -> None:
        error = self.scale_fall(self.in_limits(episode_cost, limit))
        ceiling = self.max_value / self.ki if self.ki > 0 else float("inf")
        self.integral = min(max(0.0, self.integral + error), ceiling)
        derivative = max(0.0, error - self.prev_error)
        self.prev_error = error
        raw = self.kp * error + self.ki * self.integral + self.kd * derivative
        self.value = min(max(0.0, raw), self.max_value)


LAGRANGE_RULES: dict[str, type[MappoLLambda | AdamLambda | PidLambda]] = {
    "mappo-l": MappoLLambda,
    "adam": AdamLambda,
    "pid": PidLambda,
}


def make_lagrangian(cfg: LagrangeConfig, gamma: float) -> Lagrangian:
    """λ₀ and its controller from ``[learner.lagrange]`` (``rule`` names the class)."""
    return LAGRANGE_RULES[cfg.rule].of(cfg, gamma)
