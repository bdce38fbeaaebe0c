"""Hardening, second round (issue 34, items 4-10): text that cannot be stored, wrong-typed
config sections, admin token rotation, the role decided before the body is read, throttled
authentication failures, CSV export escaping, security headers, strict answer types and
experiment scopes for trainer and oracle tokens. Each runs on SQLite and PostgreSQL where a
database is involved (the `service` fixture)."""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.services.conftest import Service

BAD_CHARS = ["\udc80", "\ud800", "\udfff", "\x00"]


def unstorable_text():
    """Text that cannot be stored and served back: a lone surrogate or a NUL somewhere."""
    bad = st.sampled_from(BAD_CHARS) | st.integers(0xD800, 0xDFFF).map(chr)
    around = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=5)
    return st.builds(lambda a, b, c: a + b + c, around, bad, around)


def _post_raw(service: Service, method: str, path: str, body, headers=None):
    # ensure_ascii: a lone surrogate travels as the JSON escape \udc80 (valid JSON text)
    data = json.dumps(body, ensure_ascii=True)
    return service.http.request(method, "/api/v1" + path, content=data,
                                headers={**(headers or service.admin),
                                         "Content-Type": "application/json"})


# ---- 4. text that cannot be stored is refused before anything is written
def test_unstorable_config_text_is_422_and_the_list_still_answers(service: Service):
    for bad in BAD_CHARS:
        for config in ({"note": f"a{bad}b"}, {f"k{bad}": 1}, {"sac": {"x": {bad: [1]}}},
                       {"tags": ["ok", bad]}):
            r = _post_raw(service, "POST", "/experiments", {"name": "poison", "env": "Swimmer",
                                                            "algorithm": "cb-rlhf",
                                                            "config": config})
            assert r.status_code == 422 and "cannot be stored" in r.json()["detail"], r.text
            assert r.json()["detail"].startswith("request: config"), r.text
        assert service.ok("GET", "/experiments") == []


def test_unstorable_error_text_is_422_and_nothing_changes(service: Service):
    exp = service.experiment()
    before = service.ok("GET", f"/experiments/{exp}")
    for bad in BAD_CHARS:
        r = _post_raw(service, "PATCH", f"/experiments/{exp}", {"status": "failed",
                                                                "error": f"boom{bad}"})
        assert r.status_code == 422 and "request: error contains" in r.json()["detail"], r.text
    assert service.ok("GET", f"/experiments/{exp}") == before


def _write_routes(service: Service, ids: dict, s: str) -> list[tuple[str, str, object]]:
    """Every write route with `s` in each of its text positions (and as a key)."""
    exp, traj, q = ids["exp"], ids["traj"], ids["query"]
    good_exp = {"name": "new", "env": "Swimmer", "algorithm": "cb-rlhf"}
    traj_body = {"experiment_id": exp, "key": "k", "policy_version": 0, "iteration": 1,
                 "seed": 0, "length": 1, "reward_return": 0.0, "cost_return": 0.0}
    query = {"experiment_id": exp, "iteration": 1, "pair_key": "p", "traj0_id": traj,
             "traj1_id": traj}
    label = {"submission_id": "sub-000001", "query_id": q, "y_r": 1, "y_c": 1, "z0": 1,
             "z1": -1}
    out = []
    for field in ("name", "env", "algorithm"):
        out.append(("POST", "/experiments", {**good_exp, field: s}))
    out += [("POST", "/experiments", {**good_exp, "config": {"note": s}}),
            ("POST", "/experiments", {**good_exp, "config": {s: 1}}),
            ("POST", "/experiments", {**good_exp, "launch": {"preset": s}}),
            ("POST", "/experiments", {**good_exp, s: 1}),
            ("PATCH", f"/experiments/{exp}", {"error": s}),
            ("PATCH", f"/experiments/{exp}", {"status": s}),
            ("POST", f"/experiments/{exp}/assignments", {"account_id": s}),
            ("POST", f"/experiments/{exp}/metrics", {"metrics": [{"iteration": 1, "name": s,
                                                                  "value": 1.0}]}),
            ("POST", "/accounts", {"name": s, "role": "annotator"}),
            ("POST", "/accounts", {"name": "x", "role": s}),
            ("POST", "/trajectories", {**traj_body, "key": s}),
            ("POST", "/trajectories", {**traj_body, s: 0}),
            ("POST", "/queries", {"queries": [{**query, "pair_key": s}]}),
            ("POST", "/queries/cancel", {"query_ids": [q], s: True}),
            ("POST", "/labels", {**label, "submission_id": s}),
            ("POST", "/labels", {**label, s: 1})]
    return out


