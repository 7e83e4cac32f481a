"""End-to-end speed of the Zenoh cluster against the in-process trainer and the physics
limit, side by side in one run (same task, B, PPO settings).

    python bench/cluster.py [--task manyagent_ant_6x1] [--envs 16] [--rollout 500]
                            [--iterations 2] [--json out.json]

Rollout env-steps/s counts the rollout phase only (simulator, inference, messages);
end-to-end adds training. The first iteration of each run is a warm-up and is left out
when there are more.
"""

from __future__ import annotations

import argparse
import json
import socket
import tempfile
from pathlib import Path

import numpy as np

from bench.physics import bench_task, machine
from coordinator.config import load_config
from coordinator.runners import start_run


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def run_speed(transport: str, task: str, envs: int, rollout: int, iterations: int) -> dict:
    cfg = load_config(
        None,
        {
            "transport": transport,
            "task": task,
            "num_envs": envs,
            "rollout_length": rollout,
            "steps": iterations * envs * rollout,
            "endpoint": _free_endpoint(),
        },
    )
    with tempfile.TemporaryDirectory() as tmp:
        rows = start_run(cfg, Path(tmp) / f"bench-{transport}").run(progress=False)
    rows = rows[1:] if len(rows) > 1 else rows
    per_iter = envs * rollout
    rollout_s = float(np.mean([r["rollout_s"] for r in rows]))
    wall_s = float(np.mean([r["wall_time_s"] for r in rows]))
    return {
        "transport": transport,
        "rollout_env_steps_per_s": round(per_iter / rollout_s),
        "end_to_end_env_steps_per_s": round(per_iter / wall_s),
        "rollout_s": round(rollout_s, 2),
        "iteration_s": round(wall_s, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="manyagent_ant_6x1")
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--rollout", type=int, default=500)
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    physics = bench_task(args.task, args.envs, 300)
    inproc = run_speed("inproc", args.task, args.envs, args.rollout, args.iterations)
    zenoh = run_speed("zenoh", args.task, args.envs, args.rollout, args.iterations)
    limit = physics["mj_step_env_steps_per_s"]
    out = {
        "machine": machine(),
        "task": args.task,
        "envs": args.envs,
        "rollout": args.rollout,
        "physics_only_env_steps_per_s": limit,
        "inproc": inproc,
        "zenoh": zenoh,
        "ratios": {
            "inproc_rollout_over_physics": round(inproc["rollout_env_steps_per_s"] / limit, 3),
            "zenoh_rollout_over_physics": round(zenoh["rollout_env_steps_per_s"] / limit, 3),
            "zenoh_end_to_end_over_inproc": round(
                zenoh["end_to_end_env_steps_per_s"] / inproc["end_to_end_env_steps_per_s"], 3
            ),
        },
    }
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
