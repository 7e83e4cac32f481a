"""Stacked agents against agents one by one, in-process, side by side in one run: where an
iteration's time goes (rollout, actor updates, critic updates) and how far the numbers
move.

    python -m bench.stacked [--tasks wireless_5x5 wireless_10x10 ...] [--preset P]
                            [--rollout 48] [--iterations 2] [--transport inproc]
                            [--agents-per-process K] [--json out.json]

Each (task, stacking) pair runs in a fresh interpreter (``safehop train --transport
inproc``), one after the other; the first iteration is reported apart (it includes the
learners' construction and warm-up) and the speeds are over the rest when there are any.
Beside the times: the largest relative difference of a critic loss between the stacked
and unstacked run in the first iteration (the same rollout: the same initial actors), and
whether the first rollout's reward is the same. ``--transport zenoh`` runs the local
cluster instead (its node processes of ``--agents-per-process`` agents stack what they
host); its rows have no actor and critic times, only the rollout and the whole iteration.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from bench.physics import machine
from bench.train_run import train
from coordinator.presets import PRESETS

PHASES = ("rollout_s", "actor_update_s", "critic_update_s", "wall_time_s")


def run(args: argparse.Namespace, task: str, stack: bool, root: Path) -> list:
    run_dir = root / f"{task}-{'stacked' if stack else 'alone'}"
    rollout = args.rollout
    free_kappa = PRESETS[args.preset].kappa is None  # mappo, ippo and the like fix it
    extra = ["--kappa", "1"] if task.startswith("wireless") and free_kappa else []
    if args.agents_per_process:
        extra += ["--set", f"agents_per_process={args.agents_per_process}"]
    steps = 16 * rollout * args.iterations
    cli = ["--task", task, "--preset", args.preset, *extra, "--rollout-length", str(rollout)]
    cli += ["--steps", str(steps), "--transport", args.transport]
    return train(run_dir, [*cli, "--set", f"stack_agents={'true' if stack else 'false'}"])


def summarise(task: str, alone: list[dict], stacked: list[dict], steps: int) -> dict:
    def phases(rows: list[dict]) -> dict:
        rest = rows[1:] or rows
        return {p: float(np.mean([float(r.get(p, "nan")) for r in rest])) for p in PHASES}

    a, s = phases(alone), phases(stacked)
    losses = [k for k in alone[0] if k.startswith(("critic_loss.", "cost_critic_loss."))]
    rel = max(
        abs(float(stacked[0][k]) - float(alone[0][k])) / max(abs(float(alone[0][k])), 1e-12)
        for k in losses
    )
    return {
        "task": task,
        "alone": a,
        "stacked": s,
        "speedup": a["wall_time_s"] / s["wall_time_s"],
        "critic_speedup": a["critic_update_s"] / s["critic_update_s"],
        "rollout_speedup": a["rollout_s"] / s["rollout_s"],
        "env_steps_per_s": {"alone": steps / a["wall_time_s"], "stacked": steps / s["wall_time_s"]},
        "first_critic_loss_max_rel_diff": rel,
        "first_reward_equal": alone[0]["episode_reward"] == stacked[0]["episode_reward"],
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--tasks", nargs="+", default=["wireless_5x5", "wireless_10x10", "wireless_20x20"]
    )
    ap.add_argument("--preset", default="scal-mappo-l")
    ap.add_argument("--rollout", type=int, default=48)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--transport", choices=("inproc", "zenoh"), default="inproc")
    ap.add_argument("--agents-per-process", type=int)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    results = {
        "machine": machine(),
        "preset": args.preset,
        "rollout": args.rollout,
        "transport": args.transport,
        "agents_per_process": args.agents_per_process,
        "tasks": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks:
            rows = {stack: run(args, task, stack, Path(tmp)) for stack in (False, True)}
            result = summarise(task, rows[False], rows[True], 16 * args.rollout)
            results["tasks"].append(result)
            print(
                f"{task}: alone {result['alone']['wall_time_s']:.1f} s/iter "
                f"(rollout {result['alone']['rollout_s']:.1f}, actors "
                f"{result['alone']['actor_update_s']:.1f}, critics "
                f"{result['alone']['critic_update_s']:.1f}); stacked "
                f"{result['stacked']['wall_time_s']:.1f} (rollout "
                f"{result['stacked']['rollout_s']:.1f}, actors "
                f"{result['stacked']['actor_update_s']:.1f}, critics "
                f"{result['stacked']['critic_update_s']:.1f}); x{result['speedup']:.2f}; "
                f"first critic losses within {result['first_critic_loss_max_rel_diff']:.1e}",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
