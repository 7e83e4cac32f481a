"""`safehop eval` and `safehop plot` on real trained runs: decentralised policies on fresh
episodes with 95% intervals, an offscreen video where a GL backend exists, and overlaid
curves of several runs."""

import json
import shutil
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from coordinator.cli import main
from coordinator.config import ConfigError, load_config
from coordinator.evaluate import GL_HELP, _act, evaluate, load_policies
from coordinator.plots import plot_runs
from coordinator.runners import resume_run, start_run
from simulator.env import MujocoVecEnv
from simulator.tasks import TASK_VERSION
from tests.cluster_util import cfg


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    over = {
        "task": "manyagent_ant_3x2",
        "kappa": 1,
        "rollout_length": 100,
        "steps": 800,
        "episode_length": 100,
    }
    start_run(cfg("inproc", **over), root / "k1").run(progress=False)
    start_run(cfg("inproc", **{**over, "kappa": 2}), root / "k2").run(progress=False)
    return root


def test_eval_reports_reward_and_cost_with_intervals_reproducibly(trained, capsys):
    first = evaluate(trained / "k1", episodes=6, num_envs=3)
    assert first["episodes"] == 6 and first["policy"] == "mean action"
    for stat in ("reward", "cost"):
        lo, hi = first[stat]["ci95"]
        assert lo <= first[stat]["mean"] <= hi
    assert len(first["cost_per_agent"]) == 3
    assert evaluate(trained / "k1", episodes=6, num_envs=3) == first
    assert evaluate(trained / "k1", episodes=6, num_envs=3, seed=1) != first
    assert main(["eval", str(trained / "k1"), "--episodes", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 3


def test_each_agent_acts_on_its_kappa_hop_input_only(trained):
    pol = load_policies(trained / "k1")  # 3 agents in a line, kappa 1: N_0 = {0, 1}
    assert pol.hoods[0] == (0, 1)
    states = MujocoVecEnv("manyagent_ant_3x2", num_envs=2).reset(0)
    before = _act(pol, states, False, torch.Generator())
    states[2] = states[2] + 5.0  # agent 2 is two hops from agent 0
    after = _act(pol, states, False, torch.Generator())
    assert np.array_equal(before[0], after[0]) and not np.array_equal(before[1], after[1])


def test_eval_renders_a_video_offscreen(trained, tmp_path):
    out = tmp_path / "policy.mp4"
    try:
        evaluate(trained / "k1", episodes=1, num_envs=1, video=out, video_steps=6)
    except RuntimeError as err:
        assert GL_HELP in str(err)
        print(f"SKIPPED: {err}", file=sys.stderr)
        pytest.skip(f"no GL backend here: {err}")
    frames = list(iio.imiter(out))
    assert len(frames) == 6 and frames[0].ndim == 3
    assert frames[0].std() > 1.0  # a picture, not a blank frame


def test_plot_overlays_runs(trained, tmp_path, capsys):
    assert main(["plot", str(trained / "k1"), str(trained / "k2"), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "runs_curves.png").stat().st_size > 10_000
    assert "runs_curves.png" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="not a run directory"):
        plot_runs([tmp_path], tmp_path)


def test_run_of_an_older_task_version_evaluates_with_a_note_and_refuses_to_resume(
    trained, tmp_path, capsys
):
    """A run made before task versions were recorded (version 1) still loads for eval, which
    says so; resuming it would continue other physics, so it is refused naming both versions."""
    old = tmp_path / "old"
    shutil.copytree(trained / "k1", old)
    config = old / "config.toml"
    assert f"task_version = {TASK_VERSION}" in config.read_text()
    config.write_text(config.read_text().replace(f"task_version = {TASK_VERSION}\n", ""))
    result = evaluate(old, episodes=2, num_envs=2)
    assert result["trained_on_task_version"] == 1
    assert result["evaluated_on_task_version"] == TASK_VERSION
    assert main(["eval", str(old), "--episodes", "2"]) == 0
    note = f"trained on task version 1, evaluated on version {TASK_VERSION}"
    assert note in capsys.readouterr().out
    with pytest.raises(ConfigError, match="made with task version 1 and the tasks are now "):
        resume_run(old, 1600)
    match = f"task_version 1 is not this safehop's task version {TASK_VERSION}"
    with pytest.raises(ConfigError, match=match):
        load_config(config, {"task_version": 1})
