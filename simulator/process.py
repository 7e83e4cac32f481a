"""The simulator process: steps the vectorised env in lock-step with the nodes over Zenoh.

The B copies are split into env groups stepped in turn. Per step and group it publishes,
for every agent i, ``state/i`` = (seq, group, s_i of the group's copies, team reward, c_i,
terminated, done, final s_i where an episode ended), then waits for ``action/i`` of that
seq and group from all n nodes. While one group's physics runs, the nodes act on the next
group's states. After every rollout it reports the finished episodes.
"""

from __future__ import annotations

import pickle
import time
from pathlib import Path

import numpy as np

from bus.checks import columns_problem, group_problem
from bus.control import (
    START,
    IterationStore,
    Position,
    Stall,
    agent_list,
    rewind_from,
    run_role,
)
from bus.keys import SIMULATOR
from bus.session import Bus
from bus.traffic import cpu_seconds, peak_rss_mb, zenoh_cpu_seconds
from simulator.env import make_groups
from simulator.saute import control_budgets

SIM_STATE = "sim"  # per-iteration env state files: sim.it<k>.pkl
KEYS_NAMED = 8  # the missing actions' keys an error names (then how many more)


class MissingActionError(Stall):
    pass


def run_simulator(
    bus: Bus,
    cfg,
    topology,
    wait_start: float,
    save_dir: Path | None = None,
    position: Position = START,
) -> None:
    """``cfg`` is a coordinator RunConfig (duck-typed: this room does not import it) and
    ``topology`` its simulator.catalog.Topology (who learns from which rewards). Runs
    from ``position`` to the end; on a rewind, reloads the envs of the iteration it names
    and runs again from there."""
    groups = _groups(cfg)
    n, total = groups[0].n_agents, cfg.iterations * cfg.rollout_length
    sizes = [e.num_envs for e in groups]
    for i in range(n):
        check = _action_check(sizes, total - 1, groups[0].action_dims[i])
        bus.guard.expect(bus.keys.action(i), check)
        bus.subscribe_pull(bus.keys.action(i))
    for name in ("stop", "start", "rewind"):
        bus.subscribe(bus.keys.ctl(name))
    bus.declare_alive(SIMULATOR, 0)
    store = IterationStore(save_dir, SIM_STATE, "pkl", "simulator")

    def start(position: Position):
        envs = groups if position == START else _groups(cfg)
        if position.iteration > 0:
            states = pickle.loads(store.existing(position.iteration).read_bytes())
            for env, state in zip(envs, states):
                env.load_state(state)

        def run() -> None:
            _wait_ctl(bus, "start", wait_start)
            _simulate(bus, cfg, topology, envs, position.iteration, store)
            _wait_ctl(bus, "stop", cfg.train_timeout_s)

        return run

    run_role(bus, "simulator", SIMULATOR, position, start, cfg.startup_timeout_s)


def _groups(cfg) -> list:
    return make_groups(
        cfg.task, cfg.num_envs, cfg.env_groups, cfg.cost_mode, cfg.episode_length, cfg.saute_spec()
    )


