"""Per-agent hyper-parameters (no torch here: the simulator and coordinator read configs
without loading it)."""

from __future__ import annotations

from dataclasses import dataclass

LAGRANGE_RULES = ("mappo-l", "pid")
# the actor-update rules of node/update.py (UPDATE_RULES there), by name
UPDATE_RULE_NAMES = ("ppo", "ppo-lag")


@dataclass
class LearnerConfig:
    """Per-agent hyper-parameters; defaults are the paper's MAPPO-L runs (docs/algorithm.md)."""

    actor_lr: float = 9e-5
    critic_lr: float = 5e-3
    epochs: int = 5
    minibatches: int = 40
    clip: float = 0.2
    gamma: float = 0.99
    gae_lambda: float = 0.95
    entropy_coef: float = 0.01
    max_grad_norm: float = 10.0
    hidden: int = 64
    std_x_coef: float = 1.0
    std_y_coef: float = 0.5
    huber_delta: float = 10.0
    value_clip: float = 0.2  # how far a value prediction may move per update (0: no clip)
    value_coef: float = 1.0
    update: str = "ppo-lag"  # the actor-update rule; a preset sets it
    lagrange_rule: str = "mappo-l"
    lambda_init: float = 0.78
    lambda_lr: float = 1e-7
    pid_kp: float = 0.1
    pid_ki: float = 0.01
    pid_kd: float = 0.01
    cost_limit: float = 25.0  # on the episode cost (sum of per-step costs over an episode)

    def validate(self) -> None:
        positive = ("actor_lr", "critic_lr", "gamma", "max_grad_norm", "std_x_coef", "std_y_coef")
        for name in positive:
            if getattr(self, name) < 0:
                raise ValueError(f"learner.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("epochs", "minibatches", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"learner.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("learner.gamma and learner.gae_lambda must lie in [0, 1]")
        if self.update not in UPDATE_RULE_NAMES:
            raise ValueError(
                f"learner.update {self.update!r} is unknown; "
                f"choose one of {', '.join(UPDATE_RULE_NAMES)}"
            )
        if self.lagrange_rule not in LAGRANGE_RULES:
            raise ValueError(
                f"learner.lagrange_rule {self.lagrange_rule!r} is unknown; "
                f"choose one of {', '.join(LAGRANGE_RULES)}"
            )
