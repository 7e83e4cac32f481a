"""The simulator process: steps the vectorised env in lock-step with the nodes over Zenoh.

Per step it publishes, for every agent i, ``state/i`` = (seq, s_i for B copies, team reward,
c_i, terminated, done, final s_i where an episode ended), then waits for ``action/i`` of
that seq from all n nodes. After every rollout it reports the finished episodes.
"""

from __future__ import annotations

import time

import numpy as np

from bus.keys import SIMULATOR
from bus.session import Bus
from simulator.env import VecEnv


class MissingActionError(TimeoutError):
    pass


def run_simulator(bus: Bus, cfg, wait_start: float) -> None:
    """``cfg`` is a coordinator RunConfig (duck-typed: this room does not import it)."""
    env = VecEnv(cfg.task, cfg.num_envs, cfg.cost_mode, cfg.episode_length)
    n, T = env.n_agents, cfg.rollout_length
    total = cfg.iterations * T
    for i in range(n):
        bus.subscribe(bus.keys.action(i))
    bus.subscribe(bus.keys.ctl("stop"))
    bus.subscribe(bus.keys.ctl("start"))
    bus.declare_alive(SIMULATOR, 0)
    _wait_ctl(bus, "start", wait_start)
    states = env.reset(cfg.seed)
    result = None
    returns: list[float] = []
    costs: list[list[float]] = [[] for _ in range(n)]
    for seq in range(total + 1):
        _publish_states(bus, seq, states, result)
        if seq > 0 and seq % T == 0:
            bus.put(
                bus.keys.report(SIMULATOR),
                {
                    "iteration": seq // T,
                    "returns": returns,
                    "costs": costs,
                    "traffic": bus.traffic.snapshot(),
                },
            )
            returns, costs = [], [[] for _ in range(n)]
        if seq == total:
            break
        timeout = cfg.train_timeout_s if seq % T == 0 else cfg.step_timeout_s
        actions = _gather_actions(bus, seq, n, timeout)
        result = env.step(actions)
        done = result.done
        returns += result.episode_return[done].tolist()
        for i in range(n):
            costs[i] += result.episode_costs[i, done].tolist()
        states = result.states
    _wait_ctl(bus, "stop", cfg.train_timeout_s)


def _publish_states(bus: Bus, seq: int, states: list[np.ndarray], result) -> None:
    for i, s in enumerate(states):
        msg = {"seq": seq, "state": s}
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


def _gather_actions(bus: Bus, seq: int, n: int, timeout: float) -> list[np.ndarray]:
    got: dict[int, np.ndarray] = {}
    deadline = time.monotonic() + timeout
    while len(got) < n:
        try:
            kind, peer, msg = bus.recv(max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            missing = [i for i in range(n) if i not in got]
            raise MissingActionError(
                f"simulator: no action for step {seq} from agent(s) {missing} (keys "
                f"{', '.join(bus.keys.action(i) for i in missing)}) within {timeout:.0f} s"
            ) from None
        if kind == "ctl" and peer == "stop":
            raise SystemExit("simulator: stopped by the coordinator")
        if kind == "action" and msg.get("seq") == seq:
            got[int(peer)] = msg["action"]
    return [got[i] for i in range(n)]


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
