"""The paper's experiments at a reduced budget, on the Zenoh cluster, with the numbers the
paper could not give (messages and bytes per agent per step). Resumable: finished runs are
skipped, a run cut short resumes from its checkpoint, and a larger ``--steps`` extends
every run. At the end it writes docs/results/<root>/tables.md and the curves.

    python -m bench.reproduce [--steps 2000000] [--seeds 0 1] [--only kappa presets ...]
                              [--tasks T ...] [--root runs/reproduce] [--report-only]
                              [--transport zenoh|inproc] [--jobs 1]
                              [--eval-episodes 50]

Groups:
- kappa:    Scal-MAPPO-L on manyagent_ant_6x1 with κ = 0, 1, 2, 3 and the diameter (5)
- presets:  scal-mappo-l (κ about half the agents' reach: 1 on 2x3, 2 on 3x2, 3 on 6x1, the
            paper's Figure 1 setting), mappo-l, happo, ippo on manyagent_ant_2x3, 3x2, 6x1
- velocity: mappo-l on ant_2x4_velocity (SafePO's published setting)
- profiles: mappo-l on manyagent_ant_6x1 with the paper profile next to the default one
- wireless: Scal-MAPPO-L with κ = 0, 1, 2, MAPPO-L, primal-dual-ac (κ = 1) on its
            general-utility constraint and on the cumulative cost, and safe-dec-pg (on the
            cumulative cost), on wireless_5x5 (25 users); the PPO presets with 96-step
            rollouts (8 episodes), so that the budget of the reference's 800 updates
            (153,600 env steps) holds 100 of theirs, and λ's step scaled to match
            (0.14 × 96/1000 = 0.01344 per rollout)

Every run has 16 copies and its preset's or profile's rollout length (1000; primal-dual-ac
and safe-dec-pg 12). ``--transport inproc`` runs the learning without the cluster: the
numbers are the same bit for bit (tests/test_cluster.py), only the traffic columns are
empty. ``--jobs`` runs that many at once (each wants a core; the cluster's 8 processes want more).
Each row gives the final 10% of training and each final policy's deterministic evaluation
(``safehop eval``: the mean action, ``--eval-episodes`` episodes, 0 to skip it), as means
over the seeds with bootstrap 95% intervals, and the runs over the limit (``bench.seeds``).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bench.seeds import EVAL_EPISODES, FINAL_FRACTION, final, seed_row, setting_summary
from coordinator.cluster import free_endpoint
from coordinator.config import load_config
from coordinator.plots import plot_runs
from coordinator.presets import PRESETS
from coordinator.rundir import RunDir, episode_mean, load_run_config
from coordinator.runners import resume_run, start_run
from coordinator.traffic import TRAFFIC_FILE, traffic_report

SETTINGS = {"num_envs": 16}  # the rollout length is the preset's or the profile's
WIRELESS_PPO_ROLLOUT = 96  # 8 twelve-step episodes per copy, where the profile has 1000
# λ's Adam step, 0.14 per 1000-step rollout scaled to the same step per env step: at 0.14
# per 96-step rollout λ swung the cost between 2 and 8 (docs/ablations.md, row W1). The rule is
# pinned to Adam, the rule these rows ran with, as the default profile's pid integral
# steps once per update and would rise 10x faster per env step at this rollout length.
WIRELESS_PPO_LAMBDA = {
    "learner.lagrange.rule": "adam",
    "learner.lagrange.lr": 0.14 * WIRELESS_PPO_ROLLOUT / 1000,
}
# Scal-MAPPO-L's κ in the presets group: about half of each body's reach
PRESET_KAPPA = {"manyagent_ant_2x3": 1, "manyagent_ant_3x2": 2, "manyagent_ant_6x1": 3}
# the analysis is by hand in docs/results.md; the generated tables and curves of each root
# go to docs/results/<root's name>/, so that the roots of different runs do not overwrite
# each other's
GENERATED = Path("docs/results")
GROUPS = ("kappa", "presets", "velocity", "profiles", "wireless")


@dataclass(frozen=True)
class Experiment:
    group: str
    task: str
    preset: str
    kappa: int | None
    seed: int
    profile: str = "default"

    @property
    def name(self) -> str:
        k = "" if self.kappa is None else f"-k{self.kappa}"
        p = "" if self.profile == "default" else f"-{self.profile}"
        return f"{self.group}-{self.task}-{self.preset}{k}{p}-s{self.seed}"

    @property
    def setting(self) -> str:
        """The experiment without its seed: what the table groups by."""
        k = "" if self.kappa is None else f" κ={self.kappa}"
        p = "" if self.profile == "default" else f" ({self.profile} profile)"
        return f"{self.task} {self.preset}{k}{p}"


def experiments(seeds: list[int], only: list[str]) -> list[Experiment]:
    out = []
    for seed in seeds:
        if "kappa" in only:
            out += [
                Experiment("kappa", "manyagent_ant_6x1", "scal-mappo-l", k, seed)
                for k in (0, 1, 2, 3, 5)
            ]
        if "presets" in only:
            for task in ("manyagent_ant_2x3", "manyagent_ant_3x2", "manyagent_ant_6x1"):
                out.append(Experiment("presets", task, "scal-mappo-l", PRESET_KAPPA[task], seed))
                out += [
                    Experiment("presets", task, p, None, seed) for p in ("mappo-l", "happo", "ippo")
                ]
        if "velocity" in only:
            out.append(Experiment("velocity", "ant_2x4_velocity", "mappo-l", None, seed))
        if "wireless" in only:
            out += [
                Experiment("wireless", "wireless_5x5", "scal-mappo-l", k, seed) for k in (0, 1, 2)
            ]
            out.append(Experiment("wireless", "wireless_5x5", "mappo-l", None, seed))
            out += [
                Experiment("wireless", "wireless_5x5", p, 1, seed)
                for p in ("primal-dual-ac", "primal-dual-ac-cost")
            ]
            out.append(Experiment("wireless", "wireless_5x5", "safe-dec-pg", None, seed))
        if "profiles" in only:
            out += [
                Experiment("profiles", "manyagent_ant_6x1", "mappo-l", None, seed, profile)
                for profile in ("paper", "default")
            ]
    return out


def overrides(exp: Experiment, steps: int, transport: str = "zenoh") -> dict:
    over = {
        **SETTINGS,
        "transport": transport,
        "task": exp.task,
        "preset": exp.preset,
        "profile": exp.profile,
        "seed": exp.seed,
        "steps": steps,
    }
    if exp.kappa is not None:
        over["kappa"] = exp.kappa
    if exp.group == "wireless" and not PRESETS[exp.preset].networked:
        over["rollout_length"] = WIRELESS_PPO_ROLLOUT
        over.update(WIRELESS_PPO_LAMBDA)
    return over


def behaviour(exp: Experiment) -> str:
    """What a run computes: its configuration with the preset's name replaced by what the
    preset fixes (update scheme, Lagrangian, κ). Two experiments with the same behaviour
    are one run under two names, e.g. MAPPO-L and Scal-MAPPO-L at κ = diameter."""
    cfg = load_config(None, overrides(exp, steps=per_iteration(exp)))
    fields = asdict(cfg)
    for name in ("preset", "kappa", "steps", "endpoint", "transport"):
        fields.pop(name)
    fields["scheme"] = cfg.preset_spec.scheme
    fields["kappa"] = cfg.topology().kappa
    fields["learner"] = asdict(cfg.learner_config())
    return json.dumps(fields, sort_keys=True)


def shared_runs(exps: list[Experiment], root: Path | None = None) -> dict[Experiment, Experiment]:
    """Each experiment's run: of the experiments in ``exps`` with the same behaviour, the
    first whose run exists under ``root`` (it may have been made under another name, e.g.
    MAPPO-L's as the κ sweep's κ = 5), else the first."""
    by_behaviour: dict[str, list[Experiment]] = {}
    for exp in exps:
        by_behaviour.setdefault(behaviour(exp), []).append(exp)

    def made(exp: Experiment) -> bool:
        return root is not None and (root / exp.name / "metrics.csv").is_file()

    chosen = {b: next((e for e in same if made(e)), same[0]) for b, same in by_behaviour.items()}
    return {exp: chosen[behaviour(exp)] for exp in exps}


def seeds_done(root: Path) -> set[int]:
    """The seeds of the runs under ``root`` (their names end in -sSEED)."""
    found = (re.search(r"-s(\d+)$", d.name) for d in root.glob("*") if d.is_dir())
    return {int(m.group(1)) for m in found if m}


def per_iteration(exp: Experiment) -> int:
    """Env steps per iteration of an experiment's runs."""
    # a total that every rollout here divides (16 copies x 12, 96, 250 or 1000 steps)
    return load_config(None, overrides(exp, steps=2**20 * 3**5 * 5**6)).steps_per_iteration


