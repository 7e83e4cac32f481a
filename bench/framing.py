"""Codec framing of one state and one action message of a task, header included: wire
bytes over the array bytes they carry; then what integrity adds (bus/integrity.py): the
bytes of the tags and the µs to seal and to open one message, with the plain run key and
with pairwise keys (one tag per receiver; a state's receivers are the nodes whose κ-hop
neighbourhood holds it). No Zenoh: the bytes a message takes on the wire.

    python -m bench.framing [--task manyagent_ant_6x1] [--copies 16 8] [--kappa 1]
"""

from __future__ import annotations

import argparse
import timeit
from functools import partial

import numpy as np

from bus.codec import encode, raw_size
from bus.integrity import Keyring
from bus.keys import KeySpace, run_id_from
from bus.schema import Header, to_wire, wrap
from deploy.security import keyrings
from simulator.catalog import make_topology, task_info

RUN = run_id_from("manyagent_ant_6x1-scal-mappo-l-s0-20261212-111500")  # a typical run id


def messages(task: str, copies: int) -> dict[str, tuple[dict, str]]:
    info = task_info(task)
    state = {
        "seq": 40_000,
        "group": 0,
        "state": np.zeros((copies, info["state_dims"][0]), np.float32),
        "reward": np.zeros(copies, np.float32),
        "cost": np.zeros(copies, np.float32),
        "terminated": np.zeros(copies, bool),
        "done": np.zeros(copies, bool),
    }
    action = {
        "seq": 40_000,
        "group": 0,
        "action": np.zeros((copies, info["action_dims"][0]), np.float32),
    }
    return {"state": (state, "sim/0"), "action": (action, "node/3")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="manyagent_ant_6x1")
    parser.add_argument("--copies", type=int, nargs="+", default=[16, 8])
    parser.add_argument("--kappa", type=int, default=1, help="for the pairwise receivers")
    args = parser.parse_args()
    keys = KeySpace(RUN)
    tag = keys.tag
    hoods = list(make_topology(args.task, "body", args.kappa).neighbourhoods)
    for copies in args.copies:
        for kind, (msg, sender) in messages(args.task, copies).items():
            raw = raw_size(msg)
            body = len(encode(to_wire(kind, msg)))
            payload = encode(wrap(Header(tag, sender, 0, 40_000), kind, msg))
            full = len(payload)
            print(
                f"{args.task} B={copies} {kind}: arrays {raw} B, body {body} B "
                f"({body / raw - 1:.1%}), with header {full} B ({full / raw - 1:.1%})"
            )
            key = keys.state(0) if kind == "state" else keys.action(3)
            print("   " + integrity_cost(keys, hoods, key, sender, payload, raw))


def integrity_cost(keys, hoods, key: str, sender: str, payload: bytes, raw: int) -> str:
    """Bytes and µs that sealing adds to ``payload`` on ``key``, plain and pairwise."""
    pairwise = {r.me: r for r in keyrings(keys, hoods).values()}
    rings = {"plain": (Keyring.plain(sender, bytes(32)), Keyring.plain("node/0", bytes(32)))}
    receiver = pairwise[sender].receivers[key][0]
    rings["pairwise"] = (pairwise[sender], pairwise[receiver])
    parts = []
    for name, (ring, reader) in rings.items():
        sealed = ring.seal(key, payload)
        seal_us = min(timeit.repeat(partial(ring.seal, key, payload), number=2000, repeat=5))
        open_us = min(timeit.repeat(partial(reader.open, key, sealed), number=2000, repeat=5))
        extra = len(sealed) - len(payload)
        receivers = len(ring.receivers.get(key, [])) if name == "pairwise" else 1
        parts.append(
            f"{name}: +{extra} B ({extra / raw:.1%}, {receivers} tag(s)), "
            f"seal {seal_us / 2000 * 1e6:.1f} µs, open {open_us / 2000 * 1e6:.1f} µs"
        )
    return "integrity " + "; ".join(parts)


if __name__ == "__main__":
    main()
