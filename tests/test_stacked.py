"""Stacked agents (node/stacked.py): agents that share an architecture computed as one
batch give each agent what it computes alone, up to the rounding of batched products;
the in-process trainer with ``stack_agents`` is deterministic, resumes exactly, and
refuses the transports and presets it does not cover."""

import numpy as np
import pytest

from coordinator.config import load_config
from coordinator.rundir import TIMING_COLUMNS, RunDir
from coordinator.runners import resume_run, start_run
from node.agent.config import LearnerConfig
from node.agent.learner import Learner
from node.stacked import (
    StackedActing,
    stack_groups,
    stacks_actor_updates,
    update_actors_stacked,
    update_critics_stacked,
)
from simulator.interface import Discrete
from tests.cluster_util import assert_same_run, run_interrupted
from tests.cluster_util import cfg as cluster_cfg

T, B, K = 24, 8, 6


def _learners(obs_dim: int, space, seed: int = 0, **settings) -> list[Learner]:
    cfg = LearnerConfig(minibatches=4, **settings)
    return [Learner(i, obs_dim, space, cfg, seed * 100 + i, T, B) for i in range(K)]


def _fill(learners: list[Learner], obs_dim: int, seed: int) -> None:
    g = np.random.default_rng(seed)
    for _ in range(T):
        for lrn in learners:
            obs = g.standard_normal((B, obs_dim)).astype(np.float32)
            action, logp = lrn.act(obs)
            cost = (g.random(B) < 0.3).astype(np.float32)
            done = (g.random(B) < 0.05).astype(np.float32)
            lrn.record(obs, action, logp, g.standard_normal(B), cost, 0 * done, done, obs)
    for lrn in learners:
        lrn.prepare(g.standard_normal((B, obs_dim)).astype(np.float32))


@pytest.mark.parametrize("space, obs_dim", [(Discrete(5), 10), (4, 21), (1, 15)])
def test_stacked_acting_is_each_agents_own(space, obs_dim):
    """The same actions from each agent's own generator (a discrete action exactly), the
    log-probabilities within float rounding, for whole and partial groups of copies."""
    alone, stacked = _learners(obs_dim, space), _learners(obs_dim, space)
    acting = StackedActing(stacked)
    g = np.random.default_rng(1)
    for rows in (B, 3, 1):
        inputs = [g.standard_normal((rows, obs_dim)).astype(np.float32) for _ in range(K)]
        for lrn, x, (action, logp) in zip(alone, inputs, acting.act(inputs)):
            want_action, want_logp = lrn.act(x)
            assert action.shape == want_action.shape and logp.shape == want_logp.shape
            if isinstance(space, Discrete):
                assert np.array_equal(action, want_action)
            np.testing.assert_allclose(action, want_action, rtol=0, atol=1e-6)
            np.testing.assert_allclose(logp, want_logp, rtol=0, atol=1e-5)


@pytest.mark.parametrize("space, obs_dim", [(Discrete(5), 6), (4, 21), (1, 15)])
def test_stacked_critic_update_is_each_agents_own(space, obs_dim):
    """One critic update, stacked and agent by agent, from the same batches: the same
    minibatches from each agent's generator, the losses within 1e-5, the critics' weights
    within rounding (a sample whose value clip flips moves a weight by ~1e-4)."""
    alone, stacked = _learners(obs_dim, space), _learners(obs_dim, space)
    _fill(alone, obs_dim, 2)
    _fill(stacked, obs_dim, 2)
    want = [lrn.update_critics() for lrn in alone]
    got = update_critics_stacked(stacked)
    for w, s in zip(want, got):
        assert w.keys() == s.keys()
        for key in w:
            assert s[key] == pytest.approx(w[key], rel=1e-5, abs=1e-6), key
    for a, s in zip(alone, stacked):
        assert a.critic_rng.bit_generator.state == s.critic_rng.bit_generator.state
        for net in ("critic", "cost_critic"):
            pa, ps = getattr(a, net).parameters(), getattr(s, net).parameters()
            for x, y in zip(pa, ps):
                assert (x - y).abs().max().item() < 1e-3
        # the optimiser state came back to each agent: its next step is its own
        state_a, state_s = a.critic_opt.state_dict(), s.critic_opt.state_dict()
        assert state_a["state"].keys() == state_s["state"].keys()
        assert all(float(v["step"]) == 4 * 5 for v in state_s["state"].values())


