"""The policies: a diagonal Gaussian for Box actions and a categorical one for Discrete
actions, both on the reference network. The learner picks one from the agent's action
space (``make_actor``); the update rules use only ``log_prob`` and ``entropy``."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

from node.agent.backprop import PlanTape
from node.agent.config import LearnerConfig
from node.rules.fisher import PlanJacobian
from node.rules.registry import RULES
from simulator.interface import ActionSpace, Box, Discrete

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _linear(inp: int, out: int, gain: float) -> nn.Linear:
    layer = nn.Linear(inp, out)
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(inp: int, hidden: int, out: int, head_gain: float) -> nn.Sequential:
    """The reference network (MAPPO's MLPBase with layer_N = 1): LayerNorm on the input, two
    hidden layers Linear → ReLU → LayerNorm with orthogonal weights of gain √2, zero biases,
    and an orthogonal head of gain ``head_gain`` (0.01 for the action mean, 1 for values)."""
    relu_gain = nn.init.calculate_gain("relu")
    return nn.Sequential(
        nn.LayerNorm(inp),
        _linear(inp, hidden, relu_gain),
        nn.ReLU(),
        nn.LayerNorm(hidden),
        _linear(hidden, hidden, relu_gain),
        nn.ReLU(),
        nn.LayerNorm(hidden),
        _linear(hidden, out, head_gain),
    )


Plan = list[tuple[Callable, tuple]]


def inference_plan(net: nn.Module) -> Plan:
    """``net`` (an ``mlp`` or one Linear) as (function, arguments after the input) per
    layer, holding the layers' own parameters: ``run_plan`` is then bit for bit ``net(x)``
    without nn.Module's per-call overhead, about 40% of an action's inference at B = 16;
    the actors run their forward passes, acting and training, through it.
    The parameters change in place (optimisers, ``load_state_dict``, the trust-region line
    search), so the plan follows them; a deepcopy of the actor copies it consistently."""
    plan: Plan = []
    for layer in net if isinstance(net, nn.Sequential) else [net]:
        if isinstance(layer, nn.Linear):
            plan.append((F.linear, (layer.weight, layer.bias)))
        elif isinstance(layer, nn.LayerNorm):
            args = (layer.normalized_shape, layer.weight, layer.bias, layer.eps)
            plan.append((F.layer_norm, args))
        elif isinstance(layer, nn.ReLU):
            plan.append((torch.relu, ()))
        else:
            raise TypeError(f"no inference plan for a {type(layer).__name__} layer")
    return plan


def run_plan(plan: Plan, x: torch.Tensor) -> torch.Tensor:
    for fn, args in plan:
        x = fn(x, *args)
    return x


class GaussianActor(nn.Module):
    """Diagonal Gaussian policy; std = y_coef · sigmoid(param / x_coef) (HARL's form).

    The log-density and entropy are written out rather than built through
    ``torch.distributions``: the update runs 200 minibatches per iteration on tiny tensors,
    where per-op overhead is the cost."""

    def __init__(self, inp: int, act: int, cfg: LearnerConfig):
        super().__init__()
        self.mean = mlp(inp, cfg.hidden, act, head_gain=0.01)
        self.std_param = nn.Parameter(torch.full((act,), cfg.std_x_coef))
        self.x_coef, self.y_coef = cfg.std_x_coef, cfg.std_y_coef
        self._plan = inference_plan(self.mean)

    def log_std(self) -> torch.Tensor:
        return self.log_std_of(self.std_param)

    def log_std_of(self, std_param: torch.Tensor) -> torch.Tensor:
        """log σ of a std parameter (this actor's, or a stack's [k, act])."""
        return torch.log(self.y_coef * torch.sigmoid(std_param / self.x_coef))

    def sample(self, obs: torch.Tensor, generator: torch.Generator):
        """Actions [B, act] and their log-probabilities [B]."""
        mean, log_std = run_plan(self._plan, obs), self.log_std()
        noise = torch.randn(mean.shape, generator=generator)
        action = mean + torch.exp(log_std) * noise
        return action, gaussian_log_prob(mean, log_std, action)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        return run_plan(self._plan, obs)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Summed over action dimensions: log π(a | s) per sample."""
        return gaussian_log_prob(run_plan(self._plan, obs), self.log_std(), actions)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """Entropy of the Gaussian (the same for every state)."""
        return gaussian_entropy(self.log_std())

    def tape(self, obs: torch.Tensor, actions: torch.Tensor) -> GaussianTape:
        return GaussianTape(self, obs, actions)

    @torch.no_grad()
    def snapshot(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy at ``obs`` as it is now (mean, log σ), to measure a step against."""
        return run_plan(self._plan, obs), self.log_std()

    def kl_from(self, old: tuple[torch.Tensor, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """KL(π_old ‖ π) per state, summed over action dimensions (analytic)."""
        old_mean, old_log_std = old
        mean, log_std = run_plan(self._plan, obs), self.log_std()
        var_ratio = torch.exp(2 * (old_log_std - log_std))
        shift = ((mean - old_mean) * torch.exp(-log_std)).square()
        return 0.5 * (var_ratio + shift - 1).sum(-1) + (log_std - old_log_std).sum()

    @torch.no_grad()
    def fisher_product(self, obs: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """V [k, P] ↦ F V: F the Fisher matrix at ``obs`` (the Hessian of the mean
        KL(π_now ‖ π) at π_now) in ``parameters()`` order, σ's parameter first. The KL's
        Hessian is 1/σ² in the mean and 2 in log σ, whatever the state (node/rules/fisher.py)."""
        jacobian = PlanJacobian(self._plan, obs)
        weight = torch.exp(-2 * self.log_std()) / len(obs)
        dlog_std = (1 - torch.sigmoid(self.std_param / self.x_coef)) / self.x_coef
        std_diag, k = 2 * dlog_std.square(), self.std_param.numel()

        def product(v: torch.Tensor) -> torch.Tensor:
            mean_part = jacobian.vjp(jacobian.jvp(v[:, k:]) * weight)
            return torch.cat([v[:, :k] * std_diag, mean_part], dim=1)

        return product


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """A diagonal Gaussian's entropy from its log σ, summed over the last dimension."""
    return (log_std + 0.5 + _HALF_LOG_2PI).sum(-1)


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return _log_prob_of_z((x - mean) * torch.exp(-log_std), log_std)


def _log_prob_of_z(z: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """A diagonal Gaussian's log-density at the standardised point z = (x − μ)/σ."""
    return (-0.5 * z.square() - log_std).sum(-1) - _HALF_LOG_2PI * z.shape[-1]


class CategoricalActor(nn.Module):
    """A softmax policy over n actions; the action is one integer column [B, 1]. Its logits
    are an MLP, or a linear map of the input for the rules that learn one."""

    def __init__(self, inp: int, n: int, cfg: LearnerConfig):
        super().__init__()
        if RULES[cfg.update].linear_policy:
            self.logits = nn.Linear(inp, n)
        else:
            self.logits = mlp(inp, cfg.hidden, n, head_gain=0.01)
        self._plan = inference_plan(self.logits)

    def sample(self, obs: torch.Tensor, generator: torch.Generator):
        log_p = torch.log_softmax(run_plan(self._plan, obs), dim=-1)
        action = torch.multinomial(log_p.exp(), 1, generator=generator)
        return action, log_p.gather(-1, action).squeeze(-1)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        return run_plan(self._plan, obs).argmax(-1, keepdim=True)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        log_p = torch.log_softmax(run_plan(self._plan, obs), dim=-1)
        return log_p.gather(-1, actions.long()).squeeze(-1)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean entropy over the states given."""
        log_p = torch.log_softmax(run_plan(self._plan, obs), dim=-1)
        return -(log_p.exp() * log_p).sum(-1).mean()

    def tape(self, obs: torch.Tensor, actions: torch.Tensor) -> CategoricalTape:
        return CategoricalTape(self, obs, actions)

    @torch.no_grad()
    def snapshot(self, obs: torch.Tensor) -> torch.Tensor:
        """The policy at ``obs`` as it is now (log-probabilities)."""
        return torch.log_softmax(run_plan(self._plan, obs), dim=-1)

    def kl_from(self, old: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """KL(π_old ‖ π) per state."""
        log_p = torch.log_softmax(run_plan(self._plan, obs), dim=-1)
        return (old.exp() * (old - log_p)).sum(-1)

    @torch.no_grad()
    def fisher_product(self, obs: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """V [k, P] ↦ F V, as GaussianActor's; the KL's Hessian in the logits is
        diag(p) − ppᵀ."""
        jacobian = PlanJacobian(self._plan, obs)
        probs = torch.softmax(jacobian.output, dim=-1)
        p = probs / len(obs)  # the mean over the batch's states

        def product(v: torch.Tensor) -> torch.Tensor:
            u = jacobian.jvp(v)
            return jacobian.vjp(p * u - p * (probs * u).sum(-1, keepdim=True))

        return product


class GaussianTape:
    """The policy at a minibatch: ``logp`` [n] of its actions, the ``entropy``, and the
    gradient in ``parameters()`` (σ's parameter first) of a loss whose derivatives in them
    are given."""

    @torch.no_grad()
    def __init__(self, actor: GaussianActor, obs: torch.Tensor, actions: torch.Tensor):
        self.net = PlanTape(actor._plan, obs)
        log_std = actor.log_std()
        self.inv_std = torch.exp(-log_std)
        self.z = (actions - self.net.output) * self.inv_std
        self.logp = _log_prob_of_z(self.z, log_std)
        self.entropy = gaussian_entropy(log_std)
        self.dlog_std = (1 - torch.sigmoid(actor.std_param / actor.x_coef)) / actor.x_coef

    @torch.no_grad()
    def gradient(self, d_logp: torch.Tensor, d_entropy: float) -> list[torch.Tensor]:
        """∂L/∂θ for ∂L/∂logp = ``d_logp`` per sample and ∂L/∂entropy = ``d_entropy``."""
        d = d_logp[:, None]
        d_log_std = (d * (self.z.square() - 1)).sum(0) + d_entropy
        return [d_log_std * self.dlog_std, *self.net.gradient(d * self.z * self.inv_std)]


class CategoricalTape:
    """As ``GaussianTape``, for the softmax policy; its entropy is the minibatch's mean."""

    @torch.no_grad()
    def __init__(self, actor: CategoricalActor, obs: torch.Tensor, actions: torch.Tensor):
        self.net = PlanTape(actor._plan, obs)
        self.log_p = torch.log_softmax(self.net.output, dim=-1)
        self.p = self.log_p.exp()
        self.per_state_entropy = -(self.p * self.log_p).sum(-1)
        self.entropy = self.per_state_entropy.mean()
        self.actions = actions.long()
        self.logp = self.log_p.gather(-1, self.actions).squeeze(-1)

    @torch.no_grad()
    def gradient(self, d_logp: torch.Tensor, d_entropy: float) -> list[torch.Tensor]:
        """∂L/∂θ for ∂L/∂logp = ``d_logp`` per sample and ∂L/∂entropy = ``d_entropy``:
        ∂logp/∂z = onehot(a) − p and ∂H/∂z = −p (log p + H) per state, H averaged."""
        entropy_part = (d_entropy / len(self.logp)) * (self.log_p + self.per_state_entropy[:, None])
        d_logits = -self.p * (d_logp[:, None] + entropy_part)
        d_logits.scatter_add_(1, self.actions, d_logp[:, None])
        return self.net.gradient(d_logits)


Actor = GaussianActor | CategoricalActor


def make_actor(space: ActionSpace | int, inp: int, cfg: LearnerConfig) -> Actor:
    """The policy for an action space; an int is a Box of that many dimensions."""
    if isinstance(space, Discrete):
        return CategoricalActor(inp, space.n, cfg)
    return GaussianActor(inp, space.dim if isinstance(space, Box) else int(space), cfg)
