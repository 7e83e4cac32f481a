"""`safehop traffic`: measured messages and bytes per agent next to the analytic model.

Model, per node i over K iterations of T steps with the copies in G env groups: state
messages in = G·|N_i^κ| per step, plus the first state each time the cluster starts (S
starts: the first, and one per resume): G·|N_i^κ|·(K·T + S) in all; G actions out per step;
1 token in and 1 token out per iteration; under a networked preset also, per iteration and
phase of its update that goes to the κ-hop neighbours (primal-dual-ac: 2, safe-dec-pg: 1),
1 peer message out and |N_i^κ| − 1 in (none at κ = 0), and per phase that goes to the
graph neighbours (safe-dec-pg's consensus: 1), 1 consensus message out and deg(i) in.
Bytes are payload bytes, codec framing included. Counters are cumulative over resumes. A
crash recovery re-sends the states and actions of the iteration it repeats, so a recovered
run's counts exceed the model (honestly).
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

from bus.keys import ProcessId
from coordinator.rundir import TRAFFIC_FILE, load_run_config
from node.rules.registry import RULES


def traffic_report(run_dir: str | Path) -> dict:
    run_dir = Path(run_dir)
    path = run_dir / TRAFFIC_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} does not exist: only zenoh runs count traffic "
            "(`safehop train --transport zenoh`)"
        )
    cfg, _ = load_run_config(run_dir)
    topology = cfg.topology()
    task, kappa = topology.task, topology.kappa
    with path.open() as f:
        rows = list(csv.DictReader(f))
    iterations = max(int(r["iteration"]) for r in rows)
    steps = iterations * cfg.rollout_length
    groups = cfg.env_groups
    starts = max(int(r.get("starts") or 1) for r in rows if int(r["iteration"]) == iterations)
    sends = steps + starts  # states each node receives per neighbour and group
    totals: dict[tuple, list[int]] = defaultdict(lambda: [0, 0, 0])
    for r in rows:
        if int(r["iteration"]) == iterations:  # counters are cumulative
            key = (r["process"], r["direction"], r["kind"])
            totals[key][0] += int(r["messages"])
            totals[key][1] += int(r["bytes"])
            totals[key][2] += int(r.get("array_bytes") or 0)
    rule = RULES[cfg.preset_spec.update]
    peer_phases = len(rule.phases_on("peer")) * iterations
    mixing_phases = len(rule.phases_on("consensus")) * iterations
    links = cfg.consensus_links(topology) or [()] * task.n_agents
    agents = []
    for i in range(task.n_agents):
        proc = ProcessId.node(i).name
        hood = topology.neighbourhoods[i]

        def get(direction: str, kind: str, proc: str = proc) -> list[int]:
            return totals.get((proc, direction, kind), [0, 0])

        state_in, action_out = get("in", "state"), get("out", "action")
        token_in, token_out = get("in", "token"), get("out", "token")
        peer_in, peer_out = get("in", "peer"), get("out", "peer")
        mix_in, mix_out = get("in", "consensus"), get("out", "consensus")
        others, degree = len(hood) - 1, max(len(links[i]) - 1, 0)
        agents.append(
            {
                "agent": i,
                "neighbourhood": list(hood),
                "state_msgs_in": state_in[0],
                "state_msgs_in_model": groups * len(hood) * sends,
                "state_msgs_in_per_step": state_in[0] / sends,
                "state_bytes_in_per_step": state_in[1] / sends,
                "action_msgs_out": action_out[0],
                "action_msgs_out_model": groups * steps,
                "action_bytes_out_per_step": action_out[1] / steps,
                "token_msgs_in_per_iteration": token_in[0] / iterations,
                "token_msgs_out_per_iteration": token_out[0] / iterations,
                "token_bytes_out_per_iteration": token_out[1] / iterations,
                "peer_msgs_in": peer_in[0],
                "peer_msgs_in_model": peer_phases * others,
                "peer_msgs_out": peer_out[0],
                "peer_msgs_out_model": peer_phases if others else 0,
                "peer_bytes_in_per_step": peer_in[1] / steps,
                "consensus_msgs_in": mix_in[0],
                "consensus_msgs_in_model": mixing_phases * degree,
                "consensus_msgs_out": mix_out[0],
                "consensus_msgs_out_model": mixing_phases if degree else 0,
                "consensus_bytes_in_per_step": mix_in[1] / steps,
                "bytes_in_per_step": (
                    state_in[1] / sends + (token_in[1] + peer_in[1] + mix_in[1]) / steps
                ),
            }
        )
    for a in agents:
        a["matches_model"] = (
            a["state_msgs_in"] == a["state_msgs_in_model"]
            and a["action_msgs_out"] == a["action_msgs_out_model"]
            and a["token_msgs_in_per_iteration"] == 1
            and a["token_msgs_out_per_iteration"] == 1
            and a["peer_msgs_in"] == a["peer_msgs_in_model"]
            and a["peer_msgs_out"] == a["peer_msgs_out_model"]
            and a["consensus_msgs_in"] == a["consensus_msgs_in_model"]
            and a["consensus_msgs_out"] == a["consensus_msgs_out_model"]
        )
    return {
        "run": str(run_dir),
        "framing": _framing(totals),
        "task": task.name,
        "kappa": kappa,
        "iterations": iterations,
        "control_steps": steps,
        "starts": starts,
        "num_envs": cfg.num_envs,
        "env_groups": groups,
        "agents": agents,
    }


def _framing(totals: dict[tuple, list[int]]) -> dict:
    """Per kind of message sent: wire bytes over the array bytes they carry, minus 1."""
    out: dict[str, dict] = {}
    for kind in ("state", "action", "token", "peer", "consensus"):
        sent = [v for (_, direction, k), v in totals.items() if direction == "out" and k == kind]
        wire, arrays = sum(v[1] for v in sent), sum(v[2] for v in sent)
        if arrays:
            out[kind] = {"bytes": wire, "array_bytes": arrays, "overhead": wire / arrays - 1}
    return out


def format_report(rep: dict) -> str:
    lines = [
        f"{rep['run']}: {rep['task']}, kappa {rep['kappa']}, {rep['iterations']} "
        f"iterations x {rep['control_steps'] // rep['iterations']} steps, B = {rep['num_envs']} "
        f"in {rep['env_groups']} env groups",
        f"{'agent':>5} {'|N|':>4} {'state in/step':>13} {'model':>6} {'B in/step':>10} "
        f"{'act out/step':>12} {'B out/step':>10} {'tok in/it':>9} {'tok out/it':>10} "
        f"{'peer in/it':>10} {'mix in/it':>9} ok",
    ]
    for a in rep["agents"]:
        lines.append(
            f"{a['agent']:>5} {len(a['neighbourhood']):>4} {a['state_msgs_in_per_step']:>13.3f} "
            f"{rep['env_groups'] * len(a['neighbourhood']):>6} "
            f"{a['state_bytes_in_per_step']:>10.0f} "
            f"{a['action_msgs_out'] / rep['control_steps']:>12.3f} "
            f"{a['action_bytes_out_per_step']:>10.0f} "
            f"{a['token_msgs_in_per_iteration']:>9.2f} {a['token_msgs_out_per_iteration']:>10.2f} "
            f"{a['peer_msgs_in'] / rep['iterations']:>10.2f} "
            f"{a['consensus_msgs_in'] / rep['iterations']:>9.2f} "
            f"{'yes' if a['matches_model'] else 'NO'}"
        )
    for kind, f in rep["framing"].items():
        lines.append(
            f"{kind} messages sent: {f['bytes']} bytes for {f['array_bytes']} bytes of arrays "
            f"(codec framing {100 * f['overhead']:.1f}%)"
        )
    lines.append(
        "state in/step counts the run's initial state too: exactly G·|N|·(steps + 1) messages "
        "in all (G env groups)"
    )
    return "\n".join(lines)


def plot_bytes_vs_kappa(reports: list[dict], out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    by_task: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for rep in reports:
        mean = sum(a["bytes_in_per_step"] for a in rep["agents"]) / len(rep["agents"])
        by_task[rep["task"]].append((rep["kappa"], mean))
    for task, pts in by_task.items():
        pts.sort()
        ax.plot([k for k, _ in pts], [b for _, b in pts], marker="o", label=task)
    ax.set(xlabel="κ", ylabel="bytes received per agent per step", title="traffic against κ")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return Path(out)
