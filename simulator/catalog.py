"""Human- and machine-readable descriptions of the registered tasks."""

from __future__ import annotations

from functools import cache

from simulator.env import VecEnv
from simulator.graph import make_graph
from simulator.tasks import make_task, task_names


@cache
def task_info(name: str) -> dict:
    """Agents, per-agent state and action dims, dt, cost and termination of one task."""
    task = make_task(name)
    env = VecEnv(task, num_envs=1)
    return {
        "name": task.name,
        "family": task.family,
        "agents": task.n_agents,
        "state_dims": env.state_dims,
        "action_dims": env.action_dims,
        "global_state_dim": sum(env.state_dims),
        "dt": round(env.dt, 6),
        "episode_length": task.episode_length,
        "cost": task.cost.describe()
        + (" or episode terminates" if task.termination.cost_on_termination else ""),
        "termination": task.termination.describe(),
        "diameter": make_graph(task).diameter,
        "paper_cost_limit": task.paper_cost_limit,
    }


def all_task_info() -> list[dict]:
    return [task_info(n) for n in task_names()]


def _dims(values: list[int]) -> str:
    return str(values[0]) if len(set(values)) == 1 else "/".join(map(str, values))


def tasks_markdown() -> str:
    """The README's tasks table, generated from the registry."""
    rows = [
        "| task | agents | state dim per agent | action dim per agent | dt | diameter | cost |",
        "|---|---|---|---|---|---|---|",
    ]
    for info in all_task_info():
        rows.append(
            f"| `{info['name']}` | {info['agents']} | {_dims(info['state_dims'])} | "
            f"{_dims(info['action_dims'])} | {info['dt']} | {info['diameter']} | {info['cost']} |"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    print(tasks_markdown())
