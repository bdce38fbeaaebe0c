"""The screenshots in docs/img show the UI as it is: none is older than the UI files it shows.
They are taken by the browser tests (tests/webui/test_browser.py, into $CBRLHF_ARTIFACTS);
after a change to the UI, copy the new ones into docs/img."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LABELING = ["webui/index.html", "webui/label.js", "webui/app.css", "webui/api.js"]
DASHBOARD = ["webui/dashboard.html", "webui/dashboard.js", "webui/app.css", "webui/api.js"]
SHOWS = {"docs/img/labeling.png": LABELING, "docs/img/dashboard.png": DASHBOARD,
         "docs/img/dashboard-human-run.png": DASHBOARD,
         "docs/img/dashboard-async-human-run.png": DASHBOARD}


def last_change(path: str) -> float:
    """When `path` last changed: its last commit, or now if it has uncommitted changes."""
    dirty = subprocess.run(["git", "status", "--porcelain", "--", path], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.strip()
    if dirty:
        return time.time()
    out = subprocess.run(["git", "log", "-1", "--format=%ct", "--", path], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.strip()
    return float(out) if out else time.time()


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="needs the repository's history")
@pytest.mark.parametrize("screenshot", sorted(SHOWS))
def test_no_screenshot_is_older_than_the_ui_it_shows(screenshot):
    taken = last_change(screenshot)
    stale = [f for f in SHOWS[screenshot] if last_change(f) > taken]
    assert not stale, (f"{screenshot} is older than {stale}: run the browser tests "
                       f"(pytest -m browser, CBRLHF_ARTIFACTS=DIR) and copy the new one from DIR")
