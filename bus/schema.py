"""Message schemas: the fields of every message kind, in one place (docs/design.md).

The two kinds sent every control step, ``state`` and ``action``, travel as msgpack arrays
in the field order given here (no key names on the wire: with groups of 8 copies a state
message is ~700 bytes, and names alone would add 5%); everything else travels as a map.
Both decode to a dict with these names, so process code reads ``msg["reward"]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bus.codec import CodecError, encode
from bus.integrity import tag_room


@dataclass(frozen=True)
class Header:
    """Carried before every message body: ``[run, sender, epoch, n, body]`` on the wire.
    run: the run id's 32-bit tag; sender: the process's name (``node/3``); epoch: the
    cluster's recovery epoch (raised by every rewind); n: the sender's count of messages on
    this key in this epoch, so a replayed or duplicated message shows."""

    run: int
    sender: str
    epoch: int
    n: int


def wrap(header: Header, kind: str, message: dict) -> list:
    return [header.run, header.sender, header.epoch, header.n, to_wire(kind, message)]


def unwrap(kind: str, value) -> tuple[Header, dict]:
    """Header and message dict; CodecError naming the problem when either is malformed."""
    if not isinstance(value, list) or len(value) != 5:
        raise CodecError("a message must be an array [run, sender, epoch, n, body]")
    run, sender, epoch, n, body = value
    for name, x in (("run", run), ("epoch", epoch), ("n", n)):
        if not isinstance(x, int) or isinstance(x, bool) or x < 0:
            raise CodecError(f"header field {name} must be a non-negative integer, not {x!r}")
    if not isinstance(sender, str) or not 0 < len(sender) <= 64:
        raise CodecError(f"header field sender must be a short string, not {sender!r}")
    return Header(run, sender, epoch, n), from_wire(kind, body)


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
        message = value
    else:
        if not isinstance(value, list) or len(value) > len(fields):
            raise CodecError(f"a {kind} message must be an array of at most {len(fields)} fields")
        message = {f: v for f, v in zip(fields, value) if v is not None}
    problem = validate(kind, message)
    if problem is not None:
        raise CodecError(f"bad {kind} message: {problem}")
    return message


# per field: (dtype, rank) for an array, or a type name ("int": a non-negative integer;
# "number" and "bool" are scalars; "list", "map", "str" containers whose insides the
# receiving process checks)
_FIELDS: dict[str, dict[str, tuple[str | tuple[str, ...], int] | str]] = {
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
    # float32 for Box action spaces, int64 for Discrete ones
    "action": {"seq": "int", "group": "int", "action": (("float32", "int64"), 2)},
    # factor M over the T·B samples; absent or nil for the first agent (M = 1)
    # parallel: a simultaneous preset's token, sent to every agent at once and straight back
    "token": {
        "iteration": "int",
        "order": "list",
        "position": "int",
        "factor": ("float64", 1),
        "parallel": "bool",
    },
    "report": {
        "iteration": "int",
        "traffic": "list",
        "returns": "list",
        "costs": "list",
        # the simulator's cost by position, one table per env group (simulator/diagnostics.py)
        "diagnostics": "list",
        "timing": "map",
        "stats": "map",
        "zid": "str",
        "peak_rss_mb": "number",
        "cpu_s": "number",
        "cpu_zenoh_s": "number",
        "cpu_split_s": "map",  # the node loop's CPU by activity (bus/traffic.py: CpuSplit)
        "refused": "map",
        "epoch": "int",
        "ready": "bool",
        "stalled": "map",  # a wait that timed out: {"what": str, "suspects": [names]}
    },
    "ctl": {"run": "str", "epoch": "int", "iteration": "int"},
    # a networked preset's message to the κ-hop neighbours, once per phase of an
    # iteration's update (node/networked/primal_dual.py): the actions of the rollout (int64) or the
    # score of every sample (float64)
    "peer": {"iteration": "int", "phase": "str", "data": (("float64", "int64"), 1)},
    # safe-dec-pg's message to its graph neighbours, once per iteration (node/networked/dec_pg.py):
    # its copy of the joint policy's parameters and its gradient tracker, one flat vector
    "consensus": {"iteration": "int", "phase": "str", "data": ("float64", 1)},
}
_REQUIRED = {
    "state": ("seq", "group", "state"),
    "action": ("seq", "group", "action"),
    "token": ("iteration", "order", "position"),
    "report": ("iteration",),
    "ctl": (),
    "peer": ("iteration", "phase", "data"),
    "consensus": ("iteration", "phase", "data"),
}
_SCALARS = {"list": list, "map": dict, "str": str, "bool": bool}
# the dtypes an array field admits, as dtype objects: comparing them is a C call, where
# ``dtype.name`` is a Python property that took 40 % of a state message's admission
_ARRAY_DTYPES = {
    want[0]: frozenset(np.dtype(d) for d in ((want[0],) if isinstance(want[0], str) else want[0]))
    for spec in _FIELDS.values()
    for want in spec.values()
    if not isinstance(want, str)
}


def validate(kind: str, message: dict) -> str | None:
    """Why a message is malformed (None when it is well formed): required fields, no unknown
    ones, integer counters, scalar and container types, array dtype and rank, one row per
    copy (state and action), finite numbers."""
    spec = _FIELDS.get(kind)
    if spec is None:
        return f"no message kind {kind!r}"
    missing = [f for f in _REQUIRED[kind] if f not in message]
    if missing:
        return f"missing field(s) {missing}"
    unknown = sorted(str(f) for f in message if f not in spec)
    if unknown:
        return f"unknown field(s) {unknown[:5]}"
    rows = None
    for name, value in message.items():
        want = spec[name]
        if kind in ("token",) and value is None:
            continue
        if isinstance(want, str):
            problem = _scalar_problem(name, want, value)
            if problem:
                return problem
            continue
        dtypes, rank = want
        if (
            not isinstance(value, np.ndarray)
            or value.dtype not in _ARRAY_DTYPES[dtypes]
            or value.ndim != rank
        ):
            got = (
                f"{value.dtype} rank {value.ndim}" if isinstance(value, np.ndarray) else type(value)
            )
            names = (dtypes,) if isinstance(dtypes, str) else dtypes
            return f"{name} must be a {' or '.join(names)} array of rank {rank}, not {got}"
        if kind in POSITIONAL:
            if rows is None:
                rows = len(value)
            elif len(value) != rows:
                return f"{name} has {len(value)} rows, the message's other arrays {rows}"
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            return f"{name} holds non-finite numbers"
    return None


def _scalar_problem(name: str, want: str, value) -> str | None:
    if want == "int":
        ok = isinstance(value, int) and not isinstance(value, bool) and value >= 0
        return None if ok else f"{name} must be a non-negative integer, not {value!r}"
    if want == "number":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if ok and np.isfinite(value) else f"{name} must be a finite number"
    ok = isinstance(value, _SCALARS[want])
    return None if ok else f"{name} must be a {want}, not {type(value).__name__}"


HEADER_ROOM = 128
REPORT_LIMIT = 1 << 20  # reports carry traffic rows and statistics, not task-shaped arrays
FLOAT_BYTES = 9  # a float in msgpack


def size_limits(
    keys,
    state_dims: Sequence[int],
    action_dims: Sequence[int],
    rows: int,
    samples: int,
    tags: int,
    consensus: int = 0,
) -> dict[str, int]:
    """The largest legitimate message per key of a run, in bytes: the encoded size of the
    largest body its kind can have for these shapes (``rows`` copies in the largest env
    group, ``samples`` per rollout), plus the header and ``tags`` integrity tags. Anything
    larger is refused as ``size`` before it is decoded (bus/guard.py)."""
    room = HEADER_ROOM + tag_room(tags)
    n = len(state_dims)
    limits = {}
    for j, dim in enumerate(state_dims):
        block = np.zeros((rows, dim), np.float32)
        flags, ones = np.zeros(rows, bool), np.zeros(rows, np.float32)
        body = [2**63, 2**63, block, ones, ones, flags, flags, block]
        limits[keys.state(j)] = len(encode(body)) + room
    for i, dim in enumerate(action_dims):
        body = [2**63, 2**63, np.zeros((rows, dim), np.int64)]  # int64: the wider dtype
        limits[keys.action(i)] = len(encode(body)) + room
    token = {
        "iteration": 2**63,
        "order": [2**63] * n,
        "position": 2**63,
        "factor": np.zeros(samples, np.float64),
        "parallel": True,
    }
    for who in [*range(n), "coordinator"]:
        limits[keys.token(who)] = len(encode(token)) + room
    peer = {"iteration": 2**63, "phase": "actions", "data": np.zeros(samples, np.float64)}
    for who in range(n):
        limits[keys.peer(who)] = len(encode(peer)) + room
        if consensus:
            body = {"iteration": 2**63, "phase": "consensus", "data": np.zeros(consensus)}
            limits[keys.consensus(who)] = len(encode(body)) + room
        limits[keys.report(who)] = REPORT_LIMIT
    # the simulator's also lists the return of every episode that ended and each agent's
    # cost of it: at most one episode per sample, so 400 agents outgrow a fixed limit
    limits[keys.report("sim")] = REPORT_LIMIT + FLOAT_BYTES * (n + 1) * samples
    return limits
