"""Helpers shared by the tests that run real process clusters on loopback: the small run
they train, its CLI form, and process bookkeeping."""

import contextlib
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from coordinator.cluster import free_endpoint
from coordinator.config import load_config
from coordinator.rundir import TIMING_COLUMNS, RunDir
from coordinator.runners import start_run

ROOT = Path(__file__).resolve().parents[1]
# the tests' small run: short, cheap, and still every part of an iteration
SMALL_RUN = {
    "task": "halfcheetah_2x3",
    "num_envs": 4,
    "rollout_length": 200,
    "episode_length": 200,
    "learner.minibatches": 4,
}


def processes_of_run(run_id: str) -> list[int]:
    """PIDs of live processes started for a run (their command line names it). A child
    caught between fork and exec still shows its parent's command line; it is left out."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
            status = (entry / "status").read_text()
            ppid = status.split("PPid:\t", 1)[1].split("\n", 1)[0]
            if (Path("/proc") / ppid / "cmdline").read_bytes().split(b"\0") == args:
                continue
        except (OSError, IndexError):
            continue
        if "State:\tZ" in status:
            continue
        joined = [a.decode(errors="replace") for a in args]
        for k, a in enumerate(joined[:-1]):
            if a in ("--run", "--run-dir") and Path(joined[k + 1]).name == run_id:
                pids.append(int(entry.name))
    return pids


def kill_all(pids: list[int]) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def cfg(transport, **over):
    base = {
        "transport": transport,
        **SMALL_RUN,
        "steps": 1600,
        "endpoint": free_endpoint(),
        "startup_timeout_s": 90.0,
        "env_groups": 2,  # the pipelined path: groups in flight
    }
    base.update(over)
    return load_config(None, base)


# cfg()'s settings as `--set KEY=VALUE` values, for runs started from the command line
CLI_SETTINGS = {
    **{k: f'"{v}"' if isinstance(v, str) else v for k, v in SMALL_RUN.items()},
    "env_groups": 2,
    "startup_timeout_s": 120,
}


def cli_sets(settings: dict) -> list[str]:
    return [x for k, v in settings.items() for x in ("--set", f"{k}={v}")]


def deterministic(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def skip_loudly(reason: str):
    print(f"SKIPPED: {reason}", file=sys.stderr)
    pytest.skip(reason)


def assert_same_run(path, reference: RunDir, nodes: Path | None = None):
    assert deterministic(RunDir(path).read_metrics()) == deterministic(reference.read_metrics())
    learners = reference.load_checkpoint()["runner"]["learners"]
    for agent, ref in enumerate(learners):
        got = torch.load((nodes or path / "nodes") / f"agent_{agent}.pt", weights_only=False)
        for part in ("actor", "critic", "cost_critic", "actor_opt", "critic_opt", "lagrange"):
            assert_equal(got[part], ref[part], (agent, part))


def assert_equal(a, b, where):
    """Bit-for-bit equality of nested checkpoint parts (tensors, dicts, lists, numbers)."""
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_equal(a[k], b[k], (*where, k))
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            assert_equal(x, y, (*where, k))
    else:
        assert a == b, where


def kill_during_second_rollout(
    run, child: str, killed: list, sig: int = signal.SIGKILL
) -> threading.Thread:
    def killer():
        rows = RunDir(run.run_dir.path)
        while len(rows.read_metrics()) < 1:
            time.sleep(0.05)
        time.sleep(0.4)  # the second rollout is under way
        proc = run.cluster.children[child]
        os.kill(proc.pid, sig)
        killed.append(proc.pid)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    return thread


def run_interrupted(config, path: Path, child: str, sig: int = signal.SIGKILL):
    """``config`` run at ``path`` with its process ``child`` killed (or stopped) in the
    second rollout; checks that it was, and that the run restarted it once."""
    run = start_run(config, path)
    hit: list[int] = []
    thread = kill_during_second_rollout(run, child, hit, sig)
    run.run(progress=False)
    thread.join(timeout=5)
    assert hit and run.restarts == 1
    return run
