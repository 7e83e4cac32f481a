"""The environment seam: what the trainer, the simulator process and eval need of a
multi-agent vectorised environment. ``simulator.env.MujocoVecEnv`` is one implementation;
a task family without MuJoCo (e.g. a wireless network with discrete actions) is another
module implementing the same protocol."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True, eq=False)
class Box:
    """Continuous actions in [low, high] per dimension (the env may clamp them itself)."""

    low: np.ndarray = field(repr=False)
    high: np.ndarray = field(repr=False)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Box)
            and np.array_equal(self.low, other.low)
            and np.array_equal(self.high, other.high)
        )

    def __hash__(self) -> int:
        return hash((self.low.tobytes(), self.high.tobytes()))

    @property
    def dim(self) -> int:
        return len(self.low)


@dataclass(frozen=True)
class Discrete:
    """One integer action in 0 .. n-1 (one column of the action array)."""

    n: int

    @property
    def dim(self) -> int:
        return 1


ActionSpace = Box | Discrete
# how an agent's cost is formed: "team", one cost for all (the benchmark's); "local", its own
COST_MODES = ("team", "local")


class ActionError(ValueError):
    """An action that the simulator refuses (wrong shape, not finite, out of range, unknown
    agent)."""


@dataclass
class StepResult:
    """One control step of B copies. Where ``done`` (terminated | truncated) is set, the copy
    was reset: ``states`` hold the new episode's first state, ``final_states`` the last state
    of the old one, and the ``episode_*`` arrays that episode's totals."""

    states: list[np.ndarray]  # n x [B, d_i] float32
    reward: np.ndarray  # [B]
    costs: np.ndarray  # [n, B]
    terminated: np.ndarray  # [B] bool
    truncated: np.ndarray  # [B] bool
    final_states: list[np.ndarray]  # n x [B, d_i]
    episode_return: np.ndarray  # [B]
    episode_costs: np.ndarray  # [n, B]
    episode_length: np.ndarray  # [B]

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated


class MultiAgentVecEnv(Protocol):
    """B copies of an n-agent task, stepped together; agent i sees its local state s_i."""

    num_envs: int
    episode_length: int

    @property
    def n_agents(self) -> int: ...

    @property
    def state_dims(self) -> list[int]: ...

    @property
    def action_spaces(self) -> list[ActionSpace]: ...

    def reset(self, seed: int) -> list[np.ndarray]:
        """Every copy afresh; copy b draws from a generator seeded by (seed, b)."""

    def step(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> StepResult:
        """One step of every copy; finished copies restart (see StepResult)."""

    def states(self) -> list[np.ndarray]:
        """The current s_i of every agent, [B, d_i] each."""

    def get_state(self) -> dict:
        """Everything needed to continue bit for bit."""

    def load_state(self, state: dict) -> None: ...
