"""`safehop eval`: the trained decentralised policies on fresh episodes. Each agent's actor
reads only its κ-hop input (s_j for j in N_i^κ), as in training; the mean action is taken
unless ``stochastic``. Reports mean episode reward and cost with 95% bootstrap intervals,
and can render one copy offscreen to an MP4."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from coordinator.config import ConfigError, RunConfig
from coordinator.rundir import CHECKPOINT_FILE, CONFIG_FILE, load_run_config
from node.agent.actors import Actor, make_actor
from simulator.catalog import Topology
from simulator.env import MujocoVecEnv, make_env
from simulator.saute import SauteEnv
from simulator.tasks import TASK_VERSION

GL_HELP = (
    "offscreen rendering needs a GL backend: MUJOCO_GL=egl (libegl1 with Mesa, works "
    "without a GPU) or MUJOCO_GL=osmesa (apt install libosmesa6)"
)
VIDEO_HELP = (
    "--video needs the video extra, which this install lacks: pip install 'safehop[video]' "
    "(in a checkout ./setup.sh has it), or the image's video target (docker build --target "
    "video)"
)
BOOTSTRAP_SAMPLES = 10_000
# metres from the tracked torso (the floor and walls make the model's extent useless)
CAMERA_DISTANCE = 6.0


@dataclass
class Policies:
    cfg: RunConfig
    topology: Topology
    actors: list[Actor]
    task_version: int  # the one the policies were trained on

    @property
    def hoods(self) -> tuple[tuple[int, ...], ...]:
        return self.topology.neighbourhoods


def load_policies(run_dir: str | Path) -> Policies:
    """Every agent's actor from a run directory: ``nodes/agent_i.pt`` of a Zenoh run, the
    checkpoint of an in-process one."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_FILE).is_file():
        raise ConfigError(f"{run_dir} is not a run directory (no {CONFIG_FILE})")
    cfg, task_version = load_run_config(run_dir)
    topology = cfg.topology()
    states = _learner_states(run_dir, cfg, topology.task.n_agents)
    actors = []
    for i, state in enumerate(states):
        actor = make_actor(topology.action_spaces[i], topology.input_dim(i), cfg.learner_config())
        actor.load_state_dict(state["actor"])
        actors.append(actor.eval())
    return Policies(cfg, topology, actors, task_version)


def _learner_states(run_dir: Path, cfg: RunConfig, n: int) -> list[dict]:
    if cfg.transport == "inproc":
        path = run_dir / CHECKPOINT_FILE
        if not path.is_file():
            raise ConfigError(f"{run_dir} has no {CHECKPOINT_FILE}: did its first iteration end?")
        return torch.load(path, weights_only=False)["runner"]["learners"]
    paths = [run_dir / "nodes" / f"agent_{i}.pt" for i in range(n)]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise ConfigError(f"{run_dir}: no saved learner state {', '.join(missing)}")
    return [torch.load(p, weights_only=False) for p in paths]


