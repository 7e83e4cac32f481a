"""A toy PPO-family rule, as a user would add one: a module with the class and one
``RuleSpec`` (tests/test_update.py registers it with a preset and runs it on both
transports). PPO-clip on the sign of the reward advantage."""

import torch

from node.rules.lagrange import Lagrangian
from node.rules.update import PPOClip


class SignAdvantagePPO(PPOClip):
    def advantage(
        self, reward: torch.Tensor, cost: torch.Tensor, lagrange: Lagrangian
    ) -> torch.Tensor:
        return torch.sign(reward)


REGISTER = """
from coordinator.presets import PRESETS, Preset
from node.rules.registry import RULES, RuleSpec

RULES["sign-ppo"] = RuleSpec("sign-ppo", "tests.toy_rule:SignAdvantagePPO")
PRESETS["sign-happo"] = Preset("sequential", "sign-ppo", "diameter", "HAPPO on sign(A)")
"""
