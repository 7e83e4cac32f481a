"""Saute (simulator/saute.py): the budget each copy carries, the reward once it is spent,
its checkpoint, and the option on both transports with the same numbers; Simmer's schedule
of that budget likewise."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from coordinator.config import ConfigError
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from simulator.env import make_env
from simulator.saute import BudgetController, SauteEnv, SauteSpec, SimmerSpec, control_budgets
from tests.cluster_util import cfg, deterministic

TASK, B = "halfcheetah_2x3", 3


def _actions(env, g):
    return [g.uniform(-1, 1, (B, space.dim)).astype(np.float32) for space in env.action_spaces]


def test_the_budget_falls_with_the_cost_and_the_reward_turns_unsafe():
    """z starts at 1, falls by c / b and grows by 1 / γ_s each step; the learners' reward is
    the task's while z > 0 and −1 after; the episode's return and costs stay the task's,
    and z restarts with the next episode."""
    spec = SauteSpec(cost_limit=5.0, episode_length=60, gamma=0.99, unsafe_reward=-1.0)
    raw = make_env(TASK, B, episode_length=60)
    saute = SauteEnv(make_env(TASK, B, episode_length=60), spec)
    assert saute.state_dims == [d + 1 for d in raw.state_dims]
    s_raw, s_saute = raw.reset(3), saute.reset(3)
    for a, b in zip(s_raw, s_saute):
        assert np.array_equal(b[:, :-1], a) and np.all(b[:, -1] == 1)
    g = np.random.default_rng(0)
    z, spent, ended = np.ones(B), False, False
    for _ in range(130):
        actions = _actions(raw, g)
        r, s = raw.step(actions), saute.step(actions)
        z = (z - r.costs.mean(0) / spec.budget) / spec.gamma
        want = np.where(z > 0, r.reward, -1.0)
        np.testing.assert_array_equal(s.reward, want)
        np.testing.assert_array_equal(s.episode_return, r.episode_return)
        np.testing.assert_array_equal(s.costs, r.costs)
        for fa, fb in zip(r.final_states, s.final_states):
            np.testing.assert_array_equal(fb[:, :-1], fa)
            np.testing.assert_allclose(fb[:, -1], z.astype(np.float32))
        spent |= bool((z <= 0).any())
        ended |= bool(r.done.any())
        z = np.where(r.done, 1.0, z)
        for a, b in zip(r.states, s.states):
            np.testing.assert_array_equal(b[:, :-1], a)
            np.testing.assert_allclose(b[:, -1], z.astype(np.float32))
    assert spent and ended  # the test saw a spent budget and a restart


def test_the_budget_is_checkpointed_with_the_env():
    spec = SauteSpec(cost_limit=3.0, episode_length=50)
    a = SauteEnv(make_env(TASK, B, episode_length=50), spec)
    b = SauteEnv(make_env(TASK, B, episode_length=50), spec)
    a.reset(1)
    g = np.random.default_rng(2)
    for _ in range(20):
        a.step(_actions(a, g))
    b.load_state(a.get_state())
    for _ in range(40):
        actions = _actions(a, g)
        ra, rb = a.step(actions), b.step(actions)
        np.testing.assert_array_equal(ra.reward, rb.reward)
        for x, y in zip(ra.states, rb.states):
            np.testing.assert_array_equal(x, y)
    plain = make_env(TASK, B, episode_length=50)
    plain.reset(1)
    with pytest.raises(ValueError, match="no Saute budget"):
        b.load_state(plain.get_state())


def test_budget_is_the_discounted_limit():
    assert SauteSpec(25.0, 1000, gamma=1.0).budget == 25.0
    g = 0.999
    assert SauteSpec(25.0, 1000, gamma=g).budget == pytest.approx(
        25.0 * (1 - g**1000) / (1 - g) / 1000
    )


@pytest.mark.cluster
def test_saute_runs_the_same_on_both_transports(tmp_path):
    """The budget lives in the simulator's states and rewards: the cluster's nodes see it in
    their κ-hop inputs, and the run's numbers equal the in-process trainer's bit for bit."""
    over = {"saute": True, "learner.cost_limit": 2.0}
    start_run(cfg("zenoh", **over), tmp_path / "zenoh").run(progress=False)
    start_run(cfg("inproc", **over), tmp_path / "inproc").run(progress=False)
    z, i = RunDir(tmp_path / "zenoh"), RunDir(tmp_path / "inproc")
    assert deterministic(z.read_metrics()) == deterministic(i.read_metrics())
    learners = i.load_checkpoint()["runner"]["learners"]
    plain = start_run(cfg("inproc"), tmp_path / "plain")
    for agent, ref in enumerate(learners):
        got = torch.load(tmp_path / "zenoh" / "nodes" / f"agent_{agent}.pt", weights_only=False)
        for k in ref["actor"]:
            assert torch.equal(got["actor"][k], ref["actor"][k]), (agent, k)
        # one input column more per agent in the neighbourhood
        width = ref["actor"]["mean.0.weight"].shape[0]
        assert width == plain.topology.input_dim(agent) + len(plain.neighbourhoods[agent])


def test_simmer_steps_the_budget_by_omnisafes_pid():
    """Three steps written out: the error d_k − J_c smoothed by polyak, the integral the sum
    of the smoothed errors, the derivative the last step's clipping, the step within ±1,
    J_c the mean over the window's episodes (γ_s = 1: no discounting of units)."""
    simmer = SimmerSpec(start=10.0, kp=0.1, ki=0.01, kd=0.5, polyak=0.5, window=3)
    c = BudgetController(SauteSpec(25.0, 1000, gamma=1.0, simmer=simmer))
    assert c.budget == 10.0 and c.fraction == 0.4
    c.step([20.0, 30.0])
    e1 = 0.5 * (10.0 - 25.0)
    raw1 = 0.1 * e1 + 0.01 * e1
    assert c.budget == pytest.approx(10.0 + raw1)
    c.step([40.0])  # the window: 20, 30, 40
    b1 = 10.0 + raw1
    e2 = 0.5 * e1 + 0.5 * (b1 - 30.0)
    raw2 = 0.1 * e2 + 0.01 * (e1 + e2) + 0.5 * (raw1 - raw1)
    assert raw2 < -1 and c.budget == pytest.approx(b1 - 1.0)  # the step clipped to −1
    c.step([])  # no episode ended: the window's J_c again
    b2 = b1 - 1.0
    e3 = 0.5 * e2 + 0.5 * (b2 - 30.0)
    raw3 = 0.1 * e3 + 0.01 * (e1 + e2 + e3) + 0.5 * (-1.0 - raw2)
    assert c.budget == pytest.approx(b2 + max(raw3, -1.0))


