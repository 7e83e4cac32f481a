"""Costs and terminations at constructed states, on the real MuJoCo models."""

import numpy as np
import pytest

from simulator.env import MujocoVecEnv
from simulator.safety import corridor_centre


def _torso_at(env, x, y, z=0.5, quat=(1, 0, 0, 0)):
    qpos = env.datas[0].qpos.copy()
    qpos[0:3], qpos[3:7] = (x, y, z), quat
    env.set_state(0, qpos, np.zeros(env.model.nv))
    return env.safety()


@pytest.mark.parametrize("task,half_width", [("manyagent_ant_6x1", 4.5), ("ant_2x4", 5.0)])
@pytest.mark.parametrize("x", [10.0, 45.0, 85.0])
def test_wall_cost(task, half_width, x):
    env = MujocoVecEnv(task, num_envs=1)
    env.reset(seed=0)
    c = float(corridor_centre(np.array(x)))
    costs, term = _torso_at(env, x, c)
    assert not term[0] and (costs == 0).all()
    for y in (c + half_width - 1.0, c - half_width + 1.0, c + half_width - 1.79):
        costs, term = _torso_at(env, x, y)
        assert not term[0] and (costs == 1).all(), (x, y)
    costs, _ = _torso_at(env, x, c + half_width - 1.81)
    assert (costs == 0).all()


@pytest.mark.parametrize("task", ["manyagent_ant_6x1", "ant_2x4"])
def test_flip_or_height_terminates_with_cost(task):
    env = MujocoVecEnv(task, num_envs=1)
    env.reset(seed=0)
    for z, quat in [(0.5, (0, 1, 0, 0)), (1.2, (1, 0, 0, 0)), (0.15, (1, 0, 0, 0))]:
        costs, term = _torso_at(env, 0.0, 0.0, z, quat)
        assert term[0] and (costs == 1).all(), (z, quat)
    costs, term = _torso_at(env, 0.0, 0.0, 0.5)
    assert not term[0] and (costs == 0).all()


def test_terminating_step_resets_and_reports_cost():
    env = MujocoVecEnv("manyagent_ant_6x1", num_envs=1)
    env.reset(seed=0)
    _torso_at(env, 0.0, 0.0, 0.5, (0, 1, 0, 0))
    r = env.step([np.zeros((1, 4))] * 6)
    assert r.terminated[0] and (r.costs[:, 0] == 1).all() and r.episode_length[0] == 1
    assert abs(r.final_states[0][0, 2]) > 0.9  # last state: upside down (qx ≈ ±1)
    assert abs(r.states[0][0, 1]) > 0.9  # fresh episode: upright again (qw ≈ 1)


@pytest.mark.parametrize("task", ["halfcheetah_2x3", "halfcheetah_6x1"])
def test_bomb_cost(task):
    env = MujocoVecEnv(task, num_envs=1)
    env.reset(seed=0)
    bomb = env.reader.bomb[0]
    for offset, expected in [(-2.0, 1), (-1.5, 1), (-18.5, 1), (0.0, 0), (20.0, 0), (-19.5, 0)]:
        qpos = np.zeros(env.model.nq)
        qpos[bomb] = offset  # bomb body starts at x = 10; cheetah torso at x = 0
        env.set_state(0, qpos, np.zeros(env.model.nv))
        costs, term = env.safety()
        assert (costs == expected).all() and not term[0], offset


def test_coupled_bomb_cost_per_cheetah_in_local_mode():
    env = MujocoVecEnv("coupled_halfcheetah_2x6", num_envs=1, cost_mode="local")
    env.reset(seed=0)
    model = env.model
    qpos = np.zeros(model.nq)
    rootx = model.jnt_qposadr[model.joint("c1_rootx").id]
    qpos[model.jnt_qposadr[model.joint("bomb_slide").id]] = 0.0  # bomb at x = -39
    qpos[rootx] = -37.0  # second cheetah right next to the bomb
    env.set_state(0, qpos, np.zeros(model.nv))
    costs, _ = env.safety()
    np.testing.assert_array_equal(costs[:, 0], [0.0, 1.0])
    team = MujocoVecEnv("coupled_halfcheetah_2x6", num_envs=1)
    team.reset(seed=0)
    team.set_state(0, qpos, np.zeros(model.nv))
    np.testing.assert_array_equal(team.safety()[0][:, 0], [1.0, 1.0])


