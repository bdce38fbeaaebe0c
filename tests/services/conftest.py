"""Fixtures of the service tests: each runs on SQLite and on a real PostgreSQL server."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import pytest
from fastapi.testclient import TestClient

from cbrlhf.labeling.core.config import Settings
from cbrlhf.labeling.main import create_app
from tests.pg import PostgresServer
from tests.servers import serving

ADMIN_TOKEN = "admin-token-for-tests-0123456789"
_db_numbers = itertools.count()


@pytest.fixture(scope="session")
def postgres_server():
    server = PostgresServer()
    yield server
    server.close()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'labels.db'}"
    server = request.getfixturevalue("postgres_server")
    return server.create_database(f"test_{next(_db_numbers)}")


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


@dataclass
class Service:
    """A TestClient with helpers to make the objects most tests need."""

    http: TestClient
    settings: Settings

    admin = auth(ADMIN_TOKEN)

    def ok(self, method: str, path: str, token_headers: dict | None = None, expect: int = 200,
           **kwargs):
        r = self.http.request(method, "/api/v1" + path, headers=token_headers or self.admin,
                              **kwargs)
        assert r.status_code == expect, (r.status_code, r.text)
        return r.json() if r.content and r.headers.get("content-type", "").startswith(
            "application/json") else r

    def person(self, name: str, role: str = "annotator", experiments=()) -> dict:
        made = self.ok("POST", "/accounts", expect=201,
                       json={"name": name, "role": role, "experiments": list(experiments)})
        return auth(made["token"])

    def experiment(self, name: str = "exp", **extra) -> int:
        body = {"name": name, "env": "Swimmer", "algorithm": "cb-rlhf", **extra}
        return self.ok("POST", "/experiments", expect=201, json=body)["id"]

    def trajectory(self, experiment_id: int, key: str, rewards, costs, iteration: int = 1,
                   policy_version: int = 0) -> int:
        body = {"experiment_id": experiment_id, "key": key, "policy_version": policy_version,
                "iteration": iteration, "seed": 0, "length": len(rewards),
                "reward_return": float(sum(rewards)), "cost_return": float(sum(costs)),
                "rewards": list(map(float, rewards)), "costs": list(map(float, costs))}
        return self.ok("POST", "/trajectories", expect=201, json=body)["id"]

    def queries(self, experiment_id: int, n: int, iteration: int = 1, wanted: int | None = None,
                gold: bool = False, prefix: str = "") -> list[dict]:
        qs = []
        for i in range(n):
            key = f"{prefix}{iteration}-{i}"
            t0 = self.trajectory(experiment_id, f"{key}/0", [1.0, float(i)], [0.0, 0.0], iteration)
            t1 = self.trajectory(experiment_id, f"{key}/1", [2.0, 0.0], [0.0, 0.5], iteration)
            q = {"experiment_id": experiment_id, "iteration": iteration, "pair_key": key,
                 "traj0_id": t0, "traj1_id": t1, "gold": gold}
            if wanted is not None:
                q["labels_wanted"] = wanted
            qs.append(q)
        return self.ok("POST", "/queries", expect=201, json={"queries": qs})

    def label(self, who: dict, query_id: int, expect: int = 201, sid: str | None = None,
              y_r=1, y_c=1, z0=-1, z1=1, **extra):
        body = {"submission_id": sid or f"sub-{query_id}-{who['Authorization'][-8:]}",
                "query_id": query_id, "y_r": y_r, "y_c": y_c, "z0": z0, "z1": z1, **extra}
        return self.ok("POST", "/labels", who, expect=expect, json=body)


def make_service(database_url: str, tmp_path, **settings) -> tuple[Settings, object]:
    cfg = Settings(data_dir=tmp_path / "data", database_url=database_url,
                   admin_token=ADMIN_TOKEN, **settings)
    return cfg, create_app(cfg)


@pytest.fixture
def service(database_url, tmp_path):
    cfg, app = make_service(database_url, tmp_path)
    with TestClient(app) as http:
        yield Service(http, cfg)


@pytest.fixture
def server(database_url, tmp_path):
    """A real `cbrlhf serve` process on a free loopback port."""
    with serving(tmp_path / "data", {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN,
                                     "CBRLHF_DATABASE_URL": database_url}) as url:
        yield url