def _everything(service: Service, ids: dict) -> dict:
    """Every read the service has, each answered 200."""
    exp = ids["exp"]
    paths = ["/experiments", f"/experiments/{exp}", "/accounts", "/me",
             f"/queries?experiment={exp}", f"/labels?experiment={exp}",
             f"/trajectories/{ids['traj']}", f"/experiments/{exp}/metrics",
             f"/experiments/{exp}/agreement", f"/experiments/{exp}/gold-scores",
             f"/labels/{ids['label']}"]
    got = {p: service.ok("GET", p) for p in paths}
    for fmt in ("csv", "jsonl"):
        got[fmt] = service.ok("GET", f"/experiments/{exp}/labels/export?format={fmt}").text
    return got


@pytest.fixture
def populated(service: Service):
    exp = service.experiment("base")
    annotator = service.person("ann", experiments=[exp])
    queries = service.queries(exp, 2)
    label = service.label(annotator, queries[1]["id"])
    ids = {"exp": exp, "query": queries[0]["id"], "traj": queries[0]["traj0_id"],
           "label": label["id"]}
    return service, ids


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(s=unstorable_text())
def test_unstorable_text_on_every_write_route_is_refused_and_everything_reads_back(populated, s):
    service, ids = populated
    before = _everything(service, ids)
    for method, path, body in _write_routes(service, ids, s):
        r = _post_raw(service, method, path, body)
        assert r.status_code == 422, (method, path, r.status_code, r.text)
        r.json()  # the refusal itself can be sent
    assert _everything(service, ids) == before


# ---- 5. a config section of the wrong type is a 422 naming it
SECTIONS = ["cost", "sac", "lagrange", "reward_model", "cost_model", "upper", "feedback", "eval"]


def test_a_config_section_of_the_wrong_type_is_422_naming_it(service: Service):
    for section in SECTIONS:
        for value in ([1, 2], "paper", 3, 1.5, True):
            r = service.http.post("/api/v1/experiments", headers=service.admin,
                                  json={"name": "typed", "env": "Swimmer",
                                        "algorithm": "cb-rlhf", "config": {section: value}})
            assert r.status_code == 422, r.text
            assert f"config: {section} is a section" in r.json()["detail"], r.text
    assert service.ok("GET", "/experiments") == []


def test_a_setting_of_the_wrong_type_is_422_naming_it(service: Service):
    for config, named in (({"cost": {"threshold": "high"}}, "cost.threshold"),
                          ({"cost": {"kind": ["paper"]}}, "cost.kind"),
                          ({"sac": {"lr": {"x": 1}}}, "sac.lr"),
                          ({"feedback": {"pairs_per_iter": [3]}}, "feedback.pairs_per_iter"),
                          ({"seed": "one"}, "seed")):
        r = service.http.post("/api/v1/experiments", headers=service.admin,
                              json={"name": "typed", "env": "Swimmer", "algorithm": "cb-rlhf",
                                    "config": config})
        assert r.status_code == 422 and f"config: {named} expects" in r.json()["detail"], r.text


def test_a_full_config_and_free_keys_are_still_stored(service: Service):
    from cbrlhf.pipeline import json_safe
    from cbrlhf_core.config import ExperimentConfig, to_dict

    config = {**json_safe(to_dict(ExperimentConfig())), "notes": {"anything": [1, "x"]},
              "cost": {"kind": "velocity", "threshold": 0.5, "extra": "kept"}}
    exp = service.experiment("full", config=config)
    got = service.ok("GET", f"/experiments/{exp}")
    assert got["config"] == config and "cost:" in got["description"]


