"""`safehop deploy generate --hosts FILE`: everything a placement of router, simulator and
nodes on real hosts needs — Zenoh configs (TLS and access control where enabled),
credentials, the run's settings, systemd units, a docker-compose file and Kubernetes
manifests. Pure: files only (docs/deploy.md is the guide).

The hosts file (TOML)::

    run = "ant6-k1"                 # run id: the coordinator's run directory is named so
    task = "manyagent_ant_6x1"
    kappa = 1
    secure = "mtls"                 # off | usrpwd | mtls
    port = 7447
    install_dir = "/etc/safehop"    # where this output is copied on every host
    state_dir = "/var/lib/safehop"  # run directory and saved states
    safehop = "safehop"             # the command on the hosts
    image = "safehop:latest"        # container image (compose, Kubernetes)

    [hosts]
    router = "10.0.0.1"
    sim = "10.0.0.2"
    nodes = ["10.0.0.3", "10.0.0.4"]  # node i runs on nodes[i % len(nodes)]

    [config]                        # any run setting (safehop train --set KEY=VALUE)
    steps = 160000
"""

from __future__ import annotations

import json
import shlex
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath

from bus.keys import KeySpace
from bus.session import SESSION_SETTINGS
from deploy import security
from deploy.manifests import CONTAINER_STATE, K8S_ROUTER, compose, kubernetes
from simulator.tasks import TaskError, make_task

GUIDE = "docs/deploy.md"


class DeployError(ValueError):
    pass


@dataclass
class Placement:
    run: str
    task: str
    kappa: int
    router: str
    sim: str
    nodes: list[str]
    secure: str = "mtls"
    port: int = 7447
    graph: str = "body"
    install_dir: str = "/etc/safehop"
    state_dir: str = "/var/lib/safehop"
    safehop: str = "safehop"
    image: str = "safehop:latest"
    ca_cert: str = ""  # mtls: sign with your own certificate authority (both files) ...
    ca_key: str = ""  # ... instead of a new one; its key is read, never copied
    config: dict = field(default_factory=dict)

    @property
    def ca(self) -> tuple[Path, Path] | None:
        return (Path(self.ca_cert), Path(self.ca_key)) if self.ca_cert else None

    def node_host(self, i: int) -> str:
        return self.nodes[i % len(self.nodes)]

    def host_of(self, name: str) -> str:
        if name == "sim":
            return self.sim
        return self.node_host(int(name.removeprefix("node_")))

    @property
    def scheme(self) -> str:
        return "tls" if self.secure == "mtls" else "tcp"


def read_hosts(path: str | Path) -> Placement:
    try:
        raw = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise DeployError(f"hosts file {path}: {err}") from None
    hosts = raw.pop("hosts", None)
    if not isinstance(hosts, dict) or not {"router", "sim", "nodes"} <= set(hosts):
        raise DeployError(f"hosts file {path}: needs a [hosts] table with router, sim, nodes")
    nodes = hosts["nodes"] if isinstance(hosts["nodes"], list) else [hosts["nodes"]]
    missing = [k for k in ("run", "task", "kappa") if k not in raw]
    if missing or not nodes:
        raise DeployError(f"hosts file {path}: give {', '.join(missing) or 'at least one node'}")
    try:
        place = Placement(router=hosts["router"], sim=hosts["sim"], nodes=nodes, **raw)
        KeySpace(place.run)
    except (TypeError, ValueError) as err:
        raise DeployError(f"hosts file {path}: {err}") from None
    if place.secure not in security.MODES:
        raise DeployError(f"hosts file {path}: secure must be one of {security.MODES}")
    for attr in ("ca_cert", "ca_key"):  # relative to the hosts file
        if getattr(place, attr):
            setattr(place, attr, str(Path(path).parent / getattr(place, attr)))
    _check_placement(place, f"hosts file {path}")
    return place


