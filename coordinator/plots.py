"""`safehop plot`: several runs side by side (e.g. a κ sweep): their reward and cost
curves overlaid, and the bytes each agent receives per step against κ."""

from __future__ import annotations

import math
from pathlib import Path

from coordinator.config import ConfigError, load_config
from coordinator.rundir import CONFIG_FILE, RunDir
from coordinator.traffic import TRAFFIC_FILE, plot_bytes_vs_kappa, traffic_report
from simulator.graph import make_graph
from simulator.tasks import make_task

CURVES = "runs_curves.png"
BYTES = "bytes_vs_kappa.png"


def run_label(run_dir: Path) -> str:
    cfg = load_config(run_dir / CONFIG_FILE)
    task = make_task(cfg.task)
    kappa = cfg.resolved_kappa(make_graph(task, cfg.graph).diameter)
    return f"{cfg.task} {cfg.preset} κ={kappa} seed {cfg.seed}"


def _finite(xs: list[int], ys: list[float]) -> tuple[list[int], list[float]]:
    """Iterations in which no episode ended have no reward: leave them out of the line."""
    pts = [(x, y) for x, y in zip(xs, ys) if math.isfinite(y)]
    return [x for x, _ in pts], [y for _, y in pts]


def plot_runs(run_dirs: list[str | Path], out: str | Path) -> list[Path]:
    """The PNGs written to ``out``: the curves, and bytes against κ where runs have
    traffic counts (Zenoh runs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dirs = [Path(d) for d in run_dirs]
    for d in dirs:
        if not (d / CONFIG_FILE).is_file() or not RunDir(d).metrics_path.is_file():
            raise ConfigError(f"{d} is not a run directory with metrics (config.toml, metrics.csv)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(13, 4.5))
    for d in dirs:
        rows = RunDir(d).read_metrics()
        steps = [int(r["env_steps"]) for r in rows]
        label = run_label(d)
        for ax, col in ((ax_r, "episode_reward"), (ax_c, "episode_cost_mean")):
            ax.plot(*_finite(steps, [float(r[col]) for r in rows]), marker="o", label=label)
    ax_r.set(title="episode reward", xlabel="env steps")
    ax_c.set(title="episode cost (mean over agents)", xlabel="env steps")
    ax_c.legend(fontsize="small", loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.tight_layout()
    written = [out / CURVES]
    fig.savefig(written[0], dpi=100)
    plt.close(fig)
    with_traffic = [d for d in dirs if (d / TRAFFIC_FILE).is_file()]
    if with_traffic:
        written.append(plot_bytes_vs_kappa([traffic_report(d) for d in with_traffic], out / BYTES))
    return written
