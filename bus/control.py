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
