"""Zenoh sessions for safehop processes: router (the coordinator) or client (everyone else),
exact-key publishers and subscribers feeding one inbox, liveliness, counted traffic."""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable

import zenoh

from bus.codec import encode, raw_size
from bus.guard import Guard
from bus.integrity import Keyring
from bus.keys import KeySpace
from bus.schema import Header, wrap
from bus.traffic import Traffic

log = logging.getLogger("safehop.bus")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# a pull queue must never fill (a full one stalls the whole session): far more than a
# consumer that keeps up ever holds
PULL_CAPACITY = 1 << 16
PULL_PAUSE_S = (2e-5, 1e-3)  # polling back-off of ``take``: first and longest pause


MAX_PENDING_HANDSHAKES = 1000
# Zenoh's router admits 1,000 client sessions by default: one per agent plus the simulator
# is 1,001 at 1,000 agents, and the last one to connect times out
MAX_SESSIONS = 100_000
HANDSHAKE_TIMEOUT_MS = 60_000
# a client keeps trying this long: hundreds of processes start at once on a loaded machine
CONNECT_TIMEOUT_MS = 120_000


# Zenoh settings of every session, ours and the deploy files': shared memory maps a 16 MB
# pool of every process into every other (80 MB of each node's RSS at 6 agents) and leaves
# the pools of killed processes in /dev/shm, and it only ever carried the update tokens,
# the one message over its 3 KB threshold (docs/benchmarks.md, "Memory")
SESSION_SETTINGS = {"transport/shared_memory/enabled": False}


def make_config(
    mode: str,
    endpoint: str | None,
    admin: bool = False,
    extra: dict | None = None,
    file: str | None = None,
) -> zenoh.Config:
    """``extra``: further settings as {json5 path: value}, e.g. the access control and
    credentials that deploy/security.py writes. ``file``: a whole Zenoh config file (e.g.
    from ``safehop deploy generate``) to start from; its mode must be ``mode``, and its
    endpoints are kept unless ``endpoint`` is given."""
    if mode not in ("router", "client"):
        raise ValueError(f"zenoh mode must be router or client, not {mode!r}")
    if file is not None:
        return _from_file(file, mode, endpoint, admin, extra)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for path, value in SESSION_SETTINGS.items():
        conf.insert_json5(path, json.dumps(value))
    if mode == "router":
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        # hundreds of agents connect at once (Zenoh's defaults: 100 pending handshakes,
        # 10 s each), on machines whose cores the learners are busy with
        conf.insert_json5("transport/unicast/accept_pending", str(MAX_PENDING_HANDSHAKES))
        conf.insert_json5("transport/unicast/max_sessions", str(MAX_SESSIONS))
        conf.insert_json5("transport/unicast/accept_timeout", str(HANDSHAKE_TIMEOUT_MS))
        if admin:
            conf.insert_json5(
                "adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}'
            )
    else:
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    for path, value in (extra or {}).items():
        try:
            conf.insert_json5(path, json.dumps(value))
        except zenoh.ZError as err:
            raise ValueError(f"zenoh setting {path}: {err}") from None
    return conf


