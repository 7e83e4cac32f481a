"""The gate every received message passes (bus/guard.py): size, integrity, run, sender,
epoch, replay, sequence and the receiver's own checks; each refusal is counted by reason.
Pure: no Zenoh needed."""

import numpy as np
import pytest

from bus.codec import encode
from bus.guard import Guard
from bus.integrity import Keyring
from bus.keys import KeySpace
from bus.schema import Header, wrap
from coordinator.config import load_config

KEYS = KeySpace("guarded")
KEY = KEYS.action(2)
RUN_KEY = bytes(range(32))


def action(seq=0, rows=3, cols=4, dtype=np.float32):
    return {"seq": seq, "group": 0, "action": np.zeros((rows, cols), dtype)}


def seal(payload, sender="node/2", key=KEY, run_key=RUN_KEY):
    return Keyring.plain(sender, run_key).seal(key, payload)


def wire(message, sender="node/2", epoch=0, n=0, run=KEYS.tag, kind="action", key=KEY):
    return seal(encode(wrap(Header(run, sender, epoch, n), kind, message)), sender, key)


def guard_of(epoch=0, me="sim/0", limits=None):
    return Guard(KEYS, epoch, Keyring.plain(me, RUN_KEY), limits)


def admit(guard, payload, kind="action", peer="2", key=KEY):
    return guard.admit(kind, peer, key, payload)


def test_a_well_formed_message_is_admitted_once():
    guard = guard_of()
    assert admit(guard, wire(action(), n=0))["seq"] == 0
    assert admit(guard, wire(action(seq=1), n=1))["seq"] == 1
    assert admit(guard, wire(action(seq=1), n=1)) is None  # the same message again
    assert admit(guard, wire(action(seq=0), n=0)) is None  # an old one replayed
    assert guard.refused == {"replay": 2}
    assert admit(guard, wire(action(seq=2), n=10**6)) is None  # a leap ahead
    assert guard.refused["sequence"] == 1
    assert admit(guard, wire(action(seq=2), n=2))["seq"] == 2  # ... blocks nothing


def test_a_tag_proves_the_bytes_the_key_and_the_sender():
    guard = guard_of()
    genuine = wire(action(), n=0)
    flipped = bytearray(genuine)
    flipped[20] ^= 0x04  # e.g. the count, or a number in the body
    other_key = wire(action(), n=0, key=KEYS.action(3))  # a real message, put elsewhere
    foreign = seal(encode(wrap(Header(KEYS.tag, "node/2", 0, 0), "action", action())),
                   run_key=bytes(32))  # fmt: skip
    claims = seal(encode(wrap(Header(KEYS.tag, "node/2", 0, 0), "action", action())), "node/3")
    for bad in (bytes(flipped), other_key, foreign, claims, genuine[:-3], b"", genuine[:10]):
        assert admit(guard, bad) is None
    assert guard.refused == {"integrity": 7}
    assert admit(guard, genuine) is not None  # none of them left a trace
    assert admit(Guard(KEYS), genuine) is None  # no key yet: nothing is admitted


def test_a_message_larger_than_its_key_allows_is_refused_before_decoding():
    guard = guard_of(limits={KEY: 200})
    big = wire(action(rows=30))
    assert len(big) > 200 and admit(guard, big) is None
    assert guard.refused == {"size": 1}
    assert admit(guard, b"\xc1" * 5000, kind="ctl", peer="stop", key=KEYS.ctl("stop")) is None
    assert guard.refused == {"size": 2}  # control keys: 4 KiB unless told otherwise
    assert admit(guard, wire(action())) is not None


def test_with_pairwise_keys_no_process_can_make_anothers_messages():
    master = bytes(range(100, 132))
    everyone = ["coordinator", "sim/0", "node/2", "node/3", "node/4"]
    ring = {p: Keyring.pairwise(p, master, everyone, {KEYS.token(4): ["node/4"]})
            for p in everyone}  # fmt: skip
    token = {"iteration": 1, "order": [2, 4, 3], "position": 1}

    def from_(sender, n=0):
        payload = encode(wrap(Header(KEYS.tag, sender, 0, n), "token", token))
        return ring[sender].seal(KEYS.token(4), payload)

    receiver = Guard(KEYS, keyring=ring["node/4"], limits={KEYS.token(4): 1 << 16})
    assert receiver.admit("token", "4", KEYS.token(4), from_("node/2")) == token
    # node 3 makes node 2's token with every key it holds: none is the one 2 and 4 share
    payload = encode(wrap(Header(KEYS.tag, "node/2", 0, 1), "token", token))
    forged = Keyring("node/2", ring["node/3"].keys, {KEYS.token(4): ["node/4"]})
    assert receiver.admit("token", "4", KEYS.token(4), forged.seal(KEYS.token(4), payload)) is None
    assert receiver.refused == {"integrity": 1}
    # and a tag for node 4 does not open for anyone else
    other = Guard(KEYS, keyring=ring["node/3"], limits={KEYS.token(4): 1 << 16})
    assert other.admit("token", "4", KEYS.token(4), from_("node/2", 1)) is None
    assert other.refused == {"integrity": 1}


