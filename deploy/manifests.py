"""The container manifests of a placement (deploy/generate.py): a docker-compose file for
one Docker host and the Kubernetes objects for a cluster, both on the image's non-root user
and state volume. Pure: they return the files' text."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from deploy import security

if TYPE_CHECKING:
    from deploy.generate import Placement

K8S_ROUTER = "safehop-router"  # the router's Service name inside the cluster
CONTAINER_UID = 10001  # the Dockerfile's non-root user (uid = gid), which the containers run as
CONTAINER_STATE = "/var/lib/safehop"  # the image's state volume, owned by CONTAINER_UID
STATE_VOLUME = "state"  # the compose file's named volume, mounted at CONTAINER_STATE


def compose(place: Placement, names: list[str], cmds: dict[str, list[str]]) -> str:
    """All processes on one Docker host (host networking: the configs' addresses hold).
    The state lives in the compose project's named volume at the image's own state
    directory, which the engine creates owned by the image's user: nothing to make by hand
    on the host. ``cmds``: every process's command line, with the state directory at
    CONTAINER_STATE."""
    volumes = [f"{place.install_dir}:{place.install_dir}:ro", f"{STATE_VOLUME}:{CONTAINER_STATE}"]
    services = {}
    for name in ["coordinator", *names]:
        services[name.replace("_", "-")] = {
            "image": place.image,
            "command": cmds[name][len(shlex.split(place.safehop)) :],
            "entrypoint": shlex.split(place.safehop),
            "network_mode": "host",
            "user": f"{CONTAINER_UID}:{CONTAINER_UID}",
            "volumes": list(volumes),
            "restart": "no" if name == "coordinator" else "on-failure",
            **({} if name == "coordinator" else {"depends_on": ["coordinator"]}),
        }
    compose = {"name": compose_project(place), "services": services, "volumes": {STATE_VOLUME: {}}}
    return yaml.safe_dump(compose, sort_keys=False)


def compose_project(place: Placement) -> str:
    """The compose project's name; its state volume is ``<project>_state``."""
    return f"safehop-{place.run}".lower()


def kubernetes(place: Placement, out: Path, names: list[str], cmds: dict[str, list[str]]) -> str:
    """A namespace, one Secret per process (its config and credentials only: a pod cannot
    read another process's key), the router's Service and one Deployment per process,
    pinned to its host (kubernetes.io/hostname), keeping its saved state on that host."""
    ns = f"safehop-{place.run}".lower()
    docs: list[dict] = [
        {"apiVersion": "v1", "kind": "Namespace", "metadata": {"name": ns}},
        {
            "apiVersion": "v1",
            "kind": "Service",
            "metadata": {"name": K8S_ROUTER, "namespace": ns},
            "spec": {
                "selector": {"app": "safehop", "role": "coordinator"},
                "ports": [{"name": "zenoh", "port": place.port, "targetPort": place.port}],
            },
        },
    ]
    for name in ["coordinator", *names]:
        host = place.router if name == "coordinator" else place.host_of(name)
        role = name.replace("_", "-")
        docs.append(
            {
                "apiVersion": "v1",
                "kind": "Secret",
                "metadata": {"name": f"safehop-{role}", "namespace": ns},
                "type": "Opaque",
                "stringData": _pod_files(out, name),
            }
        )
        docs.append(_deployment(place, ns, name, host, cmds[name]))
    return yaml.safe_dump_all(docs, sort_keys=False)


def _pod_files(out: Path, name: str) -> dict[str, str]:
    """What process ``name``'s pod may read: its Kubernetes config, its key and
    certificate (or the router's dictionary), the CA certificate; the run's settings for
    the coordinator."""
    stem = security.ROUTER if name == "coordinator" else name
    files = {f"{stem}.json5": (out / "k8s-zenoh" / f"{stem}.json5").read_text()}
    own = [f"{stem}.key", f"{stem}.pem", f"{security.CA}.pem", security.keyring_file(name)]
    if name == "coordinator":
        own.append(security.DICTIONARY)
        files["run.toml"] = (out / "run.toml").read_text()
    for fname in own:
        path = out / "secrets" / fname
        if path.is_file():
            files[fname] = path.read_text()
    return files


def _deployment(place, ns: str, name: str, host: str, cmd: list[str]) -> dict:
    role = name.replace("_", "-")
    inst = place.install_dir
    # the pod's Secret is mounted where the commands and the configs look for its files
    mounts = [
        {"name": "config", "mountPath": f"{inst}/zenoh"},
        {"name": "config", "mountPath": f"{inst}/secrets"},
        {"name": "state", "mountPath": place.state_dir},
    ]
    if name == "coordinator":
        mounts.append({"name": "config", "mountPath": f"{inst}/run.toml", "subPath": "run.toml"})
    user = {"runAsUser": CONTAINER_UID, "runAsGroup": CONTAINER_UID, "runAsNonRoot": True}
    container = {
        "name": role,
        "image": place.image,
        # a host that loaded the image by hand (no registry) runs it even when tagged latest
        "imagePullPolicy": "IfNotPresent",
        "command": cmd,
        "volumeMounts": mounts,
        "securityContext": user,
    }
    # the kubelet creates a missing hostPath owned by root: hand it to the container's user
    owner = {
        "name": "state-owner",
        "image": place.image,
        "command": ["chown", f"{CONTAINER_UID}:{CONTAINER_UID}", place.state_dir],
        "volumeMounts": [{"name": "state", "mountPath": place.state_dir}],
        "securityContext": {"runAsUser": 0},
    }
    if name == "coordinator":
        container["ports"] = [{"containerPort": place.port}]
    return {
        "apiVersion": "apps/v1",
        "kind": "Deployment",
        "metadata": {"name": f"safehop-{role}", "namespace": ns},
        "spec": {
            "replicas": 1,
            "strategy": {"type": "Recreate"},  # never two of the same process at once
            "selector": {"matchLabels": {"app": "safehop", "role": role}},
            "template": {
                "metadata": {"labels": {"app": "safehop", "role": role}},
                "spec": {
                    "nodeSelector": {"kubernetes.io/hostname": host},
                    "initContainers": [owner],
                    "containers": [container],
                    "volumes": [
                        {"name": "config", "secret": {"secretName": f"safehop-{role}"}},
                        {
                            "name": "state",
                            "hostPath": {"path": place.state_dir, "type": "DirectoryOrCreate"},
                        },
                    ],
                },
            },
        },
    }
