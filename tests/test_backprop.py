"""The PPO family's gradient by hand (node/agent/backprop.py, the actors' tapes) against
autograd's."""

import numpy as np
import pytest
import torch

from node.agent import optim
from node.agent.actors import make_actor, run_plan
from node.agent.backprop import PlanTape
from node.agent.config import LearnerConfig
from node.rules.lagrange import make_lagrangian
from node.rules.registry import RULES
from node.rules.update import Batch, PPOLagrangian, clipped_surrogate
from simulator.interface import Discrete

N, OBS = 48, 11
LINEAR_RULE = next(name for name, spec in RULES.items() if spec.linear_policy)


def _perturbed(actor: torch.nn.Module, seed: int) -> torch.nn.Module:
    """The actor with every parameter moved off its initial value (LayerNorm's unit gains
    and zero biases, the head's small weights), so that every term of the gradient counts."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return actor


def _actor(kind: str, seed: int = 0):
    cfg = LearnerConfig(update=LINEAR_RULE) if kind == "linear" else LearnerConfig()
    space = 3 if kind == "gaussian" else Discrete(5)
    torch.manual_seed(seed)
    return _perturbed(make_actor(space, OBS, cfg), seed), cfg


def _inputs(kind: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed + 100)
    obs = torch.randn(N, OBS, generator=g)
    if kind == "gaussian":
        actions = torch.randn(N, 3, generator=g)
    else:
        actions = torch.randint(0, 5, (N, 1), generator=g).float()
    return obs, actions


def _close(hand: list[torch.Tensor], auto: list[torch.Tensor]) -> None:
    """Equal to float32 rounding: every element within 1e-5 of its tensor's largest."""
    assert len(hand) == len(auto)
    for h, a in zip(hand, auto):
        assert h.shape == a.shape
        torch.testing.assert_close(h, a, rtol=0, atol=1e-5 * float(a.abs().max()))


@pytest.mark.parametrize("kind", ["gaussian", "categorical", "linear"])
def test_the_plan_tape_gives_the_networks_output_and_autograds_gradient(kind):
    actor, _ = _actor(kind)
    net = actor.mean if kind == "gaussian" else actor.logits
    obs, _ = _inputs(kind)
    tape = PlanTape(actor._plan, obs)
    assert torch.equal(tape.output, run_plan(actor._plan, obs).detach())
    weights = torch.randn(tape.output.shape)
    net.zero_grad()
    (run_plan(actor._plan, obs) * weights).sum().backward()
    _close(tape.gradient(weights), [p.grad for p in net.parameters()])


@pytest.mark.parametrize("kind", ["gaussian", "categorical", "linear"])
def test_a_policy_tape_reads_and_differentiates_as_the_actor_does(kind):
    actor, _ = _actor(kind, seed=1)
    obs, actions = _inputs(kind, seed=1)
    tape = actor.tape(obs, actions)
    with torch.no_grad():
        assert torch.equal(tape.logp, actor.log_prob(obs, actions))
        torch.testing.assert_close(tape.entropy, actor.entropy(obs), rtol=1e-6, atol=0)
    d_logp, d_entropy = torch.randn(N), -0.7
    actor.zero_grad()
    loss = (d_logp * actor.log_prob(obs, actions)).sum() + d_entropy * actor.entropy(obs)
    loss.backward()
    _close(tape.gradient(d_logp, d_entropy), [p.grad for p in actor.parameters()])


def _autograd_ppo_gradient(actor, batch, idx, factor, advantage, cfg):
    """The PPO-Lagrangian minibatch loss as autograd differentiates it."""
    logp = actor.log_prob(batch.obs[idx], batch.actions[idx])
    ratio = torch.exp(logp - batch.logp[idx])
    surrogate = clipped_surrogate(ratio, advantage, factor, cfg.clip).mean()
    loss = -surrogate - cfg.entropy_coef * actor.entropy(batch.obs[idx])
    actor.zero_grad()
    loss.backward()
    return [p.grad.clone() for p in actor.parameters()]


@pytest.mark.parametrize("kind", ["gaussian", "categorical"])
def test_a_ppo_minibatch_step_is_autograds_step(kind, monkeypatch):
    """One minibatch of PPOLagrangian.update, with the factor M, λ, the entropy bonus and
    ratios on both sides of the clip, takes autograd's gradient of its loss."""
    actor, cfg = _actor(kind, seed=2)
    obs, actions = _inputs(kind, seed=2)
    g = np.random.default_rng(2)
    with torch.no_grad():
        # old log-probabilities spread so that a third of the ratios lie outside 1 ± ε
        logp_old = actor.log_prob(obs, actions) + torch.tensor(g.normal(0, 0.3, N)).float()
    batch = Batch(
        obs, actions, logp_old, g.standard_normal(N), g.standard_normal(N),
        g.standard_normal(N), g.standard_normal(N), g.standard_normal(N),
        g.standard_normal(N), episode_cost=30.0,
    )  # fmt: skip
    factor = g.uniform(0.5, 1.5, N)
    rule, lagrange = PPOLagrangian(cfg), make_lagrangian(cfg.lagrange, cfg.gamma)
    lagrange.value = 0.6
    m, adv_r, adv_c = rule.weights(batch, factor)
    idx = torch.arange(N)
    advantage = rule.advantage(adv_r, adv_c, lagrange)
    ratio = torch.exp(actor.log_prob(obs, actions) - logp_old).detach()
    outside = ((ratio < 1 - cfg.clip) | (ratio > 1 + cfg.clip)).float().mean()
    assert 0.1 < outside < 0.9
    expected = _autograd_ppo_gradient(actor, batch, idx, m, advantage, cfg)

    taken = []

    def record(opt):
        taken.append([p.grad for p in opt.param_groups[0]["params"]])

    monkeypatch.setattr(optim, "step", record)
    monkeypatch.setattr(optim, "clip_grad_norm", lambda params, norm: None)
    opt = optim.adam(actor.parameters(), cfg.actor_lr)
    rule.update(actor, opt, batch, factor, [idx], lagrange)
    _close(taken[0], expected)
