"""The runner registry, by transport, and starting or resuming a run."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from coordinator.config import RunConfig
from coordinator.rundir import RunDir
from coordinator.trainer import BaseRunner, InprocRunner
from coordinator.zenoh_runner import LocalClusterRunner

RUNNERS: dict[str, type[BaseRunner]] = {"inproc": InprocRunner, "zenoh": LocalClusterRunner}


def start_run(cfg: RunConfig, run_dir: str | Path) -> BaseRunner:
    return RUNNERS[cfg.transport](cfg, RunDir.create(run_dir, cfg))


def resume_run(
    run_dir: str | Path, steps: int | None = None, endpoint: str | None = None
) -> BaseRunner:
    """``steps``: a new total; ``endpoint``: where a Zenoh run's router listens this time."""
    rd, cfg = RunDir.open_existing(run_dir)
    if steps is not None:
        cfg = replace(cfg, steps=steps).validate()
    if endpoint is not None:
        cfg = replace(cfg, endpoint=endpoint)
    runner = RUNNERS[cfg.transport](cfg, rd)
    runner.restore(rd.load_checkpoint())
    rd.truncate_metrics(runner.iteration)
    return runner
