"""The recovery protocol (docs/design.md, crash recovery), shared by every role.

The coordinator keeps a *position*: the recovery epoch and the last iteration whose
checkpoint is complete. When a process dies it raises the epoch and announces
``ctl/rewind`` = (epoch, iteration); a survivor drops what it was doing
(``Rewind`` is raised from its wait) and reloads its state of that iteration; a restarted
process asks ``ctl/position`` and does the same. Every one then reports ready, and the
coordinator starts the epoch. Messages of an older epoch are refused by the guard, so
nothing sent before the rewind can leak into the replay.

Each process keeps its own state per iteration, ``<dir>/<stem>.it<k>.<ext>``, the last
KEEP of them: the coordinator's checkpoint may lag a fast process by a few iterations.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

KEEP = 4


@dataclass(frozen=True)
class Position:
    epoch: int
    iteration: int

    def to_bytes(self) -> bytes:
        return json.dumps({"epoch": self.epoch, "iteration": self.iteration}).encode()

    @classmethod
    def from_bytes(cls, raw: bytes) -> Position:
        try:
            d = json.loads(raw)
            pos = cls(int(d["epoch"]), int(d["iteration"]))
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"malformed position from the coordinator: {err}") from None
        if pos.epoch < 0 or pos.iteration < 0:
            raise ValueError(f"malformed position from the coordinator: {pos}")
        return pos


START = Position(0, 0)


class Rewind(Exception):
    """Raised out of a process's wait when the coordinator announces a rewind."""

    def __init__(self, position: Position):
        super().__init__(f"rewind to iteration {position.iteration} (epoch {position.epoch})")
        self.position = position


def ready(position: Position) -> dict:
    """The report a process sends when it has loaded its state for ``position``."""
    return {"iteration": position.iteration, "epoch": position.epoch, "ready": True}


def agent_list(agents: list[int], limit: int = 8) -> str:
    """``[3, 5]`` as it is; a list longer than ``limit`` as its runs of consecutive agents,
    ``[0-91, 138-275] (230 agents)``, so an error at 400 agents stays one readable line."""
    if len(agents) <= limit:
        return str(list(agents))
    runs: list[list[int]] = []
    for a in sorted(agents):
        if runs and a == runs[-1][1] + 1:
            runs[-1][1] = a
        else:
            runs.append([a, a])
    text = ", ".join(str(lo) if lo == hi else f"{lo}-{hi}" for lo, hi in runs)
    return f"[{text}] ({len(agents)} agents)"


class Stall(TimeoutError):
    """A wait that timed out: what the process waited for, and the processes it waited on
    (``suspects``: names such as ``node/3``; empty when it cannot tell)."""

    def __init__(self, what: str, suspects: list[str] | tuple[str, ...] = ()):
        super().__init__(what)
        self.suspects = list(suspects)


def stall_report(position: Position, err: TimeoutError) -> dict:
    """The report of a process whose wait timed out: the coordinator rewinds the cluster,
    restarting the suspects, as for a lost process."""
    suspects = getattr(err, "suspects", [])
    return {
        "iteration": position.iteration,
        "epoch": position.epoch,
        "stalled": {"what": str(err), "suspects": list(suspects)},
    }


def rewind_from(message: dict) -> Rewind:
    return Rewind(Position(message["epoch"], message["iteration"]))


def iteration_file(directory: Path, stem: str, iteration: int, ext: str) -> Path:
    return Path(directory) / f"{stem}.it{iteration}.{ext}"


def keep_latest(directory: Path, stem: str, ext: str, keep: int = KEEP) -> None:
    """Delete all but the ``keep`` newest per-iteration files of ``stem``."""
    files = sorted(
        Path(directory).glob(f"{stem}.it*.{ext}"),
        key=lambda p: int(p.name.removeprefix(f"{stem}.it").split(".")[0]),
    )
    for old in files[:-keep]:
        old.unlink(missing_ok=True)


class IterationStore:
    """One process's state per iteration, ``<dir>/<stem>.it<k>.<ext>``: written atomically
    (a temporary file, then a rename), the last KEEP kept. ``owner`` names the process in
    the error a missing state gives."""

    def __init__(self, directory: Path | None, stem: str, ext: str, owner: str):
        self.directory, self.stem, self.ext, self.owner = directory, stem, ext, owner

    def save(self, iteration: int, write: Callable[[Path], None]) -> Path:
        """``write(path)`` writes the state; it lands as iteration ``iteration``'s file."""
        path = iteration_file(self.directory, self.stem, iteration, self.ext)
        tmp = path.with_suffix(".tmp")
        write(tmp)
        os.replace(tmp, path)
        keep_latest(self.directory, self.stem, self.ext)
        return path

    def existing(self, iteration: int) -> Path:
        """The file of iteration ``iteration``, or an error that says how to get it."""
        if self.directory is None:
            raise ValueError(
                f"{self.owner}: the run resumes at iteration {iteration}, but no --save-dir "
                "was given to load its state from; start it with the --save-dir it had"
            )
        path = iteration_file(self.directory, self.stem, iteration, self.ext)
        if not path.is_file():
            raise ValueError(
                f"{self.owner}: the run resumes at iteration {iteration}, but {path} is "
                f"missing (is --save-dir {self.directory} the directory it saved to?)"
            )
        return path


def run_role(
    bus, name: str, me: str, position: Position, start: Callable, stall_wait: float
) -> None:
    """The life of a simulator or node process. ``start(position)`` loads the process's
    state of ``position.iteration`` and returns what runs it to the end; with a restart
    (epoch > 0) the process reports ready first. A rewind raised while it runs starts it
    again from the position it names. A wait of the running protocol that times out (a
    ``Stall``: a step's actions or states, a token) is reported, and the process waits up
    to ``stall_wait`` seconds for the rewind the coordinator answers it with."""
    while True:
        try:
            run = start(position)
            bus.epoch = position.epoch
            if position.epoch > 0:
                bus.put(bus.keys.report(me), ready(position))
            run()
            return
        except Rewind as rewind:
            print(f"{name}: {rewind}", flush=True)
            position = rewind.position
        except Stall as err:
            print(f"{name}: {err}; asking the coordinator to rewind", flush=True)
            bus.put(bus.keys.report(me), stall_report(Position(bus.epoch, 0), err))
            position = await_rewind(bus, stall_wait, err)
            print(f"{name}: rewind to iteration {position.iteration}", flush=True)


def await_rewind(bus, timeout: float, stall: TimeoutError) -> Position:
    """The position of the next rewind; ``stall`` again when none comes in time. A stop
    ends the process; everything else is of the epoch being abandoned."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            kind, peer, msg = bus.recv(max(0.0, deadline - time.monotonic()))
        except TimeoutError:
            raise TimeoutError(f"{stall}, and no rewind came within {timeout:.0f} s") from None
        if kind == "ctl" and peer == "stop":
            raise SystemExit("stopped by the coordinator")
        if kind == "ctl" and peer == "rewind" and msg.get("epoch", -1) > bus.epoch:
            return Position(msg["epoch"], msg["iteration"])
