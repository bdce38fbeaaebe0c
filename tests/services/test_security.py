"""Access and hostile input: the role matrix of every write operation, what annotators may not
read, malformed bodies, and secrets kept out of the logs."""

from __future__ import annotations

import pytest

from tests.servers import serving
from tests.services.conftest import ADMIN_TOKEN, Service, auth

ADMIN, TRAINER, LABELLER = {"admin"}, {"admin", "trainer"}, {"admin", "annotator", "oracle"}
# Every write operation of the API and the roles that may call it. A new operation fails the
# first assertion below until it is added here.
WRITES = {
    ("POST", "/api/v1/accounts"): ADMIN,
    ("POST", "/api/v1/accounts/{account_id}/tokens"): ADMIN,
    ("DELETE", "/api/v1/accounts/{account_id}/tokens"): ADMIN,
    ("POST", "/api/v1/experiments/{experiment_id}/assignments"): ADMIN,
    ("POST", "/api/v1/experiments"): TRAINER,
    ("PATCH", "/api/v1/experiments/{experiment_id}"): TRAINER,
    ("POST", "/api/v1/experiments/{experiment_id}/metrics"): TRAINER,
    ("POST", "/api/v1/queries"): TRAINER,
    ("POST", "/api/v1/queries/cancel"): TRAINER,
    ("POST", "/api/v1/trajectories"): TRAINER,
    ("POST", "/api/v1/trajectories/batch"): TRAINER,
    ("PUT", "/api/v1/trajectories/{trajectory_id}/clip"): TRAINER,
    ("POST", "/api/v1/labels"): LABELLER,
    ("DELETE", "/api/v1/queries/{query_id}/lease"): LABELLER,
    ("POST", "/api/v1/queries/lease"): LABELLER,
}


def test_every_write_needs_a_token_of_an_allowed_role(service: Service):
    spec = service.http.get("/openapi.json").json()
    writes = {(method.upper(), path) for path, ops in spec["paths"].items() for method in ops
              if method in ("post", "put", "patch", "delete")}
    assert writes == set(WRITES)
    exp = service.experiment()
    tokens = {role: service.person(f"who-{role}", role=role,
                                   experiments=[exp] if role == "annotator" else [])
              for role in ("annotator", "oracle", "trainer")}
    tokens["admin"] = service.admin
    target = service.ok("POST", "/accounts", expect=201,
                        json={"name": "target", "role": "annotator"})["id"]
    for (method, path), allowed in WRITES.items():
        url = path.replace("{account_id}", str(target)).replace("{experiment_id}", str(exp)) \
                  .replace("{trajectory_id}", "1").replace("{query_id}", "1")
        r = service.http.request(method, url, json={})
        assert r.status_code == 401 and r.json()["detail"], (method, path, r.text)
        r = service.http.request(method, url, json={}, headers=auth("cbr_not-a-token-of-ours"))
        assert r.status_code == 401 and "not valid" in r.json()["detail"], (method, path)
        for role, headers in tokens.items():
            r = service.http.request(method, url, json={}, headers=headers)
            if role in allowed:  # past the gate: the empty body or the id is what is wrong
                assert r.status_code not in (401, 403), (method, path, role, r.text)
            else:
                assert r.status_code == 403, (method, path, role, r.text)
                assert f"yours has role {role}" in r.json()["detail"]


def test_annotators_read_neither_tokens_nor_other_peoples_labels(service: Service):
    exp = service.experiment()
    alice = service.person("alice", experiments=[exp])
    bob = service.person("bob", experiments=[exp])
    q = service.queries(exp, 2)
    label = service.label(alice, q[0]["id"])
    assert service.ok("GET", f"/labels/{label['id']}", alice)["id"] == label["id"]
    r = service.http.get(f"/api/v1/labels/{label['id']}", headers=bob)
    assert r.status_code == 404  # another annotator's answer does not exist for bob
    for path in ("/accounts", f"/labels?experiment={exp}",
                 f"/experiments/{exp}/labels/export", f"/experiments/{exp}/gold-scores",
                 f"/experiments/{exp}/agreement", f"/experiments/{exp}/metrics"):
        r = service.http.get("/api/v1" + path, headers=bob)
        assert r.status_code == 403, (path, r.text)
    me = service.ok("GET", "/me", bob)
    assert not any("token" in key and key != "token_prefix" for key in me), me


@pytest.mark.parametrize("body,status,words", [
    (b'{"submission_id": "abcdefgh", "query_id": ', 422, "JSON decode error"),
    (b"\xff\xfe not json at all", 422, "JSON"),
    (b'{"submission_id": "abcdefgh", "query_id": 99999999999999999999999999, "y_r": 1, '
     b'"y_c": 1, "z0": 1, "z1": 1}', 422, "query_id"),
    (b'{"submission_id": "abcdefgh", "query_id": 1, "y_r": NaN, "y_c": 1, "z0": 1, "z1": 1}',
     422, "y_r"),
    (b'{"submission_id": "../../../../etc/passwd", "query_id": 1, "y_r": 1, "y_c": 1, '
     b'"z0": 1, "z1": 1}', 422, "submission_id"),
    (b'[1, 2, 3]', 422, "request"),
])
def test_malformed_label_bodies_get_a_4xx_with_a_message(service: Service, body, status, words):
    exp = service.experiment()
    who = service.person("ann", experiments=[exp])
    r = service.http.post("/api/v1/labels", content=body,
                          headers={**who, "Content-Type": "application/json"})
    assert r.status_code == status, r.text
    assert words in r.text


def test_huge_ids_and_traversal_in_paths_are_4xx(service: Service):
    for path in ("/api/v1/labels/" + "9" * 40, "/api/v1/experiments/-1",
                 "/api/v1/trajectories/1e400", "/api/v1/queries?experiment=" + "9" * 30):
        r = service.http.get(path, headers=service.admin)
        assert r.status_code == 422 and r.json()["detail"], (path, r.text)
    r = service.http.get("/api/v1/clips/..%2F..%2Fetc%2Fpasswd", headers=service.admin)
    assert r.status_code == 404 and r.json()["detail"]  # no route: the id is not a path
    for path in ("/../../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", "/..%2f..%2fetc/passwd"):
        r = service.http.get(path)
        assert r.status_code == 404 and "root:" not in r.text, path


def test_no_secret_reaches_the_logs(tmp_path):
    data = tmp_path / "data"
    env = {"CBRLHF_ADMIN_TOKEN": ADMIN_TOKEN, "CBRLHF_DATABASE_URL": f"sqlite:///{tmp_path}/x.db"}
    import httpx

    with serving(data, env, log_level="debug") as url:
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        made = httpx.post(url + "/api/v1/accounts", headers=admin,
                          json={"name": "ann", "role": "annotator"}).json()
        secret = made["token"]
        httpx.get(url + "/api/v1/me", headers={"Authorization": f"Bearer {secret}"})
        httpx.get(url + "/api/v1/me", headers={"Authorization": "Bearer cbr_wrong-but-secret"})
        httpx.get(url + f"/api/v1/clips/1?expires=99999999999&sig={'ab' * 16}")
    log = (data / "serve.log").read_text()
    assert "/api/v1/me" in log and "/api/v1/clips/1" in log  # the requests were logged
    for s in (ADMIN_TOKEN, secret, "cbr_wrong-but-secret", "ab" * 16):
        assert s not in log, s