@pytest.mark.parametrize(
    "payload, reason",
    [
        (seal(b"\xc1\x00garbage"), "malformed"),
        (seal(encode([1, 2, 3])), "schema"),
        (wire({"seq": 0, "group": 0, "action": np.full((3, 4), np.nan, np.float32)}), "schema"),
        (wire(action(dtype=np.float64)), "schema"),
        (wire(action(), run=KEYS.tag ^ 1), "run"),
        (wire(action(), sender="node/3"), "sender"),  # node 3 spoofing agent 2's action
        (wire(action(), sender="sim/0"), "sender"),
        (wire(action(), epoch=1), "epoch"),  # ahead of the cluster
    ],
)
def test_bad_messages_are_refused_and_counted_by_reason(payload, reason):
    guard = guard_of()
    assert admit(guard, payload) is None
    assert guard.refused == {reason: 1} and guard.total_refused == 1


def test_stale_epochs_are_refused_but_a_rewind_may_announce_the_next():
    guard = guard_of(epoch=2)
    assert admit(guard, wire(action(), epoch=1)) is None
    assert guard.refused == {"epoch": 1}
    rewind = encode(wrap(Header(KEYS.tag, "coordinator", 3, 0), "ctl", {"epoch": 3}))
    rewind = seal(rewind, "coordinator", KEYS.ctl("rewind"))
    assert guard.admit("ctl", "rewind", KEYS.ctl("rewind"), rewind) == {"epoch": 3}
    guard.epoch = 3
    # a new epoch starts the sender's count again
    assert admit(guard, wire(action(), epoch=3, n=0)) is not None


def test_the_receivers_own_check_refuses_wrong_shapes():
    guard = guard_of()
    guard.expect(KEY, lambda m, h: None if m["action"].shape[1] == 4 else "wrong action dim")
    assert admit(guard, wire(action(cols=5))) is None
    assert guard.refused == {"shape": 1}
    assert admit(guard, wire(action(cols=4))) is not None  # the refused one left no trace


def test_control_keys_take_only_the_coordinator():
    guard = guard_of()
    stop = {"run": KEYS.run}
    forged = encode(wrap(Header(KEYS.tag, "node/1", 0, 0), "ctl", stop))
    forged = seal(forged, "node/1", KEYS.ctl("stop"))
    assert guard.admit("ctl", "stop", KEYS.ctl("stop"), forged) is None
    real = encode(wrap(Header(KEYS.tag, "coordinator", 0, 0), "ctl", stop))
    real = seal(real, "coordinator", KEYS.ctl("stop"))
    assert guard.admit("ctl", "stop", KEYS.ctl("stop"), real) == stop


def test_a_keyring_file_must_be_the_processs_own(tmp_path):
    master = bytes(range(32))
    ring = Keyring.pairwise("node/1", master, ["sim/0", "node/1"], {KEY: ["sim/0"]})
    path = tmp_path / "node_1.keyring.json"
    path.write_text(ring.to_json())
    assert Keyring.load(path, "node/1") == ring
    with pytest.raises(ValueError, match=r"is node/1's, not node/2's: give node/2's"):
        Keyring.load(path, "node/2")
    path.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read the keyring file"):
        Keyring.load(path, "node/1")


def test_the_simulators_largest_report_fits_its_limit_at_400_agents():
    """Every sample ending an episode (the most there can be): a return per episode and
    each agent's cost of it. At 400 agents that is over the 1 MB of the other reports."""
    over = {"task": "wireless_20x20", "rollout_length": 24, "num_envs": 16, "steps": 384}
    cfg = load_config(None, over)
    topology = cfg.topology()
    keys = KeySpace("big")
    n, samples = topology.task.n_agents, cfg.steps_per_iteration
    report = {
        "iteration": 2**40,
        "returns": [1e300] * samples,
        "costs": [[1e300] * samples for _ in range(n)],
        "traffic": [["in", "action", str(i), 2**40, 2**40, 0] for i in range(n)]
        + [["out", "state", str(i), 2**40, 2**40, 2**40] for i in range(n)],
    }
    payload = Keyring.plain("sim/0", RUN_KEY).seal(
        keys.report("sim"), encode(wrap(Header(keys.tag, "sim/0", 0, 0), "report", report))
    )
    limit = cfg.message_limits(keys, topology)[keys.report("sim")]
    assert 1 << 20 < len(payload) <= limit
    guard = Guard(keys, 0, Keyring.plain("coordinator/0", RUN_KEY), {keys.report("sim"): limit})
    assert guard.admit("report", "sim", keys.report("sim"), payload) is not None


def test_an_error_names_many_missing_agents_by_their_runs():
    from bus.control import agent_list

    assert agent_list([5]) == "[5]"
    assert agent_list(list(range(8))) == str(list(range(8)))
    missing = [*range(92), *range(138, 276), 300]
    assert agent_list(missing) == "[0-91, 138-275, 300] (231 agents)"
