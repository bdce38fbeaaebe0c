"""What one client may cost the service (docs/reliability.md, "Limits"): no transaction waits on
a client, no stored row poisons a read, credentials are checked for form before comparison,
bodies are refused before they are read, role scopes are what they say, and a connection
that never finishes its headers is closed."""

from __future__ import annotations

import socket
import time

import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from cbrlhf.labeling import models, reports
from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN, Service, auth, make_service


def nested(depth: int) -> dict:
    value: dict = {}
    for _ in range(depth - 1):
        value = {"x": value}
    return value


# ---- 1. no transaction is held while a client reads an answer
def test_the_export_holds_no_transaction_while_its_reader_waits(service: Service):
    exp = service.experiment()
    annotator = service.person("ann", experiments=[exp])
    for q in service.queries(exp, 5):
        service.label(annotator, q["id"])
    engine = service.http.app.state.engine
    with Session(engine) as session:
        rows = reports.export_rows(session, exp, batch=2)
        seen = 0
        for _ in rows:  # the consumer writes each row to the client here
            assert not session.in_transaction(), f"a transaction is open at row {seen}"
            seen += 1
    assert seen == 5


# ---- 2. a stored row is always readable
def test_deep_or_huge_config_is_refused_before_anything_is_written(service: Service):
    for config, words in ((nested(260), "nested deeper than 32 levels"),
                          ({"blob": "x" * 300_000}, "larger than 256 KiB")):
        r = service.http.post("/api/v1/experiments", headers=service.admin,
                              json={"name": "deep", "env": "Swimmer", "algorithm": "cb-rlhf",
                                    "config": config})
        assert r.status_code == 422 and words in r.json()["detail"], r.text
    assert service.ok("GET", "/experiments") == []
    ok = service.experiment("fine", config=nested(30))
    assert service.ok("GET", f"/experiments/{ok}")["config"] == nested(30)


def test_a_poisoned_row_is_flagged_and_the_list_still_answers(service: Service):
    good = service.experiment("good")
    bad = service.experiment("bad")
    with Session(service.http.app.state.engine) as session:  # a row from before the bound
        row = session.get(models.Experiment, bad)
        row.config = nested(300)
        session.add(row)
        session.commit()
    listed = {e["id"]: e for e in service.ok("GET", "/experiments")}
    assert set(listed) == {good, bad}
    assert "nested deeper" in listed[bad]["config"]["unreadable"]
    assert service.ok("GET", f"/experiments/{bad}")["name"] == "bad"


# ---- 3. credentials of the wrong form are invalid, not a 500
@pytest.mark.parametrize("sig", ["%C3%A9", "a" * 31, "A" * 32, "g" * 32, "0" * 64, ""])
def test_malformed_clip_signatures_are_401(service: Service, sig):
    r = service.http.get(f"/api/v1/clips/1?expires={int(time.time()) + 60}&sig={sig}")
    assert r.status_code == 401, r.text


@pytest.mark.parametrize("header", [b"Bearer \xc3\xa9\xc3\xa9\xc3\xa9\xc3\xa9\xc3\xa9",
                                    b"Bearer short", b"Bearer " + b"x" * 600,
                                    b"Bearer two words here", b"Basic " + b"a" * 20])
def test_malformed_tokens_are_401(service: Service, header):
    r = service.http.get("/api/v1/experiments", headers={"Authorization": header})
    assert r.status_code == 401, r.text


# ---- 4. a body is refused before it is read
def _raw(url: str, head: str, body: bytes = b"", timeout: float = 5.0) -> bytes:
    with socket.create_connection(("127.0.0.1", int(url.rsplit(":", 1)[1])), timeout=timeout) as s:
        s.sendall(head.encode() + b"\r\n" + body)
        out = b""
        while b"\r\n\r\n" not in out:
            chunk = s.recv(4096)
            if not chunk:
                break
            out += chunk
        return out


def test_bodies_are_refused_from_their_headers(tmp_path):
    with serving(tmp_path / "data", {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN,
                                     "CBRLHF_MAX_JSON_BYTES": "100000"}) as url:
        # the headers announce 4 MB and no body is sent: the answer must come without it
        no_token = _raw(url, "POST /api/v1/experiments HTTP/1.1\r\nHost: x\r\n"
                             "Content-Type: application/json\r\nContent-Length: 4000000\r\n")
        assert no_token.startswith(b"HTTP/1.1 401"), no_token
        upload = _raw(url, "PUT /api/v1/trajectories/1/clip HTTP/1.1\r\nHost: x\r\n"
                           "Content-Type: multipart/form-data; boundary=b\r\n"
                           "Content-Length: 4000000\r\n")
        assert upload.startswith(b"HTTP/1.1 401"), upload
        too_big = _raw(url, f"POST /api/v1/experiments HTTP/1.1\r\nHost: x\r\n"
                            f"Authorization: Bearer {ADMIN_TOKEN}\r\n"
                            f"Content-Type: application/json\r\nContent-Length: 200000\r\n")
        assert too_big.startswith(b"HTTP/1.1 413"), too_big
        # a chunked body is counted as it comes and cut off at the limit
        chunk = b"186a0\r\n" + b" " * 100_000 + b"\r\n"
        chunked = _raw(url, f"POST /api/v1/experiments HTTP/1.1\r\nHost: x\r\n"
                            f"Authorization: Bearer {ADMIN_TOKEN}\r\n"
                            f"Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n",
                       chunk * 2)
        assert chunked.startswith(b"HTTP/1.1 413"), chunked
        import httpx

        r = httpx.post(url + "/api/v1/experiments", headers=auth(ADMIN_TOKEN),
                       json={"name": "fits", "env": "Swimmer", "algorithm": "sac"})
        assert r.status_code == 201, r.text


