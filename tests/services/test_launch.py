"""Launch from the service: POST /experiments with `launch` submits `cbrlhf run` as a Ray job
(Job Submission API), and the experiment's status follows the job."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN, auth

pytestmark = [pytest.mark.ray]
BIN = Path(sys.executable).parent
H = auth(ADMIN_TOKEN)


@pytest.fixture
def cluster_and_service(tmp_path):
    from tests.raycluster import LoopbackCluster

    cluster = LoopbackCluster(head_cpus=2, dashboard=True)
    cluster.wait_for_nodes(1)
    env = cluster.env
    serve_env = {**env, "CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN,
                 "CBRLHF_RAY_ADDRESS": f"http://127.0.0.1:{cluster.dashboard_port}",
                 "CBRLHF_RUNS_DIR": str(tmp_path / "runs")}
    oracle = None
    try:
        with serving(tmp_path / "data", serve_env) as url:
            oracle_token = httpx.post(url + "/api/v1/accounts", headers=H,
                                      json={"name": "oracle", "role": "oracle"}).json()["token"]
            oracle = subprocess.Popen([str(BIN / "cbrlhf"), "oracle", "--api", url, "--token",
                                       oracle_token], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL)
            yield url, tmp_path
    finally:
        if oracle is not None:
            oracle.terminate()
            oracle.wait(10)
        cluster.stop()


def wait_for(url: str, exp_id: int, states: set[str], timeout_s: float = 420) -> dict:
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        exp = httpx.get(f"{url}/api/v1/experiments/{exp_id}", headers=H).json()
        if not seen or seen[-1] != exp["status"]:
            seen.append(exp["status"])
        if exp["status"] in states:
            exp["seen"] = seen
            return exp
        time.sleep(1)
    raise AssertionError(f"experiment {exp_id} stayed {seen}")


def test_launched_experiments_follow_their_ray_job(cluster_and_service):
    url, tmp = cluster_and_service
    body = {"name": "launched", "env": "Swimmer", "algorithm": "cb-rlhf",
            "launch": {"preset": "test", "steps": 200, "pairs_per_iter": 4, "workers": 1,
                       "clips": False}}
    r = httpx.post(url + "/api/v1/experiments", headers=H, json=body, timeout=60)
    assert r.status_code == 201, r.text
    exp = r.json()
    assert exp["status"] == "pending" and exp["job_id"].startswith("cbrlhf-")
    done = wait_for(url, exp["id"], {"finished", "failed"})
    assert done["status"] == "finished", (done["error"], (tmp / "data" / "serve.log").read_text()[-2000:])
    assert done["labels_received"] == 4
    assert (tmp / "runs" / "launched" / "metrics.jsonl").is_file()

    # a job that fails: its experiment says so, with the job's message
    bad = {**body, "name": "broken", "launch": {**body["launch"], "overrides": ["sac.lr=fast"]}}
    exp = httpx.post(url + "/api/v1/experiments", headers=H, json=bad, timeout=60).json()
    failed = wait_for(url, exp["id"], {"finished", "failed"}, timeout_s=180)
    assert failed["status"] == "failed" and failed["error"]
