"""Message and byte counters per direction, key kind and peer (the PyPI wheel exposes none)."""

from __future__ import annotations

import threading
from collections import defaultdict


class Traffic:
    def __init__(self):
        self._lock = threading.Lock()
        self._counts: dict[tuple[str, str, str], list[int]] = defaultdict(lambda: [0, 0])

    def count(self, direction: str, kind: str, peer: str, nbytes: int) -> None:
        with self._lock:
            c = self._counts[(direction, kind, peer)]
            c[0] += 1
            c[1] += nbytes

    def snapshot(self) -> list[list]:
        """[[direction, kind, peer, messages, bytes], ...], cumulative, sorted."""
        with self._lock:
            return sorted([*k, *v] for k, v in self._counts.items())
