"""A Python client of the labeling service's REST API, used by the trainer, the oracle, the
benchmarks and the tests.

Every write the service offers is idempotent (trajectories by key, queries by pair key, labels
by submission id), so the client retries network errors and 502/503/504 answers with the same
request until `retry_s` runs out: a service restart loses nothing and duplicates nothing."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import httpx

RETRY_STATUS = {502, 503, 504}


class ApiError(RuntimeError):
    def __init__(self, status: int, message: str, method: str = "", path: str = ""):
        super().__init__(f"{method} {path}: {status} {message}" if method else
                         f"{status} {message}")
        self.status = status
        self.message = message


def new_submission_id() -> str:
    return uuid.uuid4().hex


class LabelingClient:
    def __init__(self, url: str, token: str, *, timeout_s: float = 30.0, retry_s: float = 60.0,
                 transport: httpx.BaseTransport | None = None):
        self.url = url.rstrip("/")
        self.retry_s = retry_s
        self._http = httpx.Client(base_url=self.url, timeout=timeout_s, transport=transport,
                                  headers={"Authorization": f"Bearer {token}"})

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> LabelingClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ transport
    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        deadline = time.monotonic() + self.retry_s
        delay = 0.1
        while True:
            try:
                response = self._http.request(method, "/api/v1" + path, **kwargs)
            except httpx.TransportError as exc:
                if time.monotonic() + delay > deadline:
                    raise ApiError(0, f"the labeling service at {self.url} is unreachable "
                                      f"({type(exc).__name__})", method, path) from None
            else:
                if response.status_code not in RETRY_STATUS or time.monotonic() + delay > deadline:
                    if response.status_code >= 400:
                        raise ApiError(response.status_code, _detail(response), method, path)
                    return response
            time.sleep(delay)
            delay = min(delay * 2, 2.0)
            for f in (kwargs.get("files") or {}).values():  # rewind an upload before resending
                if hasattr(f[1], "seek"):
                    f[1].seek(0)

    def _json(self, method: str, path: str, **kwargs) -> Any:
        response = self.request(method, path, **kwargs)
        return None if response.status_code == 204 else response.json()

    # ------------------------------------------------------------------ endpoints
    def me(self) -> dict:
        return self._json("GET", "/me")

    def create_experiment(self, name: str, env: str, algorithm: str, config: dict | None = None,
                          **extra) -> dict:
        return self._json("POST", "/experiments", json={"name": name, "env": env,
                                                        "algorithm": algorithm,
                                                        "config": config or {}, **extra})

    def experiments(self) -> list[dict]:
        return self._json("GET", "/experiments")

    def experiment(self, experiment_id: int) -> dict:
        return self._json("GET", f"/experiments/{experiment_id}")

    def find_or_create_experiment(self, name: str, env: str, algorithm: str,
                                  config: dict | None = None, **extra) -> dict:
        """The experiment named `name` (a restarted trainer finds its own again)."""
        for exp in self.experiments():
            if exp["name"] == name:
                return exp
        return self.create_experiment(name, env, algorithm, config, **extra)

    def update_experiment(self, experiment_id: int, **fields) -> dict:
        return self._json("PATCH", f"/experiments/{experiment_id}", json=fields)

    def create_account(self, name: str, role: str, experiments: Iterable[int] = ()) -> dict:
        return self._json("POST", "/accounts",
                          json={"name": name, "role": role, "experiments": list(experiments)})

    def register_trajectory(self, **fields) -> dict:
        return self._json("POST", "/trajectories", json=fields)

    def register_trajectories(self, trajectories: list[dict]) -> list[dict]:
        """Each dict holds `register_trajectory`'s fields; one request, all or none."""
        return self._json("POST", "/trajectories/batch", json={"trajectories": trajectories})

    def upload_clip(self, trajectory_id: int, clip: str | Path | bytes, name: str = "clip.mp4") -> dict:
        """Upload a clip given as a file path or as the bytes of an MP4/WebM file."""
        if isinstance(clip, bytes):
            media = "video/webm" if name.endswith(".webm") else "video/mp4"
            return self._json("PUT", f"/trajectories/{trajectory_id}/clip",
                              files={"file": (name, clip, media)})
        path = Path(clip)
        with path.open("rb") as f:
            media = "video/webm" if path.suffix == ".webm" else "video/mp4"
            return self._json("PUT", f"/trajectories/{trajectory_id}/clip",
                              files={"file": (path.name, f, media)})

    def create_queries(self, queries: list[dict]) -> list[dict]:
        return self._json("POST", "/queries", json={"queries": queries})

    def queries(self, experiment_id: int, iteration: int | None = None,
                status: str | None = None) -> list[dict]:
        params = {"experiment": experiment_id, "iteration": iteration, "status": status}
        return self._json("GET", "/queries", params={k: v for k, v in params.items() if v is not None})

    def cancel_queries(self, query_ids: list[int], keep_leased: bool = False,
                       keep_started: bool = False) -> dict:
        return self._json("POST", "/queries/cancel",
                          json={"query_ids": query_ids, "keep_leased": keep_leased,
                                "keep_started": keep_started})

    def next_query(self, experiment_id: int | None = None) -> dict:
        params = {} if experiment_id is None else {"experiment": experiment_id}
        return self._json("GET", "/queries/next", params=params)

    def lease_queries(self, count: int, experiment_id: int | None = None) -> dict:
        """Up to `count` leased queries at once: {"queries": [...], "iteration_remaining",
        "retry_after_s"}."""
        return self._json("POST", "/queries/lease",
                          json={"count": count, "experiment": experiment_id})

    def release_lease(self, query_id: int) -> None:
        """Give a leased query back without labelling it."""
        self._json("DELETE", f"/queries/{query_id}/lease")

    def submit_label(self, query_id: int, y_r, y_c, z0, z1, *, time_ms: int | None = None,
                     submission_id: str | None = None) -> dict:
        body = {"submission_id": submission_id or new_submission_id(), "query_id": query_id,
                "y_r": y_r, "y_c": y_c, "z0": z0, "z1": z1, "time_ms": time_ms}
        return self._json("POST", "/labels", json=body)

    def labels_since(self, experiment_id: int, since: int = 0, limit: int = 1000,
                     include_gold: bool = False) -> dict:
        return self._json("GET", "/labels", params={"experiment": experiment_id, "since": since,
                                                    "limit": limit,
                                                    "include_gold": include_gold})

    def post_metrics(self, experiment_id: int, iteration: int, values: dict[str, float]) -> None:
        metrics = [{"iteration": iteration, "name": k, "value": float(v)} for k, v in values.items()]
        if metrics:
            self._json("POST", f"/experiments/{experiment_id}/metrics", json={"metrics": metrics})

    def metrics(self, experiment_id: int) -> list[dict]:
        return self._json("GET", f"/experiments/{experiment_id}/metrics")


def _detail(response: httpx.Response) -> str:
    try:
        detail = response.json().get("detail")
    except ValueError:
        return response.text[:500]
    return detail if isinstance(detail, str) else str(detail)