def run_one(exp: Experiment, root: Path, steps: int, transport: str = "zenoh") -> Path:
    """Run (or resume, or extend) one experiment to ``steps`` env steps; a run that exists
    keeps the transport it started with."""
    path = root / exp.name
    each = per_iteration(exp)
    steps = max(each, steps // each * each)
    if (path / "checkpoint.pt").is_file():
        done = len(RunDir(path).read_metrics()) * each
        if done >= steps:
            return path
        runner = resume_run(path, steps=steps, endpoint=free_endpoint())
    else:
        if path.exists():  # started but never checkpointed: start over
            for f in sorted(path.rglob("*"), reverse=True):
                f.unlink() if f.is_file() else f.rmdir()
            path.rmdir()
        over = {**overrides(exp, steps, transport), "endpoint": free_endpoint()}
        runner = start_run(load_config(None, over), path)
    print(f"{exp.name}: to {steps} steps", flush=True)
    runner.run(progress=False)
    return path


# ------------------------------------------------------------------ report


def summarise(path: Path, episodes: int = 0) -> dict:
    """One run's final-10% numbers, λ, speed and traffic; with ``episodes`` > 0 also the
    deterministic evaluation of its final policy (``bench.seeds.seed_row``)."""
    rows = RunDir(path).read_metrics()
    last = rows[-max(1, round(FINAL_FRACTION * len(rows))) :]

    wall = sum(float(r["wall_time_s"]) for r in rows)
    lambdas = [float(v) for k, v in rows[-1].items() if k.startswith("lambda.")]
    out = {
        **(seed_row(path, episodes) if episodes > 0 else final(path)),
        "lambda": float(np.mean(lambdas)) if lambdas else math.nan,
        "wall_s": wall,
        "steps_per_s": int(rows[-1]["env_steps"]) / wall,
        "msgs_in_per_agent_step": math.nan,  # in-process runs count no traffic
        "bytes_in_per_agent_step": math.nan,
        "counts_match_model": None,
        "violation": violation(path, last),
    }
    if (path / TRAFFIC_FILE).is_file():
        agents = traffic_report(path)["agents"]
        out["msgs_in_per_agent_step"] = np.mean([a["state_msgs_in_per_step"] for a in agents])
        out["bytes_in_per_agent_step"] = np.mean([a["bytes_in_per_step"] for a in agents])
        out["counts_match_model"] = all(a["matches_model"] for a in agents)
    return out


def violation(path: Path, last: list[dict]) -> float:
    """Σ_i max(0, shortfall_i) over the final iterations: c − g_i on the general-utility
    constraint (primal-dual-ac), else max(0, J_c,i − d) on each agent's cumulative cost."""
    utility = [k for k in last[0] if k.startswith("violation.")]
    cfg, _ = load_run_config(path)
    if utility and cfg.learner.primal_dual.constraint == "utility":
        return float(np.mean([sum(float(r[k]) for k in utility) for r in last]))
    costs = [k for k in last[0] if re.fullmatch(r"episode_cost\.\d+", k)]
    limit = cfg.learner.cost_limit
    return float(sum(max(0.0, episode_mean(last, k) - limit) for k in costs))


def spread(values: list[float], digits: int = 1) -> str:
    vals = [v for v in values if math.isfinite(v)]
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.{digits}f}"
    return f"{np.mean(vals):.{digits}f} ± {np.std(vals):.{digits}f}"


