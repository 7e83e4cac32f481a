"""The environment seam: what the trainer, the simulator process and eval need of a
multi-agent vectorised environment. ``simulator.env.MujocoVecEnv`` is one implementation;
a task family without MuJoCo (e.g. a wireless network with discrete actions) is another
module implementing the same protocol."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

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
# what an agent learns from: "team", the team reward; "neighbourhood", the mean of the own
# rewards r_j of the agents j within its κ hops (Qu et al.'s truncated objective); "own",
# its own reward r_i
REWARD_MODES = ("team", "neighbourhood", "own")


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
    # each agent's own reward r_i [n, B], where the task has them (the wireless tasks); the
    # team reward above is their mean. None: the team reward is all there is
    rewards: np.ndarray | None = None

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated


class CopyEpisodes:
    """What every environment keeps per copy besides its own state: the copy's generator
    (copy b seeded by (seed, b), whatever the grouping), and the step count, return and
    costs of the episode it is in; with their checkpoint."""

    def __init__(self, n_agents: int, num_envs: int):
        self.rng: list[np.random.Generator] = []
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.ret = np.zeros(num_envs)
        self.costs = np.zeros((n_agents, num_envs))

    def seed(self, seed: int, first_copy: int) -> None:
        copies = range(first_copy, first_copy + len(self.t))
        # the same generators as SeedSequence(seed).spawn(...)[b]
        self.rng = [
            np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(b,))) for b in copies
        ]

    def restart(self, b: int) -> None:
        self.t[b], self.ret[b], self.costs[:, b] = 0, 0.0, 0.0

    def step(
        self,
        states: list[np.ndarray],
        reward: np.ndarray,
        costs: np.ndarray,
        terminated: np.ndarray,
        episode_length: int,
        rewards: np.ndarray | None = None,
    ) -> StepResult:
        """Count one step of every copy; an episode that reaches ``episode_length`` without
        terminating is truncated. ``rewards``: the agents' own rewards, if any."""
        self.t += 1
        self.ret += reward
        self.costs += costs
        truncated = (self.t >= episode_length) & ~terminated
        totals = self.ret.copy(), self.costs.copy(), self.t.copy()
        return StepResult(states, reward, costs, terminated, truncated, states, *totals, rewards)

    def state_dict(self) -> dict:
        return {
            "rng": [r.bit_generator.state for r in self.rng],
            "t": self.t.copy(),
            "ep_return": self.ret.copy(),
            "ep_costs": self.costs.copy(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.rng = [np.random.default_rng() for _ in state["rng"]]
        for r, s in zip(self.rng, state["rng"], strict=True):
            r.bit_generator.state = s
        self.t, self.ret = state["t"].copy(), state["ep_return"].copy()
        self.costs = state["ep_costs"].copy()


class DeclaredTaskEnv:
    """What an environment without MuJoCo reads off its declared task (the wireless and
    PettingZoo families): the agents and their spaces, and ``reset``, which seeds every
    copy and restarts it with the subclass's ``_reset_copy``."""

    def __init__(
        self,
        task: Any,
        num_envs: int,
        cost_mode: str,
        episode_length: int | None,
        first_copy: int,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if cost_mode not in COST_MODES:
            raise ValueError(f"unknown cost mode {cost_mode!r}; choose one of {COST_MODES}")
        self.task, self.num_envs, self.cost_mode = task, num_envs, cost_mode
        self.first_copy = first_copy
        self.episode_length = episode_length or task.episode_length
        self.episodes = CopyEpisodes(task.n_agents, num_envs)
        self.physics_s = 0.0  # time in step(): the simulation's share

    @property
    def n_agents(self) -> int:
        return self.task.n_agents

    @property
    def state_dims(self) -> list[int]:
        return self.task.state_dims

    @property
    def action_dims(self) -> list[int]:
        return self.task.action_dims

    @property
    def action_spaces(self) -> list[ActionSpace]:
        return self.task.action_spaces

    def reset(self, seed: int) -> list[np.ndarray]:
        """Every copy afresh; copy b draws from a generator seeded by (seed, b)."""
        self.episodes.seed(seed, self.first_copy)
        for b in range(self.num_envs):
            self._reset_copy(b)
        return self.states()

    def global_state(self, states: list[np.ndarray] | None = None) -> np.ndarray:
        return np.concatenate(states or self.states(), axis=1)

    def take_diagnostics(self) -> None:
        """No positions: nothing to say where a cost came from."""
        return None

    def _reset_copy(self, b: int) -> None:
        raise NotImplementedError

    def states(self) -> list[np.ndarray]:
        raise NotImplementedError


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

    def take_diagnostics(self):
        """Where the cost came from since the last call (a ``CostAlongX``, or None for a task
        without positions); both transports call it once per rollout."""

    def get_state(self) -> dict:
        """Everything needed to continue bit for bit."""

    def load_state(self, state: dict) -> None: ...


def group_slices(num_envs: int, groups: int) -> list[slice]:
    """Split B copies into ``groups`` contiguous groups (sizes differ by at most one)."""
    if not 1 <= groups <= num_envs:
        raise ValueError(
            f"env groups must lie in 1..{num_envs} (the number of copies), got {groups}"
        )
    bounds = np.cumsum([0] + [len(a) for a in np.array_split(np.arange(num_envs), groups)])
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
