"""Hostile input during a real run: a stranger on the router captures the run's own
messages and sends back at least 20,000 mutated copies to every key kind — exact replays,
bit flips (counts included), truncations, random bytes, 2 MB blobs, genuine messages on
other keys — and, with the run key that a plain run's coordinator serves to whoever asks,
well-sealed forgeries (a wrong run, a spoofed sender, NaN, wrong dtypes and shapes, counts
that leap ahead). The run completes, its metrics equal a clean run's, and every copy of
every bad message that reached a process is counted as refused, by reason. The same holds
on a ``--secure`` run against an insider holding one node's credentials and keys."""

import json
import threading
import time

import numpy as np

from bench.hostile import BLOB, TAIL, Fuzzer
from bus.codec import decode, encode
from bus.integrity import Keyring
from bus.keys import COORDINATOR, SIMULATOR, KeySpace
from bus.schema import Header, unwrap, wrap
from bus.session import RawSession
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from tests.cluster_util import cfg, deterministic

TASK, KAPPA = "manyagent_ant_3x2", 1
FUZZ_MESSAGES = 20_500


def run_under_attack(run, attacker: Fuzzer, path) -> list[int]:
    """Run ``run`` while ``attacker`` floods it once the first iteration is in; returns the
    number of iterations done when the flood ended."""
    done_at: list[int] = []

    def attack():
        rd = RunDir(path)
        while len(rd.read_metrics()) < 1:  # rollouts and tokens have been seen
            time.sleep(0.1)
        started = time.monotonic()
        attacker.flood(FUZZ_MESSAGES)
        done_at.append(len(rd.read_metrics()))
        print(f"{attacker.sent} messages in {time.monotonic() - started:.0f} s")

    thread = threading.Thread(target=attack, daemon=True)
    thread.start()
    try:
        run.run(progress=False)
        thread.join(timeout=60)
    finally:
        attacker.close()
    return done_at


def test_mutated_replays_of_the_runs_own_traffic_change_nothing_and_are_counted(tmp_path):
    over = {"task": TASK, "kappa": KAPPA, "rollout_length": 100, "steps": 4000}
    run = start_run(cfg("zenoh", **over), tmp_path / "fuzzed")
    fuzzer = Fuzzer(run.cfg.endpoint, run.keys, run.neighbourhoods)
    assert fuzzer.run_key is not None
    done_at = run_under_attack(run, fuzzer, tmp_path / "fuzzed")
    assert fuzzer.sent >= 20_000 and fuzzer.blobs >= 10
    # the flood ended with iterations to spare, so every process reported its refusals after it
    assert done_at and done_at[0] <= run.cfg.iterations - 2, done_at
    refused = json.loads((tmp_path / "fuzzed" / "resources.json").read_text())["refused"]
    counted = {proc: sum(reasons.values()) for proc, reasons in refused.items()}
    assert counted == fuzzer.expected
    reasons = set().union(*refused.values())
    expected = {"integrity", "size", "replay", "malformed", "schema", "run", "sender", "sequence"}
    assert expected <= reasons, reasons

    start_run(cfg("inproc", **over), tmp_path / "clean").run(progress=False)
    fuzzed = RunDir(tmp_path / "fuzzed").read_metrics()
    assert deterministic(fuzzed) == deterministic(RunDir(tmp_path / "clean").read_metrics())


class Insider(Fuzzer):
    """Node 0's credentials and keyring in the wrong hands, on a ``--secure`` run: it may
    subscribe and put only where node 0 may (the router's ACL), and it holds only the keys
    node 0 shares with each process. It mutates what it captures, replays it on every key
    it may put on, and re-seals captured bodies in other processes' names."""

    def __init__(self, endpoint: str, keys: KeySpace, hoods, secure_dir):
        from deploy.security import keyring_file, load_fragment

        self.keys, self.n = keys, len(hoods)
        self.captured, self.expected = {}, {}
        self.subscribers = self._subscribers(hoods)
        self.sent, self.frozen, self.blobs = 0, False, 0
        self.ring = Keyring.from_file(secure_dir / keyring_file("node_0"))
        login = load_fragment(secure_dir / "node_0.json")
        self.session = RawSession("client", endpoint, extra=login)
        for j in hoods[0]:
            self.session.subscribe(keys.state(j), self._keep)
        for key in (keys.token(0), keys.ctl("rewind"), keys.ctl("stop")):
            self.session.subscribe(key, self._keep)
        # where node 0 may put: its action and report, the others' and the coordinator's tokens
        self.targets = [keys.action(0), keys.report(0), keys.token(COORDINATOR)]
        self.targets += [keys.token(j) for j in range(1, self.n)]
        self.rng = np.random.default_rng(11)

    def forgeries(self, key: str, real: bytes) -> list[bytes]:
        """Captured bodies, sealed with node 0's keys in the names of others."""
        kind, _ = self.keys.parse(key)
        count = real[-1]
        header, body = unwrap(kind, decode(real[: -TAIL - 10 * count]))
        out = []
        for name in (f"{SIMULATOR}/0", "node/1", COORDINATOR):
            posing = Keyring(name, self.ring.keys, {t: self._receivers(t) for t in self.targets})
            payload = encode(wrap(Header(header.run, name, header.epoch, 10**6), kind, body))
            out += [(t, posing.seal(t, payload)) for t in self.targets]
        return out

    def _receivers(self, key: str) -> list[str]:
        return [p.replace("_", "/") if p != SIMULATOR else "sim/0"
                for p in self.subscribers[key]]  # fmt: skip

    def flood(self, total: int) -> None:
        self.frozen = True
        captured = {k: list(v) for k, v in self.captured.items()}
        while self.sent < total:
            for key, reals in captured.items():
                real = reals[int(self.rng.integers(len(reals)))]
                target = self.targets[int(self.rng.integers(len(self.targets)))]
                for payload in self.mutations(key, real):
                    self.send(target, payload)
                for where, payload in self.forgeries(key, real):
                    self.send(where, payload)
                if self.sent // 2000 > self.blobs:
                    self.blobs += 1
                    self.send(target, self.rng.bytes(BLOB))


def test_an_insider_with_one_nodes_keys_changes_nothing_on_a_secure_run(tmp_path):
    over = {"task": TASK, "kappa": KAPPA, "rollout_length": 100, "steps": 4000}
    run = start_run(cfg("zenoh", secure="usrpwd", **over), tmp_path / "fuzzed")
    insider = Insider(run.endpoint, run.keys, run.neighbourhoods, run.secure_dir)
    assert insider.session.get(run.keys.ctl("key")) is None  # a secure run serves no run key
    done_at = run_under_attack(run, insider, tmp_path / "fuzzed")
    assert insider.sent >= 20_000 and done_at and done_at[0] <= run.cfg.iterations - 2
    refused = json.loads((tmp_path / "fuzzed" / "resources.json").read_text())["refused"]
    counted = {proc: sum(reasons.values()) for proc, reasons in refused.items()}
    assert {p: n for p, n in counted.items() if n} == insider.expected  # node 0 gets none
    assert {"integrity", "size"} <= set().union(*refused.values())
    start_run(cfg("inproc", **over), tmp_path / "clean").run(progress=False)
    fuzzed = RunDir(tmp_path / "fuzzed").read_metrics()
    assert deterministic(fuzzed) == deterministic(RunDir(tmp_path / "clean").read_metrics())
