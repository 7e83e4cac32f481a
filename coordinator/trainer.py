"""Runners: one base loop (iterations, metrics, checkpoints, progress bar, resume) and one
subclass per transport that differs only in how it collects and trains."""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from tqdm import tqdm

from coordinator.config import RunConfig
from coordinator.rundir import RunDir, rows_per_episode
from node.agent.learner import make_learner
from node.networked.base import drive_in_process
from node.rules.update import compound_factor
from node.stacked import (
    StackedActing,
    stack_groups,
    stacks_acting,
    stacks_actor_updates,
    stacks_critics,
    update_actors_stacked,
    update_critics_stacked,
)
from simulator.diagnostics import CostAlongX
from simulator.env import make_groups
from simulator.interface import group_slices
from simulator.saute import control_budgets


def agent_groups(n: int, per: int) -> list[list[int]]:
    """Agents 0 .. n-1 in consecutive groups of ``per`` (the last may be smaller): the
    agents of each node process of the local cluster, and the hosts the in-process trainer
    stacks within."""
    return [list(range(first, min(first + per, n))) for first in range(0, n, per)]


class BaseRunner:
    """Owns the life cycle; subclasses implement ``collect`` and ``train`` and their state."""

    def __init__(self, cfg: RunConfig, run_dir: RunDir):
        self.cfg, self.run_dir = cfg, run_dir
        self.topology = cfg.topology()
        self.task, self.kappa = self.topology.task, self.topology.kappa
        self.neighbourhoods = self.topology.neighbourhoods
        self.links = cfg.consensus_links(self.topology)  # who mixes with whom, if anyone
        self.iteration = 0
        self.order_rng = np.random.default_rng(cfg.seed)

    # -------------------------------------------------------------- per transport

    def collect(self) -> dict:
        raise NotImplementedError

    def train(self) -> dict:
        raise NotImplementedError

    def runner_state(self) -> dict:
        raise NotImplementedError

    def load_runner_state(self, state: dict) -> None:
        raise NotImplementedError

    # -------------------------------------------------------------- shared

    def iterate(self) -> tuple[dict, float]:
        """One iteration: its metrics and the seconds its rollout took."""
        start = time.perf_counter()
        stats = self.collect()
        rollout = time.perf_counter() - start
        stats.update(self.train())
        return stats, rollout

    def draw_order(self) -> list[int]:
        n = self.task.n_agents
        if self.cfg.order == "fixed":
            return list(range(n))
        return [int(i) for i in self.order_rng.permutation(n)]

    def checkpoint(self) -> dict:
        return {
            "iteration": self.iteration,
            "order_rng": self.order_rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "runner": self.runner_state(),
        }

    def restore(self, state: dict) -> None:
        self.iteration = state["iteration"]
        self.order_rng.bit_generator.state = state["order_rng"]
        torch.set_rng_state(state["torch_rng"])
        self.load_runner_state(state["runner"])

    def run(self, progress: bool = True) -> list[dict]:
        cfg = self.cfg
        total = cfg.iterations
        bar = tqdm(
            total=cfg.steps,
            initial=self.iteration * cfg.steps_per_iteration,
            unit="step",
            unit_scale=True,
            disable=not progress,
            dynamic_ncols=True,
        )
        rows = []
        try:
            while self.iteration < total:
                start = time.perf_counter()
                stats, rollout = self.iterate()
                self.iteration += 1
                wall = time.perf_counter() - start
                row = {
                    "iteration": self.iteration,
                    "env_steps": self.iteration * cfg.steps_per_iteration,
                    **stats,
                    "rollout_s": round(rollout, 4),
                    "wall_time_s": round(wall, 4),
                    "env_steps_per_s": round(cfg.steps_per_iteration / wall, 1),
                }
                self.run_dir.log(row)
                self.run_dir.save_checkpoint(self.checkpoint())
                rows.append(row)
                bar.update(cfg.steps_per_iteration)
                bar.set_postfix(
                    sps=f"{row['env_steps_per_s']:.0f}",
                    reward=_fmt(row["episode_reward"]),
                    cost=_fmt(row["episode_cost_mean"]),
                )
        finally:
            bar.close()
            self.run_dir.close()
        if self.run_dir.read_metrics():
            episode_length = cfg.resolved_episode_length(self.task.episode_length)
            window = rows_per_episode(episode_length, cfg.rollout_length)
            self.run_dir.plot(window, cost_limit=cfg.learner.cost_limit)
        return rows


