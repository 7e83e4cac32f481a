"""One agent's Learner on a synthetic rollout: acting, recording, J_c, and a critic update
whose numbers do not depend on when it runs."""

import copy
import subprocess
import sys

import numpy as np
import pytest
import torch

from node.agent import optim
from node.agent.config import LagrangeConfig, LearnerConfig
from node.agent.learner import Learner

T, B, OBS, ACT = 20, 3, 6, 2


def _filled(seed: int = 0, cfg: LearnerConfig | None = None) -> tuple[Learner, np.ndarray]:
    cfg = cfg or LearnerConfig(minibatches=4)
    learner = Learner(0, OBS, ACT, cfg, seed, T, B, episode_length=10)
    g = np.random.default_rng(seed)
    obs = g.standard_normal((B, OBS)).astype(np.float32)
    for t in range(T):
        action, logp = learner.act(obs)
        nxt = g.standard_normal((B, OBS)).astype(np.float32)
        done = np.full(B, float(t % 10 == 9))  # every copy ends an episode at t = 9 and 19
        cost = (g.random(B) < 0.3).astype(np.float32)
        learner.record(obs, action, logp, g.standard_normal(B), cost, 0 * done, done, nxt)
        obs = nxt
    learner.prepare(obs)
    return learner, obs


def test_episode_cost_is_the_mean_of_the_episodes_that_ended():
    learner, _ = _filled()
    costs = learner.buffer.data.costs
    per_episode = np.concatenate([costs[:10].sum(0), costs[10:].sum(0)])
    assert learner.episode_cost() == pytest.approx(per_episode.mean())


def test_window_episode_cost_covers_one_episode_of_short_rollouts():
    """With 5-step rollouts of 20-step episodes, J_c's window is this rollout and the three
    before it, so a cost that falls in one phase of the episode does not make J_c swing;
    the window survives a checkpoint."""
    cfg = LearnerConfig(minibatches=1, lagrange=LagrangeConfig(episode_cost="window"))
    learner = Learner(0, OBS, ACT, cfg, 0, 5, B, episode_length=20)
    obs, zeros = np.zeros((B, OBS), np.float32), np.zeros(B, np.float32)
    seen = []
    for rollout in range(6):
        for _ in range(5):
            action, logp = learner.act(obs)
            cost = np.full(B, float(rollout % 4 == 3), np.float32)  # the 4th quarter only
            learner.record(obs, action, logp, zeros, cost, zeros, zeros, obs)
        learner.prepare(obs)
        seen.append(learner.episode_cost())
        if rollout == 4:
            restored = Learner(0, OBS, ACT, cfg, 1, 5, B, episode_length=20)
            restored.load_state_dict(learner.state_dict())
            assert restored.cost_window == learner.cost_window
        learner.finish_iteration()
    # 5 costly steps per copy in every 20 once the window is full: J_c = 5 every rollout
    assert seen == pytest.approx([0.0, 0.0, 0.0, 5.0, 5.0, 5.0])
    assert len(learner.cost_window) == 3


def test_critic_update_gives_the_same_numbers_whenever_it_runs():
    after, _ = _filled()  # actor first, then the whole critic update (the in-process order)
    after.update_actor(None)
    after.update_critics()
    before, _ = _filled()  # critics first
    before.update_critics()
    before.update_actor(None)
    between, _ = _filled()  # the node's order: a few critic minibatches, the actor, the rest
    between.start_critics()
    for _ in range(5):
        assert between.critic_step()
    between.update_actor(None)
    between.finish_critics()
    np.testing.assert_array_equal(after.parameters_vector(), before.parameters_vector())
    np.testing.assert_array_equal(after.parameters_vector(), between.parameters_vector())


def test_checkpoint_round_trip_continues_bit_for_bit():
    a, obs = _filled()
    a.update_actor(None)
    a.update_critics()
    a.finish_iteration()
    b = Learner(0, OBS, ACT, LearnerConfig(minibatches=4), 99, T, B, episode_length=10)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.act(obs)[0], b.act(obs)[0])
    np.testing.assert_array_equal(a.parameters_vector(), b.parameters_vector())
    with pytest.raises(ValueError, match="checkpoint is of agent 0, not 1"):
        Learner(1, OBS, ACT, LearnerConfig(), 0, T, B).load_state_dict(a.state_dict())