# ---- 7. the role is decided from the headers before any body is read
def test_the_wrong_role_is_403_whatever_the_body(service: Service):
    exp = service.experiment()
    annotator = service.person("ann", experiments=[exp])
    for method, path in (("POST", "/accounts"), ("POST", "/experiments"),
                         ("PATCH", f"/experiments/{exp}"), ("POST", "/queries"),
                         ("POST", f"/experiments/{exp}/metrics"), ("POST", "/trajectories"),
                         ("POST", "/queries/cancel")):
        for body in (b"{not json", b'{"name": 1}', b"[" * 10_000):
            r = service.http.request(method, "/api/v1" + path, content=body,
                                     headers={**annotator, "Content-Type": "application/json"})
            assert r.status_code == 403, (method, path, r.status_code, r.text)
    trainer = service.person("trainer", role="trainer")
    r = service.http.post("/api/v1/labels", content=b"{oops",
                          headers={**trainer, "Content-Type": "application/json"})
    assert r.status_code == 403, r.text


def test_every_api_route_decides_the_role_before_the_body(service: Service):
    from cbrlhf.labeling.api.deps import RoleFirstRoute

    routes, api = list(service.http.app.routes), []
    while routes:  # an included router keeps its routes (FastAPI >= 0.16x)
        route = routes.pop()
        inner = getattr(route, "original_router", None) or getattr(route, "routes", None)
        if inner is not None and not hasattr(route, "endpoint"):
            routes.extend(getattr(inner, "routes", inner))
        elif hasattr(route, "endpoint") and route.path not in (
                "/livez", "/healthz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"):
            api.append(route)
    assert len(api) > 20 and all(isinstance(r, RoleFirstRoute) for r in api), [
        r.path for r in api if not isinstance(r, RoleFirstRoute)]


def test_a_large_body_from_the_wrong_role_is_answered_without_being_read(tmp_path):
    import socket

    import httpx

    from tests.servers import serving
    from tests.services.conftest import ADMIN_TOKEN, auth

    with serving(tmp_path / "data", {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN}) as url:
        made = httpx.post(url + "/api/v1/accounts", headers=auth(ADMIN_TOKEN),
                          json={"name": "ann", "role": "annotator"}).json()
        port = int(url.rsplit(":", 1)[1])
        # 8 MB announced, none of it sent: the 403 must come without the body
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(f"POST /api/v1/accounts HTTP/1.1\r\nHost: x\r\n"
                      f"Authorization: Bearer {made['token']}\r\n"
                      f"Content-Type: application/json\r\nContent-Length: 8000000\r\n\r\n"
                      .encode() + b"{")
            head = b""
            while b"\r\n\r\n" not in head:
                chunk = s.recv(4096)
                if not chunk:
                    break
                head += chunk
        assert head.startswith(b"HTTP/1.1 403"), head


# ---- 8. authentication failures are throttled per client address
def _lookups(engine) -> list[str]:
    """The token lookups the service makes from now on (statements on api_token)."""
    from sqlalchemy import event

    seen: list[str] = []

    def count(conn, cursor, statement, *args):
        if "api_token" in statement:
            seen.append(statement)

    event.listen(engine, "before_cursor_execute", count)
    return seen


def test_auth_failures_are_throttled_per_address_and_others_are_unaffected(service: Service):
    import secrets

    from fastapi.testclient import TestClient

    from cbrlhf.labeling.api.deps import AUTH_FAILURE_BURST
    from tests.services.conftest import auth

    app = service.http.app
    annotator = service.person("ann")
    attacker = TestClient(app, client=("10.0.0.66", 4000))
    other = TestClient(app, client=("10.0.0.7", 4000))
    lookups = _lookups(app.state.engine)
    answers = [attacker.get("/api/v1/me", headers=auth("cbr_" + secrets.token_urlsafe(32)))
               for _ in range(AUTH_FAILURE_BURST + 30)]
    codes = [r.status_code for r in answers]
    assert codes[:AUTH_FAILURE_BURST] == [401] * AUTH_FAILURE_BURST, codes
    throttled = [r for r in answers if r.status_code == 429]
    assert len(throttled) >= 25, codes
    assert all(int(r.headers["Retry-After"]) >= 1 for r in throttled)
    # a throttled request costs no lookup, nor does the body of a POST get looked at
    assert len(lookups) <= AUTH_FAILURE_BURST + 5, len(lookups)
    r = attacker.post("/api/v1/experiments", headers=auth("cbr_" + "x" * 40),
                      json={"name": "x", "env": "Swimmer", "algorithm": "sac"})
    assert r.status_code == 429, r.text
    # a valid token from another address, even one that needs its lookup, is unaffected
    app.state.principals.clear()
    assert other.get("/api/v1/me", headers=annotator).status_code == 200
    assert other.get("/api/v1/me", headers=service.admin).status_code == 200
    # from the throttled address, a token already known valid still works
    assert attacker.get("/api/v1/me", headers=annotator).status_code == 200


