"""The container image: the Dockerfile parses and installs with setup.sh's own steps, the
generated compose and Kubernetes files run the configured image as its user with every path
their commands use mounted, and, where a container engine and a local base image exist, the
image builds and runs `safehop tasks`."""

import json
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path, PurePosixPath

import pytest
import yaml

from coordinator.cli import main
from deploy.generate import CONTAINER_UID
from tests.cluster_util import ROOT

INSTRUCTIONS = {
    "ARG", "FROM", "RUN", "ENV", "WORKDIR", "COPY", "ADD", "USER", "VOLUME", "ENTRYPOINT",
    "CMD", "EXPOSE", "LABEL", "HEALTHCHECK", "SHELL", "STOPSIGNAL", "ONBUILD",
}  # fmt: skip
IMAGE = "registry.example.org/team/safehop:1.2"


def dockerfile() -> list[tuple[str, str]]:
    """(instruction, arguments) of the Dockerfile, continuation lines joined."""
    text = (ROOT / "Dockerfile").read_text()
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    joined = re.sub(r"\\\n\s*", " ", "\n".join(lines))
    out = []
    for line in joined.splitlines():
        if line.strip():
            word, _, rest = line.strip().partition(" ")
            out.append((word, rest.strip()))
    return out


def test_the_dockerfile_parses_and_has_what_the_deploy_files_need():
    steps = dockerfile()
    unknown = [w for w, _ in steps if w.upper() not in INSTRUCTIONS or w != w.upper()]
    assert not unknown, f"not Dockerfile instructions: {unknown}"
    words = [w for w, _ in steps]
    assert words.index("FROM") == 1 and words[0] == "ARG"  # the base can be overridden
    base = dict(a.split("=", 1) for w, a in steps if w == "ARG")["BASE"]
    name, tag = base.split(":")
    assert name == "python" and tag.endswith("-slim")
    assert tuple(map(int, tag.removesuffix("-slim").split("."))) >= (3, 11)
    apt = " ".join(a for w, a in steps if w == "RUN" and "apt-get install" in a)
    assert {"libegl1", "libegl-mesa0", "libosmesa6"} <= set(apt.split())
    user = [a for w, a in steps if w == "USER"]
    assert user == [f"{CONTAINER_UID}:{CONTAINER_UID}"]  # non-root, as compose and k8s run it
    assert any(f"--uid {CONTAINER_UID}" in a for w, a in steps if w == "RUN")
    assert [a for w, a in steps if w == "VOLUME"] == ["/var/lib/safehop"]
    assert json.loads(dict(steps)["ENTRYPOINT"]) == ["safehop"]


def test_the_image_installs_with_setup_sh_and_its_torch_pin():
    runs = [a for w, a in dockerfile() if w == "RUN"]
    assert any("SAFEHOP_INSTALL=image ./setup.sh" in a for a in runs)
    setup = (ROOT / "setup.sh").read_text()
    pins = re.findall(r"pip install -q -r (\S+)", setup)
    assert pins == ["requirements/torch-cpu.txt"]
    # the image's early torch layer uses the same file, so it cannot pin another torch
    early = [re.findall(r"-r (\S+)", a) for a in runs if "pip install" in a]
    assert [f for found in early for f in found] == pins
    requirement = (ROOT / pins[0]).read_text()
    assert re.search(r"^torch==2\.13\.0$", requirement, re.M)
    assert "download.pytorch.org/whl/cpu" in requirement
    assert re.search(r"image\) \.venv/bin/pip install -q \. ;;", setup)  # not editable
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".venv", "runs", "**/__pycache__", ".git"} <= set(ignored)


