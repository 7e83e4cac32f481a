"""A run directory: config snapshot, metrics.csv, TensorBoard events, full checkpoints and
the reward/cost curve. A new run never writes into an existing run's directory."""

from __future__ import annotations

import csv
import json
import math
import os
import tomllib
from pathlib import Path

import torch

from coordinator.config import ConfigError, RunConfig, load_config
from coordinator.dirs import writable_dir
from simulator.tasks import TASK_VERSION

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE, CURVES_FILE = (
    "config.toml",
    "metrics.csv",
    "checkpoint.pt",
    "curves.png",
)
# a Zenoh run's files: every process's traffic counters per iteration (coordinator/ledger.py);
# what the router's admin space says each node subscribed to; per process, cumulative: peak
# RSS, CPU seconds and refused messages by reason; a --secure run's credentials and access
# control
TRAFFIC_FILE, SUBSCRIPTIONS_FILE, RESOURCES_FILE, SECURE_DIR = (
    "traffic.csv",
    "subscriptions.json",
    "resources.json",
    "secure",
)
# the non-deterministic columns (the last four from the Zenoh simulator only)
TIMING_COLUMNS = (
    "rollout_s",
    "wall_time_s",
    "env_steps_per_s",
    "step_rtt_p50_ms",
    "step_rtt_p99_ms",
    "sim_wait_s",
    "sim_physics_s",
    "actor_update_s",
    "critic_update_s",
    "cpu_s",
)


def episode_mean(rows: list[dict], col: str) -> float:
    """The mean of ``col`` over the episodes that ended in ``rows``. A row's value is the
    mean over its ``episodes``, so rows are weighted by them: after a copy terminates
    early it ends its episodes out of phase with the others, one per row, and an unweighted
    mean would count that one episode as much as the 15 that ended together."""
    total = count = 0.0
    for r in rows:
        value, n = float(r[col]), int(r.get("episodes") or 0)
        if n > 0 and math.isfinite(value):
            total, count = total + n * value, count + n
    return total / count if count else float("nan")


def episode_curve(rows: list[dict], col: str, window: int) -> tuple[list[int], list[float]]:
    """One point per row in which episodes ended: the episode-weighted mean over that row
    and the ``window - 1`` rows before it (one episode length), i.e. about the latest
    episode of every copy."""
    xs, ys = [], []
    for i, r in enumerate(rows):
        if int(r.get("episodes") or 0) > 0 and math.isfinite(float(r[col])):
            xs.append(int(r["env_steps"]))
            ys.append(episode_mean(rows[max(0, i - window + 1) : i + 1], col))
    return xs, ys


def rows_per_episode(episode_length: int, rollout_length: int) -> int:
    """Rows (iterations) per episode: episode length / rollout length, at least 1."""
    return max(1, math.ceil(episode_length / rollout_length))


def recorded_task_version(run_dir: str | Path) -> int:
    """The task version a run directory was made with (1 for runs from before versions were
    recorded)."""
    data = tomllib.loads((Path(run_dir) / CONFIG_FILE).read_text())
    return int(data.get("task_version", 1))


def load_run_config(run_dir: str | Path) -> tuple[RunConfig, int]:
    """A finished or old run's config, whatever its task version, and that version."""
    version = recorded_task_version(run_dir)
    return load_config(Path(run_dir) / CONFIG_FILE, {"task_version": TASK_VERSION}), version


