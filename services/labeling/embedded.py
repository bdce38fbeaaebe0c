"""The labeling service inside another process (the embedded default of `cbrlhf run`):
uvicorn on a thread, SQLite in a data directory, a generated admin token."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import httpx
import uvicorn

from cbrlhf.labeling.core.config import Settings
from cbrlhf.labeling.limits import server_options
from cbrlhf.labeling.main import create_app


def _port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


class EmbeddedService:
    def __init__(self, data_dir: Path, host: str = "127.0.0.1", port: int = 8000,
                 database_url: str | None = None):
        if port == 0 or not _port_free(host, port):
            with socket.socket() as s:  # the asked-for port is taken: any free one
                s.bind((host, 0))
                port = s.getsockname()[1]
        self.settings = Settings(data_dir=data_dir, database_url=database_url, dev=True)
        self.admin_token = self.settings.admin_token_value
        app = create_app(self.settings)
        self.url = f"http://{host}:{port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning",
                                                    access_log=False,
                                                    **server_options(self.settings)))
        self.thread = threading.Thread(target=self.server.run, name="labeling-service", daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/healthz", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
        raise RuntimeError(f"the embedded labeling service did not start on {self.url}")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
