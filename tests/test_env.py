"""The vectorised env: determinism, local states, global state and bad actions."""

import numpy as np
import pytest

from simulator.env import ActionError, MujocoVecEnv, make_groups
from simulator.interface import group_slices


def _rollout(name, seed, steps=300, b=3):
    env = MujocoVecEnv(name, num_envs=b)
    out = [np.concatenate(env.reset(seed), axis=1)]
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        r = env.step([rng.uniform(-1, 1, (b, d)) for d in env.action_dims])
        out += [np.concatenate(r.states, axis=1), r.reward[:, None], r.costs.T]
    return np.concatenate([o.reshape(b, -1) for o in out], axis=1)


@pytest.mark.parametrize("name", ["manyagent_ant_3x2", "halfcheetah_6x1", "ant_4x2"])
def test_same_seed_bitwise_identical_different_seed_differs(name):
    a, b = _rollout(name, 7), _rollout(name, 7)
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a, _rollout(name, 8))


def test_own_joints_move_own_state():
    env = MujocoVecEnv("manyagent_ant_6x1", num_envs=1)
    env.reset(seed=0)
    qpos = env.datas[0].qpos.copy()
    env.set_state(0, qpos, np.zeros(env.model.nv))  # at rest, so no velocity term moves
    before = env.states()
    hip = env.model.jnt_qposadr[env.model.joint("hip_3_left").id]
    qpos[hip] += 0.3
    env.set_state(0, qpos)
    after = env.states()
    names = env.layout.names[3]
    changed = [n for n, x, y in zip(names, before[3][0], after[3][0]) if x != y]
    assert changed == ["hip_3_left.qpos"]
    for i in (0, 1, 2, 4, 5):  # a joint inside segment 3 changes no other agent's state
        np.testing.assert_array_equal(before[i], after[i])


def test_own_torque_changes_own_joint_velocity():
    env = MujocoVecEnv("halfcheetah_6x1", num_envs=1)
    env.reset(seed=0)
    base = [np.zeros((1, 1))] * 6
    quiet = env.step(base).states
    env.reset(seed=0)
    pushed = env.step([np.ones((1, 1)) if i == 4 else a for i, a in enumerate(base)]).states
    col = env.layout.names[4].index("fshin.qvel")
    assert abs(pushed[4][0, col] - quiet[4][0, col]) > 0.1


def test_global_state_is_the_concatenation():
    env = MujocoVecEnv("ant_2x4", num_envs=2)
    states = env.reset(seed=0)
    g = env.global_state()
    assert g.shape == (2, sum(env.state_dims))
    np.testing.assert_array_equal(g, np.concatenate(states, axis=1))


@pytest.mark.parametrize(
    "bad,match",
    [
        (lambda e: [np.zeros((2, 4))] * 5, "expected actions of 6 agents"),
        (lambda e: [np.zeros((2, 4))] * 5 + [np.zeros((2, 3))], "agent 5: action shape"),
        (
            lambda e: [np.zeros((2, 4))] * 2 + [np.full((2, 4), np.nan)] + [np.zeros((2, 4))] * 3,
            "agent 2: action not finite",
        ),
        (
            lambda e: (
                [np.zeros((2, 4))] * 3
                + [np.array([[0, 0, np.inf, 0]] * 2)]
                + [np.zeros((2, 4))] * 2
            ),
            "agent 3: action not finite",
        ),
        (lambda e: {i: np.zeros((2, 4)) for i in range(5)}, r"no action for agents \[5\]"),
        (lambda e: {i: np.zeros((2, 4)) for i in range(7)}, r"unknown agents \[6\]"),
    ],
)
def test_bad_actions_name_the_agent_and_leave_physics_untouched(bad, match):
    env = MujocoVecEnv("manyagent_ant_6x1", num_envs=2)
    env.reset(seed=0)
    qpos = env.datas[0].qpos.copy()
    with pytest.raises(ActionError, match=match):
        env.step(bad(env))
    np.testing.assert_array_equal(env.datas[0].qpos, qpos)
    env.step([np.zeros((2, 4))] * 6)  # still usable


def test_step_before_reset_and_bad_cost_mode():
    with pytest.raises(RuntimeError, match="reset"):
        MujocoVecEnv("ant_2x4", num_envs=1).step([np.zeros((1, 4))] * 2)
    with pytest.raises(ValueError, match="cost mode"):
        MujocoVecEnv("ant_2x4", num_envs=1, cost_mode="global")


def test_env_groups_step_the_same_copies():
    """B copies as two groups are the same copies, bit for bit, as one MujocoVecEnv of B."""
    whole = MujocoVecEnv("manyagent_ant_3x2", num_envs=4)
    groups = make_groups("manyagent_ant_3x2", 4, 2)
    first = whole.reset(7)
    parts = [g.reset(7) for g in groups]
    assert all(np.array_equal(first[i], np.concatenate([p[i] for p in parts])) for i in range(3))
    rng = np.random.default_rng(0)
    for _ in range(30):
        acts = [rng.uniform(-1, 1, (4, d)) for d in whole.action_dims]
        r = whole.step(acts)
        rs = [g.step([a[s] for a in acts]) for g, s in zip(groups, group_slices(4, 2))]
        for i in range(3):
            assert np.array_equal(r.states[i], np.concatenate([x.states[i] for x in rs]))
        assert np.array_equal(r.reward, np.concatenate([x.reward for x in rs]))
    with pytest.raises(ValueError, match="env groups"):
        group_slices(4, 5)
