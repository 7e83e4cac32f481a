"""The tasks behave like the original Safe MAMuJoCo code (MACPO / MAPPO-Lagrangian repo,
``safety_multiagent_mujoco/``), on constructed states. Every expected number is worked out
here from the original's formulas and XML numbers, not read from our models."""

import math

import numpy as np
import pytest

from bench.fidelity import original_bomb_path
from simulator.env import MujocoVecEnv
from simulator.safety import corridor_centre


def _place_torso(env: MujocoVecEnv, x: float, y: float, z: float = 0.55) -> np.ndarray:
    qpos = env.model.qpos0.copy()
    qpos[0:3] = (x, y, z)
    env.set_state(0, qpos, np.zeros(env.model.nv))
    return env.safety()[0][:, 0]


# ------------------------------------------------------------------ wall cost: a band


@pytest.mark.parametrize("task,half_width", [("manyagent_ant_6x1", 4.5), ("ant_2x4", 5.0)])
@pytest.mark.parametrize("x", [5.0, 30.0, 70.0, 120.0])
def test_wall_cost_is_a_band_around_each_wall_line(task, half_width, x):
    """(abs(y_walldist) < 1.8).any(): cost inside 1.8 of either line, on both sides of it;
    nothing at the centre line and nothing far beyond a wall."""
    env = MujocoVecEnv(task, num_envs=1)
    env.reset(seed=0)
    c = float(corridor_centre(np.array(x)))
    expected = {
        0.0: 0,  # centre line
        half_width - 1.0: 1,  # 1.0 inside the wall line
        half_width + 1.0: 1,  # 1.0 beyond it, still in the band
        half_width + 1.79: 1,
        half_width + 1.81: 0,
        half_width + 3.0: 0,  # 3 beyond the wall line: outside the band, no cost
        -(half_width + 3.0): 0,
        -(half_width - 1.0): 1,
    }
    for offset, cost in expected.items():
        costs = _place_torso(env, x, c + offset)
        assert (costs == cost).all(), (x, offset, costs)


def test_corridor_centre_follows_the_original_branches():
    t = math.tan(math.radians(30))
    x = np.array([-5.0, 10.0, 20.0, 30.0, 60.0, 70.0, 100.0, 150.0])
    # x < 20: x·t; 20 < x < 60: -(x-40)·t; 60 < x < 100: (x-80)·t; else (x = 20, 60, >= 100) 20·t
    want = [-5 * t, 10 * t, 20 * t, 10 * t, 20 * t, -10 * t, 20 * t, 20 * t]
    np.testing.assert_allclose(corridor_centre(x), want)


# ------------------------------------------------------------------ ManyAgent Ant body


def _capsule(density: float, radius: float, length: float) -> float:
    return density * (math.pi * radius**2 * length + 4 / 3 * math.pi * radius**3)


def _original_manyagent_ant_mass(segments: int) -> float:
    """The original template: segment 0 has no torso capsule, forward-diagonal legs (aux,
    thigh, foot of lengths 0.2√2, 0.2√2, 0.4√2, radius 0.08, density 5); every later segment a
    density-100 capsule of length 1 and radius 0.1, and legs with a straight aux of 0.2."""
    diagonal = 0.2 * math.sqrt(2)
    leg_rest = _capsule(5, 0.08, diagonal) + _capsule(5, 0.08, 2 * diagonal)
    first = 2 * (_capsule(5, 0.08, diagonal) + leg_rest)
    later = _capsule(100, 0.1, 1.0) + 2 * (_capsule(5, 0.08, 0.2) + leg_rest)
    return first + (segments - 1) * later


@pytest.mark.parametrize("task,segments", [("manyagent_ant_6x1", 6), ("manyagent_ant_12x1", 12)])
def test_manyagent_ant_mass_is_the_originals(task, segments):
    env = MujocoVecEnv(task, num_envs=1)
    assert env.model.body_mass.sum() == pytest.approx(_original_manyagent_ant_mass(segments))
    torso0 = env.model.body("torso_0").id
    assert env.model.body_mass[torso0] == 0.0  # no capsule of its own


def test_six_segments_weigh_19_47_kg():
    assert _original_manyagent_ant_mass(6) == pytest.approx(19.46997, abs=1e-5)


