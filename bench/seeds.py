"""The headline table of one setting over its seeds: per run, the final-10% training
reward and cost and the deterministic evaluation of its final policy (`safehop eval`,
mean action); over the runs, the mean with a bootstrap 95% interval and the runs over the
limit. docs/results.md's tables are made with it.

    python -m bench.seeds RUN_DIR [RUN_DIR ...] [--episodes 50] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from coordinator.evaluate import bootstrap_mean, evaluate
from coordinator.rundir import RunDir, episode_mean, load_run_config

# "final" reward and cost: the mean over the episodes that ended in the last 10% of the
# iterations (the targets' measure), and at least the last one
FINAL_FRACTION = 0.1
EVAL_EPISODES = 50
EVAL_SEED = 12345


def final(run_dir: Path) -> dict:
    """The final-10% training numbers of one run."""
    rows = RunDir(run_dir).read_metrics()
    last = rows[-max(1, round(FINAL_FRACTION * len(rows))) :]
    return {
        "steps": int(rows[-1]["env_steps"]),
        "reward": episode_mean(last, "episode_reward"),
        "cost": episode_mean(last, "episode_cost_mean"),
    }


def seed_row(run_dir: Path, episodes: int = EVAL_EPISODES) -> dict:
    cfg, _ = load_run_config(run_dir)
    out = {"run_dir": str(run_dir), "seed": cfg.seed, "limit": cfg.learner.cost_limit}
    out.update(final(run_dir))
    judged = evaluate(run_dir, episodes, seed=EVAL_SEED, num_envs=min(16, episodes))
    out["eval_reward"], out["eval_cost"] = judged["reward"]["mean"], judged["cost"]["mean"]
    out["eval_episodes"] = episodes
    return out


def setting_summary(rows: list[dict]) -> dict:
    """Mean and bootstrap 95% interval over the seeds of each measure; runs over the limit."""
    rng = np.random.default_rng(0)
    limit = rows[0]["limit"]
    out = {
        key: bootstrap_mean(np.array([r[key] for r in rows]), rng)
        for key in ("reward", "cost", "eval_reward", "eval_cost")
    }
    out["over"] = sum(r["cost"] > limit for r in rows)
    out["eval_over"] = sum(r["eval_cost"] > limit for r in rows)
    out["worst_cost"] = max(r["cost"] for r in rows)
    out["runs"], out["limit"] = len(rows), limit
    return out


def markdown(rows: list[dict], summary: dict) -> list[str]:
    lines = [
        "| seed | env steps | final 10%: reward | cost | eval: reward | cost |",
        "|---:|---:|---:|---:|---:|---:|",
    ]

    def mark(cost: float) -> str:  # over the limit in bold
        return f"**{cost:.1f}**" if cost > summary["limit"] else f"{cost:.1f}"

    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['steps']:.2e} | {r['reward']:.0f} | {mark(r['cost'])} "
            f"| {r['eval_reward']:.0f} | {mark(r['eval_cost'])} |"
        )

    def cell(key: str, digits: int) -> str:
        s = summary[key]
        return f"{s['mean']:.{digits}f} [{s['ci95'][0]:.{digits}f}, {s['ci95'][1]:.{digits}f}]"

    lines.append(
        f"| mean [95%] | | {cell('reward', 0)} | {cell('cost', 1)} | {cell('eval_reward', 0)} "
        f"| {cell('eval_cost', 1)} |"
    )
    lines.append(
        f"| over {summary['limit']:g} | | | {summary['over']} of {summary['runs']} | "
        f"| {summary['eval_over']} of {summary['runs']} |"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=EVAL_EPISODES)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = [seed_row(d, args.episodes) for d in args.run_dirs]
    summary = setting_summary(rows)
    print("\n".join(markdown(rows, summary)))
    if args.json:
        args.json.write_text(json.dumps({"runs": rows, "summary": summary}, indent=2))


if __name__ == "__main__":
    main()
