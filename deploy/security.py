"""Enforced communication limits: the router's access control, generated from the agent
graph and κ, and per-process credentials (usrpwd, or mTLS certificates whose common names
are the subjects). Pure: it writes Zenoh config fragments (``{json5 path: value}``), it
never opens a session.

Default deny. Node i may declare subscribers only on its N_i^κ state keys, the peer keys
of its κ-hop neighbours, the consensus keys of its graph neighbours (a preset that mixes
over the communication graph), its token key and the control keys it obeys, and put only
on its action, peer and consensus keys, the other agents' and the coordinator's token
keys (its successor changes with the order) and its report; the simulator may put only
on state keys and its report. The coordinator is the router's own session, which access
control does not filter.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from bus.integrity import Keyring, new_secret
from bus.keys import COORDINATOR, SIMULATOR, KeySpace, ProcessId

MODES = ("off", "usrpwd", "mtls")
CA = "ca"
ROUTER = "router"
DICTIONARY = "users.txt"


def process_names(n_agents: int) -> list[str]:
    """The processes that connect to the router: the simulator and one node per agent."""
    return [p.name for p in ProcessId.everyone(n_agents)]


@dataclass(frozen=True)
class Grants:
    """What one process may do at the router, as key lists per message kind and flow."""

    subscribe: list[str]  # declare_subscriber, ingress (and the puts it receives, egress)
    publish: list[str]  # put, ingress
    alive: str  # its liveliness token


Links = list[tuple[int, ...]] | tuple[tuple[int, ...], ...] | None


def grants(keys: KeySpace, hoods: list[tuple[int, ...]], links: Links = None) -> dict[str, Grants]:
    """``links``: each agent's closed neighbourhood on the communication graph, when the
    preset sends consensus messages (safe-dec-pg), else None."""
    n = len(hoods)
    ctl = [keys.ctl("stop"), keys.ctl("rewind")]
    out = {
        SIMULATOR: Grants(
            subscribe=[keys.action(i) for i in range(n)] + ctl + [keys.ctl("start")],
            publish=[keys.state(i) for i in range(n)] + [keys.report(SIMULATOR)],
            alive=keys.alive(SIMULATOR, 0),
        )
    }
    for i, hood in enumerate(hoods):
        tokens = [keys.token(j) for j in range(n) if j != i] + [keys.token(COORDINATOR)]
        peers = [keys.peer(j) for j in hood if j != i]
        mixing = [keys.consensus(j) for j in (links[i] if links else ()) if j != i]
        own_mixing = [keys.consensus(i)] if links else []
        out[f"node_{i}"] = Grants(
            subscribe=[keys.state(j) for j in hood] + peers + mixing + [keys.token(i)] + ctl,
            publish=[keys.action(i), keys.peer(i), *own_mixing, *tokens, keys.report(i)],
            alive=keys.alive("node", i),
        )
    return out


def keyrings(
    keys: KeySpace, hoods: list[tuple[int, ...]], links: Links = None
) -> dict[str, Keyring]:
    """Every process's pairwise message keys (bus/integrity.py), the coordinator's
    included, by process name (``node_3``, ``sim``, ``coordinator``), from a fresh secret
    that is not kept: each keyring holds the keys of its own pairs, and per key it puts on,
    the processes that subscribe to that key (the grants above)."""
    n = len(hoods)
    header_name = {p.name: str(p) for p in ProcessId.everyone(n)}  # node_3 -> node/3
    header_name[COORDINATOR] = COORDINATOR
    puts = {name: g.publish for name, g in grants(keys, hoods, links).items()}
    puts[COORDINATOR] = [keys.token(i) for i in range(n)] + [
        keys.ctl(c) for c in ("start", "stop", "rewind")
    ]
    receivers: dict[str, list[str]] = {}
    for name, g in grants(keys, hoods, links).items():
        for key in g.subscribe:
            receivers.setdefault(key, []).append(header_name[name])
    # the router's own session: the reports and the coordinator's token
    for key in [keys.report(SIMULATOR), keys.token(COORDINATOR), *map(keys.report, range(n))]:
        receivers.setdefault(key, []).append(COORDINATOR)
    master, everyone = new_secret(), list(header_name.values())
    return {
        name: Keyring.pairwise(
            header_name[name], master, everyone, {k: receivers.get(k, []) for k in puts[name]}
        )
        for name in header_name
    }


def write_keyrings(
    directory: Path, keys: KeySpace, hoods: list[tuple[int, ...]], links: Links = None
) -> Keyring:
    """``<name>.keyring.json`` per process (readable by its owner only); returns the
    coordinator's keyring."""
    directory.mkdir(parents=True, exist_ok=True)
    rings = keyrings(keys, hoods, links)
    for name, ring in rings.items():
        if name != COORDINATOR:
            write_private(directory / keyring_file(name), ring.to_json())
    return rings[COORDINATOR]