@pytest.mark.parametrize("space, obs_dim", [(Discrete(5), 6), (4, 21), (1, 15)])
def test_stacked_actor_update_is_each_agents_own(space, obs_dim):
    """PPO-clip's actor update (the simultaneous presets'), stacked and agent by agent: the
    same minibatches, the stats and each agent's ratio within rounding, the weights within
    1e-3, and the optimiser state back with each agent."""
    alone = _learners(obs_dim, space, update="ppo")
    stacked = _learners(obs_dim, space, update="ppo")
    assert stacks_actor_updates(stacked[0])
    _fill(alone, obs_dim, 3)
    _fill(stacked, obs_dim, 3)
    want = [lrn.update_actor(None) for lrn in alone]
    got = update_actors_stacked(stacked)
    for (w_ratio, w), (s_ratio, s) in zip(want, got):
        assert w.keys() == s.keys()
        for key in w:
            assert s[key] == pytest.approx(w[key], rel=1e-4, abs=1e-6), key
        np.testing.assert_allclose(s_ratio, w_ratio, rtol=1e-4)
    for a, s in zip(alone, stacked):
        assert a.np_rng.bit_generator.state == s.np_rng.bit_generator.state
        for x, y in zip(a.actor.parameters(), s.actor.parameters()):
            assert (x - y).abs().max().item() < 1e-3
        assert s.actor_opt.param_groups[0]["lr"] == a.actor_opt.param_groups[0]["lr"]
        state_a, state_s = a.actor_opt.state_dict(), s.actor_opt.state_dict()
        assert state_a["state"].keys() == state_s["state"].keys()
    assert not stacks_actor_updates(_learners(obs_dim, space, update="ppo-lag")[0])


def test_groups_follow_the_input_shapes():
    """wireless 5x5 with κ = 1: corner, edge and interior agents see 3, 4 and 5 states,
    so they form three stacks, each of one actor architecture."""
    from node.agent.learner import make_learner

    cfg = load_config(None, {"transport": "inproc", "task": "wireless_5x5", "kappa": 1})
    topology = cfg.topology()
    stacks = stack_groups(topology, range(25))
    assert sorted(len(g) for g in stacks) == [4, 9, 12]
    for g in stacks:
        shapes = {
            tuple(p.shape for p in make_learner(cfg, topology, i).actor.parameters()) for i in g
        }
        assert len(shapes) == 1


def _wireless(**over):
    base = {
        "transport": "inproc",
        "task": "wireless_5x5",
        "kappa": 1,
        "num_envs": 4,
        "rollout_length": 24,
        "steps": 3 * 96,
        "learner.minibatches": 4,
        "stack_agents": True,
    }
    return load_config(None, {**base, **over})


