"""The agent graph from the body tree, κ-hop neighbourhoods and the diameter."""

import json
import subprocess
import sys

import numpy as np
import pytest

from simulator.graph import AgentGraph, chain_graph, make_graph
from simulator.tasks import make_task


def test_manyagent_ant_6x1_is_a_chain():
    g = make_graph(make_task("manyagent_ant_6x1"))
    assert g.diameter == 5
    for i in range(6):
        assert g.neighbourhood(i, 0) == (i,)
        assert g.neighbourhood(i, 1) == tuple(j for j in (i - 1, i, i + 1) if 0 <= j <= 5)
        assert g.neighbourhood(i, 2) == tuple(j for j in range(i - 2, i + 3) if 0 <= j <= 5)
        assert g.neighbourhood(i, 5) == g.neighbourhood(i, 9) == tuple(range(6))


def test_kappa_grows_monotonically_and_diameter_gives_everyone():
    for name in ("manyagent_ant_24x1", "ant_8x1", "coupled_halfcheetah_12x1", "humanoid_17x1"):
        g = make_graph(make_task(name))
        for i in range(g.n_agents):
            sizes = [len(g.neighbourhood(i, k)) for k in range(g.diameter + 1)]
            assert sizes == sorted(sizes) and sizes[0] == 1
            assert g.neighbourhood(i, g.diameter) == tuple(range(g.n_agents))


def test_24x1_chain():
    g = make_graph(make_task("manyagent_ant_24x1"))
    assert g.diameter == 23
    assert g.neighbourhood(12, 3) == tuple(range(9, 16))


def test_ant_legs_adjacent_through_torso():
    g = make_graph(make_task("ant_4x2"))
    assert g.diameter == 1 and all(g.neighbourhood(i, 1) == (0, 1, 2, 3) for i in range(4))
    g8 = make_graph(make_task("ant_8x1"))  # hips meet at the torso; an ankle hangs off its hip
    hips, ankles = [0, 2, 4, 6], [1, 3, 5, 7]
    for h in hips:
        assert set(hips) <= set(g8.neighbourhood(h, 1))
    for a in ankles:
        assert g8.neighbourhood(a, 1) == (a - 1, a)
    assert g8.diameter == 3


def test_halfcheetah_chain_through_torso_and_coupling_tendon():
    assert make_graph(make_task("halfcheetah_6x1")).neighbourhood(2, 1) == (1, 2, 3)
    g = make_graph(make_task("coupled_halfcheetah_12x1"))
    # thighs (2, 3 and 8, 9) meet at their torsos, and the tendon joins the two torsos
    assert g.neighbourhood(2, 1) == (1, 2, 3, 8, 9)


def test_chain_and_full_options():
    task = make_task("ant_4x2")
    assert make_graph(task, "chain").diameter == 3
    assert make_graph(task, "full").neighbourhood(0, 1) == (0, 1, 2, 3)
    with pytest.raises(ValueError, match="unknown graph kind"):
        make_graph(task, "star")


def test_negative_kappa_is_refused():
    with pytest.raises(ValueError, match="kappa must be >= 0"):
        make_graph(make_task("ant_2x4")).neighbourhood(0, -1)


def test_cli_graph_json():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "coordinator.cli",
            "graph",
            "manyagent_ant_6x1",
            "--kappa",
            "1",
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    report = json.loads(out.stdout)
    assert report["diameter"] == 5 and report["neighbourhoods"]["0"] == [0, 1]
    assert report["neighbourhoods"]["3"] == [2, 3, 4]


def _hops_by_search(adjacency: np.ndarray) -> np.ndarray:
    n = len(adjacency)
    dist = np.full((n, n), -1, dtype=np.int64)
    for src in range(n):
        dist[src, src], queue = 0, [src]
        for u in queue:
            for v in np.flatnonzero(adjacency[u]):
                if dist[src, v] < 0:
                    dist[src, v] = dist[src, u] + 1
                    queue.append(v)
    return dist


def test_hop_distances_match_a_search_from_each_agent_on_random_graphs():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 40):
        for density in (0.0, 0.05, 0.3, 1.0):  # disconnected, sparse, dense, complete
            adjacency = rng.random((n, n)) < density
            adjacency = adjacency | adjacency.T
            np.fill_diagonal(adjacency, False)
            assert (AgentGraph(adjacency).hops == _hops_by_search(adjacency)).all(), (n, density)
    assert chain_graph(400).diameter == 399
