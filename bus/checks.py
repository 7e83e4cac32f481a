"""The receivers' checks of a message's body against the run it belongs to, past its
schema (bus/schema.py): env groups and steps, a neighbour's peer or consensus values, the
update token, the reports to the coordinator. Each factory returns the ``check(msg,
header)`` the guard runs (bus/guard.py), naming the problem or returning None."""

from __future__ import annotations

from bus.schema import Header


def group_problem(message: dict, sizes: list[int], last_seq: int) -> str | None:
    """Why a state or action message does not fit a run whose env groups have ``sizes``
    copies and whose steps end at ``last_seq``: seq, group and the rows of its arrays."""
    seq, group = message["seq"], message["group"]
    if seq > last_seq:
        return f"step {seq} is past the run's last step {last_seq}"
    if group >= len(sizes):
        return f"env group {group} does not exist (the run has {len(sizes)})"
    rows = len(message.get("state", message.get("action")))
    if rows != sizes[group]:
        return f"{rows} rows, env group {group} has {sizes[group]} copies"
    return None


def columns_problem(message: dict, field: str, columns: int) -> str | None:
    value = message.get(field)
    if value is not None and value.shape[1] != columns:
        return f"{field} has {value.shape[1]} columns, this task's {columns}"
    return None


def peer_check(samples: int, n_actions: int, last_iteration: int, phases: tuple[str, ...]):
    """The receiver's check of a neighbour's peer message: a phase of the update (one of
    ``phases``), an iteration of the run, one value per sample, actions that exist."""

    def check(msg: dict, _header) -> str | None:
        phase, data = msg["phase"], msg["data"]
        if phase not in phases:
            return f"phase {phase!r} is not one of {', '.join(phases)}"
        if not 1 <= msg["iteration"] <= last_iteration:
            return f"iteration {msg['iteration']} is outside the run's 1..{last_iteration}"
        if len(data) != samples:
            return f"{len(data)} values, a rollout has {samples} samples"
        if phase == "actions" and (
            data.dtype.kind != "i" or len(data) and not 0 <= data.min() <= data.max() < n_actions
        ):
            return f"actions must be integers in 0..{n_actions - 1}"
        if phase == "scores" and data.dtype.kind != "f":
            return "scores must be floats"
        return None

    return check


def consensus_check(values: int, last_iteration: int):
    """The receiver's check of a graph neighbour's consensus message: its phase, an
    iteration of the run, a copy and a tracker of the joint policy's size."""

    def check(msg: dict, _header) -> str | None:
        if msg["phase"] != "consensus":
            return f"phase {msg['phase']!r} is not consensus"
        if not 1 <= msg["iteration"] <= last_iteration:
            return f"iteration {msg['iteration']} is outside the run's 1..{last_iteration}"
        if len(msg["data"]) != values:
            return f"{len(msg['data'])} values, a copy and a tracker hold {values}"
        return None

    return check


def token_check(receiver: int | str, n: int, samples: int):
    """The receiver's check of the update token (a guard check): a permutation of the n
    agents, the receiver's turn in it, sent by its predecessor, a factor per sample."""

    def check(msg: dict, header: Header) -> str | None:
        order, pos, factor = msg["order"], msg["position"], msg.get("factor")
        if sorted(order) != list(range(n)):
            return f"order {order!r} is not a permutation of the {n} agents"
        if msg.get("parallel"):
            return _parallel_problem(receiver, order, pos, factor, header)
        turn = order[pos] if pos < n else "coordinator"
        if turn != receiver:
            return f"position {pos} of order {order} is not {receiver}'s turn"
        sender = f"node/{order[pos - 1]}" if pos > 0 else "coordinator"
        if header.sender != sender:
            return f"the token at position {pos} comes from {sender}, not {header.sender}"
        if factor is not None and len(factor) != samples:
            return f"factor has {len(factor)} samples, a rollout {samples}"
        if (factor is None) != (pos == 0):
            return "only the first agent's token has no factor"
        return None

    return check


def _parallel_problem(receiver, order: list, pos: int, factor, header: Header) -> str | None:
    """A simultaneous update: the coordinator hands agent order[pos] its token, which comes
    straight back from it with position pos + 1; no factor travels."""
    if factor is not None:
        return "a parallel token carries no factor"
    if receiver == "coordinator":
        sender = f"node/{order[pos - 1]}" if 0 < pos <= len(order) else None
    else:
        sender = "coordinator" if pos < len(order) and order[pos] == receiver else None
    if sender is None:
        return f"position {pos} of order {order} is not {receiver}'s parallel token"
    if header.sender != sender:
        return f"the parallel token at position {pos} comes from {sender}, not {header.sender}"
    return None


# what a message may add to its body: the header ([run, sender ≤ 64 chars, epoch, n]) and
# msgpack's framing, with room to spare
SIM_REPORT_FIELDS = ("returns", "costs", "traffic")
NODE_REPORT_FIELDS = ("stats", "zid", "traffic")


def _diagnostics_problem(parts, bins: int) -> str | None:
    if not isinstance(parts, list) or not all(isinstance(p, dict) for p in parts):
        return "diagnostics must be a list of one table per env group"
    for p in parts:
        if not (_numbers(p.get("cost")) and _numbers(p.get("steps")) and _numbers(p.get("end_x"))):
            return "diagnostics need cost, steps and end_x as lists of numbers"
        if len(p["cost"]) != bins or len(p["steps"]) != bins:
            return f"diagnostics need {bins} cost and step bins"
    return None


def _numbers(values) -> bool:
    return isinstance(values, list) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in values
    )


def report_check(fields: tuple[str, ...], bins: int | None = None):
    """The guard's check of a report to the coordinator: ready, a stall, or an iteration
    report with ``fields`` (returns and costs as lists of numbers; with ``bins``, the
    simulator's cost by position: per env group ``bins`` costs and steps and the episodes'
    end positions)."""

    def check(msg: dict, _header) -> str | None:
        if msg.get("ready"):
            return None
        if "stalled" in msg:
            stalled = msg["stalled"]
            suspects = stalled.get("suspects")
            if not isinstance(stalled.get("what"), str) or not isinstance(suspects, list):
                return "a stall report needs what (a string) and suspects (a list)"
            return None
        missing = [f for f in fields if f not in msg]
        if missing:
            return f"an iteration report needs {missing}"
        lists = [msg["returns"], *msg["costs"]] if "returns" in fields else []
        if not all(_numbers(x) for x in lists):
            return "returns and costs must be lists of numbers"
        if bins is not None and "diagnostics" in msg:
            return _diagnostics_problem(msg["diagnostics"], bins)
        return None

    return check
