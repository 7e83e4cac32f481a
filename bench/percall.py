"""The node's two per-step calls that are ours, timed in one process: admitting a sealed
state message (``Guard.admit``: integrity tag, decode, schema, guard) and choosing an
action (``Learner.act``), on manyagent_ant_6x1's shapes at B = 16 and κ = 1.

    python -m bench.percall [--calls 3000] [--code DIR]

``--code DIR`` times another checkout's code (e.g. a ``git worktree`` of an earlier
commit) in this environment, for a before/after measured side by side.
"""

from __future__ import annotations

import argparse
import sys
import time


def _use_code(directory: str) -> None:
    """Import safehop's packages from ``directory``: an editable install's import hook
    would otherwise win over sys.path."""
    sys.meta_path = [f for f in sys.meta_path if "editable" not in getattr(f, "__module__", "")]
    sys.path.insert(0, directory)
    import bus

    if not bus.__file__.startswith(directory):
        raise SystemExit(f"--code {directory}: safehop's packages still load from {bus.__file__}")


def measure(calls: int) -> dict:
    import numpy as np
    import torch

    from bus.codec import encode
    from bus.guard import Guard
    from bus.integrity import Keyring, new_secret
    from bus.keys import KeySpace
    from bus.schema import Header, wrap
    from coordinator.config import load_config
    from node.agent.learner import make_learner

    torch.set_num_threads(1)
    keys, secret = KeySpace("percall"), new_secret()
    sim, guard = (
        Keyring.plain("sim/0", secret),
        Guard(keys, keyring=Keyring.plain("node/0", secret)),
    )
    key = keys.state(1)
    guard.expect(key, lambda _m, _h: None)
    rng, zeros, flags = np.random.default_rng(0), np.zeros(16, np.float32), np.zeros(16, bool)
    payloads = []
    for n in range(calls):
        body = {"seq": n, "group": 0, "state": rng.random((16, 27), dtype=np.float32),
                "reward": zeros, "cost": zeros, "terminated": flags, "done": flags}  # fmt: skip
        payloads.append(sim.seal(key, encode(wrap(Header(keys.tag, "sim/0", 0, n), "state", body))))
    start = time.perf_counter()
    for payload in payloads:
        if guard.admit("state", "1", key, payload) is None:
            raise RuntimeError(f"the guard refused a message: {dict(guard.refused)}")
    admit_us = (time.perf_counter() - start) / calls * 1e6
    cfg = load_config(None, {"task": "manyagent_ant_6x1", "preset": "scal-mappo-l", "kappa": 1})
    topology = cfg.topology()
    learner = make_learner(cfg, topology, 2)
    obs = rng.random((16, topology.input_dim(2)), dtype=np.float32)
    for _ in range(200):  # warm up
        learner.act(obs)
    start = time.perf_counter()
    for _ in range(calls):
        learner.act(obs)
    act_us = (time.perf_counter() - start) / calls * 1e6
    return {"admit_state_us": admit_us, "act_us": act_us}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=3000)
    parser.add_argument("--code", help="a checkout whose code to time instead of this one")
    args = parser.parse_args()
    if args.code:
        _use_code(args.code)
    row = measure(args.calls)
    where = args.code or "this checkout"
    print(f"{where}: admit a state message {row['admit_state_us']:.1f} µs, "
          f"act {row['act_us']:.1f} µs")  # fmt: skip


if __name__ == "__main__":
    main()
