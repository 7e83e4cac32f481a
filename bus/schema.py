"""Message schemas: the fields of every message kind, in one place (DESIGN.md).

The two kinds sent every control step, ``state`` and ``action``, travel as msgpack arrays
in the field order given here (no key names on the wire: with groups of 8 copies a state
message is ~700 bytes, and names alone would add 5%); everything else travels as a map.
Both decode to a dict with these names, so process code reads ``msg["reward"]``.
"""

from __future__ import annotations

import numpy as np

from bus.codec import CodecError

POSITIONAL: dict[str, tuple[str, ...]] = {
    # seq: control step; group: env group; state: s_i of the group's copies [b, d_i];
    # reward [b]; cost: c_i [b]; terminated, done [b] (after a step only); final: the last
    # s_i of episodes that ended this step (only when one did)
    "state": ("seq", "group", "state", "reward", "cost", "terminated", "done", "final"),
    "action": ("seq", "group", "action"),  # action [b, a_i]
}


def to_wire(kind: str, message: dict):
    fields = POSITIONAL.get(kind)
    if fields is None:
        return message
    unknown = set(message) - set(fields)
    if unknown:
        raise ValueError(f"{kind} messages have no field(s) {sorted(unknown)}; fields: {fields}")
    values = [message.get(f) for f in fields]
    while values and values[-1] is None:  # absent optional fields at the end cost nothing
        values.pop()
    return values


def from_wire(kind: str, value) -> dict:
    """The message as a dict; CodecError (naming the problem) when it does not fit its kind."""
    fields = POSITIONAL.get(kind)
    if fields is None:
        if not isinstance(value, dict):
            raise CodecError(f"a {kind} message must be a map, not a {type(value).__name__}")
        return value
    if not isinstance(value, list) or len(value) > len(fields):
        raise CodecError(f"a {kind} message must be an array of at most {len(fields)} fields")
    message = {f: v for f, v in zip(fields, value) if v is not None}
    problem = validate(kind, message)
    if problem is not None:
        raise CodecError(f"bad {kind} message: {problem}")
    return message


# per field of the positional kinds: (dtype, rank); "int" for a non-negative integer
_FIELDS: dict[str, dict[str, tuple[str, int] | str]] = {
    "state": {
        "seq": "int",
        "group": "int",
        "state": ("float32", 2),
        "reward": ("float32", 1),
        "cost": ("float32", 1),
        "terminated": ("bool", 1),
        "done": ("bool", 1),
        "final": ("float32", 2),
    },
    "action": {"seq": "int", "group": "int", "action": ("float32", 2)},
}
_REQUIRED = {"state": ("seq", "group", "state"), "action": ("seq", "group", "action")}


def validate(kind: str, message: dict) -> str | None:
    """Why a state or action message is malformed (None when it is well formed): required
    fields, integer counters, array dtype and rank, one row per copy, finite numbers."""
    spec = _FIELDS.get(kind)
    if spec is None:
        return None
    missing = [f for f in _REQUIRED[kind] if f not in message]
    if missing:
        return f"missing field(s) {missing}"
    rows = None
    for name, value in message.items():
        want = spec[name]
        if want == "int":
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                return f"{name} must be a non-negative integer, not {value!r}"
            continue
        dtype, rank = want
        if not isinstance(value, np.ndarray) or value.dtype != dtype or value.ndim != rank:
            got = (
                f"{value.dtype} rank {value.ndim}" if isinstance(value, np.ndarray) else type(value)
            )
            return f"{name} must be a {dtype} array of rank {rank}, not {got}"
        if rows is None:
            rows = len(value)
        elif len(value) != rows:
            return f"{name} has {len(value)} rows, the message's other arrays {rows}"
        if dtype == "float32" and not np.isfinite(value).all():
            return f"{name} holds non-finite numbers"
    return None
