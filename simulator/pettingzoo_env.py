"""A PettingZoo ParallelEnv view of one copy of a safehop task, for other libraries.

Rewards are the team reward for every agent; each agent's cost is in ``infos[agent]["cost"]``
(Safety-Gymnasium style). After an episode ends every agent is removed; call ``reset``.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from simulator.env import make_env
from simulator.interface import Box, Discrete
from simulator.tasks import AnyTask


class SafeParallelEnv(ParallelEnv):
    metadata = {"name": "safehop", "render_modes": []}

    def __init__(self, task: AnyTask | str, cost_mode: str = "team"):
        self.vec = make_env(task, num_envs=1, cost_mode=cost_mode)
        self.possible_agents = [f"agent_{i}" for i in range(self.vec.n_agents)]
        self.agents: list[str] = []
        self.observation_spaces = {
            a: spaces.Box(-np.inf, np.inf, (d,), np.float32)
            for a, d in zip(self.possible_agents, self.vec.state_dims)
        }
        self.action_spaces = {
            a: _gym_space(s) for a, s in zip(self.possible_agents, self.vec.action_spaces)
        }
        self._seed_rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed = int(self._seed_rng.integers(2**31))
        states = self.vec.reset(seed)
        self.agents = list(self.possible_agents)
        return self._obs(states), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {missing}")
        result = self.vec.step([np.asarray(actions[a])[None] for a in self.possible_agents])
        obs = self._obs(result.final_states)
        reward = float(result.reward[0])
        term, trunc = bool(result.terminated[0]), bool(result.truncated[0])
        rewards = {a: reward for a in self.agents}
        terms = {a: term for a in self.agents}
        truncs = {a: trunc for a in self.agents}
        infos = {a: {"cost": float(result.costs[i, 0])} for i, a in enumerate(self.agents)}
        if term or trunc:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        return self.vec.global_state()[0]

    def _obs(self, states: list[np.ndarray]) -> dict[str, np.ndarray]:
        return {a: s[0] for a, s in zip(self.possible_agents, states)}


def _gym_space(space: Box | Discrete) -> spaces.Space:
    if isinstance(space, Discrete):
        return spaces.Discrete(space.n)
    return spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
