"""The attackers of the hostile-input tests and the chaos soak: a stranger on the router
that captures a run's own messages and floods it with mutated copies (exact replays, bit
flips, truncations, random bytes, 2 MB blobs, genuine messages on other keys) and, with the
run key that a plain run's coordinator serves to whoever asks, well-sealed forgeries."""

from __future__ import annotations

import time

import numpy as np

from bus.codec import decode, encode
from bus.integrity import Keyring, code_of
from bus.keys import COORDINATOR, SIMULATOR, KeySpace
from bus.schema import Header, unwrap, wrap
from bus.session import RawSession

BLOB = 2 << 20  # bytes
TAIL = 3  # sender code and tag count end every sealed message (bus/integrity.py)


class Fuzzer:
    """A stranger on the router: it listens to the run (no ACL here), keeps real messages,
    then sends mutated copies to every key, counting who must refuse each."""

    pause = 0.002  # seconds of rest after every 20 messages

    def __init__(self, endpoint: str, keys: KeySpace, hoods: list[tuple[int, ...]]):
        self.keys, self.n = keys, len(hoods)
        self.captured: dict[str, list[bytes]] = {}
        self.expected: dict[str, int] = {}  # process -> refusals it must count
        self.subscribers = self._subscribers(hoods)
        self.sent, self.frozen, self.blobs = 0, False, 0
        self.session = RawSession("client", endpoint)
        self.session.subscribe(keys.prefix + "/**", self._keep)
        self.rng = np.random.default_rng(7)
        self.run_key = self.session.get(keys.ctl("key"))  # anyone may ask a plain run

    def _subscribers(self, hoods) -> dict[str, list[str]]:
        k, n, out = self.keys, self.n, {}
        for j in range(n):
            out[k.state(j)] = [f"node_{i}" for i in range(n) if j in hoods[i]]
            out[k.action(j)] = [SIMULATOR]
            out[k.token(j)] = [f"node_{j}"]
            out[k.report(j)] = [COORDINATOR]
        out[k.token(COORDINATOR)] = [COORDINATOR]
        out[k.report(SIMULATOR)] = [COORDINATOR]
        out[k.ctl("stop")] = [SIMULATOR] + [f"node_{i}" for i in range(n)]
        out[k.ctl("rewind")] = [SIMULATOR] + [f"node_{i}" for i in range(n)]
        out[k.ctl("start")] = [SIMULATOR]
        return out

    def _keep(self, key: str, payload: bytes) -> None:
        if self.frozen:  # only real messages, not the flood's own
            return
        kept = self.captured.setdefault(key, [])
        if len(kept) < 50:
            kept.append(payload)

    def send(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)
        self.sent += 1
        for proc in self.subscribers[key]:
            self.expected[proc] = self.expected.get(proc, 0) + 1
        if self.sent % 20 == 0:
            time.sleep(self.pause)  # a flood, but one the receivers' queues absorb

    def mutations(self, key: str, real: bytes) -> list[bytes]:
        """Blind ones: what anyone can do to captured bytes without a key."""
        flipped = bytearray(real)
        flipped[int(self.rng.integers(len(real)))] ^= 1 << int(self.rng.integers(8))
        count = bytearray(real)
        count[8] ^= 0x10  # inside the header: the run tag, the sender or the count
        elsewhere = self.captured[str(self.rng.choice(list(self.captured)))][0]
        return [
            real,  # an exact replay
            bytes(flipped),
            bytes(count),
            real[: int(self.rng.integers(1, len(real)))],  # truncated
            real[:-TAIL] + real[-TAIL:][::-1],  # a mangled trailer
            self.rng.bytes(int(self.rng.integers(0, 300))),
            elsewhere,  # a genuine message, on a key it was not sealed for
        ]

    def forgeries(self, key: str, real: bytes) -> list[bytes]:
        """Sealed with the run key: what a plain run cannot tell from its own framing."""
        kind, _ = self.keys.parse(key)
        try:
            header, body = unwrap(kind, decode(real[: -TAIL - 10]))
            code_of(header.sender)
        except ValueError:  # not a message of the run: the stranger's own echo, mangled
            return []

        def sealed(head: Header, message, raw: bool = False) -> bytes:
            payload = encode(
                [*head.__dict__.values(), message] if raw else wrap(head, kind, message)
            )
            return Keyring.plain(head.sender, self.run_key).seal(key, payload)

        leap = Header(header.run, header.sender, header.epoch, header.n + 10**6)
        out = [
            sealed(Header(header.run ^ 0x5A5A, header.sender, header.epoch, 10**6), body),
            sealed(Header(header.run, "node/99", header.epoch, 10**6), body),
            sealed(leap, body),  # a count far ahead: refused, and it blocks nothing after it
            Keyring.plain(header.sender, self.run_key).seal(key, b"\xc1 not msgpack"),
        ]
        for field, value in body.items():
            if isinstance(value, np.ndarray) and value.dtype.kind == "f":
                for bad in (
                    value.astype(np.float32 if value.dtype == np.float64 else np.float64),
                    np.full(value.shape, np.nan, value.dtype),
                ):
                    out.append(sealed(leap, {**body, field: bad}))
            elif isinstance(value, int) and not isinstance(value, bool):
                out.append(sealed(leap, {**body, field: -1}, raw=True))
        return out

    def flood(self, total: int) -> None:
        controls = [self.keys.ctl(c) for c in ("stop", "start", "rewind")]
        self.frozen = True
        captured = {k: list(v) for k, v in self.captured.items()}
        while self.sent < total:
            for key in list(captured) + controls:
                if key not in self.subscribers:
                    continue
                reals = captured.get(key)
                if not reals:
                    self.send(key, self.rng.bytes(64))
                    continue
                real = reals[int(self.rng.integers(len(reals)))]
                for payload in self.mutations(key, real) + self.forgeries(key, real):
                    self.send(key, payload)
                if self.sent // 2000 > self.blobs:  # now and then, far too large for any key
                    self.blobs += 1
                    self.send(key, self.rng.bytes(BLOB))

    def close(self) -> None:
        self.session.close()
