"""The wireless access-control tasks (Ying et al., NeurIPS 2023, after Qu et al.): users on a
grid of cells send packets to access points, with no MuJoCo. numpy, vectorised over B copies
and every user; docs/tasks.md "Wireless access control" has the rules point by point.

- A grid of R x C cells, one user (agent) per cell, agent id = row·C + col. An access point
  sits on every interior corner: (R-1)(C-1) of them, AP (x, y) serving the users of cells
  (x, y), (x, y+1), (x+1, y), (x+1, y+1).
- A user's state is its deadline queue e ∈ {0, 1}^d: e[ℓ] = 1 holds a packet with ℓ + 1
  steps left (slot 0 the most urgent).
- Actions, Discrete(5): 0 sends nothing; 1..4 send the most urgent packet to the AP up-left,
  down-left, up-right or down-right of the cell. An action naming an AP off the grid fails.
- Every user that names an AP occupies it, even with an empty queue. A lone user on an AP
  with a packet delivers it with probability q (the AP's own q in the ``_randq`` family):
  reward 1 to that user.
- Then the queues age (slot 0 is dropped if unsent, the rest shift down) and a packet
  arrives in the last slot with probability p. An episode starts with every slot a fair
  coin and lasts 12 steps; nothing terminates.
- The team reward is the mean of the users' rewards. A user's cost is 1 per transmission
  attempt (action ≠ 0): "transmit only when necessary", with a per-episode limit.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from simulator.interface import (
    ActionError,
    DeclaredTaskEnv,
    Discrete,
    StepResult,
)

ACTIONS = 5  # don't send, or one of the four corner APs
# the cell offset from (row, col) to the AP an action names: 1 up-left, 2 down-left, 3 up-right,
# 4 down-right, with x the row and y the column (the reference's access_point_mapping)
AP_OFFSET = {1: (-1, -1), 2: (0, -1), 3: (-1, 0), 4: (0, 0)}
EPISODE_LENGTH = 12


@dataclass(frozen=True)
class AttemptCost:
    """Cost 1 per transmission attempt of a user, per step."""

    def describe(self) -> str:
        return "1 per transmission attempt"


@dataclass(frozen=True)
class NoTermination:
    body: None = None  # no body whose pose could end an episode
    cost_on_termination: bool = False

    def describe(self) -> str:
        return f"never ({EPISODE_LENGTH}-step episodes)"


@dataclass(frozen=True)
class WirelessSpec:
    """A wireless task, declared without building anything: its dims, graph and rules."""

    env_class: ClassVar[str] = "simulator.wireless:WirelessVecEnv"

    name: str
    family: str
    config: str
    rows: int
    cols: int
    success: tuple[float, ...] = field(repr=False)  # q per AP, row-major over the AP grid
    deadline: int = 2
    arrival: float = 0.5
    episode_length: int = EPISODE_LENGTH
    cost: AttemptCost = AttemptCost()
    termination: NoTermination = NoTermination()
    paper_cost_limit: float | None = None  # the reference publishes no cumulative limit
    local_rewards: bool = True  # StepResult.rewards: each user's deliveries
    # what the task asks of a run, beneath the config file and --set (coordinator/config.py)
    settings: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_agents(self) -> int:
        return self.rows * self.cols

    @property
    def n_aps(self) -> int:
        return (self.rows - 1) * (self.cols - 1)

    @property
    def state_dims(self) -> list[int]:
        return [self.deadline] * self.n_agents

    @property
    def action_dims(self) -> list[int]:
        return [1] * self.n_agents

    @property
    def action_spaces(self) -> list[Discrete]:
        return [Discrete(ACTIONS)] * self.n_agents

    def access_points(self) -> np.ndarray:
        """[n, 5]: the AP each user's action names, -1 for none (action 0, or off the grid)."""
        table = np.full((self.n_agents, ACTIONS), -1, dtype=np.int64)
        for agent in range(self.n_agents):
            row, col = divmod(agent, self.cols)
            for action, (dx, dy) in AP_OFFSET.items():
                x, y = row + dx, col + dy
                if 0 <= x < self.rows - 1 and 0 <= y < self.cols - 1:
                    table[agent, action] = x * (self.cols - 1) + y
        return table

    def adjacency(self) -> np.ndarray:
        """[n, n] bool: users that share an AP (on this grid, the 8 surrounding cells)."""
        served = np.zeros((self.n_agents, max(self.n_aps, 1)), dtype=bool)
        table = self.access_points()
        for agent, aps in enumerate(table):
            served[agent, aps[aps >= 0]] = True
        adj = (served.astype(np.int64) @ served.T.astype(np.int64)) > 0
        np.fill_diagonal(adj, False)
        return adj


def wireless_task(family: str, rows: int, cols: int) -> WirelessSpec:
    """``wireless`` (Ying et al.: q = 0.8 on every AP) or ``wireless_randq`` (Qu and Lin: q
    per AP drawn once from U(0, 1) with seed 0)."""
    if rows < 2 or cols < 2:
        raise ValueError(f"{family}_{rows}x{cols}: access points need a grid of at least 2x2")
    n_aps = (rows - 1) * (cols - 1)
    if family == "wireless_randq":
        # the Qu/Lin code's np.random.seed(0); np.random.rand(n_aps)
        success = tuple(float(q) for q in np.random.RandomState(0).rand(n_aps))
    else:
        success = (0.8,) * n_aps
    return WirelessSpec(
        name=f"{family}_{rows}x{cols}",
        family=family,
        config=f"{rows}x{cols}",
        rows=rows,
        cols=cols,
        success=success,
        settings={
            # each user learns from its own deliveries (it sees its neighbours' queues): the
            # team mean, or even the mean over its κ hops, buries its effect under the other
            # users' luck, while its cost is all its own (docs/tasks.md)
            "reward_mode": "own",
            "cost_mode": "local",  # each user's own attempts against its own limit
            "gamma": 0.7,  # the reference's discount
            # half the steps: about the packets that arrive (p = 0.5), so sending on an empty
            # queue has to go; ours, the reference publishes none
            "cost_limit": 6.0,
            # a delivery is worth far less per step than an attempt costs: MuJoCo's λ₀ of
            # 0.78 silences every user before the reward is learnt; λ rises from 0 instead
            "lagrange": {"init": 0.0},
        },
    )


