"""The ``safehop deploy`` and ``safehop netns`` commands: security material, multi-host
files and network namespaces for clusters assembled by hand (docs/deploy.md)."""

from __future__ import annotations

import argparse
import json

from coordinator.config import ConfigError
from coordinator.presets import PRESETS
from node.rules.registry import RULES
from simulator.graph import GRAPH_KINDS, make_graph
from simulator.tasks import make_task


def add_deploy_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``deploy`` and ``netns`` on the ``safehop`` parser."""
    p = sub.add_parser(
        "deploy", help="configs, units and credentials for a cluster on several hosts"
    )
    p.add_argument(
        "what",
        choices=("generate", "certs", "usrpwd"),
        help="generate: everything for a placement on hosts (--hosts FILE); certs / usrpwd: "
        "mTLS certificates or passwords and the access control only",
    )
    p.add_argument("out", help="directory to write them to")
    p.add_argument("--hosts", metavar="FILE", help="generate: the placement (TOML)")
    p.add_argument("--task")
    p.add_argument("--kappa", type=int, default=1)
    p.add_argument("--graph", choices=GRAPH_KINDS, default="body")
    p.add_argument("--run", help="the run id the access control is for")
    p.add_argument(
        "--router-hosts",
        default="localhost,127.0.0.1",
        help="certs: the router's names and addresses, a,b",
    )
    p.add_argument("--days", type=int, default=30, help="certificate validity")
    p.set_defaults(func=_cmd_deploy)
    p = sub.add_parser("netns", help="network namespaces with impaired links (root)")
    p.add_argument("action", choices=("up", "down"))
    p.add_argument("--task", required=True)
    p.add_argument("--prefix", default="sh")
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--loss-pct", type=float, default=0.0)
    p.add_argument("--rate-mbit", type=float)
    p.set_defaults(func=_cmd_netns)


def _cmd_deploy(args: argparse.Namespace) -> int:
    """Security material for a cluster assembled by hand or across hosts."""
    from pathlib import Path

    from bus.keys import KeySpace
    from deploy import security

    if args.what == "generate":
        return _deploy_generate(args)
    if not (args.task and args.run):
        raise ConfigError(f"safehop deploy {args.what} needs --task and --run")
    task = make_task(args.task)
    names = security.process_names(task.n_agents)
    out = Path(args.out)
    if args.what == "certs":
        hosts = [h for h in args.router_hosts.split(",") if h]
        subjects = security.write_certificates(out, names, hosts, days=args.days)
        router = security.mtls_router(out)
    else:
        subjects = security.write_usrpwd(out, names, args.run)
        router = security.usrpwd_router(out)
    hoods = make_graph(task, args.graph).neighbourhoods(args.kappa)
    router["access_control"] = security.access_control(KeySpace(args.run), hoods, subjects)
    (out / "router.json").write_text(json.dumps(router, indent=2))
    print(
        f"wrote {out}/router.json (the router's credentials check and access control for "
        f"run {args.run}, kappa {args.kappa}) and one NAME.json per process "
        f"({', '.join(names)}): pass it as --credentials"
    )
    return 0


def _deploy_generate(args: argparse.Namespace) -> int:
    from deploy.generate import GUIDE, DeployError, generate, read_hosts

    if not args.hosts:
        raise ConfigError("safehop deploy generate needs --hosts FILE (see docs/deploy.md)")
    try:
        place = read_hosts(args.hosts)
        task = make_task(place.task)
        graph = make_graph(task, place.graph)
        preset = PRESETS.get(place.config.get("preset", ""))
        mixes = preset is not None and RULES[preset.update].phases_on("consensus")
        links = graph.neighbourhoods(1) if mixes else None
        files = generate(place, args.out, graph.neighbourhoods(place.kappa), links)
    except DeployError as err:
        raise ConfigError(str(err)) from None
    print(f"wrote {len(files)} files under {args.out} (see {args.out}/PLACEMENT.txt, {GUIDE})")
    return 0


def _cmd_netns(args: argparse.Namespace) -> int:
    from deploy import netns

    names = netns.members(make_task(args.task).n_agents)
    if args.action == "down":
        netns.down(args.prefix, names)
        print(f"removed the namespaces {args.prefix}r, {args.prefix}sim, {args.prefix}n0, ...")
        return 0
    reason = netns.unavailable()
    if reason:
        raise ConfigError(reason)
    impairment = netns.Impairment(
        args.delay_ms, args.loss_pct, args.rate_mbit, use_netem=netns.netem_missing() is None
    )
    try:
        ip = netns.up(args.prefix, names, impairment)
    except netns.NetnsError as err:
        netns.down(args.prefix, names)
        raise ConfigError(str(err)) from None
    print(
        f"router namespace {args.prefix}r at {ip}; links: "
        f"{'; '.join(impairment.applied) or 'unimpaired'}\nrun: ip netns exec {args.prefix}r "
        f"safehop train --endpoint tcp/{ip}:7447 --set netns='\"{args.prefix}\"' --task {args.task}"
    )
    return 0
