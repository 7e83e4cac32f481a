"""The typed run configuration: defaults, named presets, a TOML file and CLI overrides,
validated with errors that name the field and the fix."""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from bus.schema import size_limits
from coordinator.presets import PRESETS, PROFILES, Preset
from node.agent.config import LEARNER_TABLES, LearnerConfig, consensus_length
from node.rules.registry import RULES
from simulator.catalog import Topology, make_topology
from simulator.graph import GRAPH_KINDS, make_graph
from simulator.interface import COST_MODES, REWARD_MODES, Discrete
from simulator.pettingzoo_task import pettingzoo_task_name
from simulator.saute import SauteSpec, SimmerSpec
from simulator.tasks import TASK_VERSION, TaskError, make_task

TRANSPORTS = ("zenoh", "inproc")
ORDERS = ("random", "fixed")


class ConfigError(ValueError):
    """A run configuration that cannot run; the message says which field and how to fix it."""


@dataclass
class RunConfig:
    task: str = "manyagent_ant_6x1"
    task_version: int = TASK_VERSION  # of the tasks' physics, rewards and costs (docs/tasks.md)
    preset: str = "scal-mappo-l"
    profile: str = "default"  # the learner settings beneath the file and --set (PROFILES)
    kappa: int | None = None  # scal-mappo-l default: 1
    graph: str = "body"
    cost_mode: str = "team"
    reward_mode: str = "team"  # or "neighbourhood" (mean own reward within κ hops), "own"
    seed: int = 0
    steps: int = 160_000  # total env steps (copies x control steps)
    num_envs: int = 16
    # groups of copies in flight: one steps while the learners act on another. 2 hides the
    # round trip where cores are to spare; on a 2-core machine the extra messages cost more
    # CPU than the overlap saves (docs/benchmarks.md), hence 1
    env_groups: int = 1
    rollout_length: int = 1000
    episode_length: int | None = None  # None: the task's 1000
    order: str = "random"
    transport: str = "zenoh"
    endpoint: str = "tcp/127.0.0.1:7447"  # the coordinator's embedded router
    startup_timeout_s: float = (
        240.0  # every process alive by then (24 nodes importing torch on 2 cores: ~100 s)
    )
    step_timeout_s: float = 30.0  # the simulator's wait for the actions of one step
    train_timeout_s: float = 600.0  # waits that span a training phase
    torch_threads: int = 1
    # local cluster: the nodes run this much nicer than the simulator, whose physics is the
    # bottleneck, so that their inference and critic updates fill the CPU it leaves free
    node_niceness: int = 10
    # crash recovery: how many times a run may rewind to its last checkpoint after losing a
    # process (killed, or hung past the liveliness lease) before it gives up; 0 fails at once
    max_restarts: int = 3
    # enforced limits at the router: "off", "usrpwd" (access control by user name, a fresh
    # password per process) or "mtls" (access control by certificate common name, over TLS)
    secure: str = "off"
    # local cluster: run the simulator and node i in the network namespaces <netns>sim and
    # <netns>n<i> (made by `safehop netns up`); "" runs them where the coordinator runs
    netns: str = ""
    # local cluster: agents per node process (each in its own thread and session); None
    # picks as many as the machine's memory needs (coordinator/runners.py)
    agents_per_process: int | None = None
    # the agents of a node process (in-process: of each agents_per_process) that share an
    # architecture computed as one batch: rollout inference and critic updates (node/stacked.py,
    # node/host.py). The numbers then differ from an unstacked run's from the last bits on,
    # and equal the other transport's for the same agents_per_process (docs/benchmarks.md)
    stack_agents: bool = False
    # Saute (simulator/saute.py): each copy's remaining cost budget in every agent's state,
    # and the reward replaced by saute_unsafe_reward once it is spent; J_c and the metrics
    # stay on the task's own reward and cost
    saute: bool = False
    saute_gamma: float = 0.999
    saute_unsafe_reward: float = -1.0
    # Simmer (simulator/saute.py): Saute with the episode budget scheduled by a PID on the
    # episode cost, once per rollout, from simmer_start (None: the limit) up to the limit
    simmer: bool = False
    simmer_start: float | None = None
    simmer_kp: float = 5e-4
    simmer_ki: float = 1e-5
    simmer_kd: float = 0.0
    simmer_polyak: float = 0.995
    simmer_window: int = 100
    learner: LearnerConfig = field(default_factory=LearnerConfig)

    # ---------------------------------------------------------------- derived

    @property
    def preset_spec(self) -> Preset:
        return PRESETS[self.preset]

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.rollout_length

    @property
    def iterations(self) -> int:
        return self.steps // self.steps_per_iteration

    def progress(self, iteration: int) -> float:
        """The fraction of the run done before iteration ``iteration`` (1-based) trains: what
        its schedules (the actor's lr decay, the networked learners' steps) read, in every
        transport."""
        return (iteration - 1) / self.iterations

    def resolved_kappa(self, diameter: int) -> int:
        preset = self.preset_spec.kappa
        if preset == "diameter":
            return diameter
        if preset is not None:
            return int(preset)
        return 1 if self.kappa is None else self.kappa

    def topology(self) -> Topology:
        """The run's task, graph, κ (the preset's or the user's) and neighbourhoods; with
        Saute every state has the budget's column more."""
        diameter = make_graph(make_task(self.task), self.graph).diameter
        topology = make_topology(self.task, self.graph, self.resolved_kappa(diameter))
        if not self.budgeted:
            return topology
        return replace(topology, state_dims=tuple(d + 1 for d in topology.state_dims))

    @property
    def budgeted(self) -> bool:
        """Saute's budget in the state (Simmer is Saute with a scheduled budget)."""
        return self.saute or self.simmer

    def saute_spec(self) -> SauteSpec | None:
        """The Saute budget the envs carry, or None without it."""
        if not self.budgeted:
            return None
        length = self.resolved_episode_length(make_task(self.task).episode_length)
        simmer = None
        if self.simmer:
            start = self.learner.cost_limit if self.simmer_start is None else self.simmer_start
            simmer = SimmerSpec(
                start,
                self.simmer_kp,
                self.simmer_ki,
                self.simmer_kd,
                self.simmer_polyak,
                self.simmer_window,
            )
        return SauteSpec(
            self.learner.cost_limit, length, self.saute_gamma, self.saute_unsafe_reward, simmer
        )

    def _validate_simmer(self) -> None:
        limit = self.learner.cost_limit
        start = self.simmer_start
        if start is not None and (not isinstance(start, int | float) or isinstance(start, bool)):
            raise ConfigError(f"simmer_start must be a number (an episode cost), got {start!r}")
        if not isinstance(self.simmer_window, int) or isinstance(self.simmer_window, bool):
            raise ConfigError(
                f"simmer_window must be a whole number of episodes, got {self.simmer_window!r}"
            )
        if start is not None and not 0 < start <= limit:
            raise ConfigError(
                f"simmer_start must lie in (0, learner.cost_limit = {limit}], got "
                f"{self.simmer_start}; leave it unset to start at the limit"
            )
        if not 0 <= self.simmer_polyak < 1:
            raise ConfigError(f"simmer_polyak must lie in [0, 1), got {self.simmer_polyak}")
        if self.simmer_window < 1:
            raise ConfigError(f"simmer_window must be >= 1 episode, got {self.simmer_window}")

    def message_limits(self, keys, topology: Topology) -> dict[str, int]:
        """The largest legitimate message per key of this run, in bytes (bus/schema.py)."""
        rows = -(-self.num_envs // self.env_groups)  # the largest env group
        n = topology.task.n_agents
        consensus = self.consensus_length(topology)
        return size_limits(
            keys,
            topology.state_dims,
            topology.action_dims,
            rows,
            self.steps_per_iteration,
            n + 2,
            consensus,
        )

    def consensus_length(self, topology: Topology) -> int:
        """Values in one consensus message of this run (0: its preset sends none)."""
        if not RULES[self.preset_spec.update].phases_on("consensus"):
            return 0
        counts = [getattr(space, "n", 0) for space in topology.action_spaces]
        return consensus_length(counts, [topology.input_dim(j) for j in range(len(counts))])

    def consensus_links(self, topology: Topology) -> tuple[tuple[int, ...], ...] | None:
        """Who sends whom consensus messages (each agent's closed neighbourhood on the
        communication graph), None when the preset sends none."""
        return topology.links if self.consensus_length(topology) else None

    def resolved_episode_length(self, task_episode_length: int) -> int:
        """The configured episode length, or the task's own where none is set."""
        return self.episode_length or task_episode_length

    def learner_config(self) -> LearnerConfig:
        return replace(self.learner, update=self.preset_spec.update)

    # ---------------------------------------------------------------- checks

    def validate(self) -> RunConfig:
        def choose(name: str, value: str, options) -> None:
            if value not in options:
                raise ConfigError(f"unknown {name} {value!r}; choose one of {', '.join(options)}")

        choose("preset", self.preset, PRESETS)
        choose("graph", self.graph, GRAPH_KINDS)
        choose("cost_mode", self.cost_mode, COST_MODES)
        choose("reward_mode", self.reward_mode, REWARD_MODES)
        choose("order", self.order, ORDERS)
        choose("transport", self.transport, TRANSPORTS)
        task = make_task(self.task)  # raises TaskError listing the known tasks
        if self.reward_mode != "team" and not task.local_rewards:
            raise ConfigError(
                f"reward_mode {self.reward_mode} needs each agent's own reward, and {self.task} "
                "has only a team reward; use reward_mode team (or a wireless task)"
            )
        if self.task_version != TASK_VERSION:
            raise ConfigError(
                f"task_version {self.task_version} is not this safehop's task version "
                f"{TASK_VERSION} (docs/tasks.md says what changed); delete the task_version "
                "line to run on the current tasks"
            )
        if self.kappa is not None and self.kappa < 0:
            raise ConfigError(f"kappa must be >= 0, got {self.kappa}")
        fixed = self.preset_spec.kappa
        if self.kappa is not None and fixed is not None:
            raise ConfigError(
                f"preset {self.preset} fixes kappa to {fixed}; drop --kappa or "
                "use preset scal-mappo-l"
            )
        for name in ("num_envs", "rollout_length", "steps", "torch_threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 1 <= self.env_groups <= self.num_envs:
            raise ConfigError(
                f"env_groups must lie in 1..num_envs ({self.num_envs}), got {self.env_groups}"
            )
        if self.agents_per_process is not None and self.agents_per_process < 1:
            raise ConfigError(f"agents_per_process must be >= 1, got {self.agents_per_process}")
        if self.netns and (self.agents_per_process or 1) > 1:
            raise ConfigError(
                "netns puts each agent's process in its own namespace; it needs "
                "agents_per_process = 1"
            )
        if self.episode_length is not None and self.episode_length < 1:
            raise ConfigError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.steps % self.steps_per_iteration:
            raise ConfigError(
                f"steps ({self.steps}) is not a multiple of the rollout (num_envs x "
                f"rollout_length = {self.steps_per_iteration}); use e.g. "
                f"{max(1, round(self.steps / self.steps_per_iteration)) * self.steps_per_iteration}"
            )
        if self.secure not in ("off", "usrpwd", "mtls"):
            raise ConfigError(f"secure must be off, usrpwd or mtls, not {self.secure!r}")
        if self.netns and not (self.netns.isalnum() and len(self.netns) <= 8):
            raise ConfigError(f"netns prefix {self.netns!r}: use up to 8 letters or digits")
        if self.max_restarts < 0:
            raise ConfigError(f"max_restarts must be >= 0, got {self.max_restarts}")
        if not 0 <= self.node_niceness <= 19:
            raise ConfigError(f"node_niceness must lie in 0..19, got {self.node_niceness}")
        for name in ("startup_timeout_s", "step_timeout_s", "train_timeout_s"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.preset_spec.networked and not all(
            isinstance(space, Discrete) for space in self.topology().action_spaces
        ):
            raise ConfigError(
                f"preset {self.preset} learns a Q-value per action and needs discrete "
                f"actions; {self.task} has continuous ones: use a wireless task"
            )
        if self.budgeted and not 0 < self.saute_gamma <= 1:
            raise ConfigError(f"saute_gamma must lie in (0, 1], got {self.saute_gamma}")
        if self.budgeted and self.learner.cost_limit <= 0:
            raise ConfigError(
                f"saute spends a budget of learner.cost_limit ({self.learner.cost_limit}); "
                "give a limit > 0"
            )
        if self.simmer:
            self._validate_simmer()
        try:
            self.learner.validate()
        except ValueError as err:
            raise ConfigError(str(err)) from None
        return self

    # ---------------------------------------------------------------- I/O

    def to_toml(self) -> str:
        top = {k: v for k, v in asdict(self).items() if k != "learner"}
        lines = [f"{k} = {_toml_value(v)}" for k, v in top.items() if v is not None]
        learner = asdict(self.learner)
        tables = {name: learner.pop(name) for name in LEARNER_TABLES}
        lines += ["", "[learner]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in learner.items()]
        for name, table in tables.items():
            lines += ["", f"[learner.{name}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)


def _apply(target, values: dict, where: str):
    known = {f.name: f for f in fields(target)}
    out = {}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"unknown setting {where}{key!r}; known: {', '.join(known)}")
        out[key] = value
    return replace(target, **out)


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> RunConfig:
    """Defaults, then the TOML file, then overrides (``learner.x`` keys reach the learner)."""
    text = None
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        text = path.read_text()
    return config_from_toml(text, overrides, where=str(path))


def config_from_toml(
    text: str | None, overrides: dict | None = None, where: str = "config"
) -> RunConfig:
    cfg = RunConfig()
    data: dict = {}
    if text is not None:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{where} is not valid TOML: {err}") from None
    merged = {k: v for k, v in data.items() if k != "learner"}
    learner = dict(data.get("learner", {}))
    tables = {name: dict(learner.pop(name, {})) for name in LEARNER_TABLES}
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        table = next((t for t in LEARNER_TABLES if key.startswith(f"learner.{t}.")), None)
        if table is not None:
            tables[table][key.removeprefix(f"learner.{table}.")] = value
        elif key.startswith("learner."):
            learner[key.removeprefix("learner.")] = value
        else:
            merged[key] = value
    profile = merged.get("profile", cfg.profile)
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r}; choose one of {', '.join(PROFILES)}")
    run_fields = {f.name for f in fields(RunConfig)}
    # beneath the file and --set: what the task asks for (its discount, cost limit), what
    # the preset does, then the profile
    if isinstance(merged.get("task"), dict):
        try:
            merged["task"] = pettingzoo_task_name(merged["task"])
        except ValueError as err:
            raise ConfigError(str(err)) from None
    preset = PRESETS.get(merged.get("preset", cfg.preset))
    layers = (_task_settings(merged.get("task", cfg.task)), preset.settings if preset else {})
    for source in (*layers, PROFILES[profile]):
        for key, value in source.items():
            if key in LEARNER_TABLES:
                _layer_table(tables[key], value)
            else:
                (merged if key in run_fields else learner).setdefault(key, value)
    cfg = _apply(cfg, merged, "")
    learner_cfg = _apply(cfg.learner, learner, "learner.")
    for name, values in tables.items():
        setattr(learner_cfg, name, _apply(getattr(learner_cfg, name), values, f"learner.{name}."))
    cfg = replace(cfg, learner=learner_cfg)
    _check_types(cfg)
    return _with_preset_update(cfg, "update" in learner).validate()


def _layer_table(table: dict, settings: dict) -> None:
    """``settings`` beneath ``table``; a nested table in them holds the settings of one
    rule, and only the rule ``table`` ends up with is laid beneath it."""
    for name, setting in settings.items():
        if not isinstance(setting, dict):
            table.setdefault(name, setting)
    rule = table.get("rule")
    for name, setting in (settings.get(rule, {}) if isinstance(rule, str) else {}).items():
        table.setdefault(name, setting)


def _task_settings(name: str) -> dict:
    """The settings a task declares for its runs (the wireless tasks: γ, cost mode, limit)."""
    try:
        return make_task(name).settings
    except TaskError:
        return {}  # validate() names the unknown task and lists the known ones


def _with_preset_update(cfg: RunConfig, given: bool) -> RunConfig:
    """The config with the update rule its preset runs, so that config.toml records what
    ran; a different rule given explicitly is an error."""
    if cfg.preset not in PRESETS:
        return cfg  # validate() names the unknown preset
    update = PRESETS[cfg.preset].update
    if given and cfg.learner.update != update:
        raise ConfigError(
            f"preset {cfg.preset} runs update rule {update!r}, not "
            f"{cfg.learner.update!r}; drop learner.update or choose another preset"
        )
    return replace(cfg, learner=replace(cfg.learner, update=update))


def _check_types(cfg: RunConfig) -> None:
    for name in ("kappa", "episode_length", "agents_per_process"):
        value = getattr(cfg, name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
    targets = [(cfg, ""), (cfg.learner, "learner.")]
    targets += [(getattr(cfg.learner, t), f"learner.{t}.") for t in LEARNER_TABLES]
    for target, prefix in targets:
        defaults = type(target)()
        for f in fields(target):
            value, default = getattr(target, f.name), getattr(defaults, f.name)
            if f.name in ("learner", *LEARNER_TABLES) or value is None or default is None:
                continue
            if (
                isinstance(default, bool) != isinstance(value, bool)
                or (isinstance(default, (int, float)) and not isinstance(value, (int, float)))
                or (isinstance(default, str) and not isinstance(value, str))
            ):
                raise ConfigError(
                    f"{prefix}{f.name} must be a {type(default).__name__}, got {value!r}"
                )
            if isinstance(default, float) and isinstance(value, int):
                setattr(target, f.name, float(value))
