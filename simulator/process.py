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
from bus.traffic import peak_rss_mb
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
    clock = _StepClock()
    for seq in range(total):
        # the groups in turn: while group g steps, the nodes act on group g + 1
        boundary = seq % T == 0  # these waits span a training phase
        timeout = cfg.train_timeout_s if boundary else cfg.step_timeout_s
        for g, env in enumerate(groups):
            asked = time.perf_counter()
            got = actions.gather(seq, g, timeout)
            clock.acted(seq, g, waited=time.perf_counter() - asked, counted=not boundary)
            result = env.step(got)
            _publish_states(bus, seq + 1, g, result.states, result)
            clock.published(seq + 1, g)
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
                    "timing": clock.summary(),
                    "peak_rss_mb": peak_rss_mb(),
                    "traffic": bus.traffic.snapshot(),
                },
            )
            returns, costs = [], [[] for _ in range(n)]
    _wait_ctl(bus, "stop", cfg.train_timeout_s)


class _StepClock:
    """Per-step round trip: from publishing a group's states to holding all its actions."""

    def __init__(self):
        self.sent: dict[tuple[int, int], float] = {}
        self.rtt: list[float] = []
        self.waited = 0.0

    def published(self, seq: int, group: int) -> None:
        self.sent[(seq, group)] = time.perf_counter()

    def acted(self, seq: int, group: int, waited: float, counted: bool) -> None:
        """``counted``: a rollout step, not the first step after a training phase."""
        sent = self.sent.pop((seq, group), None)
        if counted and sent is not None:
            self.rtt.append(time.perf_counter() - sent)
            self.waited += waited

    def summary(self) -> dict:
        """This rollout's round trips and the time the simulator sat waiting for actions."""
        rtt = np.array(self.rtt or [np.nan]) * 1e3
        out = {
            "step_rtt_p50_ms": round(float(np.percentile(rtt, 50)), 3),
            "step_rtt_p99_ms": round(float(np.percentile(rtt, 99)), 3),
            "sim_wait_s": round(self.waited, 3),
        }
        self.rtt, self.waited = [], 0.0
        return out


def _publish_states(bus: Bus, seq: int, group: int, states: list[np.ndarray], result) -> None:
    for i, s in enumerate(states):
        msg = {"seq": seq, "group": group, "state": s}
        if result is not None:
            msg.update(  # float32 is what the learners store
                reward=result.reward.astype(np.float32),
                cost=result.costs[i].astype(np.float32),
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
