"""The ``safehop`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tomllib

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from coordinator.cli_deploy import add_deploy_commands
from coordinator.config import ConfigError, load_config
from coordinator.presets import PRESETS, PROFILES
from simulator.graph import GRAPH_KINDS, make_graph
from simulator.tasks import TASK_VERSION, TaskError, make_task


def _cmd_tasks(args: argparse.Namespace) -> int:
    from simulator.catalog import all_task_info

    infos = all_task_info()
    if args.json:
        print(json.dumps(infos, indent=2))
        return 0
    table = Table(
        title=f"safehop tasks, version {TASK_VERSION} (ManyAgent Ant and wireless take any NxM)",
        caption="paper limit: the original baselines' cost limit on the episode cost (the sum "
        "of the per-step costs over an episode), the unit of learner.cost_limit",
    )
    columns = ("task", "agents", "state dims", "actions", "dt", "diam", "cost", "paper limit")
    for col in columns:
        table.add_column(col, overflow="fold")
    for info in infos:
        table.add_row(
            info["name"],
            str(info["agents"]),
            _compact(info["state_dims"]),
            _compact(info["actions"]),
            "slot" if info["dt"] is None else str(info["dt"]),
            str(info["diameter"]),
            info["cost"],
            "-" if info["paper_cost_limit"] is None else f"{info['paper_cost_limit']:g}",
        )
    table.add_row(
        "pz:<module>:<factory>[?k=v&...]",
        "the env's",
        "its observations",
        "Box or Discrete",
        "-",
        "graph=",
        escape('infos[agent]["cost"]'),
        "-",
    )
    Console(width=160).print(table)
    print(
        "pz:...: your own PettingZoo ParallelEnv, e.g. "
        'pz:simulator.pettingzoo_costs:safe_spread?N=3 (docs/tasks.md, "Your own environment")'
    )
    return 0


def _compact(values: list) -> str:
    return f"{values[0]} each" if len(set(values)) == 1 else " ".join(map(str, values))


def _cmd_graph(args: argparse.Namespace) -> int:
    if args.kappa < 0:
        raise SystemExit(f"error: --kappa must be >= 0, got {args.kappa}")
    task = make_task(args.task)
    graph = make_graph(task, args.graph)
    hoods = graph.neighbourhoods(args.kappa)
    report = {
        "task": task.name,
        "graph": args.graph,
        "kappa": args.kappa,
        "diameter": graph.diameter,
        "edges": graph.edges(),
        "neighbourhoods": {str(i): list(h) for i, h in enumerate(hoods)},
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"{task.name}: {task.n_agents} agents, {args.graph} graph, diameter {graph.diameter}, "
        f"kappa {args.kappa}"
    )
    for i, hood in enumerate(hoods):
        print(f"  agent {i:>2}: |N| = {len(hood):>2}  N = {list(hood)}")
    return 0


def _parse_set(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: write KEY=VALUE, e.g. learner.actor_lr=3e-4")
        try:
            out[key.strip()] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = raw
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    from coordinator.runners import resume_run, start_run

    if args.resume:
        given = [
            f"--{k.replace('_', '-')}"
            for k in (
                "config",
                "task",
                "preset",
                "profile",
                "kappa",
                "seed",
                "run_dir",
                "num_envs",
                "rollout_length",
                "secure",
                "transport",
            )
            if getattr(args, k) is not None
        ] + (["--set"] if args.set else [])
        if given:
            raise ConfigError(
                f"--resume continues a run with its saved config; drop "
                f"{', '.join(given)} (only --steps and --endpoint may change)"
            )
        runner = resume_run(args.resume, args.steps, args.endpoint)
    else:
        overrides = {
            "task": args.task,
            "preset": args.preset,
            "profile": args.profile,
            "kappa": args.kappa,
            "seed": args.seed,
            "steps": args.steps,
            "num_envs": args.num_envs,
            "rollout_length": args.rollout_length,
            "transport": args.transport,
            "endpoint": args.endpoint,
            "secure": args.secure,
            **_parse_set(args.set),
        }
        cfg = load_config(args.config, overrides)
        run_dir = args.run_dir or _default_run_dir(cfg)
        runner = start_run(cfg, run_dir)
    print(
        f"run directory: {runner.run_dir.path}  (task {runner.cfg.task}, preset "
        f"{runner.cfg.preset}, kappa {runner.kappa}, {runner.cfg.iterations} iterations)"
    )
    runner.run(progress=not args.no_progress)
    print(
        f"done: metrics in {runner.run_dir.metrics_path}, curves in "
        f"{runner.run_dir.path / 'curves.png'}"
    )
    return 0


def _cmd_coordinator(args: argparse.Namespace) -> int:
    from bus.integrity import Keyring
    from coordinator.rundir import RunDir
    from coordinator.zenoh_runner import ZenohRunner

    overrides = {
        "endpoint": args.endpoint,
        "transport": "zenoh",
        "secure": args.secure,
        **_parse_set(args.set),
    }
    cfg = load_config(args.config, overrides)
    if args.zenoh_config and cfg.secure != "off":
        raise ConfigError(
            "--secure makes its own credentials; a --zenoh-config file brings its own: "
            "give one of the two"
        )
    if args.keyring and cfg.secure != "off":
        raise ConfigError("--secure makes every process's keys; give --secure or --keyring")
    try:
        keyring = Keyring.load(args.keyring, "coordinator") if args.keyring else None
    except ValueError as err:
        raise ConfigError(str(err)) from None
    runner = ZenohRunner(
        cfg, RunDir.create(args.run_dir, cfg), zenoh_config=args.zenoh_config, keyring=keyring
    )
    print(
        f"coordinator for run {runner.keys.run} listening on {runner.endpoint}; start "
        f"`safehop sim` and {runner.task.n_agents} x `safehop node` with --connect "
        f"{runner.endpoint} --run {runner.keys.run}"
        + (
            f" --credentials {runner.secure_dir}/NAME.json --keyring "
            f"{runner.secure_dir}/NAME.keyring.json (NAME: sim, node_0, ...)"
            if cfg.secure != "off"
            else ""
        ),
        flush=True,
    )
    runner.run(progress=not args.no_progress)
    return 0


def _cmd_process(args: argparse.Namespace) -> int:
    from coordinator.process import run_process

    return run_process(args)


def _cmd_eval(args: argparse.Namespace) -> int:
    from coordinator.evaluate import evaluate, format_result

    result = evaluate(
        args.run_dir,
        args.episodes,
        seed=args.seed,
        num_envs=args.num_envs,
        stochastic=args.stochastic,
        video=args.video,
        video_steps=args.video_steps,
    )
    print(json.dumps(result, indent=2) if args.json else format_result(result))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from coordinator.plots import plot_runs

    for path in plot_runs(args.run_dirs, args.out):
        print(f"plot: {path}")
    return 0


def _cmd_traffic(args: argparse.Namespace) -> int:
    from coordinator.traffic import format_report, plot_bytes_vs_kappa, traffic_report

    try:
        reports = [traffic_report(d) for d in args.run_dirs]
    except FileNotFoundError as err:
        raise ConfigError(str(err)) from None
    if args.json:
        print(json.dumps(reports if len(reports) > 1 else reports[0], indent=2))
    else:
        print("\n\n".join(format_report(r) for r in reports))
    if args.plot:
        print(f"plot: {plot_bytes_vs_kappa(reports, args.plot)}", file=sys.stderr)
    return 0 if all(a["matches_model"] for r in reports for a in r["agents"]) else 1


def _default_run_dir(cfg) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"runs/{cfg.task}-{cfg.preset}-s{cfg.seed}-{stamp}"


def _secure_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--secure",
        nargs="?",
        const="usrpwd",
        choices=("usrpwd", "mtls"),
        help="enforce the kappa-hop limits at the router: access control from the graph, "
        "a password per process (usrpwd, the default) or certificates (mtls)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safehop", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("tasks", help="list every task with its agents, dims, dt and cost")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_tasks)
    p = sub.add_parser("graph", help="print every agent's kappa-hop neighbourhood")
    p.add_argument("task")
    p.add_argument("--kappa", type=int, required=True)
    p.add_argument("--graph", choices=GRAPH_KINDS, default="body")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_graph)
    p = sub.add_parser("train", help="train a run (in-process), or --resume one")
    p.add_argument("--config", help="TOML file with run settings")
    p.add_argument("--task")
    p.add_argument("--preset", help=f"one of {', '.join(PRESETS)}")
    p.add_argument(
        "--profile",
        choices=tuple(PROFILES),
        help="learner settings: paper (MACPO's MAPPO-L scripts, λ nearly fixed) or default "
        "(the paper's PPO settings with a Lagrangian that enforces the limit)",
    )
    p.add_argument("--kappa", type=int)
    p.add_argument("--steps", type=int, help="total env steps (multiple of the rollout)")
    p.add_argument("--seed", type=int)
    p.add_argument("--num-envs", type=int)
    p.add_argument("--rollout-length", type=int)
    p.add_argument("--transport", default=None, help="zenoh (default: local cluster) or inproc")
    p.add_argument("--endpoint", help="the coordinator's router endpoint, tcp/HOST:PORT")
    p.add_argument("--run-dir")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR exactly")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any config field, e.g. learner.actor_lr=3e-4 or episode_length=200; "
        "learner.cost_limit (default 25) is on the episode cost, the sum of the per-step "
        "costs over an episode, like the paper limits in `safehop tasks`",
    )
    p.add_argument("--no-progress", action="store_true")
    _secure_argument(p)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser(
        "coordinator",
        help="a coordinator (embedded router) for processes "
        "started by hand with `safehop sim` and `safehop node`",
    )
    p.add_argument("--config", help="TOML file with run settings")
    p.add_argument("--run-dir", required=True)
    p.add_argument("--endpoint", help="listen on tcp/HOST:PORT (default tcp/127.0.0.1:7447)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="the router's whole Zenoh config (from `safehop deploy generate`: listen "
        "endpoint, TLS, access control)",
    )
    p.add_argument(
        "--keyring",
        metavar="FILE",
        help="the coordinator's message keys (from `safehop deploy generate` with secure "
        "on); without it the coordinator makes a run key and serves it",
    )
    _secure_argument(p)
    p.set_defaults(func=_cmd_coordinator)
    p = sub.add_parser("eval", help="the trained decentralised policies on fresh episodes")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--num-envs", type=int, default=8, help="copies stepped together")
    p.add_argument("--stochastic", action="store_true", help="sample instead of the mean")
    p.add_argument("--video", metavar="OUT.mp4", help="render copy 0 offscreen (MUJOCO_GL)")
    p.add_argument("--video-steps", type=int, default=500)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_eval)
    p = sub.add_parser("plot", help="overlay runs' reward and cost curves, bytes against kappa")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument("--out", default=".", help="directory for the PNGs")
    p.set_defaults(func=_cmd_plot)
    add_deploy_commands(sub)
    p = sub.add_parser("traffic", help="measured traffic per agent against the model")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="PNG", help="bytes per agent per step against kappa")
    p.set_defaults(func=_cmd_traffic)
    for name, helptext in (("sim", "the simulator process"), ("node", "one learner process")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--connect", help="the coordinator, tcp/HOST:PORT")
        p.add_argument("--run", required=True, help="the run id (the run directory's name)")
        if name == "node":
            p.add_argument(
                "--agent",
                required=True,
                help="the agent: 3; or several in this process, 0-7 or 0,2,5 (each in its "
                "own thread and session; give --credentials and --keyring with {agent})",
            )
        p.add_argument(
            "--save-dir",
            help="keep this process's state of every iteration here (a restarted process "
            "resumes from it: give it the same directory)",
        )
        p.add_argument(
            "--credentials",
            metavar="FILE",
            help="this process's credentials for a secure run (RUN_DIR/secure/NAME.json)",
        )
        p.add_argument(
            "--keyring",
            metavar="FILE",
            help="this process's message keys for a secure run "
            "(RUN_DIR/secure/NAME.keyring.json); without it the process asks the "
            "coordinator for the run key",
        )
        p.add_argument(
            "--zenoh-config",
            metavar="FILE",
            help="a whole Zenoh client config (from `safehop deploy generate`); its "
            "connect endpoint is used unless --connect is given",
        )
        p.set_defaults(func=_cmd_process, role=name)
    return parser


PROCESS_COMMANDS = ("train", "coordinator", "sim", "node")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    code = _run(args)
    if args.command in PROCESS_COMMANDS and argv is None:
        # Zenoh's callback threads can outlive a closed session when its peer is already
        # gone, and would hold the interpreter in threading._shutdown: all output is
        # written and every session closed by now, so leave without waiting for them.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _run(args: argparse.Namespace) -> int:
    try:
        return args.func(args)
    except (TaskError, ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (TimeoutError, ConnectionError, RuntimeError) as err:  # a cluster that failed
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: every process of the run was stopped", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
