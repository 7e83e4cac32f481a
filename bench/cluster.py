"""Speed, traffic and memory of the Zenoh cluster against the in-process trainer and the
physics limit, side by side in one run (same task, B and rollout length, default profile).

    python -m bench.cluster [--tasks manyagent_ant_6x1 ...] [--envs 16] [--rollout 1000]
                            [--iterations 3] [--agents-per-process 1 3] [--json out.json]

Per task: physics-only env-steps/s (``mj_step`` on B copies, one core); in-process and
distributed rollout and end-to-end env-steps/s; the distributed per-step round trip
(simulator publishes a group's states -> holds all its actions) p50/p99 and the time the
simulator sat waiting; messages and bytes received per agent per step (the worst node and
the mean); codec framing over the array payload; peak RSS and CPU seconds per iteration
per process, the part of that CPU spent in Zenoh's own threads, and each node loop's CPU
by activity (node/process.py); the bound the CPU alone puts on the end-to-end speed, and
mj_step's speed inside the cluster over its speed alone. Each run has a fresh
interpreter, so the coordinator's numbers are its own. The first iteration of each run
warms up and is left out, of the speeds and of the CPU (start-up included).
``--agents-per-process`` adds, for the first task, Zenoh runs
whose node processes host k agents each (the agents keep their own keys and messages, so
the traffic is the same; what changes is how many processes share the cores).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bench.physics import bench_task, machine
from coordinator.cluster import free_endpoint
from coordinator.config import load_config
from coordinator.rundir import RESOURCES_FILE
from coordinator.runners import start_run
from coordinator.traffic import traffic_report
from simulator.catalog import task_info

TARGETS = {  # issue #20's
    "zenoh_rollout_over_physics": 0.85,
    "zenoh_end_to_end_over_physics": 0.6,
    "zenoh_end_to_end_over_inproc": 0.95,
    "coordinator_cpu_over_sim": 0.25,
    "peak_rss_mb_per_node": 350,
    "peak_rss_mb_coordinator": 300,
    "framing_overhead": 0.10,
}


@dataclass(frozen=True)
class SpeedRun:
    """One timed run: a transport on a task, B copies in ``groups`` env groups, and (Zenoh)
    ``per_process`` agents per node process."""

    transport: str
    task: str
    envs: int
    rollout: int
    iterations: int
    groups: int = 1
    per_process: int = 1
    stack: bool = False  # stack_agents on both transports (in-process: every agent in one)


def run_speed_alone(spec: SpeedRun) -> dict:
    """``run_speed`` in a fresh interpreter: the run's coordinator is then a process of its
    own, whose CPU time and peak RSS hold nothing of the runs before it."""
    arg = json.dumps(asdict(spec))
    child = subprocess.run(
        [sys.executable, "-m", "bench.cluster", "--child", arg],
        capture_output=True,
        text=True,
    )
    if child.returncode != 0:
        raise RuntimeError(f"bench.cluster child {arg} failed:\n{child.stderr[-4000:]}")
    return json.loads(child.stdout.splitlines()[-1])


def run_speed(spec: SpeedRun) -> dict:
    cfg = load_config(
        None,
        {
            "transport": spec.transport,
            "task": spec.task,
            "num_envs": spec.envs,
            "env_groups": spec.groups,
            "agents_per_process": spec.per_process,
            "stack_agents": spec.stack,
            "rollout_length": spec.rollout,
            "steps": spec.iterations * spec.envs * spec.rollout,
            "endpoint": free_endpoint(),
        },
    )
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / f"bench-{spec.transport}"
        rows = start_run(cfg, run_dir).run(progress=False)
        out = _speed(rows[1:] if len(rows) > 1 else rows, spec.envs * spec.rollout)
        out["transport"], out["env_groups"] = spec.transport, spec.groups
        out["agents_per_process"] = spec.per_process
        if spec.transport == "zenoh":
            out.update(_cluster_measures(run_dir, rows[1:] or rows))
            split = out["node_loop_cpu_s_per_iteration"]
            out.update(_cpu_limit(out["cpu_s_per_iteration"], split, spec))
    return out


def _speed(rows: list[dict], per_iteration: int) -> dict:
    # sums, not per-row means: a node reports once its critics are done, which may fall
    # into the next rollout, so single rows can shift time between them
    rollout_s = sum(r["rollout_s"] for r in rows)
    wall_s = sum(r["wall_time_s"] for r in rows)
    steps = per_iteration * len(rows)
    out = {
        "rollout_env_steps_per_s": round(steps / rollout_s),
        "end_to_end_env_steps_per_s": round(steps / wall_s),
        "iteration_s": round(wall_s / len(rows), 2),
    }
    if all("cpu_s" in r for r in rows):  # the in-process trainer's, every thread of it
        out["cpu_s_per_iteration"] = round(sum(r["cpu_s"] for r in rows) / len(rows), 2)
    return out


def _cluster_measures(run_dir: Path, rows: list[dict]) -> dict:
    rep = traffic_report(run_dir)
    agents = rep["agents"]
    resources = json.loads((run_dir / RESOURCES_FILE).read_text())
    rss = resources["peak_rss_mb"]
    nodes = [v for k, v in rss.items() if k.startswith("node")]  # node_i and nodes_a-b
    framing = rep["framing"]
    wire = sum(f["bytes"] for f in framing.values())
    arrays = sum(f["array_bytes"] for f in framing.values())
    cpu, zenoh_cpu, split, n_iter = _steady_cpu(resources)
    return {
        # the simulator's time in mj_step over the rollout's wall time: how close the
        # rollout came to the physics limit at the CPU speed of that very moment
        "sim_physics_share": round(
            sum(r["sim_physics_s"] for r in rows) / sum(r["rollout_s"] for r in rows), 3
        ),
        # wall seconds in mj_step per iteration: against the physics-only bench, how much
        # the work on the sibling core slows the physics itself
        "sim_physics_s_per_iteration": round(sum(r["sim_physics_s"] for r in rows) / len(rows), 3),
        "cpu_s_per_iteration": _per_role(cpu, n_iter),
        # of which in Zenoh's own threads (routing in the coordinator, links everywhere)
        "zenoh_cpu_s_per_iteration": _per_role(zenoh_cpu, n_iter),
        "coordinator_cpu_over_sim": round(cpu["coordinator"] / cpu["sim"], 3),
        # the node loops' own thread, by activity (node/process.py), all nodes together
        "node_loop_cpu_s_per_iteration": _split_per_iteration(split, n_iter),
        "step_rtt_p50_ms": round(float(np.mean([r["step_rtt_p50_ms"] for r in rows])), 2),
        "step_rtt_p99_ms": round(float(np.mean([r["step_rtt_p99_ms"] for r in rows])), 2),
        "sim_wait_s_per_iteration": round(float(np.mean([r["sim_wait_s"] for r in rows])), 2),
        "state_msgs_in_per_agent_step_max": max(a["state_msgs_in_per_step"] for a in agents),
        "bytes_in_per_agent_step_max": round(max(a["bytes_in_per_step"] for a in agents)),
        "bytes_in_per_agent_step_mean": round(
            float(np.mean([a["bytes_in_per_step"] for a in agents]))
        ),
        "action_bytes_out_per_agent_step": round(
            float(np.mean([a["action_bytes_out_per_step"] for a in agents]))
        ),
        "counts_match_model": all(a["matches_model"] for a in agents),
        "framing_overhead": {k: round(f["overhead"], 4) for k, f in framing.items()}
        | {"all": round(wire / arrays - 1, 4)},
        "peak_rss_mb": {
            "node_max": max(nodes),
            "node_processes": len(nodes),
            # every process's peak at once: an upper bound of the cluster's footprint
            "cluster_sum": round(sum(v for v in rss.values() if v)),
            "sim": rss.get("sim"),
            "coordinator": rss.get("coordinator"),
        },
    }


def _steady_cpu(resources: dict) -> tuple[dict, dict, dict, int]:
    """CPU-s per process, of Zenoh's threads, and of each node loop by activity, grown
    since the first iteration (the processes' start-up and the warm-up left out), and the
    iterations they cover."""
    first, n_iter = resources.get("at_first_iteration"), resources["iteration"]
    now = (resources["cpu_s"], resources["cpu_zenoh_s"], resources.get("cpu_split_s", {}))
    if not first or n_iter <= first["iteration"]:
        return (*now, n_iter)

    def grown(later: dict, earlier: dict) -> dict:
        return {k: v - earlier.get(k, 0.0) for k, v in later.items()}

    split = {n: grown(parts, first["cpu_split_s"].get(n, {})) for n, parts in now[2].items()}
    cpu, zenoh_cpu = grown(now[0], first["cpu_s"]), grown(now[1], first["cpu_zenoh_s"])
    return cpu, zenoh_cpu, split, n_iter - first["iteration"]


def _split_per_iteration(splits: dict, n_iter: int) -> dict:
    total: dict[str, float] = {}
    for split in splits.values():
        for activity, seconds in split.items():
            total[activity] = total.get(activity, 0.0) + seconds
    return {a: round(s / n_iter, 3) for a, s in sorted(total.items(), key=lambda x: -x[1])}


def _cpu_limit(cpu: dict, split: dict, spec: SpeedRun) -> dict:
    """What the CPU alone allows: on a machine whose every core is busy, an iteration
    takes at least its CPU-seconds over the cores, however well the processes overlap. A
    ratio target above this bound needs less CPU per step, not better scheduling."""
    cores = os.cpu_count() or 1
    steps = spec.envs * spec.rollout
    agents = task_info(spec.task)["agents"]
    per_agent_step = 1000 / (agents * spec.rollout)  # CPU-s per iteration -> ms
    return {
        "cores": cores,
        "cpu_limit_end_to_end_env_steps_per_s": round(cores * steps / sum(cpu.values())),
        "node_cpu_ms_per_agent_step": round(cpu["nodes"] * per_agent_step, 3),
        "node_loop_cpu_ms_per_agent_step": {
            a: round(s * per_agent_step, 3) for a, s in split.items()
        },
    }


def _per_role(seconds: dict, n_iter: int) -> dict:
    nodes = sum(v for k, v in seconds.items() if k.startswith("node"))
    return {
        "sim": round(seconds["sim"] / n_iter, 2),
        "nodes": round(nodes / n_iter, 2),
        "coordinator": round(seconds["coordinator"] / n_iter, 2),
    }


def bench(
    task: str,
    envs: int,
    rollout: int,
    iterations: int,
    groups: list[int],
    per_process: tuple[int, ...] = (1,),
    stack: bool = False,
) -> dict:
    """One task's runs. A task without MuJoCo physics (the wireless grid) has no
    physics-only speed, so its ratios are the cluster's against the in-process trainer's."""
    physics = contended = None
    if task_info(task)["dt"] is not None:
        physics = bench_task(task, envs, 300)["mj_step_env_steps_per_s"]
        with busy_sibling():
            contended = bench_task(task, envs, 300)["mj_step_env_steps_per_s"]
    inproc = run_speed_alone(SpeedRun("inproc", task, envs, rollout, iterations, stack=stack))
    out = {
        "task": task,
        "physics_only_env_steps_per_s": physics,
        "physics_only_with_busy_second_core": contended,
        "inproc": inproc,
    }
    runs = [(g, 1) for g in groups] + [(1, k) for k in per_process if k != 1]
    for g, k in runs:
        zenoh = run_speed_alone(SpeedRun("zenoh", task, envs, rollout, iterations, g, k, stack))
        name = f"g{g}" if k == 1 else f"g{g}_k{k}"
        out[f"zenoh_{name}"] = zenoh
        out[f"ratios_{name}"] = _ratios(zenoh, inproc, physics, envs * rollout)
    return out


def _ratios(zenoh: dict, inproc: dict, physics: float | None, per_iteration: int) -> dict:
    out = {
        "zenoh_end_to_end_over_inproc": round(
            zenoh["end_to_end_env_steps_per_s"] / inproc["end_to_end_env_steps_per_s"], 3
        ),
        # the whole cluster's CPU (simulator, nodes, coordinator and its router) per
        # iteration over the in-process trainer's for the same iteration
        "zenoh_cpu_over_inproc": round(
            sum(zenoh["cpu_s_per_iteration"].values()) / inproc["cpu_s_per_iteration"], 3
        ),
    }
    if physics is None:
        return out
    return {
        "inproc_rollout_over_physics": round(inproc["rollout_env_steps_per_s"] / physics, 3),
        "zenoh_rollout_over_physics": round(zenoh["rollout_env_steps_per_s"] / physics, 3),
        "zenoh_end_to_end_over_physics": round(zenoh["end_to_end_env_steps_per_s"] / physics, 3),
        **out,
        "cpu_limit_end_to_end_over_physics": round(
            zenoh["cpu_limit_end_to_end_env_steps_per_s"] / physics, 3
        ),
        # mj_step's speed inside the cluster over its speed alone: the rollout's ceiling
        # on a machine whose cores share one physical core
        "physics_in_cluster_over_physics": round(
            per_iteration / zenoh["sim_physics_s_per_iteration"] / physics, 3
        ),
    }


@contextlib.contextmanager
def busy_sibling():
    """A process spinning on the other core: what the simulator's physics runs next to in
    a cluster (on this machine the two cores are hyper-threads of one)."""
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        yield
    finally:
        spin.kill()
        spin.wait()


def scaling(results: list[dict]) -> dict:
    """At the same κ and per-agent state size (the Nx1 ants): the worst node's received
    bytes per step across agent counts."""
    dims = {r["task"]: tuple(task_info(r["task"])["state_dims"][:1]) for r in results}
    first = dims[results[0]["task"]]
    worst = {
        r["task"]: r["zenoh_g1"]["bytes_in_per_agent_step_max"]
        for r in results
        if dims[r["task"]] == first
    }
    lo, hi = min(worst.values()), max(worst.values())
    return {"bytes_in_per_agent_step_max": worst, "max_over_min": round(hi / lo, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--tasks",
        nargs="+",
        default=[
            "manyagent_ant_6x1",
            "manyagent_ant_2x3",
            "manyagent_ant_12x1",
            "manyagent_ant_24x1",
        ],
    )
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--rollout", type=int, default=1000)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument(
        "--groups", type=int, nargs="+", default=[1, 2], help="env groups of the first task"
    )
    parser.add_argument(
        "--agents-per-process",
        type=int,
        nargs="+",
        default=[1],
        help="agents per node process in the first task's runs (G = 1)",
    )
    parser.add_argument(
        "--stack",
        action="store_true",
        help="stack_agents on both transports; the in-process trainer then stacks every agent, "
        "as a node process hosting all of them does (--agents-per-process N)",
    )
    parser.add_argument("--json")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # one run_speed, as JSON args
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_speed(SpeedRun(**json.loads(args.child)))))
        return
    results = []
    for k, task in enumerate(args.tasks):
        groups, per = (args.groups, args.agents_per_process) if k == 0 else ([1], (1,))
        results.append(
            bench(task, args.envs, args.rollout, args.iterations, groups, per, args.stack)
        )
        print(json.dumps(results[-1], indent=2), flush=True)
    out = {
        "machine": machine(),
        "envs": args.envs,
        "rollout": args.rollout,
        "iterations": args.iterations,
        "kappa": 1,
        "stack_agents": args.stack,
        "targets": TARGETS,
        "results": results,
        "scaling": scaling(results),
    }
    print(json.dumps(out["scaling"], indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
