"""Many agents on one machine, side by side in one run: agent-steps per second of the
wireless grid at several sizes (training included), in-process and on the Zenoh cluster,
beside a calibration loop that says how fast this host is.

    python -m bench.scale [--tasks wireless_5x5 wireless_20x20] [--transports inproc zenoh]
                          [--iterations 2] [--code DIR] [--json out.json]

Every run is ``safehop train --preset scal-mappo-l --kappa 1 --rollout-length 48`` (16
copies, so an iteration is 768 env steps, each a step of every agent), in a fresh
interpreter, one after the other, with ``stack_agents = true``: in-process the trainer
stacks its agents by shape, on the cluster each node process of the default hosting stacks
the agents it hosts (``--unstacked-cluster`` runs the cluster one agent at a time, the
default of ``stack_agents``, as a further row). The first iteration
includes the learners' construction and is left out; a row's speed is the mean of the
rest. Agent-steps/s = env-steps/s × agents; the scaling ratio is a row's agent-steps/s
over the smallest task's on the same code and transport.

The calibration is a fixed small-MLP training loop on one thread (hidden 64, minibatches
of 48, Adam), in steps per second, run before and after the rows: hosts differ by 2× or
more, so compare the rows' rates over it across hosts, and the rows themselves only within
one run. ``--code DIR`` runs every row from another checkout too (a before/after).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.physics import machine
from bench.train_run import train
from coordinator.presets import PRESETS

PHASES = ("rollout_s", "actor_update_s", "critic_update_s", "wall_time_s")
ENVS, ROLLOUT = 16, 48


def calibration(steps: int = 3000) -> float:
    """Steps per second of a fixed small-MLP regression on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        net = torch.nn.Sequential(
            torch.nn.Linear(27, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64),
            torch.nn.ReLU(), torch.nn.Linear(64, 5),
        )  # fmt: skip
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        x, y = torch.randn(48, 27, generator=g), torch.randn(48, 5, generator=g)
        start = time.perf_counter()
        for _ in range(steps):
            opt.zero_grad()
            (net(x) - y).square().mean().backward()
            opt.step()
        return steps / (time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)


def agents_of(task: str) -> int:
    rows, cols = task.rsplit("_", 1)[1].split("x")
    return int(rows) * int(cols)


def run_row(
    task: str, transport: str, iterations: int, root: Path, code: Path | None, stacked: bool = True
) -> dict:
    cli = ["--task", task, "--preset", "scal-mappo-l", "--kappa", "1"]
    cli += ["--rollout-length", str(ROLLOUT), "--steps", str(ENVS * ROLLOUT * iterations)]
    cli += ["--transport", transport, "--set", f"stack_agents={str(stacked).lower()}"]
    label = "code" if code else "this"
    metrics = train(
        root / f"{label}-{transport}-{task}-{'stacked' if stacked else 'one'}", cli, code
    )
    rest = metrics[1:] or metrics
    seconds = {p: float(np.mean([float(r.get(p) or "nan") for r in rest])) for p in PHASES}
    env_steps_per_s = ENVS * ROLLOUT / seconds["wall_time_s"]
    return {
        "code": label,
        "transport": transport,
        "stacked": stacked,
        "task": task,
        "agents": agents_of(task),
        "seconds": seconds,
        "env_steps_per_s": env_steps_per_s,
        "agent_steps_per_s": env_steps_per_s * agents_of(task),
    }


def variants(transports: list[str], unstacked_cluster: bool) -> list[tuple[str, bool]]:
    """(transport, stacked) of the rows: every transport stacked, then the cluster one
    agent at a time where asked."""
    out = [(t, True) for t in transports]
    if unstacked_cluster and "zenoh" in transports:
        out.append(("zenoh", False))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["wireless_5x5", "wireless_20x20"])
    parser.add_argument("--transports", nargs="+", default=["inproc", "zenoh"])
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--code", type=Path, help="another checkout to run every row from too")
    parser.add_argument(
        "--unstacked-cluster", action="store_true", help="also the cluster one agent at a time"
    )
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if PRESETS["scal-mappo-l"].kappa is not None:
        raise SystemExit("bench.scale sets κ itself; the scal-mappo-l preset now fixes it")
    codes = [None] + ([args.code.resolve()] if args.code else [])
    before = calibration()
    rows = []
    with tempfile.TemporaryDirectory() as root:
        for code in codes:
            for transport, stacked in variants(args.transports, args.unstacked_cluster):
                for task in args.tasks:
                    row = run_row(task, transport, args.iterations, Path(root), code, stacked)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    after = calibration()
    unit = (before + after) / 2
    smallest = {}
    for r in rows:
        key = (r["code"], r["transport"], r["stacked"])
        smallest.setdefault(key, r)
        r["over_smallest_task"] = r["agent_steps_per_s"] / smallest[key]["agent_steps_per_s"]
        r["agent_steps_per_calibration_step"] = r["agent_steps_per_s"] / unit
    print(f"calibration: {before:.0f} and {after:.0f} steps/s (before and after the rows)")
    print("code transport stacked task agents s/iter (rollout/actors/critics)", end=" ")
    print("env-steps/s agent-steps/s ×smallest")
    for r in rows:
        s = r["seconds"]
        split = f"{s['rollout_s']:.1f}/{s['actor_update_s']:.1f}/{s['critic_update_s']:.1f}"
        print(
            f"{r['code']} {r['transport']} {r['stacked']} {r['task']} {r['agents']} "
            f"{s['wall_time_s']:.1f} "
            f"({split}) {r['env_steps_per_s']:.1f} {r['agent_steps_per_s']:.0f} "
            f"{r['over_smallest_task']:.2f}"
        )
    if args.json:
        result = {"machine": machine(), "calibration_steps_per_s": [before, after], "rows": rows}
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
