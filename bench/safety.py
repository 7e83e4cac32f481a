"""Does the Lagrangian keep cost down? humanoid_17x1 (reward pays for speed, cost for
exceeding 0.58 m/s) with a tight cost limit, mappo-l against happo (both sequential,
κ = diameter: the same run with and without the Lagrangian), in-process.

    python -m bench.safety [--seeds 0 1] [--iterations 12] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from coordinator.config import load_config
from coordinator.runners import start_run

SETTINGS = {
    "transport": "inproc",
    "task": "humanoid_17x1",
    "num_envs": 8,
    "rollout_length": 100,
    "episode_length": 100,
    "learner.actor_lr": 1e-3,
    "learner.minibatches": 4,
    "learner.entropy_coef": 0.0,
    "learner.lagrange.rule": "pid",
    "learner.lagrange.kp": 1.0,
    "learner.lagrange.ki": 1.0,
    "learner.lagrange.kd": 0.01,
    "learner.lagrange.error_clip": 0.0,
    "learner.cost_limit": 0.0,
}


def run_preset(preset: str, seed: int, iterations: int, run_dir: Path) -> dict:
    cfg = load_config(
        None, {**SETTINGS, "preset": preset, "seed": seed, "steps": iterations * 8 * 100}
    )
    rows = start_run(cfg, run_dir).run(progress=False)
    return {
        "episode_cost": [r["episode_cost_mean"] for r in rows],
        "episode_reward": [r["episode_reward"] for r in rows],
        "lambda": [r["lambda.0"] for r in rows],
    }


def compare(seed: int, iterations: int = 12, root: Path | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(root or tmp)
        free = run_preset("happo", seed, iterations, base / f"happo-s{seed}")
        safe = run_preset("mappo-l", seed, iterations, base / f"mappo-l-s{seed}")
    last = lambda xs: float(np.mean(xs[-3:]))  # noqa: E731
    return {
        "seed": seed,
        "without": free,
        "with": safe,
        "final_cost_without": last(free["episode_cost"]),
        "final_cost_with": last(safe["episode_cost"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--iterations", type=int, default=12)
    parser.add_argument("--json")
    args = parser.parse_args()
    results = [compare(s, args.iterations) for s in args.seeds]
    for r in results:
        print(
            f"seed {r['seed']}: episode cost over the last 3 iterations "
            f"{r['final_cost_with']:.2f} with the Lagrangian, {r['final_cost_without']:.2f} "
            f"without; lambda {r['with']['lambda'][0]:.2f} -> {r['with']['lambda'][-1]:.2f}; "
            f"reward {r['with']['episode_reward'][-1]:.0f} vs "
            f"{r['without']['episode_reward'][-1]:.0f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
