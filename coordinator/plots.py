"""`safehop plot`: several runs side by side (e.g. a κ sweep): their reward and cost
curves overlaid, and the bytes each agent receives per step against κ."""

from __future__ import annotations

from pathlib import Path

from coordinator.config import ConfigError
from coordinator.rundir import (
    CONFIG_FILE,
    RunDir,
    episode_curve,
    load_run_config,
    rows_per_episode,
)
from coordinator.traffic import TRAFFIC_FILE, plot_bytes_vs_kappa, traffic_report
from simulator.tasks import make_task

CURVES = "runs_curves.png"
BYTES = "bytes_vs_kappa.png"
LINE_STYLES = ("-", "--", ":", "-.")


def run_setting(run_dir: Path) -> tuple[str, int]:
    """What a run is, without its seed, and its seed."""
    cfg, _ = load_run_config(run_dir)
    profile = "" if cfg.profile == "default" else f" ({cfg.profile} profile)"
    return f"{cfg.task} {cfg.preset} κ={cfg.topology().kappa}{profile}", cfg.seed


def episode_window(run_dir: Path) -> int:
    cfg, _ = load_run_config(run_dir)
    episode_length = cfg.resolved_episode_length(make_task(cfg.task).episode_length)
    return rows_per_episode(episode_length, cfg.rollout_length)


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
    # where the tasks have positions, a third panel: how far the walk gets per episode
    located = all("episode_end_x" in (RunDir(d).read_metrics() or [{}])[0] for d in dirs)
    fig, axes = plt.subplots(1, 3 if located else 2, figsize=(19 if located else 13, 4.5))
    ax_r, ax_c = axes[:2]
    # one colour per setting, one line style per seed
    settings = [run_setting(d) for d in dirs]
    colours = {name: f"C{k % 10}" for k, name in enumerate(dict.fromkeys(n for n, _ in settings))}
    seeds = sorted({seed for _, seed in settings})
    for d, (name, seed) in zip(dirs, settings):
        rows = RunDir(d).read_metrics()
        window = episode_window(d)
        style = {
            "color": colours[name],
            "linestyle": LINE_STYLES[seeds.index(seed) % len(LINE_STYLES)],
            "marker": "o",
            "markersize": 3,
            "label": f"{name} seed {seed}",
        }
        for ax, col in ((ax_r, "episode_reward"), (ax_c, "episode_cost_mean")):
            ax.plot(*episode_curve(rows, col, window), **style)
        if located:
            axes[2].plot(*episode_curve(rows, "episode_end_x", window), **style)
    for limit in sorted({load_run_config(d)[0].learner.cost_limit for d in dirs}):
        ax_c.axhline(
            limit, color="black", linestyle=":", linewidth=1, label=f"cost limit {limit:g}"
        )
    ax_r.set(title="episode reward (each copy's latest)", xlabel="env steps")
    ax_c.set(title="episode cost (mean over agents)", xlabel="env steps")
    if located:
        axes[2].set(title="torso_0's x at the episodes' end (m)", xlabel="env steps")
    handles, labels = ax_c.get_legend_handles_labels()
    place = {"loc": "center left", "bbox_to_anchor": (1.02, 0.5)}
    axes[-1].legend(handles, labels, fontsize="small", **place)
    fig.tight_layout()
    written = [out / CURVES]
    fig.savefig(written[0], dpi=100)
    plt.close(fig)
    with_traffic = [d for d in dirs if (d / TRAFFIC_FILE).is_file()]
    if with_traffic:
        written.append(plot_bytes_vs_kappa([traffic_report(d) for d in with_traffic], out / BYTES))
    return written