def test_a_fresh_policy_acts_like_a_mean_zero_gaussian_on_manyagent_ant():
    """The reference network's action-mean head (orthogonal, gain 0.01) starts at a mean
    |μ| < 0.01,
    so a fresh policy scores within 10% of a mean-zero Gaussian of the same σ₀; with
    PyTorch's default head it started about 350 lower (docs/algorithm.md)."""
    from coordinator.config import load_config
    from node.agent.learner import make_learner
    from simulator.env import MujocoVecEnv

    run = load_config(None, {"task": "manyagent_ant_6x1", "num_envs": 4, "kappa": 1})
    topology = run.topology()
    learners = [make_learner(run, topology, i) for i in range(6)]
    env = MujocoVecEnv("manyagent_ant_6x1", num_envs=4)

    def episode_return(act) -> float:
        states = env.reset(seed=0)
        total = np.zeros(4)
        for _ in range(1000):
            result = env.step(act(states))
            total += result.reward
            states = result.states
        return float(total.mean())

    means = []

    def fresh(states):
        actions = []
        for i, learner in enumerate(learners):
            x = topology.inputs(states, i)
            with torch.no_grad():
                means.append(learner.actor.mean(torch.from_numpy(x)).abs().mean().item())
            actions.append(learner.act(x)[0])
        return actions

    sigma = float(torch.exp(learners[0].actor.log_std()).mean().detach())
    g = np.random.default_rng(0)
    fresh_return = episode_return(fresh)
    zero_mean = episode_return(lambda s: [sigma * g.standard_normal((4, 4)) for _ in range(6)])
    assert np.mean(means) < 0.01  # PyTorch's default head: about 0.13
    assert abs(fresh_return - zero_mean) < 0.1 * abs(zero_mean), (fresh_return, zero_mean)


def test_the_learner_picks_its_actor_from_the_action_space():
    from node.agent.actors import CategoricalActor, GaussianActor, make_actor
    from simulator.env import MujocoVecEnv
    from simulator.interface import Box, Discrete

    cfg = LearnerConfig()
    env = MujocoVecEnv("halfcheetah_2x3", num_envs=1)
    assert env.action_spaces[0] == Box(-np.ones(3), np.ones(3))
    assert isinstance(make_actor(env.action_spaces[0], OBS, cfg), GaussianActor)
    assert isinstance(make_actor(Discrete(5), OBS, cfg), CategoricalActor)


def test_a_discrete_learner_acts_with_integers_and_updates():
    from simulator.interface import Discrete

    cfg = LearnerConfig(minibatches=4)
    learner = Learner(0, OBS, Discrete(3), cfg, 0, T, B, episode_length=10)
    g = np.random.default_rng(0)
    obs = g.standard_normal((B, OBS)).astype(np.float32)
    for _ in range(T):
        action, logp = learner.act(obs)
        assert action.dtype == np.int64 and action.shape == (B, 1)
        assert set(action.ravel()) <= {0, 1, 2} and np.all(logp <= 0)
        nxt = g.standard_normal((B, OBS)).astype(np.float32)
        zeros = np.zeros(B)
        learner.record(obs, action, logp, g.standard_normal(B), zeros, zeros, zeros, nxt)
        obs = nxt
    learner.prepare(obs)
    ratio, stats = learner.update_actor(None)
    assert ratio.shape == (T * B,) and np.isfinite(ratio).all()
    assert 0 < stats["entropy"] <= np.log(3) + 1e-6  # a categorical's entropy, per state
    # the first minibatch's ratios start at 1: log_prob agrees with what act() returned
    again = Learner(0, OBS, Discrete(3), cfg, 0, T, B, episode_length=10)
    a, lp = again.act(learner.buffer.data.obs[0])
    with torch.no_grad():
        lp2 = again.actor.log_prob(
            torch.from_numpy(learner.buffer.data.obs[0]), torch.from_numpy(a)
        )
    np.testing.assert_allclose(lp, lp2.numpy(), rtol=1e-6)


def test_adam_step_past_the_compile_guards_is_torchs_step_bit_for_bit():
    torch.manual_seed(0)
    nets = [torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))]
    nets.append(copy.deepcopy(nets[0]))
    opts = [optim.adam(net.parameters(), 1e-2) for net in nets]
    x = torch.randn(32, 5)
    for _ in range(20):
        for net, opt, stepper in zip(nets, opts, (optim.step, torch.optim.Adam.step)):
            opt.zero_grad()
            net(x).pow(2).mean().backward()
            stepper(opt)
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        assert torch.equal(a, b)


