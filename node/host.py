"""The stacks of one node process (``stack_agents`` on the cluster): the agents it hosts,
each in its own thread with its own session, hand in their inputs of a step or their batch
of an iteration and take back their own result, computed for the whole stack at once
(node/stacked.py). The in-process trainer stacks the same agents the same way, so both
transports give the same numbers for the same ``agents_per_process``.

Acting: the last member of a stack to hand in a step's inputs computes the stack's actions;
a simultaneous scheme's actor updates are stacked the same way, once every member's token
has come.
Critics: a worker thread runs each stack's update once every member has handed in its
batch, so no agent's loop waits for it. Every key carries the bus epoch: what was handed in
before a rewind is never mixed with what comes after it."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Sequence

import numpy as np

from bus.control import Stall, agent_list
from node.agent.learner import Learner
from node.stacked import (
    StackedActing,
    stack_groups,
    update_actors_stacked,
    update_critics_stacked,
)

_HOSTS: dict[tuple[int, ...], HostStacks] = {}
_HOSTS_LOCK = threading.Lock()


def host_stacks(agents: Sequence[int], topology) -> HostStacks:
    """The one HostStacks of this process's ``agents`` (its threads all ask for it)."""
    key = tuple(sorted(agents))
    with _HOSTS_LOCK:
        if key not in _HOSTS:
            _HOSTS[key] = HostStacks(stack_groups(topology, key))
        return _HOSTS[key]


class CriticJob:
    """One iteration's stacked critic update: the batches handed in, then the results."""

    def __init__(self, members: tuple[int, ...], timeout: float):
        self.members, self.timeout = members, timeout
        self.handed: dict[int, tuple[Learner, object]] = {}
        self.done = threading.Event()
        self.stats: dict[int, dict] = {}
        self.error: BaseException | None = None

    def result(self, agent: int) -> dict:
        if not self.done.wait(self.timeout):
            missing = sorted(set(self.members) - set(self.handed))
            raise Stall(
                f"node {agent}: the critic update of its stack waited too long for agents "
                f"{agent_list(missing)}",
                tuple(f"node/{j}" for j in missing),
            )
        if self.error is not None:
            raise RuntimeError(f"node {agent}: its stack's critic update failed") from self.error
        return self.stats[agent]


class HostStacks:
    """The stacks of the agents of one process, and the worker of their critic updates."""

    def __init__(self, stacks: Sequence[Sequence[int]]):
        self.stack_of = {a: tuple(m) for m in stacks for a in m}
        self._cond = threading.Condition()
        self._inputs: dict[tuple, dict[int, tuple]] = {}
        self._acted: dict[tuple, dict[int, tuple]] = {}
        self._acting: dict[tuple, tuple[tuple, StackedActing]] = {}
        self._jobs: dict[tuple, CriticJob] = {}
        self._queue: queue.Queue[CriticJob] = queue.Queue()
        self._worker: threading.Thread | None = None

    def act(
        self, learner: Learner, epoch: int, seq: int, group: int, iteration: int, inputs, timeout
    ) -> tuple[np.ndarray, np.ndarray]:
        """``learner``'s action and log-probability for ``inputs`` at step ``seq`` of env
        group ``group``, computed with its stack's (waits up to ``timeout`` for them)."""
        members = self.stack_of[learner.agent]

        def compute(handed: list[tuple]) -> list:
            acting = self._acting_for(members, epoch, iteration, [lrn for lrn, _ in handed])
            return acting.act([x for _, x in handed])

        what = f"the inputs at step {seq} (env group {group})"
        key = (members, epoch, seq, group)
        return self._together(key, learner.agent, (learner, inputs), compute, timeout, what)

    def update_actor(
        self, learner: Learner, epoch: int, iteration: int, timeout: float
    ) -> tuple[np.ndarray, dict]:
        """``learner``'s actor update of ``iteration`` under a simultaneous scheme, run with
        its stack's once every member's token has come (node/stacked.py)."""
        members = self.stack_of[learner.agent]
        key = (members, epoch, "actor", iteration)
        what = f"the actor updates of iteration {iteration}"

        def compute(learners: list[Learner]) -> list:
            return update_actors_stacked(learners)

        return self._together(key, learner.agent, learner, compute, timeout, what)

    def _together(self, key: tuple, agent: int, handed_in, compute, timeout: float, what: str):
        """Hand in ``agent``'s part of the stack's computation ``key``; the last member to
        hand in runs ``compute`` on all parts (in member order); each takes back its own."""
        members = key[0]
        with self._cond:
            if key not in self._inputs:
                self._drop_stale(members, key[1])
            handed = self._inputs.setdefault(key, {})
            handed[agent] = handed_in
            if len(handed) == len(members):
                del self._inputs[key]
                results = compute([handed[a] for a in members])
                self._acted[key] = dict(zip(members, results))
                self._cond.notify_all()
            deadline = time.monotonic() + timeout
            while agent not in self._acted.get(key, {}):
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(members) - set(self._inputs.get(key, {})))
                    raise Stall(
                        f"node {agent}: its stack waited too long for {what} of agents "
                        f"{agent_list(missing)}",
                        tuple(f"node/{j}" for j in missing),
                    )
                self._cond.wait(left)
            result = self._acted[key].pop(agent)
            if not self._acted[key]:
                del self._acted[key]
        return result

    def _drop_stale(self, members: tuple[int, ...], epoch: int) -> None:
        """Inputs handed in before a rewind: their step will never complete."""
        for store in (self._inputs, self._acted):
            for k in [k for k in store if k[0] == members and k[1] < epoch]:
                del store[k]

    def _acting_for(self, members, epoch, iteration, learners) -> StackedActing:
        """The stack's actors as this iteration's updates left them (stacked once)."""
        tag = (epoch, iteration, tuple(id(lrn) for lrn in learners))
        cached = self._acting.get(members)
        if cached is None or cached[0] != tag:
            cached = self._acting[members] = (tag, StackedActing(learners))
        return cached[1]

    def submit_critics(
        self, learner: Learner, epoch: int, iteration: int, timeout: float
    ) -> CriticJob:
        """Hand in ``learner``'s prepared batch of ``iteration``; the job its stack's update
        will complete."""
        members = self.stack_of[learner.agent]
        key = (members, epoch, iteration)
        with self._cond:
            job = self._jobs.setdefault(key, CriticJob(members, timeout))
            job.handed[learner.agent] = (learner, learner._batch)
            if len(job.handed) == len(members):
                del self._jobs[key]
                for stale in [k for k in self._jobs if k[0] == members and k[1] < epoch]:
                    del self._jobs[stale]  # handed in before a rewind: never completed
                self._start_worker()
                self._queue.put(job)
        return job

    def _start_worker(self) -> None:
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name="critic stacks", daemon=True)
            self._worker.start()

    def _work(self) -> None:
        while True:
            job = self._queue.get()
            try:
                learners = [job.handed[a][0] for a in job.members]
                batches = [job.handed[a][1] for a in job.members]
                job.stats = dict(zip(job.members, update_critics_stacked(learners, batches)))
            except BaseException as err:  # the waiting agents raise it
                job.error = err
            job.done.set()