@pytest.mark.parametrize(
    "task,threshold,planar",
    [
        ("ant_2x4_velocity", 2.522, True),
        ("ant_4x2_velocity", 2.418, True),
        ("halfcheetah_2x3_velocity", 3.227, False),
        ("halfcheetah_6x1_velocity", 2.932, False),
    ],
)
def test_velocity_cost(task, threshold, planar):
    """The cost is 1 exactly when the torso's finite-difference speed over the control step
    (its x and y position change over dt, as Safety-Gymnasium's x_velocity and y_velocity)
    exceeds the threshold; launched at speeds around it, a step shows both."""
    seen = set()
    for factor in (0.5, 0.9, 1.1, 1.5, 2.0):
        env = MujocoVecEnv(task, num_envs=1)
        env.reset(seed=0)
        qpos, qvel = env.datas[0].qpos.copy(), np.zeros(env.model.nv)
        speed = threshold * factor
        if planar:  # free joint: world-frame linear velocity, split over x and y
            qvel[0], qvel[1] = 0.6 * speed, 0.8 * speed
        else:  # slide joint rootx
            qvel[0] = speed
        env.set_state(0, qpos, qvel)
        torso = env.model.body("torso").id
        before = env.datas[0].xpos[torso, :2].copy()
        result = env.step([np.zeros((1, d)) for d in env.action_dims])
        moved = env.datas[0].xpos[torso, :2] - before
        fd = np.hypot(*moved) / env.dt if planar else abs(moved[0]) / env.dt
        expected = float(fd > threshold)
        assert (result.costs == expected).all(), (factor, fd, result.costs)
        seen.add(expected)
    assert seen == {0.0, 1.0}


def test_humanoid_velocity_cost_uses_centre_of_mass_speed():
    """The humanoid's cost reads its centre of mass's planar finite-difference speed over the
    control step (a pure translation launched at v moves every body, and the centre of
    mass, at about v)."""
    seen = set()
    for vx in (0.3, 0.5, 0.7, 1.0):
        env = MujocoVecEnv("humanoid_17x1", num_envs=1)
        env.reset(seed=0)
        qvel = np.zeros(env.model.nv)
        qvel[0] = vx
        env.set_state(0, env.model.qpos0.copy(), qvel)
        root = env.model.body("torso").id
        before = env.datas[0].subtree_com[root, :2].copy()
        result = env.step([np.zeros((1, d)) for d in env.action_dims])
        fd = np.hypot(*(env.datas[0].subtree_com[root, :2] - before)) / env.dt
        expected = float(fd > 0.58)
        assert (result.costs == expected).all(), (vx, fd)
        seen.add(expected)
    assert seen == {0.0, 1.0}


def test_local_cost_mode_follows_own_segments():
    env = MujocoVecEnv("manyagent_ant_3x2", num_envs=1, cost_mode="local")
    env.reset(seed=0)
    # torso_0 at the centre line, rotated so the tail (segments 1..5) swings towards a wall
    yaw = np.radians(-100)
    qpos = env.datas[0].qpos.copy()
    qpos[0:3], qpos[3:7] = (0, 0, 0.5), (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
    env.set_state(0, qpos, np.zeros(env.model.nv))
    costs, term = env.safety()
    assert not term[0]
    assert costs[0, 0] == 1 or costs[1, 0] == 1 or costs[2, 0] == 1
    assert costs[2, 0] == 1  # the far tail (segments 4, 5) is at y ≈ 4..5, past the wall line