def test_a_learner_never_imports_the_compiler_stack():
    """A whole iteration and a checkpoint round trip leave torch._dynamo (and sympy)
    unimported: ~70 MB of a node's memory (docs/benchmarks.md, "Memory")."""
    script = """
import io, sys
import numpy as np, torch
from coordinator.config import load_config
from node.agent.learner import make_learner
cfg = load_config(None, {"task": "manyagent_ant_2x3", "num_envs": 2, "rollout_length": 8,
                         "transport": "inproc"})
learner = make_learner(cfg, cfg.topology(), 0)
rng = np.random.default_rng(0)
for _ in range(8):
    obs = rng.normal(size=(2, learner.obs_dim)).astype(np.float32)
    action, logp = learner.act(obs)
    z = np.zeros(2)
    learner.record(obs, action, logp, z, z, z > 0, z > 0, obs)
learner.prepare(obs)
learner.update_actor(None)
learner.start_critics()
learner.finish_critics()
learner.finish_iteration()
buf = io.BytesIO()
torch.save(learner.state_dict(), buf)
buf.seek(0)
learner.load_state_dict(torch.load(buf, weights_only=False))
print(sorted(m for m in ("torch._dynamo", "sympy") if m in sys.modules))
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_the_cost_critic_has_its_own_value_clip():
    """cost_value_clip moves the cost critic only: 0 lets its prediction follow a new cost
    at once, the reward critic keeps learning under value_clip as before."""

    def critics(**over) -> tuple[np.ndarray, np.ndarray]:
        learner, _ = _filled(cfg=LearnerConfig(minibatches=4, **over))
        learner.update_critics()
        flat = lambda net: torch.cat([p.detach().flatten() for p in net.parameters()]).numpy()  # noqa: E731
        return flat(learner.critic), flat(learner.cost_critic)

    reward, cost = critics()
    reward_off, cost_off = critics(cost_value_clip=0.0)
    np.testing.assert_array_equal(reward, reward_off)
    assert not np.array_equal(cost, cost_off)
    np.testing.assert_array_equal(cost, critics(cost_value_clip=0.2)[1])  # the default
    with pytest.raises(ValueError, match="learner.cost_value_clip must be >= 0"):
        LearnerConfig(cost_value_clip=-1.0).validate()


def test_the_running_cost_scale_is_a_moving_average_and_survives_a_checkpoint():
    from node.agent.learner import RUNNING_COST_SCALE_DECAY

    cfg = LearnerConfig(minibatches=4, cost_advantage="running")
    learner, _ = _filled(cfg=cfg)
    first = float(np.var(learner._batch.cost_advantage))
    assert learner._batch.cost_scale == pytest.approx(np.sqrt(first))
    restored = Learner(0, OBS, ACT, cfg, 5, T, B, episode_length=10)
    restored.load_state_dict(learner.state_dict())
    assert restored.cost_variance == learner.cost_variance
    second = 4.0
    scale = learner._running_cost_scale(np.array([-2.0, 2.0]))  # a batch of variance 4
    expected = RUNNING_COST_SCALE_DECAY * first + (1 - RUNNING_COST_SCALE_DECAY) * second
    assert scale == pytest.approx(np.sqrt(expected))
    assert _filled()[0]._batch.cost_scale == 1.0  # the default normalises per batch


@pytest.mark.parametrize("max_norm", [0.01, 0.5, 1e6])
def test_gradient_clip_is_torchs_bit_for_bit(max_norm):
    """optim.clip_grad_norm skips torch's per-call grouping, not its arithmetic: clipped
    (or left alone, under a large bound) the gradients equal clip_grad_norm_'s exactly."""
    torch.manual_seed(0)
    nets = [torch.nn.Sequential(torch.nn.Linear(7, 64), torch.nn.Linear(64, 3)) for _ in "ab"]
    nets[1].load_state_dict(nets[0].state_dict())
    x = torch.randn(50, 7)
    for net in nets:
        (net(x) ** 2).sum().backward()
    torch.nn.utils.clip_grad_norm_(nets[0].parameters(), max_norm, foreach=True)
    optim.clip_grad_norm(nets[1].parameters(), max_norm)
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        assert torch.equal(a.grad, b.grad)


def test_a_node_process_and_the_configs_load_without_mujoco_or_the_coordinator():
    """The learning side reads the env's interface only: node.process and node.rules.registry
    import no MuJoCo (a learner machine need not have it), and the rule registry no torch."""
    script = """
import sys
import node.rules.registry, node.agent.config
print(sorted(m for m in ("torch", "mujoco") if m in sys.modules))
import node.process
print(sorted(m for m in ("mujoco", "simulator.env", "coordinator") if m in sys.modules))
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip().splitlines() == ["[]", "[]"]
