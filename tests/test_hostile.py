"""Hostile input during a real run: a client floods every key of the run with at least
10,000 bad messages (random bytes, wrong shapes and dtypes, NaN, a wrong run id, a spoofed
sender, replayed real messages). The run completes, its metrics equal a clean run's, and
every copy of every bad message that reached a process is counted as refused."""

import json
import threading
import time

import numpy as np

from bus.codec import decode, encode
from bus.keys import COORDINATOR, SIMULATOR, KeySpace
from bus.schema import Header, unwrap, wrap
from bus.session import RawSession
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from tests.cluster_util import cfg, deterministic

TASK, KAPPA = "manyagent_ant_3x2", 1
FUZZ_MESSAGES = 10_500


class Fuzzer:
    """A stranger on the router: it listens to the run (no ACL here), keeps real messages,
    then sends mangled copies and replays to every key, counting who must refuse each."""

    def __init__(self, endpoint: str, keys: KeySpace, hoods: list[tuple[int, ...]]):
        self.keys, self.n = keys, len(hoods)
        self.captured: dict[str, list[bytes]] = {}
        self.expected: dict[str, int] = {}  # process -> refusals it must count
        self.subscribers = self._subscribers(hoods)
        self.sent, self.frozen = 0, False
        self.session = RawSession("client", endpoint)
        self.session.subscribe(keys.prefix + "/**", self._keep)
        self.rng = np.random.default_rng(7)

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
            time.sleep(0.002)  # a flood, but one the receivers' queues absorb

    def bad_variants(self, key: str, real: bytes) -> list[bytes]:
        kind, _ = self.keys.parse(key)
        header, body = unwrap(kind, decode(real))
        out = [
            self.rng.bytes(int(self.rng.integers(0, 300))),  # random bytes
            encode(
                wrap(Header(header.run ^ 0x5A5A, header.sender, header.epoch, 10**6), kind, body)
            ),
            encode(wrap(Header(header.run, "node/99", header.epoch, 10**6), kind, body)),
            real,  # a replay
        ]
        for field, value in body.items():
            if isinstance(value, np.ndarray) and value.dtype.kind == "f":
                for bad in (
                    value.astype(np.float32 if value.dtype == np.float64 else np.float64),
                    np.full(value.shape, np.nan, value.dtype),  # NaN
                    np.zeros((*value.shape[:-1], value.shape[-1] + 1), value.dtype)
                    if value.ndim == 2
                    else np.zeros(len(value) + 1, value.dtype),  # wrong shape
                ):
                    mangled = {**body, field: bad}
                    out.append(
                        encode(
                            wrap(
                                Header(header.run, header.sender, header.epoch, 10**6),
                                kind,
                                mangled,
                            )
                        )
                    )
            elif isinstance(value, int) and not isinstance(value, bool):
                mangled = {**body, field: -1}
                out.append(encode([header.run, header.sender, header.epoch, 10**6, mangled]))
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
                if reals:
                    for payload in self.bad_variants(
                        key, reals[int(self.rng.integers(len(reals)))]
                    ):
                        self.send(key, payload)
                else:
                    self.send(key, self.rng.bytes(64))

    def close(self) -> None:
        self.session.close()


def test_a_flood_of_bad_messages_changes_nothing_and_every_one_is_counted(tmp_path):
    over = {"task": TASK, "kappa": KAPPA, "rollout_length": 100, "steps": 3200}
    run = start_run(cfg("zenoh", **over), tmp_path / "fuzzed")
    fuzzer = Fuzzer(run.cfg.endpoint, run.keys, run.neighbourhoods)
    done_at: list[int] = []

    def attack():
        rd = RunDir(tmp_path / "fuzzed")
        while len(rd.read_metrics()) < 1:  # rollouts and tokens have been seen
            time.sleep(0.1)
        fuzzer.flood(FUZZ_MESSAGES)
        done_at.append(len(rd.read_metrics()))

    attacker = threading.Thread(target=attack, daemon=True)
    attacker.start()
    try:
        run.run(progress=False)
        attacker.join(timeout=60)
    finally:
        fuzzer.close()
    assert fuzzer.sent >= 10_000
    # the flood ended with iterations to spare, so every process reported its refusals after it
    assert done_at and done_at[0] <= run.cfg.iterations - 2, done_at
    refused = json.loads((tmp_path / "fuzzed" / "resources.json").read_text())["refused"]
    counted = {proc: sum(reasons.values()) for proc, reasons in refused.items()}
    assert counted == fuzzer.expected
    reasons = set().union(*refused.values())
    assert {"malformed", "schema", "run", "sender", "replay", "shape"} <= reasons, reasons

    start_run(cfg("inproc", **over), tmp_path / "clean").run(progress=False)
    fuzzed = RunDir(tmp_path / "fuzzed").read_metrics()
    assert deterministic(fuzzed) == deterministic(RunDir(tmp_path / "clean").read_metrics())
