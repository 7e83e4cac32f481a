"""The sweep that picks the default profile: MAPPO-L on manyagent_ant_6x1 under learner
settings that differ from the current default in one or two fields (actor lr, minibatches,
σ₀ via std_y_coef, rollout length, λ rule), each run in-process (bit-identical to the
cluster, and the cheapest way to spend 2 cores on learning). Resumable like
bench/reproduce: a finished run is skipped, a larger ``--steps`` extends it.

    python -m bench.sweep [--steps 300000] [--seeds 0] [--only NAME ...] [--jobs 2]
                          [--root runs/sweep] [--report-only]

Writes docs/results/sweep.md: per variant the final reward and cost (mean over the
episodes that ended in the last quarter of the iterations), λ, σ and env-steps/s.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from coordinator.config import load_config
from coordinator.plots import plot_runs
from coordinator.rundir import RunDir, episode_mean
from coordinator.runners import resume_run, start_run

# the point the sweep starts from: the paper's PPO settings with the adam λ rule and J_c
# from the cost rate (the default profile before this sweep), 16 x 250-step rollouts. It
# is spelled out, so that the variants stay what they were when the default changes.
BASE = {
    "task": "manyagent_ant_6x1",
    "preset": "mappo-l",
    "transport": "inproc",
    "num_envs": 16,
    "rollout_length": 250,
    "learner.actor_lr": 9e-5,
    "learner.minibatches": 40,
    "learner.std_y_coef": 0.5,
    "learner.lagrange.rule": "adam",
    "learner.lagrange.lr": 0.035,
    "learner.lagrange.episode_cost": "rate",
    "learner.lagrange.kp": 0.1,
    "learner.lagrange.ki": 0.01,
    "learner.lagrange.kd": 0.01,
    "learner.lagrange.error_clip": 0.0,
    "learner.lagrange.fall_scale": 1.0,
}
# name -> overrides of BASE. lr5e-4-mb4-std0.3 became the default profile.
VARIANTS: dict[str, dict] = {
    "base": {},
    "paper": {"profile": "paper", **{k: None for k in BASE if k.startswith("learner.")}},
    "lr3e-4-mb4": {"learner.actor_lr": 3e-4, "learner.minibatches": 4},
    "lr5e-4-mb1": {
        "learner.actor_lr": 5e-4,
        "learner.critic_lr": 5e-4,
        "learner.minibatches": 1,
    },
    "lr5e-4-mb4": {"learner.actor_lr": 5e-4, "learner.minibatches": 4},
    "lr5e-4-mb4-std0.3": {
        "learner.actor_lr": 5e-4,
        "learner.minibatches": 4,
        "learner.std_y_coef": 0.3,
    },
    "lr3e-4-mb4-std0.3": {
        "learner.actor_lr": 3e-4,
        "learner.minibatches": 4,
        "learner.std_y_coef": 0.3,
    },
    "lr5e-4-mb4-std0.3-pid": {
        "learner.actor_lr": 5e-4,
        "learner.minibatches": 4,
        "learner.std_y_coef": 0.3,
        "learner.lagrange.rule": "pid",
    },
    "lr5e-4-mb4-std0.3-pid-T1000": {
        "learner.actor_lr": 5e-4,
        "learner.minibatches": 4,
        "learner.std_y_coef": 0.3,
        "learner.lagrange.rule": "pid",
        "rollout_length": 1000,
    },
    "lr5e-4-mb4-T1000": {
        "learner.actor_lr": 5e-4,
        "learner.minibatches": 4,
        "rollout_length": 1000,
    },
    # after the 6x1 runs to 2e6: J_c over one episode of 250-step rollouts, not one rollout
    "lr5e-4-mb4-std0.3-window": {
        "learner.actor_lr": 5e-4,
        "learner.minibatches": 4,
        "learner.std_y_coef": 0.3,
        "learner.lagrange.episode_cost": "window",
    },
    "lr5e-4-mb4-std0.3-pid-window": {
        "learner.actor_lr": 5e-4,
        "learner.minibatches": 4,
        "learner.std_y_coef": 0.3,
        "learner.lagrange.episode_cost": "window",
        "learner.lagrange.rule": "pid",
        "learner.lagrange.kp": 1.0,
        "learner.lagrange.ki": 0.05,
        "learner.lagrange.kd": 0.0,
    },
}
FINAL_FRACTION = 4  # the last quarter of the iterations


def run_dir(root: Path, name: str, seed: int) -> Path:
    return root / f"{name}-s{seed}"


def run_variant(name: str, seed: int, steps: int, root: Path) -> str:
    """Run, resume or extend one variant to ``steps`` env steps (rounded down to whole
    iterations); returns its run directory."""
    over = {**BASE, **VARIANTS[name], "seed": seed}
    per_iteration = over["num_envs"] * over["rollout_length"]
    steps = max(per_iteration, steps // per_iteration * per_iteration)
    path = run_dir(root, name, seed)
    if (path / "checkpoint.pt").is_file():
        if len(RunDir(path).read_metrics()) * per_iteration >= steps:
            return str(path)
        runner = resume_run(path, steps=steps)
    else:
        if path.exists():  # started but never checkpointed: start over
            for f in sorted(path.rglob("*"), reverse=True):
                f.unlink() if f.is_file() else f.rmdir()
            path.rmdir()
        runner = start_run(load_config(None, {**over, "steps": steps}), path)
    runner.run(progress=False)
    return str(path)


def last_value(rows: list[dict], prefix: str) -> float:
    """The mean over agents of the last row's ``prefix.i`` columns."""
    cols = [c for c in rows[-1] if c.startswith(prefix + ".")]
    vals = [float(rows[-1][c]) for c in cols]
    return float(np.mean(vals)) if vals else float("nan")