def _check_placement(place: Placement, where: str) -> None:
    """What would make the generated files fail on the hosts, said before any is written."""
    try:
        make_task(place.task)
    except TaskError as err:
        raise DeployError(f"{where}: task: {err}") from None
    twice = sorted({n for n in place.nodes if place.nodes.count(n) > 1})
    if twice:
        raise DeployError(
            f"{where}: nodes lists {', '.join(twice)} more than once; list each host once "
            "(node i runs on nodes[i % len(nodes)], so a host may run several nodes)"
        )
    if bool(place.ca_cert) != bool(place.ca_key):
        raise DeployError(f"{where}: give both ca_cert and ca_key, or neither")
    if place.ca and place.secure != "mtls":
        raise DeployError(f'{where}: ca_cert and ca_key sign certificates: set secure = "mtls"')
    for key, file in (("ca_cert", place.ca_cert), ("ca_key", place.ca_key)):
        if file and not Path(file).is_file():
            what = "certificate" if key == "ca_cert" else "private key"
            raise DeployError(f"{where}: {key} {file} is not a file; give your CA's {what}")


def generate(
    place: Placement,
    out: str | Path,
    hoods: list[tuple[int, ...]],
    links: security.Links = None,
) -> list[Path]:
    """Write everything under ``out``; returns the files written. ``links``: the
    communication graph, for a preset that sends consensus messages (safe-dec-pg)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = KeySpace(place.run)
    names = security.process_names(len(hoods))
    router_extra, clients = _security(place, out, names, keys, hoods, links)
    written = [_write(out / "run.toml", _run_toml(place))]
    for variant, router_at in (("zenoh", place.router), ("k8s-zenoh", K8S_ROUTER)):
        listen = place.router if variant == "zenoh" else "0.0.0.0"
        router = {
            "mode": "router",
            "listen": {"endpoints": [f"{place.scheme}/{listen}:{place.port}"]},
            "scouting": {"multicast": {"enabled": False}},
        }
        router = _nest(router, {**SESSION_SETTINGS, **router_extra})
        written.append(_write(out / variant / "router.json5", router))
        for name in names:
            client = {
                "mode": "client",
                "connect": {
                    "endpoints": [f"{place.scheme}/{router_at}:{place.port}"],
                    "timeout_ms": 30000,
                },
                "scouting": {"multicast": {"enabled": False}},
            }
            cfg = _nest(client, {**SESSION_SETTINGS, **clients.get(name, {})})
            written.append(_write(out / variant / f"{name}.json5", cfg, private=True))
    written += _systemd(place, out, names)
    in_container = commands(replace(place, state_dir=CONTAINER_STATE), len(names) - 1)
    written.append(
        _write(out / "compose" / "docker-compose.yml", compose(place, names, in_container))
    )
    manifest = kubernetes(place, out, names, commands(place, len(names) - 1))
    written.append(_write(out / "k8s" / "safehop.yaml", manifest))
    written.append(_write(out / "PLACEMENT.txt", _placement(place, names)))
    return written


def commands(place: Placement, n_agents: int) -> dict[str, list[str]]:
    """Every process's command line, as its unit runs it."""
    zenoh_dir = "zenoh"
    inst, state = place.install_dir, place.state_dir
    cmd = shlex.split(place.safehop)
    out = {
        "coordinator": cmd
        + ["coordinator", "--run-dir", f"{state}/{place.run}", "--config", f"{inst}/run.toml"]
        + ["--zenoh-config", f"{inst}/{zenoh_dir}/router.json5", "--no-progress"],
        "sim": cmd
        + ["sim", "--run", place.run, "--zenoh-config", f"{inst}/{zenoh_dir}/sim.json5"]
        + ["--save-dir", f"{state}/sim"],
    }
    for i in range(n_agents):
        out[f"node_{i}"] = cmd + [
            "node",
            "--agent",
            str(i),
            "--run",
            place.run,
            "--zenoh-config",
            f"{inst}/{zenoh_dir}/node_{i}.json5",
            "--save-dir",
            f"{state}/nodes",
        ]
    if place.secure != "off":  # every process's message keys (bus/integrity.py)
        for name, cmd_line in out.items():
            cmd_line += ["--keyring", f"{inst}/secrets/{security.keyring_file(name)}"]
    return out


# ------------------------------------------------------------------ security


