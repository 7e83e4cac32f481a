"""One agent's Scal-MAPPO-L learner: κ-hop Gaussian actor, reward and cost critics, its
rollout buffer, its Lagrange multiplier. The in-process trainer and the learner process
run this same class.

The κ-hop input of agent i is the concatenation s_j for j in N_i^κ in ascending agent order.
"""

from __future__ import annotations

import threading
from dataclasses import asdict

import numpy as np
import torch
from torch import nn

from node.agent import optim
from node.agent.actors import inference_plan, make_actor, mlp, run_plan
from node.agent.buffer import RolloutBuffer
from node.agent.config import LearnerConfig
from node.agent.critics import critic_stats, value_loss
from node.agent.gae import RunningNorm, gae
from node.rules.lagrange import make_lagrangian
from node.rules.registry import RULES, make_update_rule
from node.rules.update import Batch
from simulator.interface import ActionSpace, Box, Discrete

_INIT_LOCK = threading.Lock()
# the "running" cost advantage's σ̄² moves a tenth of the way to each batch's variance: a
# surge of a few iterations barely moves it, the run's costly start is forgotten in ~20
RUNNING_COST_SCALE_DECAY = 0.9


def make_learner(run, topology, agent: int) -> Learner:
    """Agent ``agent``'s learner for a run (a ``RunConfig``) on its ``Topology``: the one
    place the per-agent seed is derived, so every transport starts from the same numbers.
    The networked presets' learners also know their κ-hop neighbours (and safe-dec-pg's
    the communication graph)."""
    learner_cfg = run.learner_config()
    spec = RULES[learner_cfg.update]
    inputs = {"neighbours": lambda: topology.neighbourhoods[agent], "links": lambda: topology.links}
    extra = {name: inputs[name]() for name in spec.learner_inputs}
    return spec.learner_class()(
        agent,
        topology.input_dim(agent),
        topology.action_spaces[agent],
        learner_cfg,
        seed=run.seed * 10_000 + agent,
        rollout_steps=run.rollout_length,
        num_envs=run.num_envs,
        episode_length=run.resolved_episode_length(topology.task.episode_length),
        **extra,
    )


