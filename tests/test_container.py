"""The container image's parts: the Dockerfile's stages install with setup.sh's own steps,
setup.sh names the index where the CPU torch is out of reach, the generated compose and
Kubernetes files run the configured image as its user with every path their commands use
mounted, and the manifests validate against the Kubernetes API schemas.
tests/test_container_engine.py runs them in podman."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path, PurePosixPath

import pytest
import yaml

from coordinator.cli import main
from deploy.manifests import CONTAINER_STATE, CONTAINER_UID, STATE_VOLUME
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


def stages() -> dict[str, list[tuple[str, str]]]:
    """The Dockerfile's steps by stage name (the unnamed last stage is "default")."""
    out: dict[str, list[tuple[str, str]]] = {}
    current = None
    for word, rest in dockerfile():
        if word == "FROM":
            source, _, name = rest.partition(" AS ")
            current = name.strip() or "default"
            out[current] = [(word, source.strip())]
        elif current is not None:
            out[current].append((word, rest))
    return out


def test_the_dockerfile_parses_and_has_what_the_deploy_files_need():
    steps = dockerfile()
    unknown = [w for w, _ in steps if w.upper() not in INSTRUCTIONS or w != w.upper()]
    assert not unknown, f"not Dockerfile instructions: {unknown}"
    words = [w for w, _ in steps]
    first = words.index("FROM")
    assert first >= 1 and set(words[:first]) == {"ARG"}  # the base can be overridden
    base = dict(a.split("=", 1) for w, a in steps if w == "ARG" and "=" in a)["BASE"]
    name, tag = base.split(":")
    assert name == "python" and tag.endswith("-slim")
    assert tuple(map(int, tag.removesuffix("-slim").split("."))) >= (3, 11)
    by_stage = stages()
    assert list(by_stage) == ["runtime", "video", "default"]
    assert by_stage["default"] == [("FROM", "runtime")]  # a plain build is the runtime image
    runtime, video = by_stage["runtime"], by_stage["video"]
    assert not any("apt-get" in a for w, a in runtime if w == "RUN")  # no Mesa
    apt = " ".join(a for w, a in video if w == "RUN" and "apt-get install" in a)
    assert {"libegl1", "libegl-mesa0", "libosmesa6"} <= set(apt.split())
    assert any("SAFEHOP_EXTRAS=video" in a for w, a in video if w == "RUN")
    for stage in (runtime, video):  # each ends as the non-root user compose and k8s run
        assert [a for w, a in stage if w == "USER"][-1] == f"{CONTAINER_UID}:{CONTAINER_UID}"
    assert any(f"--uid {CONTAINER_UID}" in a for w, a in runtime if w == "RUN")
    assert [a for w, a in steps if w == "VOLUME"] == [CONTAINER_STATE]
    # the working directory is the volume, so `docker run IMAGE train` writes runs/ there
    assert [a for w, a in runtime if w == "WORKDIR"][-1] == CONTAINER_STATE
    assert json.loads(dict(steps)["ENTRYPOINT"]) == ["safehop"]


def test_the_image_installs_with_setup_sh_and_its_torch_pin():
    runs = [a for w, a in dockerfile() if w == "RUN"]
    assert any("SAFEHOP_INSTALL=pins" in a for a in runs)  # the early layer, setup.sh's own
    installs = [a for a in runs if "./setup.sh" in a]
    assert any("SAFEHOP_INSTALL=image" in a for a in installs)
    assert not any("pip install" in a for a in runs)  # no install of its own beside setup.sh
    assert len(installs) == 3  # pins, the runtime's install, the video extra
    assert all('SAFEHOP_TORCH_INDEX="$TORCH_INDEX"' in a for a in installs)  # the build arg
    assert re.search(
        r"^torch==2\.13\.0\+cpu$", (ROOT / "requirements/torch-cpu.txt").read_text(), re.M
    )
    pins = (ROOT / "requirements/pins.txt").read_text()
    assert re.search(r"^mujoco==", pins, re.M) and re.search(r"^numpy==", pins, re.M)
    setup = (ROOT / "setup.sh").read_text()
    assert "https://download.pytorch.org/whl/cpu" in setup
    assert re.search(r"image\) \.venv/bin/pip install -q \"\.", setup)  # not editable
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".venv", "runs", "**/__pycache__", ".git"} <= set(ignored)