def summarise(path: Path, at: int | None = None) -> dict:
    """A run's numbers, up to ``at`` env steps (None: all of it)."""
    rows = RunDir(path).read_metrics()
    rows = [r for r in rows if at is None or int(r["env_steps"]) <= at] or rows[:1]
    last = rows[-max(1, len(rows) // FINAL_FRACTION) :]
    _, cfg = RunDir.open_existing(path)
    act_dim = 4  # manyagent_ant: 4 actuators per segment agent
    entropy = last_value(rows, "entropy")  # of a diagonal Gaussian: Σ (½ln(2πe) + ln σ)
    sigma = math.exp(entropy / act_dim - 0.5 * math.log(2 * math.pi * math.e))
    wall = sum(float(r["wall_time_s"]) for r in rows)
    return {
        "steps": int(rows[-1]["env_steps"]),
        "reward": episode_mean(last, "episode_reward"),
        "cost": episode_mean(last, "episode_cost_mean"),
        "lambda": last_value(rows, "lambda"),
        "sigma": sigma,
        "steps_per_s": int(rows[-1]["env_steps"]) / wall,
        "limit": cfg.learner.cost_limit,
    }


def report(names: list[str], seeds: list[int], root: Path, out: Path, at: int | None) -> str:
    upto = "" if at is None else f"; every run up to {at} env steps"
    lines = [
        f"# Generated by `python -m bench.sweep` (MAPPO-L, manyagent_ant_6x1, in-process{upto})",
        "",
        "| variant | overrides | seed | env steps | final reward | final cost | λ | σ "
        "| env-steps/s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    dirs = []
    for name in names:
        for seed in seeds:
            path = run_dir(root, name, seed)
            if not (path / "metrics.csv").is_file():
                continue
            dirs.append(path)
            s = summarise(path, at)
            over = ", ".join(
                f"{k.removeprefix('learner.')}={v}"
                for k, v in VARIANTS[name].items()
                if v is not None
            )
            lines.append(
                f"| {name} | {over or '(the base)'} | {seed} | {s['steps']} "
                f"| {s['reward']:.1f} | {s['cost']:.1f} | {s['lambda']:.2f} "
                f"| {s['sigma']:.3f} | {s['steps_per_s']:.0f} |"
            )
    if dirs:
        plot_runs(dirs, out.parent / "sweep")
    text = "\n".join(lines) + "\n"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300_000, help="env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--only", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--jobs", type=int, default=2, help="runs at once (one core each)")
    parser.add_argument("--root", type=Path, default=Path("runs/sweep"))
    parser.add_argument("--out", type=Path, default=Path("docs/results/sweep.md"))
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--at", type=int, help="report every run up to this many env steps")
    args = parser.parse_args()
    if not args.report_only:
        todo = [(n, s) for s in args.seeds for n in args.only]
        spawn = multiprocessing.get_context("spawn")  # no fork of a process that loaded torch
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=spawn) as pool:
            futures = [pool.submit(run_variant, n, s, args.steps, args.root) for n, s in todo]
            for (n, s), f in zip(todo, futures, strict=True):
                print(f"{n} seed {s}: {f.result()}", flush=True)
    print(report(args.only, args.seeds, args.root, args.out, args.at))


if __name__ == "__main__":
    main()
