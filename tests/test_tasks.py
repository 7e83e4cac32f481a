"""Every registered task builds, runs, has the documented shapes and truncates at 1000."""

import numpy as np
import pytest

from simulator.catalog import task_info
from simulator.env import VecEnv
from simulator.tasks import TaskError, make_task, task_names

B = 2


@pytest.mark.parametrize("name", task_names())
def test_task_runs_1000_steps_with_documented_shapes(name):
    env = VecEnv(name, num_envs=B)
    info = task_info(name)
    states = env.reset(seed=1)
    assert [s.shape for s in states] == [(B, d) for d in info["state_dims"]]
    rng = np.random.default_rng(0)
    since_reset = np.zeros(B, dtype=int)
    truncations = 0
    for _ in range(1000):
        acts = [rng.uniform(-1, 1, (B, d)) for d in env.action_dims]
        r = env.step(acts)
        since_reset += 1
        assert all(
            s.dtype == np.float32 and s.shape == (B, d)
            for s, d in zip(r.states, info["state_dims"])
        )
        assert all(np.isfinite(s).all() for s in r.states)
        assert r.reward.shape == (B,) and r.costs.shape == (env.n_agents, B)
        assert r.terminated.shape == r.truncated.shape == (B,)
        assert set(np.unique(r.costs)) <= {0.0, 1.0}
        # an episode is truncated exactly when it reaches 1000 steps without terminating
        reached = since_reset == 1000
        np.testing.assert_array_equal(r.truncated, reached & ~r.terminated)
        np.testing.assert_array_equal(r.episode_length[r.done], since_reset[r.done])
        truncations += int(r.truncated.sum())
        since_reset[r.done] = 0
    if make_task(name).termination.body is None:  # tasks that never terminate
        assert truncations == B


def test_unknown_task_lists_known_ones():
    with pytest.raises(TaskError, match="known tasks: .*manyagent_ant_6x1.*humanoid_17x1"):
        make_task("manyagent_walrus_6x1")


@pytest.mark.parametrize(
    "bad",
    ["manyagent_ant_6by1", "manyagent_ant_x1", "manyagent_ant_0x3", "halfcheetah_6x", "ant_2x4x1"],
)
def test_malformed_config_is_a_clear_error(bad):
    with pytest.raises(TaskError, match="config|unknown task"):
        make_task(bad)


def test_manyagent_ant_takes_any_nxm():
    task = make_task("manyagent_ant_5x2")
    assert task.n_agents == 5 and all(len(a.joints) == 8 for a in task.agents)


def test_unregistered_config_of_a_fixed_family_is_refused():
    with pytest.raises(TaskError, match="ant has configs 2x4, 4x2, 8x1"):
        make_task("ant_3x3")


@pytest.mark.parametrize("name", task_names() + ["manyagent_ant_5x2"])
def test_a_task_spec_knows_its_dims_without_building_the_env(name):
    task, env = make_task(name), VecEnv(name, num_envs=1)
    assert (task.state_dims, task.action_dims) == (env.state_dims, env.action_dims)
