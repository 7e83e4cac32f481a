"""Any PettingZoo ``ParallelEnv`` as a safehop task: ``pz:<module>:<factory>[?key=value&...]``.

The factory (a callable in an importable module) returns the env; the query's keys are its
keyword arguments (values read as JSON where they parse: ``N=3``, ``continuous_actions=true``),
save three that are safehop's own:

- ``graph``: the agent graph. ``full`` (the default), ``none``, ``chain`` (in agent order), a
  list of edges by agent index or name (``0-1,1-2``), or ``<module>:<callable>`` returning
  one: a mapping agent → neighbours, or a list of edges, by index or name.
- ``cost_key``: the key of an agent's cost in ``infos[agent]`` (default ``cost``, Safety-
  Gymnasium's); where it is absent, the cost is 0 (a note says so when the task is read).
- ``episode_length``: the episode's length; by default the env's own ``max_cycles`` (or its
  ``spec.max_episode_steps``). The env's truncation ends an episode earlier.

Agents are the env's ``possible_agents`` in order; agent i's local state is its observation
flattened; Box actions (flattened, clipped to the bounds) or Discrete ones. Every agent must
stay to the end of every episode. Copy b's episodes are seeded from the copy's generator, and
a copy's state is the seed of its episode and the actions since: a checkpoint re-creates the
env, resets it with that seed and replays the actions, and refuses to go on where the replay
does not come back to the saved observations (an env that is not deterministic).
"""

from __future__ import annotations

import importlib
import json
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cache
from typing import Any, ClassVar
from urllib.parse import parse_qsl

import numpy as np
from gymnasium import spaces

from simulator.interface import (
    ActionSpace,
    Box,
    Discrete,
)

PREFIX = "pz:"
SAFEHOP_KEYS = ("graph", "cost_key", "episode_length")
FORM = "pz:<module>:<factory>[?key=value&...], e.g. pz:mpe2.simple_spread_v4:parallel_env?N=3"


class PettingZooTaskError(ValueError):
    """A ``pz:`` task that cannot be read or built (the message names the fix)."""


@dataclass(frozen=True)
class InfoCost:
    key: str
    present: bool

    def describe(self) -> str:
        where = f'infos[agent]["{self.key}"]'
        return where if self.present else f"0 (the env gives no {where})"


@dataclass(frozen=True)
class EnvTermination:
    body: None = None  # no body whose pose could end an episode
    cost_on_termination: bool = False

    def describe(self) -> str:
        return "the env's terminations and truncations"


@dataclass(frozen=True)
class PettingZooSpec:
    """A user's PettingZoo env as a task: how to build it, and what one built copy showed."""

    env_class: ClassVar[str] = "simulator.pettingzoo_vecenv:PettingZooVecEnv"

    name: str
    module: str
    factory: str
    kwargs: tuple[tuple[str, Any], ...]
    agent_names: tuple[str, ...]
    state_dims: list[int] = field(hash=False, compare=False)
    action_spaces: list[ActionSpace] = field(hash=False, compare=False)
    edges: tuple[tuple[int, int], ...]
    cost: InfoCost
    episode_length: int
    family: str = "pz"
    termination: EnvTermination = EnvTermination()
    paper_cost_limit: float | None = None
    local_rewards: bool = True  # StepResult.rewards: each agent's own reward
    settings: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def config(self) -> str:
        return self.name.removeprefix(PREFIX)

    @property
    def n_agents(self) -> int:
        return len(self.agent_names)

    @property
    def action_dims(self) -> list[int]:
        return [space.dim for space in self.action_spaces]

    def build(self):
        """A fresh copy of the env."""
        return _factory(self.module, self.factory)(**dict(self.kwargs))

    def adjacency(self) -> np.ndarray:
        adj = np.zeros((self.n_agents, self.n_agents), dtype=bool)
        for a, b in self.edges:
            adj[a, b] = adj[b, a] = True
        np.fill_diagonal(adj, False)
        return adj


def is_pettingzoo_task(name: str) -> bool:
    return name.startswith(PREFIX)


