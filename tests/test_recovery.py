"""Crash recovery on a real local cluster: SIGKILL a node in the middle of a rollout, or
the simulator, and the run rewinds to its last checkpoint, restarts the dead process and
finishes with the same metrics and final parameters as an uninterrupted run."""

import os
import signal
import threading
import time

import pytest
import torch

from coordinator.rundir import RunDir
from coordinator.runners import resume_run, start_run
from tests.test_cluster import cfg, deterministic

OVER = {"rollout_length": 200, "steps": 3200}  # 4 iterations of 4 copies x 200 steps


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    path = tmp_path_factory.mktemp("reference") / "inproc"
    start_run(cfg("inproc", **OVER), path).run(progress=False)
    return RunDir(path)


def assert_same_run(path, reference: RunDir):
    assert deterministic(RunDir(path).read_metrics()) == deterministic(reference.read_metrics())
    learners = reference.load_checkpoint()["runner"]["learners"]
    for agent, ref in enumerate(learners):
        got = torch.load(path / "nodes" / f"agent_{agent}.pt", weights_only=False)
        for part in ("actor", "critic", "cost_critic", "actor_opt", "critic_opt", "lagrange"):
            assert_equal(got[part], ref[part], (agent, part))


def assert_equal(a, b, where):
    """Bit-for-bit equality of nested checkpoint parts (tensors, dicts, lists, numbers)."""
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_equal(a[k], b[k], (*where, k))
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            assert_equal(x, y, (*where, k))
    else:
        assert a == b, where


def kill_during_second_rollout(run, child: str, killed: list) -> threading.Thread:
    def killer():
        rows = RunDir(run.run_dir.path)
        while len(rows.read_metrics()) < 1:
            time.sleep(0.05)
        time.sleep(0.4)  # the second rollout is under way
        proc = run.cluster.children[child]
        os.kill(proc.pid, signal.SIGKILL)
        killed.append(proc.pid)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("child", ["node_1", "sim"])
def test_a_killed_process_is_restarted_and_the_run_ends_as_if_nothing_happened(
    tmp_path, uninterrupted, child
):
    run = start_run(cfg("zenoh", **OVER), tmp_path / "killed")
    killed: list[int] = []
    thread = kill_during_second_rollout(run, child, killed)
    run.run(progress=False)
    thread.join(timeout=5)
    assert killed and run.restarts == 1
    log = (tmp_path / "killed" / "logs" / f"{child}.log").read_text()
    assert log.count("connected to") == 2 and "resuming after iteration 1" in log
    assert_same_run(tmp_path / "killed", uninterrupted)


def test_a_restarted_coordinator_resumes_the_cluster_from_the_run_directory(
    tmp_path, uninterrupted
):
    first = start_run(cfg("zenoh", **{**OVER, "steps": 1600}), tmp_path / "resumed")
    first.run(progress=False)  # as if the coordinator had died after iteration 2
    again = resume_run(tmp_path / "resumed", steps=3200)
    assert again.iteration == 2
    again.run(progress=False)
    assert_same_run(tmp_path / "resumed", uninterrupted)
