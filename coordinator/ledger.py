"""The run's traffic ledger: every process's message and byte counters, cumulative over
the run. A process counts from zero each time it starts, so what it counted in earlier
lives (before a resume or a crash recovery's restart) is carried over here. Pure: the
Zenoh runner feeds it the processes' reports and writes its rows to traffic.csv."""

from __future__ import annotations

Counts = list[int]  # messages, bytes, array bytes
Key = tuple[str, str, str]  # direction, kind, peer

COLUMNS = [
    "iteration",
    "process",
    "direction",
    "kind",
    "peer",
    "messages",
    "bytes",
    "array_bytes",
    "starts",  # cluster starts so far: 1, plus one per resume (each re-sends the first state)
]


class TrafficLedger:
    def __init__(self):
        self.starts = 1
        self._carried: dict[str, dict[Key, Counts]] = {}
        self._totals: dict[int, dict[str, dict[Key, Counts]]] = {}
        self._current: dict[str, list] = {}

    def begin(self) -> None:
        """A new iteration (or a new try at one): forget what was recorded so far."""
        self._current = {}

    def record(self, process: str, snapshot: list) -> None:
        """One process's own counters this iteration: rows (direction, kind, peer, *counts)."""
        self._current[process] = snapshot

    def close_iteration(self, iteration: int) -> list[list]:
        """The cumulative totals of every process recorded this iteration, as CSV rows."""
        totals: dict[str, dict[Key, Counts]] = {}
        for process, rows in self._current.items():
            merged = {key: list(v) for key, v in self._carried.get(process, {}).items()}
            for direction, kind, peer, *counts in rows:
                total = merged.setdefault((direction, kind, peer), [0, 0, 0])
                for k, count in enumerate(counts):
                    total[k] += count
            totals[process] = merged
        self._current = {}
        # a rewind goes back to the last complete checkpoint, at most a few iterations back
        self._totals = {k: v for k, v in self._totals.items() if k >= iteration - 2}
        self._totals[iteration] = totals
        return [
            [iteration, process, *key, *merged[key], self.starts]
            for process, merged in totals.items()
            for key in sorted(merged)
        ]

    def restarted(self, process: str, iteration: int) -> None:
        """``process`` starts again from iteration ``iteration``: carry its totals there."""
        self._carried[process] = dict(self._totals.get(iteration, {}).get(process, {}))

    def resume(self, rows: list[dict], iteration: int) -> list[dict]:
        """A resumed run: carry every process's totals of ``iteration`` (rows as read from
        traffic.csv) and count one more start; returns the rows to keep (later iterations
        are work a crash did not save)."""
        kept = [r for r in rows if int(r["iteration"]) <= iteration]
        at = [r for r in kept if int(r["iteration"]) == iteration]
        for r in at:
            counts = [int(r["messages"]), int(r["bytes"]), int(r.get("array_bytes") or 0)]
            key = (r["direction"], r["kind"], r["peer"])
            self._carried.setdefault(r["process"], {})[key] = counts
        self.starts = max((int(r.get("starts") or 1) for r in at), default=0) + 1
        return kept
