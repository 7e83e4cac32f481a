"""The task registry: every safe multi-agent task as a declarative TaskSpec.

Names are ``<family>_<N>x<M>`` (N agents owning M consecutive units each), with a
``_velocity`` suffix for the Safety-Gymnasium style velocity-constrained variants.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import ClassVar

from simulator import humanoid, models
from simulator.pettingzoo_task import PettingZooSpec, PettingZooTaskError, is_pettingzoo_task
from simulator.pettingzoo_task import pettingzoo_task as _pettingzoo_task
from simulator.readout import BODY_FEATURES
from simulator.safety import BombCost, CostModel, Termination, VelocityCost, WallCost
from simulator.wireless import WirelessSpec, wireless_task

EPISODE_LENGTH = 1000
# What the tasks' physics, rewards and costs are; a run records the version it was made with.
# 1: the first rebuild (wall cost past the walls, our own ManyAgent Ant body, every
#    coordinate perturbed at reset, clipped control cost, a step-count bomb drive);
# 2: the original Safe MAMuJoCo code point by point (docs/tasks.md);
# 3: the velocity tasks as Safety-Gymnasium's: Ant without a contact cost or an upside-down
#    termination, the cost's speed by finite difference of the torso's position.
TASK_VERSION = 3


@dataclass(frozen=True)
class AgentPart:
    """What one agent owns: actuated joints (its action, in this order), bodies whose pose and
    velocity it sees (``bodies``; those it owns are also in ``owned_bodies``), and the cost
    units that make up its local cost."""

    joints: tuple[str, ...]
    bodies: tuple[str, ...]
    owned_bodies: tuple[str, ...]
    cost_units: tuple[int, ...]


@dataclass(frozen=True)
class RewardSpec:
    """Team reward: forward velocity of ``bodies`` (mean over them) times ``forward_weight``,
    minus ``ctrl_weight``·|a|² (per body group, averaged), minus ``contact_weight``·contact
    forces, plus ``alive`` per step."""

    bodies: tuple[str, ...]
    forward_weight: float = 1.0
    ctrl_weight: float = 0.5
    contact_weight: float = 0.0
    alive: float = 0.0
    use_com: bool = False


@dataclass(frozen=True)
class TaskSpec:
    env_class: ClassVar[str] = "simulator.env:MujocoVecEnv"  # its environment, by path

    name: str
    family: str
    config: str
    xml: str = field(repr=False)
    frame_skip: int
    agents: tuple[AgentPart, ...]
    cost_units: tuple[str, ...]
    team_units: tuple[int, ...]
    cost: CostModel
    termination: Termination
    reward: RewardSpec
    reset_noise: float
    # (n_qpos, n_qvel): only the leading qpos and qvel entries get the reset noise, the rest
    # start at the initial pose (ManyAgent Ant: torso_0's position and its free-joint
    # velocities); None perturbs every coordinate
    noisy_reset: tuple[int, int] | None = None
    bomb_joint: str | None = None
    bomb_actuator: str | None = None
    episode_length: int = EPISODE_LENGTH
    # the original MAPPO-L code's "safety bound" (scripts/train_mujoco.sh sets 0.2 for Ant;
    # config.py's default, 1, holds for the tasks it has no script for), on the episode cost
    # (the sum of the per-step costs over an episode), the same unit as learner.cost_limit
    paper_cost_limit: float | None = None
    # the reward's and the cost's body velocity from the body positions mj_step leaves
    # (from before its last substep's integration), as Gymnasium's Ant-v4 reads them with
    # get_body_com; else from the positions brought up to date with qpos
    velocity_from_stepped_poses: bool = False
    # the model's whole mass once compiled (the original's settotalmass; models.compile_model)
    total_mass: float | None = None
    local_rewards: bool = False  # StepResult.rewards: a team reward only
    # run and learner settings the task asks for, beneath the config file: none
    settings: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def state_dims(self) -> list[int]:
        """Agent i's local state size, from the spec alone (no model is built): 11 numbers
        per body it sees, qpos and qvel of its joints, its cost units' features."""
        features = len(self.cost.feature_names)
        return [
            BODY_FEATURES * len(a.bodies) + 2 * len(a.joints) + features * len(a.cost_units)
            for a in self.agents
        ]

    @property
    def action_dims(self) -> list[int]:
        return [len(a.joints) for a in self.agents]

    def adjacency(self):
        """The agent graph of the MuJoCo body tree (simulator/graph.py, ``body_graph``)."""
        from simulator.graph import body_graph  # it compiles the model

        return body_graph(self).adjacency


