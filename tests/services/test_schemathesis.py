"""schemathesis against a running `cbrlhf serve`: every operation, with an admin token, an
annotator's token and no token. No answer may be a 5xx, and each must match the status codes,
content types and response schemas that /openapi.json documents."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN

SCHEMATHESIS = str(Path(sys.executable).with_name("schemathesis"))
CHECKS = ("not_a_server_error,status_code_conformance,content_type_conformance,"
          "response_schema_conformance")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("schemathesis")
    # the fuzzer sends bad tokens to every operation by design: the throttle that answers
    # them 429 has its own tests (test_hardening_round2.py), so here it does not bind
    env = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN,
           "CBRLHF_DATABASE_URL": f"sqlite:///{root / 'labels.db'}",
           "CBRLHF_AUTH_FAILURE_BURST": "100000"}
    with serving(root / "data", env) as url:
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        exp = httpx.post(url + "/api/v1/experiments", headers=admin,
                         json={"name": "fuzz", "env": "Swimmer", "algorithm": "cb-rlhf"}).json()
        person = httpx.post(url + "/api/v1/accounts", headers=admin, json={
            "name": "fuzzer", "role": "annotator", "experiments": [exp["id"]]}).json()
        yield url, {"admin": ADMIN_TOKEN, "annotator": person["token"], "none": None}


@pytest.mark.parametrize("who", ["admin", "annotator", "none"])
def test_every_operation_answers_within_its_schema(served, who):
    url, tokens = served
    headers = [] if tokens[who] is None else ["-H", f"Authorization: Bearer {tokens[who]}"]
    run = subprocess.run([SCHEMATHESIS, "run", url + "/openapi.json", "--checks", CHECKS,
                          "--max-examples", "10", "--seed", "1",
                          "--phases", "examples,coverage,fuzzing", *headers],
                         capture_output=True, text=True, timeout=600)
    assert "Operations:" in run.stdout and "31 selected" in run.stdout.replace("  ", " "), \
        run.stdout[-3000:]
    assert run.returncode == 0, run.stdout[-6000:]
    if os.environ.get("CBRLHF_ARTIFACTS"):  # the run's summary: operations, cases, warnings
        out = Path(os.environ["CBRLHF_ARTIFACTS"]) / f"schemathesis-{who}.txt"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(run.stdout[run.stdout.rfind("Operations:"):])
