"""Every registered task builds, runs, has the documented shapes and truncates at its
episode length (1000 steps; the wireless tasks 12)."""

import os

import numpy as np
import pytest

from coordinator.rundir import RunDir
from coordinator.runners import start_run
from simulator.catalog import task_info
from simulator.env import make_env
from simulator.interface import Discrete
from simulator.tasks import FAMILIES, TaskError, make_task, task_names
from tests import toy_task
from tests.cluster_util import ROOT, cfg, deterministic

B = 2


@pytest.mark.parametrize("name", task_names())
def test_task_runs_1000_steps_with_documented_shapes(name):
    # the cost mode the task asks for: a wireless user's own attempts are 0 or 1 per step
    cost_mode = make_task(name).settings.get("cost_mode", "team")
    env = make_env(name, num_envs=B, cost_mode=cost_mode)
    info = task_info(name)
    length = env.episode_length
    states = env.reset(seed=1)
    assert [s.shape for s in states] == [(B, d) for d in info["state_dims"]]
    rng = np.random.default_rng(0)
    since_reset = np.zeros(B, dtype=int)
    truncations = 0
    for _ in range(1000):
        acts = [_random_action(space, rng) for space in env.action_spaces]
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
        # an episode is truncated exactly when it reaches its length without terminating
        reached = since_reset == length
        np.testing.assert_array_equal(r.truncated, reached & ~r.terminated)
        np.testing.assert_array_equal(r.episode_length[r.done], since_reset[r.done])
        truncations += int(r.truncated.sum())
        since_reset[r.done] = 0
    if make_task(name).termination.body is None:  # tasks that never terminate
        assert truncations == B * (1000 // length)


def _random_action(space, rng: np.random.Generator) -> np.ndarray:
    if isinstance(space, Discrete):
        return rng.integers(0, space.n, (B, 1))
    return rng.uniform(-1, 1, (B, space.dim))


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
    task, env = make_task(name), make_env(name, num_envs=1)
    assert (task.state_dims, task.action_dims) == (env.state_dims, env.action_dims)


def test_the_velocity_tasks_are_safety_gymnasiums():
    """Task version 3: Safety-Gymnasium's velocity Ant is Gymnasium's Ant-v4 without contact
    forces (no contact cost, no upside-down termination) and reads its velocity from the
    positions mj_step leaves; the cheetahs weigh the original's 14 kg (settotalmass)."""
    ant, walled = make_task("ant_2x4_velocity"), make_task("ant_2x4")
    assert ant.reward.contact_weight == 0 and ant.termination.min_up is None
    assert ant.velocity_from_stepped_poses and not walled.velocity_from_stepped_poses
    assert walled.reward.contact_weight > 0 and walled.termination.min_up == -0.7
    for name in ("halfcheetah_2x3_velocity", "halfcheetah_2x3", "coupled_halfcheetah_2x6"):
        model = make_env(name, num_envs=1).model
        assert model.body_mass.sum() == pytest.approx(14.0, abs=1e-12), name


@pytest.mark.cluster
def test_a_new_task_family_is_one_module_and_one_registry_line_on_both_transports(
    tmp_path, monkeypatch
):
    """tests/toy_task.py's family (a spec, its environment, one Family entry), registered in
    this process and, through a sitecustomize on PYTHONPATH, in every process the cluster
    starts: Scal-MAPPO-L trains on it on both transports with the same numbers."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(toy_task.REGISTER)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), str(ROOT)]))
    exec(toy_task.REGISTER, {})
    over = {"task": "walk_3x1", "rollout_length": 20, "episode_length": 20, "steps": 160}
    try:
        runs = {}
        for transport in ("zenoh", "inproc"):
            start_run(cfg(transport, **over), tmp_path / transport).run(progress=False)
            runs[transport] = deterministic(RunDir(tmp_path / transport).read_metrics())
    finally:
        FAMILIES.pop("walk")
        make_task.cache_clear()
    assert runs["zenoh"] == runs["inproc"] and len(runs["inproc"]) == 2