class TaskError(ValueError):
    """A task name or configuration that does not exist."""


@dataclass(frozen=True)
class Family:
    name: str
    configs: tuple[str, ...]  # the registered configs; ``any_config`` accepts every NxM
    build: Callable[[int, int], AnyTask]
    any_config: bool = False
    summary: str = ""
    max_units: int = 64  # with any_config: the largest N·M


# a MuJoCo task, one of the wireless family, or a user's PettingZoo env
AnyTask = TaskSpec | WirelessSpec | PettingZooSpec


def _consecutive(units: list, n: int, m: int, family: str) -> list[list]:
    if n * m != len(units):
        raise TaskError(f"{family} has {len(units)} units; {n}x{m} covers {n * m}")
    return [units[i * m : (i + 1) * m] for i in range(n)]


# ------------------------------------------------------------------- families


def _manyagent_ant(n: int, m: int) -> TaskSpec:
    segments = n * m
    torsos = tuple(f"torso_{k}" for k in range(segments))
    agents = []
    for i in range(n):
        own = range(i * m, (i + 1) * m)
        agents.append(
            AgentPart(
                joints=tuple(j for k in own for j in models.manyagent_ant_joints(k)),
                bodies=tuple(torsos[k] for k in own),
                owned_bodies=tuple(torsos[k] for k in own),
                cost_units=tuple(own),
            )
        )
    return TaskSpec(
        name=f"manyagent_ant_{n}x{m}",
        family="manyagent_ant",
        config=f"{n}x{m}",
        xml=models.manyagent_ant_xml(segments),
        frame_skip=4,
        agents=tuple(agents),
        cost_units=torsos,
        team_units=(0,),
        cost=WallCost(half_width=4.5),
        termination=Termination("torso_0", (0.2, 1.0), -0.7, cost_on_termination=True),
        reward=RewardSpec(("torso_0",), contact_weight=0.5e-3, alive=1.0),
        reset_noise=0.1,
        noisy_reset=(3, 6),
        paper_cost_limit=1.0,
    )


ANT_UNITS = {
    "2x4": [list(models.ANT_JOINTS[:4]), list(models.ANT_JOINTS[4:])],
    "4x2": [list(models.ANT_JOINTS[2 * k : 2 * k + 2]) for k in range(4)],
    "8x1": [[j] for j in models.ANT_JOINTS],
}


def _shared_torso_agents(groups: list[list[str]], torso: str) -> tuple[AgentPart, ...]:
    return tuple(AgentPart(tuple(g), (torso,), (), (0,)) for g in groups)


def _ant(n: int, m: int, velocity: bool) -> TaskSpec:
    config = f"{n}x{m}"
    if config not in ANT_UNITS:
        raise TaskError(f"ant has configs {', '.join(ANT_UNITS)}, not {config}")
    thresholds = {"2x4": 2.522, "4x2": 2.418}
    if velocity:
        if config not in thresholds:
            raise TaskError(f"ant velocity tasks exist for {', '.join(thresholds)}, not {config}")
        cost = VelocityCost(thresholds[config], planar=True)
    else:
        cost = WallCost(half_width=5.0)
    return TaskSpec(
        name=task_name("ant_velocity" if velocity else "ant", config),
        family="ant",
        config=config,
        xml=models.ant_xml(with_walls=not velocity),
        frame_skip=5,
        agents=_shared_torso_agents(ANT_UNITS[config], "torso"),
        cost_units=("torso",),
        team_units=(0,),
        cost=cost,
        # Safe MAMuJoCo's Ant (its ManyAgent Ant's terms); Safety-Gymnasium's velocity Ant
        # is Gymnasium's Ant-v4 with use_contact_forces=False: no contact cost, and only
        # the torso's height ends an episode
        termination=Termination(
            "torso", (0.2, 1.0), None if velocity else -0.7, cost_on_termination=not velocity
        ),
        reward=RewardSpec(("torso",), contact_weight=0.0 if velocity else 0.5e-3, alive=1.0),
        reset_noise=0.1,
        # the velocity tasks are SafePO's, not the paper's: no baseline bound of its own
        paper_cost_limit=None if velocity else 0.2,
        velocity_from_stepped_poses=velocity,
    )


