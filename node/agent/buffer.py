"""One agent's rollout storage: [T, B] arrays filled one env group of copies at a time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Rollout:
    """One agent's rollout, [T, B, ...] arrays."""

    obs: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    terminated: np.ndarray
    done: np.ndarray
    final_obs: np.ndarray  # obs of the last state of an episode that ended at t (else zeros)


class RolloutBuffer:
    """[T, B] storage filled one group of copies at a time (each copy has its own row)."""

    def __init__(self, steps: int, envs: int, obs_dim: int, act_dim: int):
        self.steps, self.envs = steps, envs
        self.rows = np.zeros(envs, dtype=np.int64)
        z = lambda *s: np.zeros((steps, envs, *s), dtype=np.float32)  # noqa: E731
        self.data = Rollout(z(obs_dim), z(act_dim), z(), z(), z(), z(), z(), z(obs_dim))

    def add(self, copies: slice, obs, actions, logp, reward, cost, terminated, done, final_obs):
        t = int(self.rows[copies][0])
        if t >= self.steps:
            raise RuntimeError(f"rollout buffer full ({self.steps} steps)")
        d, c = self.data, copies
        d.obs[t, c], d.actions[t, c], d.logp[t, c] = obs, actions, logp
        d.rewards[t, c], d.costs[t, c], d.terminated[t, c], d.done[t, c] = (
            reward,
            cost,
            terminated,
            done,
        )
        d.final_obs[t, c] = np.where(np.asarray(done)[:, None] > 0, final_obs, 0.0)
        self.rows[c] += 1

    @property
    def t(self) -> int:
        return int(self.rows.min())

    @property
    def full(self) -> bool:
        return bool((self.rows == self.steps).all())

    def clear(self) -> None:
        self.rows[:] = 0
