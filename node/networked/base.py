"""What the networked presets' learners share (primal-dual-ac, safe-dec-pg): an update that
is a coroutine per agent exchanging values with other agents, and the in-process driver
that runs every agent's in lockstep. The node process drives its own over the bus."""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from node.agent.learner import Learner
from simulator.interface import Discrete

# yields (phase, what this agent sends), is sent {j: what agent j sent} for the agents of
# ``sources(phase)`` (itself included), returns the update's statistics
Exchange = Generator[tuple[str, np.ndarray], dict[int, np.ndarray], dict]


class NetworkedLearner(Learner):
    """A Learner whose update is ``exchange`` rather than the actor and critic updates of
    the sequential presets; it keeps the Learner's acting, buffer and J_c. Its actions are
    discrete; ``neighbours`` are N_i^κ in ascending order, i included."""

    def __init__(
        self,
        agent: int,
        obs_dim: int,
        action_space: Discrete,
        cfg,
        seed: int,
        rollout_steps: int,
        num_envs: int,
        episode_length: int = 1000,
        *,
        neighbours: tuple[int, ...],
    ):
        if not isinstance(action_space, Discrete):
            raise ValueError(
                f"the {cfg.update} rule needs a discrete action space (a wireless task)"
            )
        super().__init__(
            agent, obs_dim, action_space, cfg, seed, rollout_steps, num_envs, episode_length
        )
        self.n_actions, self.neighbours = action_space.n, tuple(neighbours)
        self._data: dict | None = None  # the prepared rollout of the iteration in progress

    def sources(self, phase: str) -> tuple[int, ...]:
        """Whose message of ``phase`` this agent needs (itself included)."""
        raise NotImplementedError

    def exchange(self, progress: float) -> Exchange:
        """This agent's update of one iteration (``progress`` in [0, 1) of the run)."""
        raise NotImplementedError

    # the Learner's GAE critics and their background update are not used
    def start_critics(self) -> None:
        pass

    def update_critics(self) -> dict:
        return {}

    def update_actor(self, factor):
        raise RuntimeError(f"{self.cfg.update} updates through exchange, not update_actor")

    def finish_iteration(self) -> None:
        super().finish_iteration()
        self._data = None


def drive_in_process(learners: list[NetworkedLearner], progress: float) -> dict[int, dict]:
    """Every agent's ``exchange`` in lockstep, each receiving a phase's messages only from
    the agents it takes them from (its κ-hop neighbours, or for safe-dec-pg's consensus its
    graph neighbours); the statistics per agent."""
    coroutines = {lrn.agent: lrn.exchange(progress) for lrn in learners}
    sent = {i: next(c) for i, c in coroutines.items()}
    stats: dict[int, dict] = {}
    while coroutines:
        inbox = {i: {j: sent[j][1] for j in learners[i].sources(sent[i][0])} for i in coroutines}
        for i, c in list(coroutines.items()):
            try:
                sent[i] = c.send(inbox[i])
            except StopIteration as done:
                stats[i] = done.value
                del coroutines[i]
    return stats