def test_an_unknown_token_asked_again_costs_no_lookup(service: Service):
    from tests.services.conftest import auth

    lookups = _lookups(service.http.app.state.engine)
    for _ in range(10):
        r = service.http.get("/api/v1/experiments", headers=auth("cbr_unknown_token_0123456789"))
        assert r.status_code == 401
    assert len(lookups) == 1, lookups
    # a token made afterwards is not mistaken for the unknown one
    made = service.person("late")
    assert service.http.get("/api/v1/me", headers=made).status_code == 200


def test_the_unknown_token_memory_is_bounded(tmp_path):
    import asyncio

    from sqlalchemy import create_engine

    from cbrlhf.labeling import db
    from cbrlhf.labeling.api.deps import PrincipalCache

    engine = create_engine(f"sqlite:///{tmp_path / 'x.db'}")
    db.upgrade(engine)
    cache = PrincipalCache(max_unknown=50)

    async def ask():
        for i in range(200):
            assert await cache.get(engine, f"cbr_unknown_{i:06d}") is None

    asyncio.run(ask())
    assert len(cache._unknown) == 50


# ---- 9. the lower-severity list
def test_pages_and_clips_carry_security_headers(service: Service):
    for path in ("/", "/dashboard.html", "/api/v1/experiments"):
        r = service.http.get(path, headers=service.admin)
        assert r.status_code == 200, path
        csp = r.headers["Content-Security-Policy"]
        assert "frame-ancestors 'none'" in csp and "script-src 'self'" in csp, path
        assert r.headers["X-Frame-Options"] == "DENY", path
        assert r.headers["X-Content-Type-Options"] == "nosniff", path
    exp = service.experiment()
    traj = service.trajectory(exp, "t", [1.0], [0.0])
    mp4 = b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 100
    service.ok("PUT", f"/trajectories/{traj}/clip", files={"file": ("c.mp4", mp4, "video/mp4")})
    r = service.http.get(f"/api/v1/clips/{traj}", headers=service.admin)
    assert r.status_code == 200 and r.headers["X-Content-Type-Options"] == "nosniff"
    assert r.headers["Referrer-Policy"] == "no-referrer"


# ---- 6. rotating the admin token revokes the old one
def test_rotating_the_configured_tokens_revokes_the_old_ones(database_url, tmp_path):
    from fastapi.testclient import TestClient

    from cbrlhf.labeling.core.config import Settings
    from cbrlhf.labeling.main import create_app
    from tests.services.conftest import auth

    def start(admin: str, trainer: str) -> TestClient:
        cfg = Settings(data_dir=tmp_path / "data", database_url=database_url,
                       admin_token=admin, trainer_token=trainer)
        return TestClient(create_app(cfg))

    old_admin, new_admin = "old-admin-token-0123456789", "new-admin-token-0123456789"
    old_trainer, new_trainer = "old-trainer-token-0123456789", "new-trainer-token-0123456789"
    with start(old_admin, old_trainer) as http:
        me = http.get("/api/v1/me", headers=auth(old_admin)).json()
        made = http.post(f"/api/v1/accounts/{me['id']}/tokens", headers=auth(old_admin)).json()
        assert http.get("/api/v1/me", headers=auth(old_trainer)).status_code == 200
    with start(new_admin, new_trainer) as http:
        assert http.get("/api/v1/me", headers=auth(old_admin)).status_code == 401
        assert http.get("/api/v1/me", headers=auth(old_trainer)).status_code == 401
        assert http.get("/api/v1/me", headers=auth(new_admin)).status_code == 200
        assert http.get("/api/v1/me", headers=auth(new_trainer)).status_code == 200
        # a token made through the API is not the environment's: it stays
        assert http.get("/api/v1/me", headers=auth(made["token"])).status_code == 200
        trainer = http.get("/api/v1/me", headers=auth(new_trainer)).json()
        http.delete(f"/api/v1/accounts/{trainer['id']}/tokens", headers=auth(new_admin))
    # a revoked token stays revoked, though the environment still names it; going back to
    # the old admin token does not bring it back either
    with start(new_admin, new_trainer) as http:
        assert http.get("/api/v1/me", headers=auth(new_trainer)).status_code == 401
        assert http.get("/api/v1/me", headers=auth(new_admin)).status_code == 200
    with start(old_admin, new_trainer) as http:
        assert http.get("/api/v1/me", headers=auth(old_admin)).status_code == 401
        assert http.get("/api/v1/me", headers=auth(new_admin)).status_code == 401
        assert http.get("/api/v1/me", headers=auth(made["token"])).status_code == 200


