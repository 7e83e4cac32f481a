"""safe-dec-pg (node/networked/dec_pg.py, node/networked/tracking.py): the Metropolis weights,
the joint policy's gradient against autograd, gradient tracking's invariant, the dual step,
the consensus message's checks and grants, and a run over the bus (access control on) that
equals the in-process run, with its traffic exactly the model's and a resume that continues
the same numbers."""

import numpy as np
import pytest
import torch

from bus.checks import consensus_check
from bus.keys import KeySpace
from bus.schema import Header
from coordinator.config import ConfigError, load_config
from coordinator.rundir import RunDir
from coordinator.runners import resume_run, start_run
from coordinator.traffic import traffic_report
from deploy.security import grants
from node.agent.config import LearnerConfig
from node.networked.dec_pg import policy_gradient, to_go
from node.networked.tracking import GradientTracking, metropolis_weights
from simulator.catalog import make_topology
from tests.cluster_util import cfg, deterministic

LINKS_2X3 = ((0, 1, 3, 4), (0, 1, 2, 3, 4, 5), (1, 2, 4, 5)) * 2  # wireless_2x3's user graph


def run_cfg(transport, **over):
    base = {
        "task": "wireless_2x3",
        "preset": "safe-dec-pg",
        "episode_length": None,
        "rollout_length": 12,
        "steps": 4 * 12 * 3,
    }
    return cfg(transport, **{**base, **over})


def test_metropolis_weights_are_symmetric_and_doubly_stochastic():
    assert make_topology("wireless_2x3", "body", 1).links == LINKS_2X3
    W = np.zeros((6, 6))
    for i in range(6):
        for j, w in metropolis_weights(LINKS_2X3, i).items():
            W[i, j] = w
    assert np.allclose(W, W.T) and np.allclose(W.sum(axis=1), 1.0) and (W >= 0).all()
    assert W[0, 2] == 0.0  # not graph neighbours: nothing mixes
    assert W[0, 1] == pytest.approx(1 / 6)  # 1 + max(deg 0 = 3, deg 1 = 5)


def test_the_joint_policy_gradient_is_autograd_s():
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(3, 4, 6))  # 3 agents, 4 actions, 5 features and a 1
    features = np.concatenate([rng.normal(size=(7, 5)), np.ones((7, 1))], axis=1)
    actions, psi = rng.integers(0, 4, size=(3, 7)), rng.normal(size=7)
    t = torch.tensor(theta, requires_grad=True)
    logp = torch.log_softmax(torch.einsum("nd,jad->jna", torch.tensor(features), t), -1)
    taken = logp.gather(-1, torch.tensor(actions)[..., None]).squeeze(-1)  # [3, 7]
    (taken.sum(0) * torch.tensor(psi)).sum().div(2.0).backward()
    assert np.allclose(policy_gradient(theta, features, actions, psi, 2.0), t.grad.numpy())


def test_to_go_restarts_at_episode_ends():
    signal = np.array([[1.0], [1.0], [1.0], [1.0]])
    done = np.array([[0.0], [1.0], [0.0], [0.0]])
    assert to_go(signal, done, 0.5)[:, 0].tolist() == [1.5, 1.0, 1.5, 1.0]


def test_tracking_keeps_the_mean_of_the_trackers_the_mean_of_the_gradients():
    """Σ_i y_i = Σ_i ĝ_i after every round (W doubly stochastic): what makes y_i track the
    network's mean gradient; and θ moves by α times the trackers' mean."""
    rule, rng, shape = GradientTracking(LearnerConfig()), np.random.default_rng(1), (2, 3)
    theta = [rng.normal(size=shape) for _ in range(6)]
    tracker, last = [np.zeros(shape)] * 6, [np.zeros(shape)] * 6
    for _ in range(3):
        grads = [rng.normal(size=shape) for _ in range(6)]
        copies = {j: np.concatenate([theta[j].ravel(), tracker[j].ravel()]) for j in range(6)}
        before = sum(theta)
        out = [
            rule.step(metropolis_weights(LINKS_2X3, i), copies, grads[i], last[i]) for i in range(6)
        ]
        theta, tracker, last = [o[0] for o in out], [o[1] for o in out], grads
        assert np.allclose(sum(tracker), sum(grads))
        assert np.allclose(sum(theta), before + 0.1 * sum(tracker))


