"""Entry point of the simulator and node processes: connect to the coordinator, fetch the
run's config from it, and run the role. Works the same on this host or another."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from bus.control import START, Position
from bus.integrity import KEY_BYTES, Keyring
from bus.keys import KeySpace, sender
from bus.session import Bus, endpoint_of
from coordinator.cluster import die_with_parent
from coordinator.config import config_from_toml
from deploy.security import load_fragment
from simulator.tasks import make_task

CONFIG_FETCH_TIMEOUT_S = 60.0


def _terminate(signum, frame):  # turn SIGTERM into a normal exit so sessions close
    raise SystemExit(f"terminated by signal {signum}")


def run_process(args: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, _terminate)
    die_with_parent()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    keys = KeySpace(args.run)
    name = "simulator" if args.role == "sim" else f"node {args.agent}"
    try:
        who = sender("sim") if args.role == "sim" else sender("node", args.agent)
        extra = load_fragment(args.credentials) if args.credentials else None
        if args.zenoh_config:
            args.connect = args.connect or endpoint_of(args.zenoh_config, "client")
        elif not args.connect:
            raise ValueError("give --connect tcp/HOST:PORT (or a --zenoh-config file)")
        ring = Keyring.load(args.keyring, who) if args.keyring else None
        with Bus(
            keys,
            "client",
            args.connect,
            sender=who,
            extra=extra,
            config_file=args.zenoh_config,
            keyring=ring,
        ) as bus:
            cfg = config_from_toml(
                bus.fetch(keys.ctl("config"), CONFIG_FETCH_TIMEOUT_S).decode(),
                where=f"config of run {args.run}",
            )
            if ring is None:
                bus.keyring = Keyring.plain(who, _run_key(bus, keys, cfg))
            topology = cfg.topology()
            bus.guard.limits = cfg.message_limits(keys, topology)
            position = Position.from_bytes(bus.fetch(keys.ctl("position"), CONFIG_FETCH_TIMEOUT_S))
            where = "" if position == START else f", resuming after iteration {position.iteration}"
            print(
                f"{name}: run {args.run}, task {cfg.task}, connected to {args.connect}{where}",
                flush=True,
            )
            save_dir = Path(args.save_dir) if args.save_dir else None
            if args.role == "sim":
                from simulator.process import run_simulator

                run_simulator(bus, cfg, cfg.startup_timeout_s, save_dir, position)
            else:
                _node(bus, cfg, topology, args, save_dir, position)
    except (TimeoutError, ConnectionError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        return 1
    print(f"{name}: finished", flush=True)
    return 0


def _run_key(bus: Bus, keys: KeySpace, cfg) -> bytes:
    if cfg.secure != "off":
        raise ValueError(
            f"run {keys.run} is secure: give this process its --keyring "
            "(RUN_DIR/secure/NAME.keyring.json)"
        )
    key = bus.fetch(keys.ctl("key"), CONFIG_FETCH_TIMEOUT_S)
    if len(key) != KEY_BYTES:
        raise ValueError(f"the coordinator's run key has {len(key)} bytes, not {KEY_BYTES}")
    return key


def _node(bus: Bus, cfg, topology, args: argparse.Namespace, save_dir: Path | None, position):
    from node.process import run_node

    task = make_task(cfg.task)
    if not 0 <= args.agent < task.n_agents:
        raise ValueError(f"--agent {args.agent}: {task.name} has agents 0..{task.n_agents - 1}")
    run_node(bus, args.agent, cfg, topology, save_dir, position)