def evaluate(
    run_dir: str | Path,
    episodes: int,
    seed: int = 12345,
    num_envs: int = 8,
    stochastic: bool = False,
    video: str | Path | None = None,
    video_steps: int = 500,
    size: tuple[int, int] = (360, 480),
) -> dict:
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    pol = load_policies(run_dir)
    cfg = pol.cfg
    saute = cfg.saute_spec()
    if saute is not None:  # evaluated at the limit (z₀ = 1) wherever Simmer's schedule ended
        saute = replace(saute, simmer=None)
    env = make_env(
        cfg.task, min(num_envs, episodes), cfg.cost_mode, cfg.episode_length, saute=saute
    )
    scene = env.env if isinstance(env, SauteEnv) else env  # what a camera can film
    if video and not isinstance(scene, MujocoVecEnv):
        raise ConfigError(f"{cfg.task} has no MuJoCo scene to film; drop --video")
    states = env.reset(seed)
    generator = torch.Generator().manual_seed(seed)
    recorder = _Recorder(scene, video, size) if video else None
    returns: list[float] = []
    costs: list[np.ndarray] = []
    steps = 0
    while len(returns) < episodes:
        actions = _act(pol, states, stochastic, generator)
        result = env.step(actions)
        steps += 1
        if recorder is not None and steps <= video_steps:
            recorder.frame()
        done = result.done
        returns += result.episode_return[done].tolist()
        costs += list(result.episode_costs[:, done].T)
        states = result.states
    if recorder is not None:
        recorder.close()
    reward = np.array(returns[:episodes])
    cost = np.array(costs[:episodes])  # [episodes, agents]
    rng = np.random.default_rng(seed)
    return {
        "run_dir": str(run_dir),
        "task": cfg.task,
        "preset": cfg.preset,
        "episodes": episodes,
        "policy": "stochastic" if stochastic else "mean action",
        "reward": bootstrap_mean(reward, rng),
        "cost": bootstrap_mean(cost.mean(axis=1), rng),
        "cost_per_agent": [float(c) for c in cost.mean(axis=0)],
        "trained_on_task_version": pol.task_version,
        "evaluated_on_task_version": TASK_VERSION,
        "video": str(video) if video else None,
    }


@torch.inference_mode()
def _act(pol: Policies, states: list[np.ndarray], stochastic: bool, gen) -> list[np.ndarray]:
    actions = []
    for i, actor in enumerate(pol.actors):
        x = torch.from_numpy(pol.topology.inputs(states, i))
        action = actor.sample(x, gen)[0] if stochastic else actor.mode(x)
        actions.append(action.numpy())
    return actions


def bootstrap_mean(values: np.ndarray, rng: np.random.Generator) -> dict:
    """Mean and 95% percentile-bootstrap interval."""
    mean = float(values.mean())
    if len(values) < 2:
        return {"mean": mean, "ci95": [mean, mean]}
    idx = rng.integers(0, len(values), size=(BOOTSTRAP_SAMPLES, len(values)))
    lo, hi = np.percentile(values[idx].mean(axis=1), [2.5, 97.5])
    return {"mean": mean, "ci95": [float(lo), float(hi)]}


class _Recorder:
    """Renders copy 0 with a camera that follows its first torso, into an MP4."""

    def __init__(self, env: MujocoVecEnv, path: str | Path, size: tuple[int, int]):
        import mujoco

        try:
            import imageio
        except ImportError:
            raise ConfigError(VIDEO_HELP) from None

        self.env, self.mujoco = env, mujoco
        try:
            self.renderer = mujoco.Renderer(env.model, *size)
        except Exception as err:  # no usable GL context: say how to get one
            raise RuntimeError(f"cannot render ({err}); {GL_HELP}") from None
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.camera.trackbodyid = 1
        self.camera.distance = CAMERA_DISTANCE
        self.camera.elevation = -20.0
        fps = max(1, round(1.0 / env.dt))
        self.writer = imageio.get_writer(str(path), fps=fps, codec="libx264", macro_block_size=8)
        self.frames = 0

    def frame(self) -> None:
        self.renderer.update_scene(self.env.datas[0], camera=self.camera)
        self.writer.append_data(self.renderer.render())
        self.frames += 1

    def close(self) -> None:
        self.writer.close()
        self.renderer.close()


def format_result(r: dict) -> str:
    def line(name: str, s: dict) -> str:
        lo, hi = s["ci95"]
        return f"  episode {name}: {s['mean']:.2f}  (95% CI {lo:.2f} .. {hi:.2f})"

    out = [
        f"{r['run_dir']}: {r['task']}, {r['preset']}, {r['episodes']} episodes, {r['policy']}",
        line("reward", r["reward"]),
        line("cost", r["cost"]),
    ]
    if r["trained_on_task_version"] != r["evaluated_on_task_version"]:
        out.append(
            f"  note: trained on task version {r['trained_on_task_version']}, evaluated on "
            f"version {r['evaluated_on_task_version']} (docs/tasks.md says what changed)"
        )
    if r["video"]:
        out.append(f"  video: {r['video']}")
    return "\n".join(out)
