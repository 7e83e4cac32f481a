"""primal-dual-ac (node/networked/primal_dual.py): the occupancy, utility and dual against
hand-computed values, the κ-hop mean score over real neighbours only, the peer messages'
checks, and a run over the bus (access control on) that equals the in-process run, with its
traffic exactly the model's and a resume that continues the same numbers."""

import numpy as np
import pytest
import torch

from bus.checks import peer_check
from bus.keys import KeySpace
from bus.schema import Header
from coordinator.config import ConfigError, load_config
from coordinator.rundir import RunDir
from coordinator.runners import resume_run, start_run
from coordinator.traffic import traffic_report
from node.agent.learner import make_learner
from node.networked.primal_dual import dual_multiplier, occupancy, utility
from tests.cluster_util import cfg, deterministic

GAMMA, STEPS = 0.7, 12
PHASE = np.arange(STEPS)
WEIGHT = (1 - GAMMA**STEPS) / (1 - GAMMA)  # Σ_t γ^t over an episode


def run_cfg(transport, **over):
    base = {
        "task": "wireless_2x3",
        "preset": "primal-dual-ac",
        "kappa": 1,
        "episode_length": None,
        "rollout_length": 12,
        "learner.minibatches": 1,
        "steps": 4 * 12 * 3,
    }
    return cfg(transport, **{**base, **over})


def test_a_uniform_and_a_fixed_sender_have_the_reference_s_utilities():
    # five episodes of each action, in turn: the uniform policy's occupancy, exactly
    actions = np.repeat(np.arange(5), STEPS)
    occ = occupancy(actions, np.tile(PHASE, 5), GAMMA, 5, episodes=5)
    assert occ == pytest.approx([WEIGHT / 5] * 5)
    occ[0] = 0.0
    uniform = utility(occ, GAMMA)
    assert uniform == pytest.approx(0.5 * 0.09 * 4 * (WEIGHT / 5) ** 2) and 0.07 < uniform < 0.08
    fixed = occupancy(np.full(STEPS, 3), PHASE, GAMMA, 5, episodes=1)
    assert utility(fixed, GAMMA) == pytest.approx(0.5 * 0.09 * WEIGHT**2)  # about 0.49
    assert dual_multiplier(uniform, 0.2, 100.0) == pytest.approx(100 * (0.2 - uniform))
    assert dual_multiplier(0.49, 0.2, 100.0) == 0.0


def test_the_score_is_the_mean_over_the_real_neighbours_only():
    run = run_cfg("inproc", task="wireless_5x5", num_envs=2)
    topology = run.topology()
    corner = make_learner(run, topology, 0)
    assert corner.neighbours == (0, 1, 5, 6)  # no padding of off-grid cells
    rng = np.random.default_rng(0)
    obs = rng.random((12, 2, corner.obs_dim)).astype(np.float32)
    for t in range(12):
        act, logp = corner.act(obs[t])
        corner.record(obs[t], act, logp, np.zeros(2), np.zeros(2), 0, np.zeros(2), obs[t])
    corner.prepare(obs[-1])
    values = {0: 1.0, 1: 2.0, 5: 4.0, 6: 9.0}
    scores = {j: np.full(24, v) for j, v in values.items()}
    taken = torch.from_numpy(corner.own_actions()).unsqueeze(-1)
    with torch.no_grad():
        logp = corner.actor.log_prob(corner._data["obs"], taken).mean()
    stats = corner.update_actor_scores(scores, progress=1.0)  # past the blend: the κ-hop mean
    assert stats["actor_loss"] == pytest.approx(-4.0 * float(logp), rel=1e-5)  # (1+2+4+9)/4
    start = corner.update_actor_scores(scores, progress=0.0)  # the start: its own term only
    assert start["own_weight"] == 1.0


def test_peer_messages_are_checked_against_the_run():
    check = peer_check(samples=4, n_actions=5, last_iteration=10, phases=("actions", "scores"))
    header = Header(0, "node/1", 0, 0)
    ok = {"iteration": 1, "phase": "actions", "data": np.array([0, 4, 2, 1])}
    assert check(ok, header) is None
    assert "0..4" in check({**ok, "data": np.array([0, 5, 2, 1])}, header)
    assert "4 samples" in check({**ok, "data": np.array([0, 1])}, header)
    assert "phase" in check({**ok, "phase": "gossip"}, header)
    assert "outside" in check({**ok, "iteration": 11}, header)
    assert "floats" in check({**ok, "phase": "scores"}, header)
    assert KeySpace("r").peer(3) == "safehop/r/peer/3"


def test_primal_dual_needs_discrete_actions_and_runs_the_reference_s_settings():
    with pytest.raises(ConfigError, match="discrete actions"):
        load_config(None, {"task": "manyagent_ant_6x1", "preset": "primal-dual-ac"})
    run = load_config(None, {"task": "wireless_5x5", "preset": "primal-dual-ac"})
    assert (run.rollout_length, run.learner.minibatches, run.learner.epochs) == (12, 1, 1)
    assert run.learner.actor_lr == run.learner.critic_lr == 5e-4 and run.learner.gamma == 0.7
    assert run.learner.hidden == 256
    assert load_config(None, {"task": "wireless_5x5", "preset": "mappo-l"}).rollout_length == 1000
    given = load_config(
        None,
        {"task": "wireless_5x5", "preset": "primal-dual-ac", "steps": 1920, "rollout_length": 24},
    )
    assert given.rollout_length == 24


@pytest.mark.cluster
def test_primal_dual_on_the_secure_cluster_equals_in_process_and_resumes(tmp_path):
    start_run(run_cfg("zenoh", secure="usrpwd"), tmp_path / "zenoh").run(progress=False)
    start_run(run_cfg("inproc"), tmp_path / "inproc").run(progress=False)
    z, i = RunDir(tmp_path / "zenoh").read_metrics(), RunDir(tmp_path / "inproc").read_metrics()
    assert len(z) == 3 and deterministic(z) == deterministic(i)
    assert float(i[-1]["mu.0"]) > 0 and float(i[-1]["q_reward_loss.0"]) > 0
    report = traffic_report(tmp_path / "zenoh")
    assert all(a["matches_model"] for a in report["agents"])
    corner = report["agents"][0]  # N_0 = {0, 1, 3, 4}: 3 neighbours, 2 phases, 3 iterations
    assert corner["peer_msgs_in"] == 18 and corner["peer_msgs_out"] == 6
    # the blend toward the own term spans a fraction of the run, which a longer total
    # stretches: without it a resume continues the very numbers of an uninterrupted run
    steady = {"learner.primal_dual.own_score_fraction": 0.0}
    start_run(run_cfg("inproc", **steady), tmp_path / "whole").run(progress=False)
    start_run(run_cfg("inproc", **steady, steps=96), tmp_path / "resumed").run(progress=False)
    resume_run(tmp_path / "resumed", steps=144).run(progress=False)
    whole = RunDir(tmp_path / "whole").read_metrics()
    assert deterministic(RunDir(tmp_path / "resumed").read_metrics()) == deterministic(whole)
