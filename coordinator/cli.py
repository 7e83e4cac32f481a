"""The ``safehop`` command line."""

from __future__ import annotations

import argparse
import json
import sys

from rich.console import Console
from rich.table import Table

from simulator.graph import GRAPH_KINDS, make_graph
from simulator.tasks import TaskError, make_task


def _cmd_tasks(args: argparse.Namespace) -> int:
    from simulator.catalog import all_task_info

    infos = all_task_info()
    if args.json:
        print(json.dumps(infos, indent=2))
        return 0
    table = Table(title="safehop tasks (ManyAgent Ant takes any NxM)")
    for col in ("task", "agents", "state dims", "action dims", "dt", "diam", "cost"):
        table.add_column(col, overflow="fold")
    for info in infos:
        table.add_row(
            info["name"],
            str(info["agents"]),
            _compact(info["state_dims"]),
            _compact(info["action_dims"]),
            str(info["dt"]),
            str(info["diameter"]),
            info["cost"],
        )
    Console(width=160).print(table)
    return 0


def _compact(values: list[int]) -> str:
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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except TaskError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
