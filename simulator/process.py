"""The simulator process: steps the vectorised env in lock-step with the nodes over Zenoh.

The B copies are split into env groups stepped in turn. Per step and group it publishes,
for every agent i, ``state/i`` = (seq, group, s_i of the group's copies, team reward, c_i,
terminated, done, final s_i where an episode ended), then waits for ``action/i`` of that
seq and group from all n nodes. While one group's physics runs, the nodes act on the next
group's states. After every rollout it reports the finished episodes.
"""

from __future__ import annotations

import time

import numpy as np

from bus.keys import SIMULATOR
from bus.session import Bus
from simulator.env import make_groups


class MissingActionError(TimeoutError):
    pass


def run_simulator(bus: Bus, cfg, wait_start: float) -> None:
    """``cfg`` is a coordinator RunConfig (duck-typed: this room does not import it)."""
    groups = make_groups(cfg.task, cfg.num_envs, cfg.env_groups, cfg.cost_mode, cfg.episode_length)
    n, T = groups[0].n_agents, cfg.rollout_length
    total = cfg.iterations * T
    for i in range(n):
        bus.subscribe(bus.keys.action(i))
    bus.subscribe(bus.keys.ctl("stop"))
    bus.subscribe(bus.keys.ctl("start"))
    bus.declare_alive(SIMULATOR, 0)
    _wait_ctl(bus, "start", wait_start)
    actions = _ActionInbox(bus, n)
    for g, env in enumerate(groups):
        _publish_states(bus, 0, g, env.reset(cfg.seed), None)
    returns: list[float] = []
    costs: list[list[float]] = [[] for _ in range(n)]
    for seq in range(total):
        # the groups in turn: while group g steps, the nodes act on group g + 1
        timeout = cfg.train_timeout_s if seq % T == 0 else cfg.step_timeout_s
        for g, env in enumerate(groups):
            result = env.step(actions.gather(seq, g, timeout))
            _publish_states(bus, seq + 1, g, result.states, result)
            done = result.done
            returns += result.episode_return[done].tolist()
            for i in range(n):
                costs[i] += result.episode_costs[i, done].tolist()
        if (seq + 1) % T == 0:
            bus.put(
                bus.keys.report(SIMULATOR),
                {
                    "iteration": (seq + 1) // T,
                    "returns": returns,
                    "costs": costs,
                    "traffic": bus.traffic.snapshot(),
                },
            )
            returns, costs = [], [[] for _ in range(n)]
    _wait_ctl(bus, "stop", cfg.train_timeout_s)


def _publish_states(bus: Bus, seq: int, group: int, states: list[np.ndarray], result) -> None:
    for i, s in enumerate(states):
        msg = {"seq": seq, "group": group, "state": s}
        if result is not None:
            msg.update(
                reward=result.reward,
                cost=result.costs[i],
                terminated=result.terminated,
                done=result.done,
            )
            if result.done.any():
                msg["final"] = result.final_states[i]
        bus.put(bus.keys.state(i), msg)


class _ActionInbox:
    """Actions by (seq, group): with groups in flight, the next group's may come first."""

    def __init__(self, bus: Bus, n: int):
        self.bus, self.n = bus, n
        self.pending: dict[tuple[int, int], dict[int, np.ndarray]] = {}

    def gather(self, seq: int, group: int, timeout: float) -> list[np.ndarray]:
        deadline = time.monotonic() + timeout
        while len(got := self.pending.setdefault((seq, group), {})) < self.n:
            try:
                kind, peer, msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                missing = [i for i in range(self.n) if i not in got]
                raise MissingActionError(
                    f"simulator: no action for step {seq} (env group {group}) from agent(s) "
                    f"{missing} (keys {', '.join(self.bus.keys.action(i) for i in missing)}) "
                    f"within {timeout:.0f} s"
                ) from None
            if kind == "ctl" and peer == "stop":
                raise SystemExit("simulator: stopped by the coordinator")
            if kind == "action":
                self.pending.setdefault((msg.get("seq"), msg.get("group")), {})[int(peer)] = (
                    msg.get("action")
                )
        del self.pending[(seq, group)]
        return [got[i] for i in range(self.n)]


def _wait_ctl(bus: Bus, name: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            kind, peer, _ = bus.recv(max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise TimeoutError(
                f"simulator: no {name} from the coordinator within {timeout:.0f} s"
            ) from None
        if kind == "ctl" and peer in (name, "stop"):  # a stop ends any wait
            return
