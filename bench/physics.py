"""Physics-only throughput: env-steps/s of each task family, random actions, one process.

Two numbers per task, measured side by side: ``mj_step`` alone over B MjData (the physical
limit), and the full ``MujocoVecEnv.step`` (physics plus read-out of states, rewards and costs).

    python bench/physics.py [--envs 16] [--steps 300] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import mujoco
import numpy as np

from simulator.env import MujocoVecEnv

TASKS = [
    "manyagent_ant_2x3",
    "manyagent_ant_6x1",
    "manyagent_ant_12x1",
    "manyagent_ant_24x1",
    "ant_2x4",
    "ant_2x4_velocity",
    "halfcheetah_6x1",
    "halfcheetah_6x1_velocity",
    "coupled_halfcheetah_12x1",
    "humanoid_17x1",
]


def bench_task(name: str, envs: int, steps: int, seed: int = 0) -> dict:
    env = MujocoVecEnv(name, num_envs=envs)
    env.reset(seed)
    rng = np.random.default_rng(seed)
    actions = [[rng.uniform(-1, 1, (envs, d)) for d in env.action_dims] for _ in range(16)]
    for t in range(20):
        env.step(actions[t % 16])
    start = time.perf_counter()
    for t in range(steps):
        env.step(actions[t % 16])
    full = envs * steps / (time.perf_counter() - start)
    ctrl = rng.uniform(-1, 1, (envs, env.model.nu))
    start = time.perf_counter()
    for _ in range(steps):
        for b, data in enumerate(env.datas):
            data.ctrl[:] = ctrl[b]
            mujoco.mj_step(env.model, data, nstep=env.task.frame_skip)
    raw = envs * steps / (time.perf_counter() - start)
    return {
        "task": name,
        "envs": envs,
        "mj_step_env_steps_per_s": round(raw),
        "vecenv_env_steps_per_s": round(full),
        "vecenv_over_mj_step": round(full / raw, 3),
    }


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, mujoco {mujoco.__version__}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--tasks", nargs="*", default=TASKS)
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    print(f"{'task':28s} {'mj_step/s':>10s} {'MujocoVecEnv/s':>10s} {'ratio':>6s}")
    rows = []
    for name in args.tasks:
        row = bench_task(name, args.envs, args.steps)
        rows.append(row)
        print(
            f"{name:28s} {row['mj_step_env_steps_per_s']:>10d} "
            f"{row['vecenv_env_steps_per_s']:>10d} {row['vecenv_over_mj_step']:>6.2f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine(), "results": rows}, f, indent=2)


if __name__ == "__main__":
    main()
