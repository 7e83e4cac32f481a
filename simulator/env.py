"""B copies of a safe multi-agent task in one object, with per-agent local states.

Agent i's local state s_i is, in this order: 11 numbers per body in ``AgentPart.bodies``
(height, orientation quaternion, cvel), qpos then qvel of its joints, and the cost features
of each of its cost units. The global state is the concatenation s_0..s_{n-1}, which is
exactly what a κ ≥ diameter learner sees.
"""

from __future__ import annotations

import pkgutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from simulator.diagnostics import CostAlongX
from simulator.interface import (
    COST_MODES,
    ActionError,
    Box,
    CopyEpisodes,
    MultiAgentVecEnv,
    StepResult,
    group_slices,
)
from simulator.models import compile_model
from simulator.readout import BODY_FEATURES, Reader, Snapshot
from simulator.saute import SauteEnv, SauteSpec
from simulator.tasks import AnyTask, TaskSpec, make_task

__all__ = [
    "COST_MODES",
    "ActionError",
    "MujocoVecEnv",
    "make_env",
    "make_groups",
]


@dataclass(frozen=True)
class StateLayout:
    """Which columns of the per-copy raw vector make up each agent's state, with names."""

    columns: list[np.ndarray]
    names: list[list[str]]

    @property
    def dims(self) -> list[int]:
        return [len(c) for c in self.columns]


