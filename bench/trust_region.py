"""The trust-region presets' iteration against MAPPO-L's, in-process, side by side in one run:
where an iteration's time goes (rollout, actor updates, critic updates) per preset, and each
iteration's wall time over MAPPO-L's.

    python -m bench.trust_region [--task manyagent_ant_6x1] [--presets mappo-l hatrpo macpo]
                                 [--iterations 2] [--code DIR] [--json out.json]

Each preset runs in a fresh interpreter (``safehop train --transport inproc``) with its own
settings (MACPO's one epoch of 40 minibatches, HATRPO's one step per agent), one after the
other; the first iteration is reported apart from the mean of the rest (it includes the
learners' construction). ``--code DIR`` runs the same presets from another checkout too (a
``git worktree`` of an earlier commit), for a before/after in one run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from bench.physics import machine
from bench.train_run import train

PHASES = ("rollout_s", "actor_update_s", "critic_update_s", "wall_time_s")
ENVS, ROLLOUT = 16, 1000  # the default profile's rollouts


def run(task: str, preset: str, iterations: int, run_dir: Path, code: Path | None) -> list:
    args = ["--task", task, "--preset", preset, "--steps", str(ENVS * ROLLOUT * iterations)]
    return train(run_dir, [*args, "--transport", "inproc"], code)


def phases(rows: list[dict]) -> dict:
    rest = rows[1:] or rows
    return {p: float(np.mean([float(r[p]) for r in rest])) for p in PHASES}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="manyagent_ant_6x1")
    parser.add_argument("--presets", nargs="+", default=["mappo-l", "hatrpo", "macpo"])
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--code", type=Path, help="another checkout to run the presets from too")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    codes = [("this", None)] + ([("code", args.code.resolve())] if args.code else [])
    rows = []
    with tempfile.TemporaryDirectory() as root:
        for label, code in codes:
            for preset in args.presets:
                run_dir = Path(root) / f"{label}-{preset}"
                metrics = run(args.task, preset, args.iterations, run_dir, code)
                first, rest = phases(metrics[:1]), phases(metrics)
                rows.append({"code": label, "preset": preset, "first": first, "rest": rest})
    base = {r["code"]: r["rest"]["wall_time_s"] for r in rows if r["preset"] == args.presets[0]}
    print(f"{args.task}, {ENVS} x {ROLLOUT}-step rollouts; seconds per iteration (after the first)")
    print(f"{'code':>5} {'preset':>10} " + " ".join(f"{p:>16}" for p in PHASES) + "  × first")
    for r in rows:
        r["over_first_preset"] = r["rest"]["wall_time_s"] / base[r["code"]]
        cells = " ".join(f"{r['rest'][p]:16.2f}" for p in PHASES)
        print(f"{r['code']:>5} {r['preset']:>10} {cells}  {r['over_first_preset']:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
