"""The Zenoh cluster with real OS processes on loopback: equivalence with the in-process
trainer, exact message counts (our counters and the router's admin space), process life
cycle, and a node that never appears."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from coordinator.rundir import RunDir
from coordinator.runners import start_run
from coordinator.traffic import traffic_report
from simulator.graph import make_graph
from simulator.tasks import make_task
from tests.cluster_util import ROOT, cfg, deterministic, free_endpoint, kill_all, processes_of_run

CLI = [sys.executable, "-m", "coordinator.cli"]


def test_zenoh_cluster_equals_inproc_bitwise(tmp_path):
    start_run(cfg("zenoh"), tmp_path / "zenoh").run(progress=False)
    start_run(cfg("inproc"), tmp_path / "inproc").run(progress=False)
    z, i = RunDir(tmp_path / "zenoh"), RunDir(tmp_path / "inproc")
    assert len(z.read_metrics()) == 2
    assert deterministic(z.read_metrics()) == deterministic(i.read_metrics())
    learners = i.load_checkpoint()["runner"]["learners"]
    for agent, ref in enumerate(learners):
        got = torch.load(tmp_path / "zenoh" / "nodes" / f"agent_{agent}.pt", weights_only=False)
        for net in ("actor", "critic", "cost_critic"):
            for k in ref[net]:
                assert torch.equal(got[net][k], ref[net][k]), (agent, net, k)
        assert got["lagrange"] == ref["lagrange"]
    for name in ("sim.log", "node_0.log", "node_1.log", "trainer.log"):
        assert (tmp_path / "zenoh" / "logs" / name).is_file()


@pytest.mark.parametrize("kappa", [0, 1, 2, 5])
def test_state_messages_per_step_equal_the_neighbourhood(tmp_path, kappa):
    over = {"task": "manyagent_ant_6x1", "num_envs": 2, "rollout_length": 10, "steps": 40}
    over.update({"kappa": kappa} if kappa < 5 else {"preset": "mappo-l"})
    run = tmp_path / f"k{kappa}"
    start_run(cfg("zenoh", **over), run).run(progress=False)
    rep = traffic_report(run)
    graph = make_graph(make_task("manyagent_ant_6x1"))
    assert rep["kappa"] == kappa and rep["control_steps"] == 20  # 40 env steps = 2 x 2 x 10
    for a in rep["agents"]:
        hood = graph.neighbourhood(a["agent"], kappa)
        assert a["neighbourhood"] == list(hood)
        # one per step and env group (2 here), plus the first state
        assert a["state_msgs_in"] == 2 * len(hood) * (20 + 1)
        assert a["action_msgs_out"] == 2 * 20
        assert a["token_msgs_in_per_iteration"] == a["token_msgs_out_per_iteration"] == 1
        assert a["matches_model"]
    # independent of our counters: what the router says each node subscribed to
    subs = json.loads((run / "subscriptions.json").read_text())
    prefix = f"safehop/{run.name}"
    for i in range(6):
        state_keys = [k for k in subs[f"node_{i}"] if "/state/" in k]
        assert sorted(state_keys) == sorted(
            f"{prefix}/state/{j}" for j in graph.neighbourhood(i, kappa)
        ), (i, subs)
        assert f"{prefix}/token/{i}" in subs[f"node_{i}"]
    png = tmp_path / "bytes_vs_kappa.png"
    out = subprocess.run(
        CLI + ["traffic", str(run), "--json", "--plot", str(png)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0 and json.loads(out.stdout)["agents"][0]["matches_model"]
    assert png.stat().st_size > 0


def _train_cmd(run_dir, endpoint, steps):
    return CLI + [
        "train",
        "--task",
        "manyagent_ant_6x1",
        "--num-envs",
        "2",
        "--rollout-length",
        "20",
        "--steps",
        str(steps),
        "--endpoint",
        endpoint,
        "--set",
        "learner.minibatches=2",
        "--set",
        "learner.epochs=1",
        "--run-dir",
        str(run_dir),
    ]


def test_six_agents_through_safehop_train_with_eight_processes(tmp_path):
    run = tmp_path / "six"
    proc = subprocess.Popen(
        _train_cmd(run, free_endpoint(), 120),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen = 0
    while proc.poll() is None:
        seen = max(seen, len(processes_of_run(run.name)))
        time.sleep(0.2)
    out, err = proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert seen == 8  # safehop train (the coordinator), the simulator, six nodes
    assert processes_of_run(run.name) == []
    assert len(RunDir(run).read_metrics()) == 3
    assert (run / "curves.png").is_file() and (run / "traffic.csv").is_file()


# A shell without job control starts background commands with SIGINT ignored, and Python
# then installs no KeyboardInterrupt handler: under `./.ci/run &` the Ctrl-C below would be
# lost. Reset it to the default before exec (the PID stays, so the signal reaches the CLI).
DEFAULT_SIGINT = [
    sys.executable,
    "-c",
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.argv[1], sys.argv[1:])",
]


def test_sigint_mid_rollout_leaves_no_process(tmp_path):
    run = tmp_path / "interrupted"
    proc = subprocess.Popen(
        DEFAULT_SIGINT + _train_cmd(run, free_endpoint(), 4000),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_connected(run, proc, "node_5")
        time.sleep(3.0)  # the rollout is under way
        assert len(processes_of_run(run.name)) == 8
        proc.send_signal(2)  # SIGINT, as Ctrl-C
        assert proc.wait(timeout=30) == 130, "the run was not interrupted"
        time.sleep(0.5)
        assert processes_of_run(run.name) == []
    finally:
        kill_all(processes_of_run(run.name))
        proc.kill()


def test_coordinator_killed_mid_rollout_takes_every_child_with_it(tmp_path):
    # SIGKILL: no handler and no clean-up in the coordinator; the children must notice
    # (the kernel's parent-death signal) and exit by themselves, router gone and all
    run = tmp_path / "killed"
    proc = subprocess.Popen(
        _train_cmd(run, free_endpoint(), 4000),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait_connected(run, proc, "node_5")
        time.sleep(3.0)  # the rollout is under way
        children = [pid for pid in processes_of_run(run.name) if pid != proc.pid]
        assert len(children) == 7
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 20
        while processes_of_run(run.name) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert processes_of_run(run.name) == [], "a child outlived its coordinator by 20 s"
    finally:
        kill_all(processes_of_run(run.name))
        proc.kill()


def _wait_connected(run, proc, log_name, timeout=90.0):
    log = run / "logs" / f"{log_name}.log"
    deadline = time.monotonic() + timeout
    while not log.exists() or "connected" not in log.read_text():
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.2)


def _by_hand(run, endpoint, settings, agents):
    """`safehop coordinator`, then `safehop sim` and `safehop node` for ``agents``, each a
    separate process as if started in separate shells."""
    sets = [
        x
        for kv in ['task="manyagent_ant_2x3"', "num_envs=2", "rollout_length=10", *settings]
        for x in ("--set", kv)
    ]
    coord = subprocess.Popen(
        CLI
        + ["coordinator", "--run-dir", str(run), "--endpoint", endpoint, "--no-progress", *sets],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    common = ["--connect", endpoint, "--run", run.name]
    roles = [["sim", *common]] + [["node", "--agent", str(i), *common] for i in agents]
    helpers = [
        subprocess.Popen(
            CLI + r, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        for r in roles
    ]
    return coord, helpers


def test_node_that_never_appears_fails_the_run_naming_it(tmp_path):
    run = tmp_path / "missing"
    coord, helpers = _by_hand(run, free_endpoint(), ["steps=20", "startup_timeout_s=15"], [0])
    try:
        start = time.monotonic()
        _, err = coord.communicate(timeout=60)
        assert coord.returncode == 1
        assert "node/1" in err and f"safehop/{run.name}/alive/node/1" in err
        assert "never appeared within 15 s" in err
        assert "node/0" not in err.split("never appeared")[0].split("coordinator:")[-1]
        assert time.monotonic() - start < 30
        assert (run / "config.toml").is_file()
    finally:
        for p in [coord, *helpers]:
            p.kill()
            p.wait()


def test_cluster_assembled_by_hand_completes(tmp_path):
    run = tmp_path / "byhand"
    coord, helpers = _by_hand(run, free_endpoint(), ["steps=40", "learner.minibatches=2"], [0, 1])
    try:
        _, err = coord.communicate(timeout=120)
        assert coord.returncode == 0, err[-2000:]
        for h in helpers:
            log, _ = h.communicate(timeout=30)
            assert h.returncode == 0 and "finished" in log, log[-2000:]
        assert len(RunDir(run).read_metrics()) == 2
        assert traffic_report(run)["agents"][1]["matches_model"]
    finally:
        for p in [coord, *helpers]:
            p.kill()


def test_a_node_that_stops_acting_fails_the_step_naming_it_once_restarts_run_out(tmp_path):
    run = tmp_path / "stalled"
    cmd = _train_cmd(run, free_endpoint(), 4000) + [
        "--set",
        "step_timeout_s=4",
        "--set",
        "rollout_length=2000",
        "--set",
        "max_restarts=0",  # a stall is recovered from like a lost process, up to this
    ]  # one long rollout
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        log5 = run / "logs" / "node_5.log"
        deadline = time.monotonic() + 90
        while not log5.exists() or "acting" not in log5.read_text():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.2)
        time.sleep(1.0)  # mid-rollout
        node5 = [
            p
            for p in processes_of_run(run.name)
            if b"--agent\x005\x00" in Path(f"/proc/{p}/cmdline").read_bytes()
        ]
        assert len(node5) == 1
        os.kill(node5[0], signal.SIGSTOP)  # alive, but never acts again
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 1
        assert "no action for step" in err and "agent(s) [5]" in err
        assert f"safehop/{run.name}/action/5" in err and "after 0 restart(s)" in err
        time.sleep(0.5)
        assert processes_of_run(run.name) == []
    finally:
        kill_all(processes_of_run(run.name))
        proc.kill()


def test_a_simultaneous_preset_hands_every_agent_its_token_at_once(tmp_path):
    """IPPO (simultaneous, M ≡ 1): the coordinator sends every agent a token and each comes
    straight back, so no agent waits for another; the numbers equal the in-process run."""
    start_run(cfg("zenoh", preset="ippo"), tmp_path / "zenoh").run(progress=False)
    start_run(cfg("inproc", preset="ippo"), tmp_path / "inproc").run(progress=False)
    z, i = RunDir(tmp_path / "zenoh"), RunDir(tmp_path / "inproc")
    assert deterministic(z.read_metrics()) == deterministic(i.read_metrics())
    rows = z.read_traffic()
    last = max(int(r["iteration"]) for r in rows)
    sent = {
        (r["process"], r["peer"])
        for r in rows
        if int(r["iteration"]) == last and r["kind"] == "token" and r["direction"] == "out"
    }
    # both nodes send their token to the coordinator, never to each other
    assert sent == {
        ("node_0", "coordinator"),
        ("node_1", "coordinator"),
        ("coordinator", "0"),
        ("coordinator", "1"),
    }
    for a in traffic_report(tmp_path / "zenoh")["agents"]:
        assert a["token_msgs_in_per_iteration"] == a["token_msgs_out_per_iteration"] == 1


def test_a_process_subscribed_to_many_keys_gets_no_python_thread_per_subscription():
    # zenoh-python's default runs each subscription's callback on a thread of its own: a
    # host of 23 agents had ~270, and every message crossed two threads (bus/session.py)
    import threading

    from bus.keys import KeySpace
    from bus.session import Bus, RawSession

    endpoint, keys = free_endpoint(), KeySpace("threads")
    with Bus(keys, "router", endpoint, sender="coordinator") as bus:
        before = threading.active_count()
        for i in range(30):
            bus.subscribe(keys.state(i))
        outsider = RawSession("client", endpoint)
        try:
            deadline = time.monotonic() + 30
            while bus.inbox.qsize() < 30 and time.monotonic() < deadline:
                for i in range(30):  # until every subscription has delivered a sample
                    outsider.put(keys.state(i), b"x")
                time.sleep(0.2)
        finally:
            outsider.close()
        assert bus.inbox.qsize() >= 30
        assert threading.active_count() - before < 5