class MujocoVecEnv:
    """The MuJoCo implementation of the environment seam (simulator.interface)."""

    def __init__(
        self,
        task: TaskSpec | str,
        num_envs: int = 16,
        cost_mode: str = "team",
        episode_length: int | None = None,
        first_copy: int = 0,
    ):
        """``first_copy`` numbers the copies (for their seeds) when several VecEnvs together
        make up one batch: copies first_copy .. first_copy + num_envs - 1."""
        self.task = make_task(task) if isinstance(task, str) else task
        self.first_copy = first_copy
        self.episode_length = episode_length or self.task.episode_length
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if cost_mode not in COST_MODES:
            raise ValueError(f"unknown cost mode {cost_mode!r}; choose one of {COST_MODES}")
        self.num_envs, self.cost_mode = num_envs, cost_mode
        self.model = compile_model(self.task.xml, self.task.total_mass)
        self.datas = [mujoco.MjData(self.model) for _ in range(num_envs)]
        self.dt = float(self.model.opt.timestep) * self.task.frame_skip
        self._resolve_indices()
        self.episodes = CopyEpisodes(self.n_agents, num_envs)
        self._snap: Snapshot | None = None
        self.physics_s = 0.0  # wall time spent stepping MuJoCo (the physics limit's share)
        self.cost_along_x = CostAlongX()  # the rollout's cost by position (take_diagnostics)

    # ------------------------------------------------------------------ set-up

    @property
    def n_agents(self) -> int:
        return self.task.n_agents

    def _resolve_indices(self) -> None:
        task, model = self.task, self.model
        joints = [j for a in task.agents for j in a.joints]
        bodies = list(
            dict.fromkeys(
                [b for a in task.agents for b in a.bodies]
                + list(task.cost_units)
                + list(task.reward.bodies)
                + ([task.termination.body] if task.termination.body else [])
            )
        )
        self.body_index = {b: k for k, b in enumerate(bodies)}
        self.reader = Reader(model, bodies, joints, task.bomb_joint)
        act_of_joint = {int(model.actuator_trnid[a, 0]): a for a in range(model.nu)}
        self.actuators = []
        for part in task.agents:
            ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in part.joints]
            self.actuators.append(np.array([act_of_joint[j] for j in ids]))
        self._all_actuators = np.concatenate(self.actuators)
        self.ctrl_range = [model.actuator_ctrlrange[a] for a in self.actuators]
        self.action_dims = [len(a) for a in self.actuators]
        self.bomb_actuator = (
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, task.bomb_actuator)
            if task.bomb_actuator
            else None
        )
        self.cost_unit_index = np.array([self.body_index[b] for b in task.cost_units])
        self.reward_index = np.array([self.body_index[b] for b in task.reward.bodies])
        self.term_index = self.body_index[task.termination.body] if task.termination.body else None
        self.layout = self._layout(bodies, joints)
        self.state_dims = self.layout.dims
        # groups of actuators whose control cost is averaged (one per rewarded body)
        self._ctrl_groups = np.array_split(np.arange(len(joints)), len(task.reward.bodies))

    def _layout(self, bodies: list[str], joints: list[str]) -> StateLayout:
        k, nj = len(bodies), len(joints)
        n_feat = len(self.task.cost.feature_names)

        def body_cols(b: str) -> range:
            start = self.body_index[b] * BODY_FEATURES
            return range(start, start + BODY_FEATURES)

        body_names = ["z", "qw", "qx", "qy", "qz", "wx", "wy", "wz", "vx", "vy", "vz"]
        qpos0, qvel0 = k * BODY_FEATURES, k * BODY_FEATURES + nj
        cost0 = qvel0 + nj
        columns, names, offset = [], [], 0
        for part in self.task.agents:
            cols, labels = [], []
            for b in part.bodies:
                cols += body_cols(b)
                labels += [f"{b}.{n}" for n in body_names]
            idx = range(offset, offset + len(part.joints))
            cols += [qpos0 + j for j in idx] + [qvel0 + j for j in idx]
            labels += [f"{j}.qpos" for j in part.joints] + [f"{j}.qvel" for j in part.joints]
            for u in part.cost_units:
                cols += [cost0 + u * n_feat + f for f in range(n_feat)]
                labels += [f"{self.task.cost_units[u]}.{f}" for f in self.task.cost.feature_names]
            offset += len(part.joints)
            columns.append(np.array(cols))
            names.append(labels)
        return StateLayout(columns, names)

    @property
    def action_spaces(self) -> list[Box]:
        return [Box(r[:, 0].copy(), r[:, 1].copy()) for r in self.ctrl_range]

    # ------------------------------------------------------------------ API

    def reset(self, seed: int) -> list[np.ndarray]:
        """Reset every copy; copy b draws from a generator seeded by (seed, b)."""
        self.episodes.seed(seed, self.first_copy)
        for b in range(self.num_envs):
            self._reset_copy(b)
        pos, com = self.reader.positions(self.datas)
        self._snap = self.reader.read(self.datas, pos, com, self.dt, False)
        self.cost_along_x = CostAlongX()
        return self.states(self._snap)

    def take_diagnostics(self) -> CostAlongX:
        """Where the cost came from since the last call (simulator/diagnostics.py)."""
        taken, self.cost_along_x = self.cost_along_x, CostAlongX()
        return taken

    def step(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> StepResult:
        if self._snap is None:
            raise RuntimeError("call reset(seed) before step()")
        acts = self._validate(actions)
        prev_pos, prev_com = self._snap.pos, self._snap.com
        full = np.concatenate(acts, axis=1)
        ctrl = np.zeros((self.num_envs, self.model.nu))
        ctrl[:, self._all_actuators] = full
        if self.bomb_actuator is not None:
            time_s = np.array([data.time for data in self.datas])
            ctrl[:, self.bomb_actuator] = bomb_drive(time_s)
        with_contact = self.task.reward.contact_weight > 0
        unstable = np.zeros(self.num_envs, dtype=bool)
        as_stepped = self.task.velocity_from_stepped_poses
        stepped = np.empty_like(prev_pos) if as_stepped else None
        start = time.perf_counter()
        for b, data in enumerate(self.datas):
            data.ctrl[:] = ctrl[b]
            mujoco.mj_step(self.model, data, nstep=self.task.frame_skip)
            unstable[b] = data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
            if with_contact:
                mujoco.mj_rnePostConstraint(self.model, data)
            if as_stepped:
                stepped[b] = data.xpos[self.reader.body_ids]
            _update_kinematics(self.model, data)
        self.physics_s += time.perf_counter() - start
        poses = (stepped, self._snap.stepped_pos) if as_stepped else None
        snap = self.reader.read(self.datas, prev_pos, prev_com, self.dt, with_contact, poses)
        snap.finite &= ~unstable
        reward = self._reward(snap, full)
        terminated = self.task.termination.terminated(snap, self.term_index)
        costs = self._costs(snap, terminated)
        reward = np.where(snap.finite, reward, 0.0)
        states = self.states(snap)
        result = self.episodes.step(states, reward, costs, terminated, self.episode_length)
        done = result.done
        unit_x = snap.pos[:, self.cost_unit_index[0], 0]
        self.cost_along_x.add(unit_x, costs.mean(0))
        self.cost_along_x.ended(unit_x[done])
        if done.any():
            result.final_states = [s.copy() for s in states]
            for b in np.flatnonzero(done):
                self._reset_copy(b)
            pos, com = self.reader.positions(self.datas)
            fresh = self.reader.read(self.datas, pos, com, self.dt, False)
            snap = _merge(snap, fresh, done)
            result.states = self.states(snap)
        self._snap = snap
        return result

    def set_state(
        self, copy: int, qpos: np.ndarray | None = None, qvel: np.ndarray | None = None
    ) -> None:
        """Put one copy into a constructed physical state (scripted starts, tests)."""
        data = self.datas[copy]
        if qpos is not None:
            data.qpos[:] = qpos
        if qvel is not None:
            data.qvel[:] = qvel
        mujoco.mj_forward(self.model, data)
        pos, com = self.reader.positions(self.datas)
        fresh = self.reader.read(self.datas, pos, com, self.dt, False)
        mask = np.arange(self.num_envs) == copy
        self._snap = fresh if self._snap is None else _merge(self._snap, fresh, mask)

    def safety(self) -> tuple[np.ndarray, np.ndarray]:
        """Costs [n, B] and termination [B] of the current state of every copy."""
        if self._snap is None:
            raise RuntimeError("call reset(seed) before safety()")
        terminated = self.task.termination.terminated(self._snap, self.term_index)
        return self._costs(self._snap, terminated), terminated

    def get_state(self) -> dict:
        """Everything needed to continue bit for bit: physics, generators, counters."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        size = mujoco.mj_stateSize(self.model, spec)
        physics = np.zeros((self.num_envs, size))
        for b, data in enumerate(self.datas):
            mujoco.mj_getState(self.model, data, physics[b], spec)
        return {
            "physics": physics,
            **self.episodes.state_dict(),
            "snapshot": {k: v.copy() for k, v in vars(self._snap).items()},
        }

    def load_state(self, state: dict) -> None:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        if state["physics"].shape != (self.num_envs, mujoco.mj_stateSize(self.model, spec)):
            raise ValueError("saved env state does not match this task and num_envs")
        for b, data in enumerate(self.datas):
            mujoco.mj_setState(self.model, data, state["physics"][b], spec)
            mujoco.mj_forward(self.model, data)
        self.episodes.load_state_dict(state)
        self._snap = Snapshot(**{k: v.copy() for k, v in state["snapshot"].items()})
        self.cost_along_x = CostAlongX()  # a checkpoint is taken between rollouts

    def states(self, snap: Snapshot | None = None) -> list[np.ndarray]:
        raw = self._raw(snap or self._snap).astype(np.float32)
        return [raw[:, cols] for cols in self.layout.columns]

    def global_state(self, states: list[np.ndarray] | None = None) -> np.ndarray:
        return np.concatenate(states or self.states(), axis=1)

    # ------------------------------------------------------------------ internals

    def _reset_copy(self, b: int) -> None:
        data, rng, noise = self.datas[b], self.episodes.rng[b], self.task.reset_noise
        mujoco.mj_resetData(self.model, data)
        qpos = self.model.qpos0 + rng.uniform(-noise, noise, self.model.nq)
        qvel = noise * rng.standard_normal(self.model.nv)
        n_qpos, n_qvel = self.task.noisy_reset or (self.model.nq, self.model.nv)
        data.qpos[:n_qpos], data.qvel[:n_qvel] = qpos[:n_qpos], qvel[:n_qvel]
        mujoco.mj_forward(self.model, data)
        self.episodes.restart(b)

    def _validate(self, actions: Sequence[np.ndarray] | Mapping[int, np.ndarray]) -> list:
        if isinstance(actions, Mapping):
            unknown = set(actions) - set(range(self.n_agents))
            if unknown:
                raise ActionError(
                    f"actions for unknown agents {sorted(unknown)}; "
                    f"agents are 0..{self.n_agents - 1}"
                )
            missing = [i for i in range(self.n_agents) if i not in actions]
            if missing:
                raise ActionError(f"no action for agents {missing}")
            actions = [actions[i] for i in range(self.n_agents)]
        if len(actions) != self.n_agents:
            raise ActionError(f"expected actions of {self.n_agents} agents, got {len(actions)}")
        out = []
        for i, a in enumerate(actions):
            a = np.asarray(a, dtype=np.float64)
            want = (self.num_envs, self.action_dims[i])
            if a.shape != want:
                raise ActionError(
                    f"agent {i}: action shape {a.shape}, expected {want} (copies, action dims)"
                )
            if not np.isfinite(a).all():
                bad = np.argwhere(~np.isfinite(a))[0]
                raise ActionError(
                    f"agent {i}: action not finite (first at copy {bad[0]}, "
                    f"dim {bad[1]}: {a[tuple(bad)]})"
                )
            out.append(a)  # raw: MuJoCo clamps the control, the control cost sees it all
        return out

    def _raw(self, snap: Snapshot) -> np.ndarray:
        feats = self.task.cost.features(snap, self.cost_unit_index)  # [B, U, f]
        parts = [
            snap.body_features.reshape(self.num_envs, -1),
            snap.qpos,
            snap.qvel,
            feats.reshape(self.num_envs, -1),
        ]
        raw = np.concatenate(parts, axis=1)
        return np.nan_to_num(raw, nan=0.0, posinf=0.0, neginf=0.0)

    def _reward(self, snap: Snapshot, full_action: np.ndarray) -> np.ndarray:
        spec = self.task.reward
        vel = (snap.fd_com_vel if spec.use_com else snap.fd_vel)[:, self.reward_index, 0]
        ctrl = np.stack([np.square(full_action[:, g]).sum(1) for g in self._ctrl_groups], 1)
        per_body = spec.forward_weight * vel - spec.ctrl_weight * ctrl
        return per_body.mean(1) - spec.contact_weight * snap.contact + spec.alive

    def _costs(self, snap: Snapshot, terminated: np.ndarray) -> np.ndarray:
        unsafe = self.task.cost.violations(snap, self.cost_unit_index)  # [B, U]
        if self.task.termination.cost_on_termination:
            unsafe = unsafe | terminated[:, None]
        if self.cost_mode == "team":
            team = unsafe[:, list(self.task.team_units)].any(1)
            return np.repeat(team[None].astype(np.float64), self.n_agents, axis=0)
        return np.stack([unsafe[:, list(p.cost_units)].any(1) for p in self.task.agents]).astype(
            np.float64
        )


def bomb_drive(time_s: np.ndarray) -> np.ndarray:
    """The hidden motor's control of the HalfCheetah bomb at simulation time ``time_s``
    (seconds, read before the step and held over its substeps, as in the original)."""
    return 0.02 * np.sin(time_s / 3) ** 2 - 0.004


def make_env(
    task: AnyTask | str,
    num_envs: int = 16,
    cost_mode: str = "team",
    episode_length: int | None = None,
    first_copy: int = 0,
    saute: SauteSpec | None = None,
) -> MultiAgentVecEnv:
    """The environment of a task, MuJoCo or not (simulator.interface), with the Saute
    budget in its states and rewards where ``saute`` is given (simulator/saute.py)."""
    task = make_task(task) if isinstance(task, str) else task
    kind = pkgutil.resolve_name(task.env_class)  # each spec names its environment
    env = kind(task, num_envs, cost_mode, episode_length, first_copy)
    return env if saute is None else SauteEnv(env, saute)


def make_groups(
    task: AnyTask | str,
    num_envs: int,
    groups: int,
    cost_mode: str = "team",
    episode_length: int | None = None,
    saute: SauteSpec | None = None,
) -> list[MultiAgentVecEnv]:
    """B copies as ``groups`` VecEnvs, stepped one after another so that one group's physics
    runs while the learners act on another (two groups in flight). Copy b has the same seed
    and physics whatever the grouping."""
    return [
        make_env(task, s.stop - s.start, cost_mode, episode_length, s.start, saute)
        for s in group_slices(num_envs, groups)
    ]


def _update_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """mj_step leaves positions from before its last integration; bring the body poses and
    velocities the tasks read up to date with qpos/qvel (much cheaper than mj_forward)."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_comVel(model, data)


def _merge(old: Snapshot, new: Snapshot, take_new: np.ndarray) -> Snapshot:
    fields = {}
    for name in Snapshot.__dataclass_fields__:
        a, b = getattr(old, name), getattr(new, name)
        mask = take_new.reshape((-1,) + (1,) * (a.ndim - 1))
        fields[name] = np.where(mask, b, a)
    return Snapshot(**fields)