def test_simmer_keeps_the_budget_within_the_limit():
    simmer = SimmerSpec(start=5.0, kp=1.0, polyak=0.0)
    up = BudgetController(SauteSpec(25.0, 1000, simmer=simmer))
    for _ in range(30):
        up.step([0.0] * 4)
    assert up.budget == pytest.approx(up.upper) and up.fraction == pytest.approx(1.0)
    down = BudgetController(SauteSpec(25.0, 1000, simmer=simmer))
    for _ in range(30):
        down.step([500.0])
    assert 0 < down.budget <= 1e-6


def test_simmer_starts_each_episode_at_the_scheduled_budget_and_checkpoints_it():
    """z starts at d_k / d; after a rollout without cost the controller raises d_k and the
    next episodes start higher; the schedule travels in the env's state."""
    simmer = SimmerSpec(start=2.5, kp=1.0, polyak=0.0)
    spec = SauteSpec(cost_limit=5.0, episode_length=50, gamma=1.0, simmer=simmer)
    env = SauteEnv(make_env(TASK, B, episode_length=50), spec)
    assert np.all(env.reset(1)[0][:, -1] == 0.5)
    g = np.random.default_rng(0)
    for _ in range(50):
        result = env.step(_actions(env, g))
    assert result.done.all()
    steps = [control_budgets([env], [[0.0] * B] * env.n_agents) for _ in range(3)]
    assert steps == [{"simmer_budget": b} for b in (3.5, 4.5, 5.0)]  # steps of at most 1
    copy = SauteEnv(make_env(TASK, B, episode_length=50), spec)
    copy.load_state(env.get_state())
    for e in (env, copy):
        assert e.controller.budget == 5.0 and e.start == 1.0
        assert np.all(e.step(_actions(e, np.random.default_rng(1))).final_states[0][:, -1] > 0)
    plain = SauteEnv(make_env(TASK, B, episode_length=50), replace(spec, simmer=None))
    with pytest.raises(ValueError, match="differ in Simmer's budget schedule"):
        plain.load_state(env.get_state())


@pytest.mark.cluster
def test_simmer_runs_the_same_on_both_transports(tmp_path):
    """The schedule steps in the simulator process and in the in-process trainer at each
    rollout's end: the same budgets, the same metrics bit for bit."""
    over = {"simmer": True, "simmer_start": 1.0, "simmer_kp": 0.5, "learner.cost_limit": 2.0}
    over["steps"] = 2400
    start_run(cfg("zenoh", **over), tmp_path / "zenoh").run(progress=False)
    start_run(cfg("inproc", **over), tmp_path / "inproc").run(progress=False)
    rows = RunDir(tmp_path / "inproc").read_metrics()
    assert deterministic(RunDir(tmp_path / "zenoh").read_metrics()) == deterministic(rows)
    budgets = [float(r["simmer_budget"]) for r in rows]
    assert len(set(budgets)) > 1 and all(0 < b <= 2.0 for b in budgets)


@pytest.mark.parametrize(
    "over, match",
    [
        ({"saute": True, "saute_gamma": 0.0}, "saute_gamma must lie in"),
        ({"saute": True, "learner.cost_limit": 0.0}, "saute spends a budget"),
        ({"simmer": True, "simmer_start": 30.0}, "simmer_start must lie in"),
        ({"simmer": True, "simmer_polyak": 1.0}, "simmer_polyak must lie in"),
        ({"simmer": True, "simmer_window": 0}, "simmer_window must be >= 1"),
        ({"simmer": True, "simmer_window": 10.5}, "simmer_window must be a whole number"),
        ({"simmer": True, "simmer_start": "x"}, "simmer_start must be a number"),
    ],
)
def test_bad_saute_settings_are_clear_errors(over, match):
    with pytest.raises(ConfigError, match=match):
        cfg("inproc", **over)