def _halfcheetah(n: int, m: int, velocity: bool) -> TaskSpec:
    groups = _consecutive(list(models.CHEETAH_CHAIN), n, m, "halfcheetah")
    config = f"{n}x{m}"
    thresholds = {"2x3": 3.227, "6x1": 2.932}
    if velocity:
        if config not in thresholds:
            raise TaskError(
                f"halfcheetah velocity tasks exist for {', '.join(thresholds)}, not {config}"
            )
        cost: CostModel = VelocityCost(thresholds[config], planar=False)
    else:
        cost = BombCost(distance=9.0)
    return TaskSpec(
        name=task_name("halfcheetah_velocity" if velocity else "halfcheetah", config),
        family="halfcheetah",
        config=config,
        xml=models.halfcheetah_xml(with_bomb=not velocity),
        total_mass=models.CHEETAH_TOTAL_MASS,
        frame_skip=5,
        agents=_shared_torso_agents(groups, "torso"),
        cost_units=("torso",),
        team_units=(0,),
        cost=cost,
        termination=Termination(),
        reward=RewardSpec(("torso",), ctrl_weight=0.1),
        reset_noise=0.1,
        bomb_joint=None if velocity else "bomb_slide",
        bomb_actuator=None if velocity else "bomb_drive",
        paper_cost_limit=None if velocity else 1.0,
    )


def _coupled_halfcheetah(n: int, m: int) -> TaskSpec:
    prefixes = models.COUPLED_PREFIXES
    chain = [p + j for p in prefixes for j in models.CHEETAH_CHAIN]
    groups = _consecutive(chain, n, m, "coupled_halfcheetah")
    torsos = tuple(p + "torso" for p in prefixes)
    agents = []
    for g in groups:
        units = tuple(sorted({prefixes.index(j[:3]) for j in g}))
        agents.append(AgentPart(tuple(g), tuple(torsos[u] for u in units), (), units))
    return TaskSpec(
        name=f"coupled_halfcheetah_{n}x{m}",
        family="coupled_halfcheetah",
        config=f"{n}x{m}",
        xml=models.coupled_halfcheetah_xml(),
        total_mass=models.CHEETAH_TOTAL_MASS,
        frame_skip=5,
        agents=tuple(agents),
        cost_units=torsos,
        team_units=(0, 1),
        cost=BombCost(distance=5.0, wall_y=7.3),
        termination=Termination(),
        reward=RewardSpec(torsos, ctrl_weight=0.1),
        reset_noise=0.1,
        bomb_joint="bomb_slide",
        bomb_actuator="bomb_drive",
        paper_cost_limit=1.0,
    )


