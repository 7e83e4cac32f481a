"""The run's resource tally: every process's peak memory and CPU, each agent's CPU by
activity and every guard's refusals, per iteration, from the processes' reports. Several
agents may share a host process: its memory and CPU counters grow, so the largest of its
agents' reports holds them; the CPU split is per agent (each agent's loop is a thread of
its own). Pure: the Zenoh runner feeds it and writes its dict to resources.json."""

from __future__ import annotations

import copy

from bus.keys import SIMULATOR

PROCESS_COUNTERS = ("peak_rss_mb", "cpu_s", "cpu_zenoh_s")


class ResourceTally:
    def __init__(self):
        # the CPU counters at the first iteration this coordinator completed: what a
        # benchmark subtracts to leave out the processes' start-up (imports, sessions)
        self._at_first: dict | None = None
        self._seen: dict[str, dict] = {}

    def begin(self, simulator_report: dict) -> None:
        """A new iteration, from the simulator's rollout report."""
        self._seen = {field: {SIMULATOR: simulator_report.get(field)} for field in PROCESS_COUNTERS}
        self._seen["cpu_split_s"] = {}
        self._seen["refused"] = {SIMULATOR: simulator_report.get("refused", {})}

    def record_node(self, node: str, host: str, report: dict) -> None:
        """Node ``node``'s iteration report; ``host`` is the process that hosts it."""
        for field in PROCESS_COUNTERS:
            seen = self._seen[field]
            seen[host] = max(seen.get(host) or 0.0, report.get(field) or 0.0)
        self._seen["refused"][node] = report.get("refused", {})
        self._seen["cpu_split_s"][node] = report.get("cpu_split_s", {})

    def record_process(self, process: str, counters: dict, refused: dict) -> None:
        """A process's own counters (the coordinator's) and its guard's refusals."""
        for field in PROCESS_COUNTERS:
            self._seen[field][process] = counters[field]
        self._seen["refused"][process] = refused

    def close_iteration(self, iteration: int) -> dict:
        """resources.json of ``iteration``: the counters, with those of the first."""
        if self._at_first is None:
            kept = ("cpu_s", "cpu_zenoh_s", "cpu_split_s")
            self._at_first = {"iteration": iteration} | copy.deepcopy(
                {key: self._seen[key] for key in kept}
            )
        return {"iteration": iteration, **self._seen, "at_first_iteration": self._at_first}
