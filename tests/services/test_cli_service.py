"""The service commands: serve, db upgrade, token, oracle — clear errors, and real work."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from cbrlhf.labeling.client import LabelingClient
from tests.services.conftest import ADMIN_TOKEN


def cbrlhf(*args, env=None, timeout=60):
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("CBRLHF_")}, **(env or {})}
    return subprocess.run([sys.executable, "-m", "cbrlhf.cli", *args], capture_output=True,
                          text=True, env=env, timeout=timeout)


def test_serve_refuses_unsafe_or_unreachable_settings(tmp_path):
    out = cbrlhf("serve", "--data-dir", str(tmp_path))
    assert out.returncode == 2 and "CBRLHF_ADMIN_TOKEN is not set" in out.stderr
    out = cbrlhf("serve", "--data-dir", str(tmp_path), env={"CBRLHF_ADMIN_TOKEN": "changeme"})
    assert out.returncode == 2 and "default or short value" in out.stderr
    out = cbrlhf("serve", "--database-url", "postgresql+psycopg://u:hunter2@127.0.0.1:1/db",
                 env={"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN})
    assert out.returncode == 2 and "cannot open the database" in out.stderr
    assert "hunter2" not in out.stderr + out.stdout and "Traceback" not in out.stderr
    out = cbrlhf("serve", env={"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN, "CBRLHF_LEASE_TTL_S": "-1"})
    assert out.returncode == 2 and "lease_ttl_s" in out.stderr


def test_db_upgrade_is_idempotent(tmp_path):
    url = f"sqlite:///{tmp_path / 'x.db'}"
    out = cbrlhf("db", "upgrade", "--database-url", url)
    assert out.returncode == 0 and "schema empty -> 0003" in out.stdout, out.stderr
    out = cbrlhf("db", "upgrade", "--database-url", url)
    assert out.returncode == 0 and "schema 0003 -> 0003" in out.stdout


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_token_and_oracle_commands(server):  # noqa: F811
    out = cbrlhf("token", "alice", "--role", "oracle", "--api", server,
                 env={"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN})
    assert out.returncode == 0, out.stderr
    token = out.stdout.strip().splitlines()[-1]
    assert LabelingClient(server, token).me() == {"id": 2, "name": "alice", "role": "oracle",
                                                  "experiments": None}
    out = cbrlhf("token", "alice", "--api", server, env={"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN})
    assert out.returncode == 2 and "exists" in out.stderr
    out = cbrlhf("token", "bob", "--role", "boss", "--api", server,
                 env={"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN})
    assert out.returncode == 2 and "role" in out.stderr
    annotator = LabelingClient(server, ADMIN_TOKEN).create_account("carol", "annotator")["token"]
    out = cbrlhf("oracle", "--api", server, "--token", annotator)
    assert out.returncode == 2 and "needs role oracle" in out.stderr
    out = cbrlhf("oracle", "--api", server, "--token", token, "--teacher", "genius")
    assert out.returncode == 2 and "unknown teacher 'genius'" in out.stderr
    out = cbrlhf("oracle", "--api", server, "--token", token, "--idle-exit", "0.2")
    assert out.returncode == 0 and "gave 0 label(s)" in out.stdout
    out = cbrlhf("oracle", "--api", "http://127.0.0.1:9", "--token", token, "--retry", "1")
    assert out.returncode == 2 and "unreachable" in out.stderr and "Traceback" not in out.stderr
