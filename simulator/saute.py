"""Saute RL (Sootla et al., ICML 2022) as an environment wrapper: every copy carries what is
left of its episode's cost budget, every agent sees it as one more state column, and once
it is spent the reward the learners get is replaced by a fixed unsafe reward.

Per copy, z₀ = 1 and after each step z ← (z − c / b) / γ_s, where c is the copy's cost
(the mean over agents: the team cost where every agent shares it) and b is the per-episode
limit d spread over the episode's discounted steps, b = d·(1 − γ_s^L) / ((1 − γ_s)·L), as
OmniSafe's SauteAdapter computes it. The reward is r where z > 0, else ``unsafe_reward``; z restarts
at 1 with the copy's next episode. The episode's return, its costs, J_c and every metric
stay the task's own: only the reward the learners train on and their input change.

Simmer (Sootla et al., NeurIPS 2022, as OmniSafe's SimmerPIDAgent steps it) schedules the
episode budget d_k ≤ d by a PID controller on the observed episode cost, once per rollout:
z then starts each episode at d_k / d, so the budget is spent when the episode's cost
reaches d_k (docs/algorithm.md says where this differs from OmniSafe)."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from simulator.interface import ActionSpace, MultiAgentVecEnv, StepResult


@dataclass(frozen=True)
class SimmerSpec:
    """The budget's schedule: where it starts (an episode cost ≤ the limit), the PID gains on
    the error d_k − J_c, the error's smoothing and the episodes J_c is the mean of (OmniSafe's
    PPOSimmerPID: start = the limit, kp 5e-4, ki 1e-5, kd 0, polyak 0.995, 100 episodes)."""

    start: float
    kp: float = 5e-4
    ki: float = 1e-5
    kd: float = 0.0
    polyak: float = 0.995
    window: int = 100


@dataclass(frozen=True)
class SauteSpec:
    """The budget's settings: the episode cost limit d, the episode length L, the budget's
    discount γ_s and the reward once it is spent (OmniSafe's PPOSaute: 0.999 and −1 on
    its MuJoCo tasks)."""

    cost_limit: float
    episode_length: int
    gamma: float = 0.999
    unsafe_reward: float = -1.0
    simmer: SimmerSpec | None = None

    @property
    def discounted_steps(self) -> float:
        g, length = self.gamma, self.episode_length
        return length if g == 1 else (1 - g**length) / (1 - g)

    @property
    def discount(self) -> float:
        """An episode's discounted steps over its steps: the factor that takes an episode
        cost to the units z is spent in."""
        return self.discounted_steps / self.episode_length

    @property
    def budget(self) -> float:
        """b: the per-step cost that spends the budget in an episode, discounted as z is."""
        return self.cost_limit * self.discounted_steps / self.episode_length


class BudgetController:
    """Simmer's PID on the episode budget, in z's discounted units: the error d_k − J_c is
    smoothed by polyak averaging, its integral is the sum of the last 10 smoothed errors,
    the derivative term is the last step's clipping, and the step is clipped to ±1 and the
    budget to (0, d]. Deterministic; its state is checkpointed with the env's."""

    INTEGRAL_WINDOW = 10

    def __init__(self, saute: SauteSpec):
        spec = saute.simmer
        assert spec is not None
        self.spec, self.scale, self.upper = spec, saute.discount, saute.budget
        self.budget = min(spec.start, saute.cost_limit) * saute.discount
        self.costs: deque[float] = deque(maxlen=spec.window)
        self.errors: deque[float] = deque(maxlen=self.INTEGRAL_WINDOW)
        self.prev_error = self.prev_step = self.prev_raw = 0.0

    @property
    def fraction(self) -> float:
        """d_k / d: where z starts each episode."""
        return self.budget / self.upper

    def step(self, episode_costs: Sequence[float]) -> None:
        """One rollout's ended episodes (their cost, the mean over agents) into J_c, then one
        step of the budget; a rollout that ended no episode and found none before leaves it."""
        self.costs.extend(episode_costs)
        if not self.costs:
            return
        spec = self.spec
        observed = float(np.mean(self.costs)) * self.scale
        error = spec.polyak * self.prev_error + (1 - spec.polyak) * (self.budget - observed)
        self.errors.append(error)
        raw = (
            spec.kp * error
            + spec.ki * sum(self.errors)
            + spec.kd * (self.prev_step - self.prev_raw)
        )
        budget = float(np.clip(self.budget + np.clip(raw, -1.0, 1.0), 1e-6, self.upper))
        self.prev_step, self.prev_raw, self.prev_error = budget - self.budget, raw, error
        self.budget = budget

    def get_state(self) -> dict:
        return {
            "budget": self.budget,
            "costs": list(self.costs),
            "errors": list(self.errors),
            "prev": (self.prev_error, self.prev_step, self.prev_raw),
        }

    def load_state(self, state: dict) -> None:
        self.budget = state["budget"]
        self.costs = deque(state["costs"], maxlen=self.spec.window)
        self.errors = deque(state["errors"], maxlen=self.INTEGRAL_WINDOW)
        self.prev_error, self.prev_step, self.prev_raw = state["prev"]


