"""The learning math against hand-computed values."""

import numpy as np
import pytest
import torch

from node.agent.gae import RunningNorm, gae
from node.rules.lagrange import LAGRANGE_RULES, AdamLambda, Lagrangian, MappoLLambda, PidLambda
from node.rules.update import clipped_surrogate, compound_factor


def test_gae_with_a_terminal_in_the_middle():
    gamma, lam = 0.9, 0.8
    r = np.array([[1.0], [2.0], [3.0], [4.0]])
    v = np.array([[0.5], [1.0], [1.5], [2.0]])
    # episode ends (terminated) at t = 1; next_values[1] is the final state's value, unused
    nxt = np.array([[1.0], [9.9], [2.0], [2.5]])
    term = np.array([[0.0], [1.0], [0.0], [0.0]])
    adv, ret = gae(r, v, nxt, term, term, gamma, lam)
    d3 = 4 + 0.9 * 2.5 - 2.0  # 4.25
    d2 = 3 + 0.9 * 2.0 - 1.5  # 3.3
    d1 = 2 - 1.0  # terminal: no bootstrap
    d0 = 1 + 0.9 * 1.0 - 0.5  # 1.4
    a3 = d3
    a2 = d2 + 0.72 * a3
    a1 = d1  # the recursion is cut at the terminal
    a0 = d0 + 0.72 * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2, a3])
    np.testing.assert_allclose(ret, adv + v)


def test_gae_bootstraps_a_truncation_from_the_final_state():
    r, v = np.array([[1.0], [1.0]]), np.array([[0.0], [0.0]])
    nxt = np.array([[0.0], [5.0]])  # value of the truncated episode's final state
    adv, _ = gae(r, v, nxt, np.zeros((2, 1)), np.array([[0.0], [1.0]]), 0.5, 1.0)
    np.testing.assert_allclose(adv[:, 0], [1 + 0.5 * (1 + 0.5 * 5), 1 + 0.5 * 5])


def test_factor_compounds_over_a_three_agent_order():
    r1, r2, r3 = np.array([1.1, 0.9]), np.array([1.2, 0.5]), np.array([0.8, 2.0])
    assert compound_factor([]) is None
    np.testing.assert_allclose(compound_factor([r1]), r1)
    np.testing.assert_allclose(compound_factor([r1, r2]), [1.32, 0.45])
    np.testing.assert_allclose(compound_factor([r1, r2, r3]), [1.056, 0.9])


def test_clipped_surrogate():
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.7])
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    factor = torch.tensor([1.0, 2.0, 1.0, 0.5])
    out = clipped_surrogate(ratio, adv, factor, clip=0.2)
    # min(r A, clip(r) A): [min(1.5, 1.2), min(0.5, 0.8), min(-1.1, -1.1), min(-0.7, -0.8)]
    np.testing.assert_allclose(out.numpy(), [1.2, 2 * 0.5, -1.1, 0.5 * -0.8], rtol=1e-6)


def test_lambda_rises_above_the_limit_and_falls_to_zero_below_it():
    lag = MappoLLambda(value=0.78, lr=0.5, gamma=0.99)
    values = []
    for _ in range(20):
        lag.minibatch_step(episode_cost=50.0, limit=25.0, ratio_cost_adv=0.0)
        values.append(lag.value)
    assert values[0] == pytest.approx(0.78 + 0.5 * 0.01 * 25)
    assert all(b > a for a, b in zip(values, values[1:]))
    for _ in range(200):
        lag.minibatch_step(episode_cost=0.0, limit=25.0, ratio_cost_adv=0.0)
    assert lag.value == 0.0


def test_pid_lagrangian_on_the_error_normalised_by_the_limit():
    lag = PidLambda(value=0.0, kp=0.5, ki=0.1, kd=0.0, max_value=100.0)
    lag.iteration_step(episode_cost=30.0, limit=20.0)  # e = 10 / 20 = 0.5
    assert lag.value == pytest.approx(0.5 * 0.5 + 0.1 * 0.5)
    lag.iteration_step(episode_cost=30.0, limit=20.0)
    assert lag.value == pytest.approx(0.5 * 0.5 + 0.1 * 1.0)
    for _ in range(5):
        lag.iteration_step(episode_cost=0.0, limit=20.0)  # e = -1: the integral stops at 0
    assert lag.value == 0.0 and lag.integral == 0.0
    lag.minibatch_step(100.0, 0.0, 1.0)  # the PID rule ignores minibatch steps
    assert lag.value == 0.0
    # far over the limit for long: λ stops at λ_max and the integral at λ_max / K_i, so
    # it unwinds as soon as the cost is back under the limit
    for _ in range(1000):
        lag.iteration_step(episode_cost=400.0, limit=20.0)
    assert lag.value == 100.0 and lag.integral == pytest.approx(100.0 / 0.1)
    lag.iteration_step(episode_cost=0.0, limit=20.0)
    assert lag.value < 100.0
    zero_limit = PidLambda(value=0.0, kp=1.0, ki=0.0, kd=0.0)
    zero_limit.iteration_step(episode_cost=3.0, limit=0.0)  # normalised by max(d, 1)
    assert zero_limit.value == pytest.approx(3.0)


def test_pid_integral_starts_at_zero_so_its_first_step_sets_lambda_whatever_lambda0():
    lag = PidLambda(value=0.78, kp=0.0, ki=0.1, kd=0.0, error_clip=1.0)
    assert lag.value == 0.78
    lag.iteration_step(episode_cost=600.0, limit=25.0)  # e clipped to 1; before update 1
    assert lag.value == pytest.approx(0.1) and lag.integral == 1.0


