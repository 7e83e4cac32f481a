"""Impaired networks: the router in its own network namespace, the simulator and every
node in one of their own (own IP, veth pair to the router's bridge), each link impaired;
the run trains and ends with the same metrics as on loopback. Where namespaces or an
impairment cannot be made here the test skips, printing why."""

import os
import subprocess
import sys

import pytest

from coordinator.rundir import RunDir
from coordinator.runners import start_run
from deploy import netns
from tests.cluster_util import CLI_SETTINGS, ROOT, cfg, cli_sets, deterministic, skip_loudly

N_AGENTS = 2  # halfcheetah_2x3


@pytest.fixture
def namespaces():
    reason = netns.unavailable()
    if reason:
        skip_loudly(reason)
    prefix = f"sh{os.getpid() % 10000}"
    names = netns.members(N_AGENTS)
    yield prefix, names
    netns.down(prefix, names)


@pytest.mark.parametrize(
    "impairment",
    [
        pytest.param(lambda: netns.Impairment(delay_ms=1, loss_pct=1), id="netem-delay-loss"),
        pytest.param(
            lambda: netns.Impairment(loss_pct=1, rate_mbit=20, use_netem=False),
            id="tbf-rate-nft-loss",
        ),
    ],
)
def test_nodes_in_their_own_namespaces_over_impaired_links_train_like_loopback(
    tmp_path, namespaces, impairment
):
    prefix, names = namespaces
    impaired = impairment()
    if impaired.use_netem and (reason := netns.netem_missing()):
        skip_loudly(reason)
    try:
        router_ip = netns.up(prefix, names, impaired)
    except netns.NetnsError as err:
        skip_loudly(f"cannot impair the links here: {err}")
    print(f"links: {'; '.join(impaired.applied)}", file=sys.stderr)
    run = tmp_path / "netns"
    cmd = ["ip", "netns", "exec", f"{prefix}r", sys.executable, "-m", "coordinator.cli"]
    cmd += ["train", "--run-dir", str(run), "--steps", "1600", "--no-progress"]
    cmd += ["--endpoint", f"tcp/{router_ip}:7447", "--set", f'netns="{prefix}"']
    cmd += cli_sets(CLI_SETTINGS)
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    if not impaired.use_netem:
        assert netns.dropped(prefix, names) > 0  # the links really lost packets
    log = (run / "logs" / "node_1.log").read_text()
    assert f"connected to tcp/{router_ip}:7447" in log
    start_run(cfg("inproc", steps=1600), tmp_path / "loopback").run(progress=False)
    loopback = deterministic(RunDir(tmp_path / "loopback").read_metrics())
    assert deterministic(RunDir(run).read_metrics()) == loopback
