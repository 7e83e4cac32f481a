"""Helpers for tests that run real process clusters on loopback."""

import contextlib
import os
import signal
from pathlib import Path

from coordinator.cluster import free_endpoint  # noqa: F401 (re-exported for the tests)

ROOT = Path(__file__).resolve().parents[1]


def processes_of_run(run_id: str) -> list[int]:
    """PIDs of live processes started for a run (their command line names it)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
            status = (entry / "status").read_text()
        except OSError:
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