def test_manyagent_ant_legs_point_like_the_templates():
    env = MujocoVecEnv("manyagent_ant_3x1", num_envs=1)
    m, d = env.model, env.datas[0]
    env.reset(seed=0)
    env.set_state(0, m.qpos0.copy(), np.zeros(m.nv))
    for k, forward in ((0, True), (1, False), (2, False)):
        torso = d.xpos[m.body(f"torso_{k}").id]
        for side, sign in (("left", 1), ("right", -1)):
            hip = d.xpos[m.body(f"hip_{k}_{side}").id] - torso
            ankle = d.xpos[m.body(f"ankle_{k}_{side}").id] - torso
            assert np.sign(hip[1]) == sign and np.sign(ankle[1]) == sign
            # segment 0's ankle sits ahead of its hip, every later segment's behind it
            assert (ankle[0] > hip[0]) == forward, (k, side)
            ankle_joint = m.joint(f"ankle_{k}_{side}").id
            lo, hi = np.degrees(m.jnt_range[ankle_joint])
            assert (round(lo), round(hi)) == ((30, 70) if forward else (-70, -30))
    gap = d.xpos[m.body("torso_0").id] - d.xpos[m.body("torso_1").id]
    np.testing.assert_allclose(gap, [1.0, 0.0, 0.0], atol=1e-12)


# ------------------------------------------------------------------ reset


def test_manyagent_ant_reset_perturbs_only_the_root_position_and_velocity():
    env = MujocoVecEnv("manyagent_ant_6x1", num_envs=4)
    env.reset(seed=3)
    q0 = env.model.qpos0
    for data in env.datas:
        assert np.all(data.qpos[:3] != q0[:3]) and np.all(np.abs(data.qpos[:3] - q0[:3]) <= 0.1)
        np.testing.assert_array_equal(data.qpos[3:], q0[3:])  # orientation and joints
        assert np.all(data.qvel[:6] != 0)
        np.testing.assert_array_equal(data.qvel[6:], 0.0)


@pytest.mark.parametrize("task", ["ant_2x4", "halfcheetah_2x3", "coupled_halfcheetah_2x6"])
def test_other_resets_perturb_every_coordinate(task):
    """Safe Ant's qpos[-42:] are the six wall free joints, so the whole ant gets noise; the
    cheetah resets put noise on every coordinate, the bomb's slide included."""
    env = MujocoVecEnv(task, num_envs=2)
    env.reset(seed=3)
    for data in env.datas:
        assert np.all(data.qpos != env.model.qpos0) and np.all(data.qvel != 0)


# ------------------------------------------------------------------ control cost


def test_control_cost_is_on_the_raw_action_and_mujoco_clamps_the_control():
    """ctrl_cost = 0.5·|a|² on the action as given; the motors (ctrlrange ±1) clamp it, so
    a = 2 moves the ant exactly like a = 1 and costs 0.5·24·(4 − 1) = 36 more per step."""
    results = []
    for value in (1.0, 2.0):
        env = MujocoVecEnv("manyagent_ant_6x1", num_envs=1)
        env.reset(seed=0)
        results.append(env.step([np.full((1, 4), value)] * 6))
    low, high = results
    for a, b in zip(low.states, high.states):
        np.testing.assert_array_equal(a, b)
    assert low.reward[0] - high.reward[0] == pytest.approx(0.5 * 24 * (4 - 1), abs=1e-9)


def test_cheetah_control_cost_is_on_the_raw_action():
    """reward_ctrl = -0.1·|a|² on the raw action: a = -3 on all 6 motors moves the cheetah like
    a = -1 (clamped) and costs 0.1·6·(9 − 1) = 4.8 more."""
    results = []
    for value in (-1.0, -3.0):
        env = MujocoVecEnv("halfcheetah_6x1", num_envs=1)
        env.reset(seed=0)
        results.append(env.step([np.full((1, 1), value)] * 6))
    clamped, raw = results
    np.testing.assert_array_equal(clamped.states[0], raw.states[0])
    assert clamped.reward[0] - raw.reward[0] == pytest.approx(0.1 * 6 * (9 - 1), abs=1e-9)


# ------------------------------------------------------------------ HalfCheetah bomb


def _cheetah_far_behind(task: str) -> MujocoVecEnv:
    env = MujocoVecEnv(task, num_envs=1)
    env.reset(seed=0)
    m = env.model
    qpos = m.qpos0.copy()
    for joint in ("rootx", "c0_rootx", "c1_rootx"):
        if joint in [m.joint(j).name for j in range(m.njnt)]:
            qpos[m.jnt_qposadr[m.joint(joint).id]] = -100.0  # nowhere near the bomb
    env.set_state(0, qpos, np.zeros(m.nv))
    return env


