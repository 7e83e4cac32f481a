"""Message integrity: every message carries keyed BLAKE2b tags over its key expression, its
sender, its receiver and a hash of its bytes, checked before anything is decoded (docs/design.md,
"Integrity").

Two kinds of keyring:
- **plain** (``--secure`` off): one per-run key that the coordinator serves with the run's
  config. One tag per message, for every receiver. It catches corruption, messages of
  other runs and blind forgery; a client that can reach the router can fetch the key, so
  it does not stop an attacker who joins the router and asks.
- **pairwise** (``--secure``): every pair of processes shares its own key, derived from a
  secret only the coordinator holds, and each process holds only the keys of its own
  pairs (delivered with its credentials). A message carries one tag per process that
  receives its key, so no process can make another's messages, even on keys the router
  lets both put on (the token keys).

Wire: ``payload | tags | sender code (u16) | tag count (u8)``, each tag a receiver code
(u16) and 8 bytes of MAC. Codes: node i is i, the simulator 0xFFFD, the coordinator
0xFFFE, "every receiver" (plain) 0xFFFF.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from bus.keys import COORDINATOR, SIMULATOR

TAG_BYTES = 8
KEY_BYTES = 32
EVERYONE = 0xFFFF
_CODES = {f"{SIMULATOR}/0": 0xFFFD, COORDINATOR: 0xFFFE}
_NAMES = {code: name for name, code in _CODES.items()}
_ENTRY = struct.Struct("<H8s")
_TAIL = struct.Struct("<HB")
PERSON = b"safehop-mac-v1"


class IntegrityError(ValueError):
    """A message whose tags do not prove who sent it to whom."""


def code_of(name: str) -> int:
    """The wire code of a process name (``node/3`` -> 3, ``sim/0``, ``coordinator``)."""
    if name in _CODES:
        return _CODES[name]
    role, _, index = name.partition("/")
    if role != "node" or not index.isdigit() or int(index) >= 0xFFF0:
        raise ValueError(f"{name!r} is not a process name (node/I, sim/0 or coordinator)")
    return int(index)


def tag_room(tags: int) -> int:
    """Bytes that ``tags`` tags add to a message."""
    return tags * _ENTRY.size + _TAIL.size


def name_of(code: int) -> str:
    return _NAMES.get(code, f"node/{code}")


def _digest(key_expr: str, payload: bytes) -> bytes:
    """What every tag of a message covers: its key and a 256-bit hash of its bytes, so a
    message to R receivers hashes its bytes once and MACs 32 bytes R times."""
    h = hashlib.blake2b(digest_size=32, person=PERSON)
    h.update(key_expr.encode())
    h.update(b"\0")
    h.update(payload)
    return h.digest()


def _mac(key: bytes, digest: bytes, sender: int, receiver: int) -> bytes:
    h = hashlib.blake2b(key=key, digest_size=TAG_BYTES, person=PERSON)
    h.update(struct.pack("<HH", sender, receiver))
    h.update(digest)
    return h.digest()


def pair_key(master: bytes, a: str, b: str) -> bytes:
    """The key that processes ``a`` and ``b`` (and nobody else) share."""
    first, second = sorted((a, b))
    data = f"{first}|{second}".encode()
    return hashlib.blake2b(data, key=master, digest_size=KEY_BYTES, person=PERSON).digest()


@dataclass
class Keyring:
    """One process's keys: ``me`` (its name in headers) and, per peer name, the key it
    shares with that peer; plain keyrings hold one key under ``*``."""

    me: str
    keys: dict[str, bytes]
    # pairwise: per key this process puts on, the processes that receive it
    receivers: dict[str, list[str]] = field(default_factory=dict)

    @classmethod
    def plain(cls, me: str, run_key: bytes) -> Keyring:
        return cls(me, {"*": run_key})

    @classmethod
    def pairwise(
        cls, me: str, master: bytes, peers: Iterable[str], receivers: dict[str, list[str]]
    ) -> Keyring:
        keys = {p: pair_key(master, me, p) for p in peers if p != me}
        return cls(me, keys, {k: list(v) for k, v in receivers.items()})

    @property
    def is_plain(self) -> bool:
        return "*" in self.keys

    def seal(self, key_expr: str, payload: bytes) -> bytes:
        """``payload`` with its tags: one for everyone (plain), else one per receiver."""
        me, digest = code_of(self.me), _digest(key_expr, payload)
        if self.is_plain:
            tags = [(EVERYONE, _mac(self.keys["*"], digest, me, EVERYONE))]
        else:
            if key_expr not in self.receivers:
                raise ValueError(f"{self.me}'s keyring names no receivers of {key_expr}")
            tags = []
            for r in self.receivers[key_expr]:
                code = code_of(r)
                tags.append((code, _mac(self._key(r), digest, me, code)))
        if len(tags) > 0xFF:
            raise ValueError(f"{len(tags)} receivers on {key_expr}; at most 255")
        body = b"".join(_ENTRY.pack(code, tag) for code, tag in tags)
        return payload + body + _TAIL.pack(me, len(tags))

    def open(self, key_expr: str, data: bytes) -> tuple[bytes, str]:
        """(payload, the sender's name) of a sealed message addressed to this process;
        IntegrityError when it is not."""
        if len(data) < _TAIL.size:
            raise IntegrityError("too short to carry tags")
        sender, count = _TAIL.unpack_from(data, len(data) - _TAIL.size)
        start = len(data) - _TAIL.size - count * _ENTRY.size
        if count == 0 or start < 0:
            raise IntegrityError(f"{count} tags do not fit in {len(data)} bytes")
        mine = EVERYONE if self.is_plain else code_of(self.me)
        payload = data[:start]
        for k in range(count):
            code, tag = _ENTRY.unpack_from(data, start + k * _ENTRY.size)
            if code != mine:
                continue
            name = name_of(sender)
            key = self.keys.get("*") if self.is_plain else self.keys.get(name)
            if key is None:
                raise IntegrityError(f"no key shared with {name}")
            expected = _mac(key, _digest(key_expr, payload), sender, code)
            if not hmac.compare_digest(tag, expected):
                raise IntegrityError(f"the tag for {self.me} does not match (claims {name})")
            return payload, name
        raise IntegrityError(f"no tag for {self.me} among {count}")

    def _key(self, peer: str) -> bytes:
        key = self.keys.get(peer)
        if key is None:
            raise ValueError(f"{self.me} shares no key with {peer}")
        return key

    # ------------------------------------------------------------ files

    def to_json(self) -> str:
        keys = {p: k.hex() for p, k in self.keys.items()}
        return json.dumps({"me": self.me, "keys": keys, "receivers": self.receivers}, indent=1)

    @classmethod
    def load(cls, path: str | Path, me: str) -> Keyring:
        """Process ``me``'s keyring file; an error naming the file when it is another's."""
        ring = cls.from_file(path)
        if ring.me != me:
            raise ValueError(f"the keyring {path} is {ring.me}'s, not {me}'s: give {me}'s")
        return ring

    @classmethod
    def from_file(cls, path: str | Path) -> Keyring:
        """A keyring file, with an error naming the file and the problem."""
        try:
            raw = json.loads(Path(path).read_text())
            keys = {p: bytes.fromhex(k) for p, k in raw["keys"].items()}
            ring = cls(raw["me"], keys, {k: list(v) for k, v in raw["receivers"].items()})
            code_of(ring.me)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"cannot read the keyring file {path}: {err}") from None
        if not ring.keys:
            raise ValueError(f"the keyring file {path} holds no key")
        return ring


def new_secret() -> bytes:
    return secrets.token_bytes(KEY_BYTES)
