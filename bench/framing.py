"""Codec framing of one state and one action message of a task, header included: wire
bytes over the array bytes they carry. No Zenoh: the bytes a message takes on the wire.

    python -m bench.framing [--task manyagent_ant_6x1] [--copies 16 8]
"""

from __future__ import annotations

import argparse

import numpy as np

from bus.codec import encode, raw_size
from bus.keys import KeySpace, run_id_from
from bus.schema import Header, to_wire, wrap
from simulator.catalog import task_info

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
    args = parser.parse_args()
    tag = KeySpace(RUN).tag
    for copies in args.copies:
        for kind, (msg, sender) in messages(args.task, copies).items():
            raw = raw_size(msg)
            body = len(encode(to_wire(kind, msg)))
            full = len(encode(wrap(Header(tag, sender, 0, 40_000), kind, msg)))
            print(
                f"{args.task} B={copies} {kind}: arrays {raw} B, body {body} B "
                f"({body / raw - 1:.1%}), with header {full} B ({full / raw - 1:.1%})"
            )


if __name__ == "__main__":
    main()
