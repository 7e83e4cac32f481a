"""The in-process trainer end to end: learning, determinism, resume, run directory, κ,
and bad configs."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from coordinator.config import ConfigError, config_from_toml, load_config
from coordinator.presets import PROFILES
from coordinator.rundir import TIMING_COLUMNS, RunDir
from coordinator.runners import resume_run, start_run

ROOT = Path(__file__).resolve().parents[1]


def deterministic(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def params(runner):
    return np.concatenate([lrn.parameters_vector() for lrn in runner.learners])


def test_learning_beats_a_broken_learner(tmp_path, small_run):
    """scal-mappo-l raises the episode reward above the untrained policy's; with actor lr 0
    (a learner that cannot learn) the same margin is not reached."""

    def rewards(lr, name):  # the paper profile's σ₀, which the margin was set for
        over = {"learner.actor_lr": lr, "learner.entropy_coef": 0.0, "profile": "paper"}
        cfg = small_run(steps=10 * 800, **over)
        rows = start_run(cfg, tmp_path / name).run(progress=False)
        return np.array([r["episode_reward"] for r in rows])

    broken = rewards(0.0, "broken")
    trained = rewards(1e-3, "trained")
    untrained = broken.mean()  # the fixed initial policy, over all its episodes
    margin = 15.0
    assert trained[-3:].mean() > untrained + margin, (trained, broken)
    assert broken[-3:].mean() < untrained + margin


def test_same_seed_same_numbers(tmp_path, small_run):
    a = start_run(small_run(steps=1600), tmp_path / "a")
    b = start_run(small_run(steps=1600), tmp_path / "b")
    ra, rb = a.run(progress=False), b.run(progress=False)
    assert deterministic(ra) == deterministic(rb)
    assert params(a).tobytes() == params(b).tobytes()
    c = start_run(small_run(steps=1600, seed=1), tmp_path / "c")
    c.run(progress=False)
    assert params(c).tobytes() != params(a).tobytes()


def test_resume_continues_exactly(tmp_path):
    common = [
        "--transport",
        "inproc",
        "--task",
        "halfcheetah_2x3",
        "--num-envs",
        "4",
        "--rollout-length",
        "200",
        "--set",
        "episode_length=200",
        "--set",
        "learner.minibatches=4",
        "--no-progress",
    ]
    cli = [sys.executable, "-m", "coordinator.cli", "train"]
    subprocess.run(
        cli + common + ["--steps", "1600", "--run-dir", str(tmp_path / "cut")],
        check=True,
        cwd=ROOT,
        capture_output=True,
    )
    out = subprocess.run(
        cli + ["--resume", str(tmp_path / "cut"), "--steps", "2400", "--no-progress"],
        check=True,
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert "run directory" in out.stdout
    subprocess.run(
        cli + common + ["--steps", "2400", "--run-dir", str(tmp_path / "whole")],
        check=True,
        cwd=ROOT,
        capture_output=True,
    )
    cut, whole = RunDir(tmp_path / "cut"), RunDir(tmp_path / "whole")
    assert len(cut.read_metrics()) == 3
    assert deterministic(cut.read_metrics()) == deterministic(whole.read_metrics())
    a, b = cut.load_checkpoint(), whole.load_checkpoint()
    for la, lb in zip(a["runner"]["learners"], b["runner"]["learners"]):
        for net in ("actor", "critic", "cost_critic"):
            for key in la[net]:
                assert torch.equal(la[net][key], lb[net][key]), (net, key)
        assert la["lagrange"] == lb["lagrange"]


def test_run_directory_contents(tmp_path, small_run):
    runner = start_run(small_run(steps=800), tmp_path / "run")
    runner.run(progress=False)
    run = tmp_path / "run"
    for name in ("config.toml", "metrics.csv", "checkpoint.pt", "curves.png", "logs/trainer.log"):
        assert (run / name).is_file(), name
    assert list((run / "tb").glob("events.out.tfevents.*"))
    with (run / "metrics.csv").open() as f:
        header = next(csv.reader(f))
    for col in (
        "episode_reward",
        "episode_cost.0",
        "lambda.1",
        "actor_loss.0",
        "critic_loss.1",
        "cost_critic_loss.0",
        "kl.0",
        "entropy.1",
        "env_steps_per_s",
        # where the cost comes from: λ in and out, A_c's spread, the critics' clipped share
        "lambda_before.0",
        "cost_advantage_std.1",
        "critic_clip_fraction.0",
        "cost_critic_clip_fraction.1",
    ):
        assert col in header, col
    for row in runner.run_dir.read_metrics():
        assert 0 <= float(row["cost_critic_clip_fraction.0"]) <= 1
        assert float(row["cost_advantage_std.0"]) >= 0
        # the process's CPU over the iteration, every thread of it
        assert float(row["cpu_s"]) > 0
    ckpt = runner.run_dir.load_checkpoint()
    learner = ckpt["runner"]["learners"][0]
    for key in (
        "actor",
        "actor_opt",
        "critic_opt",
        "lagrange",
        "value_norm",
        "generator",
        "np_rng",
    ):
        assert key in learner, key
    assert {"iteration", "order_rng", "runner"} <= set(ckpt) and "envs" in ckpt["runner"]
    # the saved config reproduces the run's config
    assert load_config(run / "config.toml") == runner.cfg


def test_kappa_sets_input_sizes(tmp_path, small_run):
    cfg = small_run(task="manyagent_ant_6x1", rollout_length=10, steps=40, kappa=1)
    runner = start_run(cfg, tmp_path / "k1")
    dims = runner.envs[0].state_dims
    for i, lrn in enumerate(runner.learners):
        hood = [j for j in (i - 1, i, i + 1) if 0 <= j < 6]
        assert lrn.obs_dim == sum(dims[j] for j in hood)
    mappo = start_run(
        small_run(task="manyagent_ant_6x1", rollout_length=10, steps=40, preset="mappo-l"),
        tmp_path / "mappo",
    )
    assert mappo.kappa == 5
    assert all(lrn.obs_dim == sum(dims) for lrn in mappo.learners)
    ippo = start_run(
        small_run(task="manyagent_ant_6x1", rollout_length=10, steps=40, preset="ippo"),
        tmp_path / "ippo",
    )
    assert [lrn.obs_dim for lrn in ippo.learners] == dims


@pytest.mark.parametrize(
    "over,match",
    [
        ({"preset": "mapo"}, "unknown preset 'mapo'; choose one of scal-mappo-l"),
        ({"kappa": -1}, "kappa must be >= 0"),
        ({"preset": "mappo-l", "kappa": 2}, "preset mappo-l fixes kappa"),
        ({"steps": 1000}, r"not a multiple of the rollout .* use e.g. 800"),
        ({"task": "ant_9x9"}, "ant has configs"),
        ({"learner.actor_lr": "fast"}, "learner.actor_lr must be a float"),
        ({"learner.lagrange.rule": "magic"}, "lagrange.rule 'magic' is unknown"),
        ({"learner.lagrange.episode_cost": "some"}, "episode_cost 'some' is unknown"),
        ({"learner.lagrange.speed": 1.0}, "unknown setting learner.lagrange.'speed'"),
        ({"learner.lagrangian": False}, "unknown setting learner.'lagrangian'"),
        ({"preset": "mappo-l", "learner.update": "ppo"}, "preset mappo-l runs update rule"),
        ({"nonsense": 1}, "unknown setting 'nonsense'"),
    ],
)
def test_bad_config_is_a_clear_error(over, match, small_run):
    with pytest.raises(Exception, match=match):
        small_run(**over)


def test_resume_errors_and_no_overwrite(tmp_path, small_run):
    with pytest.raises(ConfigError, match="cannot resume .*no config.toml"):
        resume_run(tmp_path / "missing")
    run = tmp_path / "run"
    start_run(small_run(steps=800), run).run(progress=False)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(ConfigError, match="already holds files; continue it with"):
        start_run(small_run(steps=800), run)
    assert before == {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "coordinator.cli",
            "train",
            "--resume",
            str(run),
            "--task",
            "ant_2x4",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "drop --task" in out.stderr


def test_cli_progress_bar_and_summary(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "coordinator.cli",
            "train",
            "--transport",
            "inproc",
            "--task",
            "halfcheetah_2x3",
            "--num-envs",
            "2",
            "--rollout-length",
            "50",
            "--steps",
            "200",
            "--set",
            "learner.minibatches=2",
            "--run-dir",
            str(tmp_path / "r"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "step/s" in out.stderr and "reward=" in out.stderr and "cost=" in out.stderr
    assert "curves" in out.stdout


def test_tight_cost_limit_lagrangian_keeps_cost_down(tmp_path):
    """bench/safety.py's comparison at seed 0: with a tight limit, λ grows and the episode
    cost ends well below the same run without the Lagrangian."""
    from bench.safety import compare

    r = compare(seed=0, root=tmp_path)
    lam_free, lam_safe = np.array(r["without"]["lambda"]), np.array(r["with"]["lambda"])
    assert (lam_free == lam_free[0]).all()  # no Lagrangian: λ never moves
    assert lam_safe[-1] > 4 * lam_safe[0] and lam_safe[-1] > lam_safe[len(lam_safe) // 2]
    assert r["final_cost_with"] < 0.5 * r["final_cost_without"], r


def test_config_records_the_update_rule_that_ran(tmp_path, small_run):
    happo = small_run(preset="happo")
    assert happo.learner.update == "ppo" and 'update = "ppo"' in happo.to_toml()
    assert small_run(preset="mappo-l").learner.update == "ppo-lag"
    assert config_from_toml(happo.to_toml()) == happo


def test_resume_refuses_a_new_transport_and_takes_a_new_endpoint(tmp_path, small_run):
    run = tmp_path / "run"
    start_run(small_run(steps=800), run).run(progress=False)
    out = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "train", "--resume", str(run)]
        + ["--transport", "zenoh"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2 and "drop --transport" in out.stderr
    assert "only --steps and --endpoint may change" in out.stderr
    resumed = resume_run(run, 1600, endpoint="tcp/127.0.0.1:7999")
    assert resumed.cfg.endpoint == "tcp/127.0.0.1:7999" and resumed.cfg.steps == 1600


def test_profiles_set_the_learner_beneath_file_and_flags(monkeypatch, small_run):
    default, paper = small_run(), small_run(profile="paper")
    assert default.profile == "default" and default.learner.lagrange.rule == "pid"
    assert (default.learner.lagrange.ki, default.learner.lagrange.fall_scale) == (0.1, 0.25)
    assert default.learner.lagrange.episode_cost == "window"
    assert paper.learner.lagrange.rule == "mappo-l" and paper.learner.lagrange.lr == 1e-7
    assert paper.learner.actor_lr == 9e-5 and default.learner.actor_lr == 5e-4
    assert (paper.learner.std_y_coef, default.learner.std_y_coef) == (0.5, 0.3)
    # a rule's own settings follow the rule chosen: adam gets its step, not pid's clip
    made = small_run(**{"learner.lagrange.rule": "adam"})
    adam = made.learner.lagrange
    assert (adam.rule, adam.lr, adam.episode_cost) == ("adam", 0.14, "window")
    assert (adam.error_clip, adam.fall_scale, adam.ki) == (0.0, 1.0, 0.01)
    # a run directory written before fall_scale existed loads as it ran
    text = made.to_toml().replace("fall_scale = 1.0\n", "")
    assert "fall_scale" not in text
    assert config_from_toml(text).learner.lagrange == made.learner.lagrange
    # a profile sets run settings too, beneath what is given
    bare = {"transport": "inproc", "task": "halfcheetah_2x3"}
    minibatches = [load_config(None, {**bare, "profile": p}).learner.minibatches for p in PROFILES]
    assert minibatches == [40, 16]  # paper, default
    assert load_config(None, bare).rollout_length == 1000  # the default profile's
    monkeypatch.setitem(PROFILES, "short", {"rollout_length": 250})
    assert load_config(None, {**bare, "profile": "short"}).rollout_length == 250
    assert small_run(profile="short").rollout_length == 200  # given: the profile's stays beneath
    assert config_from_toml(default.to_toml()) == default
    assert config_from_toml(paper.to_toml()) == paper
    with pytest.raises(ConfigError, match="unknown profile 'fast'; choose one of paper, default"):
        small_run(profile="fast")
