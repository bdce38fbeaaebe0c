"""Deployment: docker-compose.yml validated against the Compose spec (Debian's docker-compose),
every command a real `cbrlhf` command, the Dockerfile linted, and "compose without
containers": the same services as processes on loopback (PostgreSQL, a two-node Ray cluster,
`cbrlhf serve`, `cbrlhf oracle`, the trainer submitted to the cluster)."""

from __future__ import annotations

import os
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

    from services.cli import app

    cmd = typer.main.get_command(app)
    rest = list(args)
    while rest and hasattr(cmd, "commands") and rest[0] in cmd.commands:
        cmd = cmd.commands[rest.pop(0)]
    assert not hasattr(cmd, "commands"), f"{args}: not a cbrlhf command"
    return cmd, [a.split("=")[0] for a in rest if a.startswith("--")]


def test_every_service_runs_a_real_command(env_file):
    out = compose("--profile", "gpu", "config", env_file=env_file)
    spec = yaml.safe_load(out.stdout)
    checked = 0
    for name, service in spec["services"].items():
        command = service.get("command")
        if not command:
            continue
        if command[:2] == ["sh", "-c"]:
            parts = [p.split() for p in command[2].split("&&")]
        else:
            parts = [command]
        for argv in parts:
            argv = argv[1:] if argv[0] == "exec" else argv
            if argv[0] == "cbrlhf":
                cmd, options = _click_command(argv[1:])
                known = {o for p in cmd.params for o in p.opts + p.secondary_opts}
                assert set(options) <= known, (name, set(options) - known)
                checked += 1
            else:
                assert argv[0] == "ray" and argv[1] == "start", (name, argv)
    assert checked >= 4  # db upgrade, serve, run, oracle
    assert spec["services"]["api"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    gpu = spec["services"]["ray-worker-gpu"]["deploy"]["resources"]["reservations"]["devices"]
    assert gpu[0]["driver"] == "nvidia"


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
