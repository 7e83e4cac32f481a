"""B copies of a user's PettingZoo ``ParallelEnv`` behind the environment seam
(simulator.interface), for a task that simulator/pettingzoo_task.py has read: each copy
seeded from its own generator, checkpointed as its episode's seed and the actions since,
and replayed from them (docs/tasks.md, "Your own environment")."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np

from simulator.interface import ActionError, DeclaredTaskEnv, Discrete, StepResult
from simulator.pettingzoo_task import PettingZooSpec, read_cost


class PettingZooVecEnv(DeclaredTaskEnv):
    """B copies of a user's ParallelEnv: the environment seam (simulator.interface)."""

    dt = None  # the env's own step, not one safehop knows

    def __init__(
        self,
        task: PettingZooSpec,
        num_envs: int = 16,
        cost_mode: str = "team",
        episode_length: int | None = None,
        first_copy: int = 0,
    ):
        super().__init__(task, num_envs, cost_mode, episode_length, first_copy)
        self.envs = [task.build() for _ in range(num_envs)]
        self._obs = [np.zeros((num_envs, d), dtype=np.float32) for d in task.state_dims]
        self.episode_seed = np.zeros(num_envs, dtype=np.int64)
        self.episode_actions: list[list[dict]] = [[] for _ in range(num_envs)]

    def step(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> StepResult:
        if not self.episodes.rng:
            raise RuntimeError("call reset(seed) before step()")
        start = time.perf_counter()
        per_copy = self._validate(actions)
        n, size = self.n_agents, self.num_envs
        own = np.zeros((n, size))
        costs = np.zeros((n, size))
        terminated = np.zeros(size, dtype=bool)
        env_truncated = np.zeros(size, dtype=bool)
        for b, act in enumerate(per_copy):
            self.episode_actions[b].append(act)
            own[:, b], costs[:, b], terminated[b], env_truncated[b] = self._step_copy(b, act)
        if self.cost_mode == "team":
            costs = np.broadcast_to(costs.mean(0), costs.shape).copy()
        result = self.episodes.step(
            self.states(), own.mean(axis=0), costs, terminated, self.episode_length, own
        )
        result.truncated = result.truncated | (env_truncated & ~terminated)
        if result.done.any():
            for b in np.flatnonzero(result.done):
                self._reset_copy(b)
            result.states = self.states()
        self.physics_s += time.perf_counter() - start
        return result

    def states(self) -> list[np.ndarray]:
        return [o.copy() for o in self._obs]

    def get_state(self) -> dict:
        return {
            "episode_seed": self.episode_seed.copy(),
            "episode_actions": [list(a) for a in self.episode_actions],
            "obs": [o.copy() for o in self._obs],
            **self.episodes.state_dict(),
        }

    def load_state(self, state: dict) -> None:
        """Re-create each copy's episode by replaying its actions from its seed."""
        if len(state["episode_seed"]) != self.num_envs:
            raise ValueError("saved env state does not match this task and num_envs")
        self.episodes.load_state_dict(state)
        for b in range(self.num_envs):
            self.episode_seed[b] = state["episode_seed"][b]
            self._restart_copy(b)
            for act in state["episode_actions"][b]:
                self.episode_actions[b].append(act)
                self._step_copy(b, act)
            for i, saved in enumerate(state["obs"]):
                if not np.array_equal(self._obs[i][b], saved[b]):
                    raise RuntimeError(
                        f"{self.task.name}: copy {self.first_copy + b} replayed from its "
                        "episode's seed does not come back to the saved state (agent "
                        f"{self.task.agent_names[i]}'s observation differs): the env is not "
                        "deterministic under reset(seed=...) and the same actions, so this "
                        "run cannot rewind or resume; make the env deterministic, or start "
                        "the run again"
                    )

    def _reset_copy(self, b: int) -> None:
        self.episode_seed[b] = self.episodes.rng[b].integers(2**31)
        self.episodes.restart(b)
        self._restart_copy(b)

    def _restart_copy(self, b: int) -> None:
        obs, _ = self.envs[b].reset(seed=int(self.episode_seed[b]))
        self.episode_actions[b] = []
        self._check_agents(b, obs, "reset")
        self._store(b, obs)

    def _step_copy(self, b: int, act: dict) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        names = self.task.agent_names
        obs, rewards, terms, truncs, infos = self.envs[b].step(act)
        term = [bool(terms.get(a, False)) for a in names]
        trunc = [bool(truncs.get(a, False)) for a in names]
        ended = [t or u for t, u in zip(term, trunc)]
        if any(ended) and not all(ended):
            raise RuntimeError(
                f"{self.task.name}: agents {[a for a, e in zip(names, ended) if e]} ended their "
                "episode while others go on; safehop needs every agent to the end of every "
                "episode (make the env end all agents together)"
            )
        if not all(ended):
            self._check_agents(b, obs, "step")
        self._store(b, obs)
        key = self.task.cost.key
        own = np.array([float(rewards.get(a, 0.0)) for a in names])
        cost = np.array(
            [read_cost(self.task.name, a, key, infos.get(a, {}).get(key, 0.0)) for a in names]
        )
        return own, cost, any(term), all(ended) and not any(term)

    def _check_agents(self, b: int, obs: Mapping, where: str) -> None:
        missing = [a for a in self.task.agent_names if a not in obs]
        if missing:
            raise RuntimeError(
                f"{self.task.name}: after {where}, agents {missing} are gone from the env's "
                "observations; safehop needs every agent of possible_agents in every step "
                "(make the env keep all agents to the end of an episode)"
            )

    def _store(self, b: int, obs: Mapping) -> None:
        for i, agent in enumerate(self.task.agent_names):
            if agent in obs:
                self._obs[i][b] = np.asarray(obs[agent], dtype=np.float32).reshape(-1)

    def _validate(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> list[dict]:
        if isinstance(actions, Mapping):
            missing = [i for i in range(self.n_agents) if i not in actions]
            if missing or len(actions) != self.n_agents:
                raise ActionError(
                    f"expected actions for agents 0..{self.n_agents - 1}; missing {missing}"
                )
            actions = [actions[i] for i in range(self.n_agents)]
        if len(actions) != self.n_agents:
            raise ActionError(f"expected actions of {self.n_agents} agents, got {len(actions)}")
        columns = [self._column(i, np.asarray(a)) for i, a in enumerate(actions)]
        names = self.task.agent_names
        return [{names[i]: col[b] for i, col in enumerate(columns)} for b in range(self.num_envs)]

    def _column(self, i: int, a: np.ndarray) -> np.ndarray:
        """Agent i's actions of every copy in its env's own form."""
        space = self.action_spaces[i]
        native = self.envs[0].action_space(self.task.agent_names[i])
        if a.shape not in ((self.num_envs, space.dim),) + (
            ((self.num_envs,),) if space.dim == 1 else ()
        ):
            raise ActionError(
                f"agent {i}: action shape {a.shape}, expected ({self.num_envs}, {space.dim})"
            )
        if isinstance(space, Discrete):
            flat = a.reshape(-1)
            whole = np.isfinite(flat) & (flat == np.round(flat)) if flat.dtype.kind == "f" else True
            if not np.all(whole) or flat.min() < 0 or flat.max() >= space.n:
                raise ActionError(
                    f"agent {i}: actions must be integers in 0..{space.n - 1}, got {flat.tolist()}"
                )
            return flat.astype(np.int64)
        if not np.all(np.isfinite(a)):
            raise ActionError(f"agent {i}: actions must be finite")
        clipped = np.clip(a.reshape(self.num_envs, -1), space.low, space.high)
        return clipped.astype(native.dtype).reshape((self.num_envs, *native.shape))
