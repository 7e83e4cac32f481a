"""`safehop deploy generate`: every generated file parses (Zenoh accepts every config), and a
cluster spread over network namespaces — one "host" per process, each with its own IP —
runs from the generated Zenoh configs and unit commands, over mTLS with the generated
access control, and trains exactly like the in-process trainer."""

import configparser
import json
import shlex
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import pytest
import yaml

from bus.session import make_config
from coordinator.cli import main
from coordinator.config import load_config
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from deploy import netns
from tests.cluster_util import CLI_SETTINGS, ROOT, cfg, deterministic, skip_loudly

HOSTS = """
run = "{run}"
task = "{task}"
kappa = 1
secure = "{secure}"
install_dir = "{out}"
state_dir = "{state}"
safehop = "{safehop}"

[hosts]
router = "{router}"
sim = "{sim}"
nodes = [{nodes}]

[config]
{config}
"""


def write_hosts(
    path, out, state, router, sim, nodes, task="manyagent_ant_6x1", secure="mtls", config=""
):
    path.write_text(
        HOSTS.format(
            run="deploytest",
            task=task,
            secure=secure,
            out=out,
            state=state,
            safehop=f"{sys.executable} -m coordinator.cli",
            router=router,
            sim=sim,
            nodes=", ".join(f'"{n}"' for n in nodes),
            config=config,
        )
    )
    return path


@pytest.mark.parametrize("secure", ["mtls", "usrpwd", "off"])
def test_every_generated_file_parses(tmp_path, secure):
    out = tmp_path / "out"
    hosts = write_hosts(
        tmp_path / "hosts.toml",
        out,
        "/var/lib/safehop",
        "10.0.0.1",
        "10.0.0.2",
        ["10.0.0.3", "10.0.0.4"],
        secure=secure,
    )
    assert main(["deploy", "generate", str(out), "--hosts", str(hosts)]) == 0
    configs = sorted(out.glob("*zenoh/*.json5"))
    assert len(configs) == 2 * 8  # router, sim, 6 nodes; host and Kubernetes variants
    for path in configs:
        json.loads(path.read_text())
        conf = make_config("router" if path.stem == "router" else "client", None, file=str(path))
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    router = json.loads((out / "zenoh" / "router.json5").read_text())
    assert ("access_control" in router) == (secure != "off")
    units = sorted((out / "systemd").glob("*.service"))
    assert len(units) == 8
    for path in units:
        unit = configparser.ConfigParser(interpolation=None)
        unit.read(path)
        assert shlex.split(unit["Service"]["ExecStart"])[0] == sys.executable
    compose = yaml.safe_load((out / "compose" / "docker-compose.yml").read_text())
    assert len(compose["services"]) == 8
    docs = list(yaml.safe_load_all((out / "k8s" / "safehop.yaml").read_text()))
    kinds = [d["kind"] for d in docs]
    assert kinds[:2] == ["Namespace", "Service"] and kinds.count("Deployment") == 8
    secrets = {d["metadata"]["name"]: d["stringData"] for d in docs if d["kind"] == "Secret"}
    assert len(secrets) == 8
    assert all("ca.key" not in files for files in secrets.values())
    if secure == "mtls":  # a pod holds its own key only
        assert sorted(secrets["safehop-node-3"]) == [
            "ca.pem",
            "node_3.json5",
            "node_3.key",
            "node_3.keyring.json",
            "node_3.pem",
        ]
    run_cfg = load_config(out / "run.toml")
    assert (run_cfg.task, run_cfg.kappa, run_cfg.transport) == ("manyagent_ant_6x1", 1, "zenoh")
    tomllib.loads((out / "run.toml").read_text())


def test_hosts_file_errors_name_the_problem(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('run = "x"\ntask = "manyagent_ant_6x1"\nkappa = 1\n')
    assert main(["deploy", "generate", str(tmp_path / "o"), "--hosts", str(bad)]) == 2
    assert "[hosts] table" in capsys.readouterr().err


@pytest.mark.cluster
def test_a_cluster_over_namespaces_runs_from_the_generated_configs(tmp_path):
    reason = netns.unavailable()
    if reason:
        skip_loudly(reason)
    prefix, names = f"sd{time.time_ns() % 10000}", netns.members(2)
    out, state = tmp_path / "deploy", tmp_path / "state"
    ips = [f"{netns.SUBNET}.{10 + k}" for k in range(len(names))]
    settings = {k: v for k, v in CLI_SETTINGS.items() if k != "task"}  # the hosts file has it
    config = "\n".join(f"{k} = {v}" for k, v in {**settings, "steps": 1600}.items())
    hosts = write_hosts(
        tmp_path / "hosts.toml",
        out,
        state,
        netns.ROUTER_IP,
        ips[0],
        ips[1:],
        task="halfcheetah_2x3",
        config=config,
    )
    assert main(["deploy", "generate", str(out), "--hosts", str(hosts)]) == 0
    assert not state.exists()  # every process makes the directories it writes
    netns.up(prefix, names)
    procs = []
    try:
        for unit, ns in [("coordinator", "r"), ("sim", "sim"), ("node-0", "n0"), ("node-1", "n1")]:
            parser = configparser.ConfigParser(interpolation=None)
            parser.read(out / "systemd" / f"safehop-{unit}.service")
            cmd = ["ip", "netns", "exec", f"{prefix}{ns}"]
            cmd += shlex.split(parser["Service"]["ExecStart"])
            log = (tmp_path / f"{unit}.log").open("w")
            procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT))
        assert procs[0].wait(timeout=300) == 0, (tmp_path / "coordinator.log").read_text()[-3000:]
        node_log = (tmp_path / "node-1.log").read_text()
        assert f"connected to tls/{netns.ROUTER_IP}:7447" in node_log
    finally:
        for p in procs:
            p.kill()
            p.wait()
        netns.down(prefix, names)
    start_run(cfg("inproc", steps=1600), tmp_path / "inproc").run(progress=False)
    expected = deterministic(RunDir(tmp_path / "inproc").read_metrics())
    assert deterministic(RunDir(state / "deploytest").read_metrics()) == expected