def test_setup_sh_names_the_index_when_the_cpu_torch_is_out_of_reach(tmp_path):
    """With no index that has torch==2.13.0+cpu, setup.sh fails naming it, before it
    installs anything else."""
    shutil.copy(ROOT / "setup.sh", tmp_path / "setup.sh")
    shutil.copytree(ROOT / "requirements", tmp_path / "requirements")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    env.update(
        SAFEHOP_TORCH_INDEX="http://127.0.0.1:9/whl/cpu",  # nothing listens there
        PIP_CONFIG_FILE=os.devnull, PIP_INDEX_URL="http://127.0.0.1:9/simple", PIP_RETRIES="0",
    )  # fmt: skip
    venv = subprocess.run([sys.executable, "-m", "venv", str(tmp_path / ".venv")])
    assert venv.returncode == 0
    done = subprocess.run(
        ["bash", str(tmp_path / "setup.sh")], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 3, done.stderr[-2000:]
    assert "could not install torch==2.13.0+cpu" in done.stderr
    assert "http://127.0.0.1:9/whl/cpu" in done.stderr and "SAFEHOP_TORCH_INDEX" in done.stderr
    assert not list((tmp_path / ".venv").glob("lib/python*/site-packages/mujoco"))


def test_setup_sh_refuses_an_unknown_install_kind_before_touching_anything(tmp_path):
    shutil.copy(ROOT / "setup.sh", tmp_path / "setup.sh")
    done = subprocess.run(
        ["bash", str(tmp_path / "setup.sh")],
        env={**os.environ, "SAFEHOP_INSTALL": "wheel"},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2
    assert "SAFEHOP_INSTALL must be dev, image or pins, got 'wheel'" in done.stderr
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
    assert compose["volumes"] == {STATE_VOLUME: {}}
    assert len(services) == 1 + 1 + 3  # coordinator, simulator, 3 nodes
    for name, svc in services.items():
        assert svc["image"] == IMAGE, name
        assert svc["user"] == f"{CONTAINER_UID}:{CONTAINER_UID}"
        mounts = {PurePosixPath(v.split(":")[1]): v.split(":")[2:] for v in svc["volumes"]}
        # the state is the project's named volume at the image's own state directory,
        # which the engine creates owned by the image's user: nothing made on the host
        assert f"{STATE_VOLUME}:{CONTAINER_STATE}" in svc["volumes"]
        assert mounts[PurePosixPath(CONTAINER_STATE)] == []  # writable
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


@pytest.mark.parametrize("secure", ["mtls", "off"])
def test_the_kubernetes_manifests_validate_against_the_api_schemas(tmp_path, secure):
    import kubernetes_validate

    hosts = tmp_path / "hosts.toml"
    hosts.write_text(
        f'run = "k8s"\ntask = "manyagent_ant_2x3"\nkappa = 1\nsecure = "{secure}"\n'
        '[hosts]\nrouter = "10.0.0.1"\nsim = "10.0.0.2"\nnodes = ["10.0.0.3"]\n'
    )
    assert main(["deploy", "generate", str(tmp_path / "out"), "--hosts", str(hosts)]) == 0
    docs = list(yaml.safe_load_all((tmp_path / "out" / "k8s" / "safehop.yaml").read_text()))
    version = kubernetes_validate.latest_version()
    for doc in docs:  # strict: a misspelt or misplaced field fails too
        kubernetes_validate.validate(doc, version, strict=True)
    broken = json.loads(json.dumps(docs[-1]))
    broken["spec"]["template"]["spec"]["containers"][0]["volumeMount"] = []
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, version, strict=True)
