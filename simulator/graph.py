"""The agent graph, read off the MuJoCo body tree.

Two agents are adjacent when a body of one is directly connected to a body of the other
(parent and child in the kinematic tree, or ends of the same tendon), possibly through
bodies that no agent owns (the Ant torso links all four legs). A body is owned by the agents
that actuate a joint on it or declare it in ``owned_bodies``. The world body links nothing.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import cached_property

import mujoco
import numpy as np

from simulator.models import compile_model
from simulator.tasks import AnyTask, TaskSpec

GRAPH_KINDS = ("body", "chain", "full")


@dataclass(frozen=True)
class AgentGraph:
    adjacency: np.ndarray  # [n, n] bool, symmetric, False on the diagonal

    @property
    def n_agents(self) -> int:
        return len(self.adjacency)

    @cached_property
    def hops(self) -> np.ndarray:
        """All-pairs hop distance; -1 where unreachable. A breadth-first search from every
        agent at once, one array step per hop: a per-agent search in Python took seconds at
        400 agents, in every agent of a process."""
        n = self.n_agents
        width = max(1, int(self.adjacency.sum(1).max(initial=0)))
        neighbours = np.full((n, width), n)  # column n: never on a frontier (padding)
        for u in range(n):
            row = np.flatnonzero(self.adjacency[u])
            neighbours[u, : len(row)] = row
        dist = np.full((n, n), -1, dtype=np.int64)
        np.fill_diagonal(dist, 0)
        frontier = np.zeros((n, n + 1), dtype=bool)  # [source, agent] reached at this hop
        frontier[:, :n] = np.eye(n, dtype=bool)
        seen = frontier[:, :n].copy()
        hop = 0
        while True:
            new = frontier[:, neighbours].any(axis=2) & ~seen
            if not new.any():
                return dist
            hop += 1
            dist[new] = hop
            seen |= new
            frontier[:, :n] = new

    @property
    def diameter(self) -> int:
        return int(self.hops.max())

    def neighbourhood(self, agent: int, kappa: int) -> tuple[int, ...]:
        """N_i^κ: agents within κ hops of ``agent``, itself included, in ascending order."""
        if kappa < 0:
            raise ValueError(f"kappa must be >= 0, got {kappa}")
        if not 0 <= agent < self.n_agents:
            raise ValueError(f"agent {agent} out of range 0..{self.n_agents - 1}")
        row = self.hops[agent]
        return tuple(int(j) for j in np.flatnonzero((row >= 0) & (row <= kappa)))

    def neighbourhoods(self, kappa: int) -> list[tuple[int, ...]]:
        return [self.neighbourhood(i, kappa) for i in range(self.n_agents)]

    def edges(self) -> list[tuple[int, int]]:
        i, j = np.nonzero(np.triu(self.adjacency))
        return [(int(a), int(b)) for a, b in zip(i, j)]


def chain_graph(n: int) -> AgentGraph:
    adj = np.zeros((n, n), dtype=bool)
    idx = np.arange(n - 1)
    adj[idx, idx + 1] = adj[idx + 1, idx] = True
    return AgentGraph(adj)


def full_graph(n: int) -> AgentGraph:
    return AgentGraph(~np.eye(n, dtype=bool))


def body_graph(task: TaskSpec, model: mujoco.MjModel | None = None) -> AgentGraph:
    model = model or compile_model(task.xml, task.total_mass)
    owners: list[set[int]] = [set() for _ in range(model.nbody)]
    for i, part in enumerate(task.agents):
        for j in part.joints:
            owners[model.jnt_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]].add(i)
        for b in part.owned_bodies:
            owners[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b)].add(i)
    links = _body_links(model)
    n = task.n_agents
    adj = np.zeros((n, n), dtype=bool)
    for body, own in enumerate(owners):
        for a in own:
            adj[a, list(own)] = True
            for other in _owned_reach(body, links, owners):
                adj[a, list(owners[other])] = True
    adj |= adj.T
    np.fill_diagonal(adj, False)
    return AgentGraph(adj)


def _body_links(model: mujoco.MjModel) -> list[set[int]]:
    """Undirected body connections: tree edges and tendon ends; the world body excluded."""
    links: list[set[int]] = [set() for _ in range(model.nbody)]

    def link(a: int, b: int) -> None:
        if a != b and a != 0 and b != 0:
            links[a].add(b)
            links[b].add(a)

    for body in range(1, model.nbody):
        link(body, int(model.body_parentid[body]))
    for t in range(model.ntendon):
        adr, num = model.tendon_adr[t], model.tendon_num[t]
        bodies = set()
        for w in range(adr, adr + num):
            kind, obj = model.wrap_type[w], model.wrap_objid[w]
            if kind == mujoco.mjtWrap.mjWRAP_JOINT:
                bodies.add(int(model.jnt_bodyid[obj]))
            elif kind == mujoco.mjtWrap.mjWRAP_SITE:
                bodies.add(int(model.site_bodyid[obj]))
        for a in bodies:
            for b in bodies:
                link(a, b)
    return links


def _owned_reach(start: int, links: list[set[int]], owners: list[set[int]]) -> set[int]:
    """Owned bodies reachable from ``start`` through unowned bodies only."""
    seen, found, queue = {start}, set(), deque([start])
    while queue:
        for nxt in links[queue.popleft()]:
            if nxt in seen:
                continue
            seen.add(nxt)
            if owners[nxt]:
                found.add(nxt)
            else:
                queue.append(nxt)
    return found


def make_graph(task: AnyTask, kind: str = "body") -> AgentGraph:
    """The agent graph of ``task``: its own (``body``: from the MuJoCo body tree, who shares
    an access point on a wireless grid, or a PettingZoo task's ``graph``), or a ``chain`` or
    ``full`` graph."""
    if kind == "body":
        return AgentGraph(task.adjacency())
    if kind == "chain":
        return chain_graph(task.n_agents)
    if kind == "full":
        return full_graph(task.n_agents)
    raise ValueError(f"unknown graph kind {kind!r}; choose one of {', '.join(GRAPH_KINDS)}")
