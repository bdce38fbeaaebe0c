"""`cbrlhf serve` as a real process on a free loopback port, for the tests that need one."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from tests.pg import free_port

CBRLHF = str(Path(sys.executable).with_name("cbrlhf"))


def start_serve(data_dir: Path, env: dict[str, str], port: int,
                timeout_s: float = 60, log_level: str = "warning") -> subprocess.Popen:
    """Start `cbrlhf serve` on `port` with `env` added to this environment; returns once
    /healthz answers (its output goes to data_dir/serve.log)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "serve.log"
    with open(log_path, "a") as log:
        proc = subprocess.Popen([CBRLHF, "serve", "--host", "127.0.0.1", "--port", str(port),
                                 "--data-dir", str(data_dir), "--log-level", log_level],
                                env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(url + "/healthz").status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("cbrlhf serve did not start: " + log_path.read_text())
        time.sleep(0.2)


@contextmanager
def serving(data_dir: Path, env: dict[str, str], timeout_s: float = 60,
            log_level: str = "warning") -> Iterator[str]:
    """Run `cbrlhf serve` with `env` added to this environment; yields its URL once /healthz
    answers, stops it afterwards."""
    port = free_port()
    proc = start_serve(data_dir, env, port, timeout_s, log_level)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(10)
