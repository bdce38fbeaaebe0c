"""Deployment: docker-compose.yml validated against the Compose spec (Debian's docker-compose),
every command a real `cbrlhf` command, the Dockerfile linted, and "compose without
containers": the same services as processes on loopback (PostgreSQL, a two-node Ray cluster,
`cbrlhf serve`, `cbrlhf oracle`, the trainer submitted to the cluster)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from contextlib import ExitStack
from pathlib import Path

import psycopg
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
REQUIRE = os.environ.get("CBRLHF_REQUIRE_ALL") == "1"
SECRETS = {"POSTGRES_PASSWORD": "pw-" + "x" * 20, "CBRLHF_ADMIN_TOKEN": "admin-" + "a" * 24,
           "CBRLHF_TRAINER_TOKEN": "trainer-" + "t" * 24, "CBRLHF_ORACLE_TOKEN": "oracle-" + "o" * 24}


def tool(name: str) -> str:
    path = shutil.which(name) or (str(BIN / name) if (BIN / name).exists() else None)
    if path is None:
        if REQUIRE:
            pytest.fail(f"{name} is needed here")
        pytest.skip(f"{name} is not installed")
    return path


def compose(*args: str, env_file: Path) -> subprocess.CompletedProcess:
    return subprocess.run([tool("docker-compose"), "--env-file", str(env_file), "-f",
                           str(ROOT / "docker-compose.yml"), *args], capture_output=True,
                          text=True, cwd=ROOT)


@pytest.fixture
def env_file(tmp_path):
    text = (ROOT / ".env.example").read_text()
    for key, value in SECRETS.items():
        text = text.replace(f"{key}=\n", f"{key}={value}\n")
    path = tmp_path / ".env"
    path.write_text(text)
    return path


def test_compose_file_follows_the_spec_in_both_profiles(env_file, tmp_path):
    for profile in ("cpu", "gpu"):
        out = compose("--profile", profile, "config", "-q", env_file=env_file)
        assert out.returncode == 0, out.stderr
    # secrets are required, not defaulted: without them the file does not resolve
    empty = tmp_path / "empty.env"
    empty.write_text("")
    out = compose("--profile", "cpu", "config", "-q", env_file=empty)
    assert out.returncode != 0 and "POSTGRES_PASSWORD" in out.stderr


def _click_command(args: list[str]):
    """The click command an argv reaches, and the options it names."""
    import typer

    from cbrlhf.cli import app

    cmd = typer.main.get_command(app)
    rest = list(args)
    while rest and hasattr(cmd, "commands") and rest[0] in cmd.commands:
        cmd = cmd.commands[rest.pop(0)]
    assert not hasattr(cmd, "commands"), f"{args}: not a cbrlhf command"
    return cmd, [a.split("=")[0] for a in rest if a.startswith("--")]


# the shell's own words and commands, around the ray and cbrlhf commands
SHELL_ONLY = {"for", "done", "break", "exit", "[", "echo", "sleep"}


def test_every_service_runs_a_real_command(env_file):
    out = compose("--profile", "gpu", "config", env_file=env_file)
    spec = yaml.safe_load(out.stdout)
    checked = 0
    for name, service in spec["services"].items():
        command = service.get("command")
        if not command:
            continue
        if command[:2] == ["sh", "-c"]:
            parts = [p.split() for p in re.split(r"&&|\|\||;", command[2])]
        else:
            parts = [command]
        for argv in parts:
            while argv and argv[0] in ("exec", "do"):
                argv = argv[1:]
            if not argv or argv[0] in SHELL_ONLY:
                continue
            if argv[0] == "cbrlhf":
                cmd, options = _click_command(argv[1:])
                known = {o for p in cmd.params for o in p.opts + p.secondary_opts}
                assert set(options) <= known, (name, set(options) - known)
                checked += 1
            else:
                assert argv[0] == "ray" and argv[1] in ("start", "stop"), (name, argv)
    assert checked >= 4  # db upgrade, serve, run, oracle
    assert spec["services"]["api"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    gpu = spec["services"]["ray-worker-gpu"]["deploy"]["resources"]["reservations"]["devices"]
    assert gpu[0]["driver"] == "nvidia"


FAKE_RAY = """#!/bin/sh
echo "ray $1" >> "$CALLS"
if [ "$1" = start ]; then
    tries=$(cat "$CALLS.starts" 2>/dev/null || echo 0)
    echo $((tries + 1)) > "$CALLS.starts"
    if [ "$tries" -lt "$FAILURES" ]; then
        echo "The current node timed out during startup ... the GCS has become overloaded" >&2
        exit 1
    fi
