"""Message schemas: the fields of every message kind, in one place (DESIGN.md).

The two kinds sent every control step, ``state`` and ``action``, travel as msgpack arrays
in the field order given here (no key names on the wire: with groups of 8 copies a state
message is ~700 bytes, and names alone would add 5%); everything else travels as a map.
Both decode to a dict with these names, so process code reads ``msg["reward"]``.
"""

from __future__ import annotations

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


def from_wire(kind: str, value) -> dict | None:
    """The message as a dict, or None when its shape does not fit its kind."""
    fields = POSITIONAL.get(kind)
    if fields is None:
        return value if isinstance(value, dict) else None
    if not isinstance(value, list) or len(value) > len(fields):
        return None
    return {f: v for f, v in zip(fields, value) if v is not None}
