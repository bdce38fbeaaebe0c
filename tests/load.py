"""A bounded load test of annotators: `clients` concurrent annotators, each leasing the next
query (`GET /queries/next`) and answering it (`POST /labels`) until `duration_s` runs out or
nothing is left, against one running service. Afterwards the stored labels are counted against
the 2xx answers: none may be lost or duplicated, and no query may have been handed to more
annotators than it asked for.

Used by tests/services/test_load.py (short) and `python tests/load.py URL ADMIN_TOKEN` (60 s).
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
import uuid
from collections import defaultdict
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cbrlhf.labeling.client import LabelingClient  # noqa: E402


def prepare(url: str, admin_token: str, clients: int, queries: int) -> dict:
    """An experiment with `queries` pending queries (every third wants two labels) and one
    assigned annotator token per client."""
    admin = LabelingClient(url, admin_token)
    exp = admin.create_experiment(f"load-{uuid.uuid4().hex[:6]}", "Swimmer", "cb-rlhf")["id"]
    trajs = [admin.register_trajectory(experiment_id=exp, key=f"t{i}", policy_version=0,
                                       iteration=1, seed=i, length=1, reward_return=float(i),
                                       cost_return=0.0)["id"] for i in range(2)]
    wanted = {}
    for start in range(0, queries, 1000):
        made = admin.create_queries([
            {"experiment_id": exp, "iteration": 1, "pair_key": f"q{j}", "traj0_id": trajs[0],
             "traj1_id": trajs[1], "labels_wanted": 2 if j % 3 == 0 else 1}
            for j in range(start, min(queries, start + 1000))])
        wanted.update({q["id"]: q["labels_wanted"] for q in made})
    tokens = [admin.create_account(f"load-{exp}-{i}", "annotator", [exp])["token"]
              for i in range(clients)]
    admin.close()
    return {"experiment": exp, "wanted": wanted, "tokens": tokens}


async def _annotator(http: httpx.AsyncClient, token: str, exp: int, deadline: float,
                     record: dict) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    while time.monotonic() < deadline:
        t0 = time.perf_counter()
        try:
            r = await http.get("/api/v1/queries/next", params={"experiment": exp}, headers=headers)
        except httpx.HTTPError as exc:
            record["errors"].append(f"GET /queries/next: {type(exc).__name__}")
            continue
        record["latency"]["next"].append(time.perf_counter() - t0)
        if r.status_code != 200:
            record["errors"].append(f"GET /queries/next: {r.status_code} {r.text[:200]}")
            continue
        query = r.json()["query"]
        if query is None:
            return  # nothing left for this annotator
        record["leased"][query["query_id"]].add(token)
        body = {"submission_id": f"load-{uuid.uuid4().hex}", "query_id": query["query_id"],
                "y_r": 1,
                "y_c": 0, "z0": -1, "z1": 1, "time_ms": 900}
        t0 = time.perf_counter()
        try:
            r = await http.post("/api/v1/labels", json=body, headers=headers)
        except httpx.HTTPError as exc:
            record["errors"].append(f"POST /labels: {type(exc).__name__}")
            continue
        record["latency"]["label"].append(time.perf_counter() - t0)
        if r.status_code in (200, 201):
            record["acked"][body["submission_id"]] = r.json()["id"]
        else:
            record["errors"].append(f"POST /labels: {r.status_code} {r.text[:200]}")


async def _run(url: str, setup: dict, duration_s: float) -> dict:
    record = {"errors": [], "acked": {}, "leased": defaultdict(set),
              "latency": {"next": [], "label": []}}
    limits = httpx.Limits(max_connections=len(setup["tokens"]) + 4)
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=limits) as http:
        deadline = time.monotonic() + duration_s
        t0 = time.monotonic()
        await asyncio.gather(*(_annotator(http, token, setup["experiment"], deadline, record)
                               for token in setup["tokens"]))
        record["seconds"] = time.monotonic() - t0
    return record


def run_load(url: str, admin_token: str, clients: int = 64, duration_s: float = 60.0,
             queries: int = 6000) -> dict:
    setup = prepare(url, admin_token, clients, queries)
    record = asyncio.run(_run(url, setup, duration_s))
    admin = LabelingClient(url, admin_token)
    stored, cursor = [], 0
    while True:
        page = admin.labels_since(setup["experiment"], since=cursor, limit=10_000)
        if not page["labels"]:
            break
        stored += page["labels"]
        cursor = page["cursor"]
    admin.close()
    per_query = defaultdict(int)
    for lab in stored:
        per_query[lab["query_id"]] += 1
    acked = record["acked"]
    stored_ids = {lab["submission_id"]: lab["id"] for lab in stored}

    def pct(values, q):
        return float(np.percentile(values, q) * 1000) if values else None

    return {
        "clients": clients, "seconds": record["seconds"], "errors": record["errors"],
        "labels_acknowledged": len(acked), "labels_stored": len(stored),
        "lost": sum(1 for sid in acked if sid not in stored_ids),
        "duplicated": len(stored) - len(stored_ids),
        "unacknowledged_stored": sum(1 for sid in stored_ids if sid not in acked),
        "id_mismatch": sum(1 for sid, i in acked.items() if stored_ids.get(sid, i) != i),
        "over_leased": sum(1 for q, who in record["leased"].items()
                           if len(who) > setup["wanted"][q]),
        "over_labelled": sum(1 for q, n in per_query.items() if n > setup["wanted"][q]),
        "labels_per_s": len(acked) / record["seconds"],
        "p50_ms": {k: pct(v, 50) for k, v in record["latency"].items()},
        "p99_ms": {k: pct(v, 99) for k, v in record["latency"].items()},
    }


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: python tests/load.py URL ADMIN_TOKEN [SECONDS] [CLIENTS]")
    seconds = float(sys.argv[3]) if len(sys.argv) > 3 else 60.0
    clients = int(sys.argv[4]) if len(sys.argv) > 4 else 64
    print(json.dumps(run_load(sys.argv[1], sys.argv[2], clients, seconds), indent=2))