def table(
    exps: list[Experiment],
    root: Path,
    runs: dict[Experiment, Experiment],
    violations: bool = False,
    episodes: int = EVAL_EPISODES,
) -> list[str]:
    """One row per setting: the final-10% reward and cost over its seeds and, with
    ``episodes`` > 0, each final policy's deterministic evaluation, as means with bootstrap
    95% intervals (``bench.seeds``) and the runs over the limit; then λ, speed, traffic."""
    settings: dict[str, list[dict]] = {}
    for exp in exps:
        run = runs[exp]
        if (root / run.name / "metrics.csv").is_file():
            label = exp.setting
            if run.setting != exp.setting:
                label += f" (the run of {run.setting})"
            settings.setdefault(label, []).append(summarise(root / run.name, episodes))
    judged = episodes > 0
    extra = (" eval reward [95%] | eval cost [95%] | eval over d |" if judged else "") + (
        " Σ violation |" if violations else ""
    )
    lines = [
        "| setting | seeds | env steps | final reward [95%] | final cost [95%] | over d |"
        + extra
        + " final λ | wall s | env-steps/s | state msgs in / agent / step "
        "| bytes in / agent / step |",
        "|---|---:|---:|---:|---:|---:|"
        + ("---:|---:|---:|" if judged else "")
        + ("---:|" if violations else "")
        + "---:|---:|---:|---:|---:|",
    ]
    for name, summaries in settings.items():
        steps = sorted({r["steps"] for r in summaries})
        limit = load_run_config(Path(summaries[0]["run_dir"]))[0].learner.cost_limit
        stats = _interval_summary(summaries, limit, judged)
        cells = [
            name,
            str(len(summaries)),
            "/".join(map(str, steps)),
            stats["reward"],
            stats["cost"],
            f"{sum(r['cost'] > limit for r in summaries)} of {len(summaries)}",
        ]
        if judged:
            over = sum(r["eval_cost"] > limit for r in summaries)
            cells += [stats["eval_reward"], stats["eval_cost"], f"{over} of {len(summaries)}"]
        if violations:
            cells.append(spread([r["violation"] for r in summaries], digits=2))
        cells += [
            spread([r["lambda"] for r in summaries], digits=2),
            f"{np.mean([r['wall_s'] for r in summaries]):.0f}",
            f"{np.mean([r['steps_per_s'] for r in summaries]):.0f}",
            f"{np.mean([r['msgs_in_per_agent_step'] for r in summaries]):.2f}",
            f"{np.mean([r['bytes_in_per_agent_step'] for r in summaries]):.0f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _interval_summary(summaries: list[dict], limit: float, judged: bool) -> dict[str, str]:
    """ "mean [lo, hi]" per measure over the seeds (a single seed: its value)."""
    keys = ("reward", "cost", "eval_reward", "eval_cost") if judged else ("reward", "cost")
    if len(summaries) == 1:
        return {k: f"{summaries[0][k]:.1f}" for k in keys}
    rows = [{**r, "limit": limit} for r in summaries]
    if not judged:  # setting_summary reads the evaluation too: stand in the training numbers
        rows = [{**r, "eval_reward": r["reward"], "eval_cost": r["cost"]} for r in rows]
    got = setting_summary(rows)
    return {k: "{:.1f} [{:.1f}, {:.1f}]".format(got[k]["mean"], *got[k]["ci95"]) for k in keys}


def report(
    exps: list[Experiment],
    root: Path,
    runs: dict[Experiment, Experiment],
    figures: Path,
    episodes: int = EVAL_EPISODES,
) -> dict:
    """Curves per group and task (PNG, under ``figures``) and the tables; returns the
    tables."""
    tables = {}
    for group in GROUPS:
        done = [
            e for e in exps if e.group == group and (root / runs[e].name / "metrics.csv").is_file()
        ]
        if not done:
            continue
        for task in sorted({e.task for e in done}):
            dirs = list(dict.fromkeys(root / runs[e].name for e in done if e.task == task))
            plot_runs(dirs, figures / f"{group}-{task}")
        tables[group] = table(done, root, runs, group == "wireless", episodes)
    return tables


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2_000_000, help="env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--only", nargs="+", default=list(GROUPS), choices=GROUPS)
    parser.add_argument("--tasks", nargs="+", help="only the experiments on these tasks")
    parser.add_argument("--root", type=Path, default=Path("runs/reproduce"))
    parser.add_argument("--report-only", action="store_true", help="tables from runs done")
    parser.add_argument("--json", type=Path, help="also write the summaries here")
    parser.add_argument("--transport", choices=("zenoh", "inproc"), default="zenoh")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once")
    parser.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
    args = parser.parse_args()
    # the report covers every seed run so far, not only the seeds of this call
    everything = experiments(sorted(set(args.seeds) | seeds_done(args.root)), GROUPS)
    # over every group, so that --only does not change them
    runs = shared_runs(everything, args.root)
    exps = [e for e in experiments(args.seeds, args.only) if not args.tasks or e.task in args.tasks]
    todo = list(dict.fromkeys(runs[e] for e in exps))
    if not args.report_only:
        spawn = multiprocessing.get_context("spawn")  # no fork of a process that loaded torch
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=spawn) as pool:
            futures = [pool.submit(run_one, e, args.root, args.steps, args.transport) for e in todo]
            for k, (exp, future) in enumerate(zip(todo, futures, strict=True)):
                print(f"[{k + 1}/{len(todo)}] {exp.name}: {future.result()}", flush=True)
    # the tables cover every run done so far, whatever this call ran
    out = GENERATED / args.root.name
    tables = report(everything, args.root, runs, out, args.eval_episodes)
    text = [
        f"# Generated by `python -m bench.reproduce --root {args.root}` (every run done so far)"
    ]
    for group, lines in tables.items():
        text += ["", f"## {group}", "", *lines]
    out.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))
    if args.json:
        args.json.write_text(json.dumps(tables, indent=2))


if __name__ == "__main__":
    main()
