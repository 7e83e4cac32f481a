"""The image and a generated compose deployment in a real container engine (podman), as a
user runs them: build the Dockerfile, `docker run IMAGE train` with only a named volume,
`safehop deploy generate` a compose deployment of manyagent_ant_2x3 (coordinator with its
router, simulator, 2 nodes, mTLS), bring it up with podman-compose and compare with the
in-process run; then the same deployment with a node container's process killed mid-run."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from coordinator.cli import main
from coordinator.rundir import RunDir
from coordinator.runners import start_run
from coordinator.traffic import traffic_report
from deploy.generate import read_hosts
from deploy.manifests import CONTAINER_UID, STATE_VOLUME, compose_project
from tests.cluster_util import ROOT, SMALL_RUN, cfg, deterministic
from tests.podman_util import REPORT, Podman, base_image, build, engine, image_mb

pytestmark = pytest.mark.cluster

TAG = "localhost/safehop:test"
RUN = "composetest"
PORT = 17447  # not the default, so a stray router of another test cannot answer
# the small run of tests/cluster_util.py, three iterations (the task is the hosts file's)
SETTINGS = {**{k: v for k, v in SMALL_RUN.items() if k != "task"}, "env_groups": 2, "steps": 2400}


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("podman")
    podman = engine(tmp)
    base = base_image(podman, tmp)
    seconds = build(podman, ROOT, TAG, base, tmp)
    REPORT.append(f"built {TAG} from {base} in {seconds:.0f} s: {image_mb(podman, TAG):.0f} MB")
    yield podman, TAG
    podman.run("image", "prune", "-f", check=False)  # the layers of earlier builds


def test_docker_run_image_train_writes_its_run_on_the_named_volume(image):
    podman, tag = image
    volume = f"safehop-test-{time.time_ns() % 100000}"
    try:
        run = ["run", "--rm", "-v", f"{volume}:/var/lib/safehop", tag, "train"]
        run += ["--task", "manyagent_ant_2x3", "--steps", "16000", "--transport", "inproc"]
        done = podman.run(*run, "--no-progress", timeout=900)
        assert "done: metrics in runs/manyagent_ant_2x3-" in done.stdout, done.stdout
        mount = Path(
            podman.run("volume", "inspect", "--format", "{{.Mountpoint}}", volume).stdout.strip()
        )
        (run_dir,) = (mount / "runs").iterdir()
        assert len(RunDir(run_dir).read_metrics()) == 1
        assert run_dir.stat().st_uid == CONTAINER_UID
        REPORT.append(f"podman run {tag} train (volume only): exit 0, {run_dir.name} on the volume")
    finally:
        podman.run("volume", "rm", "-f", volume, check=False)


def test_the_video_target_renders_an_episode_and_the_runtime_says_how_to_get_it(image, tmp_path):
    podman, tag = image
    video = "localhost/safehop:test-video"
    seconds = build(podman, ROOT, video, base_image(podman, tmp_path), tmp_path, target="video")
    REPORT.append(
        f"built {video} (--target video) in {seconds:.0f} s: {image_mb(podman, video):.0f} MB"
    )
    volume = f"safehop-video-{time.time_ns() % 100000}"
    mount = ["run", "--rm", "-v", f"{volume}:/var/lib/safehop"]
    try:
        tiny = ["--set", "num_envs=2", "--set", "rollout_length=400", "--set", "episode_length=400"]
        train = ["train", "--task", "manyagent_ant_2x3", "--steps", "800", "--transport"]
        podman.run(*mount, video, *train, "inproc", "--no-progress", "--run-dir", "runs/v", *tiny)
        film = ["eval", "runs/v", "--episodes", "1", "--num-envs", "1", "--video-steps", "20"]
        podman.run(*mount, video, *film, "--video", "runs/v/ep.mp4", timeout=600)
        where = podman.run("volume", "inspect", "--format", "{{.Mountpoint}}", volume).stdout
        assert (Path(where.strip()) / "runs" / "v" / "ep.mp4").stat().st_size > 10_000
        refused = podman.run(*mount, tag, *film, "--video", "runs/v/no.mp4", check=False)
        assert refused.returncode == 2 and "--target video" in refused.stderr, refused.stderr
        REPORT.append(
            "video target: eval --video rendered an MP4; the runtime image refuses it, "
            "naming the target"
        )
    finally:
        podman.run("volume", "rm", "-f", volume, check=False)


def generate(tmp_path: Path) -> tuple[Path, Path]:
    """A user's steps: write the hosts file, generate into install_dir, hand it to the
    containers' user (docs/deploy.md). Returns the compose file and install_dir."""
    install = tmp_path / "install"
    config = "\n".join(f"{k} = {v}" for k, v in SETTINGS.items())
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(
        f'run = "{RUN}"\ntask = "manyagent_ant_2x3"\nkappa = 1\nsecure = "mtls"\n'
        f'port = {PORT}\ninstall_dir = "{install}"\nimage = "{TAG}"\n'
        '[hosts]\nrouter = "127.0.0.1"\nsim = "127.0.0.1"\nnodes = ["127.0.0.1"]\n'
        f"[config]\n{config}\n"
    )
    assert main(["deploy", "generate", str(install), "--hosts", str(hosts)]) == 0
    subprocess.run(["chown", "-R", f"{CONTAINER_UID}:{CONTAINER_UID}", str(install)], check=True)
    return install / "compose" / "docker-compose.yml", hosts


