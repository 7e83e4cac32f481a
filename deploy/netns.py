"""Impaired networks on one machine: the router in its own network namespace behind a
bridge, and every member (the simulator, each node) in a namespace of its own with its
own IP, joined to the bridge by a veth pair. Each link can be impaired: ``tc netem``
delay and loss where the kernel has netem; otherwise a ``tbf`` rate limit and random
packet loss from nftables (CONFIG_NET_SCH_NETEM is not set on every kernel). Needs root
and iproute2 (and nft for the fallback loss).

Names: the router's namespace is ``<prefix>r``; member ``m`` lives in ``<prefix><m>``
(``sim``, ``n0``, ``n1``, ...), as the local cluster's ``netns`` setting expects.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field

SUBNET = "10.77.0"
ROUTER_IP = f"{SUBNET}.1"
BRIDGE = "br0"
LINK = "eth0"  # the member's end of its veth pair
NFT_TABLE = "safehop_impair"


class NetnsError(RuntimeError):
    pass


def members(n_agents: int) -> list[str]:
    return ["sim"] + [f"n{i}" for i in range(n_agents)]


def member_of(child: str) -> str:
    """The local cluster's child name (``sim``, ``node_3``) as a member name (``n3``)."""
    return "sim" if child == "sim" else "n" + child.removeprefix("node_")


def _ip(*args: str, ns: str | None = None) -> str:
    cmd = (["ip", "netns", "exec", ns] if ns else []) + list(args)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise NetnsError(f"`{' '.join(cmd)}` failed: {proc.stderr.strip()}")
    return proc.stdout


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None when they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root (run the tests as root)"
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed (apt install iproute2)"
    probe = f"safehop-probe-{os.getpid()}"
    try:
        _ip("ip", "netns", "add", probe)
    except NetnsError as err:
        return f"cannot create a network namespace: {err}"
    _ip("ip", "netns", "del", probe)
    return None


def netem_missing() -> str | None:
    """Why ``tc netem`` cannot be used here (None when it can)."""
    if shutil.which("tc") is None:
        return "`tc` is not installed (apt install iproute2)"
    probe = f"safehop-netem-{os.getpid()}"
    _ip("ip", "netns", "add", probe)
    try:
        _ip("tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms", ns=probe)
    except NetnsError as err:
        return f"the kernel has no netem qdisc (CONFIG_NET_SCH_NETEM): {err}"
    finally:
        _ip("ip", "netns", "del", probe)
    return None


@dataclass
class Impairment:
    delay_ms: float = 0.0
    loss_pct: float = 0.0
    rate_mbit: float | None = None
    use_netem: bool = True
    applied: list[str] = field(default_factory=list)
    _lossy: set[str] = field(default_factory=set)  # namespaces that already drop packets

    def apply(self, dev: str, ns: str) -> None:
        """On the egress of ``dev`` in ``ns``; loss without netem goes to ns's nftables."""
        if self.use_netem and (self.delay_ms or self.loss_pct):
            args = ["delay", f"{self.delay_ms}ms", "loss", f"{self.loss_pct}%"]
            if self.rate_mbit:
                args += ["rate", f"{self.rate_mbit}mbit"]
            _ip("tc", "qdisc", "add", "dev", dev, "root", "netem", *args, ns=ns)
            self._note(f"netem {' '.join(args)}")
            return
        if self.delay_ms:
            raise NetnsError("a delay needs netem, which this kernel lacks")
        if self.rate_mbit:
            rate = ["rate", f"{self.rate_mbit}mbit", "burst", "32kbit", "latency", "50ms"]
            _ip("tc", "qdisc", "add", "dev", dev, "root", "tbf", *rate, ns=ns)
            self._note(f"tbf {' '.join(rate)}")
        if self.loss_pct and ns not in self._lossy:
            self._lossy.add(ns)
            self._nft_loss(ns)

    def _nft_loss(self, ns: str) -> None:
        if shutil.which("nft") is None:
            raise NetnsError("packet loss without netem needs nft (apt install nftables)")
        per_mille = round(self.loss_pct * 10)
        _ip("nft", "add", "table", "inet", NFT_TABLE, ns=ns)
        chain = f"add chain inet {NFT_TABLE} out {{ type filter hook output priority 0; }}"
        _ip("nft", chain, ns=ns)
        rule = f"add rule inet {NFT_TABLE} out numgen random mod 1000 < {per_mille} counter drop"
        _ip("nft", rule, ns=ns)
        self._note(f"nftables loss {self.loss_pct}% of outgoing packets")

    def _note(self, what: str) -> None:
        if what not in self.applied:
            self.applied.append(what)


def up(prefix: str, names: list[str], impairment: Impairment | None = None) -> str:
    """Make the router's namespace and one per member, wired and impaired; returns the
    router's IP. Tear down with ``down`` (also after a failure half way)."""
    router = f"{prefix}r"
    _ip("ip", "netns", "add", router)
    _ip("ip", "link", "set", "lo", "up", ns=router)
    _ip("ip", "link", "add", BRIDGE, "type", "bridge", ns=router)
    _ip("ip", "addr", "add", f"{ROUTER_IP}/24", "dev", BRIDGE, ns=router)
    _ip("ip", "link", "set", BRIDGE, "up", ns=router)
    for k, name in enumerate(names):
        ns, host_end = f"{prefix}{name}", f"{prefix}v{k}"
        if len(host_end) > 15:
            raise NetnsError(f"prefix {prefix!r} is too long for interface names")
        _ip("ip", "netns", "add", ns)
        _ip("ip", "link", "set", "lo", "up", ns=ns)
        _ip(
            "ip",
            "link",
            "add",
            host_end,
            "type",
            "veth",
            "peer",
            "name",
            LINK,
            "netns",
            ns,
            ns=router,
        )
        _ip("ip", "link", "set", host_end, "master", BRIDGE, "up", ns=router)
        _ip("ip", "addr", "add", f"{SUBNET}.{10 + k}/24", "dev", LINK, ns=ns)
        _ip("ip", "link", "set", LINK, "up", ns=ns)
        if impairment is not None:
            impairment.apply(LINK, ns)  # member -> router
            impairment.apply(host_end, router)  # router -> member
    return ROUTER_IP


def dropped(prefix: str, names: list[str]) -> int:
    """Packets the nftables loss rules have dropped so far, over all namespaces."""
    total = 0
    for ns in [f"{prefix}{name}" for name in names] + [f"{prefix}r"]:
        try:
            rules = _ip("nft", "list", "table", "inet", NFT_TABLE, ns=ns)
        except NetnsError:
            continue
        for line in rules.splitlines():
            if "counter packets" in line:
                total += int(line.split("counter packets")[1].split()[0])
    return total


def down(prefix: str, names: list[str]) -> None:
    """Delete the namespaces (their veths and rules go with them); ignores missing ones."""
    for ns in [f"{prefix}{name}" for name in names] + [f"{prefix}r"]:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def exec_prefix(prefix: str, child: str) -> list[str]:
    """The command prefix that runs local-cluster child ``child`` in its namespace."""
    return ["ip", "netns", "exec", f"{prefix}{member_of(child)}"]