class Learner:
    def __init__(
        self,
        agent: int,
        obs_dim: int,
        action_space: ActionSpace | int,
        cfg: LearnerConfig,
        seed: int,
        rollout_steps: int,
        num_envs: int,
        episode_length: int = 1000,
    ):
        cfg.validate()
        self.episode_length = episode_length
        self.agent, self.cfg, self.seed = agent, cfg, seed
        act_dim = action_space.dim if isinstance(action_space, Box | Discrete) else action_space
        self.obs_dim, self.act_dim = obs_dim, act_dim
        with _INIT_LOCK:  # torch's global generator: agents hosted in threads take turns
            torch.manual_seed(seed)
            self.actor = make_actor(action_space, obs_dim, cfg)
            self.critic = mlp(obs_dim, cfg.hidden, 1, head_gain=1.0)
            self.cost_critic = mlp(obs_dim, cfg.hidden, 1, head_gain=1.0)
        self.actor_opt = optim.adam(self.actor.parameters(), cfg.actor_lr)
        self.critic_opt = optim.adam(self.critic.parameters(), cfg.critic_lr)
        self.cost_critic_opt = optim.adam(self.cost_critic.parameters(), cfg.critic_lr)
        self.value_norm, self.cost_norm = RunningNorm(), RunningNorm()
        self.cost_variance: float | None = None  # the "running" cost advantage's σ̄²
        self.lagrange = make_lagrangian(cfg.lagrange, cfg.gamma)
        self.update_rule = make_update_rule(cfg)
        self.generator = torch.Generator().manual_seed(seed)
        # actor and critics shuffle with their own generators, so the critic update may run
        # before, after or interleaved with the actor update and give the same numbers
        self.np_rng = np.random.default_rng(seed)
        self.critic_rng = np.random.default_rng([seed, 1])
        self.episode_cost_acc = np.zeros(num_envs)
        self.recent_episode_costs: list[float] = []
        # (cost sum, steps) of the earlier rollouts that J_c's "window" still covers
        self.cost_window: list[tuple[float, int]] = []
        self.buffer = RolloutBuffer(rollout_steps, num_envs, obs_dim, act_dim)
        self._batch: Batch | None = None
        self._critic_job = None
        self._stacked_job = None  # a critic update run by a host's stack (node/host.py)
        self._critic_losses: list[torch.Tensor] = []
        self._critic_clipped: list[torch.Tensor] = []

    # ------------------------------------------------------------------ acting

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sample actions for a batch of κ-hop inputs (one group of copies)."""
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        action, logp = self.actor.sample(x, self.generator)
        return action.numpy(), logp.numpy()

    def record(
        self, obs, actions, logp, reward, cost, terminated, done, final_obs, copies=slice(None)
    ) -> None:
        """Store one step of the copies ``copies``; also tracks this agent's episode costs
        (its J_c)."""
        self.buffer.add(copies, obs, actions, logp, reward, cost, terminated, done, final_obs)
        acc = self.episode_cost_acc[copies]  # a view: updates the accumulator
        acc += cost
        for b in np.flatnonzero(np.asarray(done) > 0):
            self.recent_episode_costs.append(float(acc[b]))
            acc[b] = 0.0

    def episode_cost(self) -> float:
        """J_c (``learner.lagrange.episode_cost``): "episodes", the mean cost of the episodes
        that ended this rollout, or without any the per-step rate scaled to an episode;
        "rate", always the per-step rate of the rollout times the episode length; "window",
        the per-step rate over this rollout and the earlier ones within one episode length
        of steps per copy, times the episode length."""
        mode = self.cfg.lagrange.episode_cost
        if self.recent_episode_costs and mode == "episodes":
            return float(np.mean(self.recent_episode_costs))
        costs = self.buffer.data.costs[: self.buffer.t]
        if mode != "window":
            return float(costs.mean() * self.episode_length)
        total = sum(c for c, _ in self.cost_window) + float(costs.sum())
        steps = sum(n for _, n in self.cost_window) + costs.size
        return total / max(steps, 1) * self.episode_length

    def _slide_cost_window(self) -> None:
        """Keep this rollout's cost in J_c's window, dropping what falls out of it."""
        costs = self.buffer.data.costs[: self.buffer.t]
        rollouts = max(1, -(-self.episode_length // max(self.buffer.t, 1)))  # ceil
        kept = [*self.cost_window, (float(costs.sum()), int(costs.size))]
        self.cost_window = kept[-(rollouts - 1) :] if rollouts > 1 else []

    # ------------------------------------------------------------------ training

    @torch.no_grad()
    def _predict(self, net: nn.Module, obs: np.ndarray) -> np.ndarray:
        """The critic's output, in the normalised units it is trained in."""
        return net(torch.as_tensor(obs, dtype=torch.float32)).squeeze(-1).numpy()

    def _values(self, net: nn.Module, norm: RunningNorm, obs: np.ndarray) -> np.ndarray:
        return norm.denormalize(self._predict(net, obs).astype(np.float64))

    def prepare(self, last_obs: np.ndarray) -> None:
        """After a full rollout: values, GAE for reward and cost, normalised targets. The
        critics' update of the previous iteration is completed first if still pending."""
        if not self.buffer.full:
            raise RuntimeError(f"rollout has {self.buffer.t} of {self.buffer.steps} steps")
        self.finish_critics()
        d, cfg = self.buffer.data, self.cfg
        T, B = d.rewards.shape
        prepared = {}
        for key, net, norm, signal in (
            ("reward", self.critic, self.value_norm, d.rewards),
            ("cost", self.cost_critic, self.cost_norm, d.costs),
        ):
            predicted = self._predict(net, d.obs.reshape(T * B, -1))
            values = norm.denormalize(predicted.astype(np.float64)).reshape(T, B)
            nxt = np.empty_like(values)
            nxt[:-1] = values[1:]
            nxt[-1] = self._values(net, norm, last_obs)
            ended = d.done > 0
            if ended.any():
                nxt[ended] = self._values(net, norm, d.final_obs[ended])
            adv, ret = gae(
                signal.astype(np.float64),
                values,
                nxt,
                d.terminated,
                d.done,
                cfg.gamma,
                cfg.gae_lambda,
            )
            norm.update(ret)
            prepared[f"{key}_advantage"] = adv.reshape(-1)
            prepared[f"{key}_return"] = norm.normalize(ret).reshape(-1)
            prepared[f"{key}_value"] = predicted  # the clipped value loss's anchor
        # copies: the critics may still train on them while the next rollout refills the buffer
        self._batch = Batch(
            obs=torch.tensor(d.obs.reshape(T * B, -1)),
            actions=torch.tensor(d.actions.reshape(T * B, -1)),
            logp=torch.tensor(d.logp.reshape(-1)),
            episode_cost=self.episode_cost(),
            cost_scale=self._running_cost_scale(prepared["cost_advantage"]),
            **prepared,
        )

    def _running_cost_scale(self, cost_advantage: np.ndarray) -> float:
        """σ̄ for ``cost_advantage = "running"``: the moving average of the batches' A_c
        variance, this batch's included (1 under the other modes)."""
        if self.cfg.cost_advantage != "running":
            return 1.0
        var = float(np.var(cost_advantage))
        decay = RUNNING_COST_SCALE_DECAY
        self.cost_variance = (
            var if self.cost_variance is None else (decay * self.cost_variance + (1 - decay) * var)
        )
        return float(np.sqrt(self.cost_variance))

    def _minibatches(self, n: int, rng: np.random.Generator):
        per = max(1, n // self.cfg.minibatches)
        for _ in range(self.cfg.epochs):
            perm = torch.from_numpy(rng.permutation(n))
            for k in range(self.cfg.minibatches):
                idx = perm[k * per : (k + 1) * per]
                if len(idx):
                    yield idx

    def start_critics(self) -> None:
        """Queue this iteration's critic update; run it with ``critic_step`` (one minibatch
        at a time, e.g. while waiting for messages) or ``finish_critics``."""
        self._critic_job = self._critic_minibatches(self._batch)
        self._critic_losses, self._critic_clipped = [], []

    def _critic_minibatches(self, batch: Batch):
        def tensor(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float32)

        cfg = self.cfg
        critics = (
            (
                self.critic,
                self.critic_opt,
                tensor(batch.reward_return),
                tensor(batch.reward_value),
                cfg.value_clip,
            ),
            (
                self.cost_critic,
                self.cost_critic_opt,
                tensor(batch.cost_return),
                tensor(batch.cost_value),
                cfg.cost_value_clip,
            ),
        )
        plans = [inference_plan(net) for net, *_ in critics]  # net(x) without nn.Module's calls
        for idx in self._minibatches(len(batch), self.critic_rng):
            obs = batch.obs[idx]
            losses, clipped = [], []
            for (net, opt, target, anchor, clip), plan in zip(critics, plans):
                pred = run_plan(plan, obs).squeeze(-1)
                loss = value_loss(pred, target[idx], anchor[idx], clip, cfg.huber_delta).mean()
                opt.zero_grad()
                (self.cfg.value_coef * loss).backward()
                optim.clip_grad_norm(net.parameters(), self.cfg.max_grad_norm)
                optim.step(opt)
                losses.append(loss.detach())
                # the samples whose prediction the clip held back
                moved = (pred.detach() - anchor[idx]).abs()
                clipped.append((moved > clip).float().mean() if clip > 0 else torch.tensor(0.0))
            self._critic_losses.append(torch.stack(losses))
            self._critic_clipped.append(torch.stack(clipped))
            yield

    @property
    def critics_pending(self) -> bool:
        return self._critic_job is not None or self._stacked_job is not None

    def critic_step(self) -> bool:
        """One critic minibatch; False when there was none left (the update is complete)."""
        if self._critic_job is None:
            return False
        if next(self._critic_job, StopIteration) is StopIteration:
            self._critic_job = None
            return False
        return True

    @property
    def critics_ready(self) -> bool:
        """Whether ``finish_critics`` would return at once or do the work itself, rather than
        wait on a stacked update elsewhere (``critics_elsewhere``) still running."""
        return self._stacked_job is None or self._stacked_job.done.is_set()

    def critics_elsewhere(self, job) -> None:
        """This iteration's critic update runs elsewhere (a host's stack, node/host.py): it
        is complete when ``job.result(agent)`` returns this agent's statistics."""
        self._stacked_job = job

    def finish_critics(self) -> dict:
        """Run what is left of the queued critic update (or wait for the stacked one); its
        mean losses."""
        if self._stacked_job is not None:
            job, self._stacked_job = self._stacked_job, None
            return job.result(self.agent)
        while self.critic_step():
            pass
        if not self._critic_losses:
            return {}
        stats = critic_stats(self._critic_losses, self._critic_clipped)
        self._critic_losses, self._critic_clipped = [], []
        return stats

    def update_critics(self) -> dict:
        self.start_critics()
        return self.finish_critics()

    def update_actor(self, factor: np.ndarray | None) -> tuple[np.ndarray, dict]:
        """The actor update of this agent's rule, weighted by the sequential factor M (ones
        when None). Returns this agent's ratio π_new/π_old on the whole batch (for the
        next agent's M)."""
        minibatches = self.actor_minibatches()
        lambda_before = self.lagrange.value
        ratio, stats = self.update_rule.update(
            self.actor, self.actor_opt, self._batch, factor, minibatches, self.lagrange
        )
        return ratio, self.actor_update_stats(stats, lambda_before)

    def actor_minibatches(self):
        """This update's minibatches (drawn from the agent's own generator as they are
        taken)."""
        return self._minibatches(len(self._batch), self.np_rng)

    def actor_update_stats(self, stats: dict, lambda_before: float) -> dict:
        """An actor update's statistics, with where a surge comes from: λ as the iteration
        found it and as it leaves it, and the cost advantage's spread before its
        normalisation divides it out."""
        batch = self._batch
        stats["lambda_before"] = lambda_before
        stats["lambda"] = self.lagrange.value
        stats["episode_cost_jc"] = batch.episode_cost
        stats["cost_advantage_std"] = float(np.std(batch.cost_advantage))
        return stats

    def finish_iteration(self) -> None:
        """Ready for the next rollout (a queued critic update may still be running)."""
        self._slide_cost_window()
        self.buffer.clear()
        self.recent_episode_costs = []
        self._batch = None

    # ------------------------------------------------------------------ checkpoints

    def actor_state(self) -> dict:
        """What the actor side owns: fixed from the end of the actor update until the next."""
        return {
            "actor": self.actor.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "lagrange": self.lagrange.state_dict(),
            "generator": self.generator.get_state(),
            "np_rng": self.np_rng.bit_generator.state,
            "episode_cost_acc": self.episode_cost_acc.copy(),
            "cost_window": list(self.cost_window),
            "cost_variance": self.cost_variance,
        }

    def critic_state(self) -> dict:
        """What the critic side owns (complete once the queued critic update has run)."""
        return {
            "critic": self.critic.state_dict(),
            "cost_critic": self.cost_critic.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "cost_critic_opt": self.cost_critic_opt.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "cost_norm": self.cost_norm.state_dict(),
            "critic_rng": self.critic_rng.bit_generator.state,
        }

    def state_dict(self, actor_state: dict | None = None) -> dict:
        """The full checkpoint; ``actor_state`` (an earlier ``actor_state()``) stands in for
        the current one when the critics finished after the actor side moved on."""
        if self.critics_pending:
            raise RuntimeError("finish the queued critic update before checkpointing")
        return {
            "agent": self.agent,
            "config": asdict(self.cfg),
            **(actor_state or self.actor_state()),
            **self.critic_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        if state["agent"] != self.agent:
            raise ValueError(f"checkpoint is of agent {state['agent']}, not {self.agent}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.cost_critic.load_state_dict(state["cost_critic"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.cost_critic_opt.load_state_dict(state["cost_critic_opt"])
        self.value_norm.load_state_dict(state["value_norm"])
        self.cost_norm.load_state_dict(state["cost_norm"])
        self.lagrange.load_state_dict(state["lagrange"])
        self.generator.set_state(state["generator"])
        self.np_rng.bit_generator.state = state["np_rng"]
        self.critic_rng.bit_generator.state = state["critic_rng"]
        self.episode_cost_acc = state["episode_cost_acc"].copy()
        self.cost_window = [tuple(w) for w in state.get("cost_window", [])]
        self.cost_variance = state.get("cost_variance")

    def parameters_vector(self) -> np.ndarray:
        nets = (self.actor, self.critic, self.cost_critic)
        return torch.cat([p.detach().reshape(-1) for n in nets for p in n.parameters()]).numpy()
