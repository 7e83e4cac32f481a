"""The PettingZoo view, `safehop tasks`, and docs/tasks.md's table of the tasks."""

import json
import pathlib
import subprocess
import sys

import numpy as np
from pettingzoo.test import parallel_api_test

from simulator.catalog import task_info, tasks_markdown
from simulator.pettingzoo_env import SafeParallelEnv
from simulator.tasks import task_names

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_parallel_api():
    parallel_api_test(SafeParallelEnv("manyagent_ant_2x3"), num_cycles=100)


def test_parallel_env_reports_costs_and_ends_episodes():
    env = SafeParallelEnv("halfcheetah_2x3")
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"agent_0", "agent_1"} and obs["agent_0"].shape == (19,)
    steps = 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step(
            {a: env.action_space(a).sample() for a in env.agents}
        )
        assert all("cost" in i for i in infos.values())
        steps += 1
    assert steps == 1000 and all(trunc.values())
    assert env.state().shape == (38,)


def test_cli_tasks_json_matches_registry():
    out = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "tasks", "--json"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    listed = json.loads(out.stdout)
    assert [t["name"] for t in listed] == task_names()
    for t in listed:
        assert t == json.loads(json.dumps(task_info(t["name"])))
    ant = next(t for t in listed if t["name"] == "manyagent_ant_6x1")
    assert ant["agents"] == 6 and ant["state_dims"] == [21] * 6 and ant["dt"] == 0.02


def test_cli_unknown_task_is_an_error():
    out = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "graph", "nope_6x1", "--kappa", "1"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 2 and "known tasks" in out.stderr


def test_the_tasks_table_is_generated_from_the_registry():
    page = (ROOT / "docs" / "tasks.md").read_text()
    assert tasks_markdown() in page, "regenerate with: python -m simulator.catalog"


def test_state_dims_agree_with_states():
    from simulator.env import MujocoVecEnv

    for name in ("manyagent_ant_6x1", "humanoid_17x1", "coupled_halfcheetah_6x2"):
        env = MujocoVecEnv(name, num_envs=1)
        assert [s.shape[1] for s in env.reset(0)] == task_info(name)["state_dims"]
        assert all(len(n) == d for n, d in zip(env.layout.names, env.state_dims))
        assert np.isfinite(env.global_state()).all()
