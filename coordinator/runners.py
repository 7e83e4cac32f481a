"""The runner registry, by transport, and starting or resuming a run."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from bus.keys import SIMULATOR
from coordinator.cluster import LocalCluster
from coordinator.config import RunConfig
from coordinator.rundir import RunDir
from coordinator.trainer import BaseRunner, InprocRunner
from coordinator.zenoh_runner import ZenohRunner


class LocalClusterRunner(ZenohRunner):
    """`safehop train`: the coordinator plus its own simulator and node child processes."""

    def run(self, progress: bool = True) -> list[dict]:
        try:
            self.launch_local()
        except BaseException:
            self.shutdown()
            raise
        return super().run(progress)

    def launch_local(self) -> None:
        """Start the simulator and every node as child processes (the local cluster)."""
        self.cluster = LocalCluster(self.run_dir.path / "logs")
        common = ["--connect", self.endpoint, "--run", self.keys.run]
        sim_dir, nodes = self.run_dir.path / "sim", self.run_dir.path / "nodes"
        sim_dir.mkdir(exist_ok=True)
        nodes.mkdir(exist_ok=True)
        for process in self.expected:
            name = process.name
            if process.role == SIMULATOR:
                args, nice = ["sim", *common, "--save-dir", str(sim_dir)], 0
            else:
                args = ["node", "--agent", str(process.index), *common, "--save-dir", str(nodes)]
                nice = self.cfg.node_niceness
            args += self.credentials_args(name)
            self.cluster.spawn(name, args, nice=nice, wrap=self._wrap(name))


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