def _deterministic(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def test_stacked_run_is_deterministic_and_close_to_the_unstacked_one(tmp_path):
    a = start_run(_wireless(), tmp_path / "a").run(progress=False)
    b = start_run(_wireless(), tmp_path / "b").run(progress=False)
    assert _deterministic(a) == _deterministic(b)
    plain = start_run(_wireless(stack_agents=False), tmp_path / "plain").run(progress=False)
    # the first rollout comes from the same initial actors
    assert a[0]["episode_reward"] == plain[0]["episode_reward"]
    for i in range(25):
        key = f"critic_loss.{i}"
        assert a[0][key] == pytest.approx(plain[0][key], rel=1e-4), key


def test_stacked_run_resumes_exactly(tmp_path):
    whole = start_run(_wireless(), tmp_path / "whole").run(progress=False)
    start_run(_wireless(steps=2 * 96), tmp_path / "cut").run(progress=False)
    rest = resume_run(tmp_path / "cut", steps=3 * 96).run(progress=False)
    assert _deterministic(whole[2:]) == _deterministic(rest)


HOSTED = {"task": "wireless_2x3", "kappa": 1, "episode_length": None, "rollout_length": 60}


@pytest.mark.cluster
def test_stacks_of_a_host_give_the_in_process_numbers_and_survive_its_kill(tmp_path):
    """wireless 2x3 in node processes of three agents: each host stacks its corner agents
    and computes its edge agent alone, and the run equals the in-process trainer's stacked
    the same way, bit for bit, with a host SIGKILLed in the second rollout and restarted."""
    over = {**HOSTED, "stack_agents": True, "agents_per_process": 3, "steps": 960}
    reference = tmp_path / "inproc"
    inproc = start_run(cluster_cfg("inproc", **over), reference)
    assert inproc.acting_stacks == [[0, 2], [1], [3, 5], [4]]
    inproc.run(progress=False)
    run_interrupted(cluster_cfg("zenoh", **over), tmp_path / "zenoh", "nodes_3-5")
    assert_same_run(tmp_path / "zenoh", RunDir(reference))
    # the stacks are packed by host: one process of all six stacks the corners together
    whole = start_run(cluster_cfg("inproc", **{**over, "agents_per_process": None}), tmp_path / "w")
    assert whole.acting_stacks == [[0, 2, 3, 5], [1, 4]]


@pytest.mark.cluster
def test_a_simultaneous_presets_stacked_actor_updates_are_the_same_on_the_cluster(tmp_path):
    """mappo: every agent's actor update waits for nobody, so a host stacks them too (once
    every member's token has come); the run equals the in-process trainer's bit for bit."""
    over = {**HOSTED, "kappa": None, "preset": "mappo", "stack_agents": True}
    over["agents_per_process"] = 3
    inproc = start_run(cluster_cfg("inproc", steps=720, **over), tmp_path / "inproc")
    assert inproc.actor_stacks == [[0, 1, 2], [3, 4, 5]]  # mappo: κ = diameter, one shape
    inproc.run(progress=False)
    start_run(cluster_cfg("zenoh", steps=720, **over), tmp_path / "zenoh").run(progress=False)
    assert_same_run(tmp_path / "zenoh", RunDir(tmp_path / "inproc"))


@pytest.mark.cluster
def test_stacks_under_secure_keep_each_agents_credentials_and_the_numbers(tmp_path):
    """--secure with stacked hosts: every agent still connects with its own credentials
    and keys (the router's access control is per agent), and the numbers are the
    in-process trainer's stacked the same way."""
    over = {**HOSTED, "stack_agents": True, "agents_per_process": 2, "steps": 960}
    start_run(cluster_cfg("inproc", **over), tmp_path / "inproc").run(progress=False)
    run = start_run(cluster_cfg("zenoh", secure="usrpwd", **over), tmp_path / "secure")
    run.run(progress=False)
    assert sorted(run.cluster.children) == ["nodes_0-1", "nodes_2-3", "nodes_4-5", "sim"]
    secure = tmp_path / "secure" / "secure"
    assert all((secure / f"node_{i}.json").is_file() for i in range(6))
    assert_same_run(tmp_path / "secure", RunDir(tmp_path / "inproc"))


def test_the_stacking_bench_runs_and_reports_both(tmp_path):
    import json

    from bench.stacked import main

    out = tmp_path / "stacked.json"
    main(["--tasks", "wireless_2x3", "--rollout", "6", "--iterations", "2", "--json", str(out)])
    (task,) = json.loads(out.read_text())["tasks"]
    assert task["task"] == "wireless_2x3" and task["first_reward_equal"]
    assert task["alone"]["wall_time_s"] > 0 and task["stacked"]["critic_update_s"] > 0


def test_the_scale_bench_reports_agent_steps_beside_its_calibration(tmp_path):
    import json

    from bench.scale import main

    out = tmp_path / "scale.json"
    main(["--tasks", "wireless_2x2", "wireless_2x3", "--transports", "inproc", "--json", str(out)])
    result = json.loads(out.read_text())
    small, large = result["rows"]
    assert (small["agents"], large["agents"]) == (4, 6)
    assert small["stacked"] and large["stacked"]  # the trainer stacks by shape
    assert small["over_smallest_task"] == 1.0 and large["over_smallest_task"] > 0
    assert large["agent_steps_per_s"] == large["env_steps_per_s"] * 6
    assert all(c > 0 for c in result["calibration_steps_per_s"])