def containers(podman: Podman, project: str) -> dict[str, str]:
    """service name -> container name of a compose project."""
    listed = podman.run(
        "ps", "-a", "--filter", f"label=io.podman.compose.project={project}", "--format", "json"
    ).stdout
    return {
        box["Labels"]["com.docker.compose.service"]: box["Names"][0]
        for box in json.loads(listed or "[]")
    }


def wait_exit(podman: Podman, container: str, timeout: float) -> int:
    return int(podman.run("wait", container, timeout=timeout).stdout.strip())


def logs(podman: Podman, project: str) -> str:
    out = []
    for svc, name in containers(podman, project).items():
        said = podman.run("logs", name, check=False)
        out.append(f"--- {svc}\n{said.stdout[-3000:]}{said.stderr[-3000:]}")
    return "\n".join(out)


@pytest.fixture(scope="module")
def inproc_metrics(tmp_path_factory):
    out = tmp_path_factory.mktemp("inproc") / "run"
    start_run(cfg("inproc", task="manyagent_ant_2x3", kappa=1, **SETTINGS), out).run(progress=False)
    return deterministic(RunDir(out).read_metrics())


@pytest.mark.parametrize("kill", [False, True], ids=["plain", "node-killed"])
def test_a_generated_compose_deployment_runs_and_trains_as_in_process(
    image, tmp_path, inproc_metrics, kill
):
    podman, _ = image
    compose, hosts = generate(tmp_path)
    project = compose_project(read_hosts(hosts))
    try:
        podman.compose(compose, "up", "-d")
        names = containers(podman, project)
        assert set(names) == {"coordinator", "sim", "node-0", "node-1"}, names
        mount = Path(
            podman.run(
                "volume", "inspect", "--format", "{{.Mountpoint}}", f"{project}_{STATE_VOLUME}"
            ).stdout.strip()
        )
        run_dir = mount / RUN
        if kill:  # once the first iteration is in, SIGKILL a node mid-run
            deadline = time.monotonic() + 300
            while not (run_dir / "metrics.csv").is_file() or not RunDir(run_dir).read_metrics():
                assert time.monotonic() < deadline, logs(podman, project)
                time.sleep(0.5)
            # a crash, as the engine sees one (`podman kill` is an operator's stop, which no
            # restart policy undoes): the process itself dies by SIGKILL
            pid = int(podman.run("inspect", "--format", "{{.State.Pid}}", names["node-0"]).stdout)
            os.kill(pid, signal.SIGKILL)
        code = wait_exit(podman, names["coordinator"], timeout=600)
        assert code == 0, logs(podman, project)
        said = podman.run("logs", names["coordinator"])
        if kill:
            assert "lost node/0" in said.stderr and "rewinding the cluster" in said.stderr
            REPORT.append("compose (killed): " + said.stderr.strip().splitlines()[-1][:160])
        rows = RunDir(run_dir).read_metrics()
        assert deterministic(rows) == inproc_metrics
        what = "node 0's process SIGKILLed after iteration 1, recovered" if kill else "plain"
        REPORT.append(
            f"compose ({what}): coordinator exit 0, {len(rows)} iterations equal to the "
            f"in-process run's (reward {float(rows[-1]['episode_reward']):.3f})"
        )
        if not kill:  # a recovered run also counts the replayed iteration's messages
            report = traffic_report(run_dir)
            assert all(a["matches_model"] for a in report["agents"]), report
            assert len(report["agents"]) == 2
            REPORT.append("compose (plain): traffic counts equal to the model for both nodes")
        assert run_dir.stat().st_uid == CONTAINER_UID
    finally:
        podman.compose(compose, "down", "-v", timeout=300)
