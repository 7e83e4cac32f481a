"""Whether a restructuring kept the numbers: the same seed's short run of each preset from
this checkout and from another (a ``git worktree`` of an earlier commit), in-process, every
metric compared but the timings.

    python -m bench.same_numbers --code DIR [--presets mappo-l scal-mappo-l ...] [--seed 3]

Each run is two iterations of a small configuration (the wireless presets on
``wireless_2x3``, the others on a MuJoCo task), in a fresh interpreter. Prints, per preset,
the iterations and columns compared and the columns that differ (none, for a change that
keeps the arithmetic).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from coordinator.presets import PRESETS
from coordinator.rundir import RunDir

TIMINGS = {"actor_update_s", "critic_update_s", "rollout_s", "wall_time_s", "env_steps_per_s"}
SMALL = ["--rollout-length", "200", "--steps", "1600", "--set", "num_envs=4",
         "--set", "episode_length=200", "--set", "learner.minibatches=4"]  # fmt: skip
RUNS = {
    "mappo-l": ["--task", "halfcheetah_2x3", *SMALL],
    "scal-mappo-l": ["--task", "manyagent_ant_3x2", "--kappa", "1", *SMALL],
    "happo": ["--task", "halfcheetah_2x3", *SMALL],
    "hatrpo": ["--task", "halfcheetah_2x3", *SMALL],
    "primal-dual-ac": ["--task", "wireless_2x3", "--steps", "384"],
}


def metrics(code: Path | None, preset: str, seed: int, run_dir: Path) -> list[dict]:
    cmd = [
        sys.executable, "-m", "coordinator.cli", "train", "--preset", preset, *RUNS[preset],
        "--seed", str(seed), "--transport", "inproc", "--run-dir", str(run_dir), "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(code)} if code else None
    done = subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed in {code or '.'}:\n{done.stderr[-2000:]}")
    rows = RunDir(run_dir).read_metrics()
    return [{k: v for k, v in row.items() if k not in TIMINGS} for row in rows]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--code", type=Path, required=True, help="the other checkout")
    parser.add_argument("--presets", nargs="+", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    unknown = [p for p in args.presets if p not in PRESETS]
    if unknown:
        raise SystemExit(f"this checkout has no preset {', '.join(unknown)}")
    with tempfile.TemporaryDirectory() as root:
        for preset in args.presets:
            ours = metrics(None, preset, args.seed, Path(root) / f"this-{preset}")
            theirs = metrics(args.code.resolve(), preset, args.seed, Path(root) / f"code-{preset}")
            columns = sorted(set(ours[0]) | set(theirs[0]))
            differ = sorted(
                {k for a, b in zip(ours, theirs) for k in columns if a.get(k) != b.get(k)}
            )
            rows = f"{len(ours)} vs {len(theirs)} iterations"
            print(f"{preset:>15}: {rows} x {len(columns)} columns; differing: {differ or 'none'}")


if __name__ == "__main__":
    main()
