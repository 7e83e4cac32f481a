"""The wire format: exact round trips, compact framing, and malformed or hostile payloads
refused with a reason (never a crash)."""

import msgpack
import numpy as np
import pytest

from bus.codec import CodecError, decode, encode, raw_size
from bus.schema import from_wire, to_wire


def state_msg(**over):
    b = 8
    msg = {
        "seq": 3,
        "group": 1,
        "state": np.arange(b * 19, dtype=np.float32).reshape(b, 19),
        "reward": np.ones(b, np.float32),
        "cost": np.zeros(b, np.float32),
        "terminated": np.zeros(b, bool),
        "done": np.zeros(b, bool),
    }
    msg.update(over)
    return msg


def roundtrip(kind, msg):
    return from_wire(kind, decode(encode(to_wire(kind, msg))))


def test_state_round_trip_is_exact_and_framing_small():
    msg = state_msg()
    got = roundtrip("state", msg)
    assert set(got) == set(msg)
    for k, v in msg.items():
        assert np.array_equal(got[k], v) and getattr(got[k], "dtype", None) == getattr(
            v, "dtype", None
        )
    wire = len(encode(to_wire("state", msg)))
    assert wire / raw_size(msg) - 1 < 0.10  # codec framing over the array bytes


def test_big_dimensions_and_maps_round_trip():
    token = {"iteration": 2, "order": [1, 0], "position": 1, "factor": np.ones(70_000)}
    got = from_wire("token", decode(encode(token)))
    assert got["factor"].shape == (70_000,) and got["order"] == [1, 0]


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xff\x00garbage",
        msgpack.packb(5),
        msgpack.packb(msgpack.ExtType(1, b"\x09\x01\x02\x00")),  # unknown dtype code
        msgpack.packb([msgpack.ExtType(1, b"\x00\x01\x04\x00" + b"\x00" * 8)]),  # 4 f4 in 8 B
        msgpack.packb(msgpack.ExtType(7, b"")),  # unknown extension
    ],
)
def test_malformed_bytes_are_refused(payload):
    with pytest.raises(CodecError):
        from_wire("state", decode(payload))


@pytest.mark.parametrize(
    "over, reason",
    [
        ({"seq": -1}, "seq"),
        ({"seq": "3"}, "seq"),
        ({"group": True}, "group"),
        ({"state": np.zeros((8, 19))}, "float32"),  # float64
        ({"state": np.zeros(8, np.float32)}, "rank"),
        ({"reward": np.ones(7, np.float32)}, "rows"),
        ({"cost": np.array([np.nan] * 8, np.float32)}, "non-finite"),
        ({"done": np.zeros(8, np.float32)}, "bool"),
    ],
)
def test_ill_formed_state_messages_name_the_problem(over, reason):
    with pytest.raises(CodecError, match=reason):
        roundtrip("state", state_msg(**over))


def test_missing_fields_and_wrong_container():
    with pytest.raises(CodecError, match="missing"):
        from_wire("action", decode(encode([1, 0])))
    with pytest.raises(CodecError, match="map"):
        from_wire("token", decode(encode([1, 2])))
    with pytest.raises(ValueError, match="no field"):
        to_wire("action", {"seq": 1, "group": 0, "action": np.zeros((1, 1)), "extra": 1})


def test_the_token_check_of_a_simultaneous_update():
    """A parallel token goes from the coordinator to order[pos] and straight back, with no
    factor; anything else is refused with the reason."""
    from bus.checks import token_check
    from bus.schema import Header

    def check(receiver, msg, sender):
        return token_check(receiver, 3, 10)(msg, Header(1, sender, 0, 0))

    out = {"iteration": 1, "order": [2, 0, 1], "position": 1, "parallel": True}
    assert check(0, out, "coordinator") is None  # order[1] is agent 0
    assert "not 1's parallel token" in check(1, out, "coordinator")
    assert "comes from coordinator, not node/2" in check(0, out, "node/2")
    back = {**out, "position": 2}  # agent 0's token, back to the coordinator
    assert check("coordinator", back, "node/0") is None
    assert "comes from node/0, not node/1" in check("coordinator", back, "node/1")
    assert "no factor" in check(0, {**out, "factor": np.ones(10)}, "coordinator")
