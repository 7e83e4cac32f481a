"""The gate every received message passes (bus/guard.py): run, sender, epoch, replay and the
receiver's own checks; each refusal is counted by reason. Pure: no Zenoh needed."""

import numpy as np
import pytest

from bus.codec import encode
from bus.guard import Guard
from bus.keys import KeySpace
from bus.schema import Header, wrap

KEYS = KeySpace("guarded")
KEY = KEYS.action(2)


def action(seq=0, rows=3, cols=4, dtype=np.float32):
    return {"seq": seq, "group": 0, "action": np.zeros((rows, cols), dtype)}


def wire(message, sender="node/2", epoch=0, n=0, run=KEYS.tag, kind="action"):
    return encode(wrap(Header(run, sender, epoch, n), kind, message))


def admit(guard, payload, kind="action", peer="2", key=KEY):
    return guard.admit(kind, peer, key, payload)


def test_a_well_formed_message_is_admitted_once():
    guard = Guard(KEYS)
    assert admit(guard, wire(action(), n=0))["seq"] == 0
    assert admit(guard, wire(action(seq=1), n=1))["seq"] == 1
    assert admit(guard, wire(action(seq=1), n=1)) is None  # the same message again
    assert admit(guard, wire(action(seq=0), n=0)) is None  # an old one replayed
    assert guard.refused == {"replay": 2}
    assert admit(guard, wire(action(seq=2), n=10**6)) is None  # a forged leap ahead
    assert admit(guard, wire(action(seq=2), n=2))["seq"] == 2  # ... blocks nothing


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1\x00garbage", "malformed"),
        (encode([1, 2, 3]), "schema"),
        (wire({"seq": 0, "group": 0, "action": np.full((3, 4), np.nan, np.float32)}), "schema"),
        (wire(action(dtype=np.float64)), "schema"),
        (wire(action(), run=KEYS.tag ^ 1), "run"),
        (wire(action(), sender="node/3"), "sender"),  # node 3 spoofing agent 2's action
        (wire(action(), sender="sim/0"), "sender"),
        (wire(action(), epoch=1), "epoch"),  # ahead of the cluster
    ],
)
def test_bad_messages_are_refused_and_counted_by_reason(payload, reason):
    guard = Guard(KEYS)
    assert admit(guard, payload) is None
    assert guard.refused == {reason: 1} and guard.total_refused == 1


def test_stale_epochs_are_refused_but_a_rewind_may_announce_the_next():
    guard = Guard(KEYS, epoch=2)
    assert admit(guard, wire(action(), epoch=1)) is None
    assert guard.refused == {"epoch": 1}
    rewind = encode(wrap(Header(KEYS.tag, "coordinator", 3, 0), "ctl", {"epoch": 3}))
    assert guard.admit("ctl", "rewind", KEYS.ctl("rewind"), rewind) == {"epoch": 3}
    guard.epoch = 3
    # a new epoch starts the sender's count again
    assert admit(guard, wire(action(), epoch=3, n=0)) is not None


def test_the_receivers_own_check_refuses_wrong_shapes():
    guard = Guard(KEYS)
    guard.expect(KEY, lambda m, h: None if m["action"].shape[1] == 4 else "wrong action dim")
    assert admit(guard, wire(action(cols=5))) is None
    assert guard.refused == {"shape": 1}
    assert admit(guard, wire(action(cols=4))) is not None  # the refused one left no trace


def test_control_keys_take_only_the_coordinator():
    guard = Guard(KEYS)
    stop = {"run": KEYS.run}
    forged = encode(wrap(Header(KEYS.tag, "node/1", 0, 0), "ctl", stop))
    assert guard.admit("ctl", "stop", KEYS.ctl("stop"), forged) is None
    real = encode(wrap(Header(KEYS.tag, "coordinator", 0, 0), "ctl", stop))
    assert guard.admit("ctl", "stop", KEYS.ctl("stop"), real) == stop