def test_adam_lagrangian_rises_over_the_limit_and_falls_under_it():
    """One Adam step on −λ·(J_c − d) per iteration: the first step has size lr (Adam's
    bias-corrected m/√v is ±1), and λ stays in [0, λ_max]."""
    lag = AdamLambda(value=0.78, lr=0.035, max_value=2.0)
    lag.iteration_step(episode_cost=50.0, limit=25.0)
    assert lag.value == pytest.approx(0.78 + 0.035, abs=1e-9)
    for _ in range(200):
        lag.iteration_step(episode_cost=50.0, limit=25.0)
    assert lag.value == 2.0
    for _ in range(400):
        lag.iteration_step(episode_cost=0.0, limit=25.0)
    assert lag.value == 0.0
    lag.minibatch_step(100.0, 0.0, 1.0)  # only per iteration
    assert lag.value == 0.0
    restored = AdamLambda(lr=0.035)
    restored.load_state_dict(lag.state_dict())
    assert restored.state_dict() == lag.state_dict()


def test_running_norm_matches_numpy():
    norm = RunningNorm()
    data = np.random.default_rng(0).normal(3.0, 2.0, 3000)
    for chunk in np.split(data, 3):
        norm.update(chunk)
    assert norm.mean == pytest.approx(data.mean(), rel=1e-3)
    assert norm.std == pytest.approx(data.std(), rel=1e-3)
    np.testing.assert_allclose(norm.denormalize(norm.normalize(data)), data)


def _lambda_after_phases(lag: Lagrangian, phases: list[tuple[float, int]]) -> list:
    """λ after each phase of (J_c, iterations) against d = 25, from its start."""
    seen = [lag.value]
    for cost, iterations in phases:
        for _ in range(iterations):
            lag.iteration_step(episode_cost=cost, limit=25.0)
        seen.append(lag.value)
    return seen


def test_a_clipped_error_keeps_a_late_small_excess_moving_lambda():
    """A run's shape: 30 iterations 24·d over the limit, 100 just under it, then 50 at
    0.12·d over. On the raw error Adam's second moment still holds the start and λ creeps
    at about 1% of α_λ per iteration; with the error in units of d clipped to ±1 it moves
    at over a tenth of α_λ, and the start's steps are the same full α_λ either way."""
    moved, start = {}, {}
    for clip in (0.0, 1.0):
        lag = AdamLambda(value=0.0, lr=0.14, error_clip=clip, max_value=1e9)
        _, start[clip], before, after = _lambda_after_phases(
            lag, [(625.0, 30), (20.0, 100), (28.0, 50)]
        )
        moved[clip] = (after - before) / 50
    assert start[0.0] == pytest.approx(start[1.0], rel=1e-6)
    assert moved[0.0] < 0.02 * 0.14
    assert moved[1.0] > 0.1 * 0.14


def test_fall_scale_slows_lambdas_fall_and_leaves_its_rise():
    """30 iterations 24·d over the limit, then 40 at J_c = 0: with fall_scale 0.25 λ rises
    as before and falls by under half as much (a quarter for pid; Adam's momentum from the
    rise lasts longer against the smaller errors)."""
    for rule, extra in (("adam", {"lr": 0.14, "error_clip": 1.0}), ("pid", {"kp": 0.0, "ki": 0.1})):
        rise, fall = {}, {}
        for scale in (1.0, 0.25):
            lag = LAGRANGE_RULES[rule](value=0.0, fall_scale=scale, max_value=1e9, **extra)
            start, top, end = _lambda_after_phases(lag, [(625.0, 30), (0.0, 40)])
            rise[scale], fall[scale] = top - start, top - end
        assert rise[0.25] == pytest.approx(rise[1.0], rel=1e-9), rule
        assert 0 < fall[0.25] < 0.5 * fall[1.0], (rule, fall)


def test_each_lambda_rule_is_one_class_built_from_its_own_fields():
    from node.agent.config import LagrangeConfig
    from node.rules.lagrange import make_lagrangian

    cfg = LagrangeConfig(rule="pid", init=0.3, kp=0.7, ki=0.2, max=9.0, lr=5.0)
    pid = make_lagrangian(cfg, gamma=0.9)
    assert type(pid) is PidLambda and pid.adaptive
    assert (pid.value, pid.kp, pid.ki, pid.max_value) == (0.3, 0.7, 0.2, 9.0)
    assert not hasattr(pid, "lr") and set(pid.state_dict()) == {"value", "integral", "prev_error"}
    adam = make_lagrangian(LagrangeConfig(rule="adam", lr=0.05), gamma=0.9)
    assert type(adam) is AdamLambda and adam.lr == 0.05
    paper = make_lagrangian(LagrangeConfig(), gamma=0.9)
    assert type(paper) is MappoLLambda and not paper.adaptive and paper.gamma == 0.9
    assert sorted(LAGRANGE_RULES) == ["adam", "mappo-l", "pid"]
    with pytest.raises(ValueError, match="learner.lagrange.rule 'ppo' is unknown"):
        LagrangeConfig(rule="ppo").validate()
    # a checkpoint of another rule's fields loads what this rule has
    pid.load_state_dict({"value": 2.0, "integral": 3.0, "adam_t": 7})
    assert (pid.value, pid.integral, pid.prev_error) == (2.0, 3.0, 0.0)