def pettingzoo_task_name(table: Mapping[str, Any]) -> str:
    """The task name of a config file's ``[task]`` table: ``env = "<module>:<factory>"``,
    its keyword arguments in ``[task.kwargs]``, and ``graph`` (a keyword, a callable's name
    or a list of edges ``[[0, 1], [1, 2]]``), ``cost_key`` and ``episode_length``."""
    unknown = set(table) - {"env", "kwargs", *SAFEHOP_KEYS}
    if "env" not in table or unknown:
        raise PettingZooTaskError(
            f'[task] takes env = "<module>:<factory>", kwargs, {", ".join(SAFEHOP_KEYS)}; '
            + (f"not {', '.join(sorted(unknown))}" if unknown else "env is missing")
        )
    query = dict(table.get("kwargs", {}))
    for key in SAFEHOP_KEYS:
        if key in table:
            value = table[key]
            if key == "graph" and isinstance(value, list):
                value = ",".join(f"{a}-{b}" for a, b in value)
            query[key] = value
    pairs = [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in query.items()]
    return PREFIX + str(table["env"]) + ("?" + "&".join(pairs) if pairs else "")


@cache
def pettingzoo_task(name: str) -> PettingZooSpec:
    """Read a ``pz:`` task, build one copy of its env and check what safehop needs of it."""
    module, factory, kwargs, options = _parse(name)
    make = _factory(module, factory)
    try:
        env = make(**kwargs)
    except (TypeError, ValueError) as err:
        raise PettingZooTaskError(
            f"{name}: {module}.{factory}(**{kwargs}) failed ({err}); fix the query's "
            "arguments (the keys other than graph, cost_key and episode_length go to it)"
        ) from None
    agents = list(getattr(env, "possible_agents", []) or [])
    if not agents or not all(hasattr(env, m) for m in ("reset", "step", "action_space")):
        raise PettingZooTaskError(
            f"{name}: {module}.{factory}(...) returned {type(env).__name__}, not a PettingZoo "
            "ParallelEnv with possible_agents, reset, step and the spaces; name a factory of "
            "one (e.g. a module's parallel_env)"
        )
    state_dims = [_observation_dim(name, a, env.observation_space(a)) for a in agents]
    action_spaces = [_action_space(name, a, env.action_space(a)) for a in agents]
    cost_key = str(options.get("cost_key", "cost"))
    present = _probe_costs(name, env, agents, cost_key)
    if not present:
        print(
            f"note: {name} gives no infos[agent][{cost_key!r}]: every cost is 0 "
            '(wrap the env to add one, docs/tasks.md "Your own environment")',
            file=sys.stderr,
        )
    return PettingZooSpec(
        name=name,
        module=module,
        factory=factory,
        kwargs=tuple(sorted(kwargs.items())),
        agent_names=tuple(agents),
        state_dims=state_dims,
        action_spaces=action_spaces,
        edges=_edges(name, options.get("graph", "full"), agents),
        cost=InfoCost(cost_key, present),
        episode_length=_episode_length(name, env, options),
    )


def _parse(name: str) -> tuple[str, str, dict, dict]:
    body, _, query = name.removeprefix(PREFIX).partition("?")
    module, sep, factory = body.partition(":")
    if not sep or not module or not factory:
        raise PettingZooTaskError(f"malformed task {name!r}: write {FORM}")
    kwargs, options = {}, {}
    for key, raw in parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)):
        value = _value(raw)
        (options if key in SAFEHOP_KEYS else kwargs)[key] = value
    return module, factory, kwargs, options


def _value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except ValueError:
        return raw


@cache
def _factory(module: str, factory: str) -> Callable:
    try:
        mod = _import(module)
    except ImportError as err:
        raise PettingZooTaskError(
            f"cannot import {module!r} for task pz:{module}:{factory} ({err}); install the "
            "package that provides it in this environment, or fix the module's name"
        ) from None
    target = getattr(mod, factory, None)
    if not callable(target):
        raise PettingZooTaskError(
            f"{module} has no callable {factory!r}; name the function that returns the "
            "ParallelEnv, e.g. pz:mpe2.simple_spread_v4:parallel_env"
        )
    return target


