"""The local cluster: the simulator and one learner per agent as child OS processes of the
coordinator, each with its own log file; none outlives the coordinator."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

PR_SET_PDEATHSIG = 1
PARENT_ENV = "SAFEHOP_PARENT_PID"
NICE_ENV = "SAFEHOP_NICE"


def die_with_parent() -> None:
    """Called first thing in a child: ask the kernel to SIGTERM us when the coordinator dies,
    leave at once if it is already gone, and take the niceness the launcher asked for.
    (Done in the child itself, not with preexec_fn: the coordinator holds Zenoh threads and
    must not run Python between fork and exec.)"""
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(parent):
        raise SystemExit("the coordinator that started this process is gone")
    nice = int(os.environ.get(NICE_ENV, "0"))
    if nice > 0:
        os.nice(nice)


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port that is free right now (for a local router)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class ChildFailed(RuntimeError):
    pass


class LocalCluster:
    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.children: dict[str, subprocess.Popen] = {}
        self._specs: dict[str, tuple[list[str], int, list[str]]] = {}

    def spawn(self, name: str, args: list[str], nice: int = 0, wrap: list[str] = ()) -> None:
        """Start ``safehop ARGS`` as child ``name``; ``nice`` > 0 lowers its priority (it
        sets that niceness itself, first thing); ``wrap`` is a command that execs it, e.g.
        ``ip netns exec NS`` (the child keeps its PID, so it still dies with us)."""
        self._specs[name] = (args, nice, list(wrap))
        log = (self.log_dir / f"{name}.log").open("ab")
        env = {**os.environ, PARENT_ENV: str(os.getpid()), NICE_ENV: str(nice)}
        self.children[name] = subprocess.Popen(
            [*wrap, sys.executable, "-m", "coordinator.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
        )
        log.close()

    def restart(self, name: str) -> None:
        """Start child ``name`` again with its arguments (killing it first if it still runs,
        e.g. hung); its log goes on in the same file."""
        proc = self.children[name]
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        self.spawn(name, *self._specs[name])

    def kill(self, name: str) -> None:
        """SIGKILL child ``name`` if it still runs (a stopped process too)."""
        proc = self.children.get(name)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()

    def check(self, killed_ok: bool = False) -> None:
        """Raise if a child has exited with an error (with the end of its log); with
        ``killed_ok``, a child killed by a signal is left to crash recovery."""
        for name, proc in self.children.items():
            code = proc.poll()
            if code not in (None, 0) and not (killed_ok and code < 0):
                tail = (self.log_dir / f"{name}.log").read_text(errors="replace")[-1500:]
                raise ChildFailed(
                    f"{name} exited with status {code}; end of "
                    f"{self.log_dir / (name + '.log')}:\n{tail}"
                )

    def wait(self, timeout: float, any_exit: bool = False) -> None:
        """Wait until every child has exited (or, with ``any_exit``, the first one)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            codes = [proc.poll() for proc in self.children.values()]
            if (any_exit and any(c is not None for c in codes)) or all(
                c is not None for c in codes
            ):
                return
            time.sleep(0.05)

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
