"""The wireless access-control tasks: the grid and its access points, the collision rule,
ageing and arrivals, a hand-computed episode, determinism, and categorical policies learning
on it bit-identically in-process and on the Zenoh cluster."""

from dataclasses import replace

import numpy as np
import pytest

from coordinator.config import ConfigError, load_config
from coordinator.presets import PRESETS
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from simulator.env import ActionError, make_env, make_groups
from simulator.graph import make_graph
from simulator.interface import Discrete
from simulator.pettingzoo_env import SafeParallelEnv
from simulator.tasks import TaskError, make_task
from tests.cluster_util import cfg, deterministic


def _env(name="wireless_2x2", q=None, p=None, num_envs=1, cost_mode="local"):
    task = make_task(name)
    if q is not None:
        task = replace(task, success=(q,) * task.n_aps)
    if p is not None:
        task = replace(task, arrival=p)
    env = make_env(task, num_envs, cost_mode)
    env.reset(0)
    return env


def _step(env, actions):
    return env.step([np.array([[a]]) for a in actions])


def test_the_grid_has_an_access_point_on_every_interior_corner():
    task = make_task("wireless_5x5")
    assert (task.n_agents, task.n_aps) == (25, 16)
    assert task.action_spaces[0] == Discrete(5) and task.state_dims == [2] * 25
    table = task.access_points()
    reach = (table >= 0).sum(axis=1)
    # corner users reach 1 AP, edge users 2, interior users 4
    assert reach.reshape(5, 5).tolist() == [
        [1, 2, 2, 2, 1],
        [2, 4, 4, 4, 2],
        [2, 4, 4, 4, 2],
        [2, 4, 4, 4, 2],
        [1, 2, 2, 2, 1],
    ]
    # user (1, 1) = agent 6: up-left, down-left, up-right, down-right of the reference
    assert table[6].tolist() == [-1, 0, 4, 1, 5]


def test_users_that_share_an_access_point_are_neighbours():
    graph = make_graph(make_task("wireless_5x5"))
    assert sorted(np.flatnonzero(graph.adjacency[12])) == [6, 7, 8, 11, 13, 16, 17, 18]
    assert sorted(np.flatnonzero(graph.adjacency[0])) == [1, 5, 6]
    assert graph.neighbourhood(0, 2) == (0, 1, 2, 5, 6, 7, 10, 11, 12)  # a Chebyshev ball
    assert graph.diameter == 4
    assert make_graph(make_task("wireless_20x20")).n_agents == 400


def test_bad_grids_and_actions_are_refused_by_name():
    with pytest.raises(TaskError, match="at least 2x2"):
        make_task("wireless_1x5")
    env = _env()
    with pytest.raises(ActionError, match="integers in 0..4"):
        _step(env, [5, 0, 0, 0])
    with pytest.raises(ActionError, match="integers in 0..4"):
        env.step([np.array([[0.5]])] + [np.zeros((1, 1))] * 3)
    with pytest.raises(ActionError, match="expected actions of 4 agents"):
        _step(env, [0, 0])


def test_a_lone_sender_delivers_and_two_on_one_access_point_collide():
    env = _env(q=1.0, p=0.0)
    env.queues[0] = [[1, 0], [1, 0], [1, 0], [1, 0]]
    # users 0 and 1 both address the one AP (0 via down-right, 1 via down-left): both fail
    result = _step(env, [4, 2, 0, 0])
    assert result.reward[0] == 0.0
    env.queues[0] = [[1, 0], [1, 0], [0, 0], [1, 0]]
    # user 2 has nothing to send and still occupies the AP: user 0 fails
    assert _step(env, [4, 0, 3, 0]).reward[0] == 0.0
    env.queues[0] = [[1, 0], [1, 0], [0, 0], [1, 0]]
    # user 0 alone: delivered (reward 1 of 4 users); user 3 names an AP off the grid
    assert _step(env, [4, 0, 0, 4]).reward[0] == 0.25


def test_success_has_probability_q():
    env = _env(q=0.8, p=1.0, num_envs=64)
    delivered = [_many(env, [4, 0, 0, 0]).mean() * 4 for _ in range(40)]
    assert np.mean(delivered) == pytest.approx(0.8, abs=0.03)


def _many(env, actions):
    return env.step([np.full((env.num_envs, 1), a) for a in actions]).reward


def test_queues_age_and_packets_arrive_with_probability_p():
    env = _env(p=0.0)
    env.queues[0] = [[1, 1], [0, 1], [1, 0], [0, 0]]
    result = _step(env, [0, 0, 0, 0])
    # slot 0 dropped unsent, slot 1 moves down, nothing arrives
    assert [s[0].tolist() for s in result.states] == [[1, 0], [1, 0], [0, 0], [0, 0]]
    env = _env(p=0.5, num_envs=256)
    arrived = []
    for _ in range(11):
        _many(env, [0] * 4)
        arrived.append(env.queues[:, :, -1].mean())
    assert np.mean(arrived) == pytest.approx(0.5, abs=0.02)