def _security(place, out: Path, names, keys, hoods, links) -> tuple[dict, dict[str, dict]]:
    """Router settings and each client's settings, as nested dicts, with paths where the
    files will be on the hosts (install_dir)."""
    if place.secure == "off":
        return {}, {}
    secrets = out / "secrets"
    if place.secure == "usrpwd":
        subjects = security.write_usrpwd(secrets, names, place.run)
        router = security.usrpwd_router(secrets)
    else:
        hosts = sorted({place.router, K8S_ROUTER, "localhost", "127.0.0.1"})
        subjects = security.write_certificates(secrets, names, hosts, ca=place.ca)
        router = security.mtls_router(secrets)
    router["access_control"] = security.access_control(keys, hoods, subjects, links)
    coordinator = security.write_keyrings(secrets, keys, hoods, links)
    security.write_private(secrets / security.keyring_file("coordinator"), coordinator.to_json())
    local, remote = str(secrets), f"{place.install_dir}/secrets"

    def relocate(fragment: dict) -> dict:
        return json.loads(json.dumps(fragment).replace(local, remote))

    clients = {}
    for name in names:  # the fragments go into the client configs, with the hosts' paths
        fragment = secrets / f"{name}.json"
        clients[name] = relocate(security.load_fragment(fragment))
        fragment.unlink()
    return relocate(router), clients


def _nest(base: dict, fragment: dict) -> dict:
    """``base`` with each ``a/b/c: value`` of the fragment set at that path."""
    out = json.loads(json.dumps(base))
    for path, value in fragment.items():
        node = out
        *parents, last = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    return out


# ------------------------------------------------------------------ files


def _run_toml(place: Placement) -> str:
    settings = {"task": place.task, "kappa": place.kappa, "graph": place.graph}
    settings.update(place.config)
    settings["transport"] = "zenoh"
    lines = ["# the run's settings; the coordinator serves them to every process"]
    for k, v in _flat(settings):
        lines.append(f"{k} = {json.dumps(v)}")  # JSON scalars and arrays are TOML values
    return "\n".join(lines) + "\n"


def _flat(table: dict, prefix: str = ""):
    """(dotted key, value) pairs of a nested table: {"learner": {"x": 1}} -> learner.x."""
    for k, v in table.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _systemd(place: Placement, out: Path, names: list[str]) -> list[Path]:
    written = []
    cmds = commands(place, len(names) - 1)
    for name in ["coordinator", *names]:
        host = place.router if name == "coordinator" else place.host_of(name)
        after = "network-online.target"
        restart = "no" if name == "coordinator" else "on-failure"
        unit = "\n".join(
            [
                "[Unit]",
                f"Description=safehop {name} of run {place.run} (host {host})",
                f"After={after}",
                f"Wants={after}",
                "",
                "[Service]",
                f"ExecStart={shlex.join(cmds[name])}",
                # a killed process is started again and rejoins (crash recovery)
                f"Restart={restart}",
                "RestartSec=2",
                *_state_directory(place.state_dir),
                "",
                "[Install]",
                "WantedBy=multi-user.target",
                "",
            ]
        )
        written.append(_write(out / "systemd" / f"safehop-{name.replace('_', '-')}.service", unit))
    return written


def _state_directory(state_dir: str) -> list[str]:
    """systemd makes a state directory under /var/lib itself; elsewhere the processes
    make theirs (coordinator/dirs.py)."""
    parts = PurePosixPath(state_dir).parts
    if parts[:3] == ("/", "var", "lib") and len(parts) > 3:
        return [f"StateDirectory={'/'.join(parts[3:])}"]
    return []


def _placement(place: Placement, names: list[str]) -> str:
    lines = [
        f"safehop run {place.run}: {place.task}, kappa {place.kappa}, secure {place.secure}",
        f"copy this directory to {place.install_dir} on every host, then:",
        f"  {place.router}: systemctl start safehop-coordinator",
    ]
    for name in names:
        lines.append(f"  {place.host_of(name)}: systemctl start safehop-{name.replace('_', '-')}")
    if place.secure == "mtls" and place.ca is None:
        lines.append("secrets/ca.key signs certificates: keep it off the hosts")
    lines.append(f"guide: {GUIDE}")
    return "\n".join(lines) + "\n"


def _write(path: Path, content: str | dict, private: bool = False) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = content if isinstance(content, str) else json.dumps(content, indent=2) + "\n"
    if private:
        security.write_private(path, text)
    else:
        path.write_text(text)
    return path