class RunDir:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not (self.path / "logs").is_dir():  # a finished run opens read-only as well
            writable_dir(self.path / "logs", "the run directory's logs")
        self._writer = None

    # ---------------------------------------------------------------- life cycle

    @classmethod
    def create(cls, path: str | Path, cfg: RunConfig) -> RunDir:
        path = writable_dir(path, "run directory")
        if any(path.iterdir()):
            raise ConfigError(
                f"run directory {path} already holds files; continue it with "
                f"`safehop train --resume {path}` or choose another --run-dir"
            )
        (path / CONFIG_FILE).write_text(cfg.to_toml())
        return cls(path)

    @classmethod
    def open_existing(cls, path: str | Path) -> tuple[RunDir, RunConfig]:
        path = Path(path)
        if not (path / CONFIG_FILE).is_file():
            raise ConfigError(
                f"cannot resume {path}: no {CONFIG_FILE} there (is it a run "
                "directory made by `safehop train`?)"
            )
        if not (path / CHECKPOINT_FILE).is_file():
            raise ConfigError(
                f"cannot resume {path}: no {CHECKPOINT_FILE} (the run stopped "
                "before its first iteration finished); start it anew elsewhere"
            )
        version = recorded_task_version(path)
        if version != TASK_VERSION:
            raise ConfigError(
                f"cannot resume {path}: it was made with task version {version} and the "
                f"tasks are now version {TASK_VERSION} (docs/tasks.md says what changed), so "
                "its physics cannot be continued; `safehop eval` still loads its policies, "
                "and a new run trains on the current tasks"
            )
        return cls(path), load_config(path / CONFIG_FILE)

    # ---------------------------------------------------------------- metrics

    @property
    def metrics_path(self) -> Path:
        return self.path / METRICS_FILE

    def log(self, row: dict) -> None:
        new = not self.metrics_path.exists()
        with self.metrics_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)
        summary = " ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in row.items()
            if "." not in k
        )
        with (self.path / "logs" / "trainer.log").open("a") as f:
            f.write(summary + "\n")
        tb = self._tensorboard()
        for key, value in row.items():
            if key != "iteration" and isinstance(value, (int, float)) and math.isfinite(value):
                tb.add_scalar(key.replace(".", "/"), value, row["env_steps"])
        tb.flush()

    def read_metrics(self) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        with self.metrics_path.open() as f:
            return list(csv.DictReader(f))

    def truncate_metrics(self, iterations: int) -> None:
        """Drop rows of iterations after the checkpoint (work a crash did not save)."""
        rows = [r for r in self.read_metrics() if int(r["iteration"]) <= iterations]
        if not rows:
            self.metrics_path.unlink(missing_ok=True)
            return
        tmp = self.metrics_path.with_suffix(".tmp")
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.metrics_path)

    def _tensorboard(self):
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.path / "tb"))
        return self._writer

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    # ---------------------------------------------------------------- checkpoints

    # ---------------------------------------------------------------- a Zenoh run's files

    @property
    def secure_dir(self) -> Path:
        return self.path / SECURE_DIR

    def append_traffic(self, columns: list[str], rows: list[list]) -> None:
        path = self.path / TRAFFIC_FILE
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(columns)
            w.writerows(rows)

    def read_traffic(self) -> list[dict]:
        path = self.path / TRAFFIC_FILE
        if not path.is_file():
            return []
        with path.open() as f:
            return list(csv.DictReader(f))

    def rewrite_traffic(self, columns: list[str], rows: list[dict]) -> None:
        """Replace traffic.csv with ``rows`` (atomically)."""
        tmp = (self.path / TRAFFIC_FILE).with_suffix(".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns, restval=1)
            w.writeheader()
            w.writerows(rows)
        tmp.replace(self.path / TRAFFIC_FILE)

    def write_json(self, name: str, data: dict) -> None:
        (self.path / name).write_text(json.dumps(data, indent=2))

    def save_checkpoint(self, state: dict) -> None:
        tmp = self.path / (CHECKPOINT_FILE + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.path / CHECKPOINT_FILE)

    def load_checkpoint(self) -> dict:
        return torch.load(self.path / CHECKPOINT_FILE, weights_only=False)

    # ---------------------------------------------------------------- plots

    def plot(self, window: int = 1, cost_limit: float | None = None) -> Path:
        """curves.png: reward and per-agent cost, each point pooled over ``window`` rows
        (one episode length; see ``episode_curve``), with the cost limit as a line; where
        the task has positions, a third panel: where along x the cost fell, per rollout."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        rows = self.read_metrics()
        where = [k for k in (rows[0] if rows else {}) if k.startswith("cost_at_x")]
        fig, axes = plt.subplots(1, 3 if where else 2, figsize=(16 if where else 11, 4))
        ax_r, ax_c = axes[:2]
        if where:
            _plot_cost_along_x(axes[2], rows, where)
        ax_r.plot(*episode_curve(rows, "episode_reward", window), marker="o")
        ax_r.set(title="episode reward (the latest episode of each copy)", xlabel="env steps")
        cost_cols = [k for k in (rows[0] if rows else {}) if k.startswith("episode_cost.")]
        for col in cost_cols:
            ax_c.plot(*episode_curve(rows, col, window), label=col.split(".", 1)[1])
        if cost_limit is not None:
            ax_c.axhline(cost_limit, color="black", linestyle=":", linewidth=1, label="limit")
        ax_c.set(title="episode cost per agent", xlabel="env steps")
        if 0 < len(cost_cols) <= 12:
            ax_c.legend(title="agent", fontsize="small")
        fig.tight_layout()
        out = self.path / CURVES_FILE
        fig.savefig(out, dpi=100)
        plt.close(fig)
        return out


def _plot_cost_along_x(ax, rows: list[dict], columns: list[str]) -> None:
    """Each rollout's cost per step, stacked by the x bin of torso_0 it fell in, and the x
    where episodes ended (right axis): a surge shows where the walk was when it came."""
    steps = [int(r["env_steps"]) for r in rows]
    stacks = [[float(r[c]) for r in rows] for c in columns]
    labels = [c.removeprefix("cost_at_x").replace("plus", "+") for c in columns]
    ax.stackplot(steps, stacks, labels=[f"x {b}" for b in labels])
    ax.set(title="cost per step by torso_0's x (5 m bins)", xlabel="env steps")
    ax.legend(fontsize="x-small", loc="upper left", ncol=2)
    ends = [(s, _number(r.get("episode_end_x"))) for s, r in zip(steps, rows)]
    ends = [(s, x) for s, x in ends if math.isfinite(x)]
    if ends:
        end = ax.twinx()
        end.plot(*zip(*ends), color="black", linewidth=1)
        end.set_ylabel("x at episode end (m)")


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan
