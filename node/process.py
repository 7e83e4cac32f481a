"""The learner process of agent i: receives exactly the states of N_i^κ, acts, and takes its
turn in the sequential update when the token reaches it.

Token ``token/i`` = (iteration, order, position, factor M over the T·B samples). After its
update the node sends M·r_i to the next agent in the order (the last one to the
coordinator) and reports its losses, λ and traffic counters.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from bus.keys import COORDINATOR
from bus.session import Bus
from node.algo import compound_factor
from node.learner import Learner


def run_node(
    bus: Bus,
    agent: int,
    cfg,
    hood: tuple[int, ...],
    state_dims: list[int],
    action_dim: int,
    episode_length: int,
    sequential: bool,
    save_dir: Path | None = None,
) -> None:
    torch.set_num_threads(cfg.torch_threads)
    T = cfg.rollout_length
    total = cfg.iterations * T
    learner = Learner(
        agent,
        sum(state_dims[j] for j in hood),
        action_dim,
        cfg.learner_config(),
        seed=cfg.seed * 10_000 + agent,
        rollout_steps=T,
        num_envs=cfg.num_envs,
        episode_length=episode_length,
    )
    for j in hood:
        bus.subscribe(bus.keys.state(j))
    bus.subscribe(bus.keys.token(agent))
    bus.subscribe(bus.keys.ctl("stop"))
    bus.declare_alive("node", agent)
    inbox = _Inbox(bus, hood)
    prev = None  # (inputs, action, logp) of the previous step
    for seq in range(total + 1):
        # twice the simulator's wait: when a peer stalls, the simulator (which knows who is
        # missing) gives up first and names it
        wait = cfg.train_timeout_s if seq % T == 0 else 2 * cfg.step_timeout_s
        msgs = inbox.states(seq, wait)
        inputs = np.concatenate([msgs[j]["state"] for j in hood], axis=1)
        if prev is not None:
            own = msgs[agent]
            done = own["done"]
            finals = (
                np.concatenate([msgs[j]["final"] for j in hood], axis=1) if done.any() else inputs
            )
            learner.record(
                prev[0],
                prev[1],
                prev[2],
                own["reward"],
                own["cost"],
                own["terminated"],
                done,
                finals,
            )
        if seq > 0 and seq % T == 0:
            _train(bus, learner, agent, seq // T, inputs, inbox, sequential, cfg)
            if save_dir is not None:
                torch.save(learner.state_dict(), save_dir / f"agent_{agent}.pt")
        if seq == total:
            break
        action, logp = learner.act(inputs)
        bus.put(bus.keys.action(agent), {"seq": seq, "action": action})
        if seq == 0:
            print(f"node {agent}: acting (first action sent)", flush=True)
        prev = (inputs, action, logp)
    inbox.wait_stop(cfg.train_timeout_s)


def _train(
    bus: Bus,
    learner: Learner,
    agent: int,
    iteration: int,
    last_inputs: np.ndarray,
    inbox: _Inbox,
    sequential: bool,
    cfg,
) -> None:
    learner.prepare(last_inputs)
    stats = learner.update_critics()
    token = inbox.token(iteration, cfg.train_timeout_s)
    factor = token.get("factor") if sequential else None
    ratio, actor_stats = learner.update_actor(factor)
    stats.update(actor_stats)
    order, pos = token["order"], token["position"]
    passed = compound_factor([f for f in (token.get("factor"), ratio) if f is not None])
    nxt = bus.keys.token(order[pos + 1]) if pos + 1 < len(order) else bus.keys.token(COORDINATOR)
    bus.put(nxt, {"iteration": iteration, "order": order, "position": pos + 1, "factor": passed})
    learner.finish_iteration()
    bus.put(
        bus.keys.report(agent),
        {"iteration": iteration, "stats": stats, "zid": bus.zid, "traffic": bus.traffic.snapshot()},
    )


class _Inbox:
    """Sorts arriving messages: states by seq, tokens by iteration."""

    def __init__(self, bus: Bus, hood: tuple[int, ...]):
        self.bus, self.hood = bus, set(hood)
        self.pending: dict[int, dict[int, dict]] = {}
        self.tokens: dict[int, dict] = {}
        self.stopped = False

    def _pump(self, deadline: float, what: str) -> None:
        try:
            kind, peer, msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise TimeoutError(f"node: waited too long for {what}") from None
        if kind == "state" and int(peer) in self.hood:
            self.pending.setdefault(int(msg["seq"]), {})[int(peer)] = msg
        elif kind == "token":
            self.tokens[int(msg["iteration"])] = msg
        elif kind == "ctl" and peer == "stop":
            raise SystemExit("node: stopped by the coordinator")

    def states(self, seq: int, timeout: float) -> dict[int, dict]:
        deadline = time.monotonic() + timeout
        while len(self.pending.get(seq, {})) < len(self.hood):
            have = self.pending.get(seq, {})
            missing = sorted(self.hood - set(have))
            self._pump(deadline, f"step {seq} states of agents {missing}")
        return self.pending.pop(seq)

    def token(self, iteration: int, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while iteration not in self.tokens:
            self._pump(deadline, f"the update token of iteration {iteration}")
        return self.tokens.pop(iteration)

    def wait_stop(self, timeout: float) -> None:
        try:
            deadline = time.monotonic() + timeout
            while True:
                self._pump(deadline, "the stop signal")
        except SystemExit:
            return
