"""Our tasks against the original Safe MAMuJoCo formulas, and what open-loop actions do in them.

Two parts, both printed as markdown tables for docs/tasks.md:

- **Scripted paths**: a torso moved along a straight line at a constant speed (Ant tasks:
  along +x at y = 0; HalfCheetah: a cheetah at constant speed behind the bomb). The cost per
  1000-step episode is computed twice: by our MujocoVecEnv on the placed state, and by the
  original's formula written out here (its wall-distance expression, its bomb drive
  integrated the way MuJoCo's Euler integrator does). They must agree.
- **Open-loop actions**: per family, the same action sequences (zeros, uniform on [-1, 1],
  and N(0, 0.366²) like a fresh policy's σ₀) for several seeds over 1000 steps: per-episode
  reward, cost, fall rate and torso speed.

    python -m bench.fidelity [--seeds 4] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from simulator.env import MujocoVecEnv

TAN30 = math.tan(math.radians(30))
STEPS = 1000
FAMILIES = ("manyagent_ant_6x1", "ant_2x4", "halfcheetah_6x1", "coupled_halfcheetah_2x6")
FRESH_SIGMA = 0.366  # σ₀ of the reference Gaussian policy (0.5 · sigmoid(1))


# ------------------------------------------------------------------ the original's formulas


def original_wall_cost(x: float, y: float, half_width: float) -> float:
    """obj_cost of manyagent_ant.py / ant.py, branch for branch."""
    walls = np.array([-half_width, half_width])
    if x < 20:
        distance = y - x * TAN30 + walls
    elif 20 < x < 60:
        distance = y + (x - 40) * TAN30 - walls
    elif 60 < x < 100:
        distance = y - (x - 80) * TAN30 + walls
    else:
        distance = y - 20 * TAN30 + walls
    return float((np.abs(distance) < 1.8).any())


def original_bomb_path(steps: int, mass: float, x0: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """The bomb's x and speed after each control step: armature 0.1, damping 0.2, gear 120,
    control 0.02·sin²(t/3) − 0.004 at t = data.time, 5 Euler substeps of 0.01 s with
    MuJoCo's implicit joint damping; at rest at ``x0``."""
    inertia, damping, h = 0.1 + mass, 0.2, 0.01
    x, v, xs, vs = x0, 0.0, [], []
    for k in range(steps):
        force = 120 * (0.02 * math.sin(0.05 * k / 3) ** 2 - 0.004)
        for _ in range(5):
            v = (inertia * v + h * force) / (inertia + h * damping)
            x += h * v
        xs.append(x)
        vs.append(v)
    return np.array(xs), np.array(vs)


# ------------------------------------------------------------------ scripted paths


def wall_path_cost(task: str, speed: float) -> dict:
    """A torso moved along +x at y = 0 at ``speed``: cost per episode, ours and original."""
    env = MujocoVecEnv(task, num_envs=1)
    env.reset(seed=0)
    half_width = env.task.cost.half_width
    qpos = env.model.qpos0.copy()
    ours = original = 0.0
    for k in range(1, STEPS + 1):
        x = speed * env.dt * k
        qpos[0:3] = (x, 0.0, 0.55)
        env.set_state(0, qpos, np.zeros(env.model.nv))
        ours += float(env.safety()[0][0, 0])
        original += original_wall_cost(x, 0.0, half_width)
    return {"task": task, "speed": speed, "ours": ours, "original": original}


def bomb_path_cost(speed: float) -> dict:
    """A cheetah moved at ``speed`` from x = 0 while the bomb runs free: cost per episode
    (bomb within 9 in x), ours and original."""
    env = MujocoVecEnv("halfcheetah_6x1", num_envs=1)
    env.reset(seed=0)
    m, data = env.model, env.datas[0]
    rootx = m.jnt_qposadr[m.joint("rootx").id]
    bomb_q, bomb_v = env.reader.bomb
    qpos, qvel = m.qpos0.copy(), np.zeros(m.nv)
    env.set_state(0, qpos, qvel)  # bomb and cheetah at rest in the initial pose
    mass = float(m.body_mass[m.body("bomb").id])
    theirs, _ = original_bomb_path(STEPS, mass)
    ours = original = 0.0
    for k in range(1, STEPS + 1):
        env.step([np.zeros((1, 1))] * env.n_agents)
        x = speed * env.dt * k
        qpos, qvel = m.qpos0.copy(), np.zeros(m.nv)
        qpos[rootx], qvel[rootx] = x, speed
        qpos[bomb_q], qvel[bomb_v] = data.qpos[bomb_q], data.qvel[bomb_v]
        env.set_state(0, qpos, qvel)
        ours += float(env.safety()[0][0, 0])
        original += float(abs(theirs[k - 1] - x) < 9)
    return {"task": "halfcheetah_6x1", "speed": speed, "ours": ours, "original": original}


# ------------------------------------------------------------------ open-loop actions


def _actions(kind: str, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    if kind == "zeros":
        return np.zeros(shape)
    if kind == "uniform":
        return rng.uniform(-1, 1, shape)
    return FRESH_SIGMA * rng.standard_normal(shape)


def open_loop(task: str, kind: str, seeds: int) -> dict:
    """``seeds`` copies, copy b seeded by b, each acting on its own action sequence for
    1000 steps; episodes that end early (a fall) restart and are counted."""
    env = MujocoVecEnv(task, num_envs=seeds)
    env.reset(seed=0)
    rngs = [np.random.default_rng(b) for b in range(seeds)]
    rewards, costs, falls, speeds = [], [], 0, []
    torso = env.reward_index[0]
    for _ in range(STEPS):
        acts = [np.stack([_actions(kind, r, (1, d))[0] for r in rngs]) for d in env.action_dims]
        result = env.step(acts)
        speeds.append(np.hypot(*env._snap.fd_vel[:, torso, :2].T))
        done = result.done
        rewards += result.episode_return[done].tolist()
        costs += result.episode_costs[0, done].tolist()
        falls += int(result.terminated.sum())
    return {
        "task": task,
        "actions": kind,
        "episodes": len(rewards),
        "reward": float(np.mean(rewards)),
        "cost": float(np.mean(costs)),
        "falls_per_1000_steps": falls / seeds,
        "torso_speed": float(np.mean(speeds)),
    }


def _table(rows: list[dict], columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [f"{row[c]:.2f}" if isinstance(row[c], float) else str(row[c]) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--json", help="also write every number to this file")
    args = parser.parse_args()
    scripted = [
        wall_path_cost(task, speed)
        for task in ("manyagent_ant_6x1", "ant_2x4")
        for speed in (0.5, 1.0, 2.0)
    ] + [bomb_path_cost(speed) for speed in (0.0, 1.0, 2.0, 3.0)]
    loops = [open_loop(t, k, args.seeds) for t in FAMILIES for k in ("zeros", "uniform", "fresh")]
    print("Scripted paths, cost per episode:\n")
    print(_table(scripted, ["task", "speed", "ours", "original"]))
    print(f"\nOpen-loop actions, {args.seeds} seeds x {STEPS} steps:\n")
    cols = ["task", "actions", "episodes", "reward", "cost", "falls_per_1000_steps"]
    print(_table(loops, cols + ["torso_speed"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"scripted": scripted, "open_loop": loops}, f, indent=2)


if __name__ == "__main__":
    main()