def _from_file(file: str, mode: str, endpoint: str | None, admin: bool, extra) -> zenoh.Config:
    try:
        conf = zenoh.Config.from_file(file)
    except (zenoh.ZError, OSError) as err:
        raise ValueError(f"zenoh config file {file}: {err}") from None
    got = json.loads(conf.get_json("mode"))
    if got != mode:
        raise ValueError(f"zenoh config file {file} is for a {got}, this process is a {mode}")
    if endpoint is not None:
        where = "listen/endpoints" if mode == "router" else "connect/endpoints"
        conf.insert_json5(where, json.dumps([endpoint]))
    if admin:
        conf.insert_json5(
            "adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}'
        )
    for path, value in (extra or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def endpoint_of(file: str, mode: str) -> str:
    """The first listen (router) or connect (client) endpoint in a Zenoh config file."""
    conf = make_config(mode, None, file=file)
    where = "listen/endpoints" if mode == "router" else "connect/endpoints"
    endpoints = json.loads(conf.get_json(where))
    if isinstance(endpoints, dict):  # per-mode form: {"router": [...], ...}
        endpoints = endpoints.get(mode, [])
    if not endpoints:
        raise ValueError(f"zenoh config file {file} names no {where}")
    return endpoints[0]


class RawSession:
    """A bare session: raw bytes in and out, no header and no guard. For tools and tests
    that must meet the router as an outsider would (floods, access-control probes)."""

    def __init__(
        self, mode: str, endpoint: str, extra: dict | None = None, timeout_ms: int = 30000
    ):
        conf = make_config(mode, endpoint, extra=extra)
        if mode == "client":
            conf.insert_json5("connect/timeout_ms", str(timeout_ms))
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as err:
            raise ConnectionError(
                f"cannot open a zenoh {mode} session on {endpoint}: {err}"
            ) from None
        self._declared: list = []

    def put(self, key: str, payload: bytes) -> None:
        """Blocking on a full queue, like the Bus (Zenoh's default would drop)."""
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def get(self, key: str, timeout: float = 5.0) -> bytes | None:
        """The first reply of a queryable on ``key``, None when none answers."""
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def subscribe(self, key_expr: str, on_sample: Callable[[str, bytes], None]) -> None:
        """``on_sample(key, payload)`` for every sample on ``key_expr`` (wildcards allowed)."""
        self._declared.append(
            self.session.declare_subscriber(
                key_expr, lambda s: on_sample(str(s.key_expr), s.payload.to_bytes())
            )
        )

    def close(self) -> None:
        for d in self._declared:
            with contextlib.suppress(Exception):
                d.undeclare()
        self.session.close()


class Bus:
    """One process's view of the bus. Received samples land in ``inbox`` as raw bytes and
    are decoded by the consumer (``recv``), so a Zenoh callback never does real work.
    Every message goes out with a header (run, ``sender``, epoch, count) and comes in
    through ``guard``, which refuses and counts what does not fit."""

    def __init__(
        self,
        keys: KeySpace,
        mode: str,
        endpoint: str = DEFAULT_ENDPOINT,
        admin: bool = False,
        sender: str = "?",
        extra: dict | None = None,
        config_file: str | None = None,
        keyring: Keyring | None = None,
    ):
        """``config_file``: a Zenoh config file to use instead of building one (then
        ``endpoint`` only labels the session in errors). ``keyring``: this process's
        message keys (bus/integrity.py); without one it can neither send nor receive until
        ``keyring`` is set, e.g. to the run key the coordinator serves."""
        self.keys, self.mode, self.endpoint, self.sender = keys, mode, endpoint, sender
        at = None if config_file else endpoint
        try:
            self.session = zenoh.open(make_config(mode, at, admin, extra, config_file))
        except zenoh.ZError as err:
            raise ConnectionError(
                f"cannot open a zenoh {mode} session on {endpoint}: {err}"
            ) from None
        self.traffic = Traffic()
        self.inbox: queue.Queue = queue.Queue()
        self.guard = Guard(keys, keyring=keyring)
        self._sent: dict[str, int] = {}  # messages put per key
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._pulled: dict[str, zenoh.Subscriber] = {}
        self._declared: list = []

    @property
    def zid(self) -> str:
        return str(self.session.zid())

    # ---------------------------------------------------------------- data

    def put(self, key: str, message: dict) -> int:
        kind, peer = self.keys.parse(key)
        n = self._sent[key] = self._sent.get(key, -1) + 1
        header = Header(self.keys.tag, self.sender, self.guard.epoch, n)
        if self.keyring is None:
            raise RuntimeError(f"{self.sender} has no message keys yet; it cannot put on {key}")
        payload = self.keyring.seal(key, encode(wrap(header, kind, message)))
        pub = self._publishers.get(key)
        if pub is None:
            # Lock-step training cannot lose a message: block on a full queue instead of
            # Zenoh's default of dropping (a dropped 64 KB token stalled a whole run).
            pub = self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        pub.put(payload)
        self.traffic.count("out", kind, peer, len(payload), raw_size(message))
        return len(payload)

    def subscribe(self, key: str) -> None:
        """Exact-key subscription (never a wildcard for limited data: the router ACL and
        the admin space can then see exactly what a process listens to)."""
        kind, peer = self.keys.parse(key)

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            self.traffic.count("in", kind, peer, len(payload))
            self.inbox.put((kind, peer, str(sample.key_expr), payload))

        # on Zenoh's own receiving thread: a plain callback gets a Python thread of its own
        # per subscription (23 agents of a host: ~270 threads, two thread hand-overs and GIL
        # handoffs per message); this one only counts the sample and queues it
        handler = zenoh.handlers.Callback(on_sample, indirect=False)
        self._declared.append(self.session.declare_subscriber(key, handler))

    def subscribe_pull(self, key: str) -> None:
        """Exact-key subscription whose samples wait in Zenoh's own queue until ``take``
        fetches them: no Python thread per sample. For the simulator, whose physics holds
        the GIL: a callback would wait for it while an action is already in."""
        sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(PULL_CAPACITY))
        self._pulled[key] = sub
        self._declared.append(sub)

    def take(self, key: str, timeout: float) -> dict:
        """Next admitted message on a ``subscribe_pull`` key, waiting up to ``timeout``;
        refused ones are dropped and counted."""
        sub, (kind, peer) = self._pulled[key], self.keys.parse(key)
        deadline = time.monotonic() + timeout
        pause = PULL_PAUSE_S[0]
        while True:
            sample = sub.try_recv()
            if sample is None:
                if time.monotonic() > deadline:
                    raise TimeoutError
                time.sleep(pause)
                pause = min(2 * pause, PULL_PAUSE_S[1])
                continue
            payload = sample.payload.to_bytes()
            self.traffic.count("in", kind, peer, len(payload))
            item = self._decoded((kind, peer, key, payload))
            if item is not None:
                return item[2]
            pause = PULL_PAUSE_S[0]

    def recv(self, timeout: float) -> tuple[str, str, dict]:
        """Next admitted message (kind, peer, body); refused ones are dropped and counted."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            try:
                item = self._decoded(self.inbox.get(timeout=left))
            except queue.Empty:
                raise TimeoutError from None
            if item is not None:
                return item

    def poll(self) -> tuple[str, str, dict] | None:
        """Like ``recv`` but never waits: None when nothing is in the inbox."""
        while True:
            try:
                item = self._decoded(self.inbox.get_nowait())
            except queue.Empty:
                return None
            if item is not None:
                return item

    def _decoded(self, raw: tuple[str, str, str, bytes]) -> tuple[str, str, dict] | None:
        kind, peer, key, payload = raw
        message = self.guard.admit(kind, peer, key, payload)
        return None if message is None else (kind, peer, message)

    @property
    def keyring(self) -> Keyring | None:
        return self.guard.keyring

    @keyring.setter
    def keyring(self, ring: Keyring) -> None:
        if ring.me != self.sender:
            raise ValueError(f"the keyring is {ring.me}'s, this process is {self.sender}")
        self.guard.keyring = ring

    @property
    def epoch(self) -> int:
        return self.guard.epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        self.guard.epoch = value

    # ---------------------------------------------------------------- control

    def declare_alive(self, role: str, ident: int | str) -> None:
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive(role, ident)))

    def watch_alive(self, on_change: Callable[[str, str, bool], None]) -> None:
        """Calls on_change(role, id, alive) for every liveliness token of this run."""

        def on_sample(sample: zenoh.Sample) -> None:
            parts = str(sample.key_expr).split("/")
            on_change(parts[-2], parts[-1], sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(
            self.session.liveliness().declare_subscriber(
                self.keys.alive_all, on_sample, history=True
            )
        )

    def serve(self, key: str, reply: Callable[[], bytes]) -> None:
        def on_query(query: zenoh.Query) -> None:
            query.reply(key, reply())

        self._declared.append(self.session.declare_queryable(key, on_query))

    def fetch(self, key: str, timeout: float) -> bytes:
        """Ask the queryable on ``key`` until it answers or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for reply in self.session.get(key, timeout=2.0):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
            time.sleep(0.2)
        raise TimeoutError(
            f"nobody answered on {key} within {timeout:.0f} s (is the "
            f"coordinator up at {self.endpoint}?)"
        )

    def admin_subscribers(self) -> dict[str, list[str]]:
        """Router only: key -> client zids subscribed to it, from the router's admin space."""
        out: dict[str, list[str]] = {}
        prefix = f"@/{self.zid}/router/subscriber/"
        done = threading.Event()

        def keep(reply) -> None:
            if reply.ok is not None:
                key = str(reply.ok.key_expr).removeprefix(prefix)
                out[key] = json.loads(reply.ok.payload.to_bytes()).get("clients", [])

        # a callback, not the default channel: with hundreds of subscriptions the replies
        # overflow a bounded channel, and the router's own get then never completes
        self.session.get(prefix + "**", zenoh.handlers.Callback(keep, done.set), timeout=10.0)
        if not done.wait(30.0):
            raise TimeoutError("the router's admin space did not answer within 30 s")
        return out

    def close(self) -> None:
        for d in self._declared:
            with contextlib.suppress(Exception):  # already gone with a closing session
                d.undeclare()
        self._declared.clear()
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
