"""Entry point of the simulator and node processes: connect to the coordinator, fetch the
run's config from it, and run the role. Works the same on this host or another."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

from bus.control import START, Position
from bus.integrity import KEY_BYTES, Keyring
from bus.keys import KeySpace, sender
from bus.session import Bus, endpoint_of
from coordinator.cluster import die_with_parent
from coordinator.config import config_from_toml
from coordinator.dirs import writable_dir
from deploy.security import load_fragment
from simulator.tasks import make_task

CONFIG_FETCH_TIMEOUT_S = 60.0
_CONNECTING = threading.Lock()
# a run's topology and message limits, made once per process: the agents of a host share
# them (at 1,000 agents the pair is ~12 MB, per agent otherwise)
_SHARED: dict[tuple[str, str], tuple] = {}
_SHARED_LOCK = threading.Lock()


def _terminate(signum, frame):  # turn SIGTERM into a normal exit so sessions close
    raise SystemExit(f"terminated by signal {signum}")


def run_process(args: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, _terminate)
    die_with_parent()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.role == "sim":
        return _serve(args, None)
    try:
        agents = parse_agents(args.agent)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        return 2
    return _serve(args, agents[0], tuple(agents)) if len(agents) == 1 else _host(args, agents)


def parse_agents(spec: str) -> list[int]:
    """``--agent``: one agent (3), a range (0-7) or a list (0,2,5)."""
    agents: list[int] = []
    try:
        for part in str(spec).split(","):
            first, dash, last = part.partition("-")
            agents += range(int(first), int(last if dash else first) + 1)
    except ValueError:
        raise ValueError(
            f"--agent {spec!r}: write an agent (3), a range (0-7) or a list (0,2,5)"
        ) from None
    if not agents or len(set(agents)) != len(agents) or min(agents) < 0:
        raise ValueError(f"--agent {spec!r}: name each agent once, none negative")
    return agents


def _host(args: argparse.Namespace, agents: list[int]) -> int:
    """Several agents in this process, each in a thread with its own session, identity,
    keys, learner, checkpoint and traffic counters. One that fails takes the process down,
    so that the coordinator sees every agent it hosts lost and restarts it."""
    codes: dict[int, int] = {}

    def one(agent: int) -> None:
        try:
            codes[agent] = _serve(args, agent, tuple(agents))
        except SystemExit:  # stopped by the coordinator
            codes[agent] = 0
        except BaseException:
            traceback.print_exc()
            codes[agent] = 1
        if codes[agent]:
            sys.stdout.flush()
            os._exit(1)

    threads = [threading.Thread(target=one, args=(a,), daemon=True) for a in agents]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return max(codes.values())


def _serve(args: argparse.Namespace, agent: int | None, hosted: tuple[int, ...] = ()) -> int:
    """One agent (or the simulator, ``agent`` None) from connecting to the end of the run;
    ``hosted``: every agent of this process."""
    keys = KeySpace(args.run)
    name = "simulator" if agent is None else f"node {agent}"
    credentials, keyring = (_own(path, agent) for path in (args.credentials, args.keyring))
    try:
        save_dir = writable_dir(args.save_dir, f"{name}'s --save-dir") if args.save_dir else None
        who = sender("sim") if agent is None else sender("node", agent)
        extra = load_fragment(credentials) if credentials else None
        connect = args.connect
        if args.zenoh_config:
            connect = connect or endpoint_of(args.zenoh_config, "client")
        elif not connect:
            raise ValueError("give --connect tcp/HOST:PORT (or a --zenoh-config file)")
        ring = Keyring.load(keyring, who) if keyring else None
        with _CONNECTING:  # the agents of a host shake hands with the router one by one
            bus = Bus(
                keys,
                "client",
                connect,
                sender=who,
                extra=extra,
                config_file=args.zenoh_config,
                keyring=ring,
            )
        with bus:
            text = bus.fetch(keys.ctl("config"), CONFIG_FETCH_TIMEOUT_S).decode()
            cfg = config_from_toml(text, where=f"config of run {args.run}")
            if ring is None:
                bus.keyring = Keyring.plain(who, _run_key(bus, keys, cfg))
            topology, bus.guard.limits = _topology_and_limits(cfg, text, keys)
            position = Position.from_bytes(bus.fetch(keys.ctl("position"), CONFIG_FETCH_TIMEOUT_S))
            where = "" if position == START else f", resuming after iteration {position.iteration}"
            print(
                f"{name}: run {args.run}, task {cfg.task}, connected to {connect}{where}",
                flush=True,
            )
            if agent is None:
                from simulator.process import run_simulator

                run_simulator(bus, cfg, topology, cfg.startup_timeout_s, save_dir, position)
            else:
                _node(bus, cfg, topology, agent, save_dir, position, hosted)
    except (TimeoutError, ConnectionError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr, flush=True)
        return 1
    print(f"{name}: finished", flush=True)
    return 0


def _own(path: str | None, agent: int | None) -> str | None:
    """A credentials or keyring path, with ``{agent}`` filled in for a process that hosts
    several agents (RUN_DIR/secure/node_{agent}.json)."""
    return path.replace("{agent}", str(agent)) if path and agent is not None else path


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


def _topology_and_limits(cfg, text: str, keys: KeySpace) -> tuple:
    """The run's topology and largest message per key, shared by the agents of this
    process that run the same config (both are read-only)."""
    with _SHARED_LOCK:
        if (keys.run, text) not in _SHARED:
            topology = cfg.topology()
            _SHARED[(keys.run, text)] = (topology, cfg.message_limits(keys, topology))
        return _SHARED[(keys.run, text)]


def _node(
    bus: Bus, cfg, topology, agent: int, save_dir: Path | None, position, hosted: tuple[int, ...]
) -> None:
    from node.process import run_node

    task = make_task(cfg.task)
    if not 0 <= agent < task.n_agents:
        raise ValueError(f"--agent {agent}: {task.name} has agents 0..{task.n_agents - 1}")
    run_node(bus, agent, cfg, topology, save_dir, position, hosted or (agent,))