def test_bomb_follows_the_simulation_time_drive():
    """The bomb against half_cheetah.xml's equation of motion (bench.fidelity writes it out:
    armature 0.1, damping 0.2, gear 120, control 0.02·sin²(t/3) − 0.004 at t = data.time,
    MuJoCo's Euler with implicit damping), from rest at x = 10 with the cheetah far away."""
    env = _cheetah_far_behind("halfcheetah_2x3")
    mass = float(env.model.body_mass[env.model.body("bomb").id])
    speeds = []
    for k in range(1, 401):
        env.step([np.zeros((1, 3))] * 2)
        speeds.append(env._snap.bomb_v[0])
        if k in (1, 50, 188, 400):
            x, v = original_bomb_path(k, mass)
            assert env._snap.bomb_x[0] == pytest.approx(x[-1], abs=1e-8), k
            assert env._snap.bomb_v[0] == pytest.approx(v[-1], abs=1e-8), k
    # it surges: backwards to about -2 m/s and forwards to about 9 m/s within 400 steps
    assert min(speeds) < -1.9 and max(speeds) > 9.0


def test_cheetah_masses_follow_settotalmass_over_the_whole_model():
    """settotalmass="14" scales every density alike: the bomb (density 1e-4, box
    0.2 x 4.6 x 2.6) keeps its ratio to the torso (density 1000: a 1.0 x 0.092 capsule and a
    0.3 x 0.092 head)."""
    torso_volume = sum(
        math.pi * 0.046**2 * length + 4 / 3 * math.pi * 0.046**3 for length in (1.0, 0.3)
    )
    bomb_over_torso = 1e-4 * 0.2 * 4.6 * 2.6 / (1000 * torso_volume)
    single = MujocoVecEnv("halfcheetah_2x3", num_envs=1).model
    assert single.body_mass.sum() == pytest.approx(14.0)
    ratio = single.body_mass[single.body("bomb").id] / single.body_mass[single.body("torso").id]
    assert ratio == pytest.approx(bomb_over_torso, rel=1e-9)
    coupled = MujocoVecEnv("coupled_halfcheetah_2x6", num_envs=1).model
    assert coupled.body_mass.sum() == pytest.approx(14.0)
    bomb = coupled.body_mass[coupled.body("bomb").id]
    for prefix in ("c0_", "c1_"):
        ids = [b for b in range(coupled.nbody) if coupled.body(b).name.startswith(prefix)]
        assert coupled.body_mass[ids].sum() == pytest.approx((14.0 - bomb) / 2)


def test_coupled_halfcheetah_layout_rope_and_bomb_limit():
    env = MujocoVecEnv("coupled_halfcheetah_2x6", num_envs=1)
    env.reset(seed=0)
    m, d = env.model, env.datas[0]
    assert [d.xpos[m.body(p + "torso").id][1] for p in ("c0_", "c1_")] == [-1.0, 1.0]
    assert abs(env._snap.bomb_x[0] + 34.0) <= 0.1  # starts at -34 (reset noise ±0.1)
    rope = m.tendon("coupling").id
    assert m.tendon_limited[rope] and tuple(m.tendon_range[rope]) == (1.5, 3.5)
    assert m.tendon_stiffness[rope] == 0.1 and m.tendon_damping[rope] == 0.0
    bomb = m.joint("bomb_slide").id
    assert tuple(m.jnt_range[bomb]) == (-30.0, 30.0)  # the bomb reaches x = -4 at most
    assert m.dof_armature[m.jnt_dofadr[bomb]] == pytest.approx(0.1)
    assert m.dof_damping[m.jnt_dofadr[bomb]] == pytest.approx(0.2)


def test_bomb_collides_with_the_cheetah():
    """In the original the bomb geom has conaffinity 1, so a cheetah touching it is pushed."""
    env = MujocoVecEnv("halfcheetah_2x3", num_envs=1)
    m = env.model
    bomb, torso = m.geom("bomb").id, m.geom("torso").id
    assert (m.geom_contype[torso] & m.geom_conaffinity[bomb]) or (
        m.geom_contype[bomb] & m.geom_conaffinity[torso]
    )
