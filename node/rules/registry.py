"""The registry of actor-update rules: one ``RuleSpec`` per rule says everything the rest of
the system reads about it (its update class, its learner class and what that learner takes,
the phases of a networked update and the keys they travel on, the policy's kind). The
config's validation, ``make_learner``, the node's message plan, the traffic model and the
presets all read it. Torch-free: the coordinator and the simulator read configs without
loading torch, so a spec names its classes by import path and they load on first use.
"""

from __future__ import annotations

import pkgutil
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from node.agent.config import LearnerConfig

# where a rule's message phases travel: "peer" keys reach the κ-hop neighbours,
# "consensus" keys the neighbours on the communication graph
PHASE_KINDS = ("peer", "consensus")
# what a learner may take beyond the Learner's own arguments, from the run's Topology
LEARNER_INPUTS = ("neighbours", "links")


@dataclass(frozen=True)
class RuleSpec:
    """One actor-update rule. ``update`` and ``learner`` are "module:Class" paths.
    ``phases`` are a networked rule's update phases in order, each with the key kind it
    travels on; a rule with phases updates simultaneously with its neighbours' values
    (the networked scheme), one without is the Learner's (sequential or simultaneous, as
    its preset says). ``linear_policy``: the policy is a softmax over a linear map of the
    input instead of the reference MLP."""

    name: str
    update: str
    learner: str = "node.agent.learner:Learner"
    learner_inputs: tuple[str, ...] = ()
    phases: tuple[tuple[str, str], ...] = ()
    linear_policy: bool = False

    @property
    def networked(self) -> bool:
        return bool(self.phases)

    def phases_on(self, kind: str) -> tuple[str, ...]:
        """The phases of this rule's update that travel on keys of ``kind``."""
        return tuple(phase for phase, on in self.phases if on == kind)

    def update_class(self) -> type:
        return pkgutil.resolve_name(self.update)

    def learner_class(self) -> type:
        return pkgutil.resolve_name(self.learner)


RULES: dict[str, RuleSpec] = {
    spec.name: spec
    for spec in (
        RuleSpec("ppo", "node.rules.update:PPOClip"),
        RuleSpec("ppo-lag", "node.rules.update:PPOLagrangian"),
        RuleSpec("hatrpo", "node.rules.trust_region:HATRPO"),
        RuleSpec("macpo", "node.rules.trust_region:MACPO"),
        RuleSpec(
            "primal-dual",
            "node.rules.update:ScorePolicyGradient",
            learner="node.networked.primal_dual:PrimalDualLearner",
            learner_inputs=("neighbours",),
            phases=(("actions", "peer"), ("scores", "peer")),
        ),
        RuleSpec(
            "safe-dec-pg",
            "node.networked.tracking:GradientTracking",
            learner="node.networked.dec_pg:SafeDecPGLearner",
            learner_inputs=("neighbours", "links"),
            phases=(("actions", "peer"), ("consensus", "consensus")),
            linear_policy=True,
        ),
    )
}


def make_update_rule(cfg: LearnerConfig):
    """The update rule ``cfg.update`` names, built from the learner's config."""
    return RULES[cfg.update].update_class()(cfg)
