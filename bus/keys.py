"""The key space, the one place key strings are made (docs/design.md):
``safehop/<run>/{state,action,token,report}/<i>``, ``.../ctl/<name>``,
liveliness ``safehop/<run>/alive/<role>/<id>``."""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

ROOT = "safehop"
_RUN = re.compile(r"^[A-Za-z0-9_-]+$")
COORDINATOR = "coordinator"
SIMULATOR = "sim"


def run_id_from(name: str) -> str:
    """A run id usable as a key chunk, from a run directory name."""
    rid = re.sub(r"[^A-Za-z0-9_-]", "-", name).strip("-")
    return rid or "run"


@dataclass(frozen=True)
class KeySpace:
    run: str

    def __post_init__(self):
        if not _RUN.match(self.run):
            raise ValueError(f"run id {self.run!r} must use letters, digits, '_' and '-' only")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run}"

    def state(self, agent: int) -> str:
        return f"{self.prefix}/state/{agent}"

    def action(self, agent: int) -> str:
        return f"{self.prefix}/action/{agent}"

    def token(self, agent: int | str) -> str:
        return f"{self.prefix}/token/{agent}"

    def report(self, who: int | str) -> str:
        return f"{self.prefix}/report/{who}"

    def ctl(self, name: str) -> str:
        return f"{self.prefix}/ctl/{name}"

    def alive(self, role: str, ident: int | str) -> str:
        return f"{self.prefix}/alive/{role}/{ident}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    @property
    def tag(self) -> int:
        """The run id as 32 bits, carried in every message header (bus/schema.py)."""
        return zlib.crc32(self.run.encode())

    def parse(self, key: str) -> tuple[str, str]:
        """(kind, peer) of a key of this run: ``safehop/r/state/3`` -> ("state", "3")."""
        parts = key.split("/")
        if len(parts) < 4 or parts[0] != ROOT or parts[1] != self.run:
            return "other", key
        return parts[2], "/".join(parts[3:])


def sender(role: str, ident: int | str = 0) -> str:
    """A process's name in headers and logs: ``node/3``, ``sim/0``, ``coordinator``."""
    return COORDINATOR if role == COORDINATOR else f"{role}/{ident}"


def legitimate_sender(kind: str, peer: str, name: str) -> bool:
    """Whether process ``name`` publishes on keys of (kind, peer) in a healthy run: the
    simulator the states, node i its action and report, the nodes and the coordinator the
    tokens, the coordinator the control keys."""
    if kind == "state":
        return name == f"{SIMULATOR}/0"
    if kind == "action":
        return name == f"node/{peer}"
    if kind == "report":
        return name == (f"{SIMULATOR}/0" if peer == SIMULATOR else f"node/{peer}")
    if kind == "token":
        return name == COORDINATOR or name.startswith("node/")
    if kind == "ctl":
        return name == COORDINATOR
    return False
