"""`docker compose up`, executed: the project image built with the real Dockerfile, the whole
stack of docker-compose.yml in containers (PostgreSQL, the labeling service, a two-node Ray
cluster, the trainer and the oracle) started beside a CPU hog, a synthetic-oracle experiment
run to the end, and the labeling service and then the trainer crashed mid-run. Every
container is on the host network (see containers.host_network_rewrite); the figures of the
run go to CBRLHF_ARTIFACTS."""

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
    cpu_hog,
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


STALL_S = 240  # the stack showed no sign of progress for this long: it is stuck
LONGEST_S = 1500  # and no wait lasts longer than this, progress or not
HOG_S = 120  # the most the CPU hog beside the stack's start may last


def _trainer_gave_up(stack: Stack) -> str | None:
    """Why the trainer is down for good: it failed and its restart policy has given up."""
    try:
        state = stack.state("trainer")
    except RuntimeError:
        return None
    if state["Status"] == "exited" and state["ExitCode"] != 0:  # "restarting" while it will
        return (f"the trainer exited with {state['ExitCode']} after {state['RestartCount']} "
                "restarts")
    return None


def _wait(what: str, check, stack: Stack, every: float = 1.0):
    """`check()`'s first true value. The deadline moves on while the stack shows progress
    (containers starting and turning healthy, queries, labels, iterations, the trainer's
    output), so a slow machine gets the time it needs; a stuck stack, or a trainer that gave
    up, fails at once with the lines of the services' logs that say why."""
    start = moved = time.monotonic()
    signs = None
    while True:
        try:
            value = check()
        except RuntimeError:  # not up yet
            value = None
        if value:
            return value
        now = time.monotonic()
        if (current := stack.signs_of_progress()) != signs:
            signs, moved = current, now
        gave_up = _trainer_gave_up(stack)
        if gave_up or now - moved > STALL_S or now - start > LONGEST_S:
            why = gave_up or (f"nothing moved for {now - moved:.0f} s" if now - moved > STALL_S
                              else f"still going after {now - start:.0f} s")
            raise AssertionError(f"waiting for {what}: {why} (last seen: {signs})\n"
                                 f"{stack.what_went_wrong()}")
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
        # The stack starts beside two busy processes, as on a machine other work loads: the
        # Ray nodes' joins can time out, and must be tried again rather than end the run.
        start = time.monotonic()
        with cpu_hog(HOG_S, processes=2):
            try:
                stack("up", "-d")
            except RuntimeError as exc:  # e.g. a service that never turned healthy
                raise AssertionError(f"{exc}\n{stack.what_went_wrong()}") from None
            labels = _wait("the first label",
                           lambda: int(stack.psql("select count(*) from label")), stack, every=0.5)
        figures["up_to_first_label_s"] = round(time.monotonic() - start, 1)
        figures["hog_s"] = round(min(time.monotonic() - start, HOG_S), 1)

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
              and s.get("Health", {}).get("Status") == "healthy", stack)
        figures["api_back_healthy_s"] = round(time.monotonic() - crashed, 1)

        # A crash of the trainer once an outer iteration is checkpointed: its restart policy
        # starts it again, into the same run directory, and the run goes on from there.
        _wait("the first checkpointed iteration",
              lambda: int(stack.psql("select count(distinct iteration) from metric")), stack,
              every=0.2)
        trainer = stack.state("trainer")
        assert trainer["Running"], "the run finished before its trainer could be crashed"
        os.kill(trainer["Pid"], signal.SIGKILL)
        crashed = time.monotonic()
        _wait("the restart policy to bring the trainer back",
              lambda: (s := stack.state("trainer"))["RestartCount"] >= 1 and s["Running"], stack)
        figures["trainer_back_s"] = round(time.monotonic() - crashed, 1)

        _wait("the trainer to finish", lambda: stack.state("trainer")["Status"] == "exited",
              stack)
        figures["up_to_finished_s"] = round(time.monotonic() - start, 1)
        trainer_log = stack.logs("trainer", tail=5000)
        figures["trainer_join_retries"] = trainer_log.count("ray start failed: trying again")
        print(json.dumps(figures))
        assert stack.state("trainer")["ExitCode"] == 0, stack.what_went_wrong()

        # Resumed, not started over: the run directory's metrics hold the first outer
        # iteration once (a fresh start would have run it again) and end with the last.
        metrics = sh("docker", "exec", stack.container("ray-head"), "cat",
                     "/runs/compose/metrics.jsonl").stdout.splitlines()
        iterations = figures["metrics_iterations"] = [json.loads(m)["iteration"] for m in metrics]
        assert iterations.count(1) == 1 and iterations[-1] == 3, iterations
        assert iterations == sorted(iterations), iterations

        # What the run stored, read in the postgres container: every query labelled once,
        # none asked twice, the experiment finished, and the labels are the oracle's.
        assert stack.psql("select status from experiment") == "finished"
        assert int(stack.psql("select count(*) from label")) == PAIRS
        assert int(stack.psql("select count(distinct query_id) from label")) == PAIRS
        assert int(stack.psql("select count(*) from query")) == PAIRS
        assert stack.psql("select distinct a.role from label l join account a "
                          "on a.id = l.annotator_id") == "oracle"
        assert stack.state("api")["Running"] and stack.state("oracle")["Running"]
