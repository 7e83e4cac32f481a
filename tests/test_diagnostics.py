"""Where the cost comes from (simulator/diagnostics.py): the bins, the env's sums over a
rollout, the metrics columns on both transports, and the guard on the simulator's report."""

import math

import numpy as np
import pytest

from bus.checks import SIM_REPORT_FIELDS, report_check
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from simulator.diagnostics import X_BINS, CostAlongX, column_names
from simulator.env import make_env


def test_costs_fall_in_five_metre_bins_by_x():
    part = CostAlongX()
    part.add(np.array([-3.0, 2.0, 7.5, 22.0, 22.0, 80.0]), np.array([1, 0, 1, 1, 0, 1.0]))
    part.ended(np.array([22.0, 80.0]))
    other = CostAlongX()
    other.add(np.array([21.0]), np.array([1.0]))
    cols = CostAlongX.merge([part, other]).columns()
    assert list(cols) == column_names() and len(cols) == 2 * X_BINS + 1
    assert cols["cost_at_x0"] == 1 / 7 and cols["steps_at_x0"] == 2 / 7  # x < 0: first bin
    assert cols["cost_at_x5"] == 1 / 7
    assert cols["cost_at_x20"] == 2 / 7 and cols["steps_at_x20"] == 3 / 7
    assert cols["cost_at_x35plus"] == 1 / 7
    assert cols["cost_at_x10"] == 0 and cols["steps_at_x10"] == 0  # no step there
    bins = [k for k in cols if k.startswith("cost_at_")]
    assert sum(cols[k] for k in bins) == pytest.approx(5 / 7)  # the cost per step
    assert cols["episode_end_x"] == 51.0
    assert CostAlongX.from_message(part.to_message()).columns() == part.columns()
    assert math.isnan(CostAlongX().columns()["episode_end_x"])


def test_the_env_sums_every_step_and_every_episode_end():
    env = make_env("manyagent_ant_6x1", num_envs=3, episode_length=40)
    env.reset(0)
    g = np.random.default_rng(0)
    team_cost, ended = 0.0, 0
    for _ in range(100):
        result = env.step([g.uniform(-1, 1, (3, d)) for d in env.action_dims])
        team_cost += result.costs.mean(0).sum()
        ended += int(result.done.sum())
    part = env.take_diagnostics()
    assert part.steps.sum() == 300 and part.cost.sum() == team_cost
    assert len(part.end_x) == ended >= 6  # every copy ended at least twice
    assert env.take_diagnostics().steps.sum() == 0  # taken: the next rollout starts afresh
    assert make_env("wireless_2x3", num_envs=2).take_diagnostics() is None


def test_the_metrics_carry_the_cost_by_position(tmp_path):
    from tests.cluster_util import cfg

    rows = start_run(cfg("inproc"), tmp_path / "run").run(progress=False)
    assert all(set(column_names()) <= set(r) for r in rows)
    assert RunDir(tmp_path / "run").read_metrics()[0]["episode_end_x"] != ""


def test_the_guard_refuses_a_malformed_cost_by_position():
    check = report_check(SIM_REPORT_FIELDS, X_BINS)
    base = {"iteration": 1, "returns": [1.0], "costs": [[0.0]], "traffic": {}}
    good = CostAlongX().to_message()
    assert check({**base, "diagnostics": [good]}, None) is None
    assert "list of one table" in check({**base, "diagnostics": {"cost": []}}, None)
    short = {**good, "cost": [0.0]}
    assert f"{X_BINS} cost and step bins" in check({**base, "diagnostics": [short]}, None)
    bad = {**good, "end_x": ["far"]}
    assert "lists of numbers" in check({**base, "diagnostics": [bad]}, None)