def test_setup_sh_refuses_an_unknown_install_kind_before_touching_anything(tmp_path):
    shutil.copy(ROOT / "setup.sh", tmp_path / "setup.sh")
    done = subprocess.run(
        ["bash", str(tmp_path / "setup.sh")],
        env={**os.environ, "SAFEHOP_INSTALL": "wheel"},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2
    assert "SAFEHOP_INSTALL must be dev or image, got 'wheel'" in done.stderr
    assert not (tmp_path / ".venv").exists()


def generated(tmp_path) -> Path:
    out = tmp_path / "out"
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(
        f'run = "img"\ntask = "manyagent_ant_3x2"\nkappa = 1\nsecure = "mtls"\n'
        f'install_dir = "/etc/safehop"\nstate_dir = "/var/lib/safehop"\n'
        f'safehop = "safehop"\nimage = "{IMAGE}"\n'
        '[hosts]\nrouter = "10.0.0.1"\nsim = "10.0.0.2"\nnodes = ["10.0.0.3"]\n'
    )
    assert main(["deploy", "generate", str(out), "--hosts", str(hosts)]) == 0
    return out


def paths_in(command: list[str]) -> list[PurePosixPath]:
    return [PurePosixPath(a) for a in command if a.startswith("/")]


def under_any(path: PurePosixPath, mounts: list[PurePosixPath]) -> bool:
    return any(path == m or m in path.parents for m in mounts)


def test_compose_runs_the_configured_image_with_what_each_process_reads(tmp_path):
    compose = yaml.safe_load((generated(tmp_path) / "compose" / "docker-compose.yml").read_text())
    services = compose["services"]
    assert len(services) == 1 + 1 + 3  # coordinator, simulator, 3 nodes
    for name, svc in services.items():
        assert svc["image"] == IMAGE, name
        assert svc["user"] == f"{CONTAINER_UID}:{CONTAINER_UID}"
        mounts = {PurePosixPath(v.split(":")[1]): v.split(":")[2:] for v in svc["volumes"]}
        assert mounts[PurePosixPath("/var/lib/safehop")] == []  # the state is writable
        missing = [p for p in paths_in(svc["command"]) if not under_any(p, list(mounts))]
        assert not missing, f"{name} reads or writes {missing}, which no volume mounts"


def test_kubernetes_runs_the_configured_image_with_what_each_process_reads(tmp_path):
    docs = list(yaml.safe_load_all((generated(tmp_path) / "k8s" / "safehop.yaml").read_text()))
    deployments = [d for d in docs if d["kind"] == "Deployment"]
    secrets = {d["metadata"]["name"]: d["stringData"] for d in docs if d["kind"] == "Secret"}
    assert len(deployments) == 5
    for dep in deployments:
        pod = dep["spec"]["template"]["spec"]
        (box,) = pod["containers"]
        assert box["image"] == IMAGE and box["imagePullPolicy"] == "IfNotPresent"
        assert box["securityContext"]["runAsUser"] == CONTAINER_UID
        mounts = [PurePosixPath(m["mountPath"]) for m in box["volumeMounts"]]
        missing = [p for p in paths_in(box["command"]) if not under_any(p, mounts)]
        assert not missing, f"{box['name']} reads or writes {missing}, which no volume mounts"
        # the files a command names under a Secret mount are in that Secret
        secret = secrets[f"safehop-{box['name']}"]
        for path in paths_in(box["command"]):
            if path.parent.name in ("zenoh", "secrets") or path.name == "run.toml":
                assert path.name in secret, f"{box['name']}: {path} is not in its Secret"
        (owner,) = pod["initContainers"]
        assert owner["image"] == IMAGE
        assert owner["command"] == ["chown", f"{CONTAINER_UID}:{CONTAINER_UID}", "/var/lib/safehop"]


def engine() -> tuple[str | None, str]:
    """A container engine that answers, and the local base image to build from, or why
    there is none."""
    base = os.environ.get("SAFEHOP_TEST_BASE_IMAGE", "python:3.11-slim")
    for name in ("podman", "docker"):
        if shutil.which(name) is None:
            continue
        if subprocess.run([name, "info"], capture_output=True).returncode != 0:
            continue
        if subprocess.run([name, "image", "inspect", base], capture_output=True).returncode:
            return None, f"{name} has no local {base} (set SAFEHOP_TEST_BASE_IMAGE)"
        return name, base
    return None, "no container engine answers here (podman or docker with a running daemon)"


def test_the_image_builds_and_runs_safehop_tasks():
    name, base = engine()
    if name is None:
        print(f"SKIP: {base}")
        pytest.skip(base)
    tag = "safehop:test"
    cmd = [name, "build", "--build-arg", f"BASE={base}", "-t", tag, str(ROOT)]
    build = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    assert build.returncode == 0, f"{shlex.join(cmd)} failed:\n{build.stderr[-3000:]}"
    done = subprocess.run([name, "run", "--rm", tag, "tasks"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "manyagent_ant_6x1" in done.stdout