def test_a_hand_computed_three_step_episode_on_a_2x2_grid():
    env = _env(q=1.0, p=1.0)
    env.queues[0] = [[1, 0], [0, 1], [0, 0], [1, 1]]
    # 1: user 0 alone on the AP delivers its urgent packet; every queue ages, all gain one
    r1 = _step(env, [4, 0, 0, 0])
    assert [s[0].tolist() for s in r1.states] == [[0, 1], [1, 1], [0, 1], [1, 1]]
    assert r1.reward[0] == 0.25 and r1.costs[:, 0].tolist() == [1, 0, 0, 0]
    # 2: users 1, 2 (empty slot 0 but a packet in slot 1) and 3 collide; nothing is delivered
    r2 = _step(env, [0, 2, 3, 1])
    assert [s[0].tolist() for s in r2.states] == [[1, 1]] * 4
    assert r2.reward[0] == 0.0 and r2.costs[:, 0].tolist() == [0, 1, 1, 1]
    # 3: user 0 names an AP off the grid (an attempt that fails); user 1 is alone and delivers
    r3 = _step(env, [1, 2, 0, 0])
    assert [s[0].tolist() for s in r3.states] == [[1, 1]] * 4
    assert r3.reward[0] == 0.25 and r3.costs[:, 0].tolist() == [1, 1, 0, 0]
    assert r3.episode_return[0] == 0.5 and r3.episode_costs[:, 0].tolist() == [2, 2, 1, 1]
    assert not r3.done[0]


def test_episodes_are_twelve_steps_and_the_team_cost_is_the_mean_attempt():
    env = _env("wireless_3x3", cost_mode="team", num_envs=2)
    for t in range(12):
        result = env.step([np.ones((2, 1), dtype=np.int64)] * 9)
        assert result.done.all() == (t == 11)
    assert result.done.all() and (result.episode_length == 12).all()
    assert (result.episode_costs == 12.0).all()  # every user attempted on every step


def test_the_same_seed_gives_the_same_episode_whatever_the_grouping():
    task = make_task("wireless_3x3")
    whole = make_groups(task, 4, 1)[0]
    split = make_groups(task, 4, 2)
    rng = np.random.default_rng(3)
    outs = [whole.reset(9), [np.concatenate(x) for x in zip(*(e.reset(9) for e in split))]]
    np.testing.assert_array_equal(np.stack(outs[0]), np.stack(outs[1]))
    for _ in range(30):
        acts = [rng.integers(0, 5, (4, 1)) for _ in range(9)]
        a = whole.step(acts)
        b = [e.step([x[s] for x in acts]) for e, s in zip(split, (slice(0, 2), slice(2, 4)))]
        np.testing.assert_array_equal(a.reward, np.concatenate([r.reward for r in b]))
    saved = whole.get_state()
    again = make_groups(task, 4, 1)[0]
    again.load_state(saved)
    acts = [rng.integers(0, 5, (4, 1)) for _ in range(9)]
    np.testing.assert_array_equal(whole.step(acts).reward, again.step(acts).reward)


def test_the_pettingzoo_view_takes_integer_actions():
    env = SafeParallelEnv("wireless_2x2")
    obs, _ = env.reset(seed=1)
    assert obs["agent_0"].shape == (2,) and env.action_space("agent_0").n == 5
    obs, rewards, *_, infos = env.step({a: 0 for a in env.agents})
    assert set(rewards.values()) == {0.0} and infos["agent_0"]["cost"] == 0.0


@pytest.mark.cluster
def test_a_categorical_policy_learns_on_the_cluster_as_in_process(tmp_path):
    over = {
        "task": "wireless_2x3",
        "episode_length": None,
        "rollout_length": 60,
        "steps": 480,
        "kappa": 1,
    }
    start_run(cfg("zenoh", **over), tmp_path / "zenoh").run(progress=False)
    start_run(cfg("inproc", **over), tmp_path / "inproc").run(progress=False)
    z, i = RunDir(tmp_path / "zenoh").read_metrics(), RunDir(tmp_path / "inproc").read_metrics()
    assert len(z) == 2 and deterministic(z) == deterministic(i)
    assert float(i[-1]["episodes"]) > 0 and np.isfinite(float(i[-1]["episode_reward"]))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_trains_a_categorical_policy_on_the_wireless_task(tmp_path, preset):
    over = {"task": "wireless_2x3", "preset": preset, "rollout_length": 60, "episode_length": None}
    run = start_run(cfg("inproc", **over, steps=240), tmp_path / preset)
    run.run(progress=False)
    rows = RunDir(tmp_path / preset).read_metrics()
    assert len(rows) == 1 and int(rows[0]["episodes"]) == 20  # 4 copies x 5 episodes of 12
    assert float(rows[0]["kl.0"]) != 0.0  # the policy moved


def test_each_user_learns_from_the_deliveries_within_its_kappa_hops():
    topology = load_config(None, {"task": "wireless_2x3", "kappa": 1}).topology()
    env = _env("wireless_2x3", q=1.0, p=0.0)
    env.queues[0] = 1
    result = _step(env, [4, 0, 0, 0, 0, 0])  # user 0 alone delivers
    assert result.rewards[:, 0].tolist() == [1, 0, 0, 0, 0, 0] and result.reward[0] == 1 / 6
    hood = topology.rewards(result, "neighbourhood")
    # user 0's hood is {0, 1, 3, 4}; user 2's is {1, 2, 4, 5}
    assert hood[0][0] == 1 / 4 and hood[2][0] == 0.0
    assert all(r[0] == 1 / 6 for r in topology.rewards(result, "team"))
    assert [r[0] for r in topology.rewards(result, "own")] == [1, 0, 0, 0, 0, 0]


def test_neighbourhood_rewards_need_a_task_that_has_them():
    with pytest.raises(ConfigError, match="only a team reward"):
        load_config(None, {"task": "manyagent_ant_6x1", "reward_mode": "neighbourhood"})
    assert load_config(None, {"task": "wireless_5x5"}).reward_mode == "own"