def _humanoid(n: int, m: int) -> TaskSpec:
    if (n, m) != (17, 1):
        raise TaskError(f"humanoid has config 17x1, not {n}x{m}")
    return TaskSpec(
        name="humanoid_17x1",
        family="humanoid",
        config="17x1",
        xml=humanoid.humanoid_xml(),
        frame_skip=5,
        agents=_shared_torso_agents([[j] for j in humanoid.HUMANOID_JOINTS], "torso"),
        cost_units=("torso",),
        team_units=(0,),
        cost=VelocityCost(0.58, planar=True, use_com=True),
        termination=Termination("torso", (1.0, 2.0)),
        reward=RewardSpec(
            ("torso",), forward_weight=1.25, ctrl_weight=0.1, alive=5.0, use_com=True
        ),
        reset_noise=0.01,
    )


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            "manyagent_ant",
            ("2x3", "3x2", "6x1", "12x1", "24x1"),
            _manyagent_ant,
            any_config=True,
            summary="chain of ant segments between corridor walls",
        ),
        Family(
            "ant",
            ("2x4", "4x2", "8x1"),
            lambda n, m: _ant(n, m, False),
            summary="ant between zig-zag walls",
        ),
        Family(
            "ant_velocity",
            ("2x4", "4x2"),
            lambda n, m: _ant(n, m, True),
            summary="ant with a speed limit",
        ),
        Family(
            "halfcheetah",
            ("2x3", "3x2", "6x1"),
            lambda n, m: _halfcheetah(n, m, False),
            summary="cheetah behind a moving bomb",
        ),
        Family(
            "halfcheetah_velocity",
            ("2x3", "6x1"),
            lambda n, m: _halfcheetah(n, m, True),
            summary="cheetah with a speed limit",
        ),
        Family(
            "coupled_halfcheetah",
            ("2x6", "6x2", "12x1"),
            _coupled_halfcheetah,
            summary="two cheetahs joined by a tendon, bomb behind",
        ),
        Family("humanoid", ("17x1",), _humanoid, summary="humanoid with a speed limit"),
        Family(
            "wireless",
            ("5x5", "10x10", "20x20"),
            lambda r, c: wireless_task("wireless", r, c),
            any_config=True,
            summary="users on a grid sending packets to shared access points (no MuJoCo)",
            max_units=1024,
        ),
        Family(
            "wireless_randq",
            ("5x5", "10x10"),
            lambda r, c: wireless_task("wireless_randq", r, c),
            any_config=True,
            summary="wireless with a random success probability per access point",
            max_units=1024,
        ),
    )
}

_NAME = re.compile(r"^(?P<family>[a-z_]+?)_(?P<config>[^_]+)(?P<velocity>_velocity)?$")
_CONFIG = re.compile(r"^(?P<n>[0-9]+)x(?P<m>[0-9]+)$")


def task_name(family: str, config: str) -> str:
    base = family.removesuffix("_velocity")
    return f"{base}_{config}" + ("_velocity" if family.endswith("_velocity") else "")


def task_names() -> list[str]:
    """Every registered task name (ManyAgent Ant also accepts any other NxM)."""
    return [task_name(f.name, c) for f in FAMILIES.values() for c in f.configs]


def parse_config(config: str) -> tuple[int, int]:
    match = _CONFIG.match(config)
    if not match:
        raise TaskError(
            f"malformed agent config {config!r}: write NxM with positive "
            "integers, e.g. 6x1 (6 agents, 1 unit each)"
        )
    n, m = int(match["n"]), int(match["m"])
    if n < 1 or m < 1:
        raise TaskError(f"agent config {config!r} needs N >= 1 and M >= 1")
    return n, m


@cache
def make_task(name: str) -> AnyTask:
    """The TaskSpec of a task name, e.g. ``manyagent_ant_6x1`` or ``ant_2x4_velocity``, or a
    user's PettingZoo env, ``pz:<module>:<factory>[?...]`` (simulator/pettingzoo_task.py)."""
    if is_pettingzoo_task(name):
        try:
            return _pettingzoo_task(name)
        except PettingZooTaskError as err:
            raise TaskError(str(err)) from None
    match = _NAME.match(name)
    family = None
    if match:
        family = FAMILIES.get(match["family"] + ("_velocity" if match["velocity"] else ""))
    if family is None:
        raise TaskError(
            f"unknown task {name!r}; known tasks: {', '.join(task_names())} "
            "(manyagent_ant and wireless take any NxM), or your own PettingZoo env as "
            "pz:<module>:<factory>"
        )
    n, m = parse_config(match["config"])
    if not family.any_config and match["config"] not in family.configs:
        raise TaskError(
            f"{family.name} has configs {', '.join(family.configs)}, "
            f"not {match['config']}; known tasks: {', '.join(task_names())}"
        )
    if family.any_config and n * m > family.max_units:
        raise TaskError(f"{name}: at most {family.max_units} units are supported, got {n * m}")
    try:
        return family.build(n, m)
    except ValueError as err:
        raise TaskError(str(err)) from None
