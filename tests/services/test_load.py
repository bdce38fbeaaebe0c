"""Load: 64 concurrent annotators against one `cbrlhf serve`, on SQLite and on PostgreSQL.

CBRLHF_LOAD_S sets the duration (10 s by default, at most 60)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.load import run_load
from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN

pytestmark = pytest.mark.slow


def test_64_annotators_lose_duplicate_and_overlease_nothing(database_url, tmp_path):
    seconds = min(60.0, float(os.environ.get("CBRLHF_LOAD_S", "10")))
    env = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN, "CBRLHF_DATABASE_URL": database_url}
    with serving(tmp_path / "data", env) as url:
        report = run_load(url, ADMIN_TOKEN, clients=64, duration_s=seconds, queries=4000)
    backend = "sqlite" if database_url.startswith("sqlite") else "postgres"
    print(f"\nload {backend}: {report['labels_acknowledged']} labels in {report['seconds']:.1f} s "
          f"({report['labels_per_s']:.0f}/s), p99 next {report['p99_ms']['next']:.0f} ms, "
          f"p99 label {report['p99_ms']['label']:.0f} ms")
    if os.environ.get("CBRLHF_ARTIFACTS"):
        out = Path(os.environ["CBRLHF_ARTIFACTS"]) / f"load-{backend}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2))
    assert report["errors"] == []
    assert report["labels_acknowledged"] > 64  # every client got work
    assert report["lost"] == report["duplicated"] == report["id_mismatch"] == 0
    assert report["unacknowledged_stored"] == 0
    assert report["labels_stored"] == report["labels_acknowledged"]
    assert report["over_leased"] == report["over_labelled"] == 0