fi
"""


def _run_trainer_command(env_file: Path, tmp_path: Path, failures: int):
    """The trainer's own shell command, as its container runs it, with `ray` failing its
    first `failures` starts; `sleep` and `cbrlhf` are stand-ins that only note their call."""
    spec = yaml.safe_load(compose("--profile", "cpu", "config", env_file=env_file).stdout)
    command = spec["services"]["trainer"]["command"]
    assert command[:2] == ["sh", "-c"]
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    calls = tmp_path / f"calls-{failures}"
    for name, script in {"ray": FAKE_RAY, "sleep": '#!/bin/sh\necho "sleep $1" >> "$CALLS"\n',
                         "cbrlhf": '#!/bin/sh\necho "cbrlhf $1" >> "$CALLS"\n'}.items():
        (bin_dir / name).write_text(script)
        (bin_dir / name).chmod(0o755)
    out = subprocess.run(["sh", "-c", command[2].replace("$$", "$")],  # as compose passes it
                         env={"PATH": f"{bin_dir}:/usr/bin:/bin", "CALLS": str(calls),
                              "FAILURES": str(failures)},
                         capture_output=True, text=True, timeout=60)
    return out, calls.read_text().splitlines()


def test_the_trainer_retries_joining_a_busy_cluster_with_growing_waits(env_file, tmp_path):
    out, calls = _run_trainer_command(env_file, tmp_path, failures=2)
    assert out.returncode == 0, out.stderr
    assert calls == ["ray start", "ray stop", "sleep 5", "ray start", "ray stop", "sleep 10",
                     "ray start", "cbrlhf run"]
    assert out.stderr.count("ray start failed: trying again") == 2

    # never joined: it gives up with a reason and fails, for its restart policy
    out, calls = _run_trainer_command(env_file, tmp_path, failures=99)
    assert out.returncode != 0 and "ray start failed: giving up" in out.stderr
    assert calls.count("ray start") == 5 and "cbrlhf run" not in calls
    assert [c for c in calls if c.startswith("sleep")] == ["sleep 5", "sleep 10", "sleep 20",
                                                          "sleep 40"]


def test_a_crashed_trainer_is_restarted_into_its_run_directory(env_file):
    spec = yaml.safe_load(compose("--profile", "cpu", "config", env_file=env_file).stdout)
    trainer = spec["services"]["trainer"]
    # a crash (a non-zero exit) restarts it, a finished run (exit 0) does not
    assert trainer["restart"].startswith("on-failure"), trainer["restart"]
    # the same run directory each time, on the volume the Ray nodes write checkpoints to
    assert "--out /runs/compose" in trainer["command"][2]
    for name in ("trainer", "ray-head", "ray-worker"):
        assert "runs:/runs:rw" in spec["services"][name]["volumes"], name


def test_joining_a_busy_cluster_is_retried_with_growing_waits(monkeypatch, caplog):
    from cbrlhf import pipeline

    tries = []

    def init(address, **kwargs):
        tries.append(address)
        if len(tries) <= failures:
            raise ConnectionError("the GCS has become overloaded")

    waits = []
    monkeypatch.setattr(pipeline.ray, "is_initialized", lambda: False)
    monkeypatch.setattr(pipeline.ray, "init", init)
    monkeypatch.setattr(pipeline.ray, "shutdown", lambda: None)
    monkeypatch.setattr(pipeline.time, "sleep", waits.append)
    failures = 2
    assert pipeline.start_ray("ray-head:6379") is False
    assert tries == ["ray-head:6379"] * 3 and waits == list(pipeline.JOIN_RETRY_IN_S[:2])
    assert "the GCS has become overloaded" in caplog.text

    # every try failed: the last error, not a silent local cluster
    tries.clear()
    waits.clear()
    failures = 99
    with pytest.raises(ConnectionError, match="overloaded"):
        pipeline.start_ray("ray-head:6379")
    assert len(tries) == len(pipeline.JOIN_RETRY_IN_S) + 1
    assert waits == list(pipeline.JOIN_RETRY_IN_S)
    assert sorted(waits) == waits and waits[-1] > waits[0]


def test_dockerfile_lints_clean():
    out = subprocess.run([tool("hadolint"), "--config", str(ROOT / ".hadolint.yaml"),
                          str(ROOT / "Dockerfile")], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.postgres
@pytest.mark.ray
def test_compose_without_containers(tmp_path):
    from tests.pg import PostgresServer
    from tests.raycluster import LoopbackCluster
    from tests.servers import serving

    pg = PostgresServer()
    cluster = LoopbackCluster(head_cpus=1)
    procs = []
    stack = ExitStack()
    try:
        cluster.add_node(cpus=2)
        cluster.wait_for_nodes(2)
        import ray

        ray.init(address=cluster.address, logging_level="ERROR", log_to_driver=False)
        try:
            cluster.wait_until_ready()
        finally:
            ray.shutdown()
        url_db = pg.create_database("cbrlhf")
        env = {**cluster.env, "CBRLHF_DATABASE_URL": url_db,
               **{k: v for k, v in SECRETS.items() if k.startswith("CBRLHF_")}}
        subprocess.run([str(BIN / "cbrlhf"), "db", "upgrade"], env=env, check=True,
                       capture_output=True, timeout=120)
        api = stack.enter_context(serving(tmp_path / "data", env))
        procs.append(subprocess.Popen([str(BIN / "cbrlhf"), "oracle", "--api", api],
                                      env={**env, "CBRLHF_TOKEN": SECRETS["CBRLHF_ORACLE_TOKEN"]},
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        trainer = subprocess.run(
            [str(BIN / "cbrlhf"), "run", "--ray-address", cluster.address, "--api", api,
             "--preset", "test", "--steps", "200", "--pairs-per-iter", "4", "--workers", "2",
             "--no-clips", "--out", str(tmp_path / "runs" / "compose")],
            env={**env, "CBRLHF_TOKEN": SECRETS["CBRLHF_TRAINER_TOKEN"]}, capture_output=True,
            text=True, timeout=600)
        assert trainer.returncode == 0, trainer.stdout + trainer.stderr
        with psycopg.connect(url_db.replace("postgresql+psycopg", "postgresql")) as conn:
            labels = conn.execute("select count(*) from label").fetchone()[0]
            status = conn.execute("select status from experiment").fetchone()[0]
            annotators = {r[0] for r in conn.execute(
                "select distinct a.name from label l join account a on a.id = l.annotator_id")}
        assert labels == 4 and status == "finished" and annotators == {"oracle"}
    finally:
        for p in procs:
            p.terminate()
            p.wait(10)
        stack.close()
        cluster.stop()
        pg.close()
