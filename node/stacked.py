"""Agents that share an architecture, computed as one batch: their parameters stacked
[k, ...], one batched product per layer, while each agent keeps its own parameters,
optimiser state, generator, input and minibatches. Batched products round differently
from one agent's product (MKL picks its kernels by shape and batch), so a stacked run's
numbers differ from an unstacked one's in the last bits, and then by what training makes
of that: tests/test_stacked.py bounds the first update's difference, docs/benchmarks.md
gives the speed and the tolerance."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from node.agent import optim
from node.agent.actors import GaussianActor, gaussian_entropy, gaussian_log_prob
from node.agent.critics import critic_stats, value_loss
from node.agent.learner import Learner
from node.rules.update import Batch, PPOClip, clipped_surrogate


def stacks_acting(learner: Learner) -> bool:
    """Whether ``learner`` acts as the Learner does, so a stack can act for it."""
    return type(learner).act is Learner.act


def stacks_critics(learner: Learner) -> bool:
    """Whether ``learner`` updates its critics as the Learner does, so a stack can."""
    return type(learner).update_critics is Learner.update_critics


def stacks_actor_updates(learner: Learner) -> bool:
    """Whether a stack can run ``learner``'s actor update: the Learner's own, with plain
    PPO-clip, the rule of the simultaneous presets (whose M is 1, so no agent's update
    waits for another's)."""
    return (
        type(learner).update_actor is Learner.update_actor and type(learner.update_rule) is PPOClip
    )


def layers(net: nn.Module) -> list[nn.Module]:
    return list(net) if isinstance(net, nn.Sequential) else [net]


def stack_parameters(nets: Sequence[nn.Module]) -> list[torch.Tensor]:
    """Each parameter of ``nets`` (one architecture) stacked over the nets, [k, *shape]."""
    per_net = [list(net.parameters()) for net in nets]
    return [torch.stack([p[n].detach() for p in per_net]) for n in range(len(per_net[0]))]


def stacked_forward(net: nn.Module, params: Sequence[torch.Tensor], x: torch.Tensor):
    """``net``'s layers on the stacked ``params`` (from ``stack_parameters``) for a stack
    of inputs [k, B, in]: [k, B, out]."""
    it = iter(params)
    for layer in layers(net):
        if isinstance(layer, nn.Linear):
            x = _linear(x, next(it), next(it))
        elif isinstance(layer, nn.LayerNorm):
            w, b = next(it), next(it)
            x = F.layer_norm(x, w.shape[-1:], None, None, layer.eps) * w[:, None] + b[:, None]
        elif isinstance(layer, nn.ReLU):
            x = torch.relu(x)
        else:
            raise TypeError(f"no stacked form of a {type(layer).__name__} layer")
    return x


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    return torch.baddbmm(bias[:, None], x, weight.transpose(1, 2))


def stack_groups(topology, agents: Sequence[int]) -> list[list[int]]:
    """``agents`` (those of one host) in stacks: the agents whose actors and critics have one
    architecture, which for one run means one κ-hop input size and one action space; in
    ascending agent order, stacks in order of their first agent. Both transports stack by
    this, so a stacked run's numbers depend on the hosts only, not on the transport."""
    stacks: dict[tuple, list[int]] = {}
    for agent in sorted(agents):
        space = topology.action_spaces[agent]
        shape = (topology.input_dim(agent), type(space).__name__, space.dim, getattr(space, "n", 0))
        stacks.setdefault(shape, []).append(agent)
    return list(stacks.values())


class StackedActing:
    """Rollout inference of learners whose actors share an architecture: their parameters
    stacked once (call ``refresh`` after an update), one batched forward per step, each
    agent's noise from its own generator."""

    def __init__(self, learners: Sequence[Learner]):
        self.learners = list(learners)
        self.gaussian = isinstance(self.learners[0].actor, GaussianActor)
        self.refresh()

    def _net(self, learner: Learner) -> nn.Module:
        return learner.actor.mean if self.gaussian else learner.actor.logits

    @torch.no_grad()
    def refresh(self) -> None:
        self.params = stack_parameters([self._net(lrn) for lrn in self.learners])
        if self.gaussian:
            self.log_std = torch.stack([lrn.actor.log_std() for lrn in self.learners])[:, None]

    @torch.inference_mode()
    def act(self, inputs: Sequence[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each learner's (action, log-probability) for its input [B, in], as ``act``."""
        x = torch.from_numpy(np.stack(inputs).astype(np.float32, copy=False))
        out = stacked_forward(self._net(self.learners[0]), self.params, x)
        if self.gaussian:
            noise = torch.stack(
                [torch.randn(out.shape[1:], generator=lrn.generator) for lrn in self.learners]
            )
            action = out + torch.exp(self.log_std) * noise
            logp = gaussian_log_prob(out, self.log_std, action)
        else:
            log_p = torch.log_softmax(out, dim=-1)
            probs = log_p.exp()
            action = torch.stack(
                [
                    torch.multinomial(probs[i], 1, generator=lrn.generator)
                    for i, lrn in enumerate(self.learners)
                ]
            )
            logp = log_p.gather(-1, action).squeeze(-1)
        return [(action[i].numpy(), logp[i].numpy()) for i in range(len(x))]


def update_critics_stacked(
    learners: Sequence[Learner], batches: Sequence[Batch] | None = None
) -> list[dict]:
    """Every learner's ``update_critics`` (their critics share an architecture and their
    batches a size), as one stacked update per minibatch: the same minibatches from each
    learner's own generator, per-agent losses, gradient clips and Adam steps. ``batches``:
    the learners' own prepared ones where not given. Returns each learner's stats."""
    cfg = learners[0].cfg
    batches = [lrn._batch for lrn in learners] if batches is None else list(batches)
    n = len(batches[0])
    if any(len(b) != n for b in batches):
        raise ValueError("stacked critic updates need batches of one size")
    critics = []
    for net_name, opt_name, target, anchor, clip in (
        ("critic", "critic_opt", "reward_return", "reward_value", cfg.value_clip),
        ("cost_critic", "cost_critic_opt", "cost_return", "cost_value", cfg.cost_value_clip),
    ):
        nets = [getattr(lrn, net_name) for lrn in learners]
        stack = _OptimisedStack(nets, [getattr(lrn, opt_name) for lrn in learners], cfg.critic_lr)
        targets = torch.stack([torch.as_tensor(getattr(b, target)) for b in batches]).float()
        anchors = torch.stack([torch.as_tensor(getattr(b, anchor)) for b in batches]).float()
        critics.append((nets[0], stack, targets, anchors, clip))
    losses: list[list[torch.Tensor]] = [[] for _ in learners]
    clipped: list[list[torch.Tensor]] = [[] for _ in learners]
    obs = torch.stack([b.obs for b in batches])
    minibatches = zip(*(lrn._minibatches(n, lrn.critic_rng) for lrn in learners))
    for idx in minibatches:
        index = torch.stack(idx)
        x = torch.gather(obs, 1, index[..., None].expand(-1, -1, obs.shape[-1]))
        mb_losses, mb_clipped = [], []
        for net, stack, targets, anchors, clip in critics:
            pred = stacked_forward(net, stack.params, x).squeeze(-1)
            anchor = torch.gather(anchors, 1, index)
            target = torch.gather(targets, 1, index)
            loss = value_loss(pred, target, anchor, clip, cfg.huber_delta).mean(-1)
            stack.step(cfg.value_coef * loss, cfg.max_grad_norm)
            mb_losses.append(loss.detach())
            moved = (pred.detach() - anchor).abs()
            mb_clipped.append((moved > clip).float().mean(-1) if clip > 0 else torch.zeros(len(x)))
        for i in range(len(learners)):
            losses[i].append(torch.stack([m[i] for m in mb_losses]))
            clipped[i].append(torch.stack([c[i] for c in mb_clipped]))
    for _, stack, *_ in critics:
        stack.write_back()
    return [critic_stats(loss, clip) for loss, clip in zip(losses, clipped)]


def update_actors_stacked(learners: Sequence[Learner]) -> list[tuple[np.ndarray, dict]]:
    """Every learner's ``update_actor(None)`` under PPO-clip
    (``stacks_actor_updates``), as one stacked step per minibatch: each learner's own
    minibatches, advantages, loss, gradient clip and Adam step. Returns each learner's ratio
    on its whole batch and its stats, as ``update_actor`` does."""
    cfg, first = learners[0].cfg, learners[0]
    gaussian = isinstance(first.actor, GaussianActor)
    batches = [lrn._batch for lrn in learners]
    n = len(batches[0])
    if any(len(b) != n for b in batches):
        raise ValueError("stacked actor updates need batches of one size")
    lambdas_before = [lrn.lagrange.value for lrn in learners]
    draws = zip(*(lrn.actor_minibatches() for lrn in learners))
    net = first.actor.mean if gaussian else first.actor.logits
    stack = _OptimisedStack(
        [lrn.actor for lrn in learners],
        [lrn.actor_opt for lrn in learners],
        cfg.actor_lr,
    )
    advantage = torch.stack(
        [lrn.update_rule.weights(b, None)[1] for lrn, b in zip(learners, batches)]
    )
    obs = torch.stack([b.obs for b in batches])
    actions = torch.stack([b.actions for b in batches])
    old_logp = torch.stack([b.logp for b in batches])
    stats: list[torch.Tensor] = []
    for idx in draws:
        index = torch.stack(idx)
        x = torch.gather(obs, 1, index[..., None].expand(-1, -1, obs.shape[-1]))
        a = torch.gather(actions, 1, index[..., None].expand(-1, -1, actions.shape[-1]))
        old = torch.gather(old_logp, 1, index)
        out = stacked_forward(net, stack.params[1:] if gaussian else stack.params, x)
        if gaussian:
            # the actor's own std parameter comes before its mean network's
            log_std = first.actor.log_std_of(stack.params[0])[:, None]
            logp = gaussian_log_prob(out, log_std, a)
            entropy = gaussian_entropy(log_std[:, 0])
        else:
            log_p = torch.log_softmax(out, dim=-1)
            logp = log_p.gather(-1, a.long()).squeeze(-1)
            entropy = -(log_p.exp() * log_p).sum(-1).mean(-1)
        ratio = torch.exp(logp - old)
        adv = torch.gather(advantage, 1, index)
        surrogate = clipped_surrogate(ratio, adv, torch.ones_like(adv), cfg.clip).mean(-1)
        loss = -surrogate - cfg.entropy_coef * entropy
        stack.step(loss, cfg.max_grad_norm)
        kl = (old - logp.detach()).mean(-1)
        stats.append(torch.stack([loss.detach(), entropy.detach(), kl], dim=1))
    stack.write_back()
    per_agent = torch.stack(stats).mean(0)  # [k, 3]
    out = []
    for i, (lrn, batch) in enumerate(zip(learners, batches)):
        with torch.no_grad():
            new_ratio = torch.exp(lrn.actor.log_prob(batch.obs, batch.actions) - batch.logp)
        loss, ent, kl = per_agent[i].tolist()
        row = {"actor_loss": loss, "entropy": ent, "kl": kl}
        out.append(
            (new_ratio.numpy().astype(np.float64), lrn.actor_update_stats(row, lambdas_before[i]))
        )
    return out


class _OptimisedStack:
    """Stacked copies of networks' parameters and of their Adam states, stepped as one;
    ``write_back`` returns both to the networks and their optimisers."""

    def __init__(self, nets: Sequence[nn.Module], optimisers: Sequence, lr: float):
        self.nets, self.optimisers = list(nets), list(optimisers)
        self.params = [p.requires_grad_() for p in stack_parameters(nets)]
        self.optimiser = optim.adam(self.params, lr)
        per_net = [list(net.parameters()) for net in nets]
        for n, stacked in enumerate(self.params):
            states = [opt.state.get(p[n]) for opt, p in zip(optimisers, per_net)]
            if all(s is None for s in states):
                continue  # no step taken yet: Adam starts each agent from zeros
            steps = {float(s["step"]) for s in states}
            if len(steps) != 1:
                raise ValueError(f"stacked critics have taken different numbers of steps: {steps}")
            self.optimiser.state[stacked] = {
                "step": states[0]["step"].clone(),
                "exp_avg": torch.stack([s["exp_avg"] for s in states]),
                "exp_avg_sq": torch.stack([s["exp_avg_sq"] for s in states]),
            }

    def step(self, losses: torch.Tensor, max_grad_norm: float) -> None:
        """Backward of the per-agent losses [k], each agent's gradient clipped to its own
        norm, one Adam step."""
        for p in self.params:
            p.grad = None
        losses.sum().backward()
        k = len(self.nets)
        grads = [p.grad for p in self.params]
        # clip_grad_norm_ per agent, on each agent's own gradients
        norms = torch.stack([torch.linalg.vector_norm(g.reshape(k, -1), dim=1) for g in grads])
        total = torch.linalg.vector_norm(norms, dim=0)
        scale = torch.clamp(max_grad_norm / (total + 1e-6), max=1.0)
        for g in grads:
            g.mul_(scale.view(k, *([1] * (g.dim() - 1))))
        optim.step(self.optimiser)

    @torch.no_grad()
    def write_back(self) -> None:
        per_net = [list(net.parameters()) for net in self.nets]
        for n, stacked in enumerate(self.params):
            state = self.optimiser.state.get(stacked)
            for i, (opt, params) in enumerate(zip(self.optimisers, per_net)):
                params[n].copy_(stacked[i])
                if state:
                    opt.state[params[n]] = {
                        "step": state["step"].clone(),
                        "exp_avg": state["exp_avg"][i].clone(),
                        "exp_avg_sq": state["exp_avg_sq"][i].clone(),
                    }
