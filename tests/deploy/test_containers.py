"""`docker compose up`, executed: the project image built with the real Dockerfile, the whole
stack of docker-compose.yml in containers (PostgreSQL, the labeling service, a two-node Ray
cluster, the trainer and the oracle), a synthetic-oracle experiment run to the end, and the
labeling service crashed mid-run. Every container is on the host network (see
containers.host_network_rewrite); the figures of the run go to CBRLHF_ARTIFACTS."""

from __future__ import annotations

import json
import os
import signal
import time
from contextlib import ExitStack
from pathlib import Path

import pytest

from tests.deploy.containers import (
    ROOT,
    Stack,
    Unavailable,
    docker_daemon,
    ensure_base_images,
    image_labels,
    serving_directory,
    sh,
    torch_wheels,
)
from tests.deploy.test_compose import REQUIRE, SECRETS

pytestmark = [pytest.mark.docker, pytest.mark.slow]

IMAGE = "cbrlhf-test:latest"  # not the cbrlhf:latest a user may have built
PAIRS = 16 * 3  # the `test` preset: 3 outer iterations of 16 pairs


def _env_file(path: Path, torch_index: str) -> Path:
    text = (ROOT / ".env.example").read_text()
    for key, value in SECRETS.items():
        text = text.replace(f"{key}=\n", f"{key}={value}\n")
    settings = {"CBRLHF_PRESET": "test", "CBRLHF_IMAGE": IMAGE, "TORCH_INDEX": torch_index,
                "COMPOSE_PROJECT_NAME": "cbrlhf-test"}
    lines = [line for line in text.splitlines() if line.split("=")[0] not in settings]
    path.write_text("\n".join(lines + [f"{k}={v}" for k, v in settings.items()]) + "\n")
    return path


def _wait(what: str, check, timeout: float, every: float = 1.0):
    deadline = time.monotonic() + timeout
    while True:
        try:
            value = check()
        except RuntimeError:  # not up yet
            value = None
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


def test_compose_up_runs_an_experiment_in_containers_and_survives_an_api_crash(tmp_path):
    artifacts = Path(os.environ.get("CBRLHF_ARTIFACTS") or tmp_path)
    artifacts.mkdir(parents=True, exist_ok=True)
    figures: dict = {}
    with ExitStack() as cleanup:
        # the figures so far, whatever happens after (the last thing done on the way out)
        cleanup.callback(lambda: (artifacts / "compose-run.json").write_text(
            json.dumps(figures, indent=2)))
        try:
            cleanup.enter_context(docker_daemon(tmp_path / "dockerd.log"))
        except Unavailable as exc:
            if REQUIRE:
                pytest.fail(str(exc))
            pytest.skip(str(exc))
        start = time.monotonic()
        figures["stand_ins_built"] = ensure_base_images()
        figures["base_images_s"] = round(time.monotonic() - start, 1)
        index = cleanup.enter_context(serving_directory(torch_wheels()))
        stack = Stack(tmp_path, _env_file(tmp_path / ".env", f"{index}/simple"))
        figures["image_was_cached"] = image_labels(IMAGE) is not None
        start = time.monotonic()
        stack("build")
        figures["build_s"] = round(time.monotonic() - start, 1)
        figures["image_bytes"] = int(sh("docker", "image", "inspect", "-f", "{{.Size}}",
                                        IMAGE).stdout)

        def down() -> None:
            (artifacts / "compose-logs.txt").write_text(stack.logs())
            stack("down", "-v", "--remove-orphans")

        stack("down", "-v", "--remove-orphans")  # what an interrupted run may have left
        cleanup.callback(down)
        start = time.monotonic()
        stack("up", "-d")
        labels = _wait("the first label", lambda: int(stack.psql("select count(*) from label")),
                       timeout=300, every=0.5)
        figures["up_to_first_label_s"] = round(time.monotonic() - start, 1)

        # A crash of the labeling service mid-run: its process dies under the daemon's feet.
        # (`docker kill` would not do: Docker counts it as a manual stop, which its restart
        # policy leaves stopped.)
        assert labels < PAIRS and stack.psql("select status from experiment") != "finished"
        pid = stack.state("api")["Pid"]
        assert pid > 1
        os.kill(pid, signal.SIGKILL)
        crashed = time.monotonic()
        _wait("the restart policy to bring the api back",
              lambda: (s := stack.state("api"))["RestartCount"] >= 1 and s["Running"]
              and s.get("Health", {}).get("Status") == "healthy", timeout=180)
        figures["api_back_healthy_s"] = round(time.monotonic() - crashed, 1)

        trainer = stack.container("trainer")
        code = sh("docker", "wait", trainer, timeout=900).stdout.strip()
        figures["up_to_finished_s"] = round(time.monotonic() - start, 1)
        print(json.dumps(figures))
        assert code == "0", stack.logs()

        # What the run stored, read in the postgres container: every query labelled once,
        # none asked twice, the experiment finished, and the labels are the oracle's.
        assert stack.psql("select status from experiment") == "finished"
        assert int(stack.psql("select count(*) from label")) == PAIRS
        assert int(stack.psql("select count(distinct query_id) from label")) == PAIRS
        assert int(stack.psql("select count(*) from query")) == PAIRS
        assert stack.psql("select distinct a.role from label l join account a "
                          "on a.id = l.annotator_id") == "oracle"
        assert stack.state("api")["Running"] and stack.state("oracle")["Running"]
