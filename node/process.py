"""The learner process of agent i: receives exactly the states of N_i^κ, acts, and takes its
turn in the sequential update when the token reaches it.

States come per (step, env group); the node acts on a group as soon as all of its κ-hop
states for that group are in, so its inference overlaps the simulator's physics of the
other group. At the end of a rollout it records the last group, waits for the token
``token/i`` = (iteration, order, position, factor M over the T·B samples), updates its
actor, sends M·r_i to the next agent in the order (the last one to the coordinator), and
acts for the next rollout. Its critic update then runs one minibatch at a time whenever
no message is waiting, overlapping the other agents' updates and the next rollout; when
it is done the node reports its losses, λ and traffic counters and saves its checkpoint.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from bus.checks import columns_problem, consensus_check, group_problem, peer_check, token_check
from bus.control import (
    START,
    IterationStore,
    Position,
    Stall,
    agent_list,
    rewind_from,
    run_role,
)
from bus.keys import COORDINATOR, SIMULATOR
from bus.session import Bus
from bus.traffic import CpuSplit, cpu_seconds, peak_rss_mb, zenoh_cpu_seconds
from node.agent.learner import Learner, make_learner
from node.host import HostStacks, host_stacks
from node.rules.registry import RULES
from node.rules.update import compound_factor
from node.stacked import stacks_acting, stacks_actor_updates, stacks_critics
from simulator.interface import group_slices


def run_node(
    bus: Bus,
    agent: int,
    cfg,
    topology,
    save_dir: Path | None = None,
    position: Position = START,
    hosted: tuple[int, ...] | None = None,
) -> None:
    """Run agent ``agent`` of the run ``cfg`` (a RunConfig) on its ``topology`` (a
    simulator.catalog.Topology) from ``position`` to the end; on a rewind, reload the state
    of the iteration it names and run again from there. ``hosted``: every agent of this
    process (itself alone where None), stacked with it under ``stack_agents``."""
    torch.set_num_threads(cfg.torch_threads)
    hood, state_dims = topology.neighbourhoods[agent], topology.state_dims
    sizes = [c.stop - c.start for c in group_slices(cfg.num_envs, cfg.env_groups)]
    last_seq = cfg.iterations * cfg.rollout_length
    for j in hood:
        bus.guard.expect(bus.keys.state(j), _state_check(sizes, last_seq, state_dims[j]))
        bus.subscribe(bus.keys.state(j))
    check = token_check(agent, len(state_dims), cfg.steps_per_iteration)
    bus.guard.expect(bus.keys.token(agent), check)
    bus.subscribe(bus.keys.token(agent))
    peer_phases = RULES[cfg.preset_spec.update].phases_on("peer")
    if peer_phases:  # the κ-hop neighbours' values
        space = topology.action_spaces[agent]
        samples, n_actions = cfg.steps_per_iteration, getattr(space, "n", 0)
        vet = peer_check(samples, n_actions, cfg.iterations, peer_phases)
        for j in hood:
            if j != agent:
                bus.guard.expect(bus.keys.peer(j), vet)
                bus.subscribe(bus.keys.peer(j))
    links = cfg.consensus_links(topology)
    if links is not None:  # the graph neighbours' copies of the joint policy
        vet = consensus_check(cfg.consensus_length(topology), cfg.iterations)
        for j in links[agent]:
            if j != agent:
                bus.guard.expect(bus.keys.consensus(j), vet)
                bus.subscribe(bus.keys.consensus(j))
    bus.subscribe(bus.keys.ctl("stop"))
    bus.subscribe(bus.keys.ctl("rewind"))
    bus.declare_alive("node", agent)
    store = IterationStore(save_dir, f"agent_{agent}", "pt", f"node {agent}")

    host = host_stacks(hosted or (agent,), topology) if cfg.stack_agents else None

    def start(position: Position):
        learner = make_learner(cfg, topology, agent)
        if position.iteration > 0:
            state = torch.load(store.existing(position.iteration), weights_only=False)
            learner.load_state_dict(state)
        return _Node(bus, learner, cfg, topology, store, position.iteration, host).run

    run_role(bus, f"node {agent}", agent, position, start, cfg.startup_timeout_s)


def _state_check(sizes: list[int], last_seq: int, dim: int):
    def check(msg: dict, _header) -> str | None:
        return (
            group_problem(msg, sizes, last_seq)
            or columns_problem(msg, "state", dim)
            or columns_problem(msg, "final", dim)
        )

    return check


class _Node:
    def __init__(
        self, bus: Bus, learner: Learner, cfg, topology, store, first: int, host: HostStacks | None
    ):
        self.bus, self.learner, self.cfg, self.topology = bus, learner, cfg, topology
        # the host's stacks, where they compute this learner's acting (critic update)
        shared = host is not None
        self.stacked_acting = shared and stacks_acting(learner)
        self.stacked_critics = shared and stacks_critics(learner)
        simultaneous = cfg.preset_spec.simultaneous  # M is 1: nobody's update waits
        self.stacked_actor = shared and simultaneous and stacks_actor_updates(learner)
        self.host = host
        self.first = first  # the iteration it starts after (its state is loaded)
        self.agent, self.hood = learner.agent, topology.neighbourhoods[learner.agent]
        self.sequential, self.store = cfg.preset_spec.sequential, store
        self.slices = group_slices(cfg.num_envs, cfg.env_groups)
        self.cpu = CpuSplit()  # this loop's CPU by activity, in every report
        self.inbox = _Inbox(bus, self.hood, self.agent, idle=self._background, cpu=self.cpu)
        self.unreported: dict | None = None  # the iteration whose critics still train

    def run(self) -> None:
        cfg, T = self.cfg, self.cfg.rollout_length
        total = cfg.iterations * T
        prev: list[tuple | None] = [None] * len(self.slices)  # (inputs, action, logp) per group
        inputs: list[np.ndarray] = [np.empty(0)] * len(self.slices)
        start = self.first * T
        for seq in range(start, total + 1):
            boundary = seq > start and seq % T == 0
            # twice the simulator's wait: when a peer stalls, the simulator (which knows who
            # is missing) gives up first and names it. The states of a rollout's first step
            # come only once every agent has updated and acted: that wait spans training
            wait = cfg.train_timeout_s if seq % T in (0, 1) else 2 * cfg.step_timeout_s
            for g, copies in enumerate(self.slices):
                msgs = self.inbox.states(seq, g, wait)
                with self.cpu.on("record"):
                    inputs[g] = self._inputs(msgs, "state")
                    if prev[g] is not None:
                        self._record(prev[g], msgs, inputs[g], copies)
                if not boundary and seq < total:
                    prev[g] = self._act(seq, g, inputs[g])
            if boundary:
                self._train(seq // T, np.concatenate(inputs))
                if seq < total:
                    prev = [self._act(seq, g, x) for g, x in enumerate(inputs)]
        self._finish_report()
        self.inbox.wait_stop(cfg.train_timeout_s)

    def _inputs(self, msgs: dict, field: str) -> np.ndarray:
        return self.topology.inputs({j: msgs[j][field] for j in self.hood}, self.agent)

    def _act(self, seq: int, group: int, inputs: np.ndarray) -> tuple:
        with self.cpu.on("act"):
            if self.stacked_acting:
                T = self.cfg.rollout_length
                # at a rollout's first step the stack waits for its members' updates
                wait = self.cfg.train_timeout_s if seq % T == 0 else 2 * self.cfg.step_timeout_s
                action, logp = self.host.act(
                    self.learner, self.bus.epoch, seq, group, seq // T, inputs, wait
                )
            else:
                action, logp = self.learner.act(inputs)
        self._put(self.bus.keys.action(self.agent), {"seq": seq, "group": group, "action": action})
        if seq == 0 and group == 0:
            print(f"node {self.agent}: acting (first action sent)", flush=True)
        return inputs, action, logp

    def _record(self, prev: tuple, msgs: dict, inputs: np.ndarray, copies: slice) -> None:
        own = msgs[self.agent]
        done = own["done"]
        finals = self._inputs(msgs, "final") if done.any() else inputs
        self.learner.record(
            *prev, own["reward"], own["cost"], own["terminated"], done, finals, copies
        )

    def _put(self, key: str, message: dict) -> None:
        with self.cpu.on("send"):
            self.bus.put(key, message)

    def _train(self, iteration: int, last_inputs: np.ndarray) -> None:
        with self.cpu.on("update"):
            self._update(iteration, last_inputs)

    def _update(self, iteration: int, last_inputs: np.ndarray) -> None:
        self._finish_report()  # the previous iteration's critics, if a short rollout outran them
        learner = self.learner
        learner.prepare(last_inputs)
        token = self.inbox.token(iteration, self.cfg.train_timeout_s)
        factor = token.get("factor") if self.sequential else None
        if self.cfg.preset_spec.networked:
            ratio, stats = None, self._networked_update(iteration)
        elif self.stacked_actor:
            ratio, stats = self.host.update_actor(
                learner, self.bus.epoch, iteration, self.cfg.train_timeout_s
            )
        else:
            ratio, stats = learner.update_actor(factor)
        order, pos = token["order"], token["position"]
        back = {"iteration": iteration, "order": order, "position": pos + 1}
        if token.get("parallel"):  # a simultaneous update: straight back, no factor
            self._put(self.bus.keys.token(COORDINATOR), {**back, "parallel": True})
        else:
            passed = compound_factor([f for f in (token.get("factor"), ratio) if f is not None])
            nxt = order[pos + 1] if pos + 1 < len(order) else COORDINATOR
            self._put(self.bus.keys.token(nxt), {**back, "factor": passed})
        if self.stacked_critics:  # the host's worker runs it with the stack's
            timeout = self.cfg.train_timeout_s
            learner.critics_elsewhere(
                self.host.submit_critics(learner, self.bus.epoch, iteration, timeout)
            )
        else:
            learner.start_critics()  # runs in the gaps from now on (see _background)
        learner.finish_iteration()
        self.unreported = {
            "iteration": iteration,
            "stats": stats,
            "actor_state": copy.deepcopy(learner.actor_state()),
        }

    def _networked_update(self, iteration: int) -> dict:
        """This agent's part of a networked update: each phase's values to the agents that
        take them (κ-hop or graph neighbours), theirs back (the learner's ``exchange``)."""
        learner = self.learner
        update = learner.exchange(self.cfg.progress(iteration))
        on = dict(RULES[self.cfg.preset_spec.update].phases)
        phase, data = next(update)
        while True:
            sources = learner.sources(phase)
            if len(sources) > 1:
                message = {"iteration": iteration, "phase": phase, "data": data}
                self._put(getattr(self.bus.keys, on[phase])(self.agent), message)
            wait = self.cfg.train_timeout_s
            received = self.inbox.peers(iteration, phase, set(sources), wait)
            try:
                phase, data = update.send({**received, self.agent: data})
            except StopIteration as done:
                return done.value

    def _background(self) -> bool:
        """Idle work between messages: one critic minibatch. True when it did some."""
        if self.unreported is None or not self.learner.critics_ready:
            return False  # nothing to do, or the host's stack is still on it
        with self.cpu.on("critic"):
            if self.learner.critic_step():
                return True
        self._finish_report()
        return True

    def _finish_report(self) -> None:
        """Complete the pending critic update, then report and checkpoint its iteration."""
        if self.unreported is None:
            return
        pending, self.unreported = self.unreported, None
        with self.cpu.on("critic"):
            stats = {**self.learner.finish_critics(), **pending["stats"]}
        with self.cpu.on("report"):
            self._report(pending, stats)

    def _report(self, pending: dict, stats: dict) -> None:
        if self.store.directory is not None:
            self._save(pending["iteration"], pending["actor_state"])
        self.bus.put(
            self.bus.keys.report(self.agent),
            {
                "iteration": pending["iteration"],
                "stats": stats,
                "zid": self.bus.zid,
                "peak_rss_mb": peak_rss_mb(),
                "cpu_s": cpu_seconds(),
                "cpu_zenoh_s": zenoh_cpu_seconds(),
                "cpu_split_s": self.cpu.snapshot(),
                "traffic": self.bus.traffic.snapshot(),
                "refused": dict(self.bus.guard.refused),
            },
        )

    def _save(self, iteration: int, actor_state: dict) -> None:
        """This iteration's state (for a rewind) and, as agent_i.pt, the latest one."""
        state = self.learner.state_dict(actor_state=actor_state)
        path = self.store.save(iteration, lambda tmp: torch.save(state, tmp))
        latest = path.parent / f"{self.store.stem}.pt"
        linking = latest.with_suffix(".pt.tmp")
        linking.unlink(missing_ok=True)
        os.link(path, linking)
        os.replace(linking, latest)


class _Inbox:
    """Sorts arriving messages: states by (seq, group), tokens by iteration, the κ-hop
    neighbours' peer values by (iteration, phase). While nothing is waiting it runs ``idle``
    (a unit of background work) instead of blocking."""

    def __init__(self, bus: Bus, hood: tuple[int, ...], agent: int, idle, cpu: CpuSplit):
        self.bus, self.hood = bus, set(hood)
        self.idle, self.cpu = idle, cpu
        self.pending: dict[tuple[int, int], dict[int, dict]] = {}
        self.tokens: dict[int, dict] = {}
        self.agent = agent
        self.peer_values: dict[tuple[int, str], dict[int, np.ndarray]] = {}

    def _until(self, done: Callable[[], bool], timeout: float, stall: Callable[[], Stall]):
        """Take messages until ``done()``; ``stall()`` (what is missing, made only then) when
        ``timeout`` passes first. One CPU-split switch per wait, not per message."""
        deadline = time.monotonic() + timeout
        with self.cpu.on("receive"):
            while not done():
                if not self._take(deadline):
                    raise stall()

    def _take(self, deadline: float) -> bool:
        """Sort the next message (False when none came by ``deadline``)."""
        item = self.bus.poll()
        while item is None and self.idle():
            item = self.bus.poll()
        if item is None:
            try:
                item = self.bus.recv(max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                return False
        kind, peer, msg = item
        if kind == "state" and int(peer) in self.hood:
            key = (msg.get("seq"), msg.get("group"))
            self.pending.setdefault(key, {})[int(peer)] = msg
        elif kind == "token":
            self.tokens[int(msg["iteration"])] = msg
        elif kind in ("peer", "consensus"):  # the guard admits only the expected senders
            key = (msg["iteration"], msg["phase"])
            self.peer_values.setdefault(key, {})[int(peer)] = msg["data"]
        elif kind == "ctl" and peer == "stop":
            raise SystemExit("node: stopped by the coordinator")
        elif kind == "ctl" and peer == "rewind" and msg.get("epoch", -1) > self.bus.epoch:
            raise rewind_from(msg)
        return True

    def states(self, seq: int, group: int, timeout: float) -> dict[int, dict]:
        key, need = (seq, group), len(self.hood)

        def stall() -> Stall:
            missing = sorted(self.hood - set(self.pending.get(key, {})))
            what = f"step {seq} (env group {group}) states of agents {agent_list(missing)}"
            return Stall(f"node: waited too long for {what}", (f"{SIMULATOR}/0",))

        self._until(lambda: len(self.pending.get(key, ())) >= need, timeout, stall)
        return self.pending.pop(key)

    def token(self, iteration: int, timeout: float) -> dict:
        def stall() -> Stall:
            return Stall(f"node: waited too long for the update token of iteration {iteration}")

        self._until(lambda: iteration in self.tokens, timeout, stall)
        return self.tokens.pop(iteration)

    def peers(
        self, iteration: int, phase: str, sources: set[int], timeout: float
    ) -> dict[int, np.ndarray]:
        """The values of one phase of an iteration's update from ``sources`` (itself
        excluded)."""
        key, others = (iteration, phase), sources - {self.agent}

        def stall() -> Stall:
            missing = sorted(others - set(self.peer_values.get(key, {})))
            what = f"the {phase} of iteration {iteration} from agents {agent_list(missing)}"
            return Stall(f"node: waited too long for {what}", tuple(f"node/{j}" for j in missing))

        self._until(lambda: len(self.peer_values.get(key, ())) >= len(others), timeout, stall)
        return self.peer_values.pop(key, {})

    def wait_stop(self, timeout: float) -> None:
        try:
            self._until(
                lambda: False, timeout, lambda: Stall("node: waited too long for the stop signal")
            )
        except SystemExit:
            return
