"""What every benchmark records about the machine it ran on, so that figures from different
machines are never compared by mistake."""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path


def cpu_model() -> str:
    """The processor's model name (one rule with the sweep's sessions.log)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from cbrlhf.sweep import processor

    return processor()


def describe() -> dict:
    return {"cpu": cpu_model(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d")}