class WirelessVecEnv(DeclaredTaskEnv):
    """B copies of a wireless task: the environment seam (simulator.interface) in numpy."""

    dt = None  # a time slot, not a physical step

    def __init__(
        self,
        task: WirelessSpec,
        num_envs: int = 16,
        cost_mode: str = "team",
        episode_length: int | None = None,
        first_copy: int = 0,
    ):
        super().__init__(task, num_envs, cost_mode, episode_length, first_copy)
        self.ap_table = task.access_points()
        self.q = np.asarray(task.success + (0.0,))  # index -1: no AP
        self.queues = np.zeros((num_envs, task.n_agents, task.deadline), dtype=np.int8)

    def step(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> StepResult:
        if not self.episodes.rng:
            raise RuntimeError("call reset(seed) before step()")
        start = time.perf_counter()
        acts = self._validate(actions)  # [B, n]
        users = np.arange(self.n_agents)
        aps = self.ap_table[users, acts]  # [B, n], -1 where none
        n_aps = max(self.task.n_aps, 1)
        on_ap = np.zeros((self.num_envs, n_aps + 1), dtype=np.int64)  # column -1: no AP
        np.add.at(on_ap, (np.arange(self.num_envs)[:, None], aps), 1)
        alone = (aps >= 0) & (np.take_along_axis(on_ap, aps, axis=1) == 1)
        has_packet = self.queues.any(axis=2)
        draws = np.stack([r.random((2, self.n_agents)) for r in self.episodes.rng])  # [B, 2, n]
        delivered = alone & has_packet & (draws[:, 0] <= self.q[aps])
        urgent = self.queues.argmax(axis=2)  # the first 1 (where any)
        b, i = np.nonzero(delivered)
        self.queues[b, i, urgent[b, i]] = 0
        self.queues[:, :, :-1] = self.queues[:, :, 1:]
        self.queues[:, :, -1] = draws[:, 1] <= self.task.arrival
        local_reward = delivered.astype(np.float64)  # [B, n]
        reward = local_reward.mean(axis=1)
        attempts = (acts != 0).astype(np.float64).T  # [n, B]
        if self.cost_mode == "team":  # the users' mean, the same for everyone
            attempts = np.broadcast_to(attempts.mean(0), attempts.shape).copy()
        costs = attempts
        never = np.zeros(self.num_envs, dtype=bool)
        result = self.episodes.step(
            self.states(), reward, costs, never, self.episode_length, local_reward.T.copy()
        )
        if result.truncated.any():
            for b in np.flatnonzero(result.truncated):
                self._reset_copy(b)
            result.states = self.states()
        self.physics_s += time.perf_counter() - start
        return result

    def states(self) -> list[np.ndarray]:
        """Each user's queue, [B, d] float32."""
        q = self.queues.astype(np.float32)
        return [q[:, i] for i in range(self.n_agents)]

    def get_state(self) -> dict:
        return {
            "queues": self.queues.copy(),
            **self.episodes.state_dict(),
        }

    def load_state(self, state: dict) -> None:
        if state["queues"].shape != self.queues.shape:
            raise ValueError("saved env state does not match this task and num_envs")
        self.queues = state["queues"].copy()
        self.episodes.load_state_dict(state)

    def _reset_copy(self, b: int) -> None:
        self.queues[b] = self.episodes.rng[b].integers(0, 2, self.queues.shape[1:])
        self.episodes.restart(b)

    def _validate(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> np.ndarray:
        if isinstance(actions, Mapping):
            missing = [i for i in range(self.n_agents) if i not in actions]
            if missing or len(actions) != self.n_agents:
                raise ActionError(
                    f"expected actions for agents 0..{self.n_agents - 1}; missing {missing}"
                )
            actions = [actions[i] for i in range(self.n_agents)]
        if len(actions) != self.n_agents:
            raise ActionError(f"expected actions of {self.n_agents} agents, got {len(actions)}")
        out = np.empty((self.num_envs, self.n_agents), dtype=np.int64)
        for i, a in enumerate(actions):
            a = np.asarray(a)
            if a.shape not in ((self.num_envs, 1), (self.num_envs,)):
                raise ActionError(
                    f"agent {i}: action shape {a.shape}, expected ({self.num_envs}, 1) "
                    "(copies, one integer)"
                )
            flat = a.reshape(-1)
            whole = np.isfinite(flat) & (flat == np.round(flat)) if flat.dtype.kind == "f" else True
            if not np.all(whole) or flat.min() < 0 or flat.max() >= ACTIONS:
                raise ActionError(
                    f"agent {i}: actions must be integers in 0..{ACTIONS - 1} "
                    f"(0 = don't send, 1-4 = an access point), got {flat.tolist()}"
                )
            out[:, i] = flat.astype(np.int64)
        return out
