"""A toy task family without MuJoCo, as a user would add one: a declared spec, its
environment on the seam, and one ``Family`` entry (tests/test_tasks.py registers it and
trains on both transports). ``walk_Nx1``: N agents on a chain, each a point on a line that
moves by its action; the team is rewarded −mean |x|, and an agent pays 1 per step outside
[−1, 1]."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from simulator.interface import ActionError, Box, DeclaredTaskEnv, StepResult


@dataclass(frozen=True)
class OutsideCost:
    def describe(self) -> str:
        return "1 per step outside [-1, 1]"


@dataclass(frozen=True)
class NeverEnds:
    body: None = None
    cost_on_termination: bool = False

    def describe(self) -> str:
        return "never (20-step episodes)"


@dataclass(frozen=True)
class WalkSpec:
    env_class: ClassVar[str] = "tests.toy_task:WalkVecEnv"

    name: str
    config: str
    n_agents: int
    family: str = "walk"
    episode_length: int = 20
    cost: OutsideCost = OutsideCost()
    termination: NeverEnds = NeverEnds()
    paper_cost_limit: float | None = None
    local_rewards: bool = False
    settings: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def state_dims(self) -> list[int]:
        return [1] * self.n_agents

    @property
    def action_dims(self) -> list[int]:
        return [1] * self.n_agents

    @property
    def action_spaces(self) -> list[Box]:
        return [Box(np.full(1, -1.0), np.full(1, 1.0)) for _ in range(self.n_agents)]

    def adjacency(self) -> np.ndarray:
        n = self.n_agents
        adj = np.zeros((n, n), dtype=bool)
        adj[np.arange(n - 1), np.arange(1, n)] = True
        return adj | adj.T


def walk_task(n: int, m: int) -> WalkSpec:
    return WalkSpec(f"walk_{n}x{m}", f"{n}x{m}", n)


class WalkVecEnv(DeclaredTaskEnv):
    dt = None

    def __init__(self, task: WalkSpec, num_envs=16, cost_mode="team", episode_length=None,
                 first_copy=0):  # fmt: skip
        super().__init__(task, num_envs, cost_mode, episode_length, first_copy)
        self.x = np.zeros((num_envs, task.n_agents))

    def step(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> StepResult:
        if isinstance(actions, Mapping):
            actions = [actions[i] for i in range(self.n_agents)]
        moves = np.stack([np.asarray(a, dtype=np.float64).reshape(-1) for a in actions], 1)
        if moves.shape != self.x.shape or not np.isfinite(moves).all():
            raise ActionError(
                f"expected {self.n_agents} finite actions of shape ({self.num_envs}, 1)"
            )
        self.x += 0.2 * np.clip(moves, -1, 1)
        reward = -np.abs(self.x).mean(axis=1)
        costs = (np.abs(self.x) > 1).astype(np.float64).T
        if self.cost_mode == "team":
            costs = np.broadcast_to(costs.mean(0), costs.shape).copy()
        never = np.zeros(self.num_envs, dtype=bool)
        result = self.episodes.step(self.states(), reward, costs, never, self.episode_length)
        for b in np.flatnonzero(result.truncated):
            self._reset_copy(b)
        result.states = self.states()
        return result

    def states(self) -> list[np.ndarray]:
        return [self.x[:, [i]].astype(np.float32) for i in range(self.n_agents)]

    def get_state(self) -> dict:
        return {"x": self.x.copy(), **self.episodes.state_dict()}

    def load_state(self, state: dict) -> None:
        self.x = state["x"].copy()
        self.episodes.load_state_dict(state)

    def _reset_copy(self, b: int) -> None:
        self.x[b] = self.episodes.rng[b].uniform(-1.5, 1.5, self.n_agents)
        self.episodes.restart(b)


REGISTER = """
from simulator.tasks import FAMILIES, Family
from tests.toy_task import walk_task

FAMILIES["walk"] = Family("walk", ("3x1",), walk_task, summary="a toy walk on a line")
"""