class SauteEnv:
    """``env`` with the Saute budget: each state s_i is [s_i, z], each reward the budgeted
    one. Deterministic and checkpointed with the env's own state."""

    def __init__(self, env: MultiAgentVecEnv, spec: SauteSpec):
        if spec.cost_limit <= 0:
            raise ValueError(f"saute needs a cost limit > 0, got {spec.cost_limit}")
        self.env, self.spec = env, spec
        self.num_envs, self.episode_length = env.num_envs, env.episode_length
        self.controller = BudgetController(spec) if spec.simmer is not None else None
        self.z = np.full(env.num_envs, self.start)

    @property
    def start(self) -> float:
        """z at an episode's start: 1, or with Simmer the scheduled budget over the limit."""
        return 1.0 if self.controller is None else self.controller.fraction

    def __getattr__(self, name: str):  # the task, the model and the rest: the env's own
        return getattr(self.env, name)

    @property
    def n_agents(self) -> int:
        return self.env.n_agents

    @property
    def state_dims(self) -> list[int]:
        return [d + 1 for d in self.env.state_dims]

    @property
    def action_spaces(self) -> list[ActionSpace]:
        return self.env.action_spaces

    def _augment(self, states: Sequence[np.ndarray], z: np.ndarray) -> list[np.ndarray]:
        column = z.astype(np.float32)[:, None]
        return [np.concatenate([s, column], axis=1) for s in states]

    def reset(self, seed: int) -> list[np.ndarray]:
        self.z = np.full(self.num_envs, self.start)
        return self._augment(self.env.reset(seed), self.z)

    def states(self) -> list[np.ndarray]:
        return self._augment(self.env.states(), self.z)

    def step(self, actions) -> StepResult:
        result = self.env.step(actions)
        spec = self.spec
        z = (self.z - result.costs.mean(axis=0) / spec.budget) / spec.gamma
        safe = z > 0
        reward = np.where(safe, result.reward, spec.unsafe_reward)
        rewards = None
        if result.rewards is not None:
            rewards = np.where(safe[None], result.rewards, spec.unsafe_reward)
        done = result.done
        final = self._augment(result.final_states, z)
        self.z = np.where(done, self.start, z)
        return replace(
            result,
            states=self._augment(result.states, self.z),
            final_states=final,
            reward=reward,
            rewards=rewards,
        )

    def get_state(self) -> dict:
        state = {"env": self.env.get_state(), "saute_z": self.z.copy()}
        if self.controller is not None:
            state["simmer"] = self.controller.get_state()
        return state

    def load_state(self, state: dict) -> None:
        if "saute_z" not in state:
            raise ValueError("the checkpoint's env state has no Saute budget: it ran without it")
        if (self.controller is None) != ("simmer" not in state):
            raise ValueError(
                "the checkpoint's env state and this run differ in Simmer's budget schedule; "
                "resume with the run's own config"
            )
        self.env.load_state(state["env"])
        self.z = state["saute_z"].copy()
        if self.controller is not None:
            self.controller.load_state(state["simmer"])


def control_budgets(groups: Sequence, costs: Sequence[Sequence[float]]) -> dict:
    """At a rollout's end, on both transports: every env group's Simmer controller takes the
    rollout's ended episodes (``costs[agent][episode]``, every group's) and steps its budget,
    so all groups keep one schedule. The metrics columns of the new budget; {} without one."""
    controllers = [g.controller for g in groups if getattr(g, "controller", None) is not None]
    if not controllers:
        return {}
    per_episode = np.mean(np.asarray(costs, dtype=float), axis=0) if costs and costs[0] else []
    for controller in controllers:
        controller.step(list(per_episode))
    first = controllers[0]
    return {"simmer_budget": round(first.budget / first.scale, 6)}
