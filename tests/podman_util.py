"""A real container engine for the tests: podman with two settings of its own (a
CONTAINERS_CONF file, never the machine's global configuration), a base image (the one
SAFEHOP_TEST_BASE_IMAGE names, pulled where a registry answers, otherwise made with
debootstrap from the machine's own Debian mirror), and the build host's pip configuration
mounted into the build, as docs/deploy.md describes."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

# the two host settings podman needs on this kind of machine: crun may not raise the
# open-file and process limits, and cgroups in hybrid mode need runc
CONTAINERS_CONF = """[containers]
default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]

[engine]
runtime = "runc"
"""
DEBOOTSTRAP_BASE = "localhost/safehop-test-base:bookworm-py311"
DEBOOTSTRAP_PACKAGES = "python3,python3-venv,python3-pip,python-is-python3,ca-certificates"
REQUIRED = "SAFEHOP_REQUIRE_CONTAINER_TEST"  # set by .ci/run: no engine fails, not skips
# what the container tests saw, printed at the end of the test run (tests/conftest.py), so
# that CI's log shows the build, the exit codes, the equal metrics and the recovery
REPORT: list[str] = []


def unavailable(reason: str):
    if os.environ.get(REQUIRED) == "1":
        pytest.fail(f"{REQUIRED}=1 but {reason}")
    print(f"SKIPPED: {reason}", file=sys.stderr)
    pytest.skip(reason)


@dataclass
class Podman:
    env: dict[str, str]

    def run(self, *args: str, timeout: float = 600, check: bool = True, cwd=None):
        done = subprocess.run(
            ["podman", *args],
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=cwd,
        )
        if check and done.returncode:
            raise AssertionError(
                f"podman {shlex.join(args)} exited {done.returncode}:\n"
                f"{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
            )
        return done

    def exists(self, image: str) -> bool:
        return self.run("image", "exists", image, check=False).returncode == 0

    def compose(self, file: Path, *args: str, timeout: float = 600):
        cmd = [sys.executable, "-m", "podman_compose", "-f", str(file), *args]
        done = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout)
        if done.returncode:
            raise AssertionError(
                f"{shlex.join(cmd)} exited {done.returncode}:\n{done.stderr[-4000:]}"
            )
        return done


def engine(tmp: Path) -> Podman:
    """podman with the test's own containers.conf, or a skip (a failure under CI)."""
    if shutil.which("podman") is None:
        unavailable("podman is not installed (apt-get install podman, as .ci/run does)")
    if os.geteuid() != 0:  # the tests chown the install directory and signal containers
        unavailable("the container tests need root podman (run them as root)")
    conf = tmp / "containers.conf"
    conf.write_text(CONTAINERS_CONF)
    podman = Podman({**os.environ, "CONTAINERS_CONF": str(conf)})
    info = podman.run("info", check=False)
    if info.returncode:
        unavailable(f"podman info fails: {info.stderr.strip()[-300:]}")
    return podman


def base_image(podman: Podman, tmp: Path) -> str:
    """SAFEHOP_TEST_BASE_IMAGE where it is local or can be pulled; otherwise (without that
    variable) a Debian bookworm with Python 3.11 made with debootstrap."""
    wanted = os.environ.get("SAFEHOP_TEST_BASE_IMAGE")
    for image in [wanted] if wanted else ["python:3.11-slim", DEBOOTSTRAP_BASE]:
        if podman.exists(image):
            return image
    if wanted:
        podman.run("pull", wanted, timeout=300)
        return wanted
    slim = "docker.io/library/python:3.11-slim"
    try:
        if podman.run("pull", slim, check=False, timeout=120).returncode == 0:
            return slim
    except subprocess.TimeoutExpired:  # a registry that never answers: make the base here
        pass
    return debootstrap_base(podman, tmp)


def debian_mirror() -> str:
    """The Debian mirror apt on this machine uses (deb822 .sources or sources.list)."""
    for path in sorted(Path("/etc/apt").glob("sources.list.d/*.sources")):
        for uri in re.findall(r"^URIs:\s*(\S+)", path.read_text(), re.M):
            if uri.rstrip("/").endswith("/debian"):
                return uri
    lists = [Path("/etc/apt/sources.list"), *Path("/etc/apt").glob("sources.list.d/*.list")]
    for path in lists:
        if path.is_file():
            for uri in re.findall(r"^deb\s+(?:\[[^]]*\]\s+)?(\S+)", path.read_text(), re.M):
                if uri.rstrip("/").endswith("/debian"):
                    return uri
    raise AssertionError("no Debian mirror in /etc/apt: set SAFEHOP_TEST_BASE_IMAGE")


def debootstrap_base(podman: Podman, tmp: Path) -> str:
    if shutil.which("debootstrap") is None:
        unavailable("no base image and no debootstrap to make one (apt-get install debootstrap)")
    rootfs = tmp / "rootfs"
    cmd = ["debootstrap", "--variant=minbase", f"--include={DEBOOTSTRAP_PACKAGES}"]
    cmd += ["bookworm", str(rootfs), debian_mirror()]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, f"{shlex.join(cmd)}:\n{done.stdout[-3000:]}{done.stderr[-2000:]}"
    tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
    load = subprocess.run(
        ["podman", "import", "-", DEBOOTSTRAP_BASE],
        stdin=tar.stdout,
        env=podman.env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    tar.wait()
    assert load.returncode == 0, load.stderr
    shutil.rmtree(rootfs, ignore_errors=True)
    return DEBOOTSTRAP_BASE


def pip_mounts(tmp: Path) -> list[str]:
    """`podman build -v` arguments that give the build the host's pip configuration: every
    setting (files and PIP_* variables) merged into one pip.conf, and the files and
    folders it names (CA bundle, constraints, wheel folders, file:// indexes)."""
    listed = subprocess.run(
        [sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True
    ).stdout
    settings: dict[str, str] = {}
    for line in listed.splitlines():
        key, _, value = line.partition("=")
        scope, _, name = key.rpartition(".")
        value = value.strip().strip("'\"")
        if scope == ":env:" or name not in settings:  # the environment wins, as in pip
            settings[name] = value
    conf = tmp / "pip.conf"
    conf.write_text("[global]\n" + "".join(f"{k} = {v}\n" for k, v in settings.items()))
    mounts = {str(conf): "/etc/pip.conf"}
    for value in settings.values():
        for word in value.split():
            path = Path(word.removeprefix("file://"))
            if not path.is_absolute() or not path.exists():
                continue
            if path.name == "simple":  # a file index links to ../../files beside it
                path = path.parent
            mounts.setdefault(str(path), str(path))
    return [arg for src, dst in mounts.items() for arg in ("-v", f"{src}:{dst}:ro")]


def build(podman: Podman, root: Path, tag: str, base: str, tmp: Path, target: str = "") -> float:
    """Build the Dockerfile at ``root``; returns the seconds it took."""
    import time

    args = ["build", "--network", "host", "--build-arg", f"BASE={base}", "-t", tag]
    args += pip_mounts(tmp) + (["--target", target] if target else []) + [str(root)]
    start = time.monotonic()
    podman.run(*args, timeout=2400)
    return time.monotonic() - start


def image_mb(podman: Podman, tag: str) -> float:
    return int(podman.run("image", "inspect", "--format", "{{.Size}}", tag).stdout) / 1e6