def keyring_file(name: str) -> str:
    return f"{name}.keyring.json"


def access_control(
    keys: KeySpace, hoods: list[tuple[int, ...]], subjects: dict[str, dict], links: Links = None
) -> dict:
    """The router's ``access_control`` block. ``subjects`` maps each process name to its
    Zenoh subject fields, e.g. ``{"usernames": ["node_0-run"]}``."""
    rules, policies = [], []
    queries = [keys.ctl("config"), keys.ctl("position")]
    shared = [
        _rule("any-query", ["ingress"], ["query"], queries),
        _rule("any-reply", ["egress"], ["reply"], queries),
        # declarations the router forwards are routing metadata, not data
        _rule(
            "any-declarations",
            ["egress"],
            ["declare_subscriber", "declare_queryable"],
            [f"{keys.prefix}/**"],
        ),
    ]
    rules += shared
    for name, g in grants(keys, hoods, links).items():
        own = [
            _rule(f"{name}-subscribe", ["ingress"], ["declare_subscriber"], g.subscribe),
            _rule(f"{name}-receive", ["egress"], ["put"], g.subscribe),
            _rule(f"{name}-publish", ["ingress"], ["put"], g.publish),
            _rule(f"{name}-alive", ["ingress"], ["liveliness_token"], [g.alive]),
        ]
        rules += own
        policies.append({"rules": [r["id"] for r in shared + own], "subjects": [f"{name}-subject"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": f"{name}-subject", **subjects[name]} for name in subjects],
        "policies": policies,
    }


def _rule(rule_id: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": key_exprs,
    }


# ------------------------------------------------------------------ credentials


def write_usrpwd(directory: Path, names: list[str], run: str) -> dict[str, dict]:
    """A fresh user and password per process: the router's dictionary file and one client
    fragment per process (both readable by their owner only). Returns the ACL subjects."""
    directory.mkdir(parents=True, exist_ok=True)
    users = {name: (f"{name}-{run}", secrets.token_urlsafe(24)) for name in names}
    write_private(directory / DICTIONARY, "".join(f"{u}:{p}\n" for u, p in users.values()))
    for name, (user, password) in users.items():
        fragment = {"transport/auth/usrpwd": {"user": user, "password": password}}
        write_private(directory / f"{name}.json", json.dumps(fragment, indent=2))
    return {name: {"usernames": [user]} for name, (user, _) in users.items()}


def usrpwd_router(directory: Path) -> dict:
    return {"transport/auth/usrpwd": {"dictionary_file": str(directory / DICTIONARY)}}


def write_certificates(
    directory: Path,
    names: list[str],
    hosts: list[str],
    days: int = 30,
    ca: tuple[Path, Path] | None = None,
) -> dict[str, dict]:
    """A certificate authority (or ``ca``: the certificate and key files of one of your
    own, whose key is then not copied), a server certificate for the router (valid for
    ``hosts``) and a client certificate per process whose common name is its subject; one
    client fragment per process. Returns the ACL subjects."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    directory.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)

    def issue(common_name: str, issuer_key, issuer_name, key, ca: bool = False, sans=()):
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
        builder = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(issuer_name or subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
        )
        if sans:
            builder = builder.add_extension(x509.SubjectAlternativeName(list(sans)), False)
        return builder.sign(issuer_key, hashes.SHA256())

    def save(stem: str, key, cert) -> None:
        write_private(
            directory / f"{stem}.key",
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            ).decode(),
        )
        (directory / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))

    if ca is None:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_cert = issue("safehop-ca", ca_key, None, ca_key, ca=True)
        save(CA, ca_key, ca_cert)
    else:
        ca_cert = x509.load_pem_x509_certificate(Path(ca[0]).read_bytes())
        ca_key = serialization.load_pem_private_key(Path(ca[1]).read_bytes(), password=None)
        (directory / f"{CA}.pem").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    router_key = ec.generate_private_key(ec.SECP256R1())
    save(
        ROUTER,
        router_key,
        issue(ROUTER, ca_key, ca_cert.subject, router_key, sans=[_san(h) for h in hosts]),
    )
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        save(name, key, issue(name, ca_key, ca_cert.subject, key))
        tls = {
            "root_ca_certificate": str(directory / f"{CA}.pem"),
            "connect_private_key": str(directory / f"{name}.key"),
            "connect_certificate": str(directory / f"{name}.pem"),
            "enable_mtls": True,
        }
        write_private(directory / f"{name}.json", json.dumps({"transport/link/tls": tls}, indent=2))
    return {name: {"cert_common_names": [name]} for name in names}


def mtls_router(directory: Path) -> dict:
    return {
        "transport/link/tls": {
            "root_ca_certificate": str(directory / f"{CA}.pem"),
            "listen_private_key": str(directory / f"{ROUTER}.key"),
            "listen_certificate": str(directory / f"{ROUTER}.pem"),
            "enable_mtls": True,
        }
    }


def tls_endpoint(endpoint: str) -> str:
    """``tcp/HOST:PORT`` as the TLS endpoint on the same address."""
    proto, sep, address = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise ValueError(f"endpoint {endpoint!r}: write tcp/HOST:PORT")
    return f"tls/{address}"


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def secure_router(
    directory: Path,
    kind: str,
    keys: KeySpace,
    hoods: list[tuple[int, ...]],
    endpoint: str,
    links: Links = None,
) -> tuple[dict, str]:
    """Credentials of ``kind`` ("usrpwd" or "mtls") for every process of a run and the
    router's Zenoh config fragment with its access control; returns the fragment (also
    kept in ``directory``/router.json for reference) and the router's endpoint."""
    names = process_names(len(hoods))
    if kind == "usrpwd":
        subjects = write_usrpwd(directory, names, keys.run)
        router = usrpwd_router(directory)
    else:
        host = endpoint.partition("/")[2].rsplit(":", 1)[0]
        subjects = write_certificates(directory, names, sorted({host, "localhost", "127.0.0.1"}))
        router = mtls_router(directory)
        endpoint = tls_endpoint(endpoint)
    fragment = {**router, "access_control": access_control(keys, hoods, subjects, links)}
    (directory / "router.json").write_text(json.dumps(fragment, indent=2))
    return fragment, endpoint


def credentials_args(directory: Path, name: str) -> list[str]:
    """The flags that hand process ``name`` its credentials and keyring."""
    return [
        "--credentials",
        str(directory / f"{name}.json"),
        "--keyring",
        str(directory / keyring_file(name)),
    ]


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to a file only its owner can read."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def load_fragment(path: str | Path) -> dict:
    """A process's Zenoh config fragment, with a clear error when it is unusable."""
    try:
        fragment = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read the credentials file {path}: {err}") from None
    if not isinstance(fragment, dict):
        raise ValueError(f"the credentials file {path} must hold a JSON object")
    return fragment
