"""The reference pages under docs/reference/ are what scripts/reference_docs.py makes from the
code now: a setting, a command option or a route that changed without the page fails here."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "reference_docs.py"


def _script():
    spec = importlib.util.spec_from_file_location("reference_docs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("reference_docs", module)
    spec.loader.exec_module(module)
    return module


reference_docs = _script()


@pytest.mark.parametrize("page", list(reference_docs.PAGES))
def test_reference_page_is_current(page: str):
    path = reference_docs.REFERENCE / page
    assert path.is_file(), f"{path.relative_to(ROOT)} is missing: run python scripts/reference_docs.py"
    assert path.read_text(encoding="utf-8") == reference_docs.PAGES[page](), (
        f"{path.relative_to(ROOT)} is stale: run python scripts/reference_docs.py")


def test_every_documented_field_of_config_py_reaches_the_page():
    """The docstrings are read from the syntax tree: one that moved to another field, or a
    field that lost its docstring, shows here."""
    docs, _ = reference_docs.field_docs()
    text = reference_docs.render_config()
    assert docs["SACConfig"]["tau"] == "Polyak factor of the target critics."
    assert "| `sac.tau` | `float` | `0.005` | Polyak factor of the target critics. |" in text
    assert "| `feedback.teacher.beta` |" in text