def _import(module: str):
    """A module, or a module's attribute that is one (``gymnasium_robotics.mamujoco_v1``)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        parent, dot, attr = module.rpartition(".")
        if not dot:
            raise
        found = getattr(importlib.import_module(parent), attr, None)
        if found is None:
            raise
        return found


def _observation_dim(name: str, agent: str, space: spaces.Space) -> int:
    if not isinstance(space, spaces.Box):
        raise PettingZooTaskError(
            f"{name}: agent {agent}'s observation space is {space}, not a Box; wrap the env "
            "to give Box observations (e.g. one-hot a Discrete one)"
        )
    return int(np.prod(space.shape))


def _action_space(name: str, agent: str, space: spaces.Space) -> ActionSpace:
    if isinstance(space, spaces.Discrete):
        if int(space.start) != 0:
            raise PettingZooTaskError(
                f"{name}: agent {agent}'s Discrete actions start at {space.start}; safehop's "
                "start at 0: wrap the env to shift them"
            )
        return Discrete(int(space.n))
    if isinstance(space, spaces.Box):
        return Box(space.low.reshape(-1).astype(np.float64), space.high.reshape(-1).astype(float))
    raise PettingZooTaskError(
        f"{name}: agent {agent}'s action space is {space}; safehop learns Box and Discrete "
        "actions only: wrap the env to give one of them"
    )


def _probe_costs(name: str, env, agents: list[str], key: str) -> bool:
    """One step with sampled actions: are the costs there, and are they numbers?"""
    env.reset(seed=0)
    for agent in agents:
        env.action_space(agent).seed(0)
    _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in agents})
    present = False
    for agent in agents:
        info = infos.get(agent, {})
        if key in info:
            present = True
            read_cost(name, agent, key, info[key])
    return present


def read_cost(name: str, agent: str, key: str, value: Any) -> float:
    """An agent's cost as a float, or an error naming the task, the agent and the key."""
    try:
        cost = float(value)
    except (TypeError, ValueError):
        cost = math.nan
    if not math.isfinite(cost):
        raise PettingZooTaskError(
            f"{name}: infos[{agent!r}][{key!r}] is {value!r}, not a finite number; the env "
            "must give each agent's cost as a float"
        )
    return cost


def _episode_length(name: str, env, options: dict) -> int:
    length = options.get("episode_length")
    if length is None:
        unwrapped = getattr(env, "unwrapped", env)
        length = getattr(unwrapped, "max_cycles", None) or getattr(env, "max_cycles", None)
        spec = getattr(env, "spec", None)
        length = length or getattr(spec, "max_episode_steps", None)
    if not isinstance(length, int) or length < 1:
        raise PettingZooTaskError(
            f"{name}: the env declares no episode length (max_cycles); add "
            "episode_length=<steps> to the task's query"
        )
    return length


def _edges(name: str, graph: Any, agents: list[str]) -> tuple[tuple[int, int], ...]:
    n = len(agents)
    if graph == "full":
        return tuple((a, b) for a in range(n) for b in range(a + 1, n))
    if graph == "none":
        return ()
    if graph == "chain":
        return tuple((a, a + 1) for a in range(n - 1))
    if not isinstance(graph, str):
        graph = str(graph)
    if ":" in graph:
        module, _, attr = graph.partition(":")
        listed = _factory(module, attr)(list(agents))
    else:
        listed = [tuple(edge.split("-")) for edge in graph.split(",") if edge]
    if isinstance(listed, Mapping):
        listed = [(a, b) for a, hood in listed.items() for b in hood]
    edges = []
    for edge in listed:
        if len(edge) != 2:
            raise PettingZooTaskError(
                f"{name}: graph edge {edge!r} is not a pair; write edges as a-b,c-d"
            )
        a, b = (_agent_index(name, x, agents) for x in edge)
        edges.append((min(a, b), max(a, b)))
    return tuple(sorted(set(e for e in edges if e[0] != e[1])))


def _agent_index(name: str, agent: Any, agents: list[str]) -> int:
    if isinstance(agent, str) and agent in agents:
        return agents.index(agent)
    text = str(agent)
    if text.isdigit() and int(text) < len(agents):
        return int(text)
    raise PettingZooTaskError(
        f"{name}: the graph names agent {agent!r}, which the env does not have; its agents "
        f"are {', '.join(agents)} (or their indices 0..{len(agents) - 1})"
    )
