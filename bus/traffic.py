"""What a process reports about its use of the bus and the machine: message and byte
counters per direction, key kind and peer (the PyPI wheel exposes none), and peak memory."""

from __future__ import annotations

import contextlib
import os
import re
import resource
import threading
import time
from collections import defaultdict
from collections.abc import Iterator


class Traffic:
    def __init__(self):
        self._lock = threading.Lock()
        self._counts: dict[tuple[str, str, str], list[int]] = defaultdict(lambda: [0, 0, 0])

    def count(
        self, direction: str, kind: str, peer: str, nbytes: int, array_bytes: int = 0
    ) -> None:
        """One message of ``nbytes`` on the wire, ``array_bytes`` of them array data (known
        to the sender, which measures the codec's framing; receivers pass 0)."""
        with self._lock:
            c = self._counts[(direction, kind, peer)]
            c[0] += 1
            c[1] += nbytes
            c[2] += array_bytes

    def snapshot(self) -> list[list]:
        """[[direction, kind, peer, messages, bytes, array bytes], ...], cumulative, sorted."""
        with self._lock:
            return sorted([*k, *v] for k, v in self._counts.items())


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MiB: VmHWM of its own address space
    (``ru_maxrss`` would report the parent's size at fork time when that was larger)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def cpu_seconds() -> float:
    """CPU time (user + system) this process has used so far."""
    use = resource.getrusage(resource.RUSAGE_SELF)
    return round(use.ru_utime + use.ru_stime, 3)


# the worker threads of Zenoh's runtime (zenoh-runtime names them by pool)
_ZENOH_THREAD = re.compile(r"(app|acc|tx|rx|net)-\d+")
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def zenoh_cpu_seconds() -> float:
    """CPU time this process's Zenoh threads (routing, links, callbacks' dispatch) have
    used so far: the bus's share of ``cpu_seconds``. 0 where /proc is missing."""
    total = 0
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return 0.0
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
            if not _ZENOH_THREAD.fullmatch(name):
                continue
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15 of stat)
    return round(total / _CLOCK_TICKS, 3)


class CpuSplit:
    """One thread's CPU time by activity, exclusive: time in a nested activity counts to it,
    not to the one around it, and time outside every activity counts to ``OUTSIDE``. The
    node's loop is one thread, so its split is that loop's CPU, to the microsecond, with
    none of a sampling profiler's cost or bias."""

    OUTSIDE = "loop"

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self._current = self.OUTSIDE
        self._mark = time.thread_time()

    @contextlib.contextmanager
    def on(self, activity: str) -> Iterator[None]:
        outer = self._switch(activity)
        try:
            yield
        finally:
            self._switch(outer)

    def _switch(self, activity: str) -> str:
        now = time.thread_time()
        self.seconds[self._current] += now - self._mark
        self._mark = now
        outer, self._current = self._current, activity
        return outer

    def snapshot(self) -> dict[str, float]:
        """Cumulative seconds per activity, up to now (call from the measured thread)."""
        self._switch(self._current)
        return {name: round(s, 4) for name, s in sorted(self.seconds.items())}
