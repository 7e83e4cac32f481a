"""The local cluster: the simulator and one learner per agent as child OS processes of the
coordinator, each with its own log file; none outlives the coordinator."""

from __future__ import annotations

import contextlib
import ctypes
import signal
import subprocess
import sys
from pathlib import Path

PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


class ChildFailed(RuntimeError):
    pass


class LocalCluster:
    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.children: dict[str, subprocess.Popen] = {}

    def spawn(self, name: str, args: list[str]) -> None:
        log = (self.log_dir / f"{name}.log").open("ab")
        self.children[name] = subprocess.Popen(
            [sys.executable, "-m", "coordinator.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            preexec_fn=_die_with_parent,
        )
        log.close()

    def check(self) -> None:
        """Raise if a child has exited with an error (with the end of its log)."""
        for name, proc in self.children.items():
            code = proc.poll()
            if code not in (None, 0):
                tail = (self.log_dir / f"{name}.log").read_text(errors="replace")[-1500:]
                raise ChildFailed(
                    f"{name} exited with status {code}; end of "
                    f"{self.log_dir / (name + '.log')}:\n{tail}"
                )

    def wait(self, timeout: float) -> None:
        for proc in self.children.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=timeout)

    def stop(self, grace: float = 5.0) -> None:
        for proc in self.children.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in self.children.values():
            try:
                proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def pids(self) -> list[int]:
        return [p.pid for p in self.children.values()]
