"""Human- and machine-readable descriptions of the registered tasks."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np

from simulator.env import make_env
from simulator.graph import AgentGraph, make_graph
from simulator.interface import ActionSpace, Discrete, MultiAgentVecEnv, StepResult
from simulator.tasks import TaskSpec, make_task, task_names


@cache
def _probe(name: str) -> MultiAgentVecEnv:
    """One copy of a task, for its dims and spaces (never stepped)."""
    return make_env(make_task(name), num_envs=1)


@cache
def task_info(name: str) -> dict:
    """Agents, per-agent state and action dims, dt, cost and termination of one task."""
    task = make_task(name)
    env = _probe(name)
    return {
        "name": task.name,
        "family": task.family,
        "agents": task.n_agents,
        "state_dims": env.state_dims,
        "action_dims": env.action_dims,
        "actions": [_describe(space) for space in env.action_spaces],
        "global_state_dim": sum(env.state_dims),
        "dt": None if env.dt is None else round(env.dt, 6),  # None: not a physical step
        "episode_length": task.episode_length,
        "cost": task.cost.describe()
        + (" or episode terminates" if task.termination.cost_on_termination else ""),
        "termination": task.termination.describe(),
        "diameter": make_graph(task).diameter,
        "paper_cost_limit": task.paper_cost_limit,
    }


@dataclass(frozen=True)
class Topology:
    """Who sees whom in a run: the task, its agent graph, κ, every N_i^κ, and the dims of
    the states, actions and κ-hop inputs. The trainer, the node and simulator processes,
    eval, traffic and plots all take it from here."""

    task: TaskSpec
    graph: AgentGraph
    kappa: int
    neighbourhoods: tuple[tuple[int, ...], ...]
    state_dims: tuple[int, ...]
    action_spaces: tuple[ActionSpace, ...]

    @property
    def action_dims(self) -> tuple[int, ...]:
        return tuple(space.dim for space in self.action_spaces)

    @property
    def links(self) -> tuple[tuple[int, ...], ...]:
        """Every agent's closed 1-hop neighbourhood: the communication graph of the
        networked presets that talk to their graph neighbours only (safe-dec-pg)."""
        return tuple(self.graph.neighbourhoods(1))

    def input_dim(self, agent: int) -> int:
        return sum(self.state_dims[j] for j in self.neighbourhoods[agent])

    def inputs(self, states: Sequence[np.ndarray] | Mapping[int, np.ndarray], agent: int):
        """Agent ``agent``'s κ-hop input: s_j for j in N_i^κ concatenated in ascending agent
        order, per copy (``states[j]`` is [B, d_j])."""
        return np.concatenate([states[j] for j in self.neighbourhoods[agent]], axis=1)

    def rewards(self, result: StepResult, mode: str) -> list[np.ndarray]:
        """What each agent learns from this step (``reward_mode``): the team reward, the
        mean of the own rewards of the agents within its κ hops, or its own reward."""
        if mode == "team" or result.rewards is None:
            return [result.reward] * len(self.neighbourhoods)
        if mode == "own":
            return list(result.rewards)
        return [result.rewards[list(hood)].mean(axis=0) for hood in self.neighbourhoods]


def make_topology(task_name: str, graph_kind: str, kappa: int | None) -> Topology:
    """``kappa`` None: the graph diameter (a global view)."""
    task = make_task(task_name)
    graph = make_graph(task, graph_kind)
    kappa = graph.diameter if kappa is None else kappa
    env = _probe(task_name)
    return Topology(
        task,
        graph,
        kappa,
        tuple(graph.neighbourhoods(kappa)),
        tuple(env.state_dims),
        tuple(env.action_spaces),
    )


def all_task_info() -> list[dict]:
    return [task_info(n) for n in task_names()]


def _dims(values: list) -> str:
    return str(values[0]) if len(set(values)) == 1 else "/".join(map(str, values))


def _describe(space: ActionSpace) -> str:
    """An agent's action: its dimension, or for a discrete one the choice it makes."""
    return f"1 of {space.n}" if isinstance(space, Discrete) else str(space.dim)


def tasks_markdown() -> str:
    """docs/tasks.md's table of the tasks, generated from the registry."""
    rows = [
        "| task | agents | state dim per agent | action per agent | dt | diameter | cost |",
        "|---|---|---|---|---|---|---|",
    ]
    for info in all_task_info():
        rows.append(
            f"| `{info['name']}` | {info['agents']} | {_dims(info['state_dims'])} | "
            f"{_dims(info['actions'])} | {info['dt'] or '—'} | {info['diameter']} "
            f"| {info['cost']} |"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    print(tasks_markdown())