def _simulate(bus: Bus, cfg, topology, groups: list, first: int, store: IterationStore) -> None:
    """The rollouts of iterations first + 1 .. the last, in lock-step with the nodes."""
    n, T = groups[0].n_agents, cfg.rollout_length
    total = cfg.iterations * T
    actions = _ActionInbox(bus, n)
    for g, env in enumerate(groups):
        states = env.reset(cfg.seed) if first == 0 else env.states()
        _publish_states(bus, first * T, g, states, None)
    returns: list[float] = []
    costs: list[list[float]] = [[] for _ in range(n)]
    clock = _StepClock()
    for seq in range(first * T, total):
        # the groups in turn: while group g steps, the nodes act on group g + 1
        boundary = seq % T == 0  # these waits span a training phase
        timeout = cfg.train_timeout_s if boundary else cfg.step_timeout_s
        for g, env in enumerate(groups):
            asked = time.perf_counter()
            got = actions.gather(seq, g, timeout)
            clock.acted(seq, g, waited=time.perf_counter() - asked, counted=not boundary)
            result = env.step(got)
            rewards = topology.rewards(result, cfg.reward_mode)
            _publish_states(bus, seq + 1, g, result.states, result, rewards)
            clock.published(seq + 1, g)
            done = result.done
            returns += result.episode_return[done].tolist()
            for i in range(n):
                costs[i] += result.episode_costs[i, done].tolist()
        if (seq + 1) % T == 0:
            budget = control_budgets(groups, costs)  # before the state a rewind restarts from
            if store.directory is not None:  # the envs where a rewind to this iteration starts
                state = pickle.dumps([e.get_state() for e in groups])
                store.save((seq + 1) // T, lambda path, state=state: path.write_bytes(state))
            bus.put(
                bus.keys.report(SIMULATOR),
                {
                    "iteration": (seq + 1) // T,
                    "returns": returns,
                    "costs": costs,
                    "diagnostics": _diagnostics(groups),
                    "stats": budget,
                    "timing": {
                        **clock.summary(),
                        "sim_physics_s": round(sum(e.physics_s for e in groups), 3),
                    },
                    "peak_rss_mb": peak_rss_mb(),
                    "cpu_s": cpu_seconds(),
                    "cpu_zenoh_s": zenoh_cpu_seconds(),
                    "traffic": bus.traffic.snapshot(),
                    "refused": dict(bus.guard.refused),
                },
            )
            returns, costs = [], [[] for _ in range(n)]
            for e in groups:
                e.physics_s = 0.0


def _diagnostics(groups: list) -> list[dict]:
    """Each env group's cost by position over the rollout (the coordinator merges them)."""
    taken = [env.take_diagnostics() for env in groups]
    return [part.to_message() for part in taken if part is not None]


def _action_check(sizes: list[int], last_seq: int, dim: int):
    def check(msg: dict, _header) -> str | None:
        return group_problem(msg, sizes, last_seq) or columns_problem(msg, "action", dim)

    return check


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


def _publish_states(
    bus: Bus, seq: int, group: int, states: list[np.ndarray], result=None, rewards=None
) -> None:
    """Agent i's state and, after a step, the reward it learns from and its cost."""
    for i, s in enumerate(states):
        msg = {"seq": seq, "group": group, "state": s}
        if result is not None:
            msg.update(  # float32 is what the learners store
                reward=rewards[i].astype(np.float32),
                cost=result.costs[i].astype(np.float32),
                terminated=result.terminated,
                done=result.done,
            )
            if result.done.any():
                msg["final"] = result.final_states[i]
        bus.put(bus.keys.state(i), msg)


class _ActionInbox:
    """Actions by (seq, group), pulled from each agent's key in turn; one that comes
    before its turn waits in ``early``."""

    def __init__(self, bus: Bus, n: int):
        self.bus, self.n = bus, n
        self.early: list[dict[tuple, np.ndarray]] = [{} for _ in range(n)]

    def gather(self, seq: int, group: int, timeout: float) -> list[np.ndarray]:
        deadline = time.monotonic() + timeout
        want = (seq, group)
        for agent in range(self.n):
            while want not in self.early[agent]:
                self._check_stop()
                left = deadline - time.monotonic()
                if left <= 0:
                    self._fail(want, timeout)
                self._pull(agent, min(0.5, left))
        actions = [self.early[agent].pop(want) for agent in range(self.n)]
        for early in self.early:  # stale replays must not pile up
            for old in [k for k in early if k < want]:
                del early[old]
        return actions

    def _pull(self, agent: int, timeout: float) -> None:
        try:
            msg = self.bus.take(self.bus.keys.action(agent), timeout)
        except TimeoutError:
            return
        got = (msg.get("seq"), msg.get("group"))
        if all(isinstance(x, int) for x in got):
            self.early[agent][got] = msg.get("action")

    def _fail(self, want: tuple, timeout: float) -> None:
        for agent in range(self.n):  # whatever has come in by now
            self._pull(agent, 0.0)
        missing = [i for i in range(self.n) if want not in self.early[i]]
        keys = [self.bus.keys.action(i) for i in missing[:KEYS_NAMED]]
        more = len(missing) - len(keys)
        raise MissingActionError(
            f"simulator: no action for step {want[0]} (env group {want[1]}) from agent(s) "
            f"{agent_list(missing)} (keys {', '.join(keys)}{f' and {more} more' if more else ''})"
            f" within {timeout:.0f} s",
            suspects=[f"node/{i}" for i in missing],
        )

    def _check_stop(self) -> None:
        item = self.bus.poll()
        if item is not None and item[0] == "ctl":
            _on_ctl(self.bus, item[1], item[2])


def _on_ctl(bus: Bus, name: str, msg: dict) -> None:
    if name == "stop":
        raise SystemExit("simulator: stopped by the coordinator")
    if name == "rewind" and msg.get("epoch", -1) > bus.epoch:
        raise rewind_from(msg)


def _wait_ctl(bus: Bus, name: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            kind, peer, msg = bus.recv(max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise TimeoutError(
                f"simulator: no {name} from the coordinator within {timeout:.0f} s"
            ) from None
        if kind == "ctl" and peer == name:
            return
        if kind == "ctl":  # a stop ends any wait, a rewind starts over
            _on_ctl(bus, peer, msg)