def test_an_aborted_label_body_is_one_log_line(service: Service, caplog):
    import asyncio
    import logging

    from tests.services.conftest import ADMIN_TOKEN

    app = service.http.app
    sent: list[dict] = []
    parts = [{"type": "http.request", "body": b'{"submission_id": "abc', "more_body": True},
             {"type": "http.disconnect"}]

    async def receive():
        return parts.pop(0) if parts else {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": "/api/v1/labels", "raw_path": b"/api/v1/labels",
             "query_string": b"", "root_path": "", "client": ("10.1.1.1", 5000),
             "server": ("testserver", 80), "app": app,
             "headers": [(b"host", b"testserver"), (b"content-type", b"application/json"),
                         (b"content-length", b"1000"),
                         (b"authorization", f"Bearer {ADMIN_TOKEN}".encode())]}
    with caplog.at_level(logging.INFO):
        asyncio.run(app(scope, receive, send))
    records = [r for r in caplog.records if r.levelno >= logging.INFO]
    assert len(records) <= 1 and not any(r.exc_info for r in records), [
        (r.name, r.getMessage()) for r in records]
    assert all("\n" not in r.getMessage() for r in records)


def test_the_csv_export_escapes_cells_that_start_like_formulas(service: Service):
    import csv
    import io

    exp = service.experiment()
    annotator = service.person("ann", experiments=[exp])
    queries = service.queries(exp, 1, prefix="-2:3")
    service.label(annotator, queries[0]["id"], sid="-cmd:x.1", z0=-1, z1=-1)
    text = service.ok("GET", f"/experiments/{exp}/labels/export?format=csv").text
    row = next(csv.DictReader(io.StringIO(text)))
    assert row["submission_id"] == "'-cmd:x.1" and row["pair_key"] == "'-2:31-0", row
    assert row["z0"] == "-1" and row["z1"] == "-1"  # numbers stay numbers
    # JSON Lines is for programs: as stored
    line = json.loads(service.ok("GET", f"/experiments/{exp}/labels/export?format=jsonl")
                      .text.splitlines()[0])
    assert line["submission_id"] == "-cmd:x.1"


def test_answers_are_strictly_typed(service: Service):
    exp = service.experiment()
    annotator = service.person("ann", experiments=[exp])
    q = service.queries(exp, 1)[0]["id"]
    loose = (("y_r", "1"), ("y_r", " 1 "), ("y_r", True), ("y_c", "0.5"), ("y_c", False),
             ("z0", "-1"), ("z0", 1.0), ("z1", True), ("z1", "1"))
    for i, (field, value) in enumerate(loose):
        r = service.http.post("/api/v1/labels", headers=annotator,
                              json={"submission_id": f"strict-{i:04d}", "query_id": q,
                                    "y_r": 1, "y_c": 1, "z0": 1, "z1": -1, field: value})
        assert r.status_code == 422 and field in r.json()["detail"], (field, value, r.text)
    got = service.label(annotator, q, y_r=0.5, y_c=0, z0=-1, z1=None)
    assert (got["y_r"], got["y_c"], got["z0"], got["z1"]) == (0.5, 0, -1, None)


def test_signed_clip_urls_live_as_long_as_a_lease(service: Service):
    assert service.settings.clip_url_ttl_s <= service.settings.lease_ttl_s