def test_the_dual_step_rises_with_the_violation_and_decays_with_the_perturbation():
    cfg_ = LearnerConfig(cost_limit=6.0)
    rule = GradientTracking(cfg_)
    assert rule.dual_step(0.0, 10.0, 1) == pytest.approx(0.05 * 4.0)
    assert rule.dual_step(1.0, 6.0, 4) == pytest.approx(1.0 - 0.05 * 0.1 / 2)  # γ_r = γ₀/√4
    assert rule.dual_step(0.1, 0.0, 1) == 0.0  # projected on λ ≥ 0
    assert rule.dual_step(9.9, 100.0, 1) == 10.0  # and on λ ≤ λ_max


def test_consensus_messages_are_checked_and_granted_to_graph_neighbours_only():
    check, header = consensus_check(values=8, last_iteration=3), Header(0, "node/1", 0, 0)
    ok = {"iteration": 1, "phase": "consensus", "data": np.zeros(8)}
    assert check(ok, header) is None
    assert "8" in check({**ok, "data": np.zeros(7)}, header)
    assert "outside" in check({**ok, "iteration": 4}, header)
    assert "consensus" in check({**ok, "phase": "actions"}, header)
    keys = KeySpace("r")
    hoods = [tuple(range(6))] * 6
    node0 = grants(keys, hoods, LINKS_2X3)["node_0"]
    assert sorted(k for k in node0.subscribe if "/consensus/" in k) == [
        keys.consensus(j) for j in (1, 3, 4)
    ]
    assert keys.consensus(0) in node0.publish
    assert not any("/consensus/" in k for k in grants(keys, hoods)["node_0"].subscribe)


def test_safe_dec_pg_needs_discrete_actions_and_the_global_view():
    run = load_config(None, {"task": "wireless_5x5", "preset": "safe-dec-pg"})
    assert run.topology().kappa == 4 and run.rollout_length == 12
    assert run.consensus_length(run.topology()) == 2 * 25 * 5 * 51
    with pytest.raises(ConfigError, match="discrete"):
        load_config(None, {"task": "ant_2x4", "preset": "safe-dec-pg"})


@pytest.mark.cluster
def test_safe_dec_pg_on_the_secure_cluster_equals_in_process_and_resumes(tmp_path):
    start_run(run_cfg("zenoh", secure="usrpwd"), tmp_path / "zenoh").run(progress=False)
    start_run(run_cfg("inproc"), tmp_path / "inproc").run(progress=False)
    z, i = RunDir(tmp_path / "zenoh").read_metrics(), RunDir(tmp_path / "inproc").read_metrics()
    assert len(z) == 3 and deterministic(z) == deterministic(i)
    assert float(i[-1]["gradient_norm.0"]) > 0 and float(i[-1]["disagreement.0"]) > 0
    report = traffic_report(tmp_path / "zenoh")
    assert all(a["matches_model"] for a in report["agents"])
    corner = report["agents"][0]  # 5 others in view, 3 graph neighbours, 3 iterations
    assert corner["peer_msgs_in"] == 15 and corner["consensus_msgs_in"] == 9
    assert corner["consensus_msgs_out"] == 3
    start_run(run_cfg("inproc", steps=96), tmp_path / "resumed").run(progress=False)
    resume_run(tmp_path / "resumed", steps=144).run(progress=False)
    resumed = RunDir(tmp_path / "resumed").read_metrics()
    assert deterministic(resumed) == deterministic(i)


def test_the_torch_actor_that_eval_loads_is_the_agent_s_block_of_its_copy():
    from node.agent.learner import make_learner

    run = load_config(None, {"task": "wireless_2x3", "preset": "safe-dec-pg"})
    learner = make_learner(run, run.topology(), 2)
    learner.theta = np.random.default_rng(0).normal(size=learner.theta.shape)
    learner._sync_actor()
    obs = np.random.default_rng(1).random((5, learner.obs_dim))
    numpy_logits = np.concatenate([obs, np.ones((5, 1))], axis=1) @ learner.theta[2].T
    with torch.no_grad():
        torch_logits = learner.actor.logits(torch.tensor(obs, dtype=torch.float32)).numpy()
    assert np.allclose(torch_logits, numpy_logits, atol=1e-5)
