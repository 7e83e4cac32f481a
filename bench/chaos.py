"""The chaos soak (not in CI): a local Zenoh cluster trains while a random process (the
simulator or a node) is SIGKILLed every couple of minutes and a stranger on the router
floods it without pause with mutated copies of its own traffic (bench/hostile.py). The run
must end with metrics and parameters identical to a clean in-process run of the same seed.

    python -m bench.chaos [--steps 240000] [--kill-every 120] [--rate 200]
                          [--root runs/chaos] [--json FILE] [--no-clean-cluster]

Prints, and with ``--json`` writes: the kills and restarts, the messages the stranger sent,
what the processes refused by reason, the wall times of the chaos run and of a clean Zenoh
run of the same config (unless ``--no-clean-cluster``), and whether the learning matched.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import threading
import time
from pathlib import Path

import torch

from bench.hostile import Fuzzer
from coordinator.config import load_config
from coordinator.rundir import RESOURCES_FILE, TIMING_COLUMNS, RunDir
from coordinator.runners import start_run

SETTINGS = {
    "task": "manyagent_ant_3x2",
    "kappa": 1,
    "num_envs": 4,
    "rollout_length": 200,
    "episode_length": 200,
    "learner.minibatches": 4,
    "startup_timeout_s": 240.0,
    "max_restarts": 1000,  # the soak kills far more often than a run would lose a process
}
REFRESH_S = 60.0  # the stranger captures fresh messages this often (a rewind changes epochs)


def config(transport: str, steps: int, seed: int):
    return load_config(None, {**SETTINGS, "transport": transport, "steps": steps, "seed": seed})


class Killer(threading.Thread):
    """SIGKILLs a random child of ``run``'s local cluster every ``every`` seconds (±25%),
    from the end of the first iteration until ``stop`` is set."""

    def __init__(self, run, every: float, seed: int):
        super().__init__(daemon=True)
        self.run_, self.every, self.rng = run, every, random.Random(seed)
        self.stop, self.kills = threading.Event(), []

    def run(self) -> None:
        rows = RunDir(self.run_.run_dir.path)
        while not self.stop.is_set() and not rows.read_metrics():
            time.sleep(0.5)
        while not self.stop.wait(self.every * self.rng.uniform(0.75, 1.25)):
            cluster = self.run_.cluster
            alive = [n for n, p in cluster.children.items() if p.poll() is None]
            if not alive:
                continue
            victim = self.rng.choice(sorted(alive))
            cluster.kill(victim)
            self.kills.append({"t_s": round(time.monotonic() - self.started, 1), "who": victim})
            print(f"chaos: killed {victim}", flush=True)

    def start(self) -> None:
        self.started = time.monotonic()
        super().start()


class Flood(threading.Thread):
    """The stranger: once the first iteration is in, mutated copies of the run's messages
    at about ``rate`` per second, until ``stop`` is set."""

    def __init__(self, run, rate: float):
        super().__init__(daemon=True)
        self.fuzzer = Fuzzer(run.cfg.endpoint, run.keys, run.neighbourhoods)
        self.fuzzer.pause = 20 / rate  # it rests after every 20 messages
        self.path, self.stop = run.run_dir.path, threading.Event()

    def run(self) -> None:
        rows = RunDir(self.path)
        while not self.stop.is_set() and not rows.read_metrics():
            time.sleep(0.5)
        refreshed = time.monotonic()
        while not self.stop.is_set():
            self.fuzzer.flood(self.fuzzer.sent + 1000)
            if time.monotonic() - refreshed > REFRESH_S:  # replays of the current epoch too
                self.fuzzer.captured.clear()
                self.fuzzer.frozen = False
                self.stop.wait(3.0)
                refreshed = time.monotonic()

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=30)
        self.fuzzer.close()


def same_learning(path: Path, reference: Path) -> bool:
    """The metrics (but for timings) and every agent's final networks and λ are equal."""
    if _learning(path) != _learning(reference):
        return False
    learners = RunDir(reference).load_checkpoint()["runner"]["learners"]
    for agent, want in enumerate(learners):
        got = torch.load(path / "nodes" / f"agent_{agent}.pt", weights_only=False)
        for net in ("actor", "critic", "cost_critic"):
            if not all(torch.equal(got[net][k], want[net][k]) for k in want[net]):
                return False
        if got["lagrange"] != want["lagrange"]:
            return False
    return True


def _learning(path: Path) -> list[dict]:
    return [
        {k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in RunDir(path).read_metrics()
    ]


def timed_run(cfg, path: Path) -> float:
    start = time.monotonic()
    start_run(cfg, path).run(progress=False)
    return time.monotonic() - start


def soak(steps: int, kill_every: float, rate: float, root: Path, seed: int, clean: bool) -> dict:
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    run = start_run(config("zenoh", steps, seed), root / "chaos")
    killer, flood = Killer(run, kill_every, seed), Flood(run, rate)
    killer.start()
    flood.start()
    started = time.monotonic()
    try:
        run.run(progress=False)
    finally:
        killer.stop.set()
        flood.close()
    chaos_s = time.monotonic() - started
    reference = root / "inproc"
    timed_run(config("inproc", steps, seed), reference)
    resources = json.loads((root / "chaos" / RESOURCES_FILE).read_text())
    refused: dict[str, int] = {}
    for reasons in resources["refused"].values():
        for reason, count in reasons.items():
            refused[reason] = refused.get(reason, 0) + count
    out = {
        "steps": steps,
        "iterations": run.cfg.iterations,
        "kills": killer.kills,
        "restarts": run.restarts,
        "stranger_sent": flood.fuzzer.sent,
        "refused_by_reason": dict(sorted(refused.items())),
        "chaos_wall_s": round(chaos_s, 1),
        "identical_to_clean_inproc": same_learning(root / "chaos", reference),
    }
    if clean:
        out["clean_cluster_wall_s"] = round(
            timed_run(config("zenoh", steps, seed), root / "clean"), 1
        )
        out["wall_overhead"] = round(chaos_s / out["clean_cluster_wall_s"], 2)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--steps", type=int, default=240_000, help="env steps (x 800 per iteration)"
    )
    parser.add_argument("--kill-every", type=float, default=120.0, help="seconds between kills")
    parser.add_argument("--rate", type=float, default=200.0, help="hostile messages per second")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", type=Path, default=Path("runs/chaos"))
    parser.add_argument("--json", type=Path)
    parser.add_argument("--no-clean-cluster", action="store_true", help="skip the clean Zenoh run")
    args = parser.parse_args()
    result = soak(
        args.steps, args.kill_every, args.rate, args.root, args.seed, not args.no_clean_cluster
    )
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    if not result["identical_to_clean_inproc"]:
        raise SystemExit("chaos: the run under chaos did not learn what the clean run learned")


if __name__ == "__main__":
    main()