@pytest.mark.parametrize(
    "change, said",
    [
        (("manyagent_ant_6x1", "walker_9x9"), "task: "),
        (
            ('"10.0.0.4"]', '"10.0.0.3"]'),
            "nodes lists 10.0.0.3 more than once; list each host once",
        ),
        (("[hosts]", 'ca_cert = "ca.pem"\nca_key = "ca.key"\n[hosts]'), "is not a file"),
    ],
    ids=["unknown-task", "duplicate-host", "missing-key-file"],
)
def test_a_bad_hosts_file_gets_one_line_before_anything_is_written(tmp_path, capsys, change, said):
    out = tmp_path / "out"
    hosts = write_hosts(
        tmp_path / "hosts.toml", out, "/var/lib/safehop", "10.0.0.1", "10.0.0.2",
        ["10.0.0.3", "10.0.0.4"],
    )  # fmt: skip
    hosts.write_text(hosts.read_text().replace(*change, 1))
    assert main(["deploy", "generate", str(out), "--hosts", str(hosts)]) == 2
    err = capsys.readouterr().err.strip()
    assert said in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_a_ca_of_your_own_signs_the_certificates_and_its_key_is_not_copied(tmp_path):
    from cryptography import x509

    from deploy import security

    mine = tmp_path / "mine"
    security.write_certificates(mine, [], ["localhost"])  # a CA made elsewhere
    out = tmp_path / "out"
    hosts = write_hosts(
        tmp_path / "hosts.toml", out, "/var/lib/safehop", "10.0.0.1", "10.0.0.2", ["10.0.0.3"]
    )
    hosts.write_text(
        hosts.read_text().replace(
            "[hosts]", 'ca_cert = "mine/ca.pem"\nca_key = "mine/ca.key"\n[hosts]'
        )
    )
    assert main(["deploy", "generate", str(out), "--hosts", str(hosts)]) == 0
    assert (out / "secrets" / "ca.pem").read_bytes() == (mine / "ca.pem").read_bytes()
    assert not (out / "secrets" / "ca.key").exists()
    ca = x509.load_pem_x509_certificate((mine / "ca.pem").read_bytes())
    node = x509.load_pem_x509_certificate((out / "secrets" / "node_0.pem").read_bytes())
    node.verify_directly_issued_by(ca)


def test_a_process_makes_its_directories_or_names_the_path_and_user(tmp_path):
    from coordinator.config import ConfigError
    from coordinator.dirs import writable_dir

    assert writable_dir(tmp_path / "a" / "b", "x").is_dir()
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match=r"--save-dir .*file/sim: cannot create it as user"):
        writable_dir(tmp_path / "file" / "sim", "--save-dir")
    # as a user who may not write there, through the CLI: one line, exit 2, nothing made
    locked = Path(tempfile.mkdtemp())  # under /tmp, which that user may traverse
    locked.chmod(0o755)
    cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable]
    if subprocess.run([*cmd, "-c", "import coordinator"], cwd=ROOT).returncode:
        skip_loudly(f"uid 65534 cannot run {sys.executable} in {ROOT} (a checkout it cannot read)")
    cmd += ["-m", "coordinator.cli", "train", "--task", "manyagent_ant_2x3"]
    cmd += ["--run-dir", str(locked / "run"), "--transport", "inproc", "--no-progress"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert f"run directory {locked / 'run'}: cannot create it as user" in done.stderr
    assert "uid 65534" in done.stderr and "Permission denied" in done.stderr
    assert not (locked / "run").exists()
    locked.rmdir()


def test_systemd_makes_a_state_directory_only_under_var_lib():
    from deploy.generate import _state_directory

    assert _state_directory("/var/lib/safehop") == ["StateDirectory=safehop"]
    assert _state_directory("/var/lib/team/safehop") == ["StateDirectory=team/safehop"]
    assert _state_directory("/srv/safehop") == []  # the processes make it themselves
    assert _state_directory("/var/lib") == []