# ---- 5. a role scope is enforced or refused, never ignored
def test_an_admin_takes_no_experiment_scope(service: Service):
    exp = service.experiment()
    r = service.http.post("/api/v1/accounts", headers=service.admin,
                          json={"name": "x-admin", "role": "admin", "experiments": [exp]})
    assert r.status_code == 422 and "only roles annotator, trainer, oracle" in r.json()["detail"], \
        r.text
    made = service.ok("POST", "/accounts", expect=201, json={"name": "y-admin", "role": "admin"})
    r = service.http.post(f"/api/v1/experiments/{exp}/assignments", headers=service.admin,
                          json={"account_id": made["id"]})
    assert r.status_code == 409 and "sees every experiment" in r.json()["detail"], r.text


@pytest.mark.parametrize("role", ["oracle", "trainer"])
def test_trainers_and_oracles_take_an_experiment_scope(service: Service, role):
    exp, other = service.experiment("mine"), service.experiment("other")
    made = service.ok("POST", "/accounts", expect=201,
                      json={"name": f"x-{role}", "role": role, "experiments": [exp]})
    assert made["experiments"] == [exp]
    scoped = {"Authorization": f"Bearer {made['token']}"}
    assert service.ok("GET", "/me", scoped)["experiments"] == [exp]
    assert [e["id"] for e in service.ok("GET", "/experiments", scoped)] == [exp]
    assert service.http.get(f"/api/v1/experiments/{other}", headers=scoped).status_code == 404
    # unscoped, it sees every experiment, until its first assignment limits it
    free = service.ok("POST", "/accounts", expect=201, json={"name": f"y-{role}", "role": role})
    free_auth = {"Authorization": f"Bearer {free['token']}"}
    assert service.ok("GET", "/me", free_auth)["experiments"] is None
    service.ok("POST", f"/experiments/{exp}/assignments", expect=204,
               json={"account_id": free["id"]})
    assert service.ok("GET", "/me", free_auth)["experiments"] == [exp]


def test_an_annotators_scope_holds(service: Service):
    mine, other = service.experiment("mine"), service.experiment("other")
    person = service.person("scoped", experiments=[mine])
    service.queries(other, 1)
    assert service.ok("GET", "/queries/next", person)["query"] is None
    assert service.http.get(f"/api/v1/experiments/{other}", headers=person).status_code == 404


# ---- 6. a connection that never finishes its headers is closed
def test_half_sent_headers_are_cut_off_and_whole_requests_served(tmp_path):
    with serving(tmp_path / "data", {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN,
                                     "CBRLHF_HEADER_TIMEOUT_S": "1"}) as url:
        port = int(url.rsplit(":", 1)[1])
        slow = []
        for _ in range(100):
            s = socket.create_connection(("127.0.0.1", port), timeout=10)
            s.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Half: ")
            slow.append(s)
        idle = socket.create_connection(("127.0.0.1", port), timeout=10)  # sends nothing
        # a kept-alive connection that answers one request, then stalls inside the next head
        kept = socket.create_connection(("127.0.0.1", port), timeout=10)
        kept.sendall(b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n")
        first = b""
        while not first.endswith(b'{"status":"ok"}'):
            first += kept.recv(4096)
        assert first.startswith(b"HTTP/1.1 200")
        kept.sendall(b"GET /livez HTTP/1.1\r\nHo")
        time.sleep(2.5)
        for s in [*slow, idle, kept]:
            assert s.recv(4096) == b"", "the server kept a half-open request"  # closed
            s.close()
        import httpx

        assert httpx.get(url + "/livez", timeout=5).status_code == 200


def test_the_earlier_annotators_path_says_where_it_went(service: Service):
    r = service.http.post("/api/v1/annotators", headers=service.admin,
                          json={"name": "x", "role": "annotator"})
    assert r.status_code == 410 and "/api/v1/accounts" in r.json()["detail"]
    r = service.http.get("/api/v1/annotators/3/tokens", headers=service.admin)
    assert r.status_code == 410 and "/api/v1/accounts/3/tokens" in r.json()["detail"]


@pytest.mark.postgres
def test_a_sql_ascii_database_serves_text(postgres_server, tmp_path):
    """initdb in the C locale makes SQL_ASCII databases, on which psycopg returns bytes for
    text unless the client says UTF-8: the service must migrate and answer there too."""
    import psycopg

    with psycopg.connect(f"host=127.0.0.1 port={postgres_server.port} user=postgres "
                         "dbname=postgres", autocommit=True) as conn:
        conn.execute("CREATE DATABASE ascii_db ENCODING 'SQL_ASCII' TEMPLATE template0")
    cfg, app = make_service(postgres_server.url("ascii_db"), tmp_path)
    with TestClient(app) as http:
        svc = Service(http, cfg)
        exp = svc.experiment("ascii-db", config={"note": "café"})
        got = svc.ok("GET", f"/experiments/{exp}")
        assert got["name"] == "ascii-db" and got["config"]["note"] == "café"