def episode_stats(returns: list[float], costs: list[list[float]]) -> dict:
    """The rollout part of a metrics row: episodes that ended, their reward and cost."""
    nan = float("nan")
    stats = {
        "episodes": len(returns),
        "episode_reward": float(np.mean(returns)) if returns else nan,
    }
    for i, c in enumerate(costs):
        stats[f"episode_cost.{i}"] = float(np.mean(c)) if c else nan
    per_agent = [stats[f"episode_cost.{i}"] for i in range(len(costs))]
    stats["episode_cost_mean"] = float(np.mean(per_agent)) if returns else nan
    return stats


def cost_geography(parts) -> dict:
    """The rollout's cost by position, merged over the env groups (simulator/diagnostics.py;
    nothing for a task without positions)."""
    parts = [p for p in parts if p is not None]
    return CostAlongX.merge(parts).columns() if parts else {}


def train_stats(order: list[int], per_agent: dict[int, dict]) -> dict:
    """The training part of a metrics row: the order, then every agent's losses and λ."""
    stats: dict = {"order": " ".join(map(str, order))}
    for i in sorted(per_agent):
        for key, value in per_agent[i].items():
            stats[f"{key}.{i}"] = value
    return stats


def _fmt(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.2f}"


class InprocRunner(BaseRunner):
    """The vectorised simulator and every learner in one process. It visits the env groups
    in the order the distributed simulator does, so both give the same numbers."""

    def __init__(self, cfg: RunConfig, run_dir: RunDir):
        super().__init__(cfg, run_dir)
        torch.set_num_threads(cfg.torch_threads)
        self.envs = make_groups(
            self.task,
            cfg.num_envs,
            cfg.env_groups,
            cfg.cost_mode,
            cfg.episode_length,
            cfg.saute_spec(),
        )
        self.slices = group_slices(cfg.num_envs, cfg.env_groups)
        self.learners = [make_learner(cfg, self.topology, i) for i in range(self.task.n_agents)]
        self.states = [e.reset(cfg.seed) for e in self.envs]
        # agents computed together when stacking: one group per actor (and critic)
        # architecture, among the learners whose acting (critic update) is the Learner's
        # own; the others compute alone
        self.acting_stacks = self._stacks(stacks_acting)
        self.critic_stacks = self._stacks(stacks_critics)
        # a simultaneous scheme's actor updates wait for nobody: stacked too
        simultaneous = cfg.preset_spec.simultaneous
        self.actor_stacks = self._stacks(stacks_actor_updates) if simultaneous else []
        self.acting: list[StackedActing] = []
        self._critic_thread = ThreadPoolExecutor(1, thread_name_prefix="critics")

    def iterate(self) -> tuple[dict, float]:
        cpu = time.process_time()
        stats, rollout = super().iterate()
        # every thread of this process: the CPU the cluster's processes spend on the same
        # iteration (bench.cluster compares the two)
        stats["cpu_s"] = round(time.process_time() - cpu, 4)
        return stats, rollout

    def _stacks(self, shared) -> list[list[int]]:
        """The stacks the cluster would form: by shape within each node process of
        ``agents_per_process`` agents (all agents in one where it is unset)."""
        if not (self.cfg.stack_agents and shared(self.learners[0])):
            return []
        n = len(self.learners)
        hosts = agent_groups(n, self.cfg.agents_per_process or n)
        return [stack for host in hosts for stack in stack_groups(self.topology, host)]

    def _act(self, inputs: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        acted: dict[int, tuple] = {}
        for members, acting in zip(self.acting_stacks, self.acting):
            acted.update(zip(members, acting.act([inputs[i] for i in members])))
        return [acted.get(i) or lrn.act(x) for i, (lrn, x) in enumerate(zip(self.learners, inputs))]

    def _timed_critic_updates(self) -> tuple[dict[int, dict], float]:
        torch.set_num_threads(self.cfg.torch_threads)  # the thread's own setting, as the main's
        start = time.perf_counter()
        return self._update_critics(), time.perf_counter() - start

    def _update_critics(self) -> dict[int, dict]:
        stats: dict[int, dict] = {}
        for members in self.critic_stacks:
            group = [self.learners[i] for i in members]
            stats.update(zip(members, update_critics_stacked(group)))
        for i, lrn in enumerate(self.learners):
            if i not in stats:
                stats[i] = lrn.update_critics()
        return dict(sorted(stats.items()))

    def _inputs(self, states: list[np.ndarray]) -> list[np.ndarray]:
        return [self.topology.inputs(states, i) for i in range(self.task.n_agents)]

    def collect(self) -> dict:
        returns, costs = [], [[] for _ in self.learners]
        if self.acting_stacks:  # the actors as the last update left them
            self.acting = [StackedActing([self.learners[i] for i in m]) for m in self.acting_stacks]
        for _ in range(self.cfg.rollout_length):
            for g, (env, copies) in enumerate(zip(self.envs, self.slices)):
                inputs = self._inputs(self.states[g])
                acted = self._act(inputs)
                result = env.step([a for a, _ in acted])
                done = result.done
                finals = self._inputs(result.final_states) if done.any() else inputs
                rewards = self.topology.rewards(result, self.cfg.reward_mode)
                for i, lrn in enumerate(self.learners):
                    lrn.record(
                        inputs[i],
                        acted[i][0],
                        acted[i][1],
                        rewards[i],
                        result.costs[i],
                        result.terminated,
                        done,
                        finals[i],
                        copies,
                    )
                returns += result.episode_return[done].tolist()
                for i in range(len(self.learners)):
                    costs[i] += result.episode_costs[i, done].tolist()
                self.states[g] = result.states
        last = self._inputs(
            [np.concatenate([s[j] for s in self.states]) for j in range(self.task.n_agents)]
        )
        for lrn, x in zip(self.learners, last):
            lrn.prepare(x)
        return {
            **episode_stats(returns, costs),
            **cost_geography(e.take_diagnostics() for e in self.envs),
            **control_budgets(self.envs, costs),
        }

    def train(self) -> dict:
        order = self.draw_order()
        if self.cfg.preset_spec.networked:
            progress = self.cfg.progress(self.iteration + 1)
            per_agent = drive_in_process(self.learners, progress)
            for lrn in self.learners:
                lrn.finish_iteration()
            return train_stats(order, per_agent)
        per_agent: dict[int, dict] = {i: {} for i in range(len(self.learners))}
        sequential = self.cfg.preset_spec.sequential
        start = time.perf_counter()
        # the critics learn from this rollout's returns alone, so they train on a thread of
        # their own beside the actors (as a node process's do between its messages)
        critics = self._critic_thread.submit(self._timed_critic_updates)
        for members in self.actor_stacks:
            group = [self.learners[i] for i in members]
            for i, (_, actor_stats) in zip(members, update_actors_stacked(group)):
                per_agent[i].update(actor_stats)
        stacked = {i for members in self.actor_stacks for i in members}
        factor = None  # M: the product of the ratios of the agents updated so far
        for i in (i for i in order if i not in stacked):
            ratio, actor_stats = self.learners[i].update_actor(factor)
            if sequential:  # as each node passes it on in the token
                factor = compound_factor([f for f in (factor, ratio) if f is not None])
            per_agent[i].update(actor_stats)
        actors_done = time.perf_counter()
        critic_stats, critic_seconds = critics.result()
        for i, stats in critic_stats.items():
            per_agent[i].update(stats)
        for lrn in self.learners:
            lrn.finish_iteration()
        timing = {
            "actor_update_s": round(actors_done - start, 4),
            "critic_update_s": round(critic_seconds, 4),
        }
        return {**train_stats(order, per_agent), **timing}

    def runner_state(self) -> dict:
        return {
            "envs": [e.get_state() for e in self.envs],
            "learners": [lrn.state_dict() for lrn in self.learners],
        }

    def load_runner_state(self, state: dict) -> None:
        if len(state["envs"]) != len(self.envs):
            raise ValueError(
                f"the checkpoint has {len(state['envs'])} env groups, this config "
                f"{len(self.envs)}; resume with the run's own config"
            )
        for env, s in zip(self.envs, state["envs"]):
            env.load_state(s)
        self.states = [e.states() for e in self.envs]
        for lrn, s in zip(self.learners, state["learners"]):
            lrn.load_state_dict(s)
