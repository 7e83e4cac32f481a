"""Ying et al.'s scalable primal-dual actor-critic (NeurIPS 2023) for one agent, after their
``main_wireless.py`` (docs/algorithm.md "primal-dual-ac" lists where we differ).

Per iteration, agent i:

1. sends its actions of the rollout to its κ-hop neighbours and receives theirs;
2. estimates the discounted occupancy λ̂_i of its own actions, the constraint value
   (g_i = ½(1−γ)²‖λ̂_i‖² over the sending actions, or −J_c for a cumulative cost), the dual
   μ_i = max(0, η_μ·shortfall) and the shadow reward, and trains twin truncated Q-critics
   Q_i(s_{N_i}, a_{N_i}) of its reward and of the shadow reward (Polyak targets);
3. sends its score Q_r + μ_i·Q_g on every sample to its neighbours and receives theirs;
4. takes one policy-gradient step on the κ-hop mean of the scores.

``networked_update`` is that sequence as a coroutine: the in-process runner drives every
agent's in lockstep, the learner process drives its own over the bus.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from node.agent import optim
from node.agent.actors import mlp
from node.agent.learner import _INIT_LOCK
from node.networked.base import Exchange, NetworkedLearner


def occupancy(
    actions: np.ndarray, phase: np.ndarray, gamma: float, n_actions: int, episodes: float
) -> np.ndarray:
    """λ̂(a): per episode, Σ_t γ^t 1{a_t = a} (t the step within its episode), averaged over
    the ``episodes`` the samples make up."""
    weights = gamma ** phase.astype(np.float64)
    return np.bincount(actions, weights=weights, minlength=n_actions) / max(episodes, 1e-12)


def utility(sending: np.ndarray, gamma: float) -> float:
    """g = ½(1−γ)² Σ_a λ̂(a)² over the sending actions (λ̂(0) set to 0 beforehand)."""
    return float(0.5 * (1 - gamma) ** 2 * np.square(sending).sum())


def dual_multiplier(value: float, rhs: float, eta: float) -> float:
    """μ = max(0, η(c − G)) for a constraint G ≥ c: the best response of the dual under a
    quadratic regulariser 1/η (the reference keeps no memory of the previous μ)."""
    return max(0.0, eta * (rhs - value))


def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        t, s = list(target.parameters()), list(source.parameters())
        torch._foreach_lerp_(t, s, tau)


class TwinQ:
    """Two Q-networks of one signal, each with its own Polyak target, optimiser and gradient
    clip; a value is the smaller of the two."""

    def __init__(self, inp: int, n_actions: int, hidden: int, lr: float):
        self.nets = [mlp(inp, hidden, n_actions, head_gain=1.0) for _ in range(2)]
        self.targets = [copy.deepcopy(net).requires_grad_(False) for net in self.nets]
        self.opts = [optim.adam(net.parameters(), lr) for net in self.nets]

    @staticmethod
    def _pick(nets, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.min(*(net(x).gather(-1, a).squeeze(-1) for net in nets))

    @torch.no_grad()
    def value(self, x: torch.Tensor, a: torch.Tensor, target: bool = False) -> torch.Tensor:
        return self._pick(self.targets if target else self.nets, x, a)

    def step(self, x, a, y, max_grad_norm: float, tau: float) -> float:
        losses = []
        for net, opt, tgt in zip(self.nets, self.opts, self.targets):
            loss = nn.functional.mse_loss(net(x).gather(-1, a).squeeze(-1), y)
            opt.zero_grad()
            loss.backward()
            optim.clip_grad_norm(net.parameters(), max_grad_norm)
            optim.step(opt)
            polyak(tgt, net, tau)
            losses.append(loss.detach())
        return float(torch.stack(losses).mean())

    def state_dict(self) -> dict:
        return {
            "nets": [n.state_dict() for n in self.nets],
            "targets": [t.state_dict() for t in self.targets],
            "opts": [o.state_dict() for o in self.opts],
        }

    def load_state_dict(self, state: dict) -> None:
        for n, t, o, ns, ts, os_ in zip(
            self.nets, self.targets, self.opts, state["nets"], state["targets"], state["opts"]
        ):
            n.load_state_dict(ns)
            t.load_state_dict(ts)
            o.load_state_dict(os_)


class PrimalDualLearner(NetworkedLearner):
    """A Learner whose critics are the twin truncated Q-critics of the reward and the
    shadow reward, and whose actor step follows the κ-hop mean score. It keeps the Learner's
    acting, buffer and J_c; ``neighbours`` are N_i^κ in ascending order, i included."""

    def __init__(self, *args, neighbours: tuple[int, ...], **kwargs):
        """The Learner's arguments (``agent, obs_dim, action_space, cfg, seed, ...``)."""
        super().__init__(*args, neighbours=neighbours, **kwargs)
        agent, obs_dim, cfg, seed = self.agent, self.obs_dim, self.cfg, self.seed
        self.others = tuple(j for j in self.neighbours if j != agent)
        inp = obs_dim + len(self.others) * self.n_actions
        with _INIT_LOCK:  # a seed of their own, apart from the actor's
            torch.manual_seed(int(np.random.SeedSequence([seed, 2]).generate_state(1)[0]))
            self.q_reward = TwinQ(inp, self.n_actions, cfg.hidden, cfg.critic_lr)
            self.q_shadow = TwinQ(inp, self.n_actions, cfg.hidden, cfg.critic_lr)
        self.phase_acc = np.zeros(self.buffer.envs, dtype=np.int64)  # step within the episode
        self.phase = np.zeros((self.buffer.steps, self.buffer.envs), dtype=np.int64)
        self._data: dict | None = None

    # ------------------------------------------------------------------ rollout

    def record(
        self, obs, actions, logp, reward, cost, terminated, done, final_obs, copies=slice(None)
    ) -> None:
        t = int(self.buffer.rows[copies][0])
        super().record(obs, actions, logp, reward, cost, terminated, done, final_obs, copies)
        acc = self.phase_acc[copies]
        self.phase[t, copies] = acc
        acc += 1
        acc[np.asarray(done) > 0] = 0

    def prepare(self, last_obs: np.ndarray) -> None:
        """The rollout as flat samples, with what each needs of its successor."""
        if not self.buffer.full:
            raise RuntimeError(f"rollout has {self.buffer.t} of {self.buffer.steps} steps")
        d = self.buffer.data
        T, B = d.rewards.shape
        done = d.done > 0
        # the successor of (t, b) is (t + 1, b); past the rollout's end it is unknown, and
        # an episode's end has none (its horizon ends the return)
        has_next = np.zeros((T, B), bool)
        has_next[:-1] = ~done[:-1]
        usable = has_next | done
        self._data = {
            "obs": torch.tensor(d.obs.reshape(T * B, -1)),
            "actions": d.actions.reshape(T * B).astype(np.int64),
            "rewards": d.rewards.reshape(-1).astype(np.float32),
            "costs": d.costs.reshape(-1).astype(np.float32),
            "phase": self.phase.reshape(-1).copy(),
            "has_next": has_next.reshape(-1),
            "usable": usable.reshape(-1),
            "shape": (T, B),
            "episode_cost": self.episode_cost(),
        }

    def own_actions(self) -> np.ndarray:
        return self._data["actions"]

    # ------------------------------------------------------------------ critics, dual

    def _constraint(self, data: dict) -> tuple[float, float, np.ndarray]:
        """(constraint value G_i, its lower bound c, the shadow reward per sample)."""
        pd, gamma, actions = self.cfg.primal_dual, self.cfg.gamma, data["actions"]
        if pd.constraint == "cost":
            # J_c ≤ d as −J_c/L ≥ −d/L: per-step units, as the utility's are
            length = self.episode_length
            return -data["episode_cost"] / length, -self.cfg.cost_limit / length, -data["costs"]
        episodes = len(actions) / self.episode_length
        occ = occupancy(actions, data["phase"], gamma, self.n_actions, episodes)
        occ[0] = 0.0  # "don't send" is no part of the utility
        shadow = ((1 - gamma) ** 2 * occ[actions]).astype(np.float32)
        return utility(occ, gamma), pd.rhs, shadow

    def _q_inputs(self, obs: torch.Tensor, actions: dict[int, np.ndarray]) -> torch.Tensor:
        onehots = [
            nn.functional.one_hot(torch.from_numpy(actions[j]), self.n_actions).float()
            for j in self.others
        ]
        return torch.cat([obs, *onehots], dim=-1)

    def evaluate(self, neighbour_actions: dict[int, np.ndarray]) -> tuple[np.ndarray, dict]:
        """Train the critics on this rollout; this agent's score Q_r + μ·Q_g on every sample
        (for its neighbours' actor steps) and the statistics."""
        data, cfg, pd = self._data, self.cfg, self.cfg.primal_dual
        value, rhs, shadow = self._constraint(data)
        mu = dual_multiplier(value, rhs, pd.eta_mu)
        x = self._q_inputs(data["obs"], neighbour_actions)
        a = torch.from_numpy(data["actions"]).unsqueeze(-1)
        T, B = data["shape"]
        nxt = torch.arange(T * B) + B  # flat index of (t + 1, b)
        nxt = torch.where(torch.from_numpy(data["has_next"]), nxt, 0)
        bootstrap = torch.from_numpy(data["has_next"].astype(np.float32)) * cfg.gamma
        usable = np.flatnonzero(data["usable"])
        losses = {"q_reward_loss": [], "q_shadow_loss": []}
        signals = (
            ("q_reward_loss", self.q_reward, torch.from_numpy(data["rewards"])),
            ("q_shadow_loss", self.q_shadow, torch.from_numpy(shadow)),
        )
        for idx in self._minibatches(len(usable), self.critic_rng):
            rows = torch.from_numpy(usable[idx.numpy()])
            for name, q, reward in signals:
                y = reward[rows] + bootstrap[rows] * q.value(x[nxt[rows]], a[nxt[rows]], True)
                losses[name].append(q.step(x[rows], a[rows], y, cfg.max_grad_norm, pd.tau))
        score = self.q_reward.value(x, a) + mu * self.q_shadow.value(x, a)
        stats = {name: float(np.mean(v)) for name, v in losses.items()}
        stats.update({"constraint": value, "mu": mu, "violation": max(0.0, rhs - value)})
        return score.numpy().astype(np.float64), stats

    # ------------------------------------------------------------------ actor

    def update_actor_scores(self, scores: dict[int, np.ndarray], progress: float) -> dict:
        """One policy-gradient step on −mean(score · log π(a_i | s)), the score the κ-hop
        mean of the neighbours' (i's own included), blended toward i's own term over the
        first ``own_score_fraction`` of the run (``progress`` in [0, 1))."""
        data, cfg = self._data, self.cfg
        score = np.mean([scores[j] for j in self.neighbours], axis=0)
        span = cfg.primal_dual.own_score_fraction
        own = max(0.0, (span - progress) / span) if span > 0 else 0.0
        score = (1 - own) * score + own * scores[self.agent]
        actions = torch.from_numpy(data["actions"]).unsqueeze(-1)
        stats = self.update_rule.step(self.actor, self.actor_opt, data["obs"], actions, score)
        return {**stats, "own_weight": own, "episode_cost_jc": data["episode_cost"]}

    # ------------------------------------------------------------------ the exchange

    def sources(self, phase: str) -> tuple[int, ...]:
        """Whose message of ``phase`` this agent needs (itself included): N_i^κ."""
        return self.neighbours

    def exchange(self, progress: float) -> Exchange:
        return networked_update(self, progress)

    # ------------------------------------------------------------------ checkpoints

    def actor_state(self) -> dict:
        return {**super().actor_state(), "phase_acc": self.phase_acc.copy()}

    def critic_state(self) -> dict:
        return {
            **super().critic_state(),
            "q_reward": self.q_reward.state_dict(),
            "q_shadow": self.q_shadow.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.phase_acc = state["phase_acc"].copy()
        self.q_reward.load_state_dict(state["q_reward"])
        self.q_shadow.load_state_dict(state["q_shadow"])

    def parameters_vector(self) -> np.ndarray:
        nets = [self.actor, *self.q_reward.nets, *self.q_shadow.nets]
        return torch.cat([p.detach().reshape(-1) for n in nets for p in n.parameters()]).numpy()


def networked_update(learner: PrimalDualLearner, progress: float) -> Exchange:
    """One agent's update of an iteration as a coroutine: it yields (phase, what it sends
    its κ-hop neighbours) and is sent back {j: what neighbour j sent} for every j in N_i^κ
    (its own included); it returns the update's statistics."""
    actions = yield "actions", learner.own_actions()
    score, stats = learner.evaluate(actions)
    scores = yield "scores", score
    stats.update(learner.update_actor_scores(scores, progress))
    return stats
